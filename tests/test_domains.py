"""The domain registry: Object-World unchanged, car following and the merge as sweeps of folds."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pandas as pd
import pytest

from birl.cli import main
from birl.experiments import RunFolder, build_report, run_experiment, run_trial
from birl.experiments.domains import (
    CARFOLLOWING_METHODS,
    DOMAINS,
    MERGE_METHODS,
    check_domain,
    domain_settings,
)
from birl.experiments.driving_trials import (
    CarFollowingTrialConfig,
    MergeTrialConfig,
    trial_birl_config,
)
from birl.experiments.runner import parse_methods, parse_settings

#: Chains far too short to converge: the records must say so.
TINY = dict(num_warmup=20, num_samples=40, max_samples=40, thinning=10, predictive_draws=5)
CF_CONFIG = CarFollowingTrialConfig(folds=3, max_pairs=6, max_seconds=20.0, idm_starts=1,
                                    idm_max_nfev=5, birl=trial_birl_config(**TINY))  # fmt: skip
MERGE_TINY = trial_birl_config(num_warmup=5, num_samples=8, max_samples=8, thinning=2,
                               num_chains=2, predictive_draws=2)  # fmt: skip


def run(argv, capsys):
    try:
        main(argv)
        code = 0
    except SystemExit as e:
        code = 0 if e.code is None else int(e.code)
    out = capsys.readouterr()
    return code, out.out, out.err


# --------------------------------------------------------------------------- the registry
def test_registry_lists_the_three_domains():
    assert list(DOMAINS) == ["objectworld", "carfollowing", "merge"]
    ow, cf, mg = DOMAINS["objectworld"], DOMAINS["carfollowing"], DOMAINS["merge"]
    assert ow.settings == (1, 2, 3, 4, 5) and not ow.grouped and ow.default_trials == 100
    assert ow.metrics == ("ile_p1", "ile_p2", "ile_inf", "evd")
    for spec in (cf, mg):
        assert spec.settings == (1,) and spec.grouped and spec.default_trials == 5
        assert "idm" in spec.default_methods and spec.description and spec.trial
        assert set(spec.default_methods) <= set(spec.methods)
    assert "mean_rmse_gap_m" in cf.metrics and "median_rmse_gap_m" in cf.metrics
    assert "mean_rmse_y_ft" in mg.metrics and "collisions" in mg.metrics
    with pytest.raises(AttributeError):
        cf.settings = (1, 2)  # frozen


def test_method_names_are_the_pipelines_names():
    from birl.experiments.carfollowing import IDM_METHOD
    from birl.experiments.driving import BIRL_METHODS
    from birl.experiments.highway import IDM_TRAIN

    for kind, label in BIRL_METHODS.items():
        assert CARFOLLOWING_METHODS[f"birl-{kind}"] == MERGE_METHODS[f"birl-{kind}"] == label
    assert CARFOLLOWING_METHODS["idm"] == IDM_METHOD and MERGE_METHODS["idm"] == IDM_TRAIN


def test_bad_domain_setting_and_method_give_clear_errors():
    listed = r"\('objectworld', 'carfollowing', 'merge'\)"
    with pytest.raises(ValueError, match=rf"unknown domain 'mars'; expected one of {listed}"):
        check_domain("mars")
    with pytest.raises(ValueError, match="unknown domain 'mars'"):
        run_trial(1, 0, "idm", domain="mars")
    assert domain_settings("carfollowing") == (1,) and domain_settings("objectworld")[-1] == 5
    with pytest.raises(ValueError, match=r"settings \[2\] not available for 'merge'; expected"):
        parse_settings("1-2", "merge")
    with pytest.raises(ValueError, match=r"setting must be one of \[1\] for 'carfollowing'"):
        run_trial(3, 0, "idm", domain="carfollowing")
    with pytest.raises(ValueError, match="unknown method 'gpirl' for 'carfollowing'; available "
                                         "methods: birl-boltzmann"):  # fmt: skip
        parse_methods("idm,gpirl", "carfollowing")
    assert parse_methods("idm, birl-optimal", "merge") == ("idm", "birl-optimal")
    with pytest.raises(ValueError, match="unknown method 'idm'; available methods: birl-exact"):
        parse_methods("idm")  # Object-World's learners
    with pytest.raises(ValueError, match="is not a fold of the 3-fold cross-validation"):
        run_trial(1, 3, "idm", domain="carfollowing", config=CF_CONFIG)
    with pytest.raises(ValueError, match="a 'merge' trial is a cross-validation fold"):
        from birl.experiments import build_trial

        build_trial("merge", 1, 0, 0)
    with pytest.raises(ValueError, match=r"trials \(4\) must be at most the folds \(3\)"):
        run_experiment("carfollowing", trials=4, domain_config=CF_CONFIG, out="unused")
    with pytest.raises(ValueError, match="folds must be an integer >= 2"):
        run_experiment("carfollowing", trials=1, out="unused")  # K = trials = 1
    with pytest.raises(ValueError, match="method_configs is for Object-World"):
        run_experiment("merge", trials=2, method_configs={"idm": 1}, out="unused")
    with pytest.raises(TypeError, match="domain_config of 'merge' must be a MergeTrialConfig"):
        run_experiment("merge", trials=2, domain_config=CF_CONFIG, out="unused")


def test_objectworld_trial_is_unchanged():
    """The registry's Object-World entry is :func:`run_trial`, with the numbers it had."""
    (out,) = DOMAINS["objectworld"].run(1, 0, ("zero",))
    alone = run_trial(1, 0, "zero")
    assert out.metrics == alone.metrics
    assert alone.metrics == {  # the committed code's numbers before the registry
        "ile_p1": 103.23014502634831,
        "ile_p2": 30.62134242179502,
        "ile_inf": 13.68686509954189,
        "evd": 6.451884064146769,
    }
    assert out.row()["world_seed"] == alone.world_seed


