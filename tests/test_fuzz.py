"""Property-based fuzzing of the input boundary: ActionSpace, Problem, Demonstrations, read_ngsim.

Every generated input must either be rejected with a ``ValueError``/``TypeError`` carrying a
message, or be accepted and then give finite numbers (no silent NaN): finite candidate
densities and log likelihoods, NGSIM frames whose numeric columns are finite and inside
their physical ranges. Deterministic (``derandomize``) and small, so it runs in CI.
"""

from __future__ import annotations

import gzip
import math
import warnings

import jax.numpy as jnp
import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from birl.domains.ngsim import (  # noqa: E402
    COLUMNS,
    FREEWAY_LANES,
    NON_NEGATIVE,
    V_CLASSES,
    NGSIMFormatWarning,
    read_ngsim,
)
from birl.models import ActionSpace, Demonstrations, Problem, log_likelihood  # noqa: E402

FUZZ = settings(
    max_examples=40,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)

# a number, or something that is not one
weird = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.integers(-(10**20), 10**20),
    st.sampled_from([None, "abc", "0.5", "", True, b"1", [1.0], (0.0, 1.0), np.nan, -0.0]),
)
small = st.floats(-10.0, 10.0, allow_nan=False)


def rejected(err: BaseException) -> None:
    """An accepted failure: a ValueError/TypeError with a message."""
    assert isinstance(err, ValueError | TypeError), f"unexpected {type(err).__name__}: {err}"
    assert str(err).strip(), f"{type(err).__name__} without a message"


def call(fn, *args, **kwargs):
    """``fn(...)``, or ``None`` when it raised an accepted error."""
    try:
        return fn(*args, **kwargs)
    except (ValueError, TypeError) as err:
        rejected(err)
        return None


# ----------------------------------------------------------------------------- ActionSpace
@FUZZ
@given(
    low=st.one_of(small, weird),
    high=st.one_of(small, weird),
    circular=st.one_of(st.booleans(), st.sampled_from([0, 1, "yes", None])),
    # no huge counts: a valid grid(10**9) would allocate gigabytes
    num=st.one_of(st.integers(-2, 12), st.sampled_from([2.0, 2.5, -1.0, None, "3", True, np.nan])),
    sigma=st.one_of(st.floats(1e-3, 10.0), weird),
    a=st.floats(-1e6, 1e6, allow_nan=False),
)
def test_action_space_fuzz(low, high, circular, num, sigma, a):
    space = call(ActionSpace, low=low, high=high, circular=circular)
    if space is None:
        return
    assert math.isfinite(space.width) and space.width > 0
    grid = call(space.grid, num)
    if grid is not None:
        assert grid.shape == (int(num),) and np.all(np.isfinite(grid))
        assert np.all((grid >= space.low) & (grid <= space.high))
    x = np.array([min(max(a, space.low), space.high)])
    dens = call(space.log_density, x, np.array([space.low]), sigma)
    if dens is not None:
        assert not np.any(np.isnan(dens)), (space, sigma, x, dens)


# ----------------------------------------------------------------------------- Problem
def _transition(seed: int, s: int, k: int) -> np.ndarray:
    return np.random.default_rng(seed).dirichlet(np.ones(s), size=(s, k))


bad_means = st.sampled_from([np.nan, np.inf, -np.inf, -0.5, 7.0, 1e300, "a", None])


@FUZZ
@given(
    data=st.data(),
    seed=st.integers(0, 2**16),
    s=st.integers(1, 4),
    k=st.integers(1, 4),
    circular=st.booleans(),
    # one parameter at a time is spoiled, so every check is reached
    spoil=st.sampled_from(["nothing", "means", "means", "length", "sigma", "sigma", "gamma"]),
)
def test_problem_fuzz(data, seed, s, k, circular, spoil):
    means = data.draw(st.lists(st.floats(0.0, 6.28), min_size=k, max_size=k), label="means")
    sigma = data.draw(st.floats(1e-3, 6.28), label="sigma")
    gamma = data.draw(st.floats(0.0, 0.99), label="gamma")
    if spoil == "means":
        means[data.draw(st.integers(0, k - 1))] = data.draw(bad_means, label="bad mean")
    elif spoil == "length":
        means = data.draw(st.one_of(st.lists(st.floats(0.0, 6.28), max_size=5), weird))
    elif spoil == "sigma":
        sigma = data.draw(st.one_of(weird, st.floats(6.3, 1e6)), label="bad sigma")
    elif spoil == "gamma":
        gamma = data.draw(weird, label="bad gamma")
    space = ActionSpace.angle() if circular else ActionSpace(low=0.0, high=6.28)
    t = _transition(seed, s, k)
    p = call(Problem.continuous, t, action_space=space, means=means, sigma=sigma, gamma=gamma)
    if p is None:
        return
    assert np.all(np.isfinite(np.asarray(p.means))) and math.isfinite(p.sigma)
    assert 0.0 <= p.gamma < 1.0
    # valid demonstrations score finitely, whatever the accepted parameters
    rng = np.random.default_rng(seed)
    states = rng.integers(0, p.num_states, 6)
    actions = np.asarray(means, dtype=float)[rng.integers(0, p.num_actions, 6)]
    d = Demonstrations(states, actions)
    d.validate(p)
    # a sigma far below the float32 rounding of the means is refused here, by name
    ll = call(log_likelihood, p, d, jnp.zeros((p.num_states, p.num_actions)))
    assert ll is None or math.isfinite(float(ll)), (p, ll)
    if circular and p.sigma >= 0.05:  # the candidate density is normalised over a turn
        a = np.linspace(0.0, space.width, 4001)
        dens = np.exp(space.log_density(a, np.asarray(p.means)[:1], p.sigma))
        assert np.trapezoid(dens, a) == pytest.approx(1.0, abs=1e-3)


