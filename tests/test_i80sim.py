"""The SUMO I-80 on-ramp simulation and its NGSIM-format output (birl.domains.i80sim)."""

import gzip
import importlib.util
import re
import sys

import numpy as np
import pandas as pd
import pytest

from birl.domains import i80sim
from birl.domains.i80sim import (
    AUX_LANE_FT,
    SECTION_FT,
    DriverType,
    I80SimConfig,
    count_merges,
    fcd_to_ngsim,
    simulate_i80,
)
from birl.domains.ngsim import COLUMNS, read_ngsim

HAVE_SUMO = importlib.util.find_spec("sumo") is not None
needs_sumo = pytest.mark.skipif(
    not HAVE_SUMO, reason='Eclipse SUMO is not installed (pip install "birl[sumo]")'
)
FT = 1 / 0.3048


def merge_events(df: pd.DataFrame, *, window_s: float = 3.0) -> pd.DataFrame:
    """Lane 7 → lane 6 changes and the behaviour of the lane-6 follower before them.

    For each vehicle B whose lane goes from 7 to 6 between consecutive frames, at B's first
    lane-6 frame ``f``: ``follower`` = B's ``following`` (A), ``y_merge`` (ft), and over the
    frames ``[f − window_s/0.1, f]`` in which A is recorded: ``mean_acc_follower`` (ft/s², from
    ``v_acc``), ``dv_follower`` = V_A(end) − V_A(start) (ft/s) and ``gain_on_b`` = the change
    of ``Y_A − Y_B`` (ft; > 0 when A closes on B).

    Returns
    -------
    DataFrame, one row per merge
        ``vehicle_id``, ``frame_id``, ``y_merge``, ``follower``, ``mean_acc_follower``,
        ``dv_follower``, ``gain_on_b``.
    """
    df = df.sort_values(["vehicle_id", "frame_id"], kind="stable")
    same = df["vehicle_id"].eq(df["vehicle_id"].shift())
    m = df.loc[same & df["lane_id"].eq(6) & df["lane_id"].shift().eq(7)]
    by = df.set_index(["vehicle_id", "frame_id"])[["local_y", "v_vel", "v_acc"]]
    w = int(round(window_s / 0.1))
    rows = []
    for r in m.itertuples(index=False):
        out = dict(vehicle_id=r.vehicle_id, frame_id=r.frame_id, y_merge=r.local_y,
                   follower=r.following, mean_acc_follower=np.nan, dv_follower=np.nan,
                   gain_on_b=np.nan)  # fmt: skip
        if r.following > 0:
            frames = np.arange(r.frame_id - w, r.frame_id + 1)
            a = by.reindex(pd.MultiIndex.from_product([[r.following], frames])).dropna()
            b = by.reindex(pd.MultiIndex.from_product([[r.vehicle_id], frames])).dropna()
            a_f, b_f = a.index.get_level_values(1), b.index.get_level_values(1)
            common = np.intersect1d(a_f, b_f)
            if len(common) >= 2:
                ya = a.loc[(r.following, common), "local_y"].to_numpy()
                yb = b.loc[(r.vehicle_id, common), "local_y"].to_numpy()
                va = a.loc[(r.following, common), "v_vel"].to_numpy()
                out.update(mean_acc_follower=float(a.loc[(r.following, common), "v_acc"].mean()),
                           dv_follower=float(va[-1] - va[0]),
                           gain_on_b=float((ya[-1] - yb[-1]) - (ya[0] - yb[0])))  # fmt: skip
        rows.append(out)
    cols = ["vehicle_id", "frame_id", "y_merge", "follower", "mean_acc_follower", "dv_follower",
            "gain_on_b"]  # fmt: skip
    return pd.DataFrame(rows, columns=cols)


# ------------------------------------------------------------------ no SUMO needed


