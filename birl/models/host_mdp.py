"""Policy evaluation and policy iteration on the host, in float64 NumPy.

The compiled JAX versions (:mod:`birl.models.mdp`) run inside chains; these run where the
caller is on the host anyway — the TRPO solver's exact critic, the driving fits, the report
metrics — and where float64 and no compilation matter more than speed. One implementation
serves all of them:

* :func:`policy_transition` — ``T_π[s, s'] = T[s, π(s), s']`` for a deterministic policy, or
  ``Σ_k π(k | s) T[s, k, s']`` for a stochastic one;
* :func:`policy_values` — ``V^π = (I − γ T_π)⁻¹ R`` by one dense solve;
* :func:`host_policy_iteration` — Howard's policy iteration from candidate 0 (or a given
  policy), a state switching only when its advantage exceeds ``tol`` (ties keep the current
  candidate, so it cannot cycle), returning ``Q*``, the policy and ``V*``;
* :func:`sparse_policy_iteration` — the same improvement loop with policy evaluation by
  sweeps over each row's nonzero successors instead of a dense solve (for transition tensors
  with few successors per row, the grid worlds');
* :func:`improvement_loop` — that loop itself, with the evaluation, the backup and the
  switching threshold as arguments (the TRPO solver's lifted start uses it with torch's
  solve).

Callers: the car-following and merge fits (``optimal_q_numpy``), the Object-World experts
(``solve_policy``), the report metrics (``policy_value``) and the TRPO solver's critic.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = [
    "HostPolicyIteration",
    "host_policy_iteration",
    "improvement_loop",
    "policy_transition",
    "policy_values",
    "sparse_policy_iteration",
]


def _transition(transition) -> np.ndarray:
    t = np.asarray(transition, dtype=np.float64)
    if t.ndim != 3 or t.shape[0] != t.shape[2]:
        raise ValueError(f"transition must have shape (S, K, S); got {t.shape}")
    return t


def _reward(reward, num_states: int) -> np.ndarray:
    r = np.asarray(reward, dtype=np.float64)
    if r.shape != (num_states,):
        raise ValueError(f"reward must have shape (S,) = ({num_states},); got {r.shape}")
    if not np.all(np.isfinite(r)):
        raise ValueError("reward must be finite; got NaN or infinite entries")
    return r


def _gamma(gamma) -> float:
    if isinstance(gamma, bool) or not isinstance(gamma, int | float | np.floating | np.integer):
        raise TypeError(f"gamma must be a number in [0, 1); got {gamma!r}")
    if not 0.0 <= float(gamma) < 1.0:
        raise ValueError(f"gamma must lie in [0, 1); got {gamma}")
    return float(gamma)


def policy_transition(transition, policy) -> np.ndarray:
    """``T_π`` (S, S) of a deterministic policy (S,) int or a stochastic one (S, K).

    Examples
    --------
    >>> T = np.zeros((2, 2, 2)); T[:, 0, 0] = 1.0; T[:, 1, 1] = 1.0
    >>> policy_transition(T, [1, 0]).tolist()
    [[0.0, 1.0], [1.0, 0.0]]
    >>> policy_transition(T, [[0.5, 0.5], [1.0, 0.0]]).tolist()
    [[0.5, 0.5], [1.0, 0.0]]
    """
    t = _transition(transition)
    n, k, _ = t.shape
    pol = np.asarray(policy)
    if pol.shape == (n,) and pol.dtype.kind in "iu":
        if np.any((pol < 0) | (pol >= k)):
            raise ValueError(f"policy entries must be candidate indices in [0, {k}); got {pol}")
        return t[np.arange(n), pol]
    if pol.shape == (n, k) and pol.dtype.kind == "f":
        if np.any(pol < 0) or not np.allclose(pol.sum(1), 1.0, atol=1e-6):
            raise ValueError("a stochastic policy's rows must be probabilities summing to 1")
        return np.einsum("sk,skt->st", pol, t)
    raise ValueError(
        f"policy must have shape (S,) = ({n},) of ints (candidate indices) or (S, K) = "
        f"({n}, {k}) of floats (probabilities); got shape {pol.shape}, dtype {pol.dtype}"
    )


def policy_values(transition, gamma, reward, policy) -> np.ndarray:
    """``V^π = (I − γ T_π)⁻¹ R`` (S,) in float64.

    Examples
    --------
    >>> T = np.zeros((2, 2, 2)); T[:, 0, 0] = 1.0; T[:, 1, 1] = 1.0
    >>> policy_values(T, 0.5, [0.0, 1.0], [1, 1]).tolist()   # V(1) = 1 / (1 − 0.5)
    [1.0, 2.0]
    """
    t_pi = policy_transition(transition, policy)
    n = t_pi.shape[0]
    return np.linalg.solve(np.eye(n) - _gamma(gamma) * t_pi, _reward(reward, n))


class HostPolicyIteration(NamedTuple):
    """``Q*`` (S, K), an optimal policy (S,) int64, ``V*`` (S,) and the iterations taken."""

    q: np.ndarray
    policy: np.ndarray
    value: np.ndarray
    iterations: int


def host_policy_iteration(
    transition, gamma, reward, *, tol: float = 1e-10, max_iter: int = 1000, policy=None
) -> HostPolicyIteration:
    """Howard's policy iteration in float64 from ``policy`` (default: candidate 0 everywhere).

    A state switches to its greedy candidate only when the advantage exceeds ``tol``; the
    loop ends when no state does. ``RuntimeError`` after ``max_iter`` iterations.

    Examples
    --------
    Two states, two candidates (stay, move); only state 1 pays:

    >>> T = np.zeros((2, 2, 2))
    >>> T[0, 0, 0] = T[1, 0, 1] = 1.0     # stay
    >>> T[0, 1, 1] = T[1, 1, 0] = 1.0     # move
    >>> out = host_policy_iteration(T, 0.5, [0.0, 1.0])
    >>> out.policy.tolist(), out.value.tolist()
    ([1, 0], [1.0, 2.0])
    >>> out.q.tolist()                    # Q(s, k) = R(s) + γ V*(next)
    [[0.5, 1.0], [2.0, 1.5]]
    """
    t = _transition(transition)
    g = _gamma(gamma)
    n, k, _ = t.shape
    r = _reward(reward, n)
    pol = np.zeros(n, dtype=np.int64) if policy is None else np.asarray(policy, dtype=np.int64)
    if pol.shape != (n,) or np.any((pol < 0) | (pol >= k)):
        raise ValueError(f"policy must be (S,) = ({n},) candidate indices in [0, {k})")
    rows, eye = np.arange(n), np.eye(n)
    out, converged = improvement_loop(
        lambda p, _: np.linalg.solve(eye - g * t[rows, p], r),
        lambda v: r[:, None] + g * (t @ v),
        lambda v, q: tol,
        pol,
        max_iter=int(max_iter),
    )
    if not converged:
        raise RuntimeError(f"policy iteration did not converge in {max_iter} iterations")
    return out


def sparse_policy_iteration(
    transition, gamma, reward, *, tol: float = 1e-10, eval_tol: float = 1e-12
) -> HostPolicyIteration:
    """Policy iteration in float64 with evaluation by sweeps over the nonzero successors.

    Each row ``T[s, k]`` is cut to its ``B`` largest entries (``B`` the most nonzeros of any
    row, so nothing is lost). Policy evaluation iterates ``V ← R + γ T_π V`` until
    ``‖ΔV‖∞ ≤ eval_tol·(1 − γ)/γ·(1 + max|R|/(1 − γ))``, which puts ``V`` within
    ``eval_tol·(1 + max|R|/(1 − γ))`` of ``V^π = (I − γ T_π)⁻¹ R`` (no dense solve: a
    multi-threaded LAPACK call beside JAX's CPU threads can take ~0.3 s on 2 cores). Then
    ``Q(s, k) = R(s) + γ Σ_s' T[s, k, s'] V(s')`` and a state switches to ``argmax_k Q`` only
    when its advantage exceeds ``tol·(1 + max|V|)``, so ties keep the lower index and the loop
    cannot cycle. It starts from the greedy policy of the value-iteration sweeps that warm up
    ``V`` (stopped at ``‖ΔV‖∞ ≤ 10⁻⁶·(1 + max|R|/(1 − γ))``) and ends when no state improves:
    the fixed point of :func:`host_policy_iteration`. ``RuntimeError`` after
    ``10·(S + K)`` improvements (only an invalid tensor needs that many).

    Examples
    --------
    The two-state example of :func:`host_policy_iteration`:

    >>> T = np.zeros((2, 2, 2))
    >>> T[0, 0, 0] = T[1, 0, 1] = 1.0     # stay
    >>> T[0, 1, 1] = T[1, 1, 0] = 1.0     # move
    >>> out = sparse_policy_iteration(T, 0.5, [0.0, 1.0])
    >>> out.policy.tolist(), out.value.round(9).tolist(), out.q.round(9).tolist()
    ([1, 0], [1.0, 2.0], [[0.5, 1.0], [2.0, 1.5]])
    """
    t = _transition(transition)
    gamma = _gamma(gamma)
    num_states, num_actions = t.shape[:2]
    r = _reward(reward, num_states)
    width = max(int((t > 0).sum(-1).max()), 1)
    succ = np.argsort(-t, axis=-1, kind="stable")[..., :width]  # (S, K, B)
    prob = np.take_along_axis(t, succ, axis=-1)
    s = np.arange(num_states)
    scale = 1.0 + np.abs(r).max() / (1.0 - gamma)
    stop = eval_tol * scale * (1.0 - gamma) / max(gamma, 1e-300)
    max_sweeps = int(np.ceil(np.log(eval_tol / 10) / np.log(max(gamma, 1e-300)))) + 10

    def backup(v):
        return r[:, None] + gamma * (prob * v[succ]).sum(-1)

    def evaluate(policy, v):
        idx, p = succ[s, policy], prob[s, policy]
        for _ in range(max_sweeps):
            v_new = r + gamma * (p * v[idx]).sum(-1)
            if np.abs(v_new - v).max() <= stop:
                return v_new
            v = v_new
        return v

    value = np.zeros(num_states)
    for _ in range(max_sweeps):
        v_new = backup(value).max(axis=1)
        done = np.abs(v_new - value).max() <= 1e-6 * scale
        value = v_new
        if done:
            break
    policy = backup(value).argmax(axis=1).astype(np.int64)
    out, converged = improvement_loop(
        evaluate,
        backup,
        lambda v, q: tol * (1.0 + np.abs(v).max()),
        policy,
        value,
        max_iter=10 * (num_states + num_actions),
    )
    if not converged:
        raise RuntimeError("policy iteration did not converge; the transition tensor is invalid")
    return out


def improvement_loop(evaluate, backup, threshold, policy, value=None, *, max_iter: int):
    """Howard's improvement loop, the one every policy iteration of the kit runs.

    ``value = evaluate(policy, value)``, ``q = backup(value)`` (S, K); the states whose
    advantage ``max_k q − q[s, π(s)]`` exceeds ``threshold(value, q)`` switch to
    ``argmax_k q`` (ties keep the lower index); the loop ends when no state switches.
    :func:`host_policy_iteration` evaluates by a dense solve, :func:`sparse_policy_iteration`
    by sweeps, the TRPO solver's lifted start by torch's solve with a relative threshold.

    Returns ``(HostPolicyIteration, converged)``: after ``max_iter`` evaluations without
    convergence, the last evaluation's ``q`` and ``value`` with the policy after its
    switches, and ``converged=False``.
    """
    rows = np.arange(policy.shape[0])
    q = None
    for it in range(1, max_iter + 1):
        value = evaluate(policy, value)
        q = backup(value)
        switch = q.max(1) - q[rows, policy] > threshold(value, q)
        if not switch.any():
            return HostPolicyIteration(q, policy, value, it), True
        policy = np.where(switch, q.argmax(1), policy)
    return HostPolicyIteration(q, policy, value, max_iter), False
