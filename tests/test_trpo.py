"""TRPO solver: Fisher products, CG, trust region, warm starts, kernel protocol, acceptance."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from numpyro.infer import MCMC

from birl.inference import PolicyWalk, random_walk_candidates
from birl.inference.solvers import trpo_cache as tc
from birl.inference.solvers.trpo import (
    TRPOConfig,
    TRPODivergenceError,
    TRPOPolicyState,
    TRPOSolver,
    conjugate_gradient,
    fisher_vector_product,
    gae,
    gaussian_fisher_product,
    gaussian_kl,
    mlp_jacobian,
    trpo_policy_value,
    trpo_solve,
    trpo_step,
)
from birl.inference.solvers.trpo_cache import (
    coupled_rows,
    estimate_rows,
    rank_one_update,
    refresh_values,
    walk_columns,
)
from birl.inference.solvers.trpo_config import walk_reach
from birl.inference.solvers.trpo_policy import (
    mlp_forward,
    num_parameters,
    policy_inputs,
    policy_means,
)
from birl.models import (
    ActionSpace,
    Demonstrations,
    MonteCarloTransitionModel,
    birl_model,
    policy_iteration,
)

TINY = dict(
    hidden_sizes=(8,),
    batch_size=400,
    horizon=10,
    cold_iterations=10,
    warm_iterations=3,
    policy_samples=100,
    cache_samples=50,
    walk_steps=4,
    init_fit_iterations=50,
)


def grid_simulator(n, stride=1.0, move_prob=0.9):
    """An n×n grid with an angle action: with probability ``move_prob`` move along θ, else
    along a uniform angle; the displacement ``stride·(cos φ, sin φ)`` is rounded to the
    nearest cell and clamped to the grid (state ``s = y·n + x``)."""

    def simulate(states, actions, rng):
        follow = rng.random(states.shape) < move_prob
        phi = np.where(follow, actions, rng.uniform(0.0, 2 * np.pi, states.shape))
        x = np.clip(states % n + np.rint(stride * np.cos(phi)).astype(np.int64), 0, n - 1)
        y = np.clip(states // n + np.rint(stride * np.sin(phi)).astype(np.int64), 0, n - 1)
        return y * n + x

    return simulate


def grid_problem(n, num_candidates=8, *, stride=1.0, samples=300, seed=0):
    """Lifted MDP of :func:`grid_simulator` (online Monte Carlo tensor), reward in a corner."""
    sim = grid_simulator(n, stride)
    space = ActionSpace.angle()
    model = MonteCarloTransitionModel(
        sim, n * n, space, 0.1, samples_per_candidate=samples, rng=np.random.default_rng(seed)
    )
    model.add(space.grid(num_candidates))
    s = np.arange(n * n)
    features = np.column_stack([s % n, s // n]) / (n - 1)
    reward = np.where((s % n == n - 1) & (s // n == n - 1), 1.0, 0.0)
    reward[(s % n == 0) & (s // n == n - 1)] = -1.0
    return model.problem(0.9, features=features), sim, reward


@pytest.fixture(scope="module")
def small():
    return grid_problem(3)


# ---------------------------------------------------------------------------- config
@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(max_kl=0.0), r"max_kl must be a number in \(0.0, inf\); got 0.0"),
        (dict(hidden_sizes=[32]), "hidden_sizes must be a tuple of positive integers"),
        (dict(advantage="bootstrap"), r"advantage must be one of \('model', 'critic'\)"),
        (dict(cg_iters=0), "cg_iters must be an integer >= 1; got 0"),
        (dict(gae_lambda=1.5), r"gae_lambda must be a number in \[0.0, 1.0\]"),
        (dict(batch_size=10, horizon=20), "batch_size must be at least one rollout"),
        (dict(init_policy="expert"), "init_policy must be one of"),
        (dict(warm_improvement=1), "warm_improvement must be a bool; got 1"),
        (dict(improve_fit_iterations=0), "improve_fit_iterations must be an integer >= 1"),
        (dict(warm_tol=-0.1), r"warm_tol must be a number in \[0.0, inf\); got -0.1"),
    ],
)
def test_config_rejects_bad_values(kwargs, match):
    with pytest.raises(ValueError, match=match):
        TRPOConfig(**kwargs)


def test_solver_rejects_bad_input(small):
    problem, sim, reward = small
    with pytest.raises(TypeError, match="simulator must be a callable"):
        TRPOSolver("grid")
    with pytest.raises(TypeError, match="needs a JAX PRNG key"):
        TRPOSolver(sim, config=TRPOConfig(**TINY)).init(problem, reward, None)
    discrete = problem.replace(action_space=None, means=None, sigma=None)
    with pytest.raises(ValueError, match="needs a continuous-action Problem"):
        TRPOSolver(sim).init(discrete, reward, jax.random.key(0))
    far = TRPOSolver(sim, config=TRPOConfig(walk_steps=40, walk_step_size=0.5))
    with pytest.raises(ValueError, match="must stay below half the width"):
        far.init(problem, reward, jax.random.key(0))
    with pytest.raises(ValueError, match="reward must be a finite array of shape"):
        trpo_solve(problem, sim, np.full(9, np.nan), config=TRPOConfig(**TINY), seed=0)
    bad = lambda s, a, rng: s + 100  # noqa: E731
    with pytest.raises(ValueError, match="simulator must return"):
        trpo_solve(problem, bad, reward, config=TRPOConfig(**TINY), seed=0)


# ---------------------------------------------------------------------------- maths
def test_mlp_forward_agrees_across_backends(rng):
    hs = (5, 3)
    p = rng.normal(size=num_parameters(4, hs))
    x = rng.normal(size=(6, 4))
    ref = mlp_forward(p, x, hs, np.tanh)
    # by hand: layer by layer
    w1, b1 = p[:20].reshape(5, 4), p[20:25]
    w2, b2 = p[25:40].reshape(3, 5), p[40:43]
    w3, b3 = p[43:46].reshape(1, 3), p[46:47]
    hand = (np.tanh(np.tanh(x @ w1.T + b1) @ w2.T + b2) @ w3.T + b3)[:, 0]
    np.testing.assert_allclose(ref, hand, rtol=1e-12)
    np.testing.assert_allclose(mlp_forward(torch.tensor(p), torch.tensor(x), hs, torch.tanh), ref)
    jx = mlp_forward(jnp.asarray(p, jnp.float32), jnp.asarray(x, jnp.float32), hs, jnp.tanh)
    np.testing.assert_allclose(jx, ref, atol=1e-5)


def test_gaussian_kl_and_gae_by_hand():
    t = lambda v: torch.tensor(v, dtype=torch.float64)  # noqa: E731
    kl = gaussian_kl(t(0.0), t(0.0), t(1.0), t(math.log(2)))
    # log 2 + (1 + 1) / (2·4) − ½
    assert float(kl) == pytest.approx(math.log(2) + 0.25 - 0.5, rel=1e-12)
    deltas = np.array([[1.0, 2.0, 3.0]])
    # Â_2 = 3, Â_1 = 2 + 0.45·3, Â_0 = 1 + 0.45·Â_1
    np.testing.assert_allclose(gae(deltas, 0.9, 0.5), [[1 + 0.45 * 3.35, 3.35, 3.0]])


def test_fisher_vector_product_equals_analytic_fisher(rng):
    # F = Σ_s w_s [J_μ(s)ᵀ J_μ(s) / σ² + 2 J_ℓᵀ J_ℓ] for the Gaussian MLP policy.
    cfg = TRPOConfig(hidden_sizes=(4,))
    x = torch.tensor(rng.normal(size=(5, 3)))
    n_params = num_parameters(3, cfg.hidden_sizes)
    theta = torch.tensor(rng.normal(size=n_params) * 0.7)
    theta[-1] = -0.3
    w = torch.tensor(rng.dirichlet(np.ones(5)))
    mean_old, ls_old = mlp_forward(theta, x, cfg.hidden_sizes, torch.tanh).detach(), theta[-1]

    def mean_kl(th):
        mu = mlp_forward(th, x, cfg.hidden_sizes, torch.tanh)
        return w @ gaussian_kl(mean_old, ls_old.detach(), mu, th[-1])

    jac = torch.autograd.functional.jacobian(
        lambda th: mlp_forward(th, x, cfg.hidden_sizes, torch.tanh), theta
    )  # (S, P)
    e = torch.zeros(n_params, dtype=torch.float64)
    e[-1] = 1.0
    fisher = jac.T @ torch.diag(w / torch.exp(2 * ls_old)) @ jac + 2.0 * torch.outer(e, e)
    fvp = fisher_vector_product(mean_kl, theta, damping=0.1)
    for _ in range(3):
        v = torch.tensor(rng.normal(size=n_params))
        np.testing.assert_allclose(fvp(v) - 0.1 * v, fisher @ v, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("activation", ["tanh", "relu"])
def test_analytic_jacobian_fisher_and_gradient_match_autograd(rng, activation):
    # The fast path of trpo_step (per-state Jacobian, Gauss–Newton Fisher product, analytic
    # policy gradient) against double backprop of the mean KL and autograd of the surrogate.
    cfg = TRPOConfig(hidden_sizes=(5, 3), activation=activation)
    act = torch.tanh if activation == "tanh" else torch.relu
    x = torch.tensor(rng.normal(size=(6, 2)))
    theta = torch.tensor(rng.normal(size=num_parameters(2, cfg.hidden_sizes)) * 0.8)
    theta[-1] = 0.2
    mean, jac = mlp_jacobian(theta, x, cfg.hidden_sizes, activation)
    auto = torch.autograd.functional.jacobian(
        lambda th: mlp_forward(th, x, cfg.hidden_sizes, act), theta
    )
    np.testing.assert_allclose(mean, mlp_forward(theta, x, cfg.hidden_sizes, act), rtol=1e-12)
    np.testing.assert_allclose(jac, auto, rtol=1e-10, atol=1e-12)
    states = torch.tensor(rng.integers(0, 6, size=40))
    w = torch.bincount(states, minlength=6).to(torch.float64) / 40

    def mean_kl(th):
        return w @ gaussian_kl(mean.detach(), theta[-1], mlp_forward(th, x, cfg.hidden_sizes, act),
                               th[-1])  # fmt: skip

    fast = gaussian_fisher_product(jac, w, theta[-1], damping=0.1)
    slow = fisher_vector_product(mean_kl, theta, damping=0.1)
    for _ in range(3):
        v = torch.tensor(rng.normal(size=theta.numel()))
        np.testing.assert_allclose(fast(v), slow(v), rtol=1e-9, atol=1e-12)
    # one trpo_step's gradient is the surrogate's autograd gradient: a step along it with a
    # tiny KL bound must raise the surrogate by about g·step
    u = torch.tensor(rng.normal(size=40))
    adv = torch.tensor(rng.normal(size=40))
    logp_old = -0.5 * ((u - mean[states]) / torch.exp(theta[-1])) ** 2 - theta[-1]
    th = theta.clone().requires_grad_(True)
    logp = -0.5 * ((u - mlp_forward(th, x, cfg.hidden_sizes, act)[states]) / torch.exp(th[-1])) ** 2
    (g_auto,) = torch.autograd.grad(torch.mean(torch.exp(logp - th[-1] - logp_old) * adv), th)
    tiny = TRPOConfig(hidden_sizes=(5, 3), activation=activation, max_kl=1e-8, cg_iters=40)
    new, accepted, _, gain, expected, k = trpo_step(theta, x, states.numpy(), u, adv, tiny)
    step = new - theta
    assert accepted
    assert float(g_auto @ step) == pytest.approx(gain, rel=1e-2)
    assert float(g_auto @ step) == pytest.approx(expected, rel=1e-9)


def test_conjugate_gradient_solves_spd_system(rng):
    a = rng.normal(size=(12, 12))
    a = torch.tensor(a @ a.T + 0.5 * np.eye(12))
    b = torch.tensor(rng.normal(size=12))
    x = conjugate_gradient(lambda v: a @ v, b, iters=60, residual_tol=1e-20)
    np.testing.assert_allclose(x, torch.linalg.solve(a, b), rtol=1e-8, atol=1e-10)
    # A few steps already reduce the residual (what TRPO's 10 steps rely on).
    x3 = conjugate_gradient(lambda v: a @ v, b, iters=3)
    assert torch.linalg.norm(a @ x3 - b) < torch.linalg.norm(b)


# ---------------------------------------------------------------------------- Monte Carlo
def test_estimated_rows_match_exact_tensor():
    from birl.domains import objectworld

    world = objectworld.thesis(setting=1, seed=0, num_candidates=8)
    exact, S = world.exact_transition, world.num_states
    space = world.problem.action_space
    for k in (0, 3):
        rows = estimate_rows(
            world.simulator, space, np.full(S, world.means[k]), 0.1, 4000, np.random.default_rng(k)
        )
        # standard error ≤ sqrt(0.25 / 4000) ≈ 0.008; 5 of them
        np.testing.assert_allclose(rows, exact[:, k], atol=0.04)
    means = np.column_stack([np.full(S, world.means[2])] * 2)
    twin = coupled_rows(world.simulator, space, means, [0.1, 0.1], 200, 7)
    np.testing.assert_array_equal(twin[:, 0], twin[:, 1])  # common random numbers


def test_pooled_rows_match_the_closed_form_with_fewer_simulator_calls():
    """Multiple importance sampling over the random walk's sites (``pooled_rows``).

    The thesis world's closed-form ``T`` of a Gaussian is the exact target. Tolerance: a
    row's L1 error from n effective samples over ~9 successors is about
    ``Σ_j sqrt(2 p_j (1 − p_j) / (π n))`` ≈ 0.06 at n = 200 (measured: 0.059 for
    ``coupled_rows`` at 200 samples a column, 0.059 pooled at 57); 0.09 bounds the mean over
    the 25 × 11 rows with room for the seed.
    """
    from birl.domains import objectworld
    from birl.inference.solvers.trpo_cache import pooled_rows
    from birl.inference.solvers.trpo_transition import thesis_policy_transition

    world = objectworld.thesis(setting=1, seed=0)
    space, S, sigma = world.problem.action_space, world.num_states, world.problem.sigma
    exact_of = thesis_policy_transition(world.config)
    start = np.random.default_rng(0).uniform(0, 2 * np.pi, S)
    sites = start[:, None] + 0.1 * np.arange(-5, 6)[None, :]  # h = 0.1 = σ: overlapping
    exact = np.stack([exact_of(sites[:, c], sigma) for c in range(11)], axis=1)
    calls = []

    def counted(states, actions, rng):
        calls.append(len(states))
        return world.simulator(states, actions, rng)

    rows, ess = pooled_rows(counted, space, sites, [sigma] * 11, 57, 3, return_ess=True)
    assert sum(calls) == S * 11 * 57  # 3.5x fewer than 200 a column
    np.testing.assert_allclose(rows.sum(-1), 1.0, atol=1e-12)
    assert np.abs(rows - exact).sum(-1).mean() < 0.09
    # The pool gives every row several columns' worth of samples (the edges fewer).
    assert np.median(ess[:, 1:-1]) > 2.5 * 57 and ess.min() > 57
    again = pooled_rows(world.simulator, space, sites, [sigma] * 11, 57, 3)
    np.testing.assert_array_equal(again, rows)  # a function of the seed
    index, prob, cut = pooled_rows(world.simulator, space, sites, [sigma] * 11, 57, 3, 4)
    assert index.shape == prob.shape == (S, 11, 4) and 0.0 <= cut < 0.5
    # Far-apart columns share nothing: each row is then its own column's 57 samples.
    apart = start[:, None] + np.array([0.0, 3.0])[None, :]
    _, ess_apart = pooled_rows(world.simulator, space, apart, [sigma] * 2, 57, 3, return_ess=True)
    np.testing.assert_allclose(ess_apart, 57, rtol=1e-6)
    with pytest.raises(ValueError, match="cache_pooling must"):
        TRPOConfig(cache_pooling=0.5)


def test_walk_columns_recover_offsets(rng):
    space, h, n = ActionSpace.angle(), 0.1, 10
    r = walk_reach(n)
    assert r == 5  # ⌈sqrt(80/π)⌉ − 1
    start = rng.uniform(0, 2 * np.pi, 200)
    means, mask = random_walk_candidates(jax.random.key(3), start, space, step=h, n=n)
    cols = np.asarray(walk_columns(means, jnp.asarray(start), space, h, r))
    offsets = np.round(np.angle(np.exp(1j * (np.asarray(means) - start[:, None]))) / h)
    assert np.abs(offsets[np.asarray(mask)]).max() == r  # the reach is attained, not exceeded
    rebuilt = space.wrap(start[:, None] + h * (cols - r))
    diff = np.angle(np.exp(1j * (rebuilt - np.asarray(means))))
    assert np.all(np.abs(diff[np.asarray(mask)]) < 1e-4)
    interval = ActionSpace(low=-1.0, high=1.0)
    start = rng.uniform(-1, 1, 200)
    means, mask = random_walk_candidates(jax.random.key(4), start, interval, step=h, n=n)
    cols = np.asarray(walk_columns(means, jnp.asarray(start), interval, h, r))
    rebuilt = start[:, None] + h * (cols - r)
    np.testing.assert_allclose(rebuilt[mask], np.asarray(means)[mask], atol=1e-5)


# ---------------------------------------------------------------------------- TRPO updates
def test_every_accepted_update_satisfies_kl_bound(small):
    problem, sim, reward = small
    # explore_fraction=0: the recorded parameters are the line search's (the std floor of a
    # cold solve only lowers the KL of a step, see TRPOConfig.explore_fraction)
    cfg = TRPOConfig(**TINY | dict(cold_iterations=15, init_policy="random", explore_fraction=0.0))
    res = trpo_solve(problem, sim, reward, config=cfg, seed=1, record=True)
    x = policy_inputs(problem, cfg)
    accepted = [r for r in res.history if r.accepted]
    assert len(accepted) >= 10
    for r in accepted:
        mu0 = mlp_forward(r.params_before, x, cfg.hidden_sizes, np.tanh)
        mu1 = mlp_forward(r.params_after, x, cfg.hidden_sizes, np.tanh)
        l0, l1 = r.params_before[-1], r.params_after[-1]
        kl_s = l1 - l0 + (np.exp(2 * l0) + (mu0 - mu1) ** 2) / (2 * np.exp(2 * l1)) - 0.5
        kl = float(r.state_weights @ kl_s)
        assert kl == pytest.approx(r.kl, rel=1e-6)
        assert 0.0 < kl <= cfg.max_kl * (1 + 1e-9)
        assert r.improvement > 0
    for r in res.history:
        if not r.accepted:
            np.testing.assert_array_equal(r.params_before, r.params_after)


def test_solve_is_deterministic_and_improves_value(small):
    problem, sim, reward = small
    cfg = TRPOConfig(**TINY | dict(init_policy="random", cold_iterations=20))
    a = trpo_solve(problem, sim, reward, config=cfg, seed=3)
    b = trpo_solve(problem, sim, reward, config=cfg, seed=3)
    c = trpo_solve(problem, sim, reward, config=cfg, seed=4)
    np.testing.assert_array_equal(a.params, b.params)
    assert not np.array_equal(a.params, c.params)
    assert a.history[-1].mean_value > a.history[0].mean_value


def test_interval_action_space():
    # A line of 8 cells; the action a ∈ [−1, 1] moves by rint(2a + noise), clipped.
    n, space = 8, ActionSpace(low=-1.0, high=1.0)

    def sim(states, actions, rng):
        step = np.rint(2.0 * actions + rng.normal(0, 0.5, states.shape)).astype(np.int64)
        return np.clip(states + step, 0, n - 1)

    model = MonteCarloTransitionModel(
        sim, n, space, 0.1, samples_per_candidate=500, rng=np.random.default_rng(0)
    )
    model.add(space.grid(5))
    problem = model.problem(0.9, features=np.arange(n)[:, None] / (n - 1))
    reward = np.eye(n)[5]
    v_star = np.asarray(policy_iteration(problem, reward)[1])
    cfg = TRPOConfig(**TINY | dict(cold_iterations=20))
    res = trpo_solve(problem, sim, reward, config=cfg, seed=0)
    v = trpo_policy_value(problem, reward, res.params, simulator=sim, config=cfg,
                          rng=np.random.default_rng(1), num_samples=5000)  # fmt: skip
    assert np.abs(v - v_star).sum() / np.abs(v_star).sum() < 0.05
    means, _ = policy_means(problem, res.params, cfg)
    assert means[0] > 0 > means[-1]  # towards the rewarding cell from both ends
    solver = TRPOSolver(sim, config=cfg)
    r = jnp.asarray(reward, jnp.float32)
    state = solver.init(problem, r, jax.random.key(0))
    moved, q, info = jax.jit(lambda st, k: solver.propose(problem, st, r, 2, jnp.float32(0.0), k))(
        state, jax.random.key(1)
    )
    assert not bool(info.solver_called) and q.shape == (n, 5)


def test_critic_advantages_run():
    problem, sim, reward = grid_problem(3)
    cfg = TRPOConfig(**TINY | dict(advantage="critic", critic_iterations=5))
    res = trpo_solve(problem, sim, reward, config=cfg, seed=0)
    assert np.all(np.isfinite(res.params)) and res.num_accepted >= 1


def test_warm_start_from_optimal_policy_changes_little_and_is_fast():
    problem, sim, reward = grid_problem(4)
    cfg = TRPOConfig(hidden_sizes=(16,), batch_size=1000, cold_iterations=40, warm_iterations=4)
    cold = trpo_solve(problem, sim, reward, config=cfg, seed=0)
    warm = trpo_solve(problem, sim, reward, config=cfg, seed=1, params=cold.params, record=True)
    assert warm.seconds < 0.3 * cold.seconds
    x = policy_inputs(problem, cfg)
    mu0, mu1 = (mlp_forward(p, x, cfg.hidden_sizes, np.tanh) for p in (cold.params, warm.params))
    assert np.max(np.abs(mu1 - mu0)) < 0.3  # radians, in every state
    l0, l1 = cold.params[-1], warm.params[-1]
    kl_s = l1 - l0 + (np.exp(2 * l0) + (mu0 - mu1) ** 2) / (2 * np.exp(2 * l1)) - 0.5
    # √KL adds up at most like a distance over the steps, each within max_kl where visited.
    visits = np.mean([r.state_weights for r in warm.history], axis=0)
    assert visits @ kl_s <= cfg.warm_iterations**2 * cfg.max_kl
    rng = np.random.default_rng(0)
    v0, v1 = (
        trpo_policy_value(problem, reward, p, simulator=sim, rng=rng, config=cfg, num_samples=4000)
        for p in (cold.params, warm.params)
    )
    assert np.abs(v1 - v0).sum() / np.abs(v0).sum() < 0.03


def test_nonfinite_parameters_raise_divergence_error(small):
    problem, sim, reward = small
    cfg = TRPOConfig(**TINY)
    n_params = num_parameters(policy_inputs(problem, cfg).shape[1], cfg.hidden_sizes)
    with pytest.raises(TRPODivergenceError, match="warm-start parameters are not finite"):
        trpo_solve(problem, sim, reward, config=cfg, seed=0, params=np.full(n_params, np.nan))
    # From inside the jitted kernel the error crosses the host callback with its message (a
    # warm re-solve: only resolve="warm" starts a solve from the state's parameters).
    solver = TRPOSolver(sim, config=TRPOConfig(**TINY, resolve="warm"))
    r = jnp.asarray(reward, jnp.float32)
    state = solver.init(problem, r, jax.random.key(0))
    forced = state._replace(params=jnp.full_like(state.params, jnp.nan), lead=state.lead - 1e9)
    propose = jax.jit(lambda st, r, k: solver.propose(problem, st, r, 0, jnp.float32(0.5), k))
    with pytest.raises(Exception, match="TRPODivergenceError: TRPO diverged"):
        jax.block_until_ready(propose(forced, r.at[0].add(0.5), jax.random.key(1)))


# ---------------------------------------------------------------------------- kernel protocol
def test_kernel_state_values_and_rank_one_update(small):
    problem, sim, reward = small
    solver = TRPOSolver(sim, config=TRPOConfig(**TINY))
    r = jnp.asarray(reward, jnp.float32)
    st = solver.init(problem, r, jax.random.key(0))
    assert isinstance(st, TRPOPolicyState)
    t_pi = np.asarray(st.policy_transition, float)
    np.testing.assert_allclose(t_pi.sum(1), 1.0, atol=1e-5)
    v = np.linalg.solve(np.eye(9) - 0.9 * t_pi, reward)
    np.testing.assert_allclose(st.value, v, atol=1e-4)
    q = solver.q_values(problem, st, r)
    expected = reward[:, None] + 0.9 * np.asarray(problem.transition) @ v
    np.testing.assert_allclose(q, expected, atol=1e-4)
    np.testing.assert_allclose(solver.policy_value(problem, reward, st), v, rtol=1e-5)
    means, std = policy_means(problem, st.params, solver.config)
    np.testing.assert_allclose(st.walk_start, problem.action_space.wrap(means), atol=1e-5)
    r2 = r.at[4].add(0.25)
    moved = rank_one_update(problem, st, 4, jnp.float32(0.25))
    fresh = refresh_values(problem, moved, r2)
    for name in ("value", "future", "walk_future"):
        np.testing.assert_allclose(getattr(moved, name), getattr(fresh, name), atol=1e-5)


def test_propose_resolves_only_when_stale(small):
    # The staleness check belongs to resolve="warm" (resolve="scratch" solves every new
    # reward); the lead baseline lets a tiny move count as not stale.
    problem, sim, reward = small
    solver = TRPOSolver(sim, config=TRPOConfig(**TINY, resolve="warm", staleness_baseline=True))
    r = jnp.asarray(reward, jnp.float32)
    st = solver.init(problem, r, jax.random.key(0))
    propose = jax.jit(lambda st, r, d, k: solver.propose(problem, st, r, 2, d, k))
    tiny = jnp.float32(1e-4)
    same, q, info = propose(st, r.at[2].add(tiny), tiny, jax.random.key(1))
    assert not bool(info.solver_called)
    np.testing.assert_array_equal(same.params, st.params)
    assert q.shape == (9, problem.num_actions)
    forced = st._replace(lead=st.lead - 1.0)  # every lifted candidate now leads by ≥ 1
    new, _, info = propose(forced, r.at[2].add(tiny), tiny, jax.random.key(1))
    again, _, _ = propose(forced, r.at[2].add(tiny), tiny, jax.random.key(1))
    assert bool(info.solver_called) and int(info.num_switches) >= 1
    assert not np.array_equal(new.params, st.params)
    np.testing.assert_array_equal(new.params, again.params)  # same key → same re-solve


def test_improvement_targets_pick_the_best_candidate_where_it_leads(small):
    problem, sim, reward = small
    cfg = TRPOConfig(**TINY)
    solver = TRPOSolver(sim, config=cfg)
    r = jnp.asarray(reward, jnp.float32)
    st = solver.init(problem, r, jax.random.key(0))
    # make lifted candidate 3 lead by 1 at state 5, and nothing lead anywhere else
    future = jnp.full_like(st.future, -10.0).at[5, 3].set(st.value[5] - r[5] + 1.0)
    forced = st._replace(future=future, walk_future=jnp.full_like(st.walk_future, -10.0))
    targets = np.asarray(tc.improvement_targets(problem, forced, r, cfg))
    assert np.isnan(np.delete(targets, 5)).all()
    assert targets[5] == pytest.approx(float(problem.means[3]))
    # a random-walk site leading by more wins over the lifted one: its mean is start + h·o
    c = 0  # offset −r
    walk = forced.walk_future.at[5, c].set(st.value[5] - r[5] + 2.0)
    targets = np.asarray(tc.improvement_targets(problem, forced._replace(walk_future=walk), r, cfg))
    expected = problem.action_space.wrap(
        float(st.walk_start[5]) - cfg.walk_step_size * walk_reach(cfg.walk_steps)
    )
    assert targets[5] == pytest.approx(float(expected), abs=1e-5)


def test_warm_resolve_stops_early_and_keeps_the_better_iterate():
    problem, sim, reward = grid_problem(4)
    base = dict(hidden_sizes=(16,), batch_size=1000, cold_iterations=40, warm_iterations=6)
    cold = trpo_solve(problem, sim, reward, config=TRPOConfig(**base), seed=0)
    # no iteration can gain 10⁶: one TRPO step, then the better of the two iterates under
    # the re-solve's common random numbers
    cfg = TRPOConfig(**base, warm_tol=1e6)
    stop = trpo_solve(problem, sim, reward, config=cfg, seed=1, params=cold.params, record=True)
    assert len(stop.history) == 1
    crn = np.random.SeedSequence([cfg.seed, 1, 2])
    before, after = stop.history[0].params_before, stop.history[0].params_after
    values = []
    for p in (before, after):
        means, std = policy_means(problem, p, cfg)
        t_pi = estimate_rows(sim, problem.action_space, means, std, cfg.policy_samples,
                             np.random.default_rng(crn))  # fmt: skip
        values.append(np.linalg.solve(np.eye(problem.num_states)
                                      - problem.gamma * t_pi, reward).mean())  # fmt: skip
    np.testing.assert_array_equal(stop.params, before if values[0] > values[1] else after)
    assert stop.history[0].mean_value == pytest.approx(values[0], rel=1e-12)
    # the default tolerance stops on the optimal policy well before warm_iterations ...
    quick = trpo_solve(problem, sim, reward, config=TRPOConfig(**base), seed=1, params=cold.params)
    assert len(quick.history) < base["warm_iterations"]
    # ... and warm_tol=None always runs them all
    full = trpo_solve(problem, sim, reward, config=TRPOConfig(**base, warm_tol=None), seed=1,
                      params=cold.params)  # fmt: skip
    assert len(full.history) == base["warm_iterations"]


def test_improvement_step_moves_only_the_targeted_states(small):
    problem, sim, reward = small
    cfg = TRPOConfig(**TINY | dict(improve_fit_iterations=10))
    cold = trpo_solve(problem, sim, reward, config=cfg, seed=0)
    before, _ = policy_means(problem, cold.params, cfg)
    targets = np.full(9, np.nan)
    targets[4] = problem.action_space.wrap(before[4] + 2.0)  # turn state 4 by 2 rad
    moved = trpo_solve(problem, sim, reward, config=cfg, seed=1, params=cold.params,
                       iterations=0, targets=targets)  # fmt: skip
    after, _ = policy_means(problem, moved.params, cfg)
    turn = np.angle(np.exp(1j * (after - before)))
    assert abs(turn[4] - 2.0) < 0.1
    assert np.abs(np.delete(turn, 4)).max() < 0.1
    assert moved.params[-1] == cold.params[-1]  # the std is not part of the fit
    # NaN everywhere: nothing to improve, the parameters are untouched
    same = trpo_solve(problem, sim, reward, config=cfg, seed=1, params=cold.params,
                      iterations=0, targets=np.full(9, np.nan))  # fmt: skip
    np.testing.assert_array_equal(same.params, cold.params)


@pytest.mark.slow
def test_chain_policy_tracks_the_lifted_optimum():
    # Inside a chain the reward keeps moving; with the improvement step every warm re-solve
    # starts from the greedy policy over the candidates, so the Gaussian policy stays close to
    # the lifted MDP's optimum for the chain's current reward. Without it, ≤ 8 trust-region
    # iterations per re-solve cannot follow an optimal action that jumps: on this instance
    # the policy's mean V was 6–12 below V* at every checkpoint (measured), against ≲ 0.3
    # with it. With it the policy can lag for a while after a jump (one checkpoint of four
    # at 1.65, measured; keys 5–8 gave a worst of 0.41 elsewhere), so the test judges the
    # median of four checkpoints, and requires even the worst tracking checkpoint to beat
    # the best one without the improvement step.
    from birl.domains import objectworld

    world = objectworld.thesis(setting=1, seed=1)
    problem = world.problem
    demos = world.demonstrations(jax.random.key(1001))
    args, kw = (problem, demos), dict(prior="uniform", r_max=1.0, alpha=5.0)
    gaps = {}
    for improve in (True, False):
        # the warm path (resolve="warm") with the lead baseline, as this test was written for
        cfg = TRPOConfig(batch_size=2000, cold_iterations=60, warm_iterations=8,
                         warm_improvement=improve, resolve="warm",
                         staleness_baseline=True)  # fmt: skip
        kernel = PolicyWalk(birl_model, solver=TRPOSolver(world.simulator, config=cfg),
                            step_size=0.1)  # fmt: skip
        state = kernel.init(jax.random.key(5), 0, None, args, kw)

        @jax.jit
        def run(st, kernel=kernel):
            return jax.lax.fori_loop(0, 250, lambda _, s: kernel.sample(s, args, kw), st)

        gaps[improve] = []
        for _ in range(4):
            state = run(state)
            r = np.asarray(state.z["reward"], float)
            v_star = np.asarray(policy_iteration(problem, r)[1])
            gaps[improve].append(float(np.mean(v_star - np.asarray(state.solver_state.value))))
    assert np.median(gaps[True]) < 0.3, gaps
    assert min(gaps[False]) > 1.0, gaps
    assert max(gaps[True]) < min(gaps[False]), gaps


@pytest.mark.slow
def test_policywalk_with_trpo_is_reproducible(small):
    problem, sim, reward = small
    rng = np.random.default_rng(0)
    states = rng.integers(0, 9, (4, 3))
    demos = Demonstrations(states, rng.uniform(0, 2 * np.pi, states.shape))
    cfg = TRPOConfig(**TINY | dict(cold_iterations=3, warm_iterations=2, staleness_tol=0.02))

    kernel = PolicyWalk(birl_model, solver=TRPOSolver(sim, config=cfg), step_size=0.25)
    mcmc = MCMC(kernel, num_warmup=4, num_samples=8, num_chains=2, chain_method="sequential",
                progress_bar=False)  # fmt: skip

    def run(key):  # the same MCMC object reuses its compiled step
        mcmc.run(jax.random.key(key), problem, demos, alpha=2.0)
        return mcmc.get_samples(group_by_chain=True)["reward"], mcmc.get_extra_fields()

    draws, extra = run(0)
    again, _ = run(0)
    assert draws.shape == (2, 8, 9)
    np.testing.assert_array_equal(draws, again)
    assert not np.array_equal(draws[0], draws[1])  # the chains' own keys differ
    assert np.all(np.isfinite(np.asarray(extra["lp"])))
    assert np.any(extra["solver_called"])  # the re-solve path ran inside the chain


# ---------------------------------------------------------------------------- acceptance
def _relative_l1(v, ref):
    return float(np.abs(v - ref).sum() / np.abs(ref).sum())


@pytest.mark.slow
@pytest.mark.parametrize("setting", [1, 2, 3])
def test_objectworld_value_close_to_lifted_optimum(setting):
    from birl.domains import objectworld

    rng = np.random.default_rng(setting)
    for k in (16, 8):
        world = objectworld.thesis(setting=setting, seed=0, num_candidates=k)
        problem, r = world.problem, world.true_reward
        v_star = np.asarray(policy_iteration(problem, r)[1])
        res = trpo_solve(problem, world.simulator, r, config=TRPOConfig(), seed=setting)
        v = trpo_policy_value(problem, r, res.params, simulator=world.simulator, rng=rng,
                              num_samples=20000)  # fmt: skip
        assert _relative_l1(v, v_star) <= 0.05
        # K = 8 candidates sit on the centres of the 8 move sectors: the Gaussian policy can
        # only match them (its smaller std gains a little); it must not be worse on average.
        assert v.mean() >= v_star.mean() - 0.01 * np.abs(v_star).mean()


@pytest.mark.slow
def test_trpo_beats_coarse_candidates():
    # Moves of length 2: 16 reachable displacements, so K = 8 candidates are coarse and the
    # continuous policy finds angles between them.
    problem, sim, reward = grid_problem(6, 8, stride=2.0, samples=2000)
    v8 = np.asarray(policy_iteration(problem, reward)[1])
    res = trpo_solve(problem, sim, reward, config=TRPOConfig(), seed=0)
    v = trpo_policy_value(problem, reward, res.params, simulator=sim,
                          rng=np.random.default_rng(1), num_samples=20000)  # fmt: skip
    assert v.mean() > v8.mean() + 0.1
    assert np.mean(v >= v8 - 0.02) >= 0.9
