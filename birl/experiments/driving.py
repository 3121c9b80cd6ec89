"""BIRL fitted to a driving problem: the chains and the policy they imply.

Shared by the car-following (:mod:`birl.experiments.carfollowing`) and merge
(:mod:`birl.experiments.highway`) drivers: :func:`fit_birl` runs PolicyWalk with the exact
solver through :func:`birl.experiments.run_until_converged` (≥ 4 chains from over-dispersed
starts, extended until every state's rank-normalised R-hat ≤ ``rhat_max`` and bulk ESS ≥
``ess_min`` or a cap), or NUTS (``sampler="nuts"``: :func:`birl.inference.run_nuts`,
extended in the same way, judged on the centred reward), then solves the MDP for the posterior-mean
reward ``R̄`` and for each of a thinned set of posterior draws, giving three action maps
(:data:`BIRL_METHODS`):

* ``"boltzmann"``: ``Σ_k softmax_k(αQ*(s, ·; R̄)) μ_k``, the mean of the learned policy's
  candidate distribution at the posterior mean;
* ``"optimal"``: ``μ_{π(s)}``, ``π(s) = argmax_k Q*(s, k; R̄)``;
* ``"predictive"``: the posterior predictive mean action
  ``E_{R | D}[Σ_k softmax_k(αQ*(s, ·; R)) μ_k]``, averaged over the thinned draws.

The domains (:mod:`birl.domains`) hold the problems and simulators; this room runs chains and
may import :mod:`birl.inference` and :mod:`birl.experiments`, never :mod:`birl.reports` at
module level.
"""

from __future__ import annotations

import dataclasses
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from birl._validate import check_int
from birl.domains.carfollowing import optimal_q_numpy
from birl.experiments.method_configs import BIRLConfig
from birl.models import Demonstrations, Problem

__all__ = [
    "BIRL_METHODS",
    "BIRLFit",
    "DrivingBIRLConfig",
    "checkpointed_fit",
    "fit_birl",
    "policy_actions",
    "thinning_for",
]

BIRL_METHODS = {
    "boltzmann": "BIRL (Boltzmann mean)",
    "optimal": "BIRL (optimal candidate)",
    "predictive": "BIRL (posterior predictive)",
}
"""Names of the ways a learned policy drives (:meth:`BIRLFit.actions`)."""


