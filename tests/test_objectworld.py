"""Object-World, thesis and Levine variants."""

from __future__ import annotations

import doctest
import functools
import math
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from birl.domains import objectworld, objectworld_grid, objectworld_levine, objectworld_thesis
from birl.models import ActionSpace, MonteCarloTransitionModel, policy_iteration


def _phi(z: float) -> float:
    return 0.5 * (1.0 + math.erf(z / math.sqrt(2.0)))


def _q_exact(transition, reward, gamma, policy):
    """Float64 ``Q^π`` by a direct linear solve (the oracle for the domain's solver)."""
    s = np.arange(len(reward))
    v = np.linalg.solve(np.eye(len(reward)) - gamma * transition[s, policy], reward)
    return reward[:, None] + gamma * transition @ v, v


# --------------------------------------------------------------------------- thesis: settings


@pytest.mark.parametrize("setting", [1, 2, 3, 4, 5])
def test_settings_sizes_and_object_counts(setting):
    spec = objectworld.SETTINGS[setting]
    world = objectworld.thesis(setting=setting, seed=setting)
    assert world.n == spec.n and world.problem.num_states == spec.n**2
    assert world.problem.num_actions == 16 and world.problem.is_continuous
    assert world.problem.gamma == pytest.approx(0.9) and world.problem.sigma == pytest.approx(0.1)
    assert int(np.sum(world.objects["outer"] == 1)) == spec.num_colour1
    assert int(np.sum(world.objects["outer"] == 2)) == spec.num_colour2
    cells = world.objects["y"] * world.n + world.objects["x"]
    assert len(np.unique(cells)) == len(cells)  # distinct cells
    np.testing.assert_allclose(np.asarray(world.problem.transition).sum(-1), 1.0, atol=1e-6)
    np.testing.assert_allclose(world.exact_transition.sum(-1), 1.0, atol=1e-12)
    assert world.true_reward.shape == (spec.n**2,) and world.features.shape == (spec.n**2, 4)
    np.testing.assert_array_equal(world.problem.features, world.features)
    demos = world.demonstrations(jax.random.key(0))
    assert demos.shape == (spec.num_trajectories, spec.length)


def test_settings_table_matches_design():
    got = {
        k: (v.n, v.num_colour1, v.num_colour2, v.num_trajectories, v.length)
        for k, v in objectworld.SETTINGS.items()
    }
    assert got == {
        1: (4, 1, 1, 8, 4),
        2: (5, 2, 1, 10, 4),
        3: (6, 2, 2, 12, 4),
        4: (8, 3, 3, 16, 4),
        5: (10, 4, 4, 20, 4),
    }


def test_defaults_and_custom_instance():
    assert objectworld.thesis().config.setting is None and objectworld.thesis().n == 4
    world = objectworld.thesis(n=7, seed=3)
    assert world.config.num_trajectories == 14 and world.config.length == 4
    tiny = objectworld.thesis(n=2, num_colour1=1, num_colour2=1, num_candidates=8, seed=5)
    assert (tiny.problem.num_states, tiny.problem.num_actions) == (4, 8)
    np.testing.assert_allclose(np.asarray(tiny.problem.means), 2 * np.pi * np.arange(8) / 8)
    assert tiny.expert_policy.shape == (4,)
    overridden = objectworld.thesis(setting=3, num_trajectories=2, length=6, seed=1)
    assert overridden.n == 6 and overridden.demonstrations(jax.random.key(1)).shape == (2, 6)


def test_same_seed_same_world_and_different_seeds_differ():
    a, b = objectworld.thesis(setting=4, seed=11), objectworld.thesis(setting=4, seed=11)
    np.testing.assert_array_equal(a.objects, b.objects)
    np.testing.assert_array_equal(a.true_reward, b.true_reward)
    placements = {objectworld.thesis(setting=4, seed=s).objects.tobytes() for s in range(5)}
    assert len(placements) == 5


