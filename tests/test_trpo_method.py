"""The ``birl-trpo`` method: delayed-acceptance chains on ``Q_TRPO`` and the TRPO policy's ILE."""

import dataclasses

import jax
import numpy as np
import pytest

pytest.importorskip("torch")

from birl.experiments import METHODS  # noqa: E402
from birl.experiments.methods import _trpo_solver  # noqa: E402
from birl.experiments.trials import build_trial  # noqa: E402
from birl.experiments.trpo_method import _trpo_policy_ile  # noqa: E402


def test_trpo_policy_ile_is_small_at_the_true_reward_and_large_at_zero():
    """At the true reward the TRPO policy is within 5% (relative L1 of V) of the lifted
    optimum (``tests/test_trpo_learning.py``), so its ILE is a few percent of ``‖V_E‖₁``; the
    zero reward's policy wanders, far from the expert."""
    world, _, _ = build_trial("objectworld", 1, 0, 0)
    solver = _trpo_solver(world, METHODS["birl-trpo"].config.trpo)
    scale = float(np.abs(world.expert_value).sum())
    at_truth = _trpo_policy_ile(world, solver, world.problem, world.true_reward, 0)
    at_zero = _trpo_policy_ile(world, solver, world.problem, np.zeros(world.num_states), 0)
    assert at_truth["trpo_policy_ile_p1"] <= 0.05 * scale
    assert at_zero["trpo_policy_ile_p1"] >= 0.3 * scale


@pytest.mark.slow
def test_birl_trpo_trial_records_its_chains_and_second_stage():
    world, demos, _ = build_trial("objectworld", 1, 0, 0)
    method = METHODS["birl-trpo"]
    config = dataclasses.replace(method.config, num_warmup=5, num_samples=20, num_chains=2)
    result = method(world, demos, jax.random.key(0), config)
    assert result.posterior.shape == (2, 20, world.num_states)
    d = result.diagnostics
    assert 0.0 < d["stage2_share"] <= 1.0
    assert 0.0 <= d["trpo_solves_per_1000"] <= 1000.0 * d["stage2_share"] + 1e-9
    assert set(result.sample_stats) == {"accept_prob", "is_accepted", "passed_first", "trpo_solved"}
    # a proposal accepted at stage 2 passed stage 1
    assert np.all(result.sample_stats["passed_first"] | ~result.sample_stats["is_accepted"])
    assert d["rhat_max"] >= 1.0 and d["trpo_policy_ile_p1"] >= 0.0  # inf: a chain stuck
    # the posterior lies on the δ = 0.25 lattice inside the box
    lattice = result.posterior / 0.25
    np.testing.assert_allclose(lattice, np.round(lattice), atol=1e-5)
    assert np.all(np.abs(result.posterior) <= 1.0 + 1e-6)