@dataclass(frozen=True, kw_only=True)
class DrivingBIRLConfig(BIRLConfig):
    """The package's :class:`~birl.experiments.BIRLConfig` with a driving fit's defaults.

    One configuration class for BIRL: a driving fit (ExactSolver; uniform or GP prior) by
    PolicyWalk runs until converged (:func:`birl.inference.run_until_converged`, rounds
    doubling from ``num_samples`` to ``max_samples``) with the adapted step, the redraw and
    the shift moves by default; ``sampler="nuts"`` runs NUTS instead (the ``nuts_*`` fields).
    It adds the exact solver's switch budget, the number of draws the posterior predictive
    policy averages over and the progress bar. ``solver``, ``transition`` and
    ``converge`` must keep their values (``"exact"``, ``"exact"``, ``True``).
    """

    num_warmup: int = 1000
    """Warm-up iterations per chain (the lattice step adapts, then is frozen)."""
    num_samples: int = 4000
    """Iterations per chain of the first round (a multiple of ``thinning``, ≥ 4 draws)."""
    max_samples: int = 16000
    """Cap on the iterations per chain after warm-up (rounds double until it)."""
    num_chains: int = 4
    thinning: int = 10
    alpha: float = 10.0
    """The expert's rationality α."""
    step_size: float = 0.05
    """Initial lattice step δ."""
    prior: str = "uniform"
    """``"uniform"`` on ``[−r_max, r_max]^S``, or ``"gp"``: a Gaussian-process prior over the
    problem's state features with the heuristic hyperparameters
    (:func:`birl.models.gp_prior.fit_gp_hyperparameters`: median length scales,
    ``σ_f = r_max / 2``, per-state variance at least δ²), which ties neighbouring bins."""
    adapt_step_size: Any = True
    redraw_prob: float = 0.5
    shift_move: bool = True
    converge: bool = True
    max_switches: int = 128
    """:class:`~birl.inference.ExactSolver`'s greedy switches held as a low-rank correction
    before a re-solve folds them into the inverse."""
    predictive_draws: int = 100
    """Posterior draws (evenly spaced over all chains) the predictive policy averages; 0: none."""
    sampler: str = "policywalk"
    """``"policywalk"``: the adapted PolicyWalk run until converged (the fields above);
    ``"nuts"``: numpyro's NUTS on the continuous posterior (:func:`birl.inference.run_nuts`,
    the implicit derivative of ``Q*``): ``num_chains`` chains from over-dispersed starts,
    ``nuts_warmup`` warm-up and ``nuts_samples`` draws per chain, then extended from where
    they stopped (doubling the draws, the adapted step and mass kept) until converged or
    ``nuts_max_samples`` (the fields ``num_warmup`` … ``max_samples`` and the lattice
    settings are PolicyWalk's). Its convergence is judged on the **centred** reward
    ``R − mean_s R``:
    ``Q*(R + c) = Q*(R) + c/(1 − γ)``, so the likelihood, and every policy a fit drives, does
    not depend on the constant ``c``, which only the prior pins; NUTS explores that direction
    slowly under a GP prior (its raw R-hat stays large) while everything the data identify
    has mixed. The raw worst R-hat is kept in ``convergence["rhat_max_raw"]``."""
    nuts_warmup: int = 300
    """NUTS warm-up iterations per chain (step size and diagonal mass adapted)."""
    nuts_samples: int = 400
    """NUTS draws per chain of the first round."""
    nuts_max_samples: int = 1600
    """Cap on the NUTS draws per chain (rounds double until it)."""
    max_tree_depth: int = 7
    """NUTS's tree depth cap (at most 2⁷ − 1 leapfrog steps a draw)."""
    target_accept_prob: float = 0.8
    """NUTS's dual-averaging target."""
    dense_mass: bool = False
    """NUTS adapts a dense (``True``) or a diagonal mass matrix in warm-up."""
    nuts_mass: str = "adapted"
    """``"adapted"``: the mass matrix adapted in warm-up (``dense_mass``), chains from
    uniform starts; ``"laplace"`` (GP prior only): the fixed dense mass ``H⁻¹`` of the
    Laplace approximation at the MAP reward and chains from its over-dispersed draws
    (:mod:`birl.inference.laplace`; the warm-up adapts the step size only). The same
    posterior, whitened: on the 625-state merge NUTS's adapted diagonal mass ran at its
    tree-depth cap (95–127 leapfrog steps a draw) and the Laplace mass at 31."""
    nuts_chain_method: str = "parallel"
    """``"parallel"``: the NUTS chains run as many at once as there are cores (threads);
    ``"sequential"``: one after the other (:func:`birl.inference.run_nuts`; the same draws).
    A cross-validation over worker processes runs its folds' chains sequentially."""
    progress: bool = True
    """A progress bar on stderr while the chains run."""

    def __post_init__(self):
        for name, must in (("solver", "exact"), ("transition", "exact"), ("converge", True)):
            if getattr(self, name) != must:
                raise ValueError(
                    f"a driving fit runs the exact solver on its own transition model until "
                    f"converged: DrivingBIRLConfig.{name} must be {must!r}; got "
                    f"{getattr(self, name)!r}"
                )
        for name in ("num_samples", "max_samples", "thinning"):
            check_int(name, getattr(self, name))
        check_int("num_chains", self.num_chains, 2)  # R-hat needs two chains
        if self.num_samples % self.thinning or self.num_samples // self.thinning < 4:
            raise ValueError(
                f"num_samples ({self.num_samples}) must be a multiple of thinning "
                f"({self.thinning}) giving >= 4 draws per chain"
            )
        if self.max_samples < self.num_samples:
            raise ValueError(
                f"max_samples ({self.max_samples}) must be >= num_samples ({self.num_samples})"
            )
        if self.prior not in ("uniform", "gp"):
            raise ValueError(f"prior must be 'uniform' or 'gp'; got {self.prior!r}")
        check_int("predictive_draws", self.predictive_draws, 0)
        if self.sampler not in ("policywalk", "nuts"):
            raise ValueError(f"sampler must be 'policywalk' or 'nuts'; got {self.sampler!r}")
        check_int("nuts_warmup", self.nuts_warmup, 0)
        check_int("nuts_samples", self.nuts_samples, 4)
        check_int("nuts_max_samples", self.nuts_max_samples, 4)
        if self.nuts_max_samples < self.nuts_samples:
            raise ValueError(
                f"nuts_max_samples ({self.nuts_max_samples}) must be >= nuts_samples "
                f"({self.nuts_samples})"
            )
        check_int("max_tree_depth", self.max_tree_depth, 1)
        if self.nuts_chain_method not in ("parallel", "sequential"):
            raise ValueError(
                "nuts_chain_method must be 'parallel' or 'sequential'; got "
                f"{self.nuts_chain_method!r}"
            )
        if self.nuts_mass not in ("adapted", "laplace"):
            raise ValueError(f"nuts_mass must be 'adapted' or 'laplace'; got {self.nuts_mass!r}")
        if self.nuts_mass == "laplace" and self.prior != "gp":
            raise ValueError(
                "nuts_mass='laplace' needs prior='gp' (the Laplace approximation lives on all "
                f"of R^S, not the uniform prior's box); got prior={self.prior!r}"
            )
        if not 0.0 < self.target_accept_prob < 1.0:
            raise ValueError(
                f"target_accept_prob must be in (0, 1); got {self.target_accept_prob!r}"
            )
        super().__post_init__()


