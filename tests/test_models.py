"""Golden values and input validation for birl.models."""

import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpyro.infer.util import log_density

from birl.models import (
    ActionSpace,
    Demonstrations,
    MonteCarloTransitionModel,
    Problem,
    birl_model,
    log_likelihood,
    optimal_q,
    policy_evaluation,
    policy_iteration,
    value_iteration,
)


def two_state_problem():
    """Action 0 stays, action 1 switches state, deterministically."""
    t = np.zeros((2, 2, 2))
    t[0, 0, 0] = t[1, 0, 1] = 1.0
    t[0, 1, 1] = t[1, 1, 0] = 1.0
    return Problem.from_tabular(t, gamma=0.9)


# ----------------------------------------------------------------- Bellman golden values
def test_value_and_policy_iteration_match_hand_computation():
    # R = (0, 1), γ = 0.9: stay in 1 forever, V(1) = 1 / (1 − 0.9) = 10; from 0 switch:
    # V(0) = 0 + 0.9·10 = 9. Q(0, stay) = 0.9·9 = 8.1, Q(1, switch) = 1 + 0.9·9 = 9.1.
    p = two_state_problem()
    r = jnp.array([0.0, 1.0])
    pol, v, _ = policy_iteration(p, r)
    np.testing.assert_array_equal(pol, [1, 0])
    np.testing.assert_allclose(v, [9.0, 10.0], rtol=1e-5)
    v_vi, pol_vi = value_iteration(p, r, tol=1e-7)
    np.testing.assert_allclose(v_vi, [9.0, 10.0], rtol=1e-5)
    np.testing.assert_array_equal(pol_vi, [1, 0])
    np.testing.assert_allclose(optimal_q(p, r), [[8.1, 9.0], [10.0, 9.1]], rtol=1e-5)
    # A fixed (bad) policy: always switch. V = R + 0.9 P V → V(0) = 0.9 V(1), V(1) = 1 + 0.9 V(0)
    # → V(1) = 1 / (1 − 0.81) = 5.2631..., V(0) = 4.7368...
    v_bad = policy_evaluation(p, jnp.array([1, 1]), r)
    np.testing.assert_allclose(v_bad, [0.9 / 0.19, 1 / 0.19], rtol=1e-5)


def test_policy_iteration_warm_start_and_jit():
    p = two_state_problem()
    r = jnp.array([1.0, 0.0])
    pol, v, n = jax.jit(lambda r, p0: policy_iteration(p, r, p0))(r, jnp.array([0, 1]))
    np.testing.assert_array_equal(pol, [0, 1])
    assert int(n) == 1  # already optimal: one evaluation, no switch


# ----------------------------------------------------------------- likelihood golden values
def test_discrete_likelihood_matches_hand_computation():
    p = two_state_problem()
    q = jnp.array([[0.0, 1.0], [2.0, 0.0]])
    d = Demonstrations(states=np.array([0, 1, 0]), actions=np.array([1, 0, 0]))
    alpha = 2.0
    # softmax(2·[0, 1]) = [1, e²] / (1 + e²); softmax(2·[2, 0]) = [e⁴, 1] / (1 + e⁴)
    expected = (
        math.log(math.exp(2) / (1 + math.exp(2)))
        + math.log(math.exp(4) / (1 + math.exp(4)))
        + math.log(1 / (1 + math.exp(2)))
    )
    assert float(log_likelihood(p, d, q, alpha)) == pytest.approx(expected, rel=1e-6)


def test_continuous_likelihood_matches_hand_computation_on_three_transitions():
    t = np.full((2, 2, 2), 0.5)
    space = ActionSpace.angle()
    p = Problem.continuous(t, action_space=space, means=[0.0, math.pi], sigma=0.5, gamma=0.9)
    q = jnp.array([[1.0, 0.0], [0.0, 0.5]])
    d = Demonstrations(states=np.array([0, 1, 1]), actions=np.array([0.1, 3.0, 6.2]))
    alpha = 1.5

    def phi(x):  # wrapped normal, σ = 0.5: images beyond ±2π are below 1e-30
        return sum(
            math.exp(-0.5 * ((x + 2 * math.pi * m) / 0.5) ** 2) / (0.5 * math.sqrt(2 * math.pi))
            for m in (-1, 0, 1)
        )

    def p_k(row):
        e = [math.exp(alpha * v) for v in row]
        return [x / sum(e) for x in e]

    expected = 0.0
    for s, a in [(0, 0.1), (1, 3.0), (1, 6.2)]:
        w = p_k(np.asarray(q[s]).tolist())
        expected += math.log(w[0] * phi(a - 0.0) + w[1] * phi(a - math.pi))
    assert float(log_likelihood(p, d, q, alpha)) == pytest.approx(expected, rel=1e-5)


