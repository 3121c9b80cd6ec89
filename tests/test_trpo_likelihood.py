"""The TRPO likelihood as a function of the reward: closed-form T_π, bit-equal Q_TRPO(R)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from birl.domains import objectworld
from birl.domains import objectworld_thesis as ot
from birl.domains.objectworld_thesis import simulate
from birl.inference.solvers import trpo_transition as tt
from birl.inference.solvers.trpo import TRPOConfig, TRPOSolver
from birl.inference.solvers.trpo_cache import estimate_rows
from birl.inference.solvers.trpo_transition import (
    closed_form_policy_transition,
    thesis_policy_transition,
)
from birl.models.likelihood import log_likelihood

SMALL = dict(hidden_sizes=(8,), batch_size=400, horizon=10, cold_iterations=6, cache_samples=50)


@pytest.fixture(scope="module")
def world():
    return objectworld.thesis(n=3, num_colour1=1, num_colour2=1, seed=2)


def test_closed_form_policy_transition_matches_the_world(world):
    t_fn = thesis_policy_transition(world.config)
    # at a candidate's mean and σ it is the lifted tensor's row
    k = 5
    means = np.full(world.num_states, world.means[k])
    np.testing.assert_allclose(
        t_fn(means, world.config.sigma), world.exact_transition[:, k], atol=1e-12
    )
    # a broad policy with a different mean per state, against the simulator's Monte Carlo
    rng = np.random.default_rng(0)
    means = rng.uniform(-4.0, 10.0, world.num_states)  # any real value: taken mod 2π
    t = t_fn(means, 0.7)
    np.testing.assert_allclose(t.sum(1), 1.0, atol=1e-12)
    mc = estimate_rows(world.simulator, world.problem.action_space, means, 0.7, 40_000, rng)
    np.testing.assert_allclose(t, mc, atol=0.012)  # ≥ 5 standard errors of a 40,000-draw row
    with pytest.raises(ValueError, match=r"means must have shape \(9,\); got \(4,\)"):
        t_fn(np.zeros(4), 0.1)


@pytest.mark.parametrize("move_rule", ["nearest_cell", "compass"])
def test_restated_sector_maths_agree_with_the_domain(move_rule):
    np.testing.assert_array_equal(tt.DIRECTIONS, ot.DIRECTIONS)
    bounds = tt.sector_bounds(move_rule)
    np.testing.assert_allclose(bounds, ot.sector_bounds(move_rule), atol=0)
    means = np.linspace(-3.0, 9.0, 13)
    for std in (0.05, 0.7, 3.0):
        np.testing.assert_allclose(
            tt.sector_probabilities(bounds, means, std, 0.8),
            ot.sector_probabilities(means, std, move_prob=0.8, move_rule=move_rule),
            atol=1e-14,
        )
    world = objectworld.thesis(n=3, num_colour1=1, num_colour2=1, move_rule=move_rule, seed=0)
    dyn = thesis_policy_transition(world.config)
    np.testing.assert_allclose(
        dyn(np.full(9, world.means[3]), world.config.sigma), world.exact_transition[:, 3],
        atol=1e-12,
    )  # fmt: skip
    # single actions: the simulator's own successor distribution
    rng = np.random.default_rng(1)
    states, actions = np.repeat(np.arange(9), 3), rng.uniform(0, 2 * np.pi, 27)
    rows = dyn.action_rows(states, actions)
    draws = np.stack([world.simulator(states, actions, rng) for _ in range(20_000)], axis=1)
    mc = np.stack([np.bincount(d, minlength=9) / d.size for d in draws])
    np.testing.assert_allclose(rows, mc, atol=0.015)


def test_closed_form_is_recognised_for_the_thesis_simulator_only(world):
    assert closed_form_policy_transition(world.simulator) is not None
    assert closed_form_policy_transition(functools.partial(simulate, world.config)) is not None
    assert closed_form_policy_transition(lambda s, a, rng: s) is None
    assert TRPOSolver(world.simulator).closed_form
    assert not TRPOSolver(world.simulator, policy_transition=None).closed_form
    with pytest.raises(TypeError, match="policy_transition must be 'auto', None or a callable"):
        TRPOSolver(world.simulator, policy_transition="exact")


@pytest.mark.parametrize("closed_form", [True, False])
@pytest.mark.parametrize("init_policy", ["random", "lifted"])
def test_q_trpo_is_a_deterministic_function_of_the_reward(world, closed_form, init_policy):
    """The same R gives bit-equal Q, also after solving other rewards in between and
    without the memo (a fresh solve each time); another seed gives another Q."""
    cfg = TRPOConfig(**SMALL, init_policy=init_policy, memo_size=0)
    transition = "auto" if closed_form else None
    solver = TRPOSolver(world.simulator, config=cfg, policy_transition=transition)
    problem, rng = world.problem, np.random.default_rng(3)
    r = np.round(rng.uniform(-1, 1, world.num_states), 1)
    q = solver.q_function(problem, r, seed=11)
    for _ in range(2):
        solver.q_function(problem, np.round(rng.uniform(-1, 1, world.num_states), 1), seed=11)
    np.testing.assert_array_equal(solver.q_function(problem, r, seed=11), q)
    assert not np.array_equal(solver.q_function(problem, r, seed=12), q)
    # the memo returns the same numbers, and says when it answered
    memo = TRPOSolver(world.simulator, config=TRPOConfig(**SMALL, init_policy=init_policy),
                      policy_transition=transition)  # fmt: skip
    assert memo.solve_from_scratch(problem, r, 11)[2]
    assert not memo.solve_from_scratch(problem, r, 11)[2]
    np.testing.assert_array_equal(memo.q_function(problem, r, seed=11), q)


def test_chain_scores_a_reward_the_same_whatever_its_history(world):
    """Inside the jitted kernel: the Q a proposal gets depends on the proposed reward only —
    not on the chain's current state or the step's key — so the log-likelihood at a fixed
    R has no noise (sd 0), and it equals the host's Q_TRPO(R)."""
    problem = world.problem
    demos = world.demonstrations(jax.random.key(0))
    solver = TRPOSolver(world.simulator, config=TRPOConfig(**SMALL, memo_size=0))
    rng = np.random.default_rng(4)
    target = jnp.asarray(np.round(rng.uniform(-1, 1, world.num_states), 1), jnp.float32)
    propose = jax.jit(lambda st, k: solver.propose(problem, st, target, 0, 0.0, k))
    lls, solved = [], []
    for i in range(3):
        start = jnp.asarray(np.round(rng.uniform(-1, 1, world.num_states), 1), jnp.float32)
        state = solver.init(problem, start, jax.random.key(7))  # one chain: one seed
        _, q, info = propose(state, jax.random.key(100 + i))
        lls.append(float(log_likelihood(problem, demos, q, alpha=5.0)))
        solved.append(bool(info.solver_called))
    assert len(set(lls)) == 1, lls  # sd 0 across histories and step keys
    assert all(solved)  # memo_size=0: every proposal a solve
    seed = int(state.seed)
    q_host = solver.q_function(problem, np.asarray(target), seed=seed)
    np.testing.assert_allclose(q, q_host, rtol=1e-5, atol=1e-5)