def thinning_for(num_samples: int, most: int = 10) -> int:
    """The largest thinning ``≤ most`` that divides ``num_samples`` and keeps ≥ 4 draws.

    >>> thinning_for(1000), thinning_for(30), thinning_for(10)
    (10, 6, 2)
    """
    n = int(num_samples)
    if n < 4:
        raise ValueError(f"num_samples must be >= 4 (4 draws per chain); got {num_samples}")
    return max(t for t in range(1, int(most) + 1) if n % t == 0 and n // t >= 4)


def policy_actions(transition, gamma: float, reward, means, alpha: float, policy=None):
    """``(Q* (S, K), optimal candidate (S,), Boltzmann mean action (S,))`` of one reward
    (policy iteration started from ``policy``, default candidate 0)."""
    q = optimal_q_numpy(transition, gamma, reward, policy=policy)
    z = alpha * (q - q.max(1, keepdims=True))
    p = np.exp(z) / np.exp(z).sum(1, keepdims=True)
    return q, q.argmax(1), p @ np.asarray(means, dtype=float)


@dataclass(frozen=True, eq=False)
class BIRLFit:
    """A PolicyWalk posterior, its convergence and the policies it implies."""

    draws: np.ndarray
    """(chain, draw, S) recorded reward draws."""
    reward_mean: np.ndarray
    """(S,) posterior mean."""
    reward_std: np.ndarray
    """(S,) posterior standard deviation."""
    q: np.ndarray
    """(S, K) ``Q*`` for the posterior-mean reward."""
    policy: np.ndarray
    """(S,) optimal candidate for the posterior-mean reward."""
    action: np.ndarray
    """(S,) ``μ_{π(s)}``: the mean of that candidate."""
    boltzmann_action: np.ndarray
    """(S,) ``Σ_k softmax_k(α Q*(s, ·)) μ_k``."""
    sample_stats: dict
    """Recorded kernel fields, arrays (chain, draw)."""
    wall_s: float
    """Sampling wall time, compile included (s)."""
    alpha: float
    predictive_action: np.ndarray | None = None
    """(S,) posterior predictive mean action (``None``: not computed)."""
    convergence: dict | None = None
    """``converged``, ``rhat_max``, ``ess_bulk_min``, ``rhat_threshold``, ``ess_threshold``,
    ``num_samples`` (iterations per chain), ``num_chains``, ``detail`` (a sentence)."""
    acceptance_rate: float = float("nan")
    """Mean MH acceptance probability over all iterations and chains."""
    solver_calls: int = 0
    """Re-solves over all chains."""
    nuts_run: Any = None
    """A NUTS fit that stopped unconverged keeps its chains
    (:class:`~birl.inference.nuts_converge.ConvergedNUTSRun`, last states included), so that
    ``fit_birl(..., resume=fit)`` under a larger cap extends them; ``None`` otherwise."""

    def actions(self, kind: str = "boltzmann") -> np.ndarray:
        """Action per state (S,) of one of :data:`BIRL_METHODS`."""
        if kind not in BIRL_METHODS:
            raise ValueError(f"kind must be one of {tuple(BIRL_METHODS)}; got {kind!r}")
        if kind == "predictive":
            if self.predictive_action is None:
                raise ValueError("this fit has no posterior predictive policy (predictive_draws=0)")
            return self.predictive_action
        return self.boltzmann_action if kind == "boltzmann" else self.action

    @property
    def kinds(self) -> tuple[str, ...]:
        """The action maps this fit has."""
        return tuple(
            k for k in BIRL_METHODS if k != "predictive" or self.predictive_action is not None
        )

    def inference_data(self, demos: Demonstrations | None = None):
        """ArviZ object of the run (:func:`birl.reports.to_inference_data`)."""
        from birl.reports import to_inference_data

        return to_inference_data({"reward": self.draws}, sample_stats=self.sample_stats,
                                 demos=demos)  # fmt: skip


class _Progress:
    """A tqdm bar on stderr over the iterations per chain, advanced at every check."""

    def __init__(self, config: DrivingBIRLConfig, label: str):
        self.bar = None
        if config.progress:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=config.max_samples, desc=f"{label} (iterations per chain)",
                            unit="it", file=sys.stderr, leave=False,
                            dynamic_ncols=True)  # fmt: skip

    def __call__(self, done: int, summary) -> None:
        if self.bar is not None:
            self.bar.update(done - self.bar.n)
            self.bar.set_postfix_str(
                f"R-hat {summary.rhat_max:.3g}, ESS {summary.ess_bulk_min:.0f}", refresh=True
            )

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def fit_birl(
    problem: Problem,
    demos: Demonstrations,
    rng_key,
    *,
    config: DrivingBIRLConfig | None = None,
    label: str = "BIRL chains",
    resume: BIRLFit | None = None,
) -> BIRLFit:
    """BIRL by PolicyWalk with the exact solver run until converged, or by NUTS
    (``config.sampler="nuts"``, extended until converged as judged on the centred reward,
    see :class:`DrivingBIRLConfig`); deterministic per key.

    Parameters
    ----------
    problem : Problem
        A continuous-action lifted MDP (S states, K candidates).
    demos : Demonstrations
    rng_key : jax PRNG key
        Chain ``c`` starts from ``jax.random.split(rng_key, num_chains)[c]``.
    config : DrivingBIRLConfig, optional
    label : str
        The progress bar's label.
    resume : BIRLFit, optional
        A NUTS fit of the same inputs that stopped unconverged at a smaller cap
        (``nuts_run`` set): its chains go on from where they stopped, and the result is
        the one a single call with this ``config`` gives (its wall time included).

    Returns
    -------
    BIRLFit
        Draws (chain, draw, S), ``R̄`` and its std, ``Q*(·, ·; R̄)`` (S, K), the optimal
        candidates, the action maps (:meth:`BIRLFit.actions`), the convergence verdict. A
        :class:`~birl.experiments.NotConvergedWarning` names the worst R-hat and ESS when the
        cap stopped the chains.
    """
    import jax

    from birl.inference import ExactSolver
    from birl.inference.converge import NotConvergedWarning, run_until_converged
    from birl.models import birl_model

    config = DrivingBIRLConfig() if config is None else config
    if not problem.is_continuous:
        raise ValueError("fit_birl needs a continuous-action problem (candidate means)")
    prior_kwargs, model_problem = {}, problem.replace(features=None, info={})
    if config.prior == "gp":
        from birl.models.gp_prior import fit_gp_hyperparameters

        if problem.features is None:
            raise ValueError("prior='gp' needs a problem with state features (S, F)")
        prior_kwargs["gp"] = fit_gp_hyperparameters(
            np.asarray(problem.features), r_max=config.r_max, min_jitter=config.step_size**2
        )
        model_problem = problem.replace(info={})
    if config.sampler == "nuts":
        from birl.experiments.driving_nuts import fit_nuts

        before = None if resume is None else resume.nuts_run
        if resume is not None and before is None:
            raise ValueError("resume= needs a NUTS fit that stopped unconverged (nuts_run set)")
        *parts, out = fit_nuts(model_problem, demos, rng_key, config, label,
                               prior_kwargs.get("gp"), resume=before)  # fmt: skip
        fit = _finish(problem, config, *parts)
        return dataclasses.replace(
            fit, wall_s=fit.wall_s + (0.0 if resume is None else resume.wall_s),
            nuts_run=None if out.converged else out,
        )  # fmt: skip
    if resume is not None:
        raise ValueError("resume= continues NUTS fits only (config.sampler='nuts')")
    bar = _Progress(config, label)
    t0 = time.perf_counter()
    try:
        out = run_until_converged(
            birl_model,
            model_problem,
            demos,
            rng_key=rng_key,
            num_warmup=config.num_warmup,
            num_samples=config.num_samples,
            max_samples=config.max_samples,
            num_chains=config.num_chains,
            thinning=config.thinning,
            rhat_max=config.rhat_max,
            ess_min=config.ess_min,
            step_size=config.step_size,
            adapt_step_size=config.adapt_step_size,
            redraw_prob=config.redraw_prob,
            shift_move=config.shift_move,
            solver=ExactSolver(max_switches=config.max_switches),
            warn=False,
            callback=bar,
            prior=config.prior,
            r_max=config.r_max,
            alpha=config.alpha,
            **prior_kwargs,
        )
    finally:
        bar.close()
    draws = np.asarray(jax.block_until_ready(out.run.reward))
    wall = time.perf_counter() - t0
    s = out.summary
    detail = (
        f"{config.num_chains} chains × {out.num_samples} iterations after {config.num_warmup} "
        f"warm-up (every {config.thinning}th kept); stopped by "
        f"{'convergence' if out.converged else 'the cap max_samples=' + str(config.max_samples)}"
    )
    convergence = s.record(num_samples=int(out.num_samples), num_chains=int(config.num_chains),
                           detail=detail)  # fmt: skip
    if not out.converged:
        warnings.warn(
            f"{label}: PolicyWalk posterior {s.message()} after {out.num_samples} iterations per "
            f"chain (max_samples={config.max_samples}); the BIRL figures are not a converged "
            "posterior",
            NotConvergedWarning,
            stacklevel=2,
        )
    stats = {k: np.asarray(v) for k, v in out.run.sample_stats.items()}
    accept = float(np.mean(out.run.acceptance_rate))
    return _finish(problem, config, draws, stats, wall, convergence, accept,
                   int(np.sum(out.run.num_solver_calls)))  # fmt: skip


