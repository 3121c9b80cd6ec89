"""GPIRL: kernel, log posterior and its gradient, inducing points, angle discretisation, fit."""

import math
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from birl.inference.gpirl_fit import GPIRLConfig, fit_gpirl
from birl.inference.lbfgs import fit_maxent
from birl.models import ActionSpace, Demonstrations, Problem
from birl.models.gpirl import (
    GPIRLParams,
    ard_kernel,
    discretise_angle_problem,
    gpirl_reward,
    gpirl_terms,
    select_inducing_states,
)
from birl.models.maxent import maxent_log_likelihood, state_action_counts


@pytest.fixture
def x64():
    """Float64 for the duration of a test (restored afterwards)."""
    with jax.enable_x64(True):
        yield


def random_problem(rng, num_states, num_actions, gamma=0.8):
    t = rng.random((num_states, num_actions, num_states)) ** 3
    t /= t.sum(-1, keepdims=True)
    return Problem.from_tabular(t, gamma=gamma)


def random_params(rng, m, f):
    return GPIRLParams(
        u=jnp.asarray(rng.normal(size=m)),
        log_inv_widths=jnp.asarray(rng.normal(scale=0.5, size=f)),
        log_rbf_var=jnp.asarray(0.3),
        log_noise_var=jnp.asarray(np.log(0.05)),
    )


def grid_world(n, *, determinism=0.7, gamma=0.9):
    """``n × n`` grid, 5 actions; the reward is +1 near (0, 0) or near (n−1, n−1), else 0 —
    not linear in the features (the distances to the two corners)."""
    moves = [(0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)]
    s = np.arange(n * n)
    x, y = s % n, s // n
    succ = np.stack(
        [np.clip(y + dy, 0, n - 1) * n + np.clip(x + dx, 0, n - 1) for dx, dy in moves], 1
    )
    t = np.zeros((n * n, 5, n * n))
    for a in range(5):
        for b in range(5):
            np.add.at(t, (s, a, succ[:, b]), determinism if a == b else (1 - determinism) / 4)
    d0 = np.hypot(x, y)
    d1 = np.hypot(n - 1 - x, n - 1 - y)
    reward = ((d0 < 1.5) | (d1 < 1.5)).astype(float)
    return Problem.from_tabular(t, gamma=gamma, features=np.stack([d0, d1], 1)), reward


def deterministic_demos(problem, reward, rng, num_trajectories, length):
    from birl.models import policy_iteration

    policy = np.asarray(policy_iteration(problem, jnp.asarray(reward, jnp.float32))[0])
    t = np.asarray(problem.transition, np.float64)
    states = np.zeros((num_trajectories, length), np.int64)
    s = rng.integers(problem.num_states, size=num_trajectories)
    for j in range(length):
        states[:, j] = s
        s = np.array(
            [rng.choice(problem.num_states, p=t[i, policy[i]] / t[i, policy[i]].sum()) for i in s]
        )
    return Demonstrations(states, policy[states])


def local_evd(problem, true_reward, learned_reward):
    """``mean_s (V^{π*_E}(s) − V^{π_L}(s))`` under the true reward (Levine's valuescore)."""
    from birl.models import policy_evaluation, policy_iteration

    with jax.enable_x64(True):
        p = problem.replace(transition=np.asarray(problem.transition, np.float64))
        r_true = jnp.asarray(true_reward, jnp.float64)
        pe = policy_iteration(p, r_true)[0]
        pl = policy_iteration(p, jnp.asarray(learned_reward, jnp.float64))[0]
        gap = policy_evaluation(p, pe, r_true) - policy_evaluation(p, pl, r_true)
        return float(jnp.mean(gap))


try:
    from birl.reports.metrics import evd
except ImportError:  # pragma: no cover - the reports package is optional here
    evd = local_evd


