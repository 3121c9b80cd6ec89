"""A differentiable ``Q*(R)`` with an implicit derivative (the potential NUTS needs).

The BIRL log posterior ``log p(R) + Σ_i log softmax(α Q*(s_i, ·; R))[a_i]`` is piecewise
smooth in ``R``: on the set of rewards where one deterministic policy ``π`` is optimal,

    V = (I − γ T_π)⁻¹ R,        Q = R 1ᵀ + γ T V      (T V)[s, k] = Σ_s' T[s, k, s'] V[s'],

is linear in ``R``, and ``Q*`` is continuous across the boundaries (a maximum of linear
functions). Its derivative, which NUTS needs at every leapfrog step, follows from the
implicit-function theorem at the fixed point ``V = max_k Q[·, k]``: for a cotangent ``g`` of
shape (S, K) (``∂L/∂Q``),

    c   = Σ_{s,k} g[s, k] T[s, k, :]                        (the transpose of ``expect``)
    w   = (I − γ T_π)⁻ᵀ (γ c)                               (one adjoint linear solve)
    ∂L/∂R = Σ_k g[:, k] + w.

:func:`differentiable_q` is ``Q*`` with that derivative as a ``jax.custom_vjp``; neither pass
runs policy iteration from scratch or differentiates through a solver's iterations.

* ``solver="iterative"`` (the default): the forward pass is value iteration from
  ``V₀ = R / (1 − γ)`` down to the floating-point floor (relative change 1e-6 in float32,
  1e-12 in float64; about 80–110 sweeps at γ = 0.9), each sweep O(S·K·U) on a sparse problem
  (``U`` the largest number of successors of a state). The adjoint solve is the Neumann
  iteration ``w ← γ c + γ T_πᵀ w``, a contraction since ``T_π`` is row-stochastic, O(S·U) a
  sweep; ``T_πᵀ w`` is a gather through the inverted neighbour table (a scatter-add over
  ``Problem.neighbours`` when that table is traced).
  On a sparse problem whose states have many successors (``S ≤ 32·U``, e.g. the on-ramp
  merge: 625 states, U = 86) ``T_π`` is read as dense rows instead (a gather costs more than
  a dense product there), and the forward pass is modified policy iteration: each full sweep
  is followed by :data:`EVALUATION_SWEEPS` dense sweeps of the greedy policy's evaluation.
  At the merge's 625 states this took the compiled log-likelihood gradient from 43–44 ms to
  27–29 ms.
* ``solver="lu"``: value iteration, then one exact policy evaluation of the greedy policy
  with an LU factorisation of ``I − γ T_π`` (policy-iteration steps follow if the greedy
  policy can still be improved), whose factors solve the adjoint system
  (``lu_solve(…, trans=1)``). Exact to round-off, O(S³).

The iterative solver is the default: its compiled gradient is the fastest of the three at
100–256 states (``benchmarks/ess_nuts.py`` and the changelog give the figures).

**A reference policy** (``reference=``, :func:`reference_evaluation`): where the posterior
sits near one policy ``π̂`` (the optimal policy at the MAP reward, say), the iterative solver
starts from that policy's value instead of a constant. ``reference`` is the (S, S) matrix
``M̂ = (I − γ T_π̂)⁻¹``, factorised once; the forward pass starts at ``V₀ = M̂ R = V^π̂`` and the
adjoint's Neumann iteration at ``w₀ = M̂ᵀ b``, which are exact where ``π̂`` is optimal for
``R``. ``V^π̂`` satisfies ``B V^π̂ ≥ V^π̂`` (``B`` the Bellman optimality operator), so modified
policy iteration still rises monotonically to ``V*``, and both loops keep their stopping
tests: ``Q*`` and its derivative are the same functions of ``R`` (to the tolerance), reached
in fewer sweeps. One (S, S) product each way replaces the sweeps that bring a constant start
to the floating-point floor (see the changelog for the figures at the merge's 625 states).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.scipy.linalg import lu_factor, lu_solve
from jax.scipy.sparse.linalg import bicgstab

from birl.models.mdp import improvement_tolerance
from birl.models.problem import Problem

__all__ = [
    "EVALUATION_SWEEPS",
    "NUTS_SOLVERS",
    "differentiable_q",
    "expect_transpose",
    "reference_evaluation",
]

NUTS_SOLVERS = ("lu", "iterative")
"""The forward/adjoint solvers of :func:`differentiable_q`."""

SWEEPS_PER_CHECK = 4
"""Sweeps of value iteration (and of the adjoint's Neumann iteration) between two convergence
checks on a sparse problem. On CPU a check (a reduction and the loop's condition) costs about
as much as a sparse sweep: checking every 4th sweep took the compiled log-likelihood gradient
from 0.53–0.57 to 0.39–0.45 ms at 256 states (Levine n = 16). A dense problem's sweep is a
matrix product that dwarfs the check (no consistent gain on thesis setting 5), so a dense
problem checks after every sweep, as before, and its draws are unchanged."""


EVALUATION_SWEEPS = 8
"""On a sparse problem with many successors per state (:func:`_dense_policy_rows`), the
forward pass is modified policy iteration: each full Bellman sweep (O(S·K·U), the max over
the K actions) is followed by this many sweeps of the greedy policy's evaluation
``V ← R + γ T_π V`` with ``T_π``'s rows dense (one (S, S) matrix–vector product), each as
much of a contraction as a full sweep. From the pessimistic start ``V₀ = min(R)/(1 − γ)``
(``B V₀ ≥ V₀``) the iterates rise monotonically to ``V*`` (Puterman 1994, §6.5), and the loop
stops on value iteration's test: a full sweep's change (the Bellman residual) below the
tolerance. ``0`` is plain value iteration."""

DENSE_ROWS_PER_SUCCESSOR = 32
"""A sparse problem whose states have many successors (``S ≤ 32·U``, and ``S ≤ 4096``) reads
``T_π`` as dense rows of ``Problem.transition`` in the policy's evaluation and in the adjoint
solve: on the CPU a gather through the neighbour table costs about 4 ns an entry, a dense
product about 0.1 ns a multiply-add. At 625 states with U = 86 (the on-ramp merge) a
``T_πᵀ w`` took 0.24 ms by gather. Problems with few successors (Object-World, U = 5) keep
the gathers, value iteration and their draws."""


def _dense_policy_rows(problem: Problem) -> bool:
    if problem._dense:
        return False
    n, width = problem.neighbours.shape
    return n <= DENSE_ROWS_PER_SUCCESSOR * width and n <= 4096


def _sweeps_per_check(problem: Problem) -> int:
    return 1 if problem._dense else SWEEPS_PER_CHECK


# --------------------------------------------------------------------------- linear algebra
def expect_transpose(problem: Problem, g):
    """``c[t] = Σ_{s,k} g[s, k] T[s, k, t]`` for ``g`` of shape (S, K) → (S,).

    The transpose of :meth:`birl.models.Problem.expect`: a dense contraction, or on a sparse
    problem a scatter-add of ``Σ_k g[s, k] T[s, k, nbr[s, u]]`` onto ``nbr[s, u]``.
    """
    if problem._dense:
        return jnp.einsum("sk,skt->t", g, problem.transition)
    local = jnp.einsum("sk,sku->su", g, problem.local_transition)
    return jnp.zeros(problem.num_states, local.dtype).at[problem.neighbours].add(local)


def _expect(problem: Problem, v):
    """``(T v)[s, k]``, as :meth:`Problem.expect`; on a sparse problem with few successors a
    sum over the ``U`` neighbour slots (one fused elementwise kernel, faster on CPU than a
    batched product there). With many successors (:func:`_dense_policy_rows`) the batched
    product of :meth:`Problem.expect` (one gather of ``V``) is the faster: 177 against 293 µs
    a sweep at the merge's 625 states (K = 15, U = 71)."""
    if problem._dense or _dense_policy_rows(problem):
        return problem.expect(v)
    lt, nbr = problem.local_transition, problem.neighbours
    return sum(lt[:, :, u] * v[nbr[:, u]][:, None] for u in range(nbr.shape[1]))


def _q_values(problem: Problem, reward, v):
    return reward[:, None] + problem.gamma * _expect(problem, v)


def _inverse_neighbours(problem: Problem):
    """For each state ``t``, the flat slots ``s·U + u`` with ``neighbours[s, u] = t`` (padded
    with ``S·U``, a zero slot), so that ``T_πᵀ w`` is a gather; ``None`` if the neighbour
    table is traced."""
    if isinstance(problem.neighbours, jax.core.Tracer):
        return None
    nbr = np.asarray(problem.neighbours)
    n, width = nbr.shape
    flat = nbr.reshape(-1)
    real = np.asarray(problem.local_transition).sum(1).reshape(-1) > 0
    counts = np.bincount(flat[real], minlength=n)
    out = np.full((n, max(int(counts.max()), 1)), n * width, dtype=np.int32)
    fill = np.zeros(n, dtype=np.int64)
    for slot in np.flatnonzero(real):
        t = flat[slot]
        out[t, fill[t]] = slot
        fill[t] += 1
    return out  # numpy: a constant of whatever trace uses it


def _policy_rows(problem: Problem, policy):
    """``T_π`` as (S, S) dense rows, or as (S, U) rows over ``neighbours`` on a sparse problem."""
    s = jnp.arange(problem.num_states)
    if problem._dense or _dense_policy_rows(problem):
        return problem.transition[s, policy]
    return problem.local_transition[s, policy]


def _policy_matvec_t(problem: Problem, rows, w, inverse=None):
    """``T_πᵀ w`` from :func:`_policy_rows` (a gather through ``inverse``, else a scatter-add)."""
    if problem._dense:
        return rows.T @ w
    if _dense_policy_rows(problem):
        return w @ rows  # Σ_s w[s] T_π[s, :], no transposed copy of T_π inside the loop
    if inverse is None:
        return jnp.zeros_like(w).at[problem.neighbours].add(rows * w[:, None])
    contrib = jnp.concatenate([(rows * w[:, None]).reshape(-1), jnp.zeros(1, w.dtype)])
    return jnp.sum(contrib[inverse], axis=1)


def _tolerances(dtype, gamma, tol):
    eps = float(jnp.finfo(dtype).eps)
    rtol = (1e-6 if eps > 1e-10 else 1e-12) if tol is None else float(tol)
    # A sweep cannot change V by less than a few ulps of its largest entry: the floor keeps
    # the loops from spinning at round-off.
    rtol = max(rtol, 8.0 * eps)
    max_iter = int(math.ceil(math.log(rtol * (1.0 - gamma) / 4.0) / math.log(max(gamma, 1e-3))))
    return rtol, 4 * max(max_iter, 1) + 16


def reference_evaluation(problem: Problem, policy) -> np.ndarray:
    """``M̂ = (I − γ T_π̂)⁻¹`` (S, S) for a deterministic policy ``π̂`` (S,) of action indices:
    ``M̂ R`` is ``V^π̂`` for any reward ``R``. Factorised once in float64 on the host (O(S³));
    the ``reference=`` of :func:`differentiable_q` (module docstring). Up to 4096 states.

    >>> import numpy as np
    >>> from birl.models import Problem
    >>> T = np.zeros((2, 2, 2)); T[:, 0, 0] = 1.0; T[:, 1, 1] = 1.0
    >>> m = reference_evaluation(Problem.from_tabular(T, gamma=0.5), np.array([1, 1]))
    >>> m @ np.array([0.0, 1.0])  # V(1) = 1 / (1 − γ); V(0) = 0 + γ V(1)
    array([1., 2.])
    """
    if not isinstance(problem, Problem):
        raise TypeError(f"reference_evaluation needs a birl Problem; got {type(problem).__name__}")
    n, k = problem.num_states, problem.num_actions
    pol = np.asarray(policy)
    if pol.shape != (n,) or not np.issubdtype(pol.dtype, np.integer):
        raise ValueError(f"policy must be (S,) = ({n},) integer action indices; got shape "
                         f"{pol.shape}, dtype {pol.dtype}")  # fmt: skip
    if pol.min() < 0 or pol.max() >= k:
        raise ValueError(f"policy's actions must lie in [0, {k}); got {pol.min()}..{pol.max()}")
    if n > 4096:
        raise ValueError(f"a reference evaluation is dense (S, S); S = {n} > 4096 states")
    s = np.arange(n)
    if problem._dense:
        rows = np.asarray(problem.transition, np.float64)[s, pol]
    else:
        rows = np.zeros((n, n))
        local = np.asarray(problem.local_transition, np.float64)[s, pol]
        np.add.at(rows, (s[:, None], np.asarray(problem.neighbours)), local)
    return np.linalg.inv(np.eye(n) - problem.gamma * rows)


def _value_iteration(problem: Problem, reward, rtol, max_iter, reference=None):
    """``V ← max_k (R + γ T V)`` from ``V₀ = R / (1 − γ)`` until a sweep's change is below
    ``rtol · max|R| / (1 − γ)``; returns ``(V, Q = R + γ T V)``.

    On a sparse problem the loop runs :data:`SWEEPS_PER_CHECK` sweeps between convergence
    checks (a check costs about as much as a sweep on CPU), so it may run up to
    ``SWEEPS_PER_CHECK − 1`` sweeps past the first that met the tolerance (a closer ``V``)."""
    every = _sweeps_per_check(problem)
    g = problem.gamma
    scale = jnp.max(jnp.abs(reward)) / (1.0 - g) + jnp.finfo(reward.dtype).tiny
    atol = rtol * scale

    def sweep(v):
        return jnp.max(_q_values(problem, reward, v), axis=1)

    def cond(c):
        return (c[1] > atol) & (c[2] < max_iter)

    def body(c):
        v, _, it = c
        for _ in range(every - 1):
            v = sweep(v)
        v_new = sweep(v)
        return v_new, jnp.max(jnp.abs(v_new - v)), it + every

    if _dense_policy_rows(problem) and EVALUATION_SWEEPS > 0:
        return _modified_policy_iteration(problem, reward, atol, max_iter, reference)
    v0 = reward / (1.0 - g) if reference is None else reference @ reward
    v, _, _ = lax.while_loop(cond, body, (v0, jnp.array(jnp.inf, reward.dtype), 0))
    return v, problem.q_values(reward, v)


def _modified_policy_iteration(problem: Problem, reward, atol, max_iter, reference=None):
    """Forward pass of a sparse problem with many successors: a full sweep, then
    :data:`EVALUATION_SWEEPS` dense sweeps of the greedy policy's evaluation, until a full
    sweep changes ``V`` by at most ``atol``. Returns ``(V, Q = R + γ T V)``."""
    g = problem.gamma
    s = jnp.arange(problem.num_states)

    def cond(c):
        return (c[1] > atol) & (c[2] < max_iter)

    def body(c):
        v, _, it, pol, rows = c
        q = _q_values(problem, reward, v)
        v_new = jnp.max(q, axis=1)
        greedy = jnp.argmax(q, axis=1).astype(jnp.int32)
        # T_π's (S, S) rows: a gather that costs as much as the sweep, so only when π changed
        rows = lax.cond(jnp.any(greedy != pol), lambda: problem.transition[s, greedy],
                        lambda: rows)  # fmt: skip
        w = lax.fori_loop(0, EVALUATION_SWEEPS, lambda _, w: reward + g * (rows @ w), v_new)
        return w, jnp.max(jnp.abs(v_new - v)), it + 1 + EVALUATION_SWEEPS, greedy, rows

    if reference is None:
        v0 = jnp.full_like(reward, jnp.min(reward) / (1.0 - g))
    else:  # V^π̂: B V^π̂ ≥ V^π̂, a start from which the iterates still rise to V*
        v0 = reference @ reward
    n = problem.num_states
    start = (v0, jnp.array(jnp.inf, reward.dtype), 0, jnp.full(n, -1, jnp.int32),
             jnp.zeros((n, n), reward.dtype))  # fmt: skip
    v = lax.while_loop(cond, body, start)[0]
    return v, problem.q_values(reward, v)


def _lu_forward(problem: Problem, reward, rtol, max_iter):
    """Value iteration, then exact policy evaluation of the greedy policy (LU), improved by
    policy-iteration steps until no state gains more than the improvement tolerance."""
    n = problem.num_states
    eye = jnp.eye(n, dtype=reward.dtype)
    s = jnp.arange(n)
    tol = improvement_tolerance(reward.dtype)
    _, q = _value_iteration(problem, reward, rtol, max_iter)

    def evaluate(pol):
        factors = lu_factor(eye - problem.gamma * problem.transition[s, pol])
        v = lu_solve(factors, reward)
        return factors, problem.q_values(reward, v)

    pol = jnp.argmax(q, axis=1).astype(jnp.int32)
    factors, q = evaluate(pol)

    def cond(c):
        pol, _, q, it = c
        return (jnp.max(q - q[s, pol][:, None]) > tol) & (it < n + 10)

    def body(c):
        pol, _, q, it = c
        adv = jnp.max(q, axis=1) - q[s, pol]
        new = jnp.where(adv > tol, jnp.argmax(q, axis=1).astype(jnp.int32), pol)
        factors, q = evaluate(new)
        return new, factors, q, it + 1

    pol, factors, q, _ = lax.while_loop(cond, body, (pol, factors, q, 0))
    return q, (pol, factors)


def _neumann_adjoint(problem: Problem, policy, b, rtol, max_iter, inverse=None, reference=None):
    """``w = (I − γ T_π)⁻ᵀ b`` by ``w ← b + γ T_πᵀ w`` until a sweep's change is below
    ``rtol · max|w|`` (checked as often as value iteration checks), from ``b`` or, with a
    reference evaluation ``M̂``, from ``M̂ᵀ b`` (a contraction converges from any start)."""
    every = _sweeps_per_check(problem)
    rows = _policy_rows(problem, policy)
    g = problem.gamma

    def sweep(w):
        return b + g * _policy_matvec_t(problem, rows, w, inverse)

    def cond(c):
        w, delta, it = c
        return (delta > rtol * jnp.max(jnp.abs(w))) & (it < max_iter)

    def body(c):
        w, _, it = c
        for _ in range(every - 1):
            w = sweep(w)
        w_new = sweep(w)
        return w_new, jnp.max(jnp.abs(w_new - w)), it + every

    w0 = b if reference is None else b @ reference
    if _dense_policy_rows(problem):
        # BiCGSTAB on (I − γ T_π)ᵀ w = b first (1.7 against 4.8 ms at the merge's 625 states,
        # a residual a sixth of the Neumann loop's); the Neumann loop after it keeps the
        # stopping test, so a Krylov breakdown costs sweeps, never accuracy
        w0 = bicgstab(lambda w: w - g * _policy_matvec_t(problem, rows, w), b, x0=w0,
                      tol=rtol, maxiter=max_iter)[0]  # fmt: skip
    w, _, _ = lax.while_loop(cond, body, (w0, jnp.array(jnp.inf, b.dtype), 0))
    return w


def differentiable_q(problem: Problem, reward, *, solver: str = "iterative", tol=None,
                     reference=None):  # fmt: skip
    """``Q*(s, k; R)`` of shape (S, K), differentiable in ``R`` by the implicit-function theorem.

    Parameters
    ----------
    problem : Problem
        The lifted MDP (dense or sparse, discrete or continuous-action).
    reward : array (S,)
        The state reward ``R``.
    solver : {"iterative", "lu"}
        ``"iterative"`` (default): value iteration to the floating-point floor for ``Q*`` and a
        Neumann iteration for the adjoint ``(I − γ T_π)⁻ᵀ``, O(S·K·U) per sweep with no
        factorisation. ``"lu"``: value iteration, then one exact policy evaluation with an LU
        factorisation of ``I − γ T_π`` (plus policy-iteration steps if the greedy policy can
        still be improved), whose factors also solve the adjoint system — O(S³), exact to
        round-off.
    tol : float, optional
        Relative tolerance of the iterations (default 1e-6 in float32, 1e-12 in float64; never
        below 8 ulps).
    reference : array (S, S), optional
        :func:`reference_evaluation` of a policy the posterior sits near: the iterative
        solver starts its forward and adjoint loops from that policy's solution (module
        docstring) — the same ``Q*`` and derivative, in fewer sweeps. Not with ``"lu"``.

    Returns
    -------
    jax.Array (S, K)
        ``Q* = R 1ᵀ + γ T V*``; its vector-Jacobian product for a cotangent ``g`` is
        ``Σ_k g[:, k] + (I − γ T_π)⁻ᵀ (γ Σ_{s,k} g[s, k] T[s, k, :])``, ``π`` the optimal
        policy (module docstring). At a reward where two policies tie, this is the
        derivative of the branch of the policy the forward pass found.

    Examples
    --------
    >>> import jax, numpy as np
    >>> from birl.models import Problem, optimal_q
    >>> T = np.zeros((2, 2, 2)); T[:, 0, 0] = 1.0; T[:, 1, 1] = 1.0
    >>> p = Problem.from_tabular(T, gamma=0.5)
    >>> r = jax.numpy.array([0.0, 1.0])
    >>> bool(np.allclose(differentiable_q(p, r), optimal_q(p, r), atol=1e-5))
    True
    >>> # Q*(0, 0) = R0 + γ V*(0), V*(0) = R0 + γ V*(1), V*(1) = R1 / (1 − γ)
    >>> np.round(np.asarray(jax.grad(lambda r: differentiable_q(p, r)[0, 0])(r)), 4)
    array([1.5, 0.5], dtype=float32)
    """
    if not isinstance(problem, Problem):
        raise TypeError(f"differentiable_q needs a birl Problem; got {type(problem).__name__}")
    if solver not in NUTS_SOLVERS:
        raise ValueError(f"unknown solver {solver!r}; expected one of {NUTS_SOLVERS}")
    reward = jnp.asarray(reward, dtype=problem.transition.dtype)
    if reward.shape != (problem.num_states,):
        raise ValueError(
            f"reward must have shape (S,) = ({problem.num_states},); got {reward.shape}"
        )
    rtol, max_iter = _tolerances(reward.dtype, problem.gamma, tol)
    g = problem.gamma
    if reference is not None:
        if solver != "iterative":
            raise ValueError(f"reference= needs solver='iterative'; got solver={solver!r}")
        if jnp.shape(reference) != (problem.num_states,) * 2:
            raise ValueError(f"reference must be (S, S) = ({problem.num_states}, "
                             f"{problem.num_states}); got {jnp.shape(reference)}")  # fmt: skip
        reference = jnp.asarray(reference, reward.dtype)

    @jax.custom_vjp
    def q_star(r):
        return fwd(r)[0]

    if solver == "lu":

        def fwd(r):
            return _lu_forward(problem, r, rtol, max_iter)

        def bwd(res, ct):
            _, factors = res
            w = lu_solve(factors, g * expect_transpose(problem, ct), trans=1)
            return (jnp.sum(ct, axis=1) + w,)

    else:
        gathers = not (problem._dense or _dense_policy_rows(problem))
        inverse = _inverse_neighbours(problem) if gathers else None

        def fwd(r):
            _, q = _value_iteration(problem, r, rtol, max_iter, reference)
            return q, jnp.argmax(q, axis=1).astype(jnp.int32)

        def bwd(policy, ct):
            b = g * expect_transpose(problem, ct)
            w = _neumann_adjoint(problem, policy, b, rtol, max_iter, inverse, reference)
            return (jnp.sum(ct, axis=1) + w,)

    q_star.defvjp(fwd, bwd)
    return q_star(reward)
