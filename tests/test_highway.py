"""The 625-state merge problem: bins, transition model, demonstrations, BIRL, driving, figures."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pandas as pd
import pytest

from birl.domains.highway import (
    HIGHWAY_BINNING,
    BinnedKinematicSimulator,
    HighwayConfig,
    build_highway_model,
    merge_episode,
    scenario_arrays,
    scenario_demonstrations,
    synthetic_merges,
)
from birl.domains.highway_extract import extract_abc
from birl.domains.idm import BehaviourCloning, Binning
from birl.domains.ngsim import read_ngsim, smooth_kinematics, write_ngsim
from birl.experiments.driving import BIRL_METHODS, BIRLFit, DrivingBIRLConfig
from birl.experiments.highway import evaluate_scenario, fit_scenario, run_highway_demo
from birl.models import ActionSpace, MonteCarloTransitionModel
from birl.reports import highway_figures as hf

B = HIGHWAY_BINNING

# --------------------------------------------------------------------------- bins


def test_bin_edges_follow_digitize():
    """Left-closed bins: a value on an edge belongs to the bin above it."""
    d_ac = [-200.0, -85.0001, -85.0, -70.0, -65.0, -50.0, -35.0001, -35.0, 0.0]
    v = [-9.0, -5.0001, -5.0, -2.0, -0.0001, 0.0, 2.9999, 3.0, 8.0]
    d_ab = [-60.0, -45.0, -40.0, -35.0, -25.0, -15.0001, -15.0, 5.0, 30.0]
    bins = B.bins(dict(V_AB=v, D_AB=d_ab, V_AC=v, D_AC=d_ac))
    assert bins[:, 3].tolist() == [0, 0, 1, 1, 2, 3, 3, 4, 4]  # D_AC
    assert bins[:, 0].tolist() == [0, 0, 1, 2, 2, 3, 3, 4, 4]  # V_AB
    assert bins[:, 1].tolist() == [0, 1, 1, 2, 3, 3, 4, 4, 4]  # D_AB
    assert np.array_equal(bins[:, 0], bins[:, 2])


def test_state_numbering_golden():
    """index = 125·vab + 25·dab + 5·vac + dac, 0-based (thesis numbering)."""
    vals = dict(
        V_AB=[-6.0, 4.0, -1.0, -3.0, 0.0],  # bins 0, 4, 2, 1, 3
        D_AB=[-40.0, 0.0, -20.0, -50.0, -30.0],  # bins 1, 4, 3, 0, 2
        V_AC=[1.0, 4.0, -3.0, -6.0, -1.0],  # bins 3, 4, 1, 0, 2
        D_AC=[-60.0, 0.0, -90.0, -40.0, -70.0],  # bins 2, 4, 0, 3, 1
    )
    expected = [25 + 15 + 2, 624, 250 + 75 + 5 + 0, 125 + 0 + 0 + 3, 375 + 50 + 10 + 1]
    assert B.index(vals).tolist() == expected
    assert B.num_states == 625 and B.sizes == (5, 5, 5, 5)
    arr = np.stack([vals[n] for n in B.names], axis=-1)
    assert B.index(arr).tolist() == expected
    assert B.decode(expected).tolist() == [
        [0, 1, 3, 2],
        [4, 4, 4, 4],
        [2, 3, 1, 0],
        [1, 0, 0, 3],
        [3, 2, 2, 1],
    ]
    s = np.arange(625)
    assert np.array_equal(B.index_of_bins(B.decode(s)), s)
    # the 25×25 map: row 5·vab + dab, column 5·vac + dac
    b = B.decode(s)
    assert np.array_equal(s // 25, 5 * b[:, 0] + b[:, 1])
    assert np.array_equal(s % 25, 5 * b[:, 2] + b[:, 3])


def test_bin_boxes_centres_and_features(rng):
    assert np.array_equal(B.index(B.centres()), np.arange(625))
    pts = B.sample_uniform(np.repeat(np.arange(625), 3), rng)
    assert np.array_equal(B.index(pts), np.repeat(np.arange(625), 3))
    f = B.features()
    assert f.shape == (625, 4) and f.min() == 0.0 and f.max() == 1.0
    assert B.centres()[0].tolist() == [-7.5, -55.0, -7.5, -105.0]


def test_binning_errors():
    with pytest.raises(ValueError, match="finite"):
        B.index(dict(V_AB=[np.nan], D_AB=[0.0], V_AC=[0.0], D_AC=[0.0]))
    with pytest.raises(ValueError, match="last axis of 4"):
        B.index(np.zeros((3, 2)))
    with pytest.raises(ValueError, match="lack variables"):
        B.index(dict(V_AB=[0.0]))
    with pytest.raises(ValueError, match="strictly increasing"):
        Binning(names=("x",), edges=((1.0, 1.0),), limits=((0.0, 2.0),))
    with pytest.raises(ValueError, match="enclose"):
        Binning(names=("x",), edges=((1.0, 2.0),), limits=((1.5, 3.0),))
    with pytest.raises(ValueError, match=r"\[0, 625\)"):
        B.decode([625])


# --------------------------------------------------------------------------- transition


def constant_speed_scene(decision_s=3.0, a_c=0.0):
    """A at 40 ft/s, B at 36, C at 33 (+ a_c·t): states at t = 0, 3, 6, 9, 12 s."""
    t = np.arange(0.0, 12.01, decision_s)
    y_a = 40.0 * t
    y_b, v_b = 50.0 + 36.0 * t, np.full_like(t, 36.0)
    y_c, v_c = 100.0 + 33.0 * t + 0.5 * a_c * t**2, 33.0 + a_c * t
    vals = dict(V_AB=40.0 - v_b, D_AB=y_a - y_b, V_AC=40.0 - v_c, D_AC=y_a - y_c)
    return np.stack([vals[n] for n in B.names], axis=-1), np.full_like(t, 40.0), a_c


def test_constant_speeds_give_the_exact_next_bins():
    """A, B and C keep their speed: every decision step lands in the observed next bin."""
    points, speed, _ = constant_speed_scene()
    states = B.index(points)
    assert len(set(states.tolist())) == len(states)  # one point per bin
    i = B.names.index
    sim = BinnedKinematicSimulator(
        B, points, speed, dt=3.0, pairs=((i("D_AC"), i("V_AC"), 1.0), (i("D_AB"), i("V_AB"), 1.0))
    )
    nxt = sim.step(points[:-1], speed[:-1], np.zeros((4, 2)), np.zeros(4))
    np.testing.assert_allclose(nxt, points[1:], atol=1e-9)
    tm = MonteCarloTransitionModel(
        sim,
        625,
        ActionSpace(low=-11.2, high=11.2),
        1e-9,
        samples_per_candidate=20,
        rng=np.random.default_rng(0),
    )
    k0 = tm.add([0.0])[0]
    t = tm.transition()
    for s, s_next in zip(states[:-1], states[1:]):
        assert t[s, k0, s_next] == 1.0


def test_empirical_leader_acceleration_is_exact():
    """C accelerates at 1 ft/s²; with its observed acceleration the step is exact."""
    points, speed, a_c = constant_speed_scene(a_c=1.0)
    i = B.names.index
    pairs = ((i("D_AC"), i("V_AC"), 1.0), (i("D_AB"), i("V_AB"), 1.0))
    acc = np.tile([a_c, 0.0], (len(points), 1))
    sim = BinnedKinematicSimulator(B, points, speed, pairs=pairs, dt=3.0, other_accel=acc)
    x, v, a = sim.draw(B.index(points[:-1]), np.random.default_rng(1))
    np.testing.assert_allclose(sim.step(x, v, a, np.zeros(4)), points[1:], atol=1e-9)
    still = BinnedKinematicSimulator(B, points, speed, pairs=pairs, dt=3.0)
    assert not np.allclose(still.step(x, v, np.zeros((4, 2)), np.zeros(4)), points[1:])


def test_speed_floor_and_empty_bins(rng):
    """A cannot reverse: braking hard from 2 ft/s for 1 s moves it 2²/(2·11.2) ft; an empty
    bin draws its point uniformly in the bin's box."""
    pts = np.array([[0.0, -30.0, 0.0, -60.0]])  # V_AB, D_AB, V_AC, D_AC
    i = B.names.index
    sim = BinnedKinematicSimulator(
        B, pts, [2.0], dt=1.0, pairs=((i("D_AC"), i("V_AC"), 1.0), (i("D_AB"), i("V_AB"), 1.0))
    )
    out = sim.step(pts, np.array([2.0]), np.zeros((1, 2)), np.array([-11.2]))
    # the others drive on at 2 ft/s: D changes by 2²/22.4 − 2, V becomes 0 − 2
    np.testing.assert_allclose(out[0], [-2.0, -30.0 + 4 / 22.4 - 2.0, -2.0, -60.0 + 4 / 22.4 - 2])
    empty = np.full(200, 0)  # state 0: every variable in its lowest bin, no data there
    x, v, _ = sim.draw(empty, rng)
    assert np.array_equal(B.index(x), empty) and np.all(v == 2.0)
    with pytest.raises(ValueError, match="P >= 1 points"):
        BinnedKinematicSimulator(B, np.zeros((0, 4)), [], pairs=(), dt=1.0)