def test_coords_and_index():
    world = objectworld.thesis(setting=2, seed=0)
    assert world.coords(7) == (2, 1) and world.index(2, 1) == 7
    x, y = world.coords(np.arange(25))
    np.testing.assert_array_equal(world.index(x, y), np.arange(25))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"setting": 6}, r"setting must be one of \[1, 2, 3, 4, 5\]; got 6"),
        ({"n": 1}, r"n must be an integer >= 2; got 1"),
        ({"n": 2, "num_colour1": 3, "num_colour2": 2}, r"5 objects do not fit on distinct cells"),
        ({"setting": 1, "num_colour1": 0}, r"num_colour1 must be an integer >= 1; got 0"),
        ({"setting": 1, "metric": "cosine"}, r"metric must be one of .*got 'cosine'"),
        ({"setting": 1, "transition": "sampled"}, r"transition must be one of .*'sampled'"),
        ({"setting": 1, "sigma": 0.0}, r"sigma must be a positive number; got 0.0"),
        ({"setting": 1, "move_prob": 1.5}, r"move_prob must lie in \[0, 1\]; got 1.5"),
        ({"setting": 1, "num_samples": 0}, r"num_samples must be an integer >= 1; got 0"),
        ({"setting": 1, "move_rule": "hex"}, r"move_rule must be one of"),
        ({"setting": 1, "seed": -1}, r"seed must be an integer >= 0; got -1"),
        (
            {"n": 5, "objects": [(1, 1, 1), (1, 1, 2)]},
            r"two objects share cell \(x, y\) = \(1, 1\)",
        ),
        ({"n": 5, "objects": [(7, 1, 1)]}, r"object 0 has x = 7; expected an integer in \[0, 5\)"),
        ({"n": 5, "objects": [(0, 1, 1)], "num_colour1": 2}, r"num_colour1=2 disagrees"),
        ({"n": 5, "objects": [(0, 1, 1), (2, 2, 4)]}, r"object 1 has outer colour 4"),
    ],
)
def test_thesis_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        objectworld.thesis(**kwargs)


# --------------------------------------------------------------------------- thesis: reward


#: Hand-computed rewards for colour 1 at (1, 1) and colour 2 at (3, 1) on a 5x5 grid, rows y.
_THESIS_GOLDEN = np.array(
    [
        [-1, -1, -1, 0, 0],
        [-1, -1, 1, 1, 0],
        [-1, -1, -1, 0, 0],
        [0, -1, 0, 0, 0],
        [0, 0, 0, 0, 0],
    ],
    dtype=float,
)


@pytest.mark.parametrize("metric", ["euclidean", "manhattan"])
def test_thesis_reward_golden(metric):
    world = objectworld.thesis(n=5, objects=[(1, 1, 1), (3, 1, 2)], metric=metric, seed=0)
    np.testing.assert_array_equal(world.true_reward.reshape(5, 5), _THESIS_GOLDEN)


def test_thesis_reward_chebyshev_and_features():
    world = objectworld.thesis(n=5, objects=[(1, 1, 1), (3, 1, 2)], metric="chebyshev", seed=0)
    r = world.true_reward
    assert r[world.index(3, 3)] == -1.0  # Chebyshev d1 = 2, d2 = 2 (Euclidean: d1 = √8 → 0)
    assert r[world.index(2, 2)] == 1.0  # diagonal neighbour of colour 2 is within 1
    assert r[world.index(3, 0)] == 1.0 and r[world.index(4, 2)] == 0.0
    # features stay Euclidean distances, then normalised coordinates
    assert world.feature_names == ("distance_colour1", "distance_colour2", "x", "y")
    np.testing.assert_allclose(world.features[0], [math.sqrt(2), math.sqrt(10), 0.0, 0.0])
    np.testing.assert_allclose(
        world.features[world.index(4, 3)], [math.sqrt(13), math.sqrt(5), 1.0, 0.75]
    )


def test_thesis_absent_colour_and_distractors():
    world = objectworld.thesis(n=3, num_colour1=1, num_colour2=0, num_distractors=2, seed=4)
    assert world.feature_names[:3] == ("distance_colour1", "distance_colour2", "distance_colour3")
    np.testing.assert_allclose(world.features[:, 1], 3 * math.sqrt(2))
    assert set(np.unique(world.true_reward)) <= {-1.0, 0.0}  # no colour 2: never +1
    assert np.sum(world.objects["outer"] == 3) == 2
    np.testing.assert_array_equal(
        objectworld.thesis_reward([2.0, 2.0, 2.1], [1.0, 1.1, 0.0]), [1.0, -1.0, 0.0]
    )