def test_failed_folds_are_recorded_for_every_method(tmp_path, capsys):
    """More folds than pairs: the fold fails before any fit; every method's failure is on
    record and the command exits 1 with the count and the first error."""
    cfg = CarFollowingTrialConfig(folds=3, max_pairs=2, birl=trial_birl_config(**TINY))
    res = run_experiment("carfollowing", trials=2, methods="idm,birl-optimal", out=tmp_path / "r",
                         workers=0, progress=False, domain_config=cfg)  # fmt: skip
    assert not res.ok and res.num_run == 4 and len(res.failures) == 4
    assert {(f.trial, f.method) for f in res.failures} == {
        (t, m) for t in (0, 1) for m in ("idm", "birl-optimal")
    }
    assert all("folds must be in [2, 2]" in f.error for f in res.failures)
    manifest = json.loads((tmp_path / "r" / "manifest.json").read_text())["config"]
    assert manifest["domain_config"]["folds"] == 3 and manifest["domain"] == "carfollowing"
    assert manifest["domain_config"]["birl"]["num_samples"] == 40


def test_cli_usage_errors_of_the_driving_options(tmp_path, capsys):
    code, _, err = run(["experiment", "objectworld", "--samples", "40", "--out",
                        str(tmp_path / "a")], capsys)  # fmt: skip
    assert code == 2 and "--samples: only for carfollowing and merge" in err
    code, _, err = run(["experiment", "merge", "--methods", "gpirl", "--out",
                        str(tmp_path / "b")], capsys)  # fmt: skip
    assert code == 2 and "unknown method 'gpirl' for 'merge'" in err
    code, _, err = run(["experiment", "carfollowing", "--settings", "2", "--out",
                        str(tmp_path / "c")], capsys)  # fmt: skip
    assert code == 2 and "not available for 'carfollowing'" in err
    code, _, err = run(["experiment", "carfollowing", "--data", str(tmp_path / "none.csv"),
                        "--out", str(tmp_path / "d")], capsys)  # fmt: skip
    assert code == 2 and "no such data file" in err
    code, _, err = run(["experiment", "carfollowing", "--trials", "4", "--folds", "3",
                        "--out", str(tmp_path / "e")], capsys)  # fmt: skip
    assert code == 2 and "--trials (4) must be at most the --folds (3)" in err
    code, _, err = run(["experiment", "merge", "--trials", "1", "--out", str(tmp_path / "f")],
                       capsys)  # fmt: skip
    assert code == 2 and "--folds must be an integer >= 2" in err
    code, _, err = run(["experiment", "carfollowing", "--sampler", "hmc", "--out",
                        str(tmp_path / "g")], capsys)  # fmt: skip
    assert code == 2 and "--sampler must be 'policywalk' or 'nuts'; got 'hmc'" in err
    code, _, err = run(["experiment", "objectworld", "--prior", "gp", "--out",
                        str(tmp_path / "h")], capsys)  # fmt: skip
    assert code == 2 and "--prior: only for carfollowing and merge" in err