def _finish(problem: Problem, config: DrivingBIRLConfig, draws, stats, wall, convergence,
            acceptance_rate, solver_calls) -> BIRLFit:  # fmt: skip
    """The policies a posterior's draws imply (:func:`fit_birl`'s last part)."""
    t = np.asarray(problem.transition, float)
    means = np.asarray(problem.means, dtype=float)
    flat = draws.reshape(-1, draws.shape[-1])
    mean = flat.mean(0)
    q, policy, boltzmann = policy_actions(t, problem.gamma, mean, means, config.alpha)
    predictive = None
    if config.predictive_draws:
        pick = np.unique(np.linspace(0, len(flat) - 1, int(config.predictive_draws)).astype(int))
        predictive = np.mean(
            [
                policy_actions(t, problem.gamma, flat[i], means, config.alpha, policy)[2]
                for i in pick
            ],
            0,
        )
    return BIRLFit(draws=draws, reward_mean=mean, reward_std=flat.std(0), q=q, policy=policy,
                   action=means[policy], boltzmann_action=boltzmann,
                   sample_stats=stats, wall_s=wall, alpha=config.alpha,
                   predictive_action=predictive, convergence=convergence,
                   acceptance_rate=acceptance_rate, solver_calls=solver_calls)  # fmt: skip


