"""MaxEnt IRL's objective: soft value iteration, visitation frequencies, the log likelihood.

Soft (maximum causal entropy) Bellman equations of a discrete-action problem, infinite
horizon, discounted (Ziebart et al. 2008; Ziebart 2010, ch. 6):

    Q(s, a) = r(s) + γ Σ_s' T[s, a, s'] V(s')
    V(s)    = log Σ_a exp Q(s, a)
    π(a|s)  = exp(Q(s, a) − V(s))

and the log likelihood of demonstrated pairs ``D = {(s_i, a_i)}``

    L(r) = Σ_i log π(a_i | s_i) = Σ_{s,a} μ[s, a] log π(a | s),

``μ[s, a]`` the number of times the pair ``(s, a)`` was demonstrated. Its gradient is

    ∂L/∂r = μ_s − D,    D = d₀ + γ P_πᵀ D,    d₀ = Σ_i (e_{s_i} − γ T[s_i, a_i, :]),

``μ_s = Σ_a μ[s, a]`` and ``P_π[s, s'] = Σ_a π(a|s) T[s, a, s']``: ``D`` is the discounted
state visitation frequency under the soft policy from the start weights ``d₀``. This is the
gradient of the reference implementation (Levine's ``maxentdiscounted.m``/``gpirlopt.m``,
whose ``initD``/``init_s`` is ``d₀``): it is exactly ``∂L/∂r`` of the discounted model, not the
gradient of a finite horizon-``L`` model. The package does not code it by hand: ``∂L/∂r`` comes
from JAX autodiff through :func:`soft_value_iteration` (implicit differentiation at the fixed
point by default), and :func:`expected_visitation` computes ``D`` so that tests can check the
two against each other.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.scipy.special import logsumexp

from birl._validate import check_int, check_positive
from birl.models.demonstrations import Demonstrations
from birl.models.problem import Problem

__all__ = [
    "SoftValues",
    "expected_visitation",
    "initial_state_weights",
    "linear_reward",
    "maxent_log_likelihood",
    "maxent_objective",
    "soft_value_iteration",
    "state_action_counts",
]

METHODS = ("implicit", "unrolled")


class SoftValues(NamedTuple):
    """The soft value function of a reward and its policy."""

    value: jax.Array
    """(S,) — ``V(s) = log Σ_a exp Q(s, a)``."""
    q: jax.Array
    """(S, A) — ``Q(s, a) = r(s) + γ Σ_s' T[s, a, s'] V(s')``."""
    log_policy: jax.Array
    """(S, A) — ``log π(a|s) = Q(s, a) − V(s)``."""


def _default_tol(dtype) -> float:
    return 1e-6 if jnp.finfo(dtype).bits <= 32 else 1e-11


def _check_discrete(problem: Problem, what: str) -> None:
    if not isinstance(problem, Problem):
        raise TypeError(f"{what} needs a birl Problem; got {type(problem).__name__}")
    if problem.is_continuous:
        raise ValueError(
            f"{what} needs a discrete-action problem; got {problem!r}. For an angle action, "
            "discretise it first with birl.models.gpirl.discretise_angle_problem"
        )


def _soft_backup(problem: Problem, reward, value):
    """``log Σ_a exp(r + γ T V)``, shape (S,)."""
    return logsumexp(problem.q_values(reward, value), axis=1)


def _fixed_point(step, x0, tol: float, max_iter: int):
    """Iterate ``x ← step(x)`` until ``max|Δx| ≤ tol · max(1, max|x|)`` or ``max_iter``."""

    def cond(carry):
        _, err, it = carry
        return (err > 0) & (it < max_iter)

    def body(carry):
        x, _, it = carry
        x_new = step(x)
        scale = jnp.maximum(1.0, jnp.max(jnp.abs(x_new)))
        err = jnp.max(jnp.abs(x_new - x)) - tol * scale
        return x_new, err, it + 1

    x, _, _ = lax.while_loop(cond, body, (x0, jnp.array(jnp.inf, x0.dtype), 0))
    return x


def _soft_value_implicit(problem: Problem, reward, tol: float, max_iter: int):
    """``V`` by iteration to convergence; its VJP by the adjoint fixed point.

    At the fixed point ``V = f(r, V)``, ``∂f/∂r = I`` and ``∂f/∂V = γ P_π``, so
    ``dV = (I − γ P_π)⁻¹ dr`` and a cotangent ``V̄`` pulls back to ``r̄ = x`` with
    ``x = V̄ + γ P_πᵀ x`` (iterated, ``P_πᵀ x`` as the transpose of ``v ↦ T v``).
    """

    @jax.custom_vjp
    def solve(r):
        return _fixed_point(lambda v: _soft_backup(problem, r, v), jnp.zeros_like(r), tol, max_iter)

    def solve_fwd(r):
        v = solve(r)
        return v, (r, v)

    def solve_bwd(res, v_bar):
        r, v = res
        policy = jax.nn.softmax(problem.q_values(r, v), axis=1)
        _, expect_t = jax.vjp(problem.expect, v)

        def step(x):
            return v_bar + problem.gamma * expect_t(policy * x[:, None])[0]

        return (_fixed_point(step, v_bar, tol, max_iter),)

    solve.defvjp(solve_fwd, solve_bwd)
    return solve(reward)


def soft_value_iteration(
    problem: Problem,
    reward,
    *,
    method: str = "implicit",
    tol: float | None = None,
    max_iter: int = 10_000,
    num_iter: int | None = None,
) -> SoftValues:
    """Soft value iteration ``V ← log Σ_a exp(r + γ T V)`` from ``V = 0``.

    Parameters
    ----------
    problem : Problem
        A discrete-action problem, ``T`` of shape (S, A, S).
    reward : array, shape (S,)
        State reward ``r``.
    method : {"implicit", "unrolled"}
        ``"implicit"`` (default): iterate until ``max|ΔV| ≤ tol · max(1, max|V|)`` (at most
        ``max_iter`` sweeps); the gradient is the implicit one at the fixed point, computed by
        the adjoint iteration ``x ← V̄ + γ P_πᵀ x`` to the same tolerance (no sweep is
        stored). ``"unrolled"``: exactly ``num_iter`` sweeps in a ``lax.scan``, differentiated
        through the sweeps (memory O(num_iter · S)).
    tol : float, optional
        Relative tolerance; default 1e-11 in float64, 1e-6 in float32.
    max_iter : int
        Cap on the sweeps of the implicit method (forward and adjoint).
    num_iter : int, optional
        Sweeps of the unrolled method; default ``ceil(log(tol) / log(γ))``.

    Returns
    -------
    SoftValues
        ``value`` (S,), ``q`` (S, A), ``log_policy`` (S, A).

    Examples
    --------
    >>> import numpy as np
    >>> T = np.zeros((1, 2, 1)); T[0, :, 0] = 1.0
    >>> p = Problem.from_tabular(T, gamma=0.5)
    >>> sv = soft_value_iteration(p, np.array([1.0]))
    >>> round(float(sv.value[0]), 5)  # V = 1 + log 2 + 0.5 V  =>  V = 2 (1 + log 2)
    3.38629
    """
    _check_discrete(problem, "soft_value_iteration")
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; expected one of {METHODS}")
    dtype = jnp.result_type(jnp.asarray(reward).dtype, problem.transition.dtype)
    reward = jnp.asarray(reward, dtype)
    if reward.shape != (problem.num_states,):
        raise ValueError(
            f"reward must have shape (S,) = ({problem.num_states},); got {reward.shape}"
        )
    tol = _default_tol(dtype) if tol is None else check_positive("tol", tol)
    check_int("max_iter", max_iter)
    if method == "implicit":
        value = _soft_value_implicit(problem, reward, tol, int(max_iter))
    else:
        if num_iter is None:
            num_iter = int(np.ceil(np.log(tol) / np.log(max(problem.gamma, 1e-12))))
        check_int("num_iter", num_iter)

        def sweep(v, _):
            return _soft_backup(problem, reward, v), None

        value, _ = lax.scan(sweep, jnp.zeros_like(reward), None, length=int(num_iter))
    q = problem.q_values(reward, value)
    return SoftValues(value, q, q - value[:, None])


def state_action_counts(problem: Problem, demos: Demonstrations) -> np.ndarray:
    """``μ[s, a]``: how often each pair was demonstrated, shape (S, A) (float).

    Raises ``ValueError`` if a pair does not fit the (discrete) problem.
    """
    _check_discrete(problem, "state_action_counts")
    if not isinstance(demos, Demonstrations):
        raise TypeError(f"demos must be birl Demonstrations; got {type(demos).__name__}")
    demos.validate(problem)
    s, a = demos.pairs()
    counts = np.zeros((problem.num_states, problem.num_actions))
    np.add.at(counts, (np.asarray(s, np.int64), np.asarray(a).astype(np.int64)), 1.0)
    return counts


def _check_counts(problem: Problem, counts):
    counts = jnp.asarray(counts)
    shape = (problem.num_states, problem.num_actions)
    if counts.shape != shape:
        raise ValueError(
            f"counts must have shape (S, A) = {shape}; got {counts.shape}. Build them with "
            "state_action_counts(problem, demos)"
        )
    return counts


def initial_state_weights(problem: Problem, counts) -> jax.Array:
    """``d₀ = Σ_i (e_{s_i} − γ T[s_i, a_i, :])`` of shape (S,) from ``counts`` ``μ[s, a]``.

    With these start weights the discounted visitation ``D = d₀ + γ P_πᵀ D`` of a policy
    that reproduced the demonstrations' own pairs would be ``μ_s`` (Levine's ``init_s``).
    """
    _check_discrete(problem, "initial_state_weights")
    counts = _check_counts(problem, counts).astype(problem.transition.dtype)
    _, expect_t = jax.vjp(problem.expect, jnp.zeros(problem.num_states, counts.dtype))
    return counts.sum(1) - problem.gamma * expect_t(counts)[0]


def expected_visitation(
    problem: Problem, log_policy, initial, *, tol: float | None = None, max_iter: int = 10_000
) -> jax.Array:
    """Discounted state visitation ``D = d₀ + γ P_πᵀ D`` of a stochastic policy, shape (S,).

    ``D(s') = d₀(s') + γ Σ_{s,a} D(s) π(a|s) T[s, a, s']``, i.e. ``D = (I − γ P_πᵀ)⁻¹ d₀``,
    iterated to the relative tolerance ``tol`` (Levine's ``linearmdpfrequency.m``).

    Parameters
    ----------
    log_policy : array, shape (S, A)
        ``log π(a|s)``.
    initial : array, shape (S,)
        Start weights ``d₀`` (a distribution, or :func:`initial_state_weights`).
    """
    _check_discrete(problem, "expected_visitation")
    policy = jnp.exp(jnp.asarray(log_policy))
    d0 = jnp.asarray(initial, policy.dtype)
    if policy.shape != (problem.num_states, problem.num_actions) or d0.shape != (
        problem.num_states,
    ):
        raise ValueError(
            f"log_policy must have shape {(problem.num_states, problem.num_actions)} and "
            f"initial shape ({problem.num_states},); got {policy.shape} and {d0.shape}"
        )
    tol = _default_tol(d0.dtype) if tol is None else float(tol)
    _, expect_t = jax.vjp(problem.expect, jnp.zeros_like(d0))
    return _fixed_point(
        lambda d: d0 + problem.gamma * expect_t(policy * d[:, None])[0], d0, tol, int(max_iter)
    )


def maxent_log_likelihood(problem: Problem, counts, reward, **svi) -> jax.Array:
    """``L(r) = Σ_{s,a} μ[s, a] log π(a|s; r)``, a scalar (differentiable in ``reward``).

    Parameters
    ----------
    counts : array, shape (S, A)
        ``μ`` from :func:`state_action_counts`.
    reward : array, shape (S,)
    **svi
        Passed to :func:`soft_value_iteration` (``method``, ``tol``, ``max_iter``,
        ``num_iter``).
    """
    counts = _check_counts(problem, counts)
    log_policy = soft_value_iteration(problem, reward, **svi).log_policy
    # A pair never demonstrated contributes 0 even where log π underflows to -inf.
    return jnp.sum(jnp.where(counts > 0, counts * log_policy, 0.0))


def linear_reward(features, weights) -> jax.Array:
    """``r = Φ w``: features (S, F), weights (F,) → reward (S,)."""
    features = jnp.asarray(features)
    weights = jnp.asarray(weights)
    if features.ndim != 2 or weights.shape != (features.shape[1],):
        raise ValueError(
            f"features must have shape (S, F) and weights (F,); got {features.shape} and "
            f"{weights.shape}"
        )
    return features @ weights


def maxent_objective(
    problem: Problem, counts, features, weights, *, l2: float = 0.0, l1: float = 0.0, **svi
):
    """MaxEnt IRL's penalised log likelihood ``L(Φ w) − ½ l2 ‖w‖² − l1 ‖w‖₁`` (to maximise).

    ``l2 = l1 = 0`` is Ziebart's (and Levine's ``maxentrun.m`` default) maximum likelihood; a
    positive ``l2`` is a Gaussian prior ``w ~ N(0, I / l2)``, a positive ``l1`` a Laplace
    prior of scale ``1 / l1`` (MAP; not differentiable where a weight is 0:
    :func:`birl.inference.lbfgs.fit_maxent` optimises it over ``w = u − v``, ``u, v ≥ 0``).
    """
    weights = jnp.asarray(weights)
    reward = linear_reward(features, weights)
    penalty = 0.5 * l2 * jnp.sum(weights**2)
    if l1:
        penalty = penalty + l1 * jnp.sum(jnp.abs(weights))
    return maxent_log_likelihood(problem, counts, reward, **svi) - penalty