def test_missing_sumo_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "sumo", None)  # makes `import sumo` fail
    with pytest.raises(ImportError, match=re.escape('pip install "birl[sumo]"')):
        i80sim._import_sumo()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(minutes=0), "minutes must be a positive number; got 0"),
        (dict(seed=-1), "seed must be an integer >= 0; got -1"),
        (dict(seed=1.5), "seed must be an integer >= 0; got 1.5"),
        (dict(warmup_s=-1), r"warmup_s must be >= 0 \(s\); got -1"),
        (dict(lanes=(6, 8)), r"lanes must be non-empty ids in 1..7"),
        (dict(lanes="x"), r"lanes must be None or a sequence of lane ids; got 'x'"),
        (dict(out="a.txt"), r"out 'a.txt' must end in '.gz' exactly when gzip=True; got gzip=True"),
        (dict(gzip=False), r"must end in '.gz' exactly when gzip=True; got gzip=False"),
    ],
)
def test_simulate_rejects_bad_arguments(kwargs, match, tmp_path):
    args = dict(minutes=1.0, seed=0, out=tmp_path / "x.txt.gz") | kwargs
    with pytest.raises((ValueError, TypeError), match=match):
        simulate_i80(**args)


def test_config_and_driver_validation():
    with pytest.raises(ValueError, match="ramp_vph must be a positive number; got 0"):
        I80SimConfig(ramp_vph=0)
    with pytest.raises(ValueError, match=r"go_s must be a range 0 < low <= high; got \(5, 1\)"):
        I80SimConfig(go_s=(5, 1))
    with pytest.raises(ValueError, match="vclass must be one of"):
        DriverType(name="bus", probability=0.1, vclass="bus")
    dup = (DriverType(name="car", probability=1.0),)
    with pytest.raises(ValueError, match="driver type names must be unique"):
        I80SimConfig(mainline_drivers=dup, ramp_drivers=dup)
    xml = DriverType(name="t", probability=0.5, vclass="truck").to_xml()
    assert xml.startswith('<vType id="t" probability="0.5" vClass="truck"') and "maxSpeed" in xml


