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
                  (:mod:`birl.inference.converge`); its diagnostics record
                  ``converged``, ``rhat_max``, ``ess_bulk_min``
``birl-mc``       ``birl-converged`` on the thesis pipeline's MDP: grid and random-walk
                  candidates (Alg. 6), transitions counted online from the simulator
                  (Alg. 7/8, :mod:`birl.experiments.online_model`), never the exact tensor
``birl-gp``       the same with ``prior="gp"`` — registered only if
                  :func:`birl.models.birl_model` accepts it (``"gp" in birl.models.PRIORS``)
``birl-trpo``     PolicyWalk on ``Q_TRPO(R)`` with delayed acceptance (the exact lifted
                  posterior screens each proposal; :mod:`birl.experiments.trpo_method`) —
                  registered only if ``birl.inference.solvers.trpo`` imports (it needs torch)
``birl-nuts``     NUTS (:func:`birl.inference.run_nuts_until_converged`, the implicit
                  derivative of ``Q*``), uniform prior on ``[-1, 1]^S``, α as
                  ``birl-exact``, 4 chains until R-hat ≤ 1.01 (see :class:`NUTSConfig`)
``gpirl``         :func:`birl.inference.gpirl_fit.fit_gpirl` on the 8-direction discretisation
                  of the angle (:func:`birl.models.gpirl.discretise_angle_problem`)
``maxent``        :func:`birl.inference.lbfgs.fit_maxent`, same discretisation
``zero``          reference: the zero reward
``prior``         reference: one reward drawn from the uniform prior on ``[-1, 1]^S``
================  =========================================================================