@pytest.fixture(scope="module")
def merges():
    df = smooth_kinematics(synthetic_merges(6, np.random.default_rng(3)))
    return extract_abc(df)


def small_config(**kw):
    """A coarse 2-bins-per-variable problem (16 states) for fast end-to-end tests."""
    coarse = Binning(
        names=B.names,
        edges=((0.0,), (-25.0,), (0.0,), (-60.0,)),
        limits=((-10.0, 8.0), (-65.0, 15.0), (-10.0, 8.0), (-125.0, -15.0)),
    )
    return HighwayConfig(
        binning=coarse, num_candidates=5, sigma=1.0, samples_per_candidate=50, **kw
    )


def test_transition_rows_are_distributions(merges):
    model = build_highway_model(
        merges.trajectories,
        config=HighwayConfig(num_candidates=7, samples_per_candidate=40),
        rng=np.random.default_rng(0),
    )
    t = np.asarray(model.problem.transition)
    assert t.shape == (625, 7, 625)
    assert np.all(t >= 0) and np.allclose(t.sum(-1), 1.0, atol=1e-5)
    assert model.problem.features.shape == (625, 4)
    np.testing.assert_allclose(np.asarray(model.problem.means), np.linspace(-11.2, 11.2, 7))
    assert model.simulator.counts.sum() == len(merges.trajectories)
    # braking more never leaves A closer to C on average (D_AC = Y_A − Y_C)
    d_ac = B.centres()[:, B.names.index("D_AC")]
    mean_next = t @ d_ac
    occupied = model.simulator.counts > 0
    assert np.all(mean_next[occupied, 0] <= mean_next[occupied, -1] + 1e-3)