def test_model_log_density_is_prior_plus_likelihood():
    p = two_state_problem()
    d = Demonstrations(states=np.array([0, 1]), actions=np.array([1, 0]))
    r = jnp.array([0.0, 1.0])
    lp, _ = log_density(birl_model, (p, d), {"r_max": 2.0, "alpha": 1.0}, {"reward": r})
    expected = 2 * math.log(1 / 4.0) + float(log_likelihood(p, d, optimal_q(p, r), 1.0))
    assert float(lp) == pytest.approx(expected, rel=1e-5)
    lp_g, _ = log_density(
        birl_model, (p, d), {"prior": "gaussian", "sigma": 2.0, "alpha": 1.0}, {"reward": r}
    )
    normal = -0.5 * (0.25) - 2 * math.log(2.0 * math.sqrt(2 * math.pi))
    assert float(lp_g) == pytest.approx(normal + expected - 2 * math.log(1 / 4.0), rel=1e-5)


# ----------------------------------------------------------------- Monte Carlo transitions
def test_monte_carlo_model_is_cached_and_unbiased(rng):
    # s' = s + 1 (mod 3) when cos(a) > 0: under N(0, 0.1²) that has probability ~1.
    def sim(s, a, rng):
        return np.where(np.cos(a) > 0, (s + 1) % 3, s)

    model = MonteCarloTransitionModel(sim, 3, ActionSpace.angle(), 0.1, rng=rng)
    assert model.add([0.0, math.pi]).tolist() == [0, 1]
    assert model.add([2 * math.pi, math.pi]).tolist() == [0, 1]  # cached (2π wraps to 0)
    t = model.transition()
    np.testing.assert_allclose(t[:, 0], np.roll(np.eye(3), 1, axis=1))
    np.testing.assert_allclose(t[:, 1], np.eye(3))
    model.refine(50)
    assert model.counts.sum() == 3 * 2 * 250
    problem = model.problem(0.9)
    assert problem.is_continuous and problem.num_actions == 2


def test_monte_carlo_error_shrinks_like_one_over_sqrt_n():
    # Half-plane simulator: P(move) = Φ(μ / σ) for the candidate N(μ, σ²) on a line.
    space = ActionSpace(low=-1.0, high=1.0)

    def sim(s, a, rng):
        return (a > 0).astype(int)

    from scipy.stats import norm

    exact = norm.cdf(0.05 / 0.1)
    errs = []
    for n in (250, 1000, 4000, 16000):
        e = []
        for seed in range(20):
            m = MonteCarloTransitionModel(
                sim, 2, space, 0.1, samples_per_candidate=n, rng=np.random.default_rng(seed)
            )
            m.add([0.05])
            e.append(m.transition()[0, 0, 1] - exact)
        errs.append(np.sqrt(np.mean(np.square(e))))
    ratios = np.array(errs[:-1]) / np.array(errs[1:])
    # RMS error ∝ 1/√n → ratio 2 per ×4 samples; 20 replicates give ±~30% on each RMS.
    assert np.all((ratios > 1.3) & (ratios < 3.0)), ratios
    se = math.sqrt(exact * (1 - exact) / 16000)
    assert errs[-1] < 2 * se