def test_trial_config_passes_the_sampler_and_prior():
    from birl.experiments.driving_trials import trial_config

    cfg = trial_config("carfollowing", sampler="nuts", prior="gp", num_samples=100)
    assert (cfg.birl.sampler, cfg.birl.prior, cfg.birl.num_samples) == ("nuts", "gp", 100)
    assert trial_config("merge").birl.sampler == "policywalk"


def test_cli_driving_sweep_with_failing_folds_exits_1(tmp_path, capsys):
    from birl.domains.carfollowing import read_pairs_file

    pairs = read_pairs_file()
    few = pairs.loc[pairs["pair_id"].isin(sorted(pairs["pair_id"].unique())[:2])]
    few.to_csv(tmp_path / "two.csv", index=False)
    code, out, err = run(["experiment", "carfollowing", "--data", str(tmp_path / "two.csv"),
                          "--trials", "3", "--samples", "40", "--workers", "0", "--no-progress",
                          "--out", str(tmp_path / "r")], capsys)  # fmt: skip
    assert code == 1, (out, err)
    assert "12 trial(s) failed" in out and "folds must be in [2, 2]" in err


# --------------------------------------------------------------------------- car following
@pytest.fixture(scope="module")
def cf_run(tmp_path_factory):
    """Fold 0 of a 3-fold cross-validation over 6 short shipped pairs, tiny chains."""
    out = tmp_path_factory.mktemp("cf") / "run"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the chains' NotConvergedWarning
        res = run_experiment("carfollowing", trials=1, methods="birl-boltzmann,birl-predictive,"
                             "idm,constant-speed", out=out, workers=0, progress=False,
                             domain_config=CF_CONFIG, root_seed=2)  # fmt: skip
    return out, res


@pytest.mark.slow
def test_carfollowing_trial_scores_every_method_including_idm(cf_run):
    out, res = cf_run
    assert res.ok and res.num_run == 4, res.failures
    r = res.results.set_index("method")
    assert set(r.index) == {"birl-boltzmann", "birl-predictive", "idm", "constant-speed"}
    for m in r.index:
        assert r.loc[m, "segments"] == 2 and r.loc[m, "fold"] == 0 and r.loc[m, "folds"] == 3
        assert np.isfinite(r.loc[m, "mean_rmse_gap_m"]) and r.loc[m, "median_rmse_gap_m"] >= 0
        assert np.isfinite(r.loc[m, "mean_rmse_speed_mps"])
        assert r.loc[m, "collisions"] in (0, 1, 2)
    assert r.loc["idm", "label"] == "IDM (calibrated on train)"
    assert pd.isna(r.loc["idm", "converged"])
    # 40 iterations cannot converge: the BIRL records say so, with R-hat and ESS
    assert not r.loc["birl-boltzmann", "converged"]
    rec = json.loads((out / "results" / "s1" / "birl-boltzmann" / "t0000.json").read_text())
    assert rec["warning"].startswith("NOT CONVERGED") and rec["diagnostics"]["num_samples"] == 40
    assert "rhat_max" in rec["diagnostics"] and rec["diagnostics"]["ess_bulk_min"] < 400
    assert len(rec["held_out"]) == 2 and len(rec["learned_reward"]) > 0
    assert {h["segment_id"] for h in rec["held_out"]} == set(rec["test_ids"])
    # every held-out pair is outside the fold's training pairs (the shared fit saw 4 pairs)
    assert rec["diagnostics"]["test_pairs"] == 2
    idm = json.loads((out / "results" / "s1" / "idm" / "t0000.json").read_text())
    assert idm["diagnostics"]["train_pairs"] == 4 and "T" in idm["diagnostics"]
    # resumed: nothing runs again
    again = run_experiment("carfollowing", trials=1, methods="birl-boltzmann,birl-predictive,"
                           "idm,constant-speed", out=out, workers=0, progress=False,
                           domain_config=CF_CONFIG, root_seed=2)  # fmt: skip
    assert again.num_run == 0 and again.num_skipped == 4
    assert len(RunFolder(out).failures()) == 0


