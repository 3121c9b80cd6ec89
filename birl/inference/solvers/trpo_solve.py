"""One TRPO solve of the Gaussian policy for a reward (PyTorch): :func:`trpo_solve`.

The batch (vine or single path), the advantages and the loop of TRPO iterations, with the
cold solve's std floor and the warm solve's early stop; the step itself is
:func:`birl.inference.solvers.trpo_optim.trpo_step`; the batches are
:mod:`birl.inference.solvers.trpo_rollout`'s. See :mod:`birl.inference.solvers.trpo` for the
solver object and :class:`~birl.inference.solvers.trpo_config.TRPOConfig` for the settings.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from birl import require_extra
from birl.inference.solvers.trpo_cache import estimate_rows
from birl.inference.solvers.trpo_config import TRPOConfig
from birl.inference.solvers.trpo_optim import (
    _activation,
    _Critic,
    _diverged,
    _improve,
    _single_thread,
    _solve,
    fit_means,
    init_params,
    lifted_optimal_means,
    torch,
    trpo_step,
)
from birl.inference.solvers.trpo_policy import (
    action_scale,
    mlp_forward,
    num_parameters,
    policy_inputs,
)
from birl.inference.solvers.trpo_rollout import gae, rollouts, vine_batch
from birl.models.problem import Problem

require_extra("the TRPO solver (solver='trpo', method birl-trpo)", ("torch",), "trpo")

__all__ = ["IterationRecord", "TRPOResult", "trpo_solve"]


class IterationRecord(NamedTuple):
    """Diagnostics of one TRPO iteration."""

    iteration: int
    accepted: bool
    """Whether the line search accepted a step."""
    kl: float
    """Mean KL(π_old ‖ π_new) over the batch's states of the accepted step (0 if none)."""
    improvement: float
    """Surrogate gain ``L(θ_new) − L(θ_old)`` of the accepted step."""
    expected_improvement: float
    """``g·(step)``: the gain the linear model predicted for the tried step."""
    backtracks: int
    """Line-search shrinks before acceptance (``max_backtracks`` if rejected)."""
    action_std: float
    """``w·exp(ℓ)`` after the iteration, in action units."""
    mean_value: float
    """Mean over states of the ``V^π`` (or critic) used for the advantages."""
    params_before: np.ndarray | None = None
    """(P,) — with ``record=True``."""
    params_after: np.ndarray | None = None
    """(P,) — with ``record=True``."""
    state_weights: np.ndarray | None = None
    """(S,) — the batch's state frequencies, which weight KL̄, with ``record=True``."""


@dataclass(frozen=True)
class TRPOResult:
    """Outcome of :func:`trpo_solve`."""

    params: np.ndarray
    """(P,) float64 — the final flat parameters."""
    history: tuple[IterationRecord, ...]
    """One record per iteration."""
    seconds: float
    """Wall-clock time of the solve."""

    @property
    def num_accepted(self) -> int:
        return sum(r.accepted for r in self.history)


def _seeds(config: TRPOConfig, seed: int, stream: int):
    ss = np.random.SeedSequence([int(config.seed), int(seed) & 0xFFFFFFFF, stream])
    return np.random.default_rng(ss), int(ss.generate_state(1, np.uint64)[0] >> 1)