# ----------------------------------------------------------------- validation
def test_problem_rejects_bad_input():
    good = np.full((2, 2, 2), 0.5)
    with pytest.raises(ValueError, match=r"shape \(S, A, S\).*got shape \(2, 2\)"):
        Problem.from_tabular(np.ones((2, 2)))
    with pytest.raises(ValueError, match=r"got shape \(2, 2, 3\)"):
        Problem.from_tabular(np.full((2, 2, 3), 1 / 3))
    bad = good.copy()
    bad[1, 0] = [0.5, 0.6]
    with pytest.raises(ValueError, match=r"T\[1, 0, :\] sums to 1\.1"):
        Problem.from_tabular(bad)
    neg = good.copy()
    neg[0, 1] = [1.5, -0.5]
    with pytest.raises(ValueError, match=r"negative probability T\[0, 1, 1\]"):
        Problem.from_tabular(neg)
    nan = good.copy()
    nan[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        Problem.from_tabular(nan)
    for g in (1.0, -0.1, 1.5):
        with pytest.raises(ValueError, match=rf"gamma must lie in \[0, 1\); got {g}"):
            Problem.from_tabular(good, gamma=g)
    with pytest.raises(ValueError, match=r"means must have shape \(K,\) = \(2,\)"):
        Problem.continuous(good, action_space=ActionSpace.angle(), means=[0.0, 1.0, 2.0])
    with pytest.raises(ValueError, match="sigma must be a positive, finite number; got 0"):
        Problem.continuous(good, action_space=ActionSpace.angle(), means=[0.0, 1.0], sigma=0)
    with pytest.raises(ValueError, match=r"candidate means must lie in \[-1.0, 1.0\]"):
        Problem.continuous(good, action_space=ActionSpace(low=-1, high=1), means=[0.0, 2.0])
    with pytest.raises(ValueError, match=r"features must have shape \(S, F\) with S = 2"):
        Problem.from_tabular(good, features=np.ones((3, 2)))
    with pytest.raises(ValueError, match="low < high"):
        ActionSpace(low=1.0, high=1.0)


def test_demonstrations_are_validated_against_the_problem():
    p = two_state_problem()
    with pytest.raises(ValueError, match=r"same shape; got states \(2,\) and actions \(3,\)"):
        Demonstrations(np.array([0, 1]), np.array([0, 1, 1]))
    with pytest.raises(
        ValueError, match=r"state out of range at pair 1: got 5, expected .*\[0, 2\)"
    ):
        Demonstrations(np.array([0, 5]), np.array([0, 1])).validate(p)
    with pytest.raises(ValueError, match=r"action out of range at pair 0: got 2"):
        Demonstrations(np.array([0, 1]), np.array([2, 1])).validate(p)
    with pytest.raises(ValueError, match="integer action indices"):
        Demonstrations(np.array([0, 1]), np.array([0.5, 1.0])).validate(p)
    t = np.full((2, 2, 2), 0.5)
    pc = Problem.continuous(t, action_space=ActionSpace(low=-1, high=1), means=[-1.0, 1.0])
    with pytest.raises(ValueError, match=r"action at pair 1 is nan; expected a number"):
        Demonstrations(np.array([0, 1]), np.array([0.5, np.nan])).validate(pc)
    with pytest.raises(
        ValueError, match=r"outside the action space at pair 0: got 1.5, .*\[-1.0, 1.0\]"
    ):
        Demonstrations(np.array([0, 1]), np.array([1.5, 0.0])).validate(pc)
    pa = Problem.continuous(t, action_space=ActionSpace.angle(), means=[0.0, 3.0])
    with pytest.raises(ValueError, match=r"got 6.5, expected a value in \[0.0, 6.28"):
        Demonstrations(np.array([0, 1]), np.array([6.5, 0.0])).validate(pa)


def test_model_rejects_bad_hyperparameters():
    p = two_state_problem()
    d = Demonstrations(np.array([0]), np.array([1]))
    r = {"reward": jnp.zeros(2)}
    for kw, msg in [
        ({"r_max": 0.0}, "r_max must be a positive number; got 0.0"),
        ({"r_max": -1}, "r_max must be a positive number; got -1"),
        ({"prior": "gaussian", "sigma": -2.0}, "sigma must be a positive number; got -2.0"),
        ({"alpha": 0}, "alpha must be a positive number; got 0"),
        ({"prior": "laplace"}, r"unknown prior 'laplace'; expected one of \('uniform', 'gaussian'"),
    ]:
        with pytest.raises(ValueError, match=msg):
            log_density(birl_model, (p, d), kw, r)
    with pytest.raises(TypeError, match="first argument must be a birl Problem"):
        log_density(birl_model, (np.ones(3), d), {}, r)


@pytest.mark.parametrize("block", [1, 3, 4, 32], ids=["b1", "b3-overlap", "b4", "b-over-S"])
@pytest.mark.parametrize("sparse", [False, True], ids=["dense", "neighbourhoods"])
def test_policy_inverse_by_blocks_matches_lapack(sparse, block):
    """The blocked Woodbury inverse equals ``inv(I − γT_π)`` for blocks that divide S, that
    do not (the last block overlaps the one before), of one row and larger than S."""
    from birl.domains import objectworld
    from birl.models.mdp import policy_inverse, policy_inverse_by_blocks

    if sparse:
        problem = objectworld.levine(n=5, determinism=0.7, seed=0).problem  # S = 25
    else:
        rng = np.random.default_rng(4)
        problem = Problem.from_tabular(rng.dirichlet(np.ones(8), size=(8, 3)), gamma=0.95)
    n = problem.num_states
    policy = jnp.asarray(np.random.default_rng(1).integers(problem.num_actions, size=n))
    t_pi = np.asarray(problem.transition, np.float64)[np.arange(n), np.asarray(policy)]
    exact = np.linalg.inv(np.eye(n) - problem.gamma * t_pi)
    fn = jax.jit(lambda pol: policy_inverse_by_blocks(problem, pol, block))
    got = np.asarray(fn(policy))
    np.testing.assert_allclose(got, exact, rtol=0, atol=2e-5 * np.abs(exact).max())
    np.testing.assert_allclose(got, np.asarray(policy_inverse(problem, policy)), atol=1e-4)


def test_gauss_jordan_golden():
    """``c⁻¹ y`` for a 2 × 2 system solved by hand: c = [[2, 1], [1, 3]], det 5."""
    from birl.models.mdp import _gauss_jordan

    c = jnp.array([[2.0, 1.0], [1.0, 3.0]])
    y = jnp.array([[1.0, 0.0, 5.0], [0.0, 1.0, 5.0]])
    # c⁻¹ = [[3, −1], [−1, 2]] / 5; c⁻¹ (5, 5) = (2, 1)
    want = np.array([[0.6, -0.2, 2.0], [-0.2, 0.4, 1.0]])
    np.testing.assert_allclose(np.asarray(_gauss_jordan(c, y)), want, atol=1e-6)


def test_log_likelihood_gathers_before_or_after_normalising_alike():
    """Fewer pairs than states (rows gathered, then normalised) and more pairs than states
    (all rows normalised, then gathered) give the same log-likelihood, for discrete and
    continuous problems."""
    from birl.domains import objectworld

    w = objectworld.levine(n=4, determinism=0.7, seed=0)  # S = 16
    q = jax.random.normal(jax.random.key(0), (16, w.problem.num_actions))
    few = Demonstrations(states=np.array([3, 3, 7]), actions=np.array([0, 2, 4]))
    many = Demonstrations(states=np.tile(few.states, 8), actions=np.tile(few.actions, 8))
    lf, lm = log_likelihood(w.problem, few, q, 2.0), log_likelihood(w.problem, many, q, 2.0)
    ref = jax.nn.log_softmax(2.0 * q, axis=-1)[few.states, few.actions].sum()
    np.testing.assert_allclose(float(lf), float(ref), rtol=1e-6)
    np.testing.assert_allclose(float(lm), 8 * float(ref), rtol=1e-6)
    # continuous: one pair on two states, then the same pair four times
    space = ActionSpace.angle()
    pc = Problem.continuous(
        np.full((2, 2, 2), 0.5), action_space=space, means=[0.0, math.pi], sigma=0.5, gamma=0.9
    )
    qc = jnp.array([[1.0, 0.0], [0.0, 0.5]])
    one = Demonstrations(states=np.array([1]), actions=np.array([3.0]))
    four = Demonstrations(states=np.array([1, 1, 1, 1]), actions=np.full(4, 3.0))
    l1, l4 = log_likelihood(pc, one, qc, 1.5), log_likelihood(pc, four, qc, 1.5)
    np.testing.assert_allclose(float(l4), 4 * float(l1), rtol=1e-6)


# ----------------------------------------------------------------- policy iteration always ends
def _tie_problem(seed=3, num_states=4, num_actions=2):
    t = np.random.default_rng(seed).dirichlet(np.ones(num_states), size=(num_states, num_actions))
    return Problem.from_tabular(t.astype(np.float32), gamma=0.9)


@pytest.mark.parametrize("scale", [1e3, 1e6, 1e9])
def test_policy_iteration_ends_on_huge_float32_rewards(scale):
    # A constant reward ties every candidate; float32 noise in V = 10·scale exceeds the
    # switching tolerance, and plain policy iteration cycles until its cap 10·(S + K).
    from birl.domains import objectworld

    problem = objectworld.thesis(setting=2, seed=0).problem  # S = 25, K = 16
    cap = 10 * (problem.num_states + problem.num_actions)
    solve = jax.jit(lambda r: policy_iteration(problem, r, full_output=True))
    out = solve(np.full(problem.num_states, scale, np.float32))
    assert int(out.num_iter) <= problem.num_states + problem.num_actions + 60 < cap
    assert np.all(np.isfinite(np.asarray(out.value)))
    np.testing.assert_allclose(out.value, scale / (1 - 0.9), rtol=1e-4)
    # Reported: the loop ended only once the tolerance was widened.
    if int(out.num_iter) > problem.num_states + problem.num_actions:
        assert not bool(out.converged) and float(out.tol) > 1e-5


def _corridor(num_states=6):
    """Left/right moves on a line, reward at the right end: from "all left", Howard's policy
    iteration switches one more state per step, so it needs ``num_states`` steps."""
    t = np.zeros((num_states, 2, num_states), np.float32)
    for s in range(num_states):
        t[s, 0, max(s - 1, 0)] = t[s, 1, min(s + 1, num_states - 1)] = 1.0
    reward = np.zeros(num_states, np.float32)
    reward[-1] = 1.0
    return Problem.from_tabular(t, gamma=0.9), reward


def test_policy_iteration_reports_and_warns_when_it_widens_its_tolerance():
    # Deterministic: the corridor's advantages (≥ 0.01) are far above float32 rounding, so
    # with patience=1 the loop is still switching when the tolerance is widened.
    p, r = _corridor()
    ok = policy_iteration(p, r, full_output=True)
    assert int(ok.num_iter) == 6 and bool(ok.converged) and float(ok.tol) == pytest.approx(1e-5)
    with pytest.warns(RuntimeWarning, match=r"policy iteration did not converge at tol=1e-05"):
        pol, v, n = policy_iteration(p, r, patience=1)
    np.testing.assert_array_equal(pol, ok.policy)  # still the optimum, here
    out = jax.jit(lambda r: policy_iteration(p, r, patience=1, full_output=True))(r)
    assert not bool(out.converged) and float(out.tol) > 1e-5
    np.testing.assert_array_equal(out.policy, pol)
    # A hard cap is reported the same way.
    with pytest.warns(RuntimeWarning, match="did not converge"):
        policy_iteration(p, r, max_iter=2)
    with pytest.raises(ValueError, match="max_iter must be an integer >= 1; got 0"):
        policy_iteration(p, r, max_iter=0)


def test_policy_iteration_on_float32_ties_ends_and_says_whether_it_converged():
    # A constant reward of 1e6 ties every candidate up to float32 rounding (≈ 1 at V = 1e7):
    # on some CPUs the noise cycles the plain tolerance, on others it ties exactly. Either
    # way the loop ends, and it warns exactly when it reports no convergence.
    p = _tie_problem()
    r = np.full(4, 1e6, np.float32)
    out = jax.jit(lambda r: policy_iteration(p, r, full_output=True))(r)
    assert int(out.num_iter) < 40
    # converged exactly when the tolerance was never widened
    assert bool(out.converged) == (float(out.tol) == pytest.approx(1e-5))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        pol, _, _ = policy_iteration(p, r)
    warned = any("did not converge" in str(w.message) for w in caught)
    assert warned == (not bool(out.converged))
    np.testing.assert_array_equal(out.policy, pol)


def test_optimal_policy_and_evd_return_on_huge_rewards():
    from birl.domains import objectworld
    from birl.reports.metrics import evd, optimal_policy

    world = objectworld.levine(n=8, determinism=0.7, seed=0)
    r = np.full(world.num_states, 1e6)
    pol = optimal_policy(world.problem, r)
    assert pol.shape == (world.num_states,)
    value = evd(world.problem, r, learned_reward=r)
    assert np.isfinite(value) and abs(value) < 1e-6 * 1e7
