"""The learners compared in an experiment, behind one signature.

A method is a function ``method(world, demos, rng_key, config) -> TrialResult``: it sees the
Object-World instance (``world.problem``, the lifted MDP with its features; ``world.simulator``
for a simulation-based solver), the expert's demonstrations and its own key, and returns the
learned reward ``(S,)`` — with posterior draws ``(chain, draw, S)`` and their sample stats for
a Bayesian method. :data:`METHODS` registers them by name:

================  =========================================================================
``birl-exact``    PolicyWalk + :class:`~birl.inference.ExactSolver`, uniform prior on
                  ``[-1, 1]^S``, lattice step 0.1 (the thesis worlds' rewards are ±1 and 0)
``birl-converged`` the same kernel with the step adapted during warm-up (target acceptance
                  0.3), the redraw and shift moves, and 4 over-dispersed chains extended
                  until every state's R-hat ≤ 1.05 and bulk ESS ≥ 400
                  (:mod:`birl.experiments.converge`); its diagnostics record
                  ``converged``, ``rhat_max``, ``ess_bulk_min``
``birl-gp``       the same with ``prior="gp"`` — registered only if
                  :func:`birl.models.birl_model` accepts it (``"gp" in birl.models.PRIORS``)
``birl-trpo``     PolicyWalk + ``TRPOSolver`` — registered only if ``birl.inference.trpo``
                  imports (it needs torch)
``birl-nuts``     NUTS (:func:`birl.inference.run_nuts`, the implicit derivative of ``Q*``),
                  uniform prior on ``[-1, 1]^S``, α as ``birl-exact``, 4 chains (see
                  :class:`NUTSConfig`)
``gpirl``         :func:`birl.inference.lbfgs.fit_gpirl` on the 8-direction discretisation
                  of the angle (:func:`birl.models.gpirl.discretise_angle_problem`)
``maxent``        :func:`birl.inference.lbfgs.fit_maxent`, same discretisation
``zero``          reference: the zero reward
``prior``         reference: one reward drawn from the uniform prior on ``[-1, 1]^S``
================  =========================================================================

The BIRL learned reward is the posterior mean over all chains and draws. Chain lengths are
fixed per method (not per setting) and chosen for speed: 2 chains × (5,000 warm-up + 10,000
iterations), every 20th recorded (500 draws per chain), i.e. 30,000 proposals per trial — about
0.6 s on the 16-state setting 1 and 2–4 s on the 100-state setting 5 on one core, once the
chain is compiled (it is compiled once per setting and worker, see
:mod:`birl.experiments.checkpoint`). Chains 4× longer (20,000 + 60,000 iterations) moved the
mean ILE (p = 1) of 6 setting-5 trials from 22.5 to 21.5, within their spread (its posterior
is wide: 80 pairs for 100 states), so the table is not limited by mixing.

``birl-gp`` uses the heuristic GP hyperparameters of each trial's features
(:func:`birl.models.gp_prior.fit_gp_hyperparameters`: median length scales, ``σ_f = r_max / 2``,
per-state variance ``ε ≥ δ²``). Its prior's matrices are constants of the compiled chain, so
every trial compiles its own (~15 s of a loaded core, against ~2–4 s of sampling).
``birl-trpo`` runs 2 chains × (500 + 2,000) iterations, every 5th recorded, with cut TRPO
batches (:func:`_quick_trpo_config`): every stale proposal is a warm TRPO re-solve on the host
(its improvement step, then TRPO iterations until one gains less than ``warm_tol``), 8–28%
of proposals (mean over 10 trials, setting 1 to setting 5). At this length the exact
chain's mean ILE over 10 trials is already small on settings 1–2 (0.68 on setting 1, 0.39 at
2 × (3,000 + 12,000); 1.61 on setting 2), so there the TRPO row compares like with like at a
sixth of the exact row's proposals; on settings 3–5 it is too short for either solver.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import jax
import numpy as np

from birl.domains.objectworld_thesis import ThesisWorld, simulate
from birl.experiments.checkpoint import run_policywalk
from birl.inference.lbfgs import GPIRLConfig, fit_gpirl, fit_maxent
from birl.models import PRIORS, Demonstrations, birl_model, reward_prior
from birl.models.gpirl import discretise_angle_problem

__all__ = [
    "BIRLConfig",
    "GPIRLMethodConfig",
    "MaxEntMethodConfig",
    "METHODS",
    "NUTSConfig",
    "Method",
    "ReferenceConfig",
    "TrialResult",
    "UNAVAILABLE",
    "available_methods",
    "get_method",
]


# --------------------------------------------------------------------------- result
@dataclass(frozen=True, kw_only=True, eq=False)
class TrialResult:
    """What a method returns for one trial.

    Attributes
    ----------
    method : str
    reward : numpy.ndarray, shape (S,)
        The learned reward (a BIRL method's posterior mean).
    wall_time : float
        Seconds the method took (compilation included).
    posterior : numpy.ndarray, shape (chain, draw, S), optional
        Posterior reward draws (Bayesian methods).
    sample_stats : dict of numpy.ndarray (chain, draw), optional
        The kernel's extra fields for the recorded draws.
    diagnostics : dict of str → scalar
        Method-specific numbers (acceptance rate, solver calls, objective, evaluations, ...).
    """

    method: str
    reward: np.ndarray
    wall_time: float
    posterior: np.ndarray | None = None
    sample_stats: dict | None = None
    diagnostics: dict = field(default_factory=dict)

    def __post_init__(self):
        r = np.asarray(self.reward, dtype=np.float64)
        if r.ndim != 1 or not np.all(np.isfinite(r)):
            raise ValueError(
                f"{self.method}: the learned reward must be a finite array of shape (S,); got "
                f"shape {r.shape}" + ("" if r.ndim != 1 else " with NaN or infinite entries")
            )
        object.__setattr__(self, "reward", r)
        if self.posterior is not None:
            p = np.asarray(self.posterior)
            if p.ndim != 3 or p.shape[-1] != r.shape[0]:
                raise ValueError(
                    f"{self.method}: posterior draws must have shape (chain, draw, S) with "
                    f"S = {r.shape[0]}; got {p.shape}"
                )
            object.__setattr__(self, "posterior", p)
            for name, v in (self.sample_stats or {}).items():
                if np.shape(v) != p.shape[:2]:
                    raise ValueError(
                        f"{self.method}: sample stat {name!r} must have shape (chain, draw) = "
                        f"{p.shape[:2]}; got {np.shape(v)}"
                    )
        elif self.sample_stats:
            raise ValueError(f"{self.method}: sample_stats given without posterior draws")


# --------------------------------------------------------------------------- configs
@dataclass(frozen=True, kw_only=True)
class BIRLConfig:
    """PolicyWalk settings of the BIRL methods (defaults: the thesis worlds, see the module)."""

    prior: str = "uniform"
    """Reward prior of :func:`birl.models.birl_model`."""
    r_max: float = 1.0
    """Half-width of the uniform prior's box ``[-r_max, r_max]^S``."""
    step_size: float = 0.1
    """Lattice step ``δ`` (divides ``r_max``)."""
    alpha: float = 5.0
    """Expert rationality ``α`` of the likelihood."""
    num_chains: int = 2
    """Chains, run one after the other."""
    num_warmup: int = 5000
    """Discarded iterations per chain."""
    num_samples: int = 10000
    """Iterations per chain after warm-up."""
    thinning: int = 20
    """Every ``thinning``-th iteration is recorded."""
    solver: str = "exact"
    """``"exact"`` (:class:`~birl.inference.ExactSolver`) or ``"trpo"``."""
    trpo: Any = None
    """A ``TRPOConfig`` for ``solver="trpo"`` (``None``: the solver's defaults)."""
    adapt_step_size: Any = False
    """Adapt the lattice step during warm-up (:class:`birl.inference.PolicyWalk`). ``False``
    for the methods of the committed Table 6.1, which used the fixed step."""
    redraw_prob: float = 0.0
    """Share of coordinate moves that redraw from the box (0: the committed table's kernel)."""
    shift_move: bool = False
    """Follow each coordinate move by the shift move ``R ± δ·1``."""
    converge: bool = False
    """Run :func:`birl.experiments.converge.run_until_converged` (``num_chains`` chains,
    first round ``num_samples``, doubling to ``max_samples``) instead of fixed lengths."""
    max_samples: int = 320_000
    """Cap on the iterations per chain of a converging run."""
    rhat_max: float = 1.05
    """R-hat threshold of a converging run."""
    ess_min: float = 400.0
    """Bulk-ESS threshold of a converging run."""

    def __post_init__(self):
        if self.solver not in ("exact", "trpo"):
            raise ValueError(f"BIRLConfig.solver must be 'exact' or 'trpo'; got {self.solver!r}")
        for name in ("num_chains", "num_samples", "thinning"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"BIRLConfig.{name} must be an integer >= 1; got {v!r}")
        if isinstance(self.num_warmup, bool) or not isinstance(self.num_warmup, int):
            raise ValueError(f"BIRLConfig.num_warmup must be an integer; got {self.num_warmup!r}")
        if self.num_warmup < 0:
            raise ValueError(f"BIRLConfig.num_warmup must be >= 0; got {self.num_warmup}")
        if self.num_samples % self.thinning:
            raise ValueError(
                f"BIRLConfig.num_samples ({self.num_samples}) must be a multiple of thinning "
                f"({self.thinning})"
            )
        for name in ("r_max", "step_size", "alpha"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and np.isfinite(v) and v > 0):
                raise ValueError(f"BIRLConfig.{name} must be a positive number; got {v!r}")


@dataclass(frozen=True, kw_only=True)
class NUTSConfig:
    """NUTS settings of ``birl-nuts`` (:func:`birl.inference.run_nuts`).

    Chosen on training seeds of thesis settings 1, 4 and 5 (not the table's trial seeds), see
    :func:`_nuts`.
    """

    prior: str = "uniform"
    """Reward prior of :func:`birl.models.birl_model`."""
    r_max: float = 1.0
    """Half-width of the uniform prior's box ``[-r_max, r_max]^S``."""
    alpha: Any = None
    """Expert rationality ``α`` (a float or a hyperprior); ``None``: that of ``birl-exact``."""
    num_chains: int = 4
    """Chains, from over-dispersed starts, run one after the other."""
    num_warmup: int = 500
    """Adaptation iterations per chain (discarded)."""
    num_samples: int = 1000
    """Recorded iterations per chain."""
    target_accept_prob: float = 0.8
    """Dual-averaging target of the step size."""
    max_tree_depth: int = 10
    """Largest NUTS tree (``2^depth − 1`` leapfrog steps)."""

    def __post_init__(self):
        for name in ("num_chains", "num_samples", "max_tree_depth"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"NUTSConfig.{name} must be an integer >= 1; got {v!r}")
        if isinstance(self.num_warmup, bool) or not isinstance(self.num_warmup, int):
            raise ValueError(f"NUTSConfig.num_warmup must be an integer; got {self.num_warmup!r}")
        if self.num_warmup < 0:
            raise ValueError(f"NUTSConfig.num_warmup must be >= 0; got {self.num_warmup}")
        if not 0.0 < self.target_accept_prob < 1.0:
            raise ValueError(
                f"NUTSConfig.target_accept_prob must lie in (0, 1); got {self.target_accept_prob}"
            )


@dataclass(frozen=True, kw_only=True)
class GPIRLMethodConfig:
    """GPIRL on the discretised angle (the reference's defaults)."""

    num_directions: int = 8
    """Compass directions of the discretisation."""
    num_inducing: int = 64
    """Inducing states (demonstrated states padded at random)."""
    restarts: int = 5
    """Random starts of ``u``."""
    gpirl: GPIRLConfig = field(default_factory=GPIRLConfig)
    """Kernel initialisation, priors and tolerances."""


@dataclass(frozen=True, kw_only=True)
class MaxEntMethodConfig:
    """MaxEnt IRL on the discretised angle, linear in the world's features."""

    num_directions: int = 8
    """Compass directions of the discretisation."""
    l2: float = 0.0
    """Weight of the Gaussian penalty on the weights (0: maximum likelihood)."""
    restarts: int = 1
    """Random starts (the objective is concave)."""


@dataclass(frozen=True, kw_only=True)
class ReferenceConfig:
    """The reference rows: the zero reward and a draw from the uniform prior."""

    r_max: float = 1.0
    """Half-width of the uniform prior the ``prior`` row draws from."""


# --------------------------------------------------------------------------- methods
def _birl(world, demos: Demonstrations, rng_key, config: BIRLConfig) -> TrialResult:
    start = time.perf_counter()
    problem = world.problem
    prior_kwargs = {}
    if config.prior == "gp":
        from birl.models.gp_prior import fit_gp_hyperparameters

        # The heuristic hyperparameters (median length scales, σ_f = r_max / 2) with the
        # per-state variance ε ≥ δ² that single-coordinate moves need to mix.
        prior_kwargs["gp"] = fit_gp_hyperparameters(
            problem.features, r_max=config.r_max, min_jitter=config.step_size**2
        )
    elif config.solver == "exact":
        # The likelihood does not read the features; without them the lifted MDP is the
        # same for every trial of a setting, and so is the compiled chain.
        problem = problem.replace(features=None, info={})
    solver = None if config.solver == "exact" else _trpo_solver(world, config.trpo)
    common = dict(
        rng_key=rng_key,
        num_warmup=config.num_warmup,
        num_samples=config.num_samples,
        num_chains=config.num_chains,
        thinning=config.thinning,
        step_size=config.step_size,
        adapt_step_size=config.adapt_step_size,
        redraw_prob=config.redraw_prob,
        shift_move=config.shift_move,
        solver=solver,
        prior=config.prior,
        r_max=config.r_max,
        alpha=config.alpha,
        **prior_kwargs,
    )
    extra = {}
    if config.converge:
        from birl.experiments.converge import run_until_converged

        out = run_until_converged(
            birl_model,
            problem,
            demos,
            max_samples=config.max_samples,
            rhat_max=config.rhat_max,
            ess_min=config.ess_min,
            **common,
        )
        run = out.run
        extra = {
            "converged": bool(out.converged),
            "rhat_max": float(out.summary.rhat_max),
            "ess_bulk_min": float(out.summary.ess_bulk_min),
            "iterations_per_chain": int(out.num_samples),
            "step_size": float(np.mean(out.step_size)),
        }
    else:
        run = run_policywalk(birl_model, problem, demos, **common)
    draws = np.asarray(run.reward, dtype=np.float64)
    return TrialResult(
        method="birl",
        reward=draws.reshape(-1, draws.shape[-1]).mean(axis=0),
        wall_time=time.perf_counter() - start,
        posterior=run.reward,
        sample_stats=dict(run.sample_stats),
        diagnostics={
            "acceptance_rate": float(np.mean(run.acceptance_rate)),
            "solver_calls": int(np.sum(run.num_solver_calls)),
            "proposals": int(np.sum(run.num_iterations)),
            "solver_calls_per_1000": 1000.0
            * float(np.sum(run.num_solver_calls))
            / float(np.sum(run.num_iterations)),
            **extra,
        },
    )


def _nuts(world, demos: Demonstrations, rng_key, config: NUTSConfig) -> TrialResult:
    """``birl-nuts``: NUTS on the BIRL posterior through the implicit derivative of ``Q*``.

    4 chains × (500 warm-up + 1,000 draws) from over-dispersed starts (uniform on
    ``[−2, 2]`` in the unconstrained space), the step size and a diagonal mass matrix adapted
    in warm-up. The features are dropped from the lifted MDP, so the trials of a setting share
    one compiled chain (its compilation is in the first trial's ``wall_time``).

    Measured on training seeds (not the table's trial seeds), ``α = 5``, on the shared 2-core
    machine under a load of 6–8 processes (times are several-fold those of an idle core):

    ========  ====  ===========  ============  ===========  ============  ===========
    setting   seed  worst R-hat  min bulk ESS  leapfrog/it  sampling (s)  compile (s)
    ========  ====  ===========  ============  ===========  ============  ===========
    1 (16)    1000  1.0028       2,777         14.3         25            66
    1 (16)    1001  1.0034       1,465         21.8         16            49
    4 (64)    1000  1.0043       1,710         32.6         228           45
    5 (100)   1000  1.0036       2,438         63.0         490           73
    ========  ====  ===========  ============  ===========  ============  ===========

    no divergences; acceptance 0.84–0.89. With 4,000 draws the worst of 16–100 split R-hats
    sits at 1.003–1.004, well inside the 1.01 target; settings 2–3 and more seeds are still
    to be measured.
    """
    from birl.inference.nuts import run_nuts
    from birl.reports.diagnostics import run_diagnostics

    start = time.perf_counter()
    alpha = METHODS["birl-exact"].config.alpha if config.alpha is None else config.alpha
    problem = world.problem.replace(features=None, info={})
    run = run_nuts(
        problem,
        demos,
        rng_key=rng_key,
        num_warmup=config.num_warmup,
        num_samples=config.num_samples,
        num_chains=config.num_chains,
        prior=config.prior,
        r_max=config.r_max,
        alpha=alpha,
        target_accept_prob=config.target_accept_prob,
        max_tree_depth=config.max_tree_depth,
    )
    draws = np.asarray(run.reward, dtype=np.float64)
    diag = run_diagnostics({"reward": draws})
    stats = run.sample_stats
    diagnostics = {
        "rhat_max": diag["rhat_max"],
        "ess_bulk_min": diag["ess_bulk_min"],
        "ess_tail_min": diag["ess_tail_min"],
        "divergences": int(np.sum(stats["diverging"])),
        "mean_num_steps": float(np.mean(stats["num_steps"])),
        "acceptance_rate": float(np.mean(stats["accept_prob"])),
        "step_size_mean": float(np.mean(run.step_size)),
        "sampling_time": run.sampling_time,
        "compile_time": run.compile_time,
        "ess_per_second": diag["ess_bulk_min"] / run.sampling_time,
    }
    if "alpha" in run.samples:
        diagnostics["alpha_mean"] = float(np.mean(run.samples["alpha"]))
    return TrialResult(
        method="birl-nuts",
        reward=draws.reshape(-1, draws.shape[-1]).mean(axis=0),
        wall_time=time.perf_counter() - start,
        posterior=draws,
        sample_stats={k: np.asarray(v) for k, v in stats.items()},
        diagnostics=diagnostics,
    )


def _trpo_solver(world, trpo_config):
    """The TRPO solver of a world; one per (world configuration, TRPO configuration).

    The thesis world's simulator depends on its configuration only (not on the placement),
    so trials of a setting share one solver object, and with it the compiled chain.
    """
    if isinstance(world, ThesisWorld):
        return _thesis_trpo_solver(world.config, trpo_config)
    from birl.inference.trpo import TRPOConfig, TRPOSolver

    return TRPOSolver(world.simulator, config=TRPOConfig() if trpo_config is None else trpo_config)


@functools.lru_cache(maxsize=8)
def _thesis_trpo_solver(world_config, trpo_config):
    from birl.inference.trpo import TRPOConfig, TRPOSolver

    simulator = functools.partial(simulate, world_config)
    return TRPOSolver(simulator, config=TRPOConfig() if trpo_config is None else trpo_config)


def _discretised(world, demos, num_directions):
    disc = discretise_angle_problem(world.problem, num_directions=num_directions)
    return disc.problem, disc.demonstrations(demos)


def _gpirl(world, demos, rng_key, config: GPIRLMethodConfig) -> TrialResult:
    start = time.perf_counter()
    problem, disc_demos = _discretised(world, demos, config.num_directions)
    fit = fit_gpirl(
        problem,
        disc_demos,
        rng_key=rng_key,
        num_inducing=config.num_inducing,
        restarts=config.restarts,
        config=config.gpirl,
    )
    return TrialResult(
        method="gpirl",
        reward=fit.reward,
        wall_time=time.perf_counter() - start,
        diagnostics={
            "log_posterior": fit.log_posterior,
            "log_likelihood": fit.log_likelihood,
            "evaluations": fit.num_evaluations,
            "converged": bool(fit.converged),
            "num_inducing": int(fit.inducing_states.shape[0]),
        },
    )


def _maxent(world, demos, rng_key, config: MaxEntMethodConfig) -> TrialResult:
    start = time.perf_counter()
    problem, disc_demos = _discretised(world, demos, config.num_directions)
    fit = fit_maxent(problem, disc_demos, rng_key=rng_key, l2=config.l2, restarts=config.restarts)
    return TrialResult(
        method="maxent",
        reward=fit.reward,
        wall_time=time.perf_counter() - start,
        diagnostics={
            "log_likelihood": fit.log_likelihood,
            "evaluations": fit.num_evaluations,
            "converged": bool(fit.converged),
        },
    )


def _zero(world, demos, rng_key, config: ReferenceConfig) -> TrialResult:
    return TrialResult(method="zero", reward=np.zeros(world.problem.num_states), wall_time=0.0)


def _prior(world, demos, rng_key, config: ReferenceConfig) -> TrialResult:
    start = time.perf_counter()
    dist = reward_prior(world.problem.num_states, prior="uniform", r_max=config.r_max)
    reward = np.asarray(jax.device_get(dist.sample(rng_key)), dtype=np.float64)
    return TrialResult(method="prior", reward=reward, wall_time=time.perf_counter() - start)


# --------------------------------------------------------------------------- registry
@dataclass(frozen=True)
class Method:
    """A registered learner."""

    name: str
    """Its name in the tables and on the command line."""
    run: Callable[..., TrialResult]
    """``run(world, demos, rng_key, config) -> TrialResult``."""
    config: Any
    """The default configuration (a frozen dataclass)."""
    kind: str
    """``"birl"`` (posterior draws), ``"baseline"`` or ``"reference"``."""
    description: str
    """One line for reports."""

    def __call__(self, world, demos, rng_key, config=None) -> TrialResult:
        config = self.config if config is None else config
        if type(config) is not type(self.config):
            raise TypeError(
                f"method {self.name!r} takes a {type(self.config).__name__}; got "
                f"{type(config).__name__}"
            )
        return dataclasses.replace(self.run(world, demos, rng_key, config), method=self.name)


def _trpo_available() -> str | None:
    """``None`` if the TRPO solver imports, else why not."""
    try:
        importlib.import_module("birl.inference.trpo")
    except Exception as err:  # torch missing or broken: the method is simply not offered
        return f"birl.inference.trpo does not import ({type(err).__name__}: {err})"
    return None


def _quick_trpo_config():
    """TRPO settings of the ``birl-trpo`` row: every stale proposal is a warm TRPO solve, so
    the batches and iteration counts are cut (2,000 steps, 60 cold / 8 warm iterations, as
    ``benchmarks/trpo_ile.py``) to keep a trial to a minute; the solver's own defaults are
    5,000 steps, 100 / 10."""
    from birl.inference.trpo_kernel import TRPOConfig

    return TRPOConfig(batch_size=2000, cold_iterations=60, warm_iterations=8)


def _registry():
    methods = {
        "birl-exact": Method(
            "birl-exact",
            _birl,
            BIRLConfig(),
            "birl",
            "PolicyWalk, exact solver, uniform prior on [-1, 1], step 0.1",
        ),
        "birl-converged": Method(
            "birl-converged",
            _birl,
            BIRLConfig(
                adapt_step_size=True,
                redraw_prob=0.5,
                shift_move=True,
                converge=True,
                num_chains=4,
                num_warmup=5000,
                num_samples=20000,
                thinning=20,
            ),
            "birl",
            "PolicyWalk, exact solver, uniform prior, adapted step, 4 chains run until "
            "R-hat <= 1.05 and bulk ESS >= 400 (cap 320,000 per chain)",
        ),
    }
    unavailable = {}
    if "gp" in PRIORS:
        methods["birl-gp"] = Method(
            "birl-gp", _birl, BIRLConfig(prior="gp"), "birl", "PolicyWalk, exact solver, GP prior"
        )
    else:
        unavailable["birl-gp"] = f"birl_model has no prior='gp' (birl.models.PRIORS = {PRIORS})"
    why = _trpo_available()
    if why is None:
        methods["birl-trpo"] = Method(
            "birl-trpo",
            _birl,
            BIRLConfig(
                solver="trpo",
                num_chains=2,
                num_warmup=500,
                num_samples=2000,
                thinning=5,
                trpo=_quick_trpo_config(),
            ),
            "birl",
            "PolicyWalk, TRPO solver, uniform prior on [-1, 1], step 0.1",
        )
    else:
        unavailable["birl-trpo"] = why
    methods["birl-nuts"] = Method(
        "birl-nuts",
        _nuts,
        NUTSConfig(),
        "birl",
        "NUTS, implicit derivative of Q*, uniform prior on [-1, 1], 4 chains",
    )
    methods["gpirl"] = Method(
        "gpirl", _gpirl, GPIRLMethodConfig(), "baseline", "GPIRL (Levine et al. 2011), 8 directions"
    )
    methods["maxent"] = Method(
        "maxent",
        _maxent,
        MaxEntMethodConfig(),
        "baseline",
        "MaxEnt IRL (Ziebart 2008), 8 directions",
    )
    methods["zero"] = Method("zero", _zero, ReferenceConfig(), "reference", "the zero reward")
    methods["prior"] = Method(
        "prior", _prior, ReferenceConfig(), "reference", "a reward drawn from the uniform prior"
    )
    return methods, unavailable


METHODS, UNAVAILABLE = _registry()
"""Registered methods by name, and the known methods left out with the reason."""


def available_methods() -> tuple[str, ...]:
    """Names of the registered methods, in table order."""
    return tuple(METHODS)


def get_method(name: str) -> Method:
    """The method registered as ``name``; ``ValueError`` naming the available ones otherwise."""
    if name in METHODS:
        return METHODS[name]
    if name in UNAVAILABLE:
        raise ValueError(
            f"method {name!r} is not available in this installation: {UNAVAILABLE[name]}. "
            f"Available methods: {', '.join(METHODS)}"
        )
    raise ValueError(f"unknown method {name!r}; available methods: {', '.join(METHODS)}")