The BIRL learned reward is the posterior mean over all chains and draws. ``birl-exact``,
``birl-gp`` and ``birl-trpo`` run fixed lengths (2 chains; ``birl-exact`` 5,000 warm-up +
10,000 iterations, every 20th recorded) with the fixed lattice step of the first committed
table; their chains often have not mixed (their worst-state R-hat is in each trial's
diagnostics, and the reports mark such cells). ``birl-converged`` and ``birl-mc`` run until
the convergence thresholds hold, and record whether they did; so does ``birl-nuts`` (its
threshold R-hat ≤ 1.01, NUTS's). Speeds are measured in ``benchmarks/``.

``birl-gp`` uses the heuristic GP hyperparameters of each trial's features
(:func:`birl.models.gp_prior.fit_gp_hyperparameters`: median length scales, ``σ_f = r_max / 2``,
per-state variance ``ε ≥ δ²``). ``birl-trpo`` runs 4 chains × (250 + 1,000) delayed-acceptance
iterations at δ = 0.25; every distinct reward that passes the exact screen is a TRPO solve on
the host, and the trial also reports the TRPO policy's own ILE.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import jax
import numpy as np

from birl.domains.objectworld_thesis import ThesisWorld, simulate
from birl.experiments.method_configs import (
    BIRLConfig,
    GPIRLMethodConfig,
    MaxEntMethodConfig,
    NUTSConfig,
    ReferenceConfig,
    TrialResult,
)
from birl.inference.checkpoint import run_policywalk
from birl.inference.gpirl_fit import fit_gpirl
from birl.inference.lbfgs import fit_maxent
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


# --------------------------------------------------------------------------- methods
def _birl(world, demos: Demonstrations, rng_key, config: BIRLConfig) -> TrialResult:
    start = time.perf_counter()
    problem = world.problem
    prior_kwargs, extra = {}, {}
    if config.transition == "monte_carlo":
        from birl.experiments.online_model import monte_carlo_problem

        rng_key, model_key = jax.random.split(rng_key)
        problem, model_info = monte_carlo_problem(
            world, demos, model_key, samples_per_candidate=config.samples_per_candidate
        )
        extra.update(model_info)
    if config.prior == "gp":
        from birl.models.gp_prior import fit_gp_hyperparameters

        # The heuristic hyperparameters (median length scales, σ_f = r_max / 2) with the
        # per-state variance ε ≥ δ² that single-coordinate moves need to mix.
        prior_kwargs["gp"] = fit_gp_hyperparameters(
            problem.features, r_max=config.r_max, min_jitter=config.step_size**2
        )
    if config.solver == "trpo":
        from birl.experiments.trpo_method import trpo_trial

        return trpo_trial(world, demos, rng_key, config, _trpo_solver(world, config.trpo))
    if config.prior != "gp" and config.solver == "exact":
        # The likelihood does not read the features; without them the lifted MDP is the
        # same for every trial of a setting, and so is the compiled chain.
        problem = problem.replace(features=None, info={})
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
        solver=None,
        prior=config.prior,
        r_max=config.r_max,
        alpha=config.alpha,
        **prior_kwargs,
    )
    if config.converge:
        from birl.inference.converge import run_until_converged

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
        extra |= {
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

    4 chains from over-dispersed starts (uniform on ``[−2, 2]`` in the unconstrained space),
    500 warm-up iterations (step size and a diagonal mass matrix adapted), then 500 draws,
    extended from where they stopped (doubling, up to 4,000) until the worst split R-hat is
    ≤ 1.01 and the least bulk ESS ≥ 400 (:func:`birl.inference.run_nuts_until_converged`);
    the diagnostics record which happened. The features are dropped from the lifted MDP, so
    the trials of a setting share one compiled chain (its compilation is in the first trial's
    ``wall_time``).

    The lengths were chosen on training seeds of settings 1 and 5 (root seed 12345, not the
    table's), ``α = 5`` (the changelog gives the figures).
    """
    from birl.inference.nuts_converge import run_nuts_until_converged
    from birl.reports.diagnostics import run_diagnostics

    start = time.perf_counter()
    alpha = METHODS["birl-exact"].config.alpha if config.alpha is None else config.alpha
    problem = world.problem.replace(features=None, info={})
    out = run_nuts_until_converged(
        problem,
        demos,
        rng_key=rng_key,
        num_warmup=config.num_warmup,
        num_samples=config.num_samples,
        max_samples=config.max_samples,
        rhat_max=config.rhat_max,
        ess_min=config.ess_min,
        num_chains=config.num_chains,
        prior=config.prior,
        r_max=config.r_max,
        alpha=alpha,
        target_accept_prob=config.target_accept_prob,
        max_tree_depth=config.max_tree_depth,
        chain_method="sequential",  # the runner's worker processes fill the cores
    )
    run = out.run
    draws = np.asarray(run.reward, dtype=np.float64)
    diag = run_diagnostics({"reward": draws})
    stats = run.sample_stats
    diagnostics = {
        "rhat_max": diag["rhat_max"],
        "ess_bulk_min": diag["ess_bulk_min"],
        "ess_tail_min": diag["ess_tail_min"],
        "converged": bool(out.converged),
        "draws_per_chain": int(out.num_samples),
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
    from birl.inference.solvers.trpo import TRPOConfig, TRPOSolver

    return TRPOSolver(world.simulator, config=TRPOConfig() if trpo_config is None else trpo_config)


@functools.lru_cache(maxsize=8)
def _thesis_trpo_solver(world_config, trpo_config):
    from birl.inference.solvers.trpo import TRPOConfig, TRPOSolver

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
        importlib.import_module("birl.inference.solvers.trpo")
    except Exception as err:  # torch missing or broken: the method is simply not offered
        return f"birl.inference.solvers.trpo does not import ({type(err).__name__}: {err})"
    return None


def _quick_trpo_config():
    """TRPO settings of the ``birl-trpo`` row: the solver's defaults (``resolve="scratch"``:
    ``Q_TRPO(R)`` a function of the reward; the lifted cold start, the vine batch)."""
    from birl.inference.solvers.trpo_config import TRPOConfig

    return TRPOConfig()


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
    methods["birl-mc"] = Method(
        "birl-mc",
        _birl,
        dataclasses.replace(methods["birl-converged"].config, transition="monte_carlo"),
        "birl",
        "birl-converged on the lifted MDP counted online from the simulator over the grid and "
        "random-walk candidates (thesis Alg. 6-8), not the exact tensor",
    )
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
                step_size=0.25,
                num_chains=4,
                num_warmup=250,
                num_samples=1000,
                thinning=1,
                trpo=_quick_trpo_config(),
            ),
            "birl",
            "PolicyWalk on Q_TRPO with delayed acceptance (exact lifted screen), uniform prior "
            "on [-1, 1], step 0.25, 4 chains",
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