# ------------------------------------------------------------------ kernel and posterior
def test_ard_kernel_matches_formula(x64):
    x = np.array([[0.0, 1.0], [1.0, 1.0], [0.0, 3.0]])
    z = np.array([[0.0, 1.0], [2.0, 0.0]])
    lam, beta, nu = np.array([0.5, 2.0]), 1.5, 0.1
    c = math.exp(-0.5 * nu * lam.sum())

    def k(a, b):
        return beta * math.exp(-0.5 * np.sum(lam * (a - b) ** 2))

    k_xx = ard_kernel(x, x, lam, beta, nu, same=True)
    expected = np.array(
        [[k(a, b) * (1.0 if i == j else c) for j, b in enumerate(x)] for i, a in enumerate(x)]
    )
    np.testing.assert_allclose(k_xx, expected, rtol=1e-12)
    np.testing.assert_allclose(np.diag(k_xx), beta)
    # K_fu: every state–inducing pair is distinct, even at identical features (row 0 = z 0).
    k_xz = ard_kernel(x, z, lam, beta, nu, same=False)
    np.testing.assert_allclose(k_xz, [[c * k(a, b) for b in z] for a in x], rtol=1e-12)
    assert k_xz[0, 0] == pytest.approx(beta * c)
    with pytest.raises(ValueError, match=r"needs x1 \(n1, F\), x2 \(n2, F\) and inv_widths \(F,\)"):
        ard_kernel(x, z, np.ones(3), beta, nu, same=False)
    with pytest.raises(ValueError, match="same=True needs x1 and x2 of one shape"):
        ard_kernel(x, z, lam, beta, nu, same=True)


def test_gpirl_terms_match_numpy(x64):
    rng = np.random.default_rng(0)
    problem = random_problem(rng, 7, 3)
    features = rng.normal(size=(7, 2))
    inducing = np.array([1, 3, 4])
    counts = np.zeros((7, 3))
    counts[1, 0], counts[3, 2], counts[4, 1] = 2, 1, 3
    params = random_params(rng, 3, 2)
    terms = gpirl_terms(problem, counts, features, inducing, params)

    lam, beta, nu = np.exp(params.log_inv_widths), np.exp(0.3), 0.05
    x_u = features[inducing]
    k_uu = np.asarray(ard_kernel(x_u, x_u, lam, beta, nu, same=True))
    k_fu = np.asarray(ard_kernel(features, x_u, lam, beta, nu, same=False))
    u = np.asarray(params.u)
    k_inv = np.linalg.inv(k_uu)
    reward = k_fu @ k_inv @ u
    gp = (
        -0.5 * u @ k_inv @ u
        - 0.5 * np.linalg.slogdet(k_uu)[1]
        - 1.5 * math.log(2 * math.pi)
        - 0.5 * np.trace(k_inv @ k_inv)
    )
    np.testing.assert_allclose(terms.reward, reward, rtol=1e-10)
    np.testing.assert_allclose(gpirl_reward(params, features, x_u), reward, rtol=1e-10)
    assert float(terms.gp_log_prior) == pytest.approx(gp, rel=1e-10)
    assert float(terms.hyper_log_prior) == pytest.approx(-np.sum(np.log1p(lam)), rel=1e-12)
    ll = maxent_log_likelihood(problem, counts, reward)
    assert float(terms.log_likelihood) == pytest.approx(float(ll), rel=1e-10)
    assert float(terms.log_posterior) == pytest.approx(float(ll) + gp - np.sum(np.log1p(lam)))
    with_noise = gpirl_terms(problem, counts, features, inducing, params, noise_prior_weight=2.0)
    assert float(with_noise.hyper_log_prior - terms.hyper_log_prior) == pytest.approx(-(nu**2))