def _fcd(tmp_path, rows):
    path = tmp_path / "fcd.csv"
    head = "timestep_time;vehicle_id;vehicle_type;vehicle_speed;vehicle_pos;vehicle_lane;"
    head += "vehicle_acceleration"
    lines = [head, "0.00;;;;;;"] + [";".join(map(str, r)) for r in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_fcd_to_ngsim_units_lanes_and_neighbours(tmp_path):
    # t, id, type, v (m/s), pos (m), lane, a (m/s²); warm-up ends at t = 10 s
    rows = [
        (10.0, "r.0", "ramp_car", 5.0, 100.0, "sec_a_0", 0.5),  # aux lane -> NGSIM 7
        (10.0, "m.1", "car", 10.0, 50.0, "sec_a_1", -1.0),  # lane 6, behind m.2
        (10.0, "m.2", "car", 0.0, 20.0, "sec_b_0", 0.0),  # lane 6, 213.36 + 20 m
        (10.1, "r.0", "ramp_car", 5.1, 100.5, "sec_a_1", 0.5),  # merged: lane 6
        (10.1, "m.1", "car", 9.9, 51.0, "sec_a_1", -1.0),
        (10.1, "m.2", "car", 0.0, 20.0, "sec_b_0", 0.0),
    ]
    df = fcd_to_ngsim(_fcd(tmp_path, rows), I80SimConfig().drivers, warmup_s=10.0)
    assert list(df.columns) == list(COLUMNS) and len(df) == 6
    # ids by first appearance, ties by SUMO id: m.1, m.2, r.0 -> 1, 2, 3
    r = df.set_index(["vehicle_id", "frame_id"])
    assert r.loc[(3, 1), "lane_id"] == 7 and r.loc[(3, 2), "lane_id"] == 6
    assert r.loc[(2, 1), "local_y"] == pytest.approx((213.36 + 20.0) * FT)
    assert r.loc[(1, 1), "local_x"] == pytest.approx(66.0)  # centre of lane 6 (12 ft lanes)
    assert r.loc[(3, 1), "local_x"] == pytest.approx(78.0)
    assert r.loc[(1, 1), "v_vel"] == pytest.approx(10.0 * FT)
    assert r.loc[(1, 1), "v_acc"] == pytest.approx(-1.0 * FT)
    assert r.loc[(1, 1), "v_length"] == pytest.approx(4.6 * FT)
    assert (df["v_class"] == 2).all() and (df["total_frames"] == 2).all()
    assert r.loc[(1, 2), "global_time"] - r.loc[(1, 1), "global_time"] == 100
    # frame 1, lane 6: m.1 (y = 50 m) follows m.2 (233.36 m); r.0 alone in lane 7
    gap = (233.36 - 50.0) * FT
    assert (r.loc[(1, 1), "preceding"], r.loc[(1, 1), "following"]) == (2, 0)
    assert r.loc[(1, 1), "space_headway"] == pytest.approx(gap)
    assert r.loc[(1, 1), "time_headway"] == pytest.approx(gap / (10.0 * FT))
    assert (r.loc[(2, 1), "preceding"], r.loc[(2, 1), "following"]) == (0, 1)
    assert r.loc[(2, 1), "time_headway"] == 0.0 and r.loc[(3, 1), "preceding"] == 0
    # frame 2: lane 6 holds m.1 (51 m) < r.0 (100.5 m) < m.2 (233.36 m)
    assert (r.loc[(3, 2), "preceding"], r.loc[(3, 2), "following"]) == (2, 1)
    assert r.loc[(1, 2), "preceding"] == 3
    # TraCI-modified vTypes ("car@m.1") map to their base type
    rows2 = [(10.0, "m.1", "car@m.1", 1.0, 5.0, "sec_a_1", 0.0)]
    df2 = fcd_to_ngsim(_fcd(tmp_path, rows2), I80SimConfig().drivers, warmup_s=10.0)
    assert df2["v_length"].iloc[0] == pytest.approx(4.6 * FT)
    with pytest.raises(ValueError, match=r"FCD names vTypes \['bus'\] not among"):
        fcd_to_ngsim(_fcd(tmp_path, [(10.0, "x", "bus", 1.0, 5.0, "sec_a_1", 0.0)]), {})


def test_merge_events_hand_made():
    # B (id 2) goes 7 -> 6 at frame 31; A (id 1) accelerates at 2 ft/s^2 behind it
    f = np.arange(1, 41)
    a = pd.DataFrame(dict(vehicle_id=1, frame_id=f, lane_id=6, local_y=10 + 3.0 * f,
                          v_vel=30 + 0.2 * f, v_acc=2.0, following=0))  # fmt: skip
    b = pd.DataFrame(dict(vehicle_id=2, frame_id=f, lane_id=np.where(f < 31, 7, 6),
                          local_y=60 + 2.0 * f, v_vel=20.0, v_acc=0.0,
                          following=np.where(f < 31, 0, 1)))  # fmt: skip
    m = merge_events(pd.concat([a, b]))
    assert len(m) == 1 and count_merges(pd.concat([a, b])) == 1
    e = m.iloc[0]
    assert (e.vehicle_id, e.frame_id, e.follower) == (2, 31, 1)
    assert e.mean_acc_follower == pytest.approx(2.0)
    assert e.dv_follower == pytest.approx(0.2 * 30)
    assert e.gain_on_b == pytest.approx((3.0 - 2.0) * 30)


# ------------------------------------------------------------------ SUMO runs


def _load_raw(path):
    with gzip.open(path, "rt") if str(path).endswith(".gz") else open(path) as fh:
        arr = np.loadtxt(fh)
    assert arr.ndim == 2 and arr.shape[1] == 18
    return pd.DataFrame(arr, columns=list(COLUMNS))


def _check_ngsim_rows(df, lanes=None):
    """The invariants of a simulated NGSIM file (ft, ft/s, 10 Hz)."""
    assert len(df) > 0
    assert df["lane_id"].between(1, 7).all()
    assert df["local_y"].between(0, SECTION_FT + 1e-6).all()
    assert (df.loc[df["lane_id"] == 7, "local_y"] <= AUX_LANE_FT + 1e-6).all()
    assert (df["v_vel"] >= 0).all()
    df = df.sort_values(["vehicle_id", "frame_id"])
    steps = df.groupby("vehicle_id")["frame_id"].diff().dropna()
    assert (steps == 1).all()  # consecutive frames per vehicle
    counts = df.groupby("vehicle_id")["frame_id"].transform("size")
    assert (df["total_frames"] == counts).all()
    assert (df["global_time"] - 100 * df["frame_id"]).nunique() == 1
    # preceding / following: same frame and lane, ahead / behind, mutual, spacing = Δy
    key = df.set_index(["vehicle_id", "frame_id"])
    sel = df if lanes is None else df.loc[df["lane_id"].isin(lanes)]
    p = sel.loc[sel["preceding"] > 0]
    lead = key.loc[list(zip(p["preceding"].astype(int), p["frame_id"].astype(int)))]
    assert (lead["lane_id"].to_numpy() == p["lane_id"].to_numpy()).all()
    assert (lead["following"].to_numpy() == p["vehicle_id"].to_numpy()).all()
    dy = lead["local_y"].to_numpy() - p["local_y"].to_numpy()
    assert (dy > 0).all()
    np.testing.assert_allclose(p["space_headway"], dy, atol=0.02)
    assert (sel.loc[sel["preceding"] == 0, "space_headway"] == 0).all()


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    if not HAVE_SUMO:
        pytest.skip('Eclipse SUMO is not installed (pip install "birl[sumo]")')
    d = tmp_path_factory.mktemp("i80")
    return simulate_i80(0.5, seed=3, out=d / "a.txt", gzip=False, warmup_s=40.0)


@needs_sumo
@pytest.mark.sumo
def test_short_simulation_writes_valid_ngsim(short_run):
    res = short_run
    df = _load_raw(res.path)
    assert res.rows == len(df) and res.vehicles == df["vehicle_id"].nunique()
    assert df["frame_id"].min() >= 1 and df["frame_id"].max() == 300  # 0.5 min at 10 Hz
    _check_ngsim_rows(df)
    assert set(df["v_class"].unique()) <= {1, 2, 3}
    assert 7 in set(df["lane_id"]) and df["lane_id"].nunique() >= 6
    back = read_ngsim(res.path, smooth=False)  # the package's loader accepts it as it is
    assert len(back) == len(df) and back.attrs["format"] == "ngsim-raw-18"
    assert res.sumo_version.count(".") == 2 and res.wall_s > 0 and res.collisions >= 0


@needs_sumo
@pytest.mark.sumo
def test_same_seed_same_file(short_run, tmp_path):
    again = simulate_i80(0.5, seed=3, out=tmp_path / "b.txt", gzip=False, warmup_s=40.0)
    assert again.path.read_bytes() == short_run.path.read_bytes()


@needs_sumo
@pytest.mark.sumo
def test_lane_selection_and_gzip_and_cli(tmp_path, capsys):
    out = tmp_path / "c.txt.gz"
    assert i80sim.main_simulate(["--minutes", "0.3", "--seed", "5", "--out", str(out),
                                 "--lanes", "6,7", "--warmup-s", "40"]) == 0  # fmt: skip
    assert "merges 7->6" in capsys.readouterr().out
    df = _load_raw(out)
    lanes_of = df.groupby("vehicle_id")["lane_id"].agg(set)
    assert all(s & {6, 7} for s in lanes_of)  # only vehicles seen in lanes 6-7
    _check_ngsim_rows(df, lanes=(6, 7))


# ------------------------------------------------------------------ the shipped file


def test_shipped_file_facts():
    path = i80sim.shipped_file()
    readme = (path.parent / "README.md").read_text()
    facts = dict(re.findall(r"^\| (rows|vehicles|seed|frames|merges) \| (\d+) \|", readme, re.M))
    assert len(facts) == 5 and path.name in readme and path.stat().st_size < 3.0e6
    assert f"--seed {facts['seed']}" in readme and f"seed{facts['seed']}_" in path.name
    df = _load_raw(path)
    assert len(df) == int(facts["rows"]) and df["vehicle_id"].nunique() == int(facts["vehicles"])
    assert (df["frame_id"].min(), df["frame_id"].max()) == (1, int(facts["frames"]))
    assert df.loc[df["lane_id"] == 7, "vehicle_id"].nunique() >= 40
    _check_ngsim_rows(df, lanes=(6, 7))
    m = merge_events(df)
    assert len(m) == int(facts["merges"]) >= 40
    # risk-prone-looking merges: the lane-6 follower accelerates and gains on B beforehand
    risky = (m["mean_acc_follower"] > 1.0) & (m["dv_follower"] > 2.0) & (m["gain_on_b"] > 0)
    assert risky.sum() >= 12


def test_shipped_file_through_the_merge_extraction():
    extract = pytest.importorskip("birl.domains.highway_extract").extract_abc
    df = read_ngsim(i80sim.shipped_file())
    raw = extract(df, speed="v_vel", accel="v_acc")  # simulated data carry no position noise
    assert len(raw.scenarios) >= 40 and raw.scenarios["risk_prone"].sum() >= 12