def _fit_key(problem, demos, key, config: DrivingBIRLConfig) -> str:
    """A hash of everything :func:`fit_birl`'s result depends on (progress aside)."""
    import hashlib

    import jax

    h = hashlib.sha256()
    arrays = [v for _, v in sorted(vars(problem).items()) if isinstance(v, np.ndarray | jax.Array)]
    for x in (*arrays, demos.states, demos.actions, jax.random.key_data(key)):
        x = np.ascontiguousarray(np.asarray(x))
        h.update(f"{x.shape}{x.dtype}".encode() + x.tobytes())
    settings = {f.name: getattr(config, f.name) for f in dataclasses.fields(config)
                if f.name not in _NOT_KEYED}  # fmt: skip
    h.update(repr((problem.gamma, problem.sigma, problem.action_space, settings)).encode())
    return h.hexdigest()[:16]


_NOT_KEYED = ("progress", "max_samples", "nuts_max_samples")
"""Settings a saved fit's key leaves out: the caps are checked on loading instead
(:func:`_fits_cap`), so a fit that converged under one cap is reused under a larger one."""


def _cap(config: DrivingBIRLConfig) -> int:
    return int(config.nuts_max_samples if config.sampler == "nuts" else config.max_samples)


def _fits_cap(fit: BIRLFit, config: DrivingBIRLConfig) -> bool:
    """Whether ``fit`` is what ``config`` would sample: chains extended until converged stop
    at the first check that converges, or at the cap; so a converged fit of ``n`` draws per
    chain is the same under any cap ``≥ n`` (continuation is exact), an unconverged one only
    under its own cap."""
    c = fit.convergence
    if c is None or (config.sampler != "nuts" and not config.converge):
        return True  # fixed-length chains: no cap
    n = int(c["num_samples"])
    return n <= _cap(config) if c["converged"] else n == _cap(config)


