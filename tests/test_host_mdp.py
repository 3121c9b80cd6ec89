"""The host (float64 NumPy) policy evaluation and iteration against the JAX ones."""

import jax
import numpy as np
import pytest

from birl.models import Problem, optimal_q, policy_evaluation
from birl.models.host_mdp import (
    host_policy_iteration,
    policy_transition,
    policy_values,
    sparse_policy_iteration,
)


def _random_mdp(rng, n=12, k=4):
    t = rng.dirichlet(np.full(n, 0.3), size=(n, k))
    return t, rng.normal(size=n)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_policy_iteration_matches_the_jax_solver_in_float64(seed):
    rng = np.random.default_rng(seed)
    t, r = _random_mdp(rng)
    out = host_policy_iteration(t, 0.9, r)
    with jax.enable_x64(True):
        problem = Problem.from_tabular(t, gamma=0.9)
        q = np.asarray(optimal_q(problem, r))
        v = np.asarray(policy_evaluation(problem, out.policy, r))
    np.testing.assert_allclose(out.q, q, atol=1e-9)
    np.testing.assert_allclose(out.value, v, atol=1e-9)
    # Bellman optimality: V* = max_k Q*, and the policy is greedy
    np.testing.assert_allclose(out.value, out.q.max(1), atol=1e-9)
    assert np.all(out.q[np.arange(12), out.policy] >= out.q.max(1) - 1e-10)


def test_a_warm_start_at_the_optimum_stops_after_one_evaluation():
    rng = np.random.default_rng(4)
    t, r = _random_mdp(rng)
    cold = host_policy_iteration(t, 0.9, r)
    warm = host_policy_iteration(t, 0.9, r, policy=cold.policy)
    assert warm.iterations == 1
    np.testing.assert_array_equal(warm.policy, cold.policy)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sparse_policy_iteration_reaches_the_dense_fixed_point(seed):
    rng = np.random.default_rng(seed)
    t = rng.random((30, 4, 30)) ** 8 * (rng.random((30, 4, 30)) < 0.2)
    t[..., 0] += 1e-3
    t /= t.sum(-1, keepdims=True)
    r = rng.normal(size=30)
    dense = host_policy_iteration(t, 0.95, r)
    sparse = sparse_policy_iteration(t, 0.95, r)
    np.testing.assert_array_equal(sparse.policy, dense.policy)
    np.testing.assert_allclose(sparse.value, dense.value, atol=1e-9)
    np.testing.assert_allclose(sparse.q, dense.q, atol=1e-9)


def test_car_following_warm_start_is_passed_through():
    from birl.domains.carfollowing import optimal_q_numpy

    rng = np.random.default_rng(6)
    t, r = _random_mdp(rng)
    cold = host_policy_iteration(t, 0.9, r)
    np.testing.assert_array_equal(optimal_q_numpy(t, 0.9, r), cold.q)
    near = r + 0.01 * rng.normal(size=r.shape)
    np.testing.assert_allclose(
        optimal_q_numpy(t, 0.9, near, policy=cold.policy),
        optimal_q_numpy(t, 0.9, near),
        atol=1e-12,
    )
    with pytest.raises(ValueError, match="candidate indices"):
        optimal_q_numpy(t, 0.9, r, policy=np.full(12, 4))


def test_stochastic_policy_value_is_the_mixture_of_rows():
    rng = np.random.default_rng(5)
    t, r = _random_mdp(rng, n=5, k=3)
    probs = rng.dirichlet(np.ones(3), size=5)
    t_pi = policy_transition(t, probs)
    np.testing.assert_allclose(t_pi, (probs[:, :, None] * t).sum(1))
    v = policy_values(t, 0.8, r, probs)
    np.testing.assert_allclose(v, r + 0.8 * t_pi @ v, atol=1e-12)


@pytest.mark.parametrize(
    ("args", "match"),
    [
        ((np.ones((2, 2)), 0.9, [0.0, 0.0], [0, 0]), r"shape \(S, K, S\); got \(2, 2\)"),
        ((np.full((2, 1, 2), 0.5), 1.0, [0.0, 0.0], [0, 0]), r"gamma must lie in \[0, 1\)"),
        ((np.full((2, 1, 2), 0.5), 0.9, [0.0], [0, 0]), r"reward must have shape \(S,\)"),
        ((np.full((2, 1, 2), 0.5), 0.9, [0.0, 0.0], [0, 3]), r"candidate indices in \[0, 1\)"),
        ((np.full((2, 1, 2), 0.5), 0.9, [0.0, 0.0], [0.5, 0.5]), r"got shape \(2,\)"),
    ],
)
def test_bad_input_is_named(args, match):
    with pytest.raises(ValueError, match=match):
        policy_values(*args)


def test_improvement_loop_is_the_kit_s_one_loop():
    """host_policy_iteration is the loop with a dense solve; an unconverged loop says so and
    hands back the policy after its last switches."""
    from birl.models.host_mdp import host_policy_iteration, improvement_loop

    T = np.zeros((2, 2, 2))
    T[0, 0, 0] = T[1, 0, 1] = 1.0  # stay
    T[0, 1, 1] = T[1, 1, 0] = 1.0  # move
    r, g, rows = np.array([0.0, 1.0]), 0.5, np.arange(2)

    def evaluate(p, _):
        return np.linalg.solve(np.eye(2) - g * T[rows, p], r)

    def backup(v):
        return r[:, None] + g * (T @ v)

    out, converged = improvement_loop(
        evaluate, backup, lambda v, q: 1e-10, np.zeros(2, np.int64), max_iter=50
    )
    ref = host_policy_iteration(T, g, r)
    assert converged and out.policy.tolist() == ref.policy.tolist() == [1, 0]
    np.testing.assert_array_equal(out.q, ref.q)
    first, converged = improvement_loop(
        evaluate, backup, lambda v, q: 1e-10, np.zeros(2, np.int64), max_iter=1
    )
    assert not converged and first.policy.tolist() == [1, 0] and first.iterations == 1