def test_config_errors(merges):
    with pytest.raises(ValueError, match="multiple of frame_s"):
        HighwayConfig(decision_s=0.25)
    with pytest.raises(ValueError, match="leader_accel"):
        HighwayConfig(leader_accel="zero")
    with pytest.raises(ValueError, match="must bin the variables"):
        HighwayConfig(binning=Binning(names=("x",), edges=((0.0,),), limits=((-1.0, 1.0),)))
    with pytest.raises(TypeError, match="numpy Generator"):
        build_highway_model(merges.trajectories, rng=0)
    with pytest.raises(ValueError, match="trajectories are empty"):
        build_highway_model(merges.trajectories.iloc[:0], rng=np.random.default_rng(0))


# --------------------------------------------------------------------------- demonstrations


def test_scenario_demonstrations(merges):
    arr = scenario_arrays(merges.trajectories, 0)
    demos = scenario_demonstrations(arr, hold=10)
    n = len(arr["t"])
    steps = (n - 1) // 10
    assert demos.shape == (1, steps)
    k = np.arange(steps) * 10
    expected = B.index({v: arr[v][k] for v in B.names})
    assert demos.states[0].tolist() == expected.tolist()
    np.testing.assert_allclose(demos.actions[0, 1], arr["a_A"][10:20].mean())
    arr2 = dict(arr, a_A=np.full(n, 30.0))
    assert np.all(scenario_demonstrations(arr2, hold=10).actions == 11.2)
    with pytest.raises(ValueError, match="no complete decision step"):
        scenario_demonstrations({k: v[:5] for k, v in arr.items()}, hold=10)
    with pytest.raises(ValueError, match="one scenario"):
        scenario_arrays(merges.trajectories)