def test_log_posterior_gradient_matches_finite_differences(x64):
    rng = np.random.default_rng(1)
    problem = random_problem(rng, 9, 3, gamma=0.85)
    features = rng.normal(size=(9, 3))
    inducing = np.array([0, 2, 5, 7])
    counts = np.zeros((9, 3))
    np.add.at(counts, (rng.integers(9, size=15), rng.integers(3, size=15)), 1)
    params = random_params(rng, 4, 3)

    def f(flat):
        p = GPIRLParams(flat[:4], flat[4:7], flat[7], flat[8])
        return gpirl_terms(
            problem, counts, features, inducing, p, noise_prior_weight=1.0
        ).log_posterior

    f = jax.jit(f)
    x0 = jnp.concatenate(
        [params.u, params.log_inv_widths, jnp.stack([params.log_rbf_var, params.log_noise_var])]
    )
    g = np.asarray(jax.grad(f)(x0))
    h = 1e-6
    fd = np.array([(f(x0 + h * e) - f(x0 - h * e)) / (2 * h) for e in np.eye(9)])
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-7)


def test_gpirl_terms_errors(x64):
    rng = np.random.default_rng(2)
    problem = random_problem(rng, 5, 2)
    params = random_params(rng, 2, 2)
    counts = np.zeros((5, 2))
    with pytest.raises(ValueError, match=r"features must have shape \(S, F\) with S = 5"):
        gpirl_terms(problem, counts, np.ones((4, 2)), np.array([0, 1]), params)
    with pytest.raises(ValueError, match="params do not fit: u .* for 3 inducing states"):
        gpirl_terms(problem, counts, np.ones((5, 2)), np.array([0, 1, 2]), params)


# ------------------------------------------------------------------ inducing states
def test_select_inducing_states_pads_demonstrated_states():
    demos = Demonstrations(np.array([[3, 3, 7], [1, 7, 9]]), np.zeros((2, 3), int))
    a = select_inducing_states(jax.random.key(0), demos, 20, 8)
    assert a.shape == (8,)
    assert np.all(np.diff(a) > 0)
    assert {1, 3, 7, 9} <= set(a.tolist())
    np.testing.assert_array_equal(a, select_inducing_states(jax.random.key(0), demos, 20, 8))
    assert not np.array_equal(a, select_inducing_states(jax.random.key(1), demos, 20, 8))
    # More distinct demonstrated states than requested: all kept, none added.
    np.testing.assert_array_equal(
        select_inducing_states(jax.random.key(0), demos, 20, 2), [1, 3, 7, 9]
    )
    # Capped at the number of states.
    np.testing.assert_array_equal(
        select_inducing_states(jax.random.key(0), demos, 10, 64), np.arange(10)
    )
    with pytest.raises(ValueError, match="num_inducing must be an integer >= 1; got 0"):
        select_inducing_states(jax.random.key(0), demos, 20, 0)
    with pytest.raises(ValueError, match=r"demonstration states must lie in \[0, 5\)"):
        select_inducing_states(jax.random.key(0), demos, 5, 8)


# ------------------------------------------------------------------ angle discretisation
def angle_problem(rng, num_candidates=16, num_states=6):
    t = rng.random((num_states, num_candidates, num_states))
    t /= t.sum(-1, keepdims=True)
    space = ActionSpace.angle()
    return Problem.continuous(
        t, action_space=space, means=space.grid(num_candidates), features=np.eye(num_states)
    )


