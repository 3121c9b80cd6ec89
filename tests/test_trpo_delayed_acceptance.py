"""Delayed-acceptance PolicyWalk: the two-stage ratio, the numpyro adapter, the validity test."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpyro.infer import MCMC
from numpyro.infer.util import log_density

from birl.domains import objectworld
from birl.inference.delayed_acceptance import DAInfo, DelayedAcceptance, delayed_acceptance
from birl.inference.enumerate import enumerate_posterior
from birl.inference.solvers.trpo import TRPOConfig, TRPOSolver
from birl.models import birl_model
from birl.models.mdp import optimal_q

TINY = dict(hidden_sizes=(8,), batch_size=200, horizon=10, cold_iterations=5)
VALUES = (-1.0, 0.0, 1.0)


class ExactSecondStage:
    """A stand-in second stage whose likelihood is the first stage's: ``α₂ = 1``."""

    def seed_from_key(self, key):
        return jnp.int32(0)

    def q_callback(self, problem, reward, seed):
        return optimal_q(problem, reward), jnp.array(True)


@pytest.fixture(scope="module")
def small():
    world = objectworld.thesis(n=2, num_colour1=1, num_colour2=1, num_candidates=4, seed=3)
    demos = world.demonstrations(jax.random.key(0), num_trajectories=4, length=4)
    return world, demos


def _log_density(problem, demos, **kw):
    def lp(r, q):
        return log_density(birl_model, (problem, demos), {**kw, "q_values": q}, {"reward": r})[0]

    return lp


def _marginals(lattice_points, weights):
    """(S, 3) marginal probabilities of the values −1, 0, 1 per state."""
    pts = np.asarray(lattice_points)
    return np.array([[weights[pts[:, s] == v].sum() for v in VALUES] for s in range(pts.shape[1])])


def test_second_stage_equal_to_the_first_accepts_what_passes(small):
    world, demos = small
    problem = world.problem
    kw = dict(prior="uniform", r_max=1.0, alpha=2.0)
    init, step = delayed_acceptance(
        problem=problem, trpo_solver=ExactSecondStage(), log_density_fn=_log_density(
            problem, demos, **kw), step_size=1.0, lower=-1.0, upper=1.0,
    )  # fmt: skip
    state = init(jax.random.key(0), jnp.zeros(4, jnp.int32))
    run = jax.jit(step)
    for i in range(40):
        state, info = run(jax.random.key(i), state)
        assert isinstance(info, DAInfo)
        if bool(info.passed_first):
            assert float(info.accept_prob) == pytest.approx(1.0, abs=1e-4)  # float32 Q*
        assert bool(info.is_accepted) == bool(info.passed_first)
        np.testing.assert_array_equal(state.z["reward"], np.asarray(state.lattice, float))
    # out of the box: the lattice never leaves {−1, 0, 1}
    assert int(jnp.abs(state.lattice).max()) <= 1
    with pytest.raises(ValueError, match="must lie in the prior's box"):
        init(jax.random.key(0), jnp.full(4, 2, jnp.int32))


def test_numpyro_adapter_is_reproducible_and_counts_the_stages(small):
    world, demos = small
    solver = TRPOSolver(world.simulator, config=TRPOConfig(**TINY, init_policy="random"))
    kernel = DelayedAcceptance(birl_model, trpo_solver=solver, step_size=0.5)
    mcmc = MCMC(kernel, num_warmup=5, num_samples=30, num_chains=2, chain_method="sequential",
                progress_bar=False)  # fmt: skip

    def run():
        mcmc.run(jax.random.key(3), world.problem, demos, prior="uniform", r_max=1.0, alpha=2.0)
        return mcmc.get_samples(group_by_chain=True)["reward"], mcmc.get_extra_fields()

    draws, extra = run()
    again, _ = run()
    assert draws.shape == (2, 30, 4)
    np.testing.assert_array_equal(draws, again)
    passed, accepted = np.asarray(extra["passed_first"]), np.asarray(extra["is_accepted"])
    assert np.all(passed >= accepted) and passed.any()
    assert np.all(np.asarray(extra["trpo_solved"]) <= passed)
    with pytest.raises(TypeError, match="trpo_solver must implement q_callback"):
        DelayedAcceptance(birl_model, trpo_solver=object(), step_size=0.5)


@pytest.mark.slow
def test_delayed_acceptance_chain_samples_the_trpo_posterior(small):
    """The chain's lattice marginals match the enumerated posterior of its own ``Q_TRPO``.

    A 2×2 thesis Object-World (S = 4, K = 4), reward lattice ``{−1, 0, 1}⁴`` (81 points),
    α = 1, 16 demonstrated pairs; ``Q_TRPO`` from a 5-iteration random-init TRPO solve, far
    from ``Q*`` on purpose: the exact lifted posterior is 0.10–0.20 away in total variation
    on two states, so a chain that sampled the first stage's target would fail.

    Tolerance. 40,000 steps; the integrated autocorrelation times of the marginal
    indicators measured 9–22 steps (acceptance ≈ 0.15 at δ = 1), so every marginal has an
    effective sample size ≥ 1,800. The total variation of a 3-point marginal estimated from
    ESS draws has mean ``≤ ½ Σ_k sqrt(2 p_k (1 − p_k) / (π·ESS)) ≤ 0.014``; the bound 0.05
    on the worst of the 4 states is more than three times that (measured: 0.020).
    """
    world, demos = small
    problem = world.problem
    kw = dict(prior="uniform", r_max=1.0, alpha=1.0)
    lp = _log_density(problem, demos, **kw)
    solver = TRPOSolver(world.simulator, config=TRPOConfig(**TINY, init_policy="random"))
    init, step = delayed_acceptance(problem=problem, trpo_solver=solver, log_density_fn=lp,
                                    step_size=1.0, lower=-1.0, upper=1.0)  # fmt: skip
    state = init(jax.random.key(5), jnp.zeros(4, jnp.int32))
    seed, dtype = int(state.seed), problem.transition.dtype

    grid = np.array(list(itertools.product(VALUES, repeat=4)))
    scores = np.array([
        float(lp(jnp.asarray(r, dtype), jnp.asarray(solver.q_function(problem, r, seed=seed),
                                                    dtype)))
        for r in grid
    ])  # fmt: skip
    probs = np.exp(scores - scores.max())
    target = _marginals(grid, probs / probs.sum())
    exact = enumerate_posterior(birl_model, problem, demos, step_size=1.0, **kw)
    first_stage = _marginals(exact.rewards, exact.probs)
    assert (0.5 * np.abs(first_stage - target).sum(1)).max() > 0.1

    n = 40_000

    @jax.jit
    def run(st, key):
        def body(s, k):
            s, info = step(k, s)
            return s, (s.lattice, info.passed_first)

        return jax.lax.scan(body, st, jax.random.split(key, n))

    state, (lattice, passed) = run(state, jax.random.key(9))
    chain = _marginals(np.asarray(lattice, float), np.full(n, 1.0 / n))
    tv = 0.5 * np.abs(chain - target).sum(1)
    assert tv.max() <= 0.05, (tv, chain, target)
    # stage 2 saw a fraction of the proposals, and each distinct reward is solved once
    assert 0.0 < float(np.mean(passed)) < 0.5
    assert int(state.num_trpo_solves) <= len(grid)