def test_scenario_arrays_take_the_longest_run(merges):
    traj = merges.trajectories
    one = traj.loc[traj.scenario_id == 1]
    holed = one.loc[(one.frame_id - one.frame_id.min()) != 20]  # a hole at frame 20
    arr = scenario_arrays(holed)
    assert len(arr["t"]) == len(one) - 21 and np.all(np.diff(arr["frame_id"]) == 1)


def test_scenario_window(merges):
    arr = scenario_arrays(merges.trajectories, 2, window_s=(-2.0, 3.0))
    assert len(arr["t"]) == 51
    np.testing.assert_allclose(arr["t"][[0, -1]], [-2.0, 3.0])


def test_merge_episode_switches_leader_to_b(merges):
    arr = scenario_arrays(merges.trajectories, 0)
    ep = merge_episode(arr, merge_lane=6)
    before, after = arr["lane_B"] == 7, arr["lane_B"] == 6
    np.testing.assert_array_equal(ep.y_lead[before], arr["y_C"][before])
    np.testing.assert_array_equal(ep.y_lead[after], arr["y_B"][after])


# --------------------------------------------------------------------------- fit and drive


def test_driving_with_zero_actions_is_constant_speed(merges):
    """A policy of zero acceleration everywhere drives A as the constant-speed baseline does:
    ``y₀ + v₀·t``; the errors are those of that trajectory."""
    arr = scenario_arrays(merges.trajectories, 0)
    zero = np.zeros(625)
    fit = BIRLFit(
        draws=zero[None, None],
        reward_mean=zero,
        reward_std=zero,
        q=np.zeros((625, 3)),
        policy=np.zeros(625, int),
        action=zero,
        boltzmann_action=zero,
        sample_stats={},
        wall_s=0.0,
        alpha=1.0,
    )
    res = evaluate_scenario(arr, fit=fit, hold=10)
    t = arr["t"] - arr["t"][0]
    np.testing.assert_allclose(res.y["constant speed"], arr["y_A"][0] + arr["v_A"][0] * t)
    m = res.metrics.set_index("method")
    err = res.y["constant speed"] - arr["y_A"]
    assert "predictive" not in fit.kinds and BIRL_METHODS["predictive"] not in res.y
    for name in (BIRL_METHODS[k] for k in fit.kinds):  # action 0 everywhere
        np.testing.assert_allclose(res.y[name], res.y["constant speed"])
        assert m.loc[name, "rmse_y_ft"] == pytest.approx(m.loc["constant speed", "rmse_y_ft"])
        assert m.loc[name, "final_error_y_ft"] == pytest.approx(err[-1])
    gap = merge_episode(arr).gap - (res.y["constant speed"] - arr["y_A"])
    assert m.loc["constant speed", "min_gap_ft"] == pytest.approx(gap.min())
    with pytest.raises(ValueError, match="kind must be one of"):
        fit.actions("mode")