# --------------------------------------------------------------------------- thesis: dynamics


def test_sector_bounds_tile_the_circle():
    for rule in ("nearest_cell", "compass"):
        b = objectworld.sector_bounds(rule)
        np.testing.assert_allclose(b[1:, 0], b[:-1, 1])
        assert b[-1, 1] - b[0, 0] == pytest.approx(2 * np.pi)
    b = objectworld.sector_bounds()
    np.testing.assert_allclose(b[0], [-np.pi / 6, np.pi / 6])  # east: round(cos) = 1, sin → 0
    np.testing.assert_allclose(b[1], [np.pi / 6, np.pi / 3])  # north-east
    np.testing.assert_allclose(objectworld.sector_bounds("compass")[0], [-np.pi / 8, np.pi / 8])


def test_sector_probabilities_golden():
    sigma, eps = 0.1, 0.1
    p = objectworld.sector_probabilities([0.0], sigma, move_prob=0.9)[0]
    east = 0.9 * (_phi(np.pi / 6 / sigma) - _phi(-np.pi / 6 / sigma)) + eps / 6
    ne = 0.9 * (_phi(np.pi / 3 / sigma) - _phi(np.pi / 6 / sigma)) + eps / 12
    north = 0.9 * (_phi(2 * np.pi / 3 / sigma) - _phi(np.pi / 3 / sigma)) + eps / 6
    np.testing.assert_allclose(p[:3], [east, ne, north], rtol=1e-12, atol=1e-15)
    assert p.sum() == pytest.approx(1.0, abs=1e-12)
    # a mean between sectors: half the Gaussian mass on each side of the boundary
    mid = objectworld.sector_probabilities([np.pi / 6], 0.05, move_prob=1.0)[0]
    np.testing.assert_allclose(mid[:2], [0.5, 0.5], atol=1e-12)


def test_sector_probabilities_wrap_and_mirror():
    mu = np.array([0.05, 2 * np.pi - 0.05, 0.3])
    p = objectworld.sector_probabilities(mu, 0.4, move_prob=0.7)
    mirror = (8 - np.arange(8)) % 8
    np.testing.assert_allclose(p[1], p[0][mirror], atol=1e-14)  # μ ↦ −μ mirrors the sectors
    wide = objectworld.sector_probabilities([1.0], 50.0, move_prob=1.0)[0]
    widths = np.diff(objectworld.sector_bounds(), axis=1)[:, 0] / (2 * np.pi)
    np.testing.assert_allclose(wide, widths, atol=1e-6)  # a very wide wrapped normal ~ uniform
    np.testing.assert_allclose(p.sum(1), 1.0, atol=1e-12)


def test_exact_tensor_clamps_at_the_corner():
    world = objectworld.thesis(setting=1, seed=0)  # n = 4, K = 16: candidate 8 points west
    p = objectworld.sector_probabilities([np.pi], 0.1, move_prob=0.9)[0]
    e, ne, n_, nw, w, sw, s, se = p
    row = world.exact_transition[0, 8]
    np.testing.assert_allclose(row[[0, 1, 4, 5]], [w + sw + s, e + se, nw + n_, ne], atol=1e-14)
    assert row.sum() == pytest.approx(1.0, abs=1e-14)


