"""PolicyWalk: exactness against the enumerated lattice posterior, solver cache, determinism."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _chains import run_chain, tabular_instance
from numpyro.infer import MCMC

from birl.inference import ExactSolver, PolicyWalk
from birl.inference.enumerate import enumerate_posterior
from birl.models import Problem, birl_model, optimal_q, policy_iteration


def empirical_marginals(samples, values):
    r = np.asarray(samples)
    return np.stack([[np.mean(np.isclose(r[:, s], v)) for v in values] for s in range(r.shape[1])])


@pytest.mark.slow
def test_chain_matches_enumerated_posterior_on_tabular_mdp():
    # 3 states, uniform prior on [-1, 1], step 0.5: 5³ = 125 lattice points; 20 demos, α = 2.
    problem, demos = tabular_instance()
    kw = dict(prior="uniform", r_max=1.0, alpha=2.0)
    post = enumerate_posterior(birl_model, problem, demos, step_size=0.5, **kw)
    assert post.rewards.shape == (125, 3)
    # 2 chains × 40,000 draws. The per-state marginals have 5 cells; with an effective sample
    # size of a few thousand (integrated autocorrelation ~10–20 steps) the TV error of a
    # marginal is ~0.8/√ESS ≈ 0.015, so 0.03 is a 2σ-plus bound.
    mcmc = run_chain(problem, demos, draws=40000, **kw)
    emp = empirical_marginals(mcmc.get_samples()["reward"], post.values)
    tv = 0.5 * np.abs(emp - post.marginals()).sum(1)
    assert np.all(tv <= 0.03), tv
    np.testing.assert_allclose(
        np.asarray(mcmc.get_samples()["reward"]).mean(0), post.mean(), atol=0.05
    )


@pytest.mark.slow
@pytest.mark.parametrize("max_switches", [None, 1], ids=["default", "folding"])
def test_chain_matches_enumerated_posterior_on_2x2_objectworld(max_switches):
    # 2×2 thesis Object-World: 4 states, K = 8 candidates, step 0.5 → 5⁴ = 625 lattice points.
    # max_switches=1: every re-solve of more than one switch folds its correction into the
    # inverse, and a rejected one recomputes it on commit.
    from birl.domains import objectworld

    world = objectworld.thesis(n=2, num_colour1=1, num_colour2=1, num_candidates=8, seed=3)
    demos = world.demonstrations(jax.random.key(1), num_trajectories=6, length=4)
    kw = dict(prior="uniform", r_max=1.0, alpha=3.0)
    post = enumerate_posterior(birl_model, world.problem, demos, step_size=0.5, **kw)
    assert post.rewards.shape == (625, 4)
    solver = ExactSolver(max_switches=max_switches)
    mcmc = run_chain(world.problem, demos, draws=60000, solver=solver, **kw)
    emp = empirical_marginals(mcmc.get_samples()["reward"], post.values)
    tv = 0.5 * np.abs(emp - post.marginals()).sum(1)
    assert np.all(tv <= 0.03), tv


def test_incremental_solver_stays_optimal(rng):
    # Random walk of rewards: the cache (rank-1 + Sherman–Morrison) must equal a fresh solve.
    t = rng.dirichlet(np.full(12, 0.3), size=(12, 4))
    problem = Problem.from_tabular(t, gamma=0.95)
    solver = ExactSolver(refresh_every=10**6)
    reward = jnp.zeros(12)
    state = solver.init(problem, reward)

    def step(st, r, j, d):
        prop, q, info = solver.propose(problem, st, r, j, d)
        return solver.commit(problem, st, prop, r, True), q, info

    propose = jax.jit(step)
    reference = jax.jit(lambda r: (policy_iteration(problem, r)[1], optimal_q(problem, r)))
    calls = 0
    for _ in range(300):
        j = int(rng.integers(12))
        d = float(rng.choice([-0.1, 0.1]))
        reward = reward.at[j].add(d)
        state, q, info = propose(state, reward, j, d)
        calls += int(info.solver_called)
        v_ref, q_ref = reference(reward)
        np.testing.assert_allclose(state.value, v_ref, atol=2e-4)
        np.testing.assert_allclose(q, q_ref, atol=2e-4)
    assert calls > 10  # the test did exercise re-solves


@pytest.mark.parametrize("cap", [1, 2])
def test_folded_switches_keep_the_solver_exact(rng, cap):
    """A re-solve of more switches than the low-rank cap folds its correction into the
    inverse and goes on; rejected, the kept policy's inverse is recomputed. Along a chain of
    big moves, half of them rejected, the kept state and every proposal's Q equal a fresh
    solve."""
    from birl.models.mdp import policy_inverse

    t = rng.dirichlet(np.full(12, 0.3), size=(12, 4))
    problem = Problem.from_tabular(t, gamma=0.95)
    solver = ExactSolver(max_switches=cap, refresh_every=10**6)
    reward = jnp.zeros(12)
    state = solver.init(problem, reward)

    def step(st, r, j, d, accept):
        prop, q, info = solver.propose(problem, st, r, j, d)
        return solver.commit(problem, st, prop, r, accept), q, info, prop.folded

    propose = jax.jit(step)
    reference = jax.jit(lambda r: (policy_iteration(problem, r)[1], optimal_q(problem, r)))
    folded = {True: 0, False: 0}
    for _ in range(200):
        j = int(rng.integers(12))
        d = float(rng.choice([-1.0, 1.0]))
        new = reward.at[j].add(d)
        accept = bool(rng.random() < 0.5)
        state, q, info, was_folded = propose(state, new, j, d, jnp.array(accept))
        np.testing.assert_allclose(q, reference(new)[1], atol=2e-4)
        if accept:
            reward = new
        folded[accept] += int(was_folded)
        v_ref, _ = reference(reward)
        np.testing.assert_allclose(state.value, v_ref, atol=2e-4)
        m_ref = policy_inverse(problem, state.policy)
        np.testing.assert_allclose(state.inverse, m_ref, atol=2e-4)
    assert folded[True] > 0 and folded[False] > 0  # both paths were exercised


def test_same_key_gives_identical_draws():
    problem, demos = tabular_instance(num_demos=10)
    a = run_chain(problem, demos, key=5, warmup=50, draws=300, alpha=2.0)
    ra = a.get_samples()["reward"]
    a.run(jax.random.key(5), problem, demos, alpha=2.0)  # same MCMC object: no recompilation
    np.testing.assert_array_equal(ra, a.get_samples()["reward"])
    b = run_chain(problem, demos, key=5, warmup=50, draws=300, alpha=2.0)  # a fresh kernel
    np.testing.assert_array_equal(ra, b.get_samples()["reward"])
    a.run(jax.random.key(6), problem, demos, alpha=2.0)
    assert not np.array_equal(ra, a.get_samples()["reward"])


def test_chain_records_every_iteration_and_stays_on_lattice():
    problem, demos = tabular_instance(num_demos=10)
    mcmc = run_chain(problem, demos, warmup=10, draws=500, chains=2, step=0.25, alpha=2.0)
    r = np.asarray(mcmc.get_samples(group_by_chain=True)["reward"])
    assert r.shape == (2, 500, 3)
    np.testing.assert_allclose(r / 0.25, np.round(r / 0.25), atol=1e-6)
    assert np.all(np.abs(r) <= 1.0 + 1e-6)
    extra = mcmc.get_extra_fields(group_by_chain=True)
    for name in ("accept_prob", "is_accepted", "lp", "solver_called", "num_solver_calls"):
        assert extra[name].shape == (2, 500)
    # Repeated samples appear. An iteration moves one coordinate (by one step, or anywhere in
    # the box by a redraw) or none, then maybe every coordinate by one step together (the
    # shift move): k = a·e_j + b·1.
    k = np.round(np.diff(r, axis=1) / 0.25).astype(int).reshape(-1, 3)
    assert all(any(np.count_nonzero(row - b) <= 1 for b in (-1, 0, 1)) for row in k)
    assert np.any(np.abs(k).max(axis=1) >= 2)  # redraws jump
    assert np.any(np.all(k == 0, axis=1)) and np.any(k != 0)
    calls = np.asarray(extra["num_solver_calls"])
    assert np.all(np.diff(calls, axis=1) >= 0)


def test_gaussian_prior_and_init_params():
    problem, demos = tabular_instance(num_demos=10)
    mcmc = MCMC(
        PolicyWalk(birl_model, solver=ExactSolver(), step_size=0.1),
        num_warmup=0,
        num_samples=200,
        progress_bar=False,
    )
    init = {"reward": jnp.array([0.3, -0.2, 0.0])}
    mcmc.run(jax.random.key(0), problem, demos, prior="gaussian", sigma=0.5, init_params=init)
    r = np.asarray(mcmc.get_samples()["reward"])
    k = np.round((r[0] - np.asarray(init["reward"])) / 0.1).astype(int)  # a·e_j + b·1
    assert any(np.sum(np.abs(k - b)) <= 1 for b in (-1, 0, 1)), k


def test_bad_kernel_arguments_are_rejected():
    problem, demos = tabular_instance(num_demos=5)
    for step in (0.0, -0.1, float("nan")):
        with pytest.raises(ValueError, match="step_size must be a positive number"):
            PolicyWalk(birl_model, solver=ExactSolver(), step_size=step)
    with pytest.raises(TypeError, match="solver must implement the PolicySolver protocol"):
        PolicyWalk(birl_model, solver=object(), step_size=0.1)

    class NoCommit:  # init/propose/q_values only
        def init(self, *a): ...
        def propose(self, *a): ...
        def q_values(self, *a): ...

    with pytest.raises(TypeError, match="NoCommit has no commit\\(\\)"):
        PolicyWalk(birl_model, solver=NoCommit(), step_size=0.1)
    kernel = PolicyWalk(birl_model, solver=ExactSolver(), step_size=0.3, adapt_step_size=False)
    mcmc = MCMC(kernel, num_warmup=1, num_samples=1, progress_bar=False)
    with pytest.raises(ValueError, match=r"step_size 0.3 does not divide the prior box \[-1, 1\]"):
        mcmc.run(jax.random.key(0), problem, demos)
    # Adapted, the initial step need not divide the box.
    mcmc = MCMC(
        PolicyWalk(birl_model, solver=ExactSolver(), step_size=0.3),
        num_warmup=0,
        num_samples=1,
        progress_bar=False,
    )
    mcmc.run(jax.random.key(0), problem, demos, extra_fields=("step_size",))
    assert float(mcmc.get_extra_fields()["step_size"][0]) == pytest.approx(0.25)
    with pytest.raises(ValueError, match="adapt_step_size must be True, False, 'global'"):
        PolicyWalk(birl_model, solver=ExactSolver(), step_size=0.1, adapt_step_size="yes")
    mcmc = MCMC(
        PolicyWalk(birl_model, solver=ExactSolver(), step_size=0.5),
        num_warmup=1,
        num_samples=1,
        progress_bar=False,
    )
    with pytest.raises(ValueError, match="must lie on the lattice"):
        mcmc.run(jax.random.key(0), problem, demos, init_params={"reward": jnp.full(3, 0.3)})
    with pytest.raises(TypeError, match="first argument to be a birl Problem"):
        mcmc.run(jax.random.key(0), None, demos)
    with pytest.raises(ValueError, match="r_max must be a positive number"):
        mcmc.run(jax.random.key(0), problem, demos, r_max=-1.0)
    with pytest.raises(ValueError, match="ExactSolver|max_switches must be >= 1"):
        ExactSolver(max_switches=0)


def test_vectorized_chains_equal_sequential_chains():
    """Sequential and vectorized chains are two compiled programs: bit-equal in float64.

    (In float32 their log densities differ by rounding, so a long chain separates once one MH
    decision falls within ~1e-6 of its threshold; the README says so.)
    """
    with jax.enable_x64(True):
        draws = _sequential_and_vectorized()
    np.testing.assert_array_equal(draws[0], draws[1])


def _sequential_and_vectorized():
    problem, demos = tabular_instance(num_demos=5)
    assert problem.transition.dtype == np.float64
    draws = []
    for method in ("sequential", "vectorized"):
        mcmc = MCMC(
            PolicyWalk(birl_model, solver=ExactSolver(), step_size=0.5),
            num_warmup=5,
            num_samples=50,
            num_chains=2,
            chain_method=method,
            progress_bar=False,
        )
        mcmc.run(jax.random.key(3), problem, demos, alpha=2.0)
        draws.append(np.asarray(mcmc.get_samples(group_by_chain=True)["reward"]))
    return draws
