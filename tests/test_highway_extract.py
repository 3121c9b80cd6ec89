"""A–B–C extraction on hand-built merges with known answers."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from birl.domains.highway_extract import (
    ROLE_ATTRIBUTES,
    RiskRule,
    extract_abc,
    find_mergers,
    risk_verdict,
)
from birl.domains.ngsim import read_ngsim, smooth_kinematics, write_ngsim

FRAMES = np.arange(61)  # 6 s at 10 Hz; B enters lane 6 at frame 30 (t = 3 s)


def vehicle(vid, lane, y0, v0=30.0, a=0.0, frames=FRAMES):
    """Constant acceleration ``a`` (ft/s²) from ``y0`` (ft) at ``v0`` (ft/s)."""
    t = (frames - frames[0]) * 0.1
    return pd.DataFrame(
        dict(vehicle_id=vid, frame_id=frames, total_frames=len(frames),
             global_time=1113436766900 + 100 * frames, local_x=60.0, local_y=y0 + v0 * t +
             0.5 * a * t**2, global_x=0.0, global_y=0.0, v_length=15.0, v_width=6.0, v_class=2,
             v_vel=v0 + a * t, v_acc=a, lane_id=lane, preceding=0, following=0,
             space_headway=0.0, time_headway=0.0)
    )  # fmt: skip


def scene(a_A: float) -> pd.DataFrame:
    """B (3) merges from lane 7 at frame 30 between A (2, acceleration ``a_A``) and C (4)."""
    return pd.concat(
        [
            vehicle(1, 6, 0.0),  # further behind in lane 6
            vehicle(2, 6, 110.0, a=a_A),  # A
            vehicle(3, np.where(FRAMES < 30, 7, 6), 150.0),  # B
            vehicle(4, 6, 200.0),  # C
            vehicle(5, 6, 400.0),  # further ahead
            vehicle(6, 5, 160.0),  # lane 5, beside B: not a neighbour
            vehicle(7, 7, 20.0, v0=20.0),  # on the ramp, never merges
        ],
        ignore_index=True,
    )


def test_find_mergers():
    m = find_mergers(scene(0.0))
    assert m.to_dict("records") == [
        dict(vehicle_id=3, ramp_frame=0, ref_frame=30, y_ref=pytest.approx(240.0))
    ]
    assert find_mergers(scene(0.0), merge_lane=5, ramp_lane=6).empty


def test_risk_prone_merge():
    """A accelerates at 4 ft/s² while B approaches: risk-prone."""
    res = extract_abc(smooth_kinematics(scene(4.0)))
    (sc,) = res.scenarios.to_dict("records")
    assert (sc["b_id"], sc["a_id"], sc["c_id"]) == (3, 2, 4)
    assert (sc["ref_frame"], sc["first_frame"], sc["last_frame"], sc["n_frames"]) == (30, 0, 60, 61)
    # y_A(3 s) = 110 + 90 + 18 = 218, y_B = 240, y_C = 290; V_A = 42, V_B = V_C = 30
    assert sc["D_AB_ref"] == pytest.approx(-22.0) and sc["D_AC_ref"] == pytest.approx(-72.0)
    assert sc["V_AB_ref"] == pytest.approx(12.0, abs=1e-6)
    assert sc["V_AC_ref"] == pytest.approx(12.0, abs=1e-6)
    assert sc["risk_prone"]
    assert sc["d_DAB"] == pytest.approx(18.0) and sc["window_covered_s"] == pytest.approx(3.0)
    assert sc["dv_A"] > 10 and sc["mean_acc_A"] > 3
    traj = res.trajectories
    assert len(traj) == 61 and (traj["scenario_id"] == 0).all()
    role_cols = [f"{r}_{c}" for r in "ABC" for c in ROLE_ATTRIBUTES]
    assert len(role_cols) == 39 and set(role_cols) <= set(traj.columns)
    np.testing.assert_allclose(traj["t"], (FRAMES - 30) * 0.1)
    np.testing.assert_allclose(traj["D_AB"], traj["A_local_y"] - traj["B_local_y"])
    np.testing.assert_allclose(traj["D_AC"], traj["A_local_y"] - traj["C_local_y"])
    np.testing.assert_allclose(traj["V_AB"], traj["A_v_vel_smooth"] - traj["B_v_vel_smooth"])
    assert traj.loc[traj.frame_id < 30, "B_lane_id"].eq(7).all()
    assert traj.attrs["speed"] == "v_vel_smooth" and traj.attrs["units"]["D_AB"] == "ft"
    assert len(res.risk_prone.scenarios) == 1 and len(res.risk_prone.trajectories) == 61
    assert res.rejected.empty


def test_yielding_merge_is_not_risk_prone():
    """A brakes at 3 ft/s²: the gap to B opens, not risk-prone."""
    res = extract_abc(smooth_kinematics(scene(-3.0)))
    (sc,) = res.scenarios.to_dict("records")
    assert sc["a_id"] == 2 and not sc["risk_prone"]
    assert sc["D_AB_ref"] == pytest.approx(110 + 90 - 13.5 - 240)
    assert sc["d_DAB"] == pytest.approx(-13.5) and sc["dv_A"] < -8
    assert "opening" in sc["reason"]
    assert res.risk_prone.scenarios.empty and res.risk_prone.trajectories.empty


def test_raw_kinematics_without_smoothing():
    res = extract_abc(scene(4.0))  # no *_smooth columns: raw v_vel / v_acc
    (sc,) = res.scenarios.to_dict("records")
    assert sc["V_AB_ref"] == pytest.approx(12.0) and sc["mean_acc_A"] == pytest.approx(4.0)
    assert sc["dv_A"] == pytest.approx(12.0) and sc["risk_prone"]
    assert res.trajectories.attrs["speed"] == "v_vel"


def test_merger_without_leader_is_rejected():
    df = scene(4.0)
    df = df.loc[~df.vehicle_id.isin([4, 5])]
    res = extract_abc(df)
    assert res.scenarios.empty and res.trajectories.empty
    assert res.rejected.to_dict("records") == [
        dict(b_id=3, ref_frame=30, reason="no merge-lane vehicle ahead of B (C)")
    ]


def test_common_frames_only():
    df = scene(4.0)
    late = (df.vehicle_id == 4) & (df.frame_id < 12)  # C enters the camera view at frame 12
    res = extract_abc(df.loc[~late])
    (sc,) = res.scenarios.to_dict("records")
    assert (sc["first_frame"], sc["n_frames"]) == (12, 49)
    assert res.trajectories["frame_id"].tolist() == list(range(12, 61))
    assert sc["window_covered_s"] == pytest.approx(1.8) and sc["risk_prone"]
    res = extract_abc(df.loc[~late], rule=RiskRule(min_coverage=0.8))
    assert not res.scenarios["risk_prone"].iloc[0]
    assert res.scenarios["reason"].iloc[0] == "window not covered (1.8 s)"


def test_sessions_keep_repeated_ids_apart():
    """Two recording periods with the same ids (CSV input): two separate scenarios."""
    a = smooth_kinematics(scene(4.0)).assign(location="i-80", session=0)
    b = smooth_kinematics(scene(-3.0)).assign(location="i-80", session=1)
    res = extract_abc(pd.concat([b, a], ignore_index=True))
    sc = res.scenarios
    assert sc[["scenario_id", "session", "b_id", "a_id"]].values.tolist() == [
        [0, 0, 3, 2],
        [1, 1, 3, 2],
    ]
    assert sc["risk_prone"].tolist() == [True, False]
    assert res.trajectories.groupby("scenario_id").size().tolist() == [61, 61]


def test_pipeline_from_ngsim_file_and_exports(tmp_path):
    """write_ngsim → read_ngsim (smoothed) → extract_abc → parquet/csv."""
    path = write_ngsim(scene(4.0).sort_values(["frame_id", "vehicle_id"]), tmp_path / "sim.txt")
    res = extract_abc(read_ngsim(path))
    assert res.scenarios[["b_id", "a_id", "c_id"]].values.tolist() == [[3, 2, 4]]
    assert res.scenarios["risk_prone"].tolist() == [True]
    written = res.to_parquet(tmp_path / "out")
    back = pd.read_parquet(written["trajectories"])
    pd.testing.assert_frame_equal(back, res.trajectories)
    assert pd.read_parquet(written["scenarios"])["risk_prone"].tolist() == [True]
    csvs = res.risk_prone.to_csv(tmp_path / "out", prefix="risk")
    assert csvs["scenarios"].name == "risk_scenarios.csv"
    assert pd.read_csv(csvs["trajectories"]).shape == res.trajectories.shape


def test_risk_rule_variants_and_errors():
    t = np.arange(31) * 0.1
    # speeds up by 1.5 ft/s only, but accelerates on average 0.5 ft/s² — below both defaults
    mild = dict(t=t, acc_a=np.full(31, 0.5), v_a=30 + 0.5 * t, d_ab=-40 + t)
    assert not risk_verdict(**mild, rule=RiskRule())["risk_prone"]
    assert risk_verdict(**mild, rule=RiskRule(a_min=0.4, dv_min=1.0))["risk_prone"]
    assert risk_verdict(**mild, rule=RiskRule(a_min=0.4, require="either"))["risk_prone"]
    opening = dict(mild, d_ab=-40 - t)
    rule = RiskRule(a_min=0.4, dv_min=1.0)
    assert not risk_verdict(**opening, rule=rule)["risk_prone"]
    assert risk_verdict(**opening, rule=RiskRule(a_min=0.4, dv_min=1.0, gap_closing=False))[
        "risk_prone"
    ]
    with pytest.raises(ValueError, match="require must be 'both' or 'either'; got 'all'"):
        RiskRule(require="all")
    with pytest.raises(ValueError, match="window_s must be a positive number; got 0"):
        RiskRule(window_s=0)
    with pytest.raises(ValueError, match=r"must be 1-D of one length; got \(31,\), \(30,\)"):
        risk_verdict(t, np.zeros(30), t, t, RiskRule())
    with pytest.raises(ValueError, match=r"trajectory frame lacks columns \['lane_id'\]"):
        extract_abc(scene(0.0).drop(columns="lane_id"))


def test_smoothing_rule_and_pooled_files(tmp_path, capsys):
    """A simulated file (global_x = offset + local_y) is read as it is, a measured one is
    smoothed; several files pool their scenarios with their source; mixing needs a choice."""
    from birl.cli import main
    from birl.domains.highway_extract import is_simulated, read_scenarios, smoothing_default

    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    sim = scene(4.0).assign(global_x=lambda d: 6_042_000.0 + d["local_y"])
    p_sim = write_ngsim(sim.sort_values(["frame_id", "vehicle_id"]), tmp_path / "a" / "sim.txt")
    p_sim2 = write_ngsim(sim.sort_values(["frame_id", "vehicle_id"]), tmp_path / "a" / "s2.txt")
    p_real = write_ngsim(
        scene(-2.0).sort_values(["frame_id", "vehicle_id"]), tmp_path / "b" / "r.txt"
    )
    raw_sim, raw_real = read_ngsim(p_sim, smooth=False), read_ngsim(p_real, smooth=False)
    assert is_simulated(raw_sim) and not is_simulated(raw_real)
    assert smoothing_default(raw_sim) is False and smoothing_default(raw_real) is True
    assert smoothing_default(raw_sim, True) is True
    one = read_scenarios(p_sim)
    assert one.scenarios.attrs["smoothed"] == {"sim.txt": False}
    assert "A_v_vel_smooth" not in one.trajectories
    assert "A_v_vel_smooth" in read_scenarios(p_real).trajectories
    pooled = read_scenarios(tmp_path / "a")  # a folder: its files in name order
    assert pooled.scenarios["scenario_id"].tolist() == [0, 1]
    assert pooled.scenarios["source"].tolist() == ["s2.txt", "sim.txt"]
    assert pooled.scenarios["source_scenario_id"].tolist() == [0, 0]
    assert sorted(pooled.trajectories["scenario_id"].unique()) == [0, 1]
    with pytest.raises(ValueError, match="cannot pool smoothed and unsmoothed"):
        read_scenarios([p_sim, p_real])
    both = read_scenarios([p_sim2, p_real], smooth=True)
    assert both.scenarios["source"].tolist() == ["s2.txt", "r.txt"]
    with pytest.raises(ValueError, match="holds no NGSIM file"):
        read_scenarios(tmp_path)
    for flag, word in ((), "(not smoothed)"), (("--smooth",), "(smoothed)"):
        main(["ngsim", "extract", str(p_sim), "--out", str(tmp_path / "x"), *flag])
        assert word in capsys.readouterr().out