@pytest.mark.parametrize(
    "rule, theta, expected",
    [
        ("nearest_cell", np.pi / 6 - 1e-6, (1, 0)),
        ("nearest_cell", np.pi / 6 + 1e-6, (1, 1)),
        ("nearest_cell", np.pi / 3 - 1e-6, (1, 1)),
        ("nearest_cell", np.pi / 3 + 1e-6, (0, 1)),
        ("nearest_cell", np.pi + 0.2, (-1, 0)),
        ("nearest_cell", 2 * np.pi - 0.6, (1, -1)),
        ("compass", np.pi / 8 - 1e-6, (1, 0)),
        ("compass", np.pi / 8 + 1e-6, (1, 1)),
    ],
)
def test_simulator_sector_boundaries(rule, theta, expected):
    world = objectworld.thesis(n=5, move_prob=1.0, move_rule=rule, seed=0)
    centre = world.index(2, 2)
    nxt = world.simulator(np.array([centre]), np.array([theta]), np.random.default_rng(0))
    assert world.coords(nxt[0]) == (2 + expected[0], 2 + expected[1])


def test_simulator_clamps_and_validates():
    world = objectworld.thesis(n=3, move_prob=1.0, seed=0)
    rng = np.random.default_rng(0)
    corner = world.index(2, 2)
    nxt = world.simulator(np.full(3, corner), np.array([0.0, np.pi / 4, np.pi / 2]), rng)
    np.testing.assert_array_equal(nxt, corner)  # east, north-east and north all leave the grid
    assert type(world).step is type(world).simulator  # one callable under both names
    with pytest.raises(ValueError, match=r"same shape; got \(2,\) and \(3,\)"):
        world.simulator(np.zeros(2, int), np.zeros(3), rng)
    with pytest.raises(ValueError, match=r"states must lie in \[0, 9\)"):
        world.simulator(np.array([9]), np.zeros(1), rng)


def test_monte_carlo_converges_like_inverse_sqrt_n():
    """``T̂`` from ``n`` samples per (s, k) has per-entry standard error ``√(p(1−p)/n)``.

    A 3×3 grid (every cell but the centre clamps) × 16 candidates (half of them between two
    sectors, so many entries are far from 0 and 1) give 768 entries with ``0 < p < 1``. Each
    standardised squared error ``z² = (T̂ − T)² / (p(1 − p)/n)`` has mean exactly 1 and
    variance ≲ 3.3 (binomial, ``n p ≥ 0.8``), so their mean has sd ≈ 0.065 (0.062 measured
    over 30 replications): ``|mean z² − 1| < 0.3`` is ~5 sd. The RMS error ratio
    ``e(n)/e(4n)`` has mean 2 and sd ≈ 0.12 (measured): the band [1.55, 2.6] is ≥ 3.8 sd on
    each side; the log–log slope has sd ≈ 0.013, so ``−0.5 ± 0.06`` is ~4.6 sd.
    """
    world = objectworld.thesis(n=3, seed=0)
    exact = world.exact_transition
    sim = functools.partial(objectworld.simulate, world.config)
    means = ActionSpace.angle().grid(16)
    errors = []
    inner = (exact > 0) & (exact < 1)
    for i, n in enumerate([100, 400, 1600, 6400]):
        model = MonteCarloTransitionModel(
            sim,
            9,
            ActionSpace.angle(),
            0.1,
            samples_per_candidate=n,
            rng=np.random.default_rng(100 + i),
        )
        model.add(means)
        est = model.transition()
        diff = est - exact
        assert np.all(diff[exact == 0] == 0)  # the simulator never reaches an impossible cell
        se = np.sqrt(exact * (1 - exact) / n)
        z = diff[inner] / se[inner]
        assert abs(np.mean(z**2) - 1.0) < 0.3, (n, np.mean(z**2))
        ok = (n * exact * (1 - exact))[inner] >= 10  # normal approximation holds
        assert ok.sum() > 100 or n < 1000
        assert np.all(np.abs(z[ok]) < 5.5)
        errors.append(np.sqrt(np.mean(diff**2)))
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    assert np.all((ratios > 1.55) & (ratios < 2.6)), ratios
    slope = np.polyfit(np.log([100, 400, 1600, 6400]), np.log(errors), 1)[0]
    assert slope == pytest.approx(-0.5, abs=0.06)