@pytest.mark.slow
def test_end_to_end_fit_is_deterministic(merges):
    """Synthetic frames → scenarios → coarse problem → BIRL → driving; same key, same draws."""
    cfg = small_config()
    model = build_highway_model(merges.trajectories, config=cfg, rng=np.random.default_rng(0))
    arr = scenario_arrays(merges.trajectories, 0)
    birl = DrivingBIRLConfig(num_warmup=20, num_samples=60, max_samples=60, thinning=6,
                             alpha=5.0, step_size=0.25, predictive_draws=5,
                             progress=False)  # fmt: skip
    f1, demos = fit_scenario(model, arr, jax.random.key(7), birl=birl)
    f2, _ = fit_scenario(model, arr, jax.random.key(7), birl=birl)
    assert f1.draws.shape == (4, 10, 16)
    assert set(f1.convergence) >= {"converged", "rhat_max", "ess_bulk_min", "detail"}
    np.testing.assert_array_equal(f1.draws, f2.draws)
    np.testing.assert_array_equal(f1.policy, f2.policy)
    np.testing.assert_array_equal(f1.predictive_action, f2.predictive_action)
    np.testing.assert_allclose(f1.action, np.asarray(model.problem.means)[f1.policy])
    assert f1.wall_s > 0 and 0 <= f1.acceptance_rate <= 1
    bc = BehaviourCloning.fit(demos.states, demos.actions, num_states=16)
    res = evaluate_scenario(arr, fit=f1, binning=cfg.binning, hold=cfg.hold, bc=bc)
    assert set(res.metrics["method"]) == {
        *BIRL_METHODS.values(),
        "constant speed",
        "behaviour cloning",
    }  # the posterior predictive policy included
    assert np.all(np.isfinite(res.metrics["rmse_y_ft"]))


@pytest.mark.slow
def test_highway_demo_on_an_ngsim_file(tmp_path, rng):
    """The demo reads an NGSIM file, fits a scenario of the 625-state problem, writes figures."""
    path = write_ngsim(synthetic_merges(5, np.random.default_rng(1)), tmp_path / "merges.txt")
    assert len(read_ngsim(path)) == 5 * 3 * 161
    out = run_highway_demo(
        tmp_path / "demo",
        data=path,
        max_scenarios=1,
        seed=0,
        num_samples=200,
        max_samples=200,
        num_warmup=50,
        config=HighwayConfig(num_candidates=7, samples_per_candidate=30),
        progress=False,
    )
    assert len(out["figures"]) == 3 and all(p.exists() for p in out["figures"])
    rmse = out["rmse"]
    assert set(rmse["method"]) == {
        *BIRL_METHODS.values(),
        "constant speed",
        "IDM (leave-one-out)",
        "behaviour cloning",
    }
    assert len(rmse) == 6 and rmse["rmse_y_ft"].notna().all()
    assert {"converged", "rhat_max", "ess_bulk_min"} <= set(out["fits"].columns)
    assert "R-hat" in out["summary"]
    abc = extract_abc(read_ngsim(path))
    pool = abc.risk_prone if abc.scenarios["risk_prone"].any() else abc
    # leave-one-out: IDM calibrated on every other scenario of the pool
    assert out["fits"]["idm_calibrated_on"].tolist() == [len(pool.scenarios) - 1]
    assert isinstance(out["tables"][0], pd.DataFrame) and out["data_source"] == "merges.txt"
    assert (tmp_path / "demo" / "highway_rmse.csv").exists()
    with pytest.raises(ValueError, match="no A–B–C scenario"):
        run_highway_demo(tmp_path / "x", data=synthetic_merges(1, rng, duration_s=1.0))


# --------------------------------------------------------------------------- figures


def test_highway_figures(tmp_path, rng):
    r = rng.normal(size=625)
    fig = hf.highway_reward_map(
        r, std=np.abs(r), demo_states=[0, 26, 624], title="t", path=tmp_path / "map.png"
    )
    assert (tmp_path / "map.png").exists() and len(fig.axes) == 4
    img = fig.axes[0].images[0].get_array()
    assert img.shape == (25, 25) and img[1, 1] == r[26]  # row 5·vab + dab, column 5·vac + dac
    t = np.linspace(-5, 5, 11)
    hf.abc_trajectory_figure(
        t,
        y_a=t,
        y_b=t + 20,
        y_c=t + 40,
        y_a_learned=t + 1,
        lane_b=np.where(t < 0, 7, 6),
        path=tmp_path / "abc.png",
    )
    hf.a_position_figure(t, t, {"BIRL": t + 1, "IDM (x)": t - 1}, path=tmp_path / "a.png")
    assert (tmp_path / "abc.png").exists() and (tmp_path / "a.png").exists()
    with pytest.raises(ValueError, match="shape"):
        hf.a_position_figure(t, t, {"BIRL": t[:3]})
    with pytest.raises(ValueError, match="needs 625"):
        hf.reward_grid_figure(r[:10], shape=(25, 25), row_label="r", col_label="c")


