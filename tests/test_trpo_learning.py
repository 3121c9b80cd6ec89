"""TRPO learns from a random start: cold solves against the lifted optimum (slow)."""

import sys
from pathlib import Path

import numpy as np
import pytest

from birl.domains import objectworld
from birl.inference.solvers.trpo import TRPOConfig, TRPOSolver, trpo_policy_value, trpo_solve
from birl.inference.solvers.trpo_policy import policy_means
from birl.inference.solvers.trpo_transition import thesis_policy_transition
from birl.models import policy_iteration

sys.path.insert(0, str(Path(__file__).parent))
from test_trpo import grid_problem  # noqa: E402

RANDOM = TRPOConfig(init_policy="random")


def _exact_value(world, params, config, reward):
    """``V^π`` of the Gaussian policy with the closed-form ``T_π`` (no Monte Carlo)."""
    means, std = policy_means(world.problem, params, config)
    t_pi = thesis_policy_transition(world.config)(means, std)
    return np.linalg.solve(np.eye(world.num_states) - world.problem.gamma * t_pi, reward)


@pytest.mark.slow
@pytest.mark.parametrize("setting", [1, 2, 3])
def test_cold_random_init_solve_reaches_the_lifted_optimum(setting):
    """Within 5% (relative L1 of ``V``) of the exact lifted optimum (K = 16), on two
    placements × two solver seeds per setting; measured 0.04–2.9% over placements 0–5 and
    0.1–1% over seeds 0–9 of placement 0 (about 1 s a solve)."""
    for placement in (0, 1):
        world = objectworld.thesis(setting=setting, seed=placement)
        solver = TRPOSolver(world.simulator, config=RANDOM)
        r = world.true_reward
        v_star = np.asarray(policy_iteration(world.problem, r)[1], float)
        for seed in (setting, setting + 10):
            res = solver.solve(world.problem, r, seed=seed)
            assert res.num_accepted >= 0.8 * RANDOM.cold_iterations  # it trains
            v = _exact_value(world, res.params, RANDOM, r)
            gap = np.abs(v - v_star).sum() / np.abs(v_star).sum()
            assert gap <= 0.05, (setting, placement, seed, gap)


@pytest.mark.slow
@pytest.mark.parametrize("setting", [1, 2, 3])
def test_cold_random_init_solve_beats_coarse_candidates(setting):
    """With K = 4 candidates (the axis directions only) the lifted optimum cannot move
    diagonally; the continuous policy can (measured gains in mean ``V``: 0.58, 0.72, 0.16)."""
    world = objectworld.thesis(setting=setting, seed=0, num_candidates=4)
    r = world.true_reward
    v4 = np.asarray(policy_iteration(world.problem, r)[1], float)
    res = TRPOSolver(world.simulator, config=RANDOM).solve(world.problem, r, seed=1)
    v = _exact_value(world, res.params, RANDOM, r)
    assert v.mean() > v4.mean() + 0.1


@pytest.mark.slow
def test_cold_random_init_solve_beats_coarse_candidates_by_monte_carlo():
    """Moves of length 2 (16 reachable displacements) with K = 8 candidates and no closed
    form: the vine batch's ``Q`` from simulator draws (measured: +0.24 mean ``V``, 97% of the
    states at least as good)."""
    problem, sim, reward = grid_problem(6, 8, stride=2.0, samples=2000)
    v8 = np.asarray(policy_iteration(problem, reward)[1])
    res = trpo_solve(problem, sim, reward, config=RANDOM, seed=0)
    v = trpo_policy_value(problem, reward, res.params, simulator=sim, config=RANDOM,
                          rng=np.random.default_rng(1), num_samples=20000)  # fmt: skip
    assert v.mean() > v8.mean() + 0.1
    assert np.mean(v >= v8 - 0.02) >= 0.9