def test_monte_carlo_world():
    world = objectworld.thesis(setting=2, transition="monte_carlo", num_samples=2000, seed=3)
    again = objectworld.thesis(setting=2, transition="monte_carlo", num_samples=2000, seed=3)
    est = np.asarray(world.problem.transition)
    np.testing.assert_array_equal(est, np.asarray(again.problem.transition))
    assert world.monte_carlo is not None and world.monte_carlo.num_candidates == 16
    assert np.abs(est - world.exact_transition).max() < 5 * math.sqrt(0.25 / 2000)
    exact = objectworld.thesis(setting=2, seed=3)
    np.testing.assert_array_equal(world.expert_policy, exact.expert_policy)  # exact dynamics
    np.testing.assert_array_equal(world.problem.features, exact.features)
    assert exact.monte_carlo is None and world.problem.info["transition"] == "monte_carlo"


def test_expert_policy_is_optimal():
    world = objectworld.thesis(setting=3, seed=2)
    q, v = _q_exact(world.exact_transition, world.true_reward, 0.9, world.expert_policy)
    np.testing.assert_allclose(world.expert_value, v, atol=1e-9)
    s = np.arange(world.num_states)
    assert np.max(q.max(1) - q[s, world.expert_policy]) < 1e-8


@pytest.mark.slow
def test_expert_policy_agrees_with_jax_policy_iteration():
    """The package's JAX policy iteration (float32) reaches the same optimal values."""
    for world in (objectworld.thesis(setting=3, seed=2), objectworld.levine(n=8, seed=1)):
        _, v_jax, _ = policy_iteration(world.problem, jnp.asarray(world.true_reward))
        np.testing.assert_allclose(np.asarray(v_jax), world.expert_value, rtol=1e-5, atol=1e-4)


# --------------------------------------------------------------------------- thesis: demos


def test_thesis_demonstrations():
    world = objectworld.thesis(setting=2, seed=7)
    key = jax.random.key(42)
    demos = world.demonstrations(key)
    same = world.demonstrations(key)
    np.testing.assert_array_equal(demos.states, same.states)
    np.testing.assert_array_equal(demos.actions, same.actions)
    other = world.demonstrations(jax.random.key(43))
    assert not np.array_equal(demos.actions, other.actions)
    assert demos.shape == (10, 4) and demos.states.dtype == np.int64
    demos.validate(world.problem)
    assert np.all((demos.actions >= 0) & (demos.actions < 2 * np.pi))
    # every step is possible under the exact dynamics of the expert's candidate
    s, s_next = demos.states[:, :-1], demos.states[:, 1:]
    k = world.expert_policy[s]
    assert np.all(world.exact_transition[s, k, s_next] > 0)
    # actions are drawn around the expert's candidate mean (σ = 0.1)
    mu = world.means[world.expert_policy[demos.states]]
    gap = np.abs(np.angle(np.exp(1j * (demos.actions - mu))))
    assert np.all(gap < 0.6)
    big = world.demonstrations(jax.random.PRNGKey(0), num_trajectories=300, length=2)
    assert big.shape == (300, 2) and len(np.unique(big.states[:, 0])) == 25  # uniform starts
    with pytest.raises(TypeError, match=r"rng_key must be a JAX PRNG key .*got int"):
        world.demonstrations(0)
    with pytest.raises(ValueError, match=r"length must be an integer >= 1; got 0"):
        world.demonstrations(key, length=0)


def test_build_speed():
    objectworld.thesis(setting=5, seed=0)
    objectworld.levine(n=16, seed=0)
    t0 = time.perf_counter()
    objectworld.thesis(setting=5, seed=1)
    t1 = time.perf_counter()
    objectworld.levine(n=16, seed=1)
    t2 = time.perf_counter()
    assert t1 - t0 < 1.0 and t2 - t1 < 1.0, (t1 - t0, t2 - t1)


# --------------------------------------------------------------------------- Levine


