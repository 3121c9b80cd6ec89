"""GPIRL's MAP fit by L-BFGS with random restarts (Levine et al. 2011; ``gpirlrun.m``).

The objective lives in :mod:`birl.models.gpirl`; the L-BFGS driver, the float64 context and
the compiled value-and-gradient are shared with MaxEnt in :mod:`birl.inference.lbfgs` (see its
docstring for the restart schedule and the threading rule), which re-exports this module's
names.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from birl.inference.lbfgs import (
    _check_count,
    _context,
    _float64_problem,
    _gpirl_value_and_grad,
    _prepare,
    minimize_lbfgs,
)
from birl.models.demonstrations import Demonstrations
from birl.models.gpirl import GPIRLParams, select_inducing_states
from birl.models.problem import Problem

__all__ = ["GPIRLConfig", "GPIRLResult", "fit_gpirl"]


@dataclass(frozen=True, kw_only=True)
class GPIRLConfig:
    """GPIRL's settings; the defaults are the reference's (``gpirldefaultparams.m``)."""

    ard_init: float = 1.0
    """Initial ARD inverse widths ``λ_k``."""
    rbf_init: float = 5.0
    """Initial kernel variance ``β``."""
    noise_var: float = 1e-2
    """The noise term ``ν`` (its initial value when learned)."""
    learn_rbf: bool = True
    """Optimise ``β``."""
    learn_noise: bool = False
    """Optimise ``ν`` (with the prior ``−½ w_ν ν²``)."""
    ard_prior_weight: float = 1.0
    """``w_λ`` of the sparsity prior ``−w_λ Σ_k log(λ_k + 1)``."""
    noise_prior_weight: float = 1.0
    """``w_ν`` of the noise prior (used only when ``learn_noise``)."""
    restart_tol: float = 10.0
    """Loose gradient L1-norm tolerance of the restart runs (``restart_tolerance``)."""
    tol: float = 1e-5
    """Gradient L1-norm tolerance of the final run (minFunc's ``TolFun``)."""
    ftol: float = 1e-11
    """Relative-decrease tolerance of every run (see :func:`minimize_lbfgs`)."""
    max_iter: int = 2000
    """Iteration cap per run."""

    def __post_init__(self):
        for name in ("ard_init", "rbf_init", "noise_var", "restart_tol", "tol", "ftol"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"GPIRLConfig.{name} must be a positive number; got {v}")
        for name in ("ard_prior_weight", "noise_prior_weight"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"GPIRLConfig.{name} must be a number >= 0; got {v}")
        _check_count("GPIRLConfig.max_iter", self.max_iter, 1)


class GPIRLResult(NamedTuple):
    """A GPIRL fit (the MAP point)."""

    reward: np.ndarray
    """(S,) — ``r = K_fu K_uu⁻¹ u``."""
    u: np.ndarray
    """(m,) — reward values at the inducing states."""
    hyperparameters: dict
    """``inv_widths`` (F,) ``λ``, ``rbf_var`` ``β``, ``noise_var`` ``ν``."""
    inducing_states: np.ndarray
    """(m,) — the inducing states (demonstrated states padded at random)."""
    log_posterior: float
    """The maximised log posterior."""
    log_likelihood: float
    """Its MaxEnt likelihood term."""
    restart_log_posteriors: np.ndarray
    """(restarts + 1,) — what each random start and the hyperparameter reset reached."""
    num_evaluations: int
    """Objective evaluations over all runs."""
    converged: bool
    """Whether the final run met its tolerance."""
    wall_time: float
    """Seconds for the whole fit (compilation included)."""


def fit_gpirl(
    problem: Problem,
    demos: Demonstrations,
    features=None,
    *,
    rng_key,
    num_inducing: int = 64,
    restarts: int = 5,
    config: GPIRLConfig | None = None,
    x64: bool = True,
) -> GPIRLResult:
    """GPIRL (Levine, Popović & Koltun 2011): MAP of ``u`` and the kernel hyperparameters.

    Parameters
    ----------
    problem : Problem
        Discrete-action problem (for an angle action use
        :func:`birl.models.gpirl.discretise_angle_problem` first).
    demos : Demonstrations
        Integer actions.
    features : array (S, F), optional
        State features (discrete indicators or continuous values); default
        ``problem.features``.
    rng_key : jax.Array
        Key for the inducing-point padding and the random starts.
    num_inducing : int
        Inducing states: every demonstrated state, padded at random to this many (the
        reference's ``'examplesplus'``, 64).
    restarts : int
        Random starts of ``u`` (the reference's ``initial_rewards``, 5).
    config : GPIRLConfig, optional
        Kernel initialisation, priors, tolerances.
    x64 : bool
        Fit in float64.

    Returns
    -------
    GPIRLResult

    Examples
    --------
    >>> import jax, numpy as np
    >>> from birl.models import Demonstrations, Problem
    >>> T = np.zeros((3, 2, 3)); T[:, 0, 0] = 1.0; T[:, 1, 2] = 1.0
    >>> p = Problem.from_tabular(T, gamma=0.9, features=np.array([[0.0], [1.0], [2.0]]))
    >>> d = Demonstrations(states=np.array([0, 1, 2, 2]), actions=np.array([1, 1, 1, 1]))
    >>> fit = fit_gpirl(p, d, rng_key=jax.random.key(0), restarts=1)
    >>> bool(fit.reward[2] > fit.reward[0]), fit.inducing_states.tolist()
    (True, [0, 1, 2])
    """
    start = time.perf_counter()
    config = GPIRLConfig() if config is None else config
    if not isinstance(config, GPIRLConfig):
        raise TypeError(f"config must be a GPIRLConfig; got {type(config).__name__}")
    features, counts = _prepare(problem, demos, features, "fit_gpirl")
    restarts = _check_count("restarts", restarts, 1)
    num_inducing = _check_count("num_inducing", num_inducing, 1)
    key_u, key_starts = jax.random.split(rng_key)
    inducing = select_inducing_states(key_u, demos, problem.num_states, num_inducing)
    with _context(x64):
        prob = _float64_problem(problem, x64)
        dtype = prob.transition.dtype
        x = jnp.asarray(features, dtype)
        mu = jnp.asarray(counts, dtype)
        init = GPIRLParams(
            u=jnp.zeros(inducing.shape[0], dtype),
            log_inv_widths=jnp.full(x.shape[1], np.log(config.ard_init), dtype),
            log_rbf_var=jnp.asarray(np.log(config.rbf_init), dtype),
            log_noise_var=jnp.asarray(np.log(config.noise_var), dtype),
        )
        free_names = ["u", "log_inv_widths"]
        free_names += ["log_rbf_var"] * config.learn_rbf + ["log_noise_var"] * config.learn_noise
        noise_w = config.noise_prior_weight if config.learn_noise else None

        arrays, static = prob._arrays()
        idx = jnp.asarray(inducing, jnp.int32)

        def full(free):
            return init._replace(**free)

        def vg(free):
            return _gpirl_value_and_grad(
                free,
                init,
                arrays,
                mu,
                x,
                idx,
                ard_prior_weight=float(config.ard_prior_weight),
                noise_prior_weight=None if noise_w is None else float(noise_w),
                **static,
            )

        def free_of(params: GPIRLParams):
            return {name: getattr(params, name) for name in free_names}

        def run(params, tol):
            return minimize_lbfgs(
                vg,
                free_of(params),
                tol=tol,
                ftol=config.ftol,
                max_iter=config.max_iter,
                has_aux=True,
            )

        runs = []
        for i, k in enumerate(jax.random.split(key_starts, restarts)):
            r = jax.random.uniform(k, (prob.num_states,), dtype)
            if i == 0:
                r = r - jnp.mean(r)
            runs.append(run(init._replace(u=r[jnp.asarray(inducing)]), config.restart_tol))
        best = min(runs, key=lambda r: r.value)
        reset = run(init._replace(u=jnp.asarray(best.params["u"], dtype)), config.restart_tol)
        runs.append(reset)
        best = min(runs, key=lambda r: r.value)
        final = run(full(jax.tree_util.tree_map(jnp.asarray, best.params)), config.tol)
        if final.value > best.value:  # never worse than the best restart
            final = best._replace(converged=final.converged)
        params = full(jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), final.params))
        (_, t), _ = vg(free_of(params))
        inv_widths = np.exp(np.minimum(np.asarray(params.log_inv_widths), 230.0))
        result = GPIRLResult(
            reward=np.asarray(t.reward, dtype=np.float64),
            u=np.asarray(params.u, dtype=np.float64),
            hyperparameters={
                "inv_widths": inv_widths,
                "rbf_var": float(np.exp(params.log_rbf_var)),
                "noise_var": float(np.exp(params.log_noise_var)),
            },
            inducing_states=inducing,
            log_posterior=float(t.log_posterior),
            log_likelihood=float(t.log_likelihood),
            restart_log_posteriors=np.array([-r.value for r in runs]),
            num_evaluations=sum(r.num_fun for r in runs) + final.num_fun,
            converged=final.converged,
            wall_time=time.perf_counter() - start,
        )
    return result
