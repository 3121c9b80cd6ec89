"""Bellman maths on a lifted MDP, as pure JAX functions.

Notation: ``T`` the (S, K, S) transition tensor, ``π`` a deterministic policy (a candidate
index per state), ``T_π[s, s'] = T[s, π(s), s']``.

    V^π = (I − γ T_π)⁻¹ R                       (policy evaluation)
    Q^π(s, k) = R(s) + γ Σ_s' T[s, k, s'] V^π(s')
    V*(s) = max_k Q*(s, k)                        (value iteration)

Policy iteration switches a state only when its advantage exceeds ``tol``, so ties never
make it cycle; it stops when no state improves (then ``π`` is optimal up to ``tol``). When
the rounding noise of ``V`` exceeds ``tol`` (float32 rewards of order 10³ and more) the
tolerance is widened after a patience, so the loop always ends (:func:`policy_iteration`).
"""

from __future__ import annotations

import warnings
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from birl._validate import check_int
from birl.models.problem import Problem

__all__ = [
    "policy_matrix",
    "policy_evaluation",
    "policy_inverse",
    "policy_iteration",
    "PolicyIterationResult",
    "value_iteration",
    "optimal_q",
    "improvement_tolerance",
]


def improvement_tolerance(dtype) -> float:
    """Advantage below which a switch is not an improvement (float32 vs float64 noise)."""
    return 1e-5 if jnp.finfo(dtype).bits <= 32 else 1e-10


def policy_matrix(problem: Problem, policy):
    """``T_π`` of shape (S, S) for a deterministic ``policy`` of shape (S,)."""
    s = jnp.arange(problem.num_states)
    return problem.transition[s, policy]


def policy_inverse(problem: Problem, policy):
    """``(I − γ T_π)⁻¹`` of shape (S, S).

    Computed as ``inv(Aᵀ)ᵀ`` by LAPACK. Inside a compiled loop that carries the inverse, use
    :func:`policy_inverse_by_blocks` instead: LAPACK's layout constraint then fixes the carried
    array's layout, and XLA converts it with full copies on every iteration.
    """
    n = problem.num_states
    a = jnp.eye(n, dtype=problem.transition.dtype) - problem.gamma * policy_matrix(problem, policy)
    return jnp.linalg.inv(a.T).T