def test_discretise_angle_problem_picks_the_compass_candidates():
    rng = np.random.default_rng(3)
    problem = angle_problem(rng)
    disc = discretise_angle_problem(problem)
    np.testing.assert_array_equal(disc.candidates, np.arange(0, 16, 2))
    np.testing.assert_allclose(disc.directions, np.arange(8) * np.pi / 4)
    assert not disc.problem.is_continuous
    assert disc.problem.num_actions == 8
    np.testing.assert_allclose(
        disc.problem.transition, np.asarray(problem.transition)[:, ::2, :], rtol=1e-6
    )
    np.testing.assert_array_equal(disc.problem.features, problem.features)
    angles = np.array([0.1, 2 * np.pi - 0.1, np.pi / 4 + 0.3, np.pi + 0.3, 3 * np.pi / 2, 5.6])
    np.testing.assert_array_equal(disc.action_index(angles), [0, 0, 1, 4, 6, 7])
    demos = Demonstrations(np.array([[0, 1, 2]]), np.array([[0.1, 3.0, 6.2]]))
    mapped = disc.demonstrations(demos)
    np.testing.assert_array_equal(mapped.actions, [[0, 4, 0]])
    np.testing.assert_array_equal(mapped.states, demos.states)
    mapped.validate(disc.problem)
    # The nearest candidate is used when the grid is finer than the compass.
    fine = discretise_angle_problem(angle_problem(rng, num_candidates=32))
    np.testing.assert_array_equal(fine.candidates, np.arange(0, 32, 4))


def test_discretise_angle_problem_errors():
    rng = np.random.default_rng(4)
    msg = "no candidate mean near direction 1.5708: the nearest is 1.0472"
    with pytest.raises(ValueError, match=msg):
        discretise_angle_problem(angle_problem(rng, num_candidates=6))
    t = rng.random((3, 2, 3))
    t /= t.sum(-1, keepdims=True)
    with pytest.raises(ValueError, match="needs a continuous birl Problem"):
        discretise_angle_problem(Problem.from_tabular(t))
    line = Problem.continuous(t, action_space=ActionSpace(low=-1.0, high=1.0), means=[-1.0, 1.0])
    with pytest.raises(ValueError, match="needs a circular action space"):
        discretise_angle_problem(line)
    with pytest.raises(ValueError, match="num_directions must be an integer >= 2; got 1"):
        discretise_angle_problem(angle_problem(rng), num_directions=1)


def test_gpirl_on_the_discretised_thesis_world():
    objectworld = pytest.importorskip("birl.domains.objectworld")
    world = objectworld.thesis(setting=1, seed=0)
    disc = discretise_angle_problem(world.problem)
    np.testing.assert_allclose(
        np.asarray(world.problem.means)[disc.candidates], np.arange(8) * np.pi / 4
    )
    demos = world.demonstrations(jax.random.key(0))
    mapped = disc.demonstrations(demos)
    gap = np.abs(np.mod(demos.actions - disc.directions[mapped.actions] + np.pi, 2 * np.pi) - np.pi)
    assert np.all(gap <= np.pi / 8 + 1e-12)
    fit = fit_gpirl(disc.problem, mapped, world.features, rng_key=jax.random.key(0), restarts=2)
    assert fit.reward.shape == (world.num_states,)
    assert np.all(np.isfinite(fit.reward))
    # The learned state reward is evaluated on the lifted (continuous) MDP.
    assert np.isfinite(evd(world.problem, world.true_reward, fit.reward))


# ------------------------------------------------------------------ the fit
def test_fit_gpirl_small_gridworld():
    problem, reward = grid_world(5)
    demos = deterministic_demos(problem, reward, np.random.default_rng(5), 10, 6)
    fit = fit_gpirl(problem, demos, rng_key=jax.random.key(0), num_inducing=12, restarts=2)
    assert fit.reward.shape == (25,)
    assert fit.u.shape == fit.inducing_states.shape
    assert fit.inducing_states.shape[0] >= 12
    assert fit.hyperparameters["inv_widths"].shape == (2,)
    assert fit.hyperparameters["noise_var"] == pytest.approx(1e-2)
    assert fit.restart_log_posteriors.shape == (3,)
    assert fit.log_posterior >= fit.restart_log_posteriors.max() - 1e-9
    assert fit.converged
    # Same key, same fit.
    again = fit_gpirl(problem, demos, rng_key=jax.random.key(0), num_inducing=12, restarts=2)
    np.testing.assert_array_equal(fit.reward, again.reward)
    # The corners the expert seeks get the largest learned reward.
    assert fit.reward[[0, 24]].min() > np.median(fit.reward)


