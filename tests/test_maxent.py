"""Soft value iteration, the MaxEnt likelihood and its gradient, and the MaxEnt IRL fit."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from birl.inference.lbfgs import fit_maxent, minimize_lbfgs
from birl.models import ActionSpace, Demonstrations, Problem
from birl.models.maxent import (
    expected_visitation,
    initial_state_weights,
    linear_reward,
    maxent_log_likelihood,
    maxent_objective,
    soft_value_iteration,
    state_action_counts,
)


@pytest.fixture
def x64():
    """Float64 for the duration of a test (restored afterwards)."""
    with jax.enable_x64(True):
        yield


def random_problem(rng, num_states=6, num_actions=3, gamma=0.8, features=None):
    t = rng.random((num_states, num_actions, num_states)) ** 3
    t /= t.sum(-1, keepdims=True)
    return Problem.from_tabular(t, gamma=gamma, features=features)


def random_counts(rng, num_states, num_actions, num_pairs=20):
    counts = np.zeros((num_states, num_actions))
    states = rng.integers(num_states, size=num_pairs)
    np.add.at(counts, (states, rng.integers(num_actions, size=num_pairs)), 1)
    return counts


def grid_problem(n, features, *, determinism=0.8, gamma=0.9):
    """``n × n`` grid, 5 actions (stay, ±x, ±y), intended move with prob ``determinism``."""
    moves = [(0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)]
    s = np.arange(n * n)
    succ = np.stack(
        [np.clip(s // n + dy, 0, n - 1) * n + np.clip(s % n + dx, 0, n - 1) for dx, dy in moves], 1
    )
    t = np.zeros((n * n, 5, n * n))
    for a in range(5):
        for b in range(5):
            np.add.at(t, (s, a, succ[:, b]), determinism if a == b else (1 - determinism) / 4)
    return Problem.from_tabular(t, gamma=gamma, features=features)


def sample_soft_demos(problem, reward, rng, num_trajectories, length):
    """Trajectories of the soft-optimal (MaxEnt) policy from uniform starts."""
    with jax.enable_x64(True):
        p64 = problem.replace(transition=np.asarray(problem.transition, np.float64))
        policy = np.exp(np.asarray(soft_value_iteration(p64, np.asarray(reward, float)).log_policy))
    t = np.asarray(problem.transition, np.float64)
    s_all = np.zeros((num_trajectories, length), np.int64)
    a_all = np.zeros_like(s_all)
    for i in range(num_trajectories):
        s = rng.integers(problem.num_states)
        for j in range(length):
            a = rng.choice(problem.num_actions, p=policy[s] / policy[s].sum())
            s_all[i, j], a_all[i, j] = s, a
            s = rng.choice(problem.num_states, p=t[s, a] / t[s, a].sum())
    return Demonstrations(s_all, a_all)


# ------------------------------------------------------------------ soft value iteration
@pytest.mark.parametrize("method", ["implicit", "unrolled"])
@pytest.mark.parametrize("jit", [False, True])
def test_soft_value_iteration_matches_hand_computation(x64, method, jit):
    # Action a moves to state a from anywhere, so V(s) = r(s) + c with
    # c = log(e^{γ r0} + e^{γ r1}) / (1 − γ), and π(a|s) = softmax(γ r)_a for every s.
    t = np.zeros((2, 2, 2))
    t[:, 0, 0] = 1.0
    t[:, 1, 1] = 1.0
    gamma, r = 0.8, np.array([1.0, -0.5])
    problem = Problem.from_tabular(t, gamma=gamma)
    c = np.log(np.exp(gamma * r[0]) + np.exp(gamma * r[1])) / (1 - gamma)
    log_pi = gamma * r - np.log(np.exp(gamma * r).sum())

    def solve(reward):
        return soft_value_iteration(problem, reward, method=method, num_iter=400)

    sv = (jax.jit(solve) if jit else solve)(jnp.asarray(r))
    np.testing.assert_allclose(sv.value, r + c, rtol=1e-10)
    np.testing.assert_allclose(sv.q, r[:, None] + gamma * (r + c)[None, :], rtol=1e-10)
    np.testing.assert_allclose(sv.log_policy, np.tile(log_pi, (2, 1)), atol=1e-10)


def test_soft_value_iteration_float32_converges():
    rng = np.random.default_rng(0)
    problem = random_problem(rng, 10, 4, gamma=0.9)
    r = rng.normal(size=10).astype(np.float32)
    sv = soft_value_iteration(problem, r)
    assert sv.value.dtype == jnp.float32
    backup = jax.scipy.special.logsumexp(problem.q_values(jnp.asarray(r), sv.value), axis=1)
    np.testing.assert_allclose(backup, sv.value, rtol=2e-5)


def test_log_likelihood_gradient_matches_finite_differences(x64):
    rng = np.random.default_rng(1)
    problem = random_problem(rng)
    counts = random_counts(rng, 6, 3)
    r = rng.normal(size=6)
    for method in ("implicit", "unrolled"):
        f = jax.jit(lambda x, m=method: maxent_log_likelihood(problem, counts, x, method=m))
        g = jax.grad(f)(r)
        h = 1e-6
        fd = np.array([(f(r + h * e) - f(r - h * e)) / (2 * h) for e in np.eye(6)])
        np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-8)


def test_gradient_is_demonstrated_minus_expected_visitation(x64):
    # ∂L/∂r = μ_s − D with D = d₀ + γ P_πᵀ D and d₀ = Σ_i (e_{s_i} − γ T[s_i, a_i]):
    # Levine's maxentdiscounted.m gradient, here obtained by autodiff.
    rng = np.random.default_rng(2)
    problem = random_problem(rng, 8, 4, gamma=0.9)
    counts = random_counts(rng, 8, 4, 30)
    r = rng.normal(size=8)
    g = jax.grad(lambda x: maxent_log_likelihood(problem, counts, x))(r)
    sv = soft_value_iteration(problem, r)
    d0 = initial_state_weights(problem, counts)
    t = np.asarray(problem.transition)
    np.testing.assert_allclose(d0, counts.sum(1) - 0.9 * np.einsum("sa,sat->t", counts, t))
    visits = expected_visitation(problem, sv.log_policy, d0)
    np.testing.assert_allclose(g, counts.sum(1) - visits, atol=1e-8)


def test_expected_visitation_of_a_distribution_sums_to_horizon(x64):
    rng = np.random.default_rng(3)
    problem = random_problem(rng, 7, 2, gamma=0.75)
    sv = soft_value_iteration(problem, rng.normal(size=7))
    d0 = np.full(7, 1 / 7)
    visits = expected_visitation(problem, sv.log_policy, d0)
    pi = np.exp(np.asarray(sv.log_policy))
    p_pi = np.einsum("sa,sat->st", pi, np.asarray(problem.transition))
    np.testing.assert_allclose(visits, np.linalg.solve(np.eye(7) - 0.75 * p_pi.T, d0), rtol=1e-9)
    assert visits.sum() == pytest.approx(1 / (1 - 0.75))


def test_objective_gradient_in_weights_matches_finite_differences(x64):
    rng = np.random.default_rng(4)
    problem = random_problem(rng)
    counts = random_counts(rng, 6, 3)
    phi = rng.normal(size=(6, 2))
    w = rng.normal(size=2)

    f = jax.jit(lambda x: maxent_objective(problem, counts, phi, x, l2=0.3))
    g = jax.grad(f)(w)
    h = 1e-6
    fd = np.array([(f(w + h * e) - f(w - h * e)) / (2 * h) for e in np.eye(2)])
    np.testing.assert_allclose(g, fd, rtol=1e-6)
    np.testing.assert_allclose(linear_reward(phi, w), phi @ w)


def test_state_action_counts():
    rng = np.random.default_rng(5)
    problem = random_problem(rng, 4, 3)
    demos = Demonstrations(np.array([[0, 1, 1], [3, 1, 0]]), np.array([[2, 0, 0], [1, 0, 2]]))
    counts = state_action_counts(problem, demos)
    expected = np.zeros((4, 3))
    expected[0, 2], expected[1, 0], expected[3, 1] = 2, 3, 1
    np.testing.assert_array_equal(counts, expected)


def test_errors():
    rng = np.random.default_rng(6)
    problem = random_problem(rng, 4, 3)
    with pytest.raises(ValueError, match=r"reward must have shape \(S,\) = \(4,\); got \(3,\)"):
        soft_value_iteration(problem, np.zeros(3))
    with pytest.raises(ValueError, match="unknown method 'newton'"):
        soft_value_iteration(problem, np.zeros(4), method="newton")
    with pytest.raises(ValueError, match=r"counts must have shape \(S, A\) = \(4, 3\)"):
        maxent_log_likelihood(problem, np.zeros((4, 2)), np.zeros(4))
    with pytest.raises(ValueError, match="action out of range"):
        state_action_counts(problem, Demonstrations(np.array([0]), np.array([3])))
    t = np.asarray(problem.transition)
    cont = Problem.continuous(t, action_space=ActionSpace.angle(), means=np.array([0.0, 2.0, 4.0]))
    with pytest.raises(ValueError, match="discrete-action problem.*discretise_angle_problem"):
        soft_value_iteration(cont, np.zeros(4))
    with pytest.raises(TypeError, match="needs a birl Problem"):
        soft_value_iteration(t, np.zeros(4))


# ------------------------------------------------------------------ the fit
def test_minimize_lbfgs_on_a_quadratic(x64):
    target = {"a": jnp.array([1.0, -2.0]), "b": jnp.array(3.0)}

    def f(p):
        return jnp.sum((p["a"] - target["a"]) ** 2) + 2 * (p["b"] - target["b"]) ** 2

    res = minimize_lbfgs(jax.jit(jax.value_and_grad(f)), {"a": jnp.zeros(2), "b": jnp.array(0.0)})
    assert res.converged
    np.testing.assert_allclose(res.params["a"], [1.0, -2.0], atol=1e-6)
    assert res.params["b"] == pytest.approx(3.0, abs=1e-6)


def test_fit_maxent_recovers_a_linear_reward_direction():
    rng = np.random.default_rng(7)
    phi = rng.normal(size=(25, 3))
    w_true = np.array([1.0, -1.0, 0.5])
    problem = grid_problem(5, phi)
    demos = sample_soft_demos(problem, phi @ w_true, rng, num_trajectories=100, length=10)
    fit = fit_maxent(problem, demos, rng_key=jax.random.key(0))
    cosine = fit.weights @ w_true / np.linalg.norm(fit.weights) / np.linalg.norm(w_true)
    assert fit.converged
    assert cosine > 0.97, (fit.weights, cosine)
    np.testing.assert_allclose(fit.reward, phi @ fit.weights)
    assert fit.objective == pytest.approx(fit.log_likelihood)


def test_fit_maxent_is_deterministic_and_l2_shrinks():
    rng = np.random.default_rng(8)
    phi = rng.normal(size=(16, 2))
    problem = grid_problem(4, phi)
    demos = sample_soft_demos(problem, phi @ np.array([2.0, 0.0]), rng, 10, 5)
    a = fit_maxent(problem, demos, rng_key=jax.random.key(3), restarts=2)
    b = fit_maxent(problem, demos, rng_key=jax.random.key(3), restarts=2)
    np.testing.assert_array_equal(a.weights, b.weights)
    assert a.restart_objectives.shape == (2,)
    c = fit_maxent(problem, demos, rng_key=jax.random.key(3), l2=10.0)
    assert np.linalg.norm(c.weights) < np.linalg.norm(a.weights)


def test_fit_maxent_errors():
    rng = np.random.default_rng(9)
    problem = random_problem(rng, 4, 3)
    demos = Demonstrations(np.array([0, 1]), np.array([0, 2]))
    key = jax.random.key(0)
    with pytest.raises(ValueError, match="needs state features"):
        fit_maxent(problem, demos, rng_key=key)
    with pytest.raises(ValueError, match=r"features must have shape \(S, F\) with S = 4"):
        fit_maxent(problem, demos, np.ones((3, 2)), rng_key=key)
    with pytest.raises(ValueError, match="l2 must be a number >= 0"):
        fit_maxent(problem, demos, np.ones((4, 2)), rng_key=key, l2=-1.0)
    with pytest.raises(ValueError, match="restarts must be an integer >= 1"):
        fit_maxent(problem, demos, np.ones((4, 2)), rng_key=key, restarts=0)
    with pytest.raises(TypeError, match="needs birl Demonstrations"):
        fit_maxent(problem, (np.array([0]), np.array([0])), np.ones((4, 2)), rng_key=key)


def test_fit_maxent_l1_zeroes_weak_features_and_meets_the_subgradient_condition(x64):
    rng = np.random.default_rng(8)
    phi = rng.normal(size=(16, 4))
    problem = grid_problem(4, phi)
    demos = sample_soft_demos(problem, phi @ np.array([2.0, 0.0, 0.0, 0.0]), rng, 10, 5)
    plain = fit_maxent(problem, demos, rng_key=jax.random.key(3))
    l1 = 2.0
    fit = fit_maxent(problem, demos, rng_key=jax.random.key(3), l1=l1)
    assert fit.converged
    assert np.sum(np.abs(fit.weights)) < np.sum(np.abs(plain.weights))
    assert np.any(fit.weights == 0.0) and np.all(plain.weights != 0.0)
    # Optimality of L(Φw) − l1‖w‖₁: ∇L = l1·sign(w) where w ≠ 0, |∇L| ≤ l1 where w = 0.
    counts = state_action_counts(problem, demos)
    p64 = problem.replace(transition=np.asarray(problem.transition, np.float64))
    grad = np.asarray(
        jax.grad(lambda w: maxent_objective(p64, counts, phi, w))(jnp.asarray(fit.weights))
    )
    nz = fit.weights != 0
    np.testing.assert_allclose(grad[nz], l1 * np.sign(fit.weights[nz]), atol=1e-3)
    assert np.all(np.abs(grad[~nz]) <= l1 + 1e-3)
    # The objective reported is the penalised one.
    assert fit.objective == pytest.approx(fit.log_likelihood - l1 * np.abs(fit.weights).sum())
    huge = fit_maxent(problem, demos, rng_key=jax.random.key(3), l1=100.0)
    np.testing.assert_array_equal(huge.weights, 0.0)


def test_fit_maxent_warns_when_it_does_not_converge():
    rng = np.random.default_rng(8)
    phi = rng.normal(size=(16, 2))
    problem = grid_problem(4, phi)
    demos = sample_soft_demos(problem, phi @ np.array([2.0, 0.0]), rng, 10, 5)
    with pytest.warns(RuntimeWarning, match=r"fit_maxent did not converge.*max_iter=2.*l2= or l1="):
        fit = fit_maxent(problem, demos, rng_key=jax.random.key(3), max_iter=2)
    assert not fit.converged


def test_fit_maxent_rejects_bad_penalties():
    rng = np.random.default_rng(9)
    problem = random_problem(rng, 4, 3)
    demos = Demonstrations(np.array([0, 1]), np.array([0, 2]))
    key = jax.random.key(0)
    with pytest.raises(ValueError, match=r"l1 must be a number >= 0; got -1"):
        fit_maxent(problem, demos, np.ones((4, 2)), rng_key=key, l1=-1.0)
    with pytest.raises(ValueError, match=r"l1 must be a number >= 0; got nan"):
        fit_maxent(problem, demos, np.ones((4, 2)), rng_key=key, l1=float("nan"))
    with pytest.raises(TypeError, match=r"l2 must be a number >= 0; got 'abc'"):
        fit_maxent(problem, demos, np.ones((4, 2)), rng_key=key, l2="abc")