def trpo_solve(problem: Problem, simulator, reward, *, config: TRPOConfig, seed: int,
               params=None, iterations=None, record=False, targets=None,
               policy_transition=None) -> TRPOResult:  # fmt: skip
    """Optimise the Gaussian policy for ``reward`` by TRPO on rollouts of ``simulator``.

    Parameters
    ----------
    problem : Problem (continuous)
        Gives the features, action space and discount (``config.discount`` overrides it).
    simulator : callable ``(states, actions, rng) -> next_states``
    reward : array (S,)
    config : TRPOConfig
    seed : int
        Seeds the numpy generator of the rollouts and the torch generator of the
        initialisation (mixed with ``config.seed``).
    params : array (P,), optional
        Warm start; fresh parameters (``config.cold_iterations``) when omitted.
    iterations : int, optional
        Default ``config.warm_iterations`` with ``params``, else ``config.cold_iterations``.
    record : bool
        Keep each iteration's parameters and state weights in the history.
    targets : array (S,), optional
        With ``params``: a policy-improvement step first — the mean is moved, by at most
        ``config.improve_fit_iterations`` minimum-norm Gauss–Newton steps from ``params``, to
        ``targets`` where they are finite and held at its current value elsewhere (NaN
        entries), then the TRPO iterations run (see :func:`_improve` and
        :func:`birl.inference.solvers.trpo_cache.improvement_targets`). A warm solve stops early
        once an iteration gains less than ``config.warm_tol`` in mean ``V^π``.
    policy_transition : callable ``(means (S,), std) -> T_π (S, S)``, optional
        The Gaussian policy's transition in closed form (action units, e.g.
        :func:`birl.inference.solvers.trpo_transition.thesis_policy_transition`): the advantages'
        ``V^π`` is then exact; else ``T_π`` is estimated by ``config.policy_samples``
        simulator draws per state.

    The solve is a deterministic function of ``(problem, reward, config, seed, params,
    targets)``: every random number comes from generators seeded with ``config.seed`` and
    ``seed``, whatever the reward.

    References
    ----------
    Schulman, Levine, Abbeel, Jordan, Moritz (2015), Trust Region Policy Optimization, ICML.
    Schulman, Moritz, Levine, Jordan, Abbeel (2016), High-Dimensional Continuous Control
    Using Generalized Advantage Estimation, ICLR.
    """
    if not isinstance(problem, Problem) or not problem.is_continuous:
        raise ValueError(f"TRPO needs a continuous-action Problem; got {problem!r}")
    start = time.perf_counter()
    r = np.asarray(reward, dtype=float)
    S = problem.num_states
    if r.shape != (S,) or not np.all(np.isfinite(r)):
        bad = int(np.sum(~np.isfinite(r)))
        raise ValueError(
            f"reward must be a finite array of shape ({S},); got shape {r.shape} with {bad} "
            "NaN or infinite entries"
        )
    gamma = problem.gamma if config.discount is None else config.discount
    x = torch.as_tensor(policy_inputs(problem, config), dtype=torch.float64)
    rng, torch_seed = _seeds(config, seed, 0)
    gen = torch.Generator().manual_seed(torch_seed)
    (c, w), space = action_scale(problem.action_space), problem.action_space
    if params is None:
        n_iter = config.cold_iterations if iterations is None else int(iterations)
        log_std = config.init_log_std
        if log_std is None and config.init_policy == "lifted":
            log_std = math.log(problem.sigma / w)
        theta = init_params(x.shape[1], config, gen, log_std)
        log_std0 = float(theta[-1])
        explore = config.explore_fraction * n_iter
        if config.init_policy == "lifted":
            theta = fit_means(theta, x, problem, lifted_optimal_means(problem, r), config)
    else:
        p = np.asarray(params, dtype=float)
        n_params = num_parameters(x.shape[1], config.hidden_sizes)
        if p.shape != (n_params,):
            raise ValueError(f"params must have shape ({n_params},); got {p.shape}")
        if not np.all(np.isfinite(p)):
            raise _diverged("the warm-start parameters are not finite", 0)
        theta = torch.as_tensor(p, dtype=torch.float64).clone()
        n_iter = config.warm_iterations if iterations is None else int(iterations)
        explore = 0.0
        if targets is not None:
            theta = _improve(theta, x, problem, np.asarray(targets, dtype=float), config)
    act, n_mc = _activation(config), config.policy_samples
    critic = _Critic(x, config, gen) if config.advantage == "critic" else None
    # a warm re-solve replays one stream for every iteration's T_π (common random numbers)
    # and stops once an iteration gains less than warm_tol in mean V^π
    early = params is not None and critic is None and config.warm_tol is not None
    crn = np.random.SeedSequence([int(config.seed), int(seed) & 0xFFFFFFFF, 2])
    history, last = [], None

    def policy_value(mean_u, std_u, gen, it):  # exact V^π of the (Monte Carlo) T_π
        if policy_transition is not None:
            t_pi = policy_transition(c + w * mean_u, w * std_u)
        else:
            t_pi = estimate_rows(simulator, space, c + w * mean_u, w * std_u, n_mc, gen)
        v = _solve(np.eye(S) - gamma * t_pi, r)
        if not np.all(np.isfinite(v)):
            raise _diverged("the policy's value V^π is not finite", it)
        return v

    with _single_thread():
        for it in range(n_iter):
            with torch.no_grad():
                mean_u = mlp_forward(theta, x, config.hidden_sizes, act).numpy()
            std_u = float(torch.exp(theta[-1]))
            if early:  # V^π before the rollouts: the stop needs no batch
                v = policy_value(mean_u, std_u, np.random.default_rng(crn), it)
                if last is not None and v.mean() - last[1] < config.warm_tol:
                    theta = theta if v.mean() >= last[1] else last[0]
                    break
                last = (theta, float(v.mean()))
            if config.sampling == "vine" and critic is None:
                if not early:
                    v = policy_value(mean_u, std_u, rng, it)
                states, u, adv = vine_batch(
                    problem, simulator, r, v, mean_u, std_u, config, rng, gamma=gamma,
                    action_rows=getattr(policy_transition, "action_rows", None),
                )  # fmt: skip
            else:
                states, u, nxt = rollouts(problem, simulator, mean_u, std_u, config, rng)
                if critic is not None:
                    if it == 0:  # pre-fit to the first batch's truncated Monte Carlo returns
                        critic.fit(states, gae(r[states], gamma, 1.0))
                    v = critic.values()
                    if not np.all(np.isfinite(v)):
                        raise _diverged("the critic's value is not finite", it)
                elif not early:
                    v = policy_value(mean_u, std_u, rng, it)
                adv = gae(r[states] + gamma * v[nxt] - v[states], gamma, config.gae_lambda)
                if critic is not None:
                    critic.fit(states, adv + v[states])
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)
            before, flat = theta, states.reshape(-1)
            theta, *step = trpo_step(
                theta, x, flat, torch.as_tensor(u.reshape(-1)), torch.as_tensor(adv.reshape(-1)),
                config, iteration=it,
            )  # fmt: skip
            if explore:  # the cold solve's std band (TRPOConfig.explore_fraction)
                left = 1.0 - (it + 1) / explore
                floor = log_std0 + math.log(left) if left > 0 else -math.inf
                ell = min(max(float(theta[-1]), floor), log_std0)
                if ell != float(theta[-1]):
                    theta = theta.clone()
                    theta[-1] = ell
            extra = {}
            if record:
                extra = dict(
                    params_before=before.numpy().copy(),
                    params_after=theta.numpy().copy(),
                    state_weights=np.bincount(flat, minlength=S) / flat.size,
                )
            std_a = float(w * torch.exp(theta[-1]))
            history.append(IterationRecord(it, *step, std_a, float(v.mean()), **extra))
    return TRPOResult(theta.numpy().copy(), tuple(history), time.perf_counter() - start)