def test_levine_defaults():
    world = objectworld.levine(n=16, determinism=0.7, seed=0)
    assert (world.problem.num_states, world.problem.num_actions) == (256, 5)
    assert not world.problem.is_continuous and world.problem.gamma == pytest.approx(0.9)
    assert world.features.shape == (256, 4) and len(world.objects) >= 1
    assert world.feature_names == (
        "distance_outer1",
        "distance_outer2",
        "distance_inner1",
        "distance_inner2",
    )
    np.testing.assert_allclose(np.asarray(world.problem.transition).sum(-1), 1.0, atol=1e-6)
    assert set(np.unique(world.true_reward)) <= {-10.0, 0.0, 5.0}
    discrete = objectworld.levine(n=16, seed=0, discrete_features=True)
    assert discrete.features.shape == (256, 60) and set(np.unique(discrete.features)) <= {0, 1}
    np.testing.assert_array_equal(discrete.objects, world.objects)  # same seed, same placement
    assert objectworld.ACTIONS == ("stay", "+x", "-x", "+y", "-y")


def test_levine_forces_one_object():
    world = objectworld.levine(n=5, placement_prob=1e-12, seed=3)
    assert len(world.objects) == 1
    dense = objectworld.levine(n=5, placement_prob=1.0, seed=3)
    assert len(dense.objects) == 25
    assert set(np.unique(dense.objects["inner"])) <= {1, 2}


def test_levine_transition_semantics():
    det = 0.7
    world = objectworld.levine(n=4, determinism=det, seed=0)
    t = np.asarray(world.problem.transition, dtype=float)
    o = (1 - det) / 4
    interior = world.index(1, 1)  # action +x: intended (2, 1), others stay, −x, +y, −y
    row = t[interior, 1]
    expect = {
        world.index(2, 1): det,
        interior: o,
        world.index(0, 1): o,
        world.index(1, 2): o,
        world.index(1, 0): o,
    }
    for s2, p in expect.items():
        assert row[s2] == pytest.approx(p, abs=1e-6)
    assert row.sum() == pytest.approx(1.0, abs=1e-6)
    corner = t[0, 2]  # −x at (0, 0): clamped to stay; −y also stays
    assert corner[0] == pytest.approx(det + 2 * o, abs=1e-6)
    assert corner[1] == pytest.approx(o, abs=1e-6) and corner[4] == pytest.approx(o, abs=1e-6)
    det1 = np.asarray(objectworld.levine(n=4, determinism=1.0, seed=0).problem.transition)
    np.testing.assert_array_equal(det1.max(-1), 1.0)
    assert det1[interior, 3, world.index(1, 2)] == 1.0 and det1[interior, 0, interior] == 1.0


def test_levine_step_matches_transition():
    world = objectworld.levine(n=4, determinism=0.7, seed=0)
    t = np.asarray(world.problem.transition, dtype=float)
    rng = np.random.default_rng(5)
    m = 40_000
    for s, a in [(5, 1), (0, 2), (15, 0)]:
        nxt = world.step(np.full(m, s), np.full(m, a), rng)
        freq = np.bincount(nxt, minlength=16) / m
        se = np.sqrt(t[s, a] * (1 - t[s, a]) / m)
        assert np.all(np.abs(freq - t[s, a]) <= 5 * se + 1e-12)
    assert type(world).simulator is type(world).step
    with pytest.raises(ValueError, match=r"actions must be integers in \[0, 5\)"):
        world.step(np.array([0]), np.array([5]), rng)


#: Hand-computed rewards for outer colour 1 at (0, 0) and outer colour 2 at (2, 1), rows y.
_LEVINE_GOLDEN = np.array(
    [[-10, 5, 5, 0], [-10, 5, 5, 0], [-10, 5, 5, 0], [0, 0, 0, 0]], dtype=float
)


def test_levine_reward_and_features_golden():
    objects = [(0, 0, 1, 2), (2, 1, 2, 2)]
    world = objectworld.levine(n=4, objects=objects, seed=0)
    np.testing.assert_array_equal(world.true_reward.reshape(4, 4), _LEVINE_GOLDEN)
    absent = 4 * math.sqrt(2)
    np.testing.assert_allclose(
        world.features[world.index(3, 3)], [math.sqrt(18), math.sqrt(5), absent, math.sqrt(5)]
    )
    np.testing.assert_allclose(world.features[0], [0.0, math.sqrt(5), absent, 0.0])
    disc = objectworld.levine(n=4, objects=objects, discrete_features=True, seed=0)
    assert disc.features.shape == (16, 12) and disc.feature_names[2] == "distance_outer1<3"
    # blocks of (n − 1) = 3 indicators "distance < d", d = 1, 2, 3
    np.testing.assert_array_equal(disc.features[0], [1, 1, 1, 0, 0, 1, 0, 0, 0, 1, 1, 1])
    np.testing.assert_array_equal(disc.features[1][:3], [0, 1, 1])  # distance 1 is not < 1
    np.testing.assert_array_equal(
        disc.features[world.index(3, 3)], [0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 0, 1]
    )