# --------------------------------------------------------------------------- out of sample


def test_scenario_folds():
    from birl.experiments.highway import scenario_folds

    f = scenario_folds([5, 1, 9, 3, 7], 2, seed=0)
    assert sorted(f) == [1, 3, 5, 7, 9] and sorted(np.bincount(list(f.values()))) == [2, 3]
    assert f == scenario_folds([9, 7, 5, 3, 1], 2, seed=0)  # the order given does not matter
    with pytest.raises(ValueError, match=r"folds must be in \[2, 2\]"):
        scenario_folds([1, 2], 3, seed=0)


@pytest.mark.slow
def test_crossvalidation_fits_nothing_on_held_out_scenarios(monkeypatch, tmp_path):
    """Every scenario is scored once, by a fold whose bins, reward, IDM and behaviour cloning
    saw none of its frames; the report has its tables, figures and index."""
    import birl.experiments.driving as drv
    import birl.experiments.highway as hw
    from birl.experiments.highway_report import write_highway_report

    abc = extract_abc(synthetic_merges(6, np.random.default_rng(5), risk_prone_fraction=1.0))
    ids = set(abc.risk_prone.scenarios["scenario_id"])
    assert len(ids) == 6
    seen = dict(model=[], idm=[], demos=[], bc=[])
    build, idm, bc = hw.build_highway_model, hw.calibrate_idm, hw.BehaviourCloning
    fit = drv.fit_birl  # what checkpointed_fit calls, with a folder or without

    def spy_build(traj, **kw):
        seen["model"].append(set(traj["scenario_id"]))
        return build(traj, **kw)

    def spy_idm(episodes, **kw):
        seen["idm"].append({int(e.id) for e in episodes})
        return idm(episodes, **kw)

    def spy_fit(problem, demos, key, **kw):
        seen["demos"].append(demos)
        return fit(problem, demos, key, **kw)

    class SpyBC:
        @staticmethod
        def fit(states, actions, **kw):
            seen["bc"].append(np.asarray(states))
            return bc.fit(states, actions, **kw)

    for name, spy in dict(build_highway_model=spy_build, calibrate_idm=spy_idm,
                          BehaviourCloning=SpyBC).items():  # fmt: skip
        monkeypatch.setattr(hw, name, spy)
    monkeypatch.setattr(drv, "fit_birl", spy_fit)
    tiny = DrivingBIRLConfig(num_warmup=5, num_samples=8, max_samples=8, thinning=2,
                             num_chains=2, predictive_draws=2, progress=False)  # fmt: skip
    cfg = small_config()
    res = hw.crossvalidate_highway(abc, folds=3, seed=1, birl=tiny, config=cfg)
    m = res.metrics
    assert list(m.columns[:2]) == ["scenario", "method"]
    assert set(m["method"]) == {*BIRL_METHODS.values(), "constant speed", "IDM",
                                "behaviour cloning"}  # fmt: skip
    per = m.groupby("scenario")["fold"].agg(["nunique", "first", "size"])
    assert set(per.index) == ids and (per["nunique"] == 1).all() and (per["size"] == 6).all()
    arrays = {s: scenario_arrays(abc.risk_prone.trajectories.loc[
        abc.risk_prone.trajectories["t"].between(-15, 15)], s) for s in ids}  # fmt: skip
    for k in range(3):
        test = set(per.index[per["first"] == k])
        train = ids - test
        assert test and seen["model"][k] == train and seen["idm"][k] == train
        expected = hw.pooled_demonstrations([arrays[s] for s in sorted(train)], hold=cfg.hold,
                                            binning=cfg.binning)  # fmt: skip
        np.testing.assert_array_equal(seen["demos"][k].states, expected.states)
        np.testing.assert_array_equal(seen["demos"][k].actions, expected.actions)
        np.testing.assert_array_equal(seen["bc"][k], expected.states)
    assert len(res.fits) == 3 and len(res.folds) == 3
    assert {"rhat_max", "ess_bulk_min", "converged", "idm_headway_s"} <= set(res.folds.columns)
    assert res.convergence["converged"] is False  # 8 iterations cannot converge
    s = res.summary.set_index("method")
    assert s.loc["IDM", "scenarios"] == 6 and np.isnan(s.loc["IDM", "wilcoxon_p_vs_idm"])
    np.testing.assert_allclose(m["rmse_y_m"], m["rmse_y_ft"] * 0.3048)
    page = write_highway_report(tmp_path / "r", res)
    for name in ("metrics", "summary", "folds", "scenarios", "expectation", "posterior_states"):
        assert (tmp_path / "r" / f"{name}.csv").exists()
    assert page.name == "index.html" and "NOT" in page.read_text()
    assert (tmp_path / "r" / "reward_map.png").exists()


