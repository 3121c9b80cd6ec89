"""Random-walk action-distribution spaces (thesis Alg. 6)."""

import math

import jax
import numpy as np
import pytest

from birl.inference import expected_range, random_walk_candidates
from birl.models import ActionSpace


def test_expected_range_formulas():
    assert expected_range(1) == pytest.approx(math.sqrt(8 / math.pi))
    assert expected_range(100) == pytest.approx(math.sqrt(800 / math.pi))  # 15.96
    assert expected_range(100, dim=2) == pytest.approx(math.pi * 100 / math.log(100))
    with pytest.raises(ValueError, match="n must be >= 1; got 0"):
        expected_range(0)
    with pytest.raises(ValueError, match="dim must be 1 or 2; got 3"):
        expected_range(5, dim=3)


def test_expected_range_matches_simulated_walks():
    # Monte Carlo check of ⟨R_n⟩ ≈ sqrt(8n/π) for n = 400 (asymptotic; +1 site correction).
    rng = np.random.default_rng(0)
    steps = rng.choice([-1, 1], size=(4000, 400))
    pos = np.cumsum(steps, axis=1)
    sites = pos.max(1) - pos.min(1) + 1
    assert sites.mean() == pytest.approx(expected_range(400), rel=0.05)


def test_walk_visits_a_contiguous_run_including_the_start():
    space = ActionSpace(low=-11.2, high=11.2)
    start = np.array([0.0, 5.0, -11.2])
    means, mask = random_walk_candidates(jax.random.key(0), start, space, step=0.5, n=30)
    means, mask = np.asarray(means), np.asarray(mask)
    target = math.ceil(expected_range(30))
    for i, s in enumerate(start):
        visited = np.sort(means[i][mask[i]])
        assert np.any(np.isclose(visited, s))  # the walk starts at π(s)
        np.testing.assert_allclose(np.diff(visited), 0.5, atol=1e-5)  # contiguous lattice run
        assert len(visited) <= target  # stops once the expected range is reached
        assert np.all((visited >= space.low - 1e-6) & (visited <= space.high + 1e-6))


def test_walk_wraps_on_a_circle_and_is_deterministic():
    space = ActionSpace.angle()
    start = np.array([0.05, 6.2])
    a = random_walk_candidates(jax.random.key(1), start, space, step=0.1, n=50)
    b = random_walk_candidates(jax.random.key(1), start, space, step=0.1, n=50)
    np.testing.assert_array_equal(a[0], b[0])
    means, mask = np.asarray(a[0]), np.asarray(a[1])
    assert np.all((means >= 0) & (means < 2 * math.pi))
    for i in range(2):
        assert len(np.unique(np.round(means[i][mask[i]], 5))) == mask[i].sum()  # distinct


def test_walk_rejects_bad_arguments():
    space = ActionSpace.angle()
    with pytest.raises(ValueError, match="step must be positive; got 0"):
        random_walk_candidates(jax.random.key(0), np.zeros(1), space, step=0, n=5)
    with pytest.raises(ValueError, match="n must be >= 1; got 0"):
        random_walk_candidates(jax.random.key(0), np.zeros(1), space, step=0.1, n=0)
