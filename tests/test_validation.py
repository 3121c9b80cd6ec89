"""Bad input is rejected with a message naming the parameter; documented paths run.

Discrete-action chains under ``run_policywalk`` (traced actions), the validation of
``ActionSpace``, ``Problem`` and ``Demonstrations`` (non-finite means, sigma, strings, None),
and the normalisation of the wrapped-normal candidate density.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import logsumexp

from birl.models import (
    ActionSpace,
    Demonstrations,
    MonteCarloTransitionModel,
    Problem,
    birl_model,
    log_likelihood,
)


def two_state_problem():
    t = np.zeros((2, 2, 2))
    t[:, 0, 0] = 1.0
    t[:, 1, 1] = 1.0
    return Problem.from_tabular(t, gamma=0.9)


class _TracedDemos(Demonstrations):
    """Demonstrations around arrays that may be tracers (no numpy validation)."""

    def __init__(self, states, actions):
        object.__setattr__(self, "states", states)
        object.__setattr__(self, "actions", actions)


# ----------------------------------------------------------------- item 1: traced actions
def test_discrete_log_likelihood_accepts_traced_actions():
    p = two_state_problem()
    q = jnp.array([[0.0, math.log(3.0)], [1.0, 0.0]])
    states, actions = jnp.array([0, 1, 0]), jnp.array([1, 0, 1])
    eager = log_likelihood(p, Demonstrations(np.asarray(states), np.asarray(actions)), q, 2.0)
    traced = jax.jit(lambda s, a: log_likelihood(p, _TracedDemos(s, a), q, 2.0))(states, actions)
    assert float(traced) == pytest.approx(float(eager), rel=1e-6)


def test_run_policywalk_on_a_discrete_problem_and_a_bad_step_size():
    from birl.inference.checkpoint import run_policywalk

    p = two_state_problem()
    demos = Demonstrations(states=np.array([0, 1, 1]), actions=np.array([1, 1, 1]))
    kw = dict(rng_key=jax.random.key(0), num_warmup=10, num_samples=20, alpha=2.0)
    run = run_policywalk(birl_model, p, demos, num_chains=2, step_size=0.5, **kw)
    assert run.reward.shape == (2, 20, 2)
    assert np.all(np.isfinite(run.sample_stats["lp"]))
    for bad in (-1.0, 0.0, float("nan")):
        with pytest.raises(ValueError, match=r"step_size must be a positive number"):
            run_policywalk(birl_model, p, demos, step_size=bad, **kw)


# ----------------------------------------------------------------- item 5: ActionSpace
@pytest.mark.parametrize(
    "kw, error, message",
    [
        (dict(low="abc", high=1.0), TypeError, r"ActionSpace low must be a number; got 'abc'"),
        (dict(low=0.0, high=None), TypeError, r"ActionSpace high must be a number; got None"),
        (dict(low=0.0, high=np.inf), ValueError, r"finite bounds with low < high"),
        (dict(low=np.nan, high=1.0), ValueError, r"finite bounds with low < high"),
        (dict(low=-1e308, high=1e308), ValueError, r"width high - low overflows"),
        (dict(low=0.0, high=1.0, circular="yes"), TypeError, r"circular must be True or False"),
    ],
)
def test_action_space_rejects_bad_bounds(kw, error, message):
    with pytest.raises(error, match=message):
        ActionSpace(**kw)


def test_action_space_grid_and_sigma_checks():
    space = ActionSpace.angle()
    assert space.grid(4.0).shape == (4,)
    for bad, error in (("abc", TypeError), (2.5, TypeError), (0, ValueError), (True, TypeError)):
        with pytest.raises(error, match="number of candidates"):
            space.grid(bad)
    for bad, error, msg in [
        ("abc", TypeError, r"sigma must be a number; got 'abc'"),
        (None, TypeError, r"sigma must be a number; got None"),
        (np.inf, ValueError, r"sigma must be a positive, finite number; got inf"),
        (np.nan, ValueError, r"sigma must be a positive, finite number; got nan"),
        (-0.1, ValueError, r"sigma must be a positive, finite number; got -0.1"),
        (20.0, ValueError, r"sigma = 20 exceeds the width 6\.28319 of the circular"),
    ]:
        with pytest.raises(error, match=msg):
            space.log_density(np.array([0.0]), np.array([0.0]), bad)
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="sigma must be a positive, finite number"):
        space.sample(rng, 0.0, np.inf)
    # an interval has no upper bound on sigma, and a huge one does not overflow
    interval = ActionSpace(low=-1.0, high=1.0)
    for sigma in (50.0, 1e300, 7e307):
        assert np.isfinite(interval.log_density(np.array([0.0]), np.array([0.0]), sigma))


@pytest.mark.parametrize("sigma", [0.05, 0.5, 1.5, 2.5, 4.0, 6.0, 2 * math.pi])
@pytest.mark.parametrize("low, width", [(0.0, 2 * math.pi), (-1.0, 2.0)])
def test_wrapped_density_integrates_to_one(sigma, low, width):
    space = ActionSpace(low=low, high=low + width, circular=True)
    s = sigma * width / (2 * math.pi)
    a = np.linspace(low, low + width, 40001)
    for mean in (low, low + 0.3 * width, low + width):
        dens = np.exp(space.log_density(a, np.array(mean), s))
        assert np.trapezoid(dens, a) == pytest.approx(1.0, abs=1e-9)
    # jax and numpy agree
    dj = space.log_density(jnp.asarray(a[:5]), jnp.asarray(low + 0.1), s)
    np.testing.assert_allclose(dj, space.log_density(a[:5], np.array(low + 0.1), s), atol=2e-5)


def test_wrapped_density_is_unchanged_for_narrow_candidates():
    # sigma <= 0.4·width keeps the seven images of the original sum, so chains do not change
    space = ActionSpace.angle()
    a = np.linspace(0.0, 2 * math.pi, 101)
    for sigma in (0.1, 1.0, 0.4 * space.width):
        diff = np.mod(a - 1.0 + math.pi, space.width) - math.pi
        z = (diff[:, None] + np.arange(-3, 4) * space.width) / sigma
        ref = logsumexp(-0.5 * z**2, axis=-1) - math.log(sigma * math.sqrt(2 * math.pi))
        np.testing.assert_array_equal(space.log_density(a, np.array(1.0), sigma), ref)


# ----------------------------------------------------------------- item 5: Problem
def _continuous(**kw):
    t = np.full((2, 2, 2), 0.5)
    args = dict(action_space=ActionSpace.angle(), means=[0.0, 1.0], sigma=0.1, gamma=0.9)
    args.update(kw)
    return Problem.continuous(t, **args)


@pytest.mark.parametrize(
    "kw, error, message",
    [
        (dict(means=[0.0, np.nan]), ValueError, r"means must be finite; got means\[1\] = nan"),
        (dict(means=[np.inf, 1.0]), ValueError, r"means must be finite; got means\[0\] = inf"),
        (
            dict(means=[0.0, 7.0]),
            ValueError,
            r"means must lie in \[0\.0, 6\.28.*action_space\.wrap",
        ),
        (dict(means=[-0.5, 1.0]), ValueError, r"means must lie in \[0\.0, 6\.28"),
        (dict(means=["a", "b"]), TypeError, r"means must be an array of numbers; got dtype <U1"),
        (
            dict(means=[0.0, None]),
            ValueError,
            r"means must be finite; got means\[1\] = nan",
        ),
        (dict(sigma=np.inf), ValueError, r"sigma must be a positive, finite number; got inf"),
        (dict(sigma=np.nan), ValueError, r"sigma must be a positive, finite number; got nan"),
        (dict(sigma=20.0), ValueError, r"sigma = 20 exceeds the width"),
        (dict(sigma="abc"), TypeError, r"sigma must be a number; got 'abc'"),
        (dict(gamma=None), TypeError, r"gamma must be a number in \[0, 1\); got None"),
        (dict(gamma="0.9"), TypeError, r"gamma must be a number in \[0, 1\); got '0\.9'"),
        (dict(gamma=np.nan), ValueError, r"gamma must lie in \[0, 1\); got nan"),
        (dict(action_space=(0.0, 1.0)), TypeError, r"action_space must be an ActionSpace"),
        (dict(features=np.array([[1.0], [np.nan]])), ValueError, r"features\[1, 0\] = nan"),
        (dict(features=np.array([["x"], ["y"]])), TypeError, r"features must be an array of num"),
        (dict(info="meta"), TypeError, r"info must be a dict; got str"),
    ],
)
def test_continuous_problem_rejects_bad_parameters(kw, error, message):
    if "info" in kw:
        with pytest.raises(error, match=message):
            _continuous().replace(info=kw["info"])
        return
    with pytest.raises(error, match=message):
        _continuous(**kw)


def test_problem_rejects_string_and_object_transitions():
    with pytest.raises(TypeError, match=r"transition must be an array of numbers; got dtype <U3"):
        Problem.from_tabular(np.full((2, 2, 2), "0.5"))
    with pytest.raises(ValueError, match=r"transition contains NaN"):  # None becomes NaN
        Problem.from_tabular([[[0.5, None], [0.5, 0.5]], [[0.5, 0.5], [0.5, 0.5]]])
    with pytest.raises(TypeError, match=r"transition must be an array of numbers; got dtype <U"):
        Problem.from_tabular([[[0.5, "x"], [0.5, 0.5]], [[0.5, 0.5], [0.5, 0.5]]])
    # float32 input stays float32 (under x64 too)
    with jax.enable_x64(True):
        p = Problem.from_tabular(np.full((2, 2, 2), 0.5, np.float32))
        assert p.transition.dtype == jnp.float32


def test_valid_wide_sigma_on_the_circle_gives_finite_likelihood():
    p = _continuous(sigma=2 * math.pi)
    d = Demonstrations(np.array([0, 1]), np.array([0.3, 6.0]))
    ll = log_likelihood(p, d, jnp.zeros((2, 2)))
    assert np.isfinite(float(ll))


# ----------------------------------------------------------------- item 5: Demonstrations
def test_demonstrations_reject_strings_and_dead_actions():
    with pytest.raises(TypeError, match=r"states must be an array of integers; got dtype <U1"):
        Demonstrations(np.array(["0", "1"]), np.array([0, 1]))
    with pytest.raises(TypeError, match=r"states must be an array of integers; got dtype bool"):
        Demonstrations(np.array([True, False]), np.array([0, 1]))
    with pytest.raises(TypeError, match=r"actions must be an array of numbers; got dtype <U3"):
        Demonstrations(np.array([0, 1]), np.array(["0.1", "0.2"]))
    with pytest.raises(ValueError, match=r"states must be integers in the int64 range"):
        Demonstrations(np.array([0.0, 1e20]), np.array([0, 1]))
    # an action no candidate can explain makes the likelihood −inf for every reward
    t = np.full((2, 2, 2), 0.5)
    space = ActionSpace(low=-1.0, high=1.0)
    p = Problem.continuous(t, action_space=space, means=[-1.0, -0.9], sigma=1e-30)
    d = Demonstrations(np.array([0, 1]), np.array([-1.0, 0.5]))
    with pytest.raises(ValueError, match=r"action 0\.5 at pair 1 has density 0"):
        d.log_emission(p)


def test_monte_carlo_model_rejects_bad_sigma_and_counts():
    def sim(s, a, rng):
        return s

    space = ActionSpace.angle()
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match=r"sigma must be a positive, finite number; got inf"):
        MonteCarloTransitionModel(sim, 3, space, np.inf, rng=rng)
    with pytest.raises(TypeError, match=r"sigma must be a number; got 'abc'"):
        MonteCarloTransitionModel(sim, 3, space, "abc", rng=rng)
    with pytest.raises(TypeError, match=r"num_states must be an integer >= 1; got 'abc'"):
        MonteCarloTransitionModel(sim, "abc", space, 0.1, rng=rng)
    with pytest.raises(TypeError, match=r"action_space must be an ActionSpace"):
        MonteCarloTransitionModel(sim, 3, (0, 1), 0.1, rng=rng)