def policy_inverse_by_blocks(problem: Problem, policy, block: int = 32):
    """``(I − γ T_π)⁻¹`` built ``block`` rows at a time (Woodbury), in plain JAX (no LAPACK).

    Starting from ``M = I``, the rows ``J`` of ``A = I − γ T_π`` are put in place together by

        M ← M − (M E_J) (I + D_Jᵀ M E_J)⁻¹ (D_Jᵀ M),    D_Jᵀ = −γ T_π[J],

    one (S × b)·(b × S) matrix product per block (``block=1`` is row-by-row Sherman–Morrison;
    32 rows at a time was 2.5× faster at S = 256 and 1.8× at S = 625). Every intermediate
    matrix (rows of ``A`` over rows of ``I``) is strictly row diagonally dominant
    (``1 − γ T_ss > γ Σ_{s'≠s} T_ss'``), so the small system needs no pivoting
    (:func:`_gauss_jordan`); the accuracy matches LU (≈5e-7 relative in float32 at S = 625).
    The last block ends at row ``S``; rows it shares with the block before contribute
    nothing (their ``d`` is masked to 0).

    It exists for compiled loops: LAPACK's column-major result fixes the layout of a
    loop-carried inverse, and XLA then converts that layout with full copies every iteration
    of the loop around it; with no LAPACK call the inverse stays row-major throughout.
    """
    n, g = problem.num_states, problem.gamma
    b = max(1, min(int(block), n))
    policy = jnp.asarray(policy, jnp.int32)
    dtype = problem.transition.dtype
    num_blocks = -(-n // b)
    offsets = jnp.arange(b)

    def body(i, m):
        start = i * b
        j0 = jnp.minimum(start, n - b)
        rows = j0 + offsets
        fresh = rows >= start  # rows of the previous block are already in place
        d_m = jax.vmap(lambda s: problem.row_difference_dot(s, policy[s], None, m))(rows)
        d_m = jnp.where(fresh[:, None], -g * d_m, 0.0)
        m_e = lax.dynamic_slice(m, (0, j0), (n, b))
        c = jnp.eye(b, dtype=dtype) + lax.dynamic_slice(d_m, (0, j0), (b, b))
        return m - m_e @ _gauss_jordan(c, d_m)

    return lax.fori_loop(0, num_blocks, body, jnp.eye(n, dtype=dtype))


def _gauss_jordan(c, y):
    """``c⁻¹ y`` by Gauss–Jordan elimination without pivoting, in plain JAX.

    For :func:`policy_inverse_by_blocks`: the leading minors of ``c = I + D_Jᵀ M E_J`` are
    ratios of determinants of strictly row diagonally dominant matrices (the rows of the
    block put in place one at a time), so no pivot is 0.
    """
    b = c.shape[0]
    aug = jnp.concatenate([c, y], axis=1)

    def body(t, a):
        row = a[t] / a[t, t]
        a = a - jnp.outer(a[:, t], row)
        return a.at[t].set(row)

    return lax.fori_loop(0, b, body, aug)[:, b:]


def policy_evaluation(problem: Problem, policy, reward):
    """``V^π = (I − γ T_π)⁻¹ R`` by a linear solve, shape (S,)."""
    n = problem.num_states
    a = jnp.eye(n, dtype=problem.transition.dtype) - problem.gamma * policy_matrix(problem, policy)
    return jnp.linalg.solve(a, reward)


class PolicyIterationResult(NamedTuple):
    """The outcome of :func:`policy_iteration` with ``full_output=True``."""

    policy: jax.Array
    """(S,) int32 — the returned policy."""
    value: jax.Array
    """(S,) — ``V^π`` of the returned policy."""
    num_iter: jax.Array
    """Improvement steps taken (evaluations of a policy)."""
    converged: jax.Array
    """Bool: no state improves by more than ``tol`` (``π`` optimal up to ``tol``). False when
    the loop stopped at ``max_iter`` or only once its tolerance had been widened."""
    tol: jax.Array
    """The switching tolerance of the last step: ``tol``, or the widened one."""


def policy_iteration(
    problem: Problem,
    reward,
    policy=None,
    *,
    max_iter: int | None = None,
    tol: float | None = None,
    patience: int | None = None,
    full_output: bool = False,
):
    """Howard's policy iteration, warm-started from ``policy``.

    Each step evaluates ``π`` exactly and switches every state whose advantage exceeds
    ``tol`` to its greedy candidate; the loop ends when no state switches. In exact arithmetic
    this terminates, but in floating point the advantages carry the rounding noise of ``V``
    (≈ ``eps · max|V|``), and once that noise exceeds ``tol`` (e.g. float32 rewards of order
    10³ and above, with ties between candidates) the policy can cycle for ever. So after
    ``patience`` steps without convergence (far more than a solvable problem needs: policy
    iteration converges in a handful of steps, at most about ``S`` on a corridor) the
    tolerance is widened to ``max(tol, 16 · eps · max|V|)`` and doubled on every further
    step. The loop then ends within a few dozen steps, with a policy optimal up to the
    widened tolerance (reported, with ``converged=False``, by ``full_output``). Runs that
    converge within ``patience`` steps are unaffected. ``max_iter`` is a hard cap on top.

    Jit-able: the loop is a ``lax.while_loop``. Called outside ``jax.jit`` it warns
    (:class:`RuntimeWarning`) when the result did not converge.

    Parameters
    ----------
    problem : Problem
    reward : array (S,)
    policy : array (S,) of int, optional
        Starting policy (default: candidate 0 everywhere).
    max_iter : int, optional
        Hard cap on the steps (default ``10·(S + K)``).
    tol : float, optional
        Advantage above which a state switches (default :func:`improvement_tolerance`).
    patience : int, optional
        Steps at ``tol`` before it is widened (default ``S + K``).
    full_output : bool
        Return a :class:`PolicyIterationResult` instead of ``(policy, value, num_iter)``.

    Returns
    -------
    policy : (S,) int32
    value : (S,) float, ``V^π`` of the returned policy
    num_iter : int, number of improvement steps taken

    Examples
    --------
    A constant float32 reward of 10⁶ makes every candidate tie up to rounding noise (≈ 1 at
    ``V = 10⁷``). Whether that noise cycles the plain tolerance depends on the CPU's
    rounding; where it does, the tolerance is widened after ``patience = S + K = 6`` steps
    (``converged`` false, ``tol`` above 1), and either way the loop ends in a few steps:

    >>> import numpy as np
    >>> T = np.random.default_rng(3).dirichlet(np.ones(4), size=(4, 2))
    >>> p = Problem.from_tabular(T.astype(np.float32), gamma=0.9)
    >>> solve = jax.jit(lambda r: policy_iteration(p, r, full_output=True))
    >>> out = solve(np.full(4, 1e6, np.float32))
    >>> int(out.num_iter) < 40, bool(out.converged) or float(out.tol) > 1.0
    (True, True)
    """
    reward = jnp.asarray(reward, dtype=problem.transition.dtype)
    n, k = problem.num_states, problem.num_actions
    if policy is None:
        policy = jnp.zeros(n, dtype=jnp.int32)
    max_iter = 10 * (n + k) if max_iter is None else check_int("max_iter", max_iter)
    patience = n + k if patience is None else check_int("patience", patience)
    base_tol = improvement_tolerance(reward.dtype) if tol is None else float(tol)
    if not base_tol >= 0:
        raise ValueError(f"tol must be a number >= 0; got {tol}")
    eps = float(jnp.finfo(reward.dtype).eps)
    arrays, static = _problem_arrays(problem)
    pol, it, switching, last_tol = _improvement_loop(
        *arrays,
        reward,
        policy.astype(jnp.int32),
        **static,
        max_iter=max_iter,
        patience=patience,
        base_tol=base_tol,
    )
    value = policy_evaluation(problem, pol, reward)
    converged = ~switching & (last_tol <= base_tol)
    if not isinstance(converged, jax.core.Tracer) and not bool(converged):
        warnings.warn(
            f"policy iteration did not converge at tol={base_tol:g} in {int(it)} steps "
            f"(max |V| = {float(jnp.max(jnp.abs(value))):.3g}, {reward.dtype} rounding noise "
            f"≈ {eps * float(jnp.max(jnp.abs(value))):.2g}); the policy is optimal up to "
            f"{float(last_tol):.3g} only. Rescale the reward or solve in float64",
            RuntimeWarning,
            stacklevel=2,
        )
    if full_output:
        return PolicyIterationResult(pol, value, it, converged, last_tol)
    return pol, value, it


def _problem_arrays(problem: Problem):
    """``(arrays, static)`` of the maths of ``problem``, for the module-level compiled loops.

    The arrays enter the loops as traced arguments and the rest as static ones, so one
    compilation serves every problem of a shape (and never a fresh closure per call).
    """
    arrays = (problem.transition, problem.neighbours, problem.local_transition)
    return arrays, {"gamma": float(problem.gamma), "dense": bool(problem._dense)}


@partial(jax.jit, static_argnames=("gamma", "dense", "max_iter", "patience", "base_tol"))
def _improvement_loop(
    transition,
    neighbours,
    local_transition,
    reward,
    policy,
    *,
    gamma,
    dense,
    max_iter,
    patience,
    base_tol,
):
    """The improvement loop of :func:`policy_iteration`: ``(policy, steps, switching, tol)``."""
    problem = Problem._from_arrays(
        transition, neighbours, local_transition, gamma=gamma, dense=dense
    )
    n = reward.shape[0]
    eps = float(jnp.finfo(reward.dtype).eps)
    s = jnp.arange(n)

    def step_tol(v, it):
        # ``it < patience``: the plain tolerance, so converging runs are unchanged.
        widened = jnp.maximum(base_tol, 16.0 * eps * jnp.max(jnp.abs(v)))
        widened = widened * jnp.exp2(jnp.asarray(it - patience, reward.dtype))
        return jnp.where(it < patience, jnp.asarray(base_tol, reward.dtype), widened)

    def improve(carry):
        pol, _, it, _, _ = carry
        v = policy_evaluation(problem, pol, reward)
        q = problem.q_values(reward, v)
        adv = q - q[s, pol][:, None]
        best = jnp.argmax(q, axis=1).astype(jnp.int32)
        t = step_tol(v, it)
        switch = jnp.max(adv, axis=1) > t
        new = jnp.where(switch, best, pol)
        return new, v, it + 1, jnp.any(switch), t

    def cond(carry):
        return carry[3] & (carry[2] < max_iter)

    init = (
        policy,
        jnp.zeros(n, reward.dtype),
        0,
        jnp.array(True),
        jnp.asarray(base_tol, reward.dtype),
    )
    pol, _, it, switching, last_tol = lax.while_loop(cond, improve, init)
    return pol, it, switching, last_tol


def value_iteration(problem: Problem, reward, *, tol: float = 1e-8, max_iter: int = 10_000):
    """Value iteration ``V ← max_k [R + γ T V]`` until the sup-norm change is below ``tol``.

    Returns ``(V*, greedy policy)``.
    """
    reward = jnp.asarray(reward, dtype=problem.transition.dtype)
    arrays, static = _problem_arrays(problem)
    v = _value_iteration_loop(*arrays, reward, **static, tol=float(tol), max_iter=int(max_iter))
    return v, jnp.argmax(problem.q_values(reward, v), axis=1).astype(jnp.int32)


@partial(jax.jit, static_argnames=("gamma", "dense", "tol", "max_iter"))
def _value_iteration_loop(
    transition, neighbours, local_transition, reward, *, gamma, dense, tol, max_iter
):
    problem = Problem._from_arrays(
        transition, neighbours, local_transition, gamma=gamma, dense=dense
    )

    def body(carry):
        v, _, it = carry
        v_new = jnp.max(problem.q_values(reward, v), axis=1)
        return v_new, jnp.max(jnp.abs(v_new - v)), it + 1

    def cond(carry):
        return (carry[1] > tol) & (carry[2] < max_iter)

    v0 = jnp.zeros(problem.num_states, reward.dtype)
    v, _, _ = lax.while_loop(cond, body, (v0, jnp.array(jnp.inf, reward.dtype), 0))
    return v


def optimal_q(problem: Problem, reward):
    """``Q*(s, k; R)`` of shape (S, K), by policy iteration from scratch."""
    pol, v, _ = policy_iteration(problem, reward)
    return problem.q_values(jnp.asarray(reward, v.dtype), v)