@pytest.mark.slow
def test_carfollowing_trial_reruns_alone_with_the_sweeps_numbers(cf_run):
    out, res = cf_run
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        alone = run_trial(1, 0, "idm", root_seed=2, domain="carfollowing", config=CF_CONFIG)
    rec = json.loads((out / "results" / "s1" / "idm" / "t0000.json").read_text())
    assert alone.method == "idm" and alone.test_ids == rec["test_ids"]
    for k, v in alone.metrics.items():
        assert rec[k] == (None if isinstance(v, float) and np.isnan(v) else v), k


@pytest.mark.slow
def test_report_of_a_driving_run_is_a_per_method_summary(cf_run, tmp_path):
    out, _ = cf_run
    page = build_report(out, tmp_path / "report")
    assert page.name == "index.html" and "NOT" in page.read_text()
    s = pd.read_csv(tmp_path / "report" / "summary.csv").set_index("method")
    assert s.loc["idm", "trials"] == 1 and s.loc["idm", "segments"] == 2
    assert s.loc["birl-boltzmann", "converged share"] == 0.0
    assert np.isnan(s.loc["idm", "converged share"])
    assert "mean_rmse_gap_m (median over trials)" in s.columns
    with pytest.raises(ValueError, match="its report has no --with"):
        build_report(out, tmp_path / "r2", extra_runs=[out])


@pytest.mark.slow
def test_command_prints_the_per_method_table_on_resume(cf_run, capsys):
    from birl.experiments import experiment_command

    out, _ = cf_run
    code = experiment_command("carfollowing", trials=1, out=str(out), workers=0, progress=False,
                              methods="birl-boltzmann,birl-predictive,idm,constant-speed",
                              root_seed=2, domain_config=CF_CONFIG)  # fmt: skip
    printed = capsys.readouterr().out
    assert code == 0 and "(0 run now, 4 found finished)" in printed
    assert "| idm | 1 | 2 |" in printed and "converged share" in printed


# --------------------------------------------------------------------------- the merge
@pytest.mark.slow
def test_merge_trial_is_the_crossvalidation_fold():
    """Fold 1 of the sweep's merge trials gives the numbers of fold 1 of
    ``crossvalidate_highway`` with the same seed and settings."""
    from birl.domains.highway import shipped_simulation
    from birl.experiments.highway import crossvalidate_highway

    data = shipped_simulation()
    if data is None:
        pytest.skip("no simulated I-80 file is shipped under birl/data/i80_sim/")
    cfg = MergeTrialConfig(folds=2, max_scenarios=4, birl=MERGE_TINY)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        outs = DOMAINS["merge"].run(1, 1, ("birl-boltzmann", "birl-optimal", "idm"), 3, cfg)
        cv = crossvalidate_highway(data, folds=2, seed=3, birl=MERGE_TINY, max_scenarios=4)
    by = {o.method: o for o in outs}
    assert set(by) == {"birl-boltzmann", "birl-optimal", "idm"}
    fold = cv.metrics.loc[cv.metrics["fold"] == 1]
    assert by["idm"].test_ids == sorted(fold["scenario"].unique().tolist())
    for name, o in by.items():
        rows = fold.loc[fold["method"] == MERGE_METHODS[name]]
        assert o.metrics["scenarios"] == len(rows)
        assert o.metrics["mean_rmse_y_ft"] == pytest.approx(rows["rmse_y_ft"].mean(), rel=1e-12)
        assert o.metrics["median_rmse_y_ft"] == pytest.approx(rows["rmse_y_ft"].median(),
                                                              rel=1e-12)  # fmt: skip
        assert o.metrics["collisions"] == int(rows["collision"].sum())
    assert by["birl-optimal"].converged is False
    assert by["birl-optimal"].diagnostics["rhat_max"] == cv.folds.loc[1, "rhat_max"]
    assert by["idm"].converged is None and by["idm"].diagnostics["train_scenarios"] == 2