def test_levine_demonstrations_and_expert():
    world = objectworld.levine(n=8, seed=4)
    demos = world.demonstrations(jax.random.key(9))
    assert demos.shape == (16, 8)
    again = world.demonstrations(jax.random.key(9))
    np.testing.assert_array_equal(demos.states, again.states)
    np.testing.assert_array_equal(demos.actions, world.expert_policy[demos.states])
    t = np.asarray(world.problem.transition, dtype=float)
    assert np.all(t[demos.states[:, :-1], demos.actions[:, :-1], demos.states[:, 1:]] > 0)
    demos.validate(world.problem)
    q, v = _q_exact(t, world.true_reward, 0.9, world.expert_policy)
    np.testing.assert_allclose(world.expert_value, v, rtol=1e-5, atol=1e-4)  # float32 tensor
    assert np.max(q.max(1) - q[np.arange(64), world.expert_policy]) < 1e-4


@pytest.mark.parametrize(
    "kwargs, err, match",
    [
        ({"n": 1}, ValueError, r"n must be an integer >= 2; got 1"),
        ({"determinism": 1.5}, ValueError, r"determinism must lie in \[0, 1\]; got 1.5"),
        ({"num_colours": 1}, ValueError, r"num_colours must be an integer >= 2; got 1"),
        ({"placement_prob": 0.0}, ValueError, r"placement_prob must lie in \(0, 1\]"),
        ({"discrete_features": "yes"}, TypeError, r"discrete_features must be a bool"),
        ({"n": 4, "objects": [(0, 0, 3, 1)]}, ValueError, r"outer colour 3; expected a colour"),
        ({"n": 4, "objects": []}, ValueError, r"objects is empty"),
    ],
)
def test_levine_errors(kwargs, err, match):
    with pytest.raises(err, match=match):
        objectworld.levine(**kwargs)


# --------------------------------------------------------------------------- shared


def test_solve_policy_matches_direct_solve():
    rng = np.random.default_rng(0)
    t = rng.random((30, 4, 30)) ** 8
    t /= t.sum(-1, keepdims=True)
    r = rng.standard_normal(30)
    policy, value, q = objectworld.solve_policy(t, r, 0.95)
    q_ref, v_ref = _q_exact(t, r, 0.95, policy)
    np.testing.assert_allclose(value, v_ref, atol=1e-9)
    np.testing.assert_allclose(q, q_ref, atol=1e-9)
    assert np.max(q_ref.max(1) - q_ref[np.arange(30), policy]) < 1e-9


def test_make_objects_and_nearest_distance():
    objs = objectworld.make_objects([(0, 0, 1), (2, 2, 2, 1)])
    assert objs.dtype == objectworld.OBJECT_DTYPE and objs["inner"].tolist() == [0, 1]
    d = objectworld.nearest_distance(3, objs, [1, 2, 5], metric="manhattan", absent=-1.0)
    np.testing.assert_array_equal(
        d[objectworld_grid.cell_coords(3).tolist().index([1, 2])], [3.0, 1.0, -1.0]
    )
    with pytest.raises(ValueError, match=r"must be \(x, y, outer\) or \(x, y, outer, inner\)"):
        objectworld.make_objects([(0, 0)])
    with pytest.raises(TypeError, match=r"objects must be a sequence"):
        objectworld.make_objects(5)


@pytest.mark.parametrize(
    "module", [objectworld, objectworld_grid, objectworld_thesis, objectworld_levine]
)
def test_doctests(module):
    result = doctest.testmod(module)
    assert result.failed == 0 and result.attempted > 0
