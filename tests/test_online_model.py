"""The online (Monte Carlo) lifted MDP of ``birl-mc``: candidates, counts, determinism."""

import dataclasses

import jax
import numpy as np
import pytest

from birl.experiments import METHODS
from birl.experiments.online_model import monte_carlo_problem, walk_candidate_means
from birl.experiments.trials import build_trial


def _trial(setting=1, trial=0):
    world, demos, _ = build_trial("objectworld", setting, trial, 0)
    return world, demos


def test_grid_rows_match_the_exact_tensor_within_their_binomial_error():
    """Each grid row is a mean of ``n = 400`` indicator draws, so ``T̂ − T`` has sd
    ``sqrt(T(1 − T)/n)``; over the 16·16·16 entries a 6-sd bound (plus one count) fails with
    probability far below 1e-5."""
    world, demos = _trial()
    n = 400
    problem, info = monte_carlo_problem(world, demos, jax.random.key(3), samples_per_candidate=n)
    k = world.problem.num_actions
    est = np.asarray(problem.transition)[:, :k]
    exact = np.asarray(world.exact_transition)
    sd = np.sqrt(exact * (1.0 - exact) / n)
    assert np.all(np.abs(est - exact) <= 6.0 * sd + 1.0 / n)
    np.testing.assert_allclose(est.sum(-1), 1.0, atol=1e-6)
    assert info["simulator_steps"] == info["num_candidates"] * world.num_states * n


def test_walk_candidates_lie_on_the_refined_lattice_and_extend_the_grid():
    world, demos = _trial(setting=2)
    problem, info = monte_carlo_problem(world, demos, jax.random.key(0))
    k = world.problem.num_actions
    means = np.asarray(problem.means, dtype=np.float64)
    np.testing.assert_allclose(means[:k], world.problem.means, atol=1e-6)
    step = 2 * np.pi / (2 * k)
    sites = means[k:] / step
    np.testing.assert_allclose(sites, np.round(sites), atol=1e-4)
    # the refined lattice has 2K sites, K of them the grid: at most K walk candidates
    assert 1 <= info["walk_candidates"] == means.size - k <= k
    assert len(np.unique(np.round(sites))) == sites.size
    # every demonstrated action's nearest lattice site is a candidate (walks start there)
    start = np.round(np.asarray(demos.actions).ravel() / step) % (2 * k)
    assert set(start.astype(int)) <= set(np.round(means / step).astype(int) % (2 * k))


def test_same_key_same_model_other_key_other_counts():
    world, demos = _trial()
    a, _ = monte_carlo_problem(world, demos, jax.random.key(5))
    b, _ = monte_carlo_problem(world, demos, jax.random.key(5))
    c, _ = monte_carlo_problem(world, demos, jax.random.key(6))
    np.testing.assert_array_equal(np.asarray(a.transition), np.asarray(b.transition))
    np.testing.assert_array_equal(np.asarray(a.means), np.asarray(b.means))
    assert not np.array_equal(np.asarray(a.transition)[:, :16], np.asarray(c.transition)[:, :16])


def test_walks_need_a_continuous_problem_and_integer_sizes():
    world, demos = _trial()

    with pytest.raises(ValueError, match="walk_steps must be an integer >= 1; got 0"):
        walk_candidate_means(
            jax.random.key(0), demos.actions, world.problem, walk_refinement=2, walk_steps=0
        )


def test_birl_mc_method_runs_on_the_estimated_mdp():
    world, demos = _trial()
    method = METHODS["birl-mc"]
    config = dataclasses.replace(
        method.config, converge=False, num_chains=2, num_warmup=200, num_samples=400
    )
    result = method(world, demos, jax.random.key(1), config)
    assert result.method == "birl-mc"
    assert result.posterior.shape == (2, 20, world.num_states)
    assert result.diagnostics["num_candidates"] > world.problem.num_actions
    assert np.all(np.abs(result.reward) <= 1.0)