def test_fold_checkpoints_resume_and_are_keyed(monkeypatch, tmp_path, capsys):
    """A fold's posterior is saved when it finishes and loaded by a rerun of the same fold;
    other demonstrations, another key or ``resume=False`` sample again; an unreadable file
    warns and is replaced."""
    import birl.experiments.driving as drv
    from birl.models import Demonstrations, Problem

    calls = []

    converged = [True]

    def fake_fit(problem, demos, key, *, config, label, resume=None):
        calls.append(label)
        z = np.full(problem.num_states, float(len(calls)))
        n = config.num_samples if converged[0] else config.max_samples
        return BIRLFit(draws=z[None, None], reward_mean=z, reward_std=z, q=z[:, None],
                       policy=z.astype(int), action=z, boltzmann_action=z, sample_stats={},
                       wall_s=1.0, alpha=1.0,
                       convergence=dict(converged=converged[0], num_samples=n))  # fmt: skip

    monkeypatch.setattr(drv, "fit_birl", fake_fit)

    def fit(key, cfg, demos, resume=True):
        return drv.checkpointed_fit(tmp_path, "fold0", problem, demos, key, config=cfg,
                                    label="f", resume=resume)  # fmt: skip

    t = np.zeros((3, 2, 3))
    t[:, 0, 0] = t[:, 1, 2] = 1.0
    problem = Problem.from_tabular(t)
    demos = Demonstrations(states=np.array([0, 1, 2]), actions=np.array([1, 1, 0]))
    cfg = DrivingBIRLConfig(progress=False)
    key = jax.random.key(0)
    first = fit(key, cfg, demos)
    (saved,) = tmp_path.glob("fold0-*.pkl")
    again = fit(key, cfg, demos)
    assert len(calls) == 1 and np.array_equal(again.reward_mean, first.reward_mean)
    # progress is not part of the key; the chains' key and the demonstrations are
    fit(key, DrivingBIRLConfig(), demos)
    assert len(calls) == 1
    fit(jax.random.key(1), cfg, demos)
    other = Demonstrations(states=np.array([0, 1, 2]), actions=np.array([1, 0, 0]))
    fit(key, cfg, other)
    assert len(calls) == 3 and len(list(tmp_path.glob("fold0-*.pkl"))) == 3
    refit = fit(key, cfg, demos, resume=False)
    assert len(calls) == 4 and refit.reward_mean[0] == 4.0
    saved.write_bytes(b"not a pickle")
    fit(key, cfg, demos)
    assert len(calls) == 5 and "unreadable checkpoint" in capsys.readouterr().err
    assert fit(key, cfg, demos).reward_mean[0] == 5
    # the caps are checked, not keyed: a converged fit serves a larger cap; an unconverged
    # one (stopped at its cap) only its own cap
    assert fit(key, dataclasses.replace(cfg, max_samples=2 * cfg.max_samples), demos)
    assert len(calls) == 5
    converged[0] = False
    fit(key, cfg, demos, resume=False)
    assert len(calls) == 6 and fit(key, cfg, demos).reward_mean[0] == 6
    bigger = dataclasses.replace(cfg, max_samples=2 * cfg.max_samples)
    assert fit(key, bigger, demos).reward_mean[0] == 7
    assert len(list(tmp_path.glob("fold0-*.pkl"))) == 3  # the same key: replaced