def test_fit_gpirl_learns_the_noise_when_asked():
    problem, reward = grid_world(4)
    demos = deterministic_demos(problem, reward, np.random.default_rng(6), 6, 5)
    cfg = GPIRLConfig(learn_noise=True, learn_rbf=False, rbf_init=3.0)
    fit = fit_gpirl(
        problem, demos, rng_key=jax.random.key(1), num_inducing=6, restarts=1, config=cfg
    )
    assert fit.hyperparameters["rbf_var"] == pytest.approx(3.0)
    assert fit.hyperparameters["noise_var"] != pytest.approx(1e-2)


def test_fit_gpirl_errors():
    problem, reward = grid_world(3)
    demos = Demonstrations(np.array([0, 4]), np.array([1, 3]))
    key = jax.random.key(0)
    with pytest.raises(TypeError, match="config must be a GPIRLConfig"):
        fit_gpirl(problem, demos, rng_key=key, config={"rbf_init": 1.0})
    with pytest.raises(ValueError, match="restarts must be an integer >= 1"):
        fit_gpirl(problem, demos, rng_key=key, restarts=0)
    with pytest.raises(ValueError, match="num_inducing must be an integer >= 1"):
        fit_gpirl(problem, demos, rng_key=key, num_inducing=0)
    with pytest.raises(ValueError, match="needs state features"):
        fit_gpirl(problem.replace(features=None), demos, rng_key=key)
    with pytest.raises(ValueError, match="GPIRLConfig.noise_var must be a positive number"):
        GPIRLConfig(noise_var=0.0)
    with pytest.raises(ValueError, match="discretise_angle_problem"):
        cont = angle_problem(np.random.default_rng(0))
        fit_gpirl(cont, Demonstrations(np.array([0]), np.array([0.5])), rng_key=key)
    with pytest.raises(ValueError, match="action out of range"):
        fit_gpirl(problem, Demonstrations(np.array([0]), np.array([7])), rng_key=key)
    assert state_action_counts(problem, demos).sum() == 2


# ------------------------------------------------------------------ the published finding
@pytest.mark.slow
def test_gpirl_beats_maxent_on_levine_objectworld_with_discrete_features():
    """Levine et al. (2011): with discrete features GPIRL's EVD is far below MaxEnt's.

    n = 16, determinism 0.7, 16 demonstrations of length 8, seeds 0–3.
    """
    objectworld = pytest.importorskip("birl.domains.objectworld")
    rows = []
    for seed in range(4):
        world = objectworld.levine(n=16, determinism=0.7, seed=seed, discrete_features=True)
        demos = world.demonstrations(jax.random.key(seed), num_trajectories=16, length=8)
        start = time.perf_counter()
        gp = fit_gpirl(world.problem, demos, world.features, rng_key=jax.random.key(seed))
        t_gp = time.perf_counter() - start
        start = time.perf_counter()
        me = fit_maxent(world.problem, demos, world.features, rng_key=jax.random.key(seed))
        t_me = time.perf_counter() - start
        rows.append(
            (
                evd(world.problem, world.true_reward, gp.reward),
                evd(world.problem, world.true_reward, me.reward),
                t_gp,
                t_me,
            )
        )
    rows = np.array(rows)
    mean = rows.mean(0)
    print(
        f"\nEVD per seed GPIRL {np.round(rows[:, 0], 3)}, MaxEnt {np.round(rows[:, 1], 3)}; "
        f"mean GPIRL {mean[0]:.3f}, MaxEnt {mean[1]:.3f}; wall s GPIRL "
        f"{np.round(rows[:, 2], 1)}, MaxEnt {np.round(rows[:, 3], 1)}"
    )
    assert mean[0] < 0.25 * mean[1], rows
    assert mean[0] < 2.0, rows
