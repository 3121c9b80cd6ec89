"""The TRPO solver's batches in numpy: the vine batch, rollouts and GAE(λ).

:func:`vine_batch` (every state, ``vine_actions`` draws of the policy, the model's one-step
advantages) and :func:`rollouts` (single paths from uniform starts, advantages by
:func:`gae`) are the two batches of :class:`~birl.inference.solvers.trpo_config.TRPOConfig`'s
``sampling``; :func:`~birl.inference.solvers.trpo_solve.trpo_solve` runs them.
"""

from __future__ import annotations

import numpy as np

from birl.inference.solvers.trpo_policy import action_scale

__all__ = ["gae", "rollouts", "vine_batch"]


def gae(deltas: np.ndarray, discount: float, lam: float) -> np.ndarray:
    """GAE(λ) along the last axis: ``Â_t = δ_t + γλ Â_{t+1}``, ``Â_H = 0`` (shape kept)."""
    adv, acc = np.zeros_like(deltas), np.zeros(deltas.shape[:-1])
    for t in range(deltas.shape[-1] - 1, -1, -1):
        acc = deltas[..., t] + discount * lam * acc
        adv[..., t] = acc
    return adv


def vine_batch(problem, simulator, reward, value, mean_u, std_u, config, rng, *, gamma,
               action_rows=None):  # fmt: skip
    """TRPO's vine batch: ``(states, u, advantages)``, each (S·A,), ``A = config.vine_actions``.

    Every state with ``A`` draws ``u ~ N(mean_u[s], std_u²)``; ``Â(s, u) = Q(s, a) −
    mean_{u'} Q(s, a')`` with ``Q(s, a) = R(s) + γ E[V(s') | s, a]``, ``a = wrap(c + w·u)``,
    the expectation from ``action_rows(states, actions) -> (M, S)`` (closed form) or
    ``config.vine_samples`` simulator draws per action; with ``config.state_advantages``
    each state's ``Â`` is divided by its sd (plus a tenth of the mean sd over states).
    """
    space, (c, w) = problem.action_space, action_scale(problem.action_space)
    S, n = problem.num_states, config.vine_actions
    states = np.repeat(np.arange(S), n)
    u = mean_u[states] + std_u * rng.standard_normal(S * n)
    actions = space.wrap(c + w * u)
    if action_rows is not None:
        expected = np.asarray(action_rows(states, actions)) @ value
    else:
        m = config.vine_samples
        nxt = np.asarray(simulator(np.repeat(states, m), np.repeat(actions, m), rng))
        if nxt.shape != (S * n * m,) or nxt.min() < 0 or nxt.max() >= S:
            raise ValueError(
                f"simulator must return next states of shape {(S * n * m,)} in [0, {S}); got "
                f"shape {nxt.shape}, range [{nxt.min()}, {nxt.max()}]"
            )
        expected = value[nxt].reshape(S * n, m).mean(1)
    q = (reward[states] + gamma * expected).reshape(S, n)
    adv = q - q.mean(1, keepdims=True)
    if config.state_advantages:
        sd = adv.std(1, keepdims=True)
        adv = adv / (sd + 0.1 * sd.mean() + 1e-12)
    return states, u, adv.reshape(-1)


def rollouts(problem, simulator, mean_u, std_u, config, rng):
    """TRPO's batch: ``(states, u, next_states)``, each (E, H), ``E = batch_size // horizon``
    rollouts of ``horizon`` steps from uniform random starts, ``u ~ N(mean_u[s], std_u²)``."""
    space, (c, w) = problem.action_space, action_scale(problem.action_space)
    n_env, horizon, S = config.batch_size // config.horizon, config.horizon, problem.num_states
    states, nxt = np.empty((2, n_env, horizon), np.int64)
    us = np.empty((n_env, horizon))
    s = rng.integers(0, S, n_env)
    for t in range(horizon):
        u = mean_u[s] + std_u * rng.standard_normal(n_env)
        s_next = np.asarray(simulator(s, space.wrap(c + w * u), rng))
        if s_next.shape != s.shape or s_next.min() < 0 or s_next.max() >= S:
            raise ValueError(
                f"simulator must return next states of shape {s.shape} in [0, {S}); got shape "
                f"{s_next.shape}, range [{s_next.min()}, {s_next.max()}]"
            )
        states[:, t], us[:, t], nxt[:, t] = s, u, s_next
        s = s_next
    return states, us, nxt