def _can_extend(fit: BIRLFit, config: DrivingBIRLConfig) -> bool:
    """Whether an unconverged NUTS ``fit`` can be extended to ``config``'s larger cap."""
    n = int(fit.convergence["num_samples"])
    return config.sampler == "nuts" and fit.nuts_run is not None and n < _cap(config)


def checkpointed_fit(
    folder,
    name: str,
    problem: Problem,
    demos: Demonstrations,
    rng_key,
    *,
    config: DrivingBIRLConfig,
    label: str = "BIRL",
    resume: bool = True,
):
    """:func:`fit_birl`, saved to ``folder/{name}-{key}.pkl`` when it finishes and loaded from
    there by a later call with ``resume`` (the default); ``folder=None`` only fits.

    ``key`` hashes everything the fit depends on: the problem's arrays, γ and action space,
    the demonstrations, ``rng_key`` and ``config`` (``progress`` and the caps on the chains'
    length aside), so a file of other inputs is never loaded; a saved fit that converged
    within the cap is loaded, one that stopped unconverged only under the same cap; under a
    larger cap a NUTS fit's saved chains are extended from where they stopped (``fit_birl(...,
    resume=)``: the result is the uninterrupted fit's when the old cap is on the rounds'
    doubling schedule, ``nuts_samples · 2^k``), a PolicyWalk fit samples again. An
    unreadable file warns and is replaced. The files are this package's own pickles
    (written atomically): never load a folder from an untrusted source.
    """
    import pickle

    if folder is None:
        return fit_birl(problem, demos, rng_key, config=config, label=label)
    from birl.storage import atomic_write

    path = Path(folder) / f"{name}-{_fit_key(problem, demos, rng_key, config)}.pkl"
    extend = None  # a saved fit whose chains go on under this larger cap
    if resume and path.is_file():
        try:
            with open(path, "rb") as f:
                fit = pickle.load(f)
            if isinstance(fit, BIRLFit) and _fits_cap(fit, config):
                if config.progress:
                    print(f"{label}: loaded from {path}", file=sys.stderr, flush=True)
                return fit
            if isinstance(fit, BIRLFit):
                n = int(fit.convergence["num_samples"])
                extend = fit if _can_extend(fit, config) else None
                if config.progress:
                    how = "extending its chains" if extend else "sampling again"
                    print(f"{label}: {path} stopped at its cap of {n} draws per chain, "
                          f"unconverged; {how} with a cap of {_cap(config)}", file=sys.stderr,
                          flush=True)  # fmt: skip
        except (OSError, EOFError, pickle.UnpicklingError, AttributeError) as err:
            print(f"warning: {path}: unreadable checkpoint ({err}); fitting again",
                  file=sys.stderr, flush=True)  # fmt: skip
    fit = fit_birl(problem, demos, rng_key, config=config, label=label, resume=extend)

    def write(tmp):
        with open(tmp, "wb") as f:
            pickle.dump(fit, f, protocol=pickle.HIGHEST_PROTOCOL)

    atomic_write(path, write)
    return fit
