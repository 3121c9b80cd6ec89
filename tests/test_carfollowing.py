"""Shared baselines (kinematics, IDM, behaviour cloning) and real I-80 car following."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from birl.domains.carfollowing import (
    CF_BINNING,
    PAIRS_COLUMNS,
    CarFollowingConfig,
    build_carfollowing_model,
    check_pairs,
    fit_binning,
    load_segments,
    optimal_q_numpy,
    read_pairs_file,
    segment_demonstrations,
    split_pairs,
)
from birl.domains.idm import (
    A_MAX_M,
    BehaviourCloning,
    FollowEpisode,
    IDMParams,
    calibrate_idm,
    constant_speed_controller,
    evaluate_followers,
    idm_acceleration,
    idm_controller,
    idm_starts,
    kinematic_step,
    rollout,
)
from birl.models import policy_iteration

P = IDMParams(v0=30.0, T=1.5, s0=2.0, a=1.0, b=1.5)

# --------------------------------------------------------------------------- kinematics, IDM


def test_kinematic_step():
    y, v = kinematic_step([0.0, 0.0, 5.0], [10.0, 2.0, 0.0], [2.0, -4.0, -1.0], 1.0)
    np.testing.assert_allclose(y, [11.0, 0.5, 5.0])  # 10 + 1; stops after 0.5 s; stays put
    np.testing.assert_allclose(v, [12.0, 0.0, 0.0])


def test_idm_golden_values():
    """Hand computation: v = 10, Δv = 2, s = 20 m:
    s* = 2 + 10·1.5 + 10·2 / (2·√(1·1.5)) = 17 + 8.164966 = 25.164966;
    a = 1·(1 − (10/30)⁴ − (25.164966/20)²) = 1 − 0.012346 − 1.583189 = −0.595534."""
    assert float(idm_acceleration(P, 10.0, 2.0, 20.0)) == pytest.approx(-0.595534, abs=1e-6)
    # free road: a (1 − (v/v0)^4); at the desired speed 0
    assert float(idm_acceleration(P, 15.0, 0.0, np.inf)) == pytest.approx(1 - 0.5**4)
    assert float(idm_acceleration(P, 30.0, 0.0, np.nan)) == pytest.approx(0.0)
    # a leader pulling away fast: the dynamic term is clipped at 0, s* = s0
    s_star = 2.0
    assert float(idm_acceleration(P, 0.0, -5.0, 4.0)) == pytest.approx(1 - (s_star / 4.0) ** 2)
    # equilibrium gap at v = 15, Δv = 0: s_e = (s0 + vT) / sqrt(1 − (v/v0)^4)
    s_e = (2 + 22.5) / np.sqrt(1 - 0.5**4)
    assert float(idm_acceleration(P, 15.0, 0.0, s_e)) == pytest.approx(0.0, abs=1e-12)


def test_idm_params():
    d = IDMParams.default("ft")
    assert d.v0 == pytest.approx(30 / 0.3048) and d.T == 1.5 and d.delta == 4.0
    lo, hi = IDMParams.bounds("m")
    assert lo.tolist() == [1.0, 0.1, 0.0, 0.1, 0.1] and hi.tolist() == [70.0, 5.0, 10.0, 5.0, 8.0]
    assert IDMParams.from_array(P.as_array()) == P
    with pytest.raises(ValueError, match="IDM T must be a positive number; got 0.0"):
        IDMParams(v0=30.0, T=0.0, s0=2.0, a=1.0, b=1.5)
    with pytest.raises(ValueError, match="units must be 'm' or 'ft'"):
        IDMParams.default("km")


def test_rollout_holds_actions_and_clips():
    calls = []

    def ctl(k, y, v):
        calls.append(k)
        return np.full_like(v, 9.0 if k == 0 else -1.0)

    y, v, a = rollout(ctl, [0.0], [10.0], 25, dt=0.1, hold=10, a_bounds=(-A_MAX_M, A_MAX_M))
    assert calls == [0, 10, 20]
    assert a[0, :10].tolist() == [A_MAX_M] * 10 and a[0, 10:].tolist() == [-1.0] * 15
    v1 = 10 + A_MAX_M * 1.0
    assert v[0, 10] == pytest.approx(v1) and y[0, 10] == pytest.approx(10 + 0.5 * A_MAX_M)
    assert v[0, 24] == pytest.approx(v1 - 1.4)
    with pytest.raises(ValueError, match="hold must be an integer >= 1; got 0"):
        rollout(ctl, [0.0], [1.0], 5, hold=0)


def idm_episode(params, leader_speed, gap0, v0, dt=0.1, id="e"):
    """A follower driven by the IDM behind a leader of given speed profile (exact data)."""
    n = len(leader_speed)
    y_l = 100.0 + np.r_[0.0, np.cumsum(leader_speed[:-1] * dt)]
    ctl = idm_controller(params, y_l[None], leader_speed[None], np.full((1, n), 5.0))
    y, v, _ = rollout(ctl, [y_l[0] - 5.0 - gap0], [v0], n, dt=dt, a_bounds=(-A_MAX_M, A_MAX_M))
    t = np.arange(n) * dt
    return FollowEpisode(id, t, y[0], v[0], y_l, leader_speed, np.full(n, 5.0))


@pytest.mark.slow
def test_calibration_recovers_idm_parameters():
    true = IDMParams(v0=20.0, T=1.2, s0=3.0, a=1.5, b=2.0)
    t = np.arange(400) * 0.1
    eps = [
        idm_episode(true, 12 + 4 * np.sin(t / 4), 20.0, 10.0, id="a"),
        idm_episode(true, np.clip(15 - 0.5 * t, 2, None), 30.0, 14.0, id="b"),
        idm_episode(true, 8 + 3 * np.sin(t / 3 + 1), 15.0, 9.0, id="c"),
    ]
    fit = calibrate_idm(eps, units="m", max_nfev=100)
    assert fit.rmse_gap < 0.05 and fit.rmse_speed < 0.05
    assert fit.params.T == pytest.approx(1.2, rel=0.05)
    assert fit.params.s0 == pytest.approx(3.0, rel=0.1)


def test_calibration_fits_a_simple_episode():
    true = IDMParams(v0=20.0, T=1.2, s0=3.0, a=1.5, b=2.0)
    t = np.arange(150) * 0.1
    ep = idm_episode(true, 12 + 3 * np.sin(t / 2), 20.0, 10.0)
    start = calibrate_idm([ep], units="m", max_nfev=1)
    fit = calibrate_idm([ep], units="m", max_nfev=30)
    assert fit.cost < start.cost and fit.rmse_gap < start.rmse_gap
    assert fit.num_evaluations <= 30 + 1


def test_behaviour_cloning_tiny_example():
    bc = BehaviourCloning.fit([0, 0, 1, 3, 3, 3], [1.0, 3.0, -2.0, 5.0, 6.0, 7.0], num_states=5)
    fallback = (1 + 3 - 2 + 5 + 6 + 7) / 6
    assert bc.means.tolist() == [2.0, -2.0, fallback, 6.0, fallback]
    assert bc.counts.tolist() == [2, 1, 0, 3, 0]
    assert bc.action([3, 2, 0]).tolist() == [6.0, fallback, 2.0]
    with pytest.raises(ValueError, match=r"integers in \[0, 5\)"):
        BehaviourCloning.fit([0, 5], [1.0, 2.0], num_states=5)
    with pytest.raises(ValueError, match="non-empty and of one size"):
        BehaviourCloning.fit([0, 1], [1.0], num_states=5)


def test_constant_speed_and_idm_controllers():
    ctl = constant_speed_controller()
    assert ctl(0, np.zeros(3), np.ones(3)).tolist() == [0.0, 0.0, 0.0]
    ctl = idm_controller(P, [[150.0]], [[8.0]], [[5.0]])  # gap 150 − 5 − 125 = 20, Δv = 2
    assert ctl(0, np.array([125.0]), np.array([10.0]))[0] == pytest.approx(-0.595534, abs=1e-6)


def test_optimal_q_numpy_matches_policy_iteration(rng):
    t = rng.dirichlet(np.ones(6), size=(6, 3))
    r = rng.normal(size=6)
    q = optimal_q_numpy(t, 0.9, r)
    from birl.models import Problem

    pol, v, _ = policy_iteration(Problem.from_tabular(t.astype(np.float64), gamma=0.9), r)
    np.testing.assert_array_equal(q.argmax(1), np.asarray(pol))
    np.testing.assert_allclose(q.max(1), np.asarray(v), rtol=1e-4)


# --------------------------------------------------------------------------- real pairs


@pytest.fixture(scope="module")
def segments():
    return load_segments()


def test_segments_split_the_pairs_with_frame_holes(segments):
    assert segments.attrs["split_pairs"] == ["1175-1167", "398-390"]
    assert segments["pair_id"].nunique() == 100
    ids = set(segments["segment_id"])
    assert {"398-390#0", "398-390#1", "1175-1167#1"} <= ids
    assert segments.attrs["dropped"] == ["1175-1167#0"]  # 6.5 s before its hole, < 10 s
    assert len(ids) == 101
    step = segments.groupby("segment_id")["frame_id"].diff().dropna()
    assert (step == 1).all()
    np.testing.assert_allclose(
        segments["gap"],
        segments["preceding_local_y"] - segments["preceding_length"] - segments["local_y"],
    )


def test_split_pairs_is_seeded_and_disjoint(segments):
    tr, te = split_pairs(segments["pair_id"], train_fraction=0.7, seed=0)
    assert (len(tr), len(te)) == (70, 30) and not set(tr) & set(te)
    assert split_pairs(segments["pair_id"], train_fraction=0.7, seed=0) == (tr, te)
    assert split_pairs(segments["pair_id"], train_fraction=0.7, seed=1) != (tr, te)
    with pytest.raises(ValueError, match=r"train_fraction in \(0, 1\)"):
        split_pairs(["a", "b"], train_fraction=1.0, seed=0)


def test_cf_bins_and_demonstrations(segments):
    assert CF_BINNING.num_states == 120
    s = CF_BINNING.index(np.array([[6.9, -1.5, 6.0], [25.0, 2.0, 15.0], [12.0, 0.0, 8.0]]))
    assert s.tolist() == [0 * 20 + 1 * 4 + 1, 5 * 20 + 4 * 4 + 3, 2 * 20 + 2 * 4 + 1]
    one = segments.loc[segments["segment_id"] == "47-39"]
    cfg = CarFollowingConfig()
    demos = segment_demonstrations(one, cfg)
    steps = (len(one) - 1) // 10
    assert demos.shape == (steps,)
    np.testing.assert_allclose(demos.actions[2], one["v_acc"].to_numpy()[20:30].mean())
    assert demos.states[0] == CF_BINNING.index(one[["gap", "dv", "v_vel"]].to_numpy()[0])


def test_leader_at_constant_speed_gives_the_exact_next_bin():
    """Follower at constant speed behind a constant-speed leader: points at the decision
    steps, one per bin; the a = 0 candidate lands exactly in the observed next bin."""
    t = np.arange(0.0, 6.5, 2.0)
    v, v_l = 12.5, 8.5  # closing at 4 m/s: gaps 29.5, 21.5, 13.5, 5.5 m (bins 5, 4, 3, 0)
    gap = 29.5 - (v - v_l) * t
    frame = pd.DataFrame(
        dict(gap=gap, dv=np.full_like(t, v - v_l), v_vel=np.full_like(t, v), preceding_acc=0.0)
    )
    cfg = CarFollowingConfig(decision_s=2.0, num_candidates=3, sigma=1e-9, samples_per_candidate=10)
    problem, sim = build_carfollowing_model(frame, config=cfg, rng=np.random.default_rng(0))
    states = CF_BINNING.index(frame[["gap", "dv", "v_vel"]].to_numpy())
    assert len(set(states.tolist())) == len(states)
    tr = np.asarray(problem.transition)
    k0 = 1  # means −3.41, 0, 3.41
    for s, s_next in zip(states[:-1], states[1:]):
        assert tr[s, k0, s_next] == pytest.approx(1.0)
    x = frame[["gap", "dv", "v_vel"]].to_numpy()
    np.testing.assert_allclose(sim.step(x[:-1], x[:-1, 2], np.zeros((3, 1)), np.zeros(3)), x[1:])
    assert np.allclose(tr.sum(-1), 1.0, atol=1e-5)


def test_evaluate_followers_on_exact_idm_data():
    """IDM-generated followers: the true IDM reproduces them (zero error), constant speed not."""
    t = np.arange(200) * 0.1
    eps = [
        idm_episode(P, 10 + 2 * np.sin(t / 3), 20.0, 10.0, id="x"),
        idm_episode(P, np.full(150, 9.0), 25.0, 12.0, id="y"),
    ]
    controllers = {
        "IDM": lambda st: idm_controller(P, st["y_lead"], st["v_lead"], st["len_lead"]),
        "constant speed": lambda st: constant_speed_controller(),
    }
    m, sims = evaluate_followers(eps, controllers, hold={"IDM": 1, "constant speed": 10})
    m = m.set_index(["segment_id", "method"])
    assert m.loc[("x", "IDM"), "rmse_gap_m"] < 1e-9 and m.loc[("y", "IDM"), "rmse_speed_mps"] < 1e-9
    assert m.loc[("x", "constant speed"), "rmse_gap_m"] > 0.1
    assert m.loc[("y", "IDM"), "duration_s"] == pytest.approx(15.0)
    assert sims["IDM"][0].shape == (2, 200)
    # 12 m/s behind a 9 m/s leader 25 m ahead: constant speed runs into it after 25/3 s
    assert m["collision"].tolist() == [False, False, False, True]
    assert m.loc[("y", "constant speed"), "min_gap_m"] == pytest.approx(25.0 - 3.0 * 14.9)


def test_multi_start_calibration_keeps_the_best_start_inside_the_box():
    true = IDMParams(v0=20.0, T=1.2, s0=3.0, a=1.5, b=2.0)
    t = np.arange(150) * 0.1
    ep = idm_episode(true, 12 + 3 * np.sin(t / 2), 20.0, 10.0)
    lo, hi = IDMParams.physical_bounds("m")
    one = calibrate_idm([ep], units="m", max_nfev=8, bounds=(lo, hi))
    many = calibrate_idm([ep], units="m", max_nfev=8, bounds=(lo, hi), num_starts=3, seed=1)
    assert len(many.starts) == 3 and many.cost <= one.cost + 1e-12
    assert many.cost == pytest.approx(min(c for _, _, c in many.starts))
    x = many.params.as_array()
    assert np.all(x >= lo) and np.all(x <= hi)
    np.testing.assert_array_equal(many.starts[0][0], one.starts[0][0])  # x0 is the first start
    pts = idm_starts(IDMParams.default().as_array(), lo, hi, 5, seed=0)
    assert pts.shape == (5, 5) and np.all(pts > lo) and np.all(pts < hi)
    # Latin hypercube: the 4 drawn starts fall in 4 different quarters of each coordinate
    strata = np.floor((pts[1:] - lo) / (hi - lo) * 4)
    assert all(len(set(strata[:, j])) == 4 for j in range(5))
    with pytest.raises(ValueError, match="num_starts must be an integer >= 1; got 0"):
        idm_starts(pts[0], lo, hi, 0)


# --------------------------------------------------------------------------- the pairs' schema


def few_pairs(n: int = 6, seconds: float = 20.0) -> pd.DataFrame:
    """The first ``n`` shipped pairs (sorted ids), each cut to its first ``seconds``."""
    pairs = read_pairs_file()
    keep = sorted(pairs["pair_id"].unique())[:n]
    out = pairs.loc[pairs["pair_id"].isin(keep) & (pairs["time"] < seconds)]
    return out.reset_index(drop=True)


def _small_problem(n: int, seconds: float):
    """The binned car-following problem and demonstrations of :func:`few_pairs` ``(n,
    seconds)``, binned on those pairs (5 s segments at least)."""
    import dataclasses

    seg = load_segments(few_pairs(n, seconds=seconds), min_segment_s=5.0)
    config = dataclasses.replace(CarFollowingConfig(min_segment_s=5.0), binning=fit_binning(seg))
    problem, _ = build_carfollowing_model(seg, config=config, rng=np.random.default_rng(0))
    return problem, segment_demonstrations(seg, config)


def test_check_pairs_accepts_the_shipped_file():
    pairs = read_pairs_file()
    assert pairs["pair_id"].nunique() == 100
    assert pairs["frame_id"].dtype == np.int64
    assert read_pairs_file("shipped").shape == pairs.shape


@pytest.mark.parametrize("column", ["v_vel", "preceding_local_y", "time"])
def test_a_missing_column_is_named(tmp_path, column):
    path = tmp_path / "pairs.parquet"
    few_pairs(2).drop(columns=[column]).to_parquet(path)
    with pytest.raises(ValueError, match=rf"pairs.parquet: missing columns \['{column}'\]"):
        read_pairs_file(path)


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(v_vel=3.6), r"columns v_vel and local_y disagree: .* is 0.27.*v_vel looks like km/h"),
        (dict(preceding_vel=1 / 0.3048), r"columns preceding_vel and preceding_local_y .*ft/s"),
        (dict(v_acc=1 / 0.3048), r"column v_acc looks like ft/s\^2 .* expected m/s\^2"),
        (dict(preceding_length=1 / 0.3048), r"column preceding_length looks like ft .* median"),
        (dict(local_y=1 / 0.3048), r"columns v_vel and local_y disagree: .* is 3.28.*local_y"),
        (dict(v_vel=0.5), r"columns v_vel and local_y disagree"),
    ],
)
def test_mis_unitted_columns_are_refused(tmp_path, change, message):
    df = few_pairs(3)
    for c, f in change.items():
        df[c] = df[c] * f
    path = tmp_path / "bad.csv"
    df.to_csv(path, index=False)
    with pytest.raises(ValueError, match=rf"bad.csv: {message}"):
        read_pairs_file(path)


def test_other_bad_pairs_files(tmp_path):
    df = few_pairs(2)
    df.loc[3, "v_acc"] = np.nan
    with pytest.raises(
        ValueError, match=r"t.parquet: column v_acc row 3 is nan; expected a finite"
    ):
        check_pairs(df, "t.parquet")
    with pytest.raises(ValueError, match="no rows"):
        check_pairs(few_pairs(2).iloc[:0], "empty")
    (tmp_path / "pairs.txt").write_text("x")
    with pytest.raises(ValueError, match=r"unknown format '.txt'; expected .parquet or .csv"):
        read_pairs_file(tmp_path / "pairs.txt")
    with pytest.raises(FileNotFoundError, match="no such pairs file"):
        read_pairs_file(tmp_path / "none.parquet")
    assert set(PAIRS_COLUMNS) <= set(few_pairs(1).columns)
    # every length and speed in ft: consistent with each other, too large for m/s
    pairs = read_pairs_file()
    ft = pairs.assign(**{c: pairs[c] / 0.3048 for c in ("local_y", "preceding_local_y", "v_vel")})
    with pytest.raises(ValueError, match=r"ft: column v_vel looks like ft/s .* is 5\d\.\d; "):
        check_pairs(ft, "ft")


def test_bins_are_fitted_on_the_given_frames():
    seg = load_segments(few_pairs(4))
    b = fit_binning(seg)
    assert b.sizes == (6, 5, 4) and b.num_states == 120
    np.testing.assert_allclose(
        b.edges[0], np.round(np.quantile(seg["gap"], np.arange(1, 6) / 6), 3)
    )
    counts = np.bincount(np.digitize(seg["gap"], b.edges[0]), minlength=6)
    assert counts.min() > 0.8 * len(seg) / 6  # equal-count bins
    other = fit_binning(load_segments(few_pairs(8)))
    assert other.edges != b.edges


def test_summary_pairs_each_method_with_idm():
    from scipy.stats import wilcoxon

    from birl.experiments.carfollowing import IDM_METHOD, summarise_metrics

    idm = [1.0, 2.0, 3.0, 4.0, 5.0]
    birl = [0.5, 2.5, 2.0, 3.0, 4.0]
    rows = [
        dict(method=m, segment_id=f"s{i}", rmse_gap_m=g, rmse_speed_mps=0.1 * g, collision=c)
        for m, gs in (("BIRL (Boltzmann mean)", birl), (IDM_METHOD, idm))
        for i, (g, c) in enumerate(zip(gs, [False, True, False, False, False]))
    ]
    s = summarise_metrics(pd.DataFrame(rows)).set_index("method")
    assert s.loc["BIRL (Boltzmann mean)", "mean_rmse_gap_m"] == pytest.approx(np.mean(birl))
    assert s.loc[IDM_METHOD, "median_rmse_gap_m"] == 3.0
    assert s.loc["BIRL (Boltzmann mean)", "closer_than_idm"] == 4
    assert s.loc["BIRL (Boltzmann mean)", "collisions"] == 1
    p = wilcoxon(np.subtract(birl, idm)).pvalue
    assert s.loc["BIRL (Boltzmann mean)", "wilcoxon_p_gap_vs_idm"] == pytest.approx(p)
    assert np.isnan(s.loc[IDM_METHOD, "wilcoxon_p_gap_vs_idm"])


# --------------------------------------------------------------------------- fit, save, evaluate

TINY = dict(num_warmup=20, num_samples=40, max_samples=40, thinning=10)  # as the CLI call below


@pytest.fixture(scope="module")
def cli_fit(tmp_path_factory):
    """`birl carfollowing fit --train --test` on 3 + 3 short pairs with tiny chains."""
    from birl.cli import main

    d = tmp_path_factory.mktemp("cf")
    df = few_pairs(6)
    ids = sorted(df["pair_id"].unique())
    train, test = d / "train.parquet", d / "test.csv"
    df.loc[df["pair_id"].isin(ids[:3])].to_parquet(train)
    df.loc[df["pair_id"].isin(ids[3:])].to_csv(test, index=False)
    argv = ["carfollowing", "fit", "--train", str(train), "--test", str(test), "--out",
            str(d / "fit"), "--samples", "40", "--max-samples", "40", "--warmup", "20",
            "--idm-starts", "1", "--seed", "3", "--sampler", "policywalk", "--prior", "uniform",
            "--no-progress"]  # fmt: skip
    main(argv)  # the chains' NotConvergedWarning is printed as one "warning:" line
    return d, train, test


def test_cli_fit_writes_the_named_files(cli_fit):
    d, _, _ = cli_fit
    out = d / "fit"
    for name in ("metrics.csv", "summary.csv", "index.html", "fit.json", "fit.npz",
                 "carfollowing_spacing.png", "carfollowing_reward.png"):  # fmt: skip
        assert (out / name).is_file(), name
    m = pd.read_csv(out / "metrics.csv")
    assert list(m.columns[:5]) == ["method", "segment_id", "rmse_gap_m", "rmse_speed_mps",
                                   "collision"]  # fmt: skip
    assert m["segment_id"].nunique() == 3 and len(m) == 3 * 7  # 6 methods + the feature BIRL
    s = pd.read_csv(out / "summary.csv")
    assert {"mean_rmse_gap_m", "median_rmse_gap_m", "collisions", "wilcoxon_p_gap_vs_idm"} <= set(
        s.columns
    )
    assert "IDM (calibrated on train)" in set(s["method"]) and len(s) == 7
    page = (out / "index.html").read_text()
    assert "NOT converge" in page or "NOT CONVERGED" in page


def test_no_test_pair_enters_the_fit(cli_fit, tmp_path):
    """The test pairs perturbed (speeds, positions, accelerations): the saved fit is identical
    byte for byte; only the scores change."""
    from birl.experiments.carfollowing import run_carfollowing
    from birl.experiments.driving import DrivingBIRLConfig

    d, train, test = cli_fit
    bad = pd.read_csv(test)
    rng = np.random.default_rng(0)
    bad["v_vel"] = bad["v_vel"] * 1.05
    bad["local_y"] = bad["local_y"] + rng.normal(0, 0.5, len(bad))
    bad["preceding_acc"] = -bad["preceding_acc"]
    with pytest.warns(UserWarning, match="NOT CONVERGED"):
        res = run_carfollowing(tmp_path / "again", train=train, test=bad, seed=3, idm_starts=1,
                               birl=DrivingBIRLConfig(**TINY, progress=False))  # fmt: skip
    assert (tmp_path / "again" / "fit.json").read_text() == (d / "fit" / "fit.json").read_text()
    with np.load(d / "fit" / "fit.npz") as a, np.load(tmp_path / "again" / "fit.npz") as b:
        assert sorted(a.files) == sorted(b.files)
        for k in a.files:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    before = pd.read_csv(d / "fit" / "metrics.csv")
    assert not np.allclose(res.metrics["rmse_gap_m"], before["rmse_gap_m"])


def test_evaluate_reproduces_the_fits_test_metrics(cli_fit, capsys):
    from birl.cli import main

    d, _, test = cli_fit
    main(["carfollowing", "evaluate", str(d / "fit"), "--pairs", str(test), "--out",
          str(d / "eval")])  # fmt: skip
    assert "metrics.csv, summary.csv" in capsys.readouterr().out
    for name in ("metrics.csv", "summary.csv"):
        pd.testing.assert_frame_equal(pd.read_csv(d / "eval" / name), pd.read_csv(d / "fit" / name))
    assert (d / "eval" / "index.html").is_file()


def test_evaluate_errors(cli_fit, tmp_path, capsys):
    from birl.cli import main

    d, _, test = cli_fit
    with pytest.raises(SystemExit) as e:
        main(["carfollowing", "evaluate", str(tmp_path), "--pairs", str(test), "--out",
              str(tmp_path / "o")])  # fmt: skip
    assert e.value.code == 2
    assert "holds no saved car-following fit" in capsys.readouterr().err
    df = pd.read_csv(test).drop(columns=["preceding_vel"])
    df.to_csv(tmp_path / "p.csv", index=False)
    with pytest.raises(SystemExit) as e:
        main(["carfollowing", "evaluate", str(d / "fit"), "--pairs", str(tmp_path / "p.csv"),
              "--out", str(tmp_path / "o")])  # fmt: skip
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "p.csv: missing columns ['preceding_vel']" in err


@pytest.mark.slow
def test_crossvalidation_scores_every_pair_once(tmp_path):
    from birl.experiments.carfollowing import crossvalidate_carfollowing
    from birl.experiments.driving import DrivingBIRLConfig

    df = few_pairs(4, seconds=15.0)
    birl = DrivingBIRLConfig(**TINY, predictive_draws=0, progress=False)
    with pytest.warns(UserWarning, match="NOT CONVERGED"):
        res = crossvalidate_carfollowing(tmp_path, pairs=df, folds=2, birl=birl, idm_starts=1,
                                         idm_max_nfev=5, features=None)  # fmt: skip
    m = pd.read_csv(tmp_path / "metrics.csv")
    assert sorted(m["fold"].unique()) == [0, 1]
    assert m.groupby("segment_id")["fold"].nunique().eq(1).all()  # each pair in one fold
    assert set(m["segment_id"]) == set(df["pair_id"])
    for k in (0, 1):
        train_ids = json.loads((tmp_path / f"fold-{k}" / "fit.json").read_text())["train_ids"]
        assert not set(train_ids) & set(m.loc[m["fold"] == k, "segment_id"])
    assert (tmp_path / "summary.csv").is_file() and "2-fold" in res.notes
    # two folds at once in spawned processes: the same files
    with pytest.warns(UserWarning, match="NOT CONVERGED"):
        crossvalidate_carfollowing(tmp_path / "w2", pairs=df, folds=2, birl=birl, idm_starts=1,
                                   idm_max_nfev=5, workers=2, features=None)  # fmt: skip
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "w2" / "metrics.csv"), m)


@pytest.mark.slow
def test_a_rerun_crossvalidation_loads_its_finished_folds(tmp_path, monkeypatch):
    """A fold that finished (``job.json`` of the same inputs beside its fit) is loaded and
    scored again, not fitted: a killed run goes on. A fold without it, or a run of other
    inputs or with ``resume=False``, is fitted."""
    import birl.experiments.carfollowing as cf
    from birl.experiments.driving import DrivingBIRLConfig

    df = few_pairs(4, seconds=15.0)
    birl = DrivingBIRLConfig(**TINY, predictive_draws=0, progress=False)
    kw = dict(pairs=df, folds=2, birl=birl, idm_starts=1, idm_max_nfev=5, features=None)
    fitted = []
    real_fit = cf.fit_carfollowing
    monkeypatch.setattr(
        cf, "fit_carfollowing", lambda *a, **k: fitted.append(1) or real_fit(*a, **k)
    )
    with pytest.warns(UserWarning, match="NOT CONVERGED"):
        cf.crossvalidate_carfollowing(tmp_path, **kw)
    first = pd.read_csv(tmp_path / "metrics.csv")
    assert len(fitted) == 2 and (tmp_path / "fold-1" / "job.json").is_file()
    with pytest.warns(UserWarning, match="fold-1: BIRL chains NOT CONVERGED"):
        cf.crossvalidate_carfollowing(tmp_path, **kw)  # both folds loaded, still unconverged
    assert len(fitted) == 2
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "metrics.csv"), first)
    (tmp_path / "fold-1" / "job.json").unlink()  # as if killed before fold 1 finished
    with pytest.warns(UserWarning, match="NOT CONVERGED"):
        cf.crossvalidate_carfollowing(tmp_path, **kw)
    assert len(fitted) == 3
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "metrics.csv"), first)
    with pytest.warns(UserWarning, match="NOT CONVERGED"):
        cf.crossvalidate_carfollowing(tmp_path, **kw, resume=False)
    assert len(fitted) == 5
    with pytest.warns(UserWarning, match="NOT CONVERGED"):
        cf.crossvalidate_carfollowing(tmp_path, **{**kw, "idm_starts": 2})  # other inputs
    assert len(fitted) == 7


def test_driving_birl_config_checks():
    from birl.experiments.driving import DrivingBIRLConfig, thinning_for

    with pytest.raises(ValueError, match="prior must be 'uniform' or 'gp'"):
        DrivingBIRLConfig(prior="laplace")
    with pytest.raises(ValueError, match="num_chains must be an integer >= 2; got 1"):
        DrivingBIRLConfig(num_chains=1)
    with pytest.raises(ValueError, match=r"multiple of thinning \(10\) giving >= 4 draws"):
        DrivingBIRLConfig(num_samples=30, max_samples=30)
    with pytest.raises(ValueError, match="max_samples"):
        DrivingBIRLConfig(num_samples=400, max_samples=200)
    assert [thinning_for(n) for n in (1000, 30, 10, 7)] == [10, 6, 2, 1]
    with pytest.raises(ValueError, match="sampler must be 'policywalk' or 'nuts'; got 'hmc'"):
        DrivingBIRLConfig(sampler="hmc")
    with pytest.raises(ValueError, match="nuts_samples must be an integer >= 4; got 2"):
        DrivingBIRLConfig(sampler="nuts", nuts_samples=2)
    with pytest.raises(ValueError, match=r"target_accept_prob must be in \(0, 1\); got 1.0"):
        DrivingBIRLConfig(sampler="nuts", target_accept_prob=1.0)


def test_the_policies_do_not_see_the_rewards_constant():
    """What justifies judging NUTS on the centred reward: ``Q*(R + c) = Q*(R) + c/(1 − γ)``,
    so the optimal candidate and the Boltzmann action of ``R + c`` are those of ``R``."""
    from birl.experiments.driving import policy_actions

    rng = np.random.default_rng(0)
    t = rng.dirichlet(np.ones(5), size=(5, 3))
    r, means = rng.uniform(-1, 1, 5), np.array([-1.0, 0.0, 1.0])
    q, pol, act = policy_actions(t, 0.9, r, means, 10.0)
    q2, pol2, act2 = policy_actions(t, 0.9, r + 3.0, means, 10.0)
    np.testing.assert_allclose(q2, q + 3.0 / (1 - 0.9), atol=1e-9)
    np.testing.assert_array_equal(pol2, pol)
    np.testing.assert_allclose(act2, act, atol=1e-12)


@pytest.mark.slow
def test_fit_birl_by_nuts_is_judged_on_the_centred_reward():
    """``sampler="nuts"``: NUTS draws, a verdict on ``R − mean_s R`` (the raw R-hat kept
    beside it), the same draws for the same key, a warning when the thresholds are missed."""
    import dataclasses

    import jax

    from birl.experiments.driving import DrivingBIRLConfig, fit_birl
    from birl.inference.convergence import summarise_convergence

    problem, demos = _small_problem(4, 15.0)
    cfg = DrivingBIRLConfig(sampler="nuts", prior="gp", nuts_warmup=30, nuts_samples=20,
                            nuts_max_samples=40, max_tree_depth=4, predictive_draws=5,
                            progress=False)  # fmt: skip
    with pytest.warns(UserWarning, match="NOT CONVERGED"):  # 40 draws cannot give ESS 400
        fit = fit_birl(problem, demos, jax.random.key(1), config=cfg)
    c = fit.convergence
    # not converged after 20 draws: extended once, to the cap of 40
    assert fit.draws.shape == (4, 40, problem.num_states)
    assert c["sampler"] == "nuts" and c["num_samples"] == 40 and not c["converged"]
    assert "stopped by the cap nuts_max_samples=40" in c["detail"]
    centred = fit.draws - fit.draws.mean(-1, keepdims=True)
    s = summarise_convergence(centred, rhat_max=1.05, ess_min=400)
    assert c["rhat_max"] == pytest.approx(s.rhat_max) and c["ess_bulk_min"] == s.ess_bulk_min
    raw = summarise_convergence(fit.draws, rhat_max=1.05, ess_min=400)
    assert c["rhat_max_raw"] == pytest.approx(raw.rhat_max)
    assert fit.sample_stats["num_steps"].shape == (4, 40)
    assert fit.solver_calls == int(fit.sample_stats["num_steps"].sum())
    assert 0.0 < fit.acceptance_rate <= 1.0
    assert fit.predictive_action.shape == (problem.num_states,)
    with pytest.warns(UserWarning, match="NOT CONVERGED"):
        again = fit_birl(problem, demos, jax.random.key(1), config=cfg)
    np.testing.assert_array_equal(again.draws, fit.draws)
    # the extension goes on from where the first round stopped: its first 20 draws are the
    # fit that was not extended
    short = dataclasses.replace(cfg, nuts_max_samples=20)
    with pytest.warns(UserWarning, match="NOT CONVERGED"):
        first = fit_birl(problem, demos, jax.random.key(1), config=short)
    np.testing.assert_array_equal(first.draws, fit.draws[:, :20])
    # a capped fit keeps its chains, and resume= extends them to the larger cap: the fit of
    # one call with that cap (its draws, stats, verdict and policies), its wall time summed
    assert first.nuts_run is not None and first.nuts_run.num_samples == 20
    with pytest.warns(UserWarning, match="NOT CONVERGED"):
        more = fit_birl(problem, demos, jax.random.key(1), config=cfg, resume=first)
    np.testing.assert_array_equal(more.draws, fit.draws)
    np.testing.assert_array_equal(more.sample_stats["num_steps"], fit.sample_stats["num_steps"])
    assert more.convergence["rhat_max"] == c["rhat_max"] and more.wall_s > first.wall_s
    np.testing.assert_array_equal(more.predictive_action, fit.predictive_action)
    with pytest.raises(ValueError, match="NUTS fit that stopped unconverged"):
        fit_birl(problem, demos, jax.random.key(1), config=cfg,
                 resume=dataclasses.replace(first, nuts_run=None))  # fmt: skip


@pytest.mark.slow
def test_checkpointed_nuts_fit_extends_its_chains_under_a_larger_cap(tmp_path, capsys):
    """A fold saved at its cap is extended, not resampled, when the cap grows: the result is
    the uninterrupted fit's, and it replaces the saved file (the key leaves out the cap)."""
    import dataclasses

    import jax

    from birl.experiments.driving import DrivingBIRLConfig, checkpointed_fit, fit_birl

    problem, demos = _small_problem(3, 12.0)
    cfg = DrivingBIRLConfig(sampler="nuts", prior="gp", nuts_warmup=20, nuts_samples=10,
                            nuts_max_samples=10, max_tree_depth=3, predictive_draws=0,
                            ess_min=1e9)  # fmt: skip
    key = jax.random.key(2)
    with pytest.warns(UserWarning, match="NOT CONVERGED"):
        checkpointed_fit(tmp_path, "f", problem, demos, key, config=cfg, label="f")
    bigger = dataclasses.replace(cfg, nuts_max_samples=40)
    with pytest.warns(UserWarning, match="NOT CONVERGED"):
        more = checkpointed_fit(tmp_path, "f", problem, demos, key, config=bigger, label="f")
    assert "extending its chains with a cap of 40" in capsys.readouterr().err
    with pytest.warns(UserWarning, match="NOT CONVERGED"):
        whole = fit_birl(problem, demos, key, config=dataclasses.replace(bigger, progress=False))
    np.testing.assert_array_equal(more.draws, whole.draws)
    assert more.convergence["num_samples"] == 40 and len(list(tmp_path.glob("f-*.pkl"))) == 1


@pytest.mark.parametrize("args, message", [
    (["--sampler", "hmc"], "--sampler must be 'policywalk' or 'nuts'; got 'hmc'"),
    (["--prior", "laplace"], "--prior must be 'uniform' or 'gp'; got 'laplace'"),
])  # fmt: skip
def test_carfollowing_sampler_options_are_checked(args, message, tmp_path, capsys):
    from birl.cli import main

    for command in (["fit"], ["crossvalidate"]):
        with pytest.raises(SystemExit) as e:
            main(["carfollowing", *command, *args, "--out", str(tmp_path / "o")])
        assert e.value.code == 2
        assert message in capsys.readouterr().err