@FUZZ
@given(
    seed=st.integers(0, 2**16),
    s=st.integers(1, 3),
    k=st.integers(1, 3),
    corrupt=st.sampled_from(["nan", "inf", "negative", "sum", "string", "object", "shape"]),
    gamma=st.one_of(st.floats(0.0, 0.99), weird),
)
def test_tabular_problem_fuzz(seed, s, k, corrupt, gamma):
    t = _transition(seed, s, k)
    if corrupt in ("nan", "inf", "negative", "sum"):
        t[0, 0, 0] = {"nan": np.nan, "inf": np.inf, "negative": -0.1, "sum": 2.0}[corrupt]
    elif corrupt == "string":
        t = t.astype(str)
    elif corrupt == "object":
        t = t.astype(object)
        t[0, 0, 0] = "x"
    else:
        t = t[..., :-1] if s > 1 else t[0]
    with pytest.raises((ValueError, TypeError), match=r"transition|T\[") as err:
        Problem.from_tabular(t, gamma=gamma)
    rejected(err.value)


# ----------------------------------------------------------------------------- Demonstrations
arrays = st.one_of(
    st.lists(st.integers(-3, 6), min_size=0, max_size=6).map(np.array),
    st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=1, max_size=6).map(np.array),
    st.lists(st.booleans(), min_size=1, max_size=4).map(np.array),
    st.lists(st.text(max_size=3), min_size=1, max_size=4).map(np.array),
    st.lists(st.sampled_from([1, None, "x", 2.5]), min_size=1, max_size=4).map(
        lambda v: np.array(v, dtype=object)
    ),
    st.integers(0, 3).map(lambda n: np.zeros((n, 2), dtype=int)),
    weird,
)


@FUZZ
@given(states=arrays, actions=arrays, continuous=st.booleans())
def test_demonstrations_fuzz(states, actions, continuous):
    d = call(Demonstrations, states, actions)
    if d is None:
        return
    t = _transition(0, 3, 2)
    if continuous:
        p = Problem.continuous(t, action_space=ActionSpace.angle(), means=[0.0, 3.0], sigma=0.5)
    else:
        p = Problem.from_tabular(t)
    if _raises(d.validate, p):
        return
    emission = call(d.log_emission, p)
    if emission is None:
        return
    ll = float(log_likelihood(p, d, jnp.zeros((3, 2))))
    assert math.isfinite(ll), (states, actions, ll)


def _raises(fn, *args) -> bool:
    """Whether ``fn(*args)`` raised an accepted error (any other propagates)."""
    try:
        fn(*args)
    except (ValueError, TypeError) as err:
        rejected(err)
        return True
    return False


# ----------------------------------------------------------------------------- read_ngsim
_BASE = dict(
    vehicle_id=1, frame_id=0, total_frames=30, global_time=1113433136100, local_x=6.0,
    local_y=10.0, global_x=6042814.264, global_y=2133542.012, v_length=14.5, v_width=6.2,
    v_class=2, v_vel=30.0, v_acc=0.25, lane_id=3, preceding=0, following=0,
    space_headway=12.5, time_headway=1.25,
)  # fmt: skip
field_values = st.one_of(
    st.integers(-10, 12).map(str),
    st.floats(-1e3, 1e3, allow_nan=False).map(lambda x: f"{x:.3f}"),
    st.sampled_from(["nan", "inf", "-inf", "abc", "", "1e400", "-0", "1,2", '"', "9" * 25]),
)


@FUZZ
@given(
    rows=st.integers(1, 12),
    edits=st.lists(
        st.tuples(st.integers(0, 11), st.sampled_from(COLUMNS), field_values), max_size=6
    ),
    extra=st.sampled_from([None, "blank", "short", "long", "header", "truncate_gz", "gz"]),
    strict=st.booleans(),
)
def test_read_ngsim_fuzz(tmp_path_factory, rows, edits, extra, strict):
    table = [
        dict(_BASE, frame_id=i, global_time=_BASE["global_time"] + 100 * i) for i in range(rows)
    ]
    text = [[str(r[c]) for c in COLUMNS] for r in table]
    for i, col, value in edits:
        if i < rows:
            text[i][COLUMNS.index(col)] = value
    lines = [" ".join(f) for f in text]
    if extra == "blank":
        lines.insert(len(lines) // 2, "   ")
    elif extra == "short":
        lines[-1] = " ".join(lines[-1].split()[:-1])
    elif extra == "long":
        lines[0] += " 7"
    elif extra == "header":
        lines.insert(0, " ".join(c.title() for c in COLUMNS))
    data = ("\n".join(lines) + "\n").encode()
    path = tmp_path_factory.mktemp("ngsim") / "f.txt"
    if extra in ("gz", "truncate_gz"):
        data = gzip.compress(data)
        data = data[: len(data) // 2] if extra == "truncate_gz" else data
        path = path.with_suffix(".gz")
    path.write_bytes(data)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NGSIMFormatWarning)  # lenient reads warn
        df = call(read_ngsim, path, strict=strict, smooth=False)
    if df is None:
        return
    assert extra != "truncate_gz"
    num = df[[c for c in COLUMNS]].to_numpy(dtype=float)
    assert np.all(np.isfinite(num)), df
    for c in NON_NEGATIVE:
        assert (df[c] >= 0).all(), (c, df[c])
    assert df["v_class"].isin(V_CLASSES).all()
    assert df["lane_id"].between(*FREEWAY_LANES).all()
