"""Experiments: seeds, methods, the resumable sweep (in-process and on Dask), the report."""

import dataclasses
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import jax
import numpy as np
import pandas as pd
import pytest

from birl.experiments import (
    METHODS,
    BIRLConfig,
    RunFolder,
    TrialResult,
    build_report,
    experiment_command,
    get_method,
    parse_methods,
    parse_settings,
    run_experiment,
    run_trial,
    trial_seeds,
)
from birl.experiments import methods as methods_module

ROOT = Path(__file__).resolve().parents[1]
METRIC_COLUMNS = ["setting", "trial", "method", "world_seed", "ile_p1", "ile_p2", "ile_inf", "evd"]


# --------------------------------------------------------------------------- parsing
def test_settings_and_methods_are_parsed():
    assert parse_settings("1-5") == (1, 2, 3, 4, 5)
    assert parse_settings("1,3,5") == (1, 3, 5)
    assert parse_settings("1-2, 4") == (1, 2, 4)
    assert parse_settings(3) == (3,)
    assert parse_settings([2, 2, 1]) == (2, 1)
    with pytest.raises(ValueError, match="cannot read settings 'a-b'"):
        parse_settings("a-b")
    with pytest.raises(ValueError, match=r"settings \[0, 6\] not available for 'objectworld'"):
        parse_settings("0,1,6")
    assert parse_methods("birl-exact, zero") == ("birl-exact", "zero")
    with pytest.raises(ValueError, match="unknown method 'foo'; available methods: birl-exact"):
        parse_methods("zero,foo")


def test_unavailable_method_names_the_reason(monkeypatch):
    monkeypatch.setitem(methods_module.UNAVAILABLE, "birl-x", "torch is missing")
    with pytest.raises(ValueError, match="'birl-x' is not available in this installation: torch"):
        get_method("birl-x")


# --------------------------------------------------------------------------- seeds, trials
def test_trial_seeds_follow_the_documented_derivation():
    a = trial_seeds(0, 2, 5, "birl-exact")
    b = trial_seeds(0, 2, 5, "gpirl")
    expected = np.random.SeedSequence(0, spawn_key=(2, 5, 0)).generate_state(1, np.uint32)[0]
    assert a.world_seed == b.world_seed == int(expected)
    data = jax.random.key_data
    np.testing.assert_array_equal(data(a.demo_key), data(b.demo_key))
    assert not np.array_equal(data(a.method_key), data(b.method_key))
    c = trial_seeds(0, 2, 6, "birl-exact")
    assert c.world_seed != a.world_seed
    assert trial_seeds(1, 2, 5, "birl-exact").world_seed != a.world_seed
    with pytest.raises(ValueError, match="trial must be an integer >= 0; got -1"):
        trial_seeds(0, 1, -1, "zero")


def test_run_trial_is_reproducible_and_scores_under_the_true_reward():
    a = run_trial(2, 1, "prior", root_seed=3)
    b = run_trial(2, 1, "prior", root_seed=3)
    np.testing.assert_array_equal(a.result.reward, b.result.reward)
    assert a.metrics == b.metrics
    assert a.world_seed == trial_seeds(3, 2, 1, "prior").world_seed
    assert np.all(np.abs(a.result.reward) <= 1.0) and a.result.reward.shape == (25,)
    zero = run_trial(2, 1, "zero", root_seed=3)
    assert zero.world_seed == a.world_seed
    np.testing.assert_array_equal(zero.true_reward, a.true_reward)
    np.testing.assert_array_equal(zero.demos.actions, a.demos.actions)
    assert zero.metrics["ile_p1"] >= zero.metrics["ile_p2"] >= zero.metrics["ile_inf"] >= 0
    assert json.loads(json.dumps(zero.row()))["learned_reward"] == [0.0] * 25


def test_method_registry_and_trial_result_validation():
    assert {"birl-exact", "gpirl", "maxent", "zero", "prior"} <= set(METHODS)
    cfg = get_method("birl-exact").config
    assert (cfg.prior, cfg.r_max, cfg.step_size, cfg.num_chains) == ("uniform", 1.0, 0.1, 2)
    with pytest.raises(TypeError, match="method 'maxent' takes a MaxEntMethodConfig; got BIRL"):
        get_method("maxent")(None, None, None, BIRLConfig())
    with pytest.raises(ValueError, match=r"must be a finite array of shape \(S,\)"):
        TrialResult(method="m", reward=np.array([0.0, np.nan]), wall_time=0.0)
    with pytest.raises(ValueError, match=r"posterior draws must have shape \(chain, draw, S\)"):
        TrialResult(method="m", reward=np.zeros(3), wall_time=0.0, posterior=np.zeros((2, 3)))
    with pytest.raises(ValueError, match=r"must have shape \(chain, draw\) = \(1, 4\)"):
        TrialResult(
            method="m",
            reward=np.zeros(3),
            wall_time=0.0,
            posterior=np.zeros((1, 4, 3)),
            sample_stats={"lp": np.zeros(4)},
        )
    with pytest.raises(ValueError, match="num_samples \\(10\\) must be a multiple of thinning"):
        BIRLConfig(num_samples=10, thinning=3)


# --------------------------------------------------------------------------- the sweep
def test_sweep_writes_each_trial_once_and_resumes(tmp_path):
    out = tmp_path / "run"
    first = run_experiment(
        settings="1-2", trials=2, methods="zero,prior", out=out, workers=0, progress=False
    )
    assert first.ok and first.num_run == 8 and first.num_skipped == 0
    assert len(first.results) == 8
    assert set(first.results["method"]) == {"zero", "prior"}
    folder = RunFolder(out)
    assert len(folder.finished()) == 8
    assert (out / "results.parquet").exists() and (out / "manifest.json").exists()
    stray = out / "results" / "s1" / "zero" / ".t0000.json.tmp-x1y2"
    stray.write_text("{")  # a writer killed mid-write
    again = run_experiment(
        settings="1-2", trials=2, methods="zero,prior", out=out, workers=0, progress=False
    )
    assert again.num_run == 0 and again.num_skipped == 8 and not stray.exists()
    pd.testing.assert_frame_equal(
        first.results[METRIC_COLUMNS], again.results[METRIC_COLUMNS], check_exact=True
    )
    with pytest.raises(ValueError, match=r"different configuration \(trials: folder 2, now 3\)"):
        run_experiment(settings="1-2", trials=3, methods="zero,prior", out=out, workers=0)
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("x")
    with pytest.raises(ValueError, match="is not empty and has no manifest.json"):
        run_experiment(settings="1", trials=1, methods="zero", out=other, workers=0)


def test_failures_are_recorded_reported_and_retried(tmp_path, monkeypatch, capsys):
    out = tmp_path / "run"

    def broken(world, demos, rng_key, config):
        raise RuntimeError("solver diverged")

    spec = METHODS["zero"]
    monkeypatch.setitem(METHODS, "zero", dataclasses.replace(spec, run=broken))
    code = experiment_command(
        settings="1", trials=2, methods="zero,prior", out=str(out), workers=0, progress=False
    )
    assert code == 1
    printed = capsys.readouterr().out
    assert "2 trial(s) failed" in printed and "RuntimeError: solver diverged" in printed
    record = json.loads((out / "failures" / "s1" / "zero" / "t0001.json").read_text())
    assert "raise RuntimeError" in record["traceback"]
    monkeypatch.setitem(METHODS, "zero", spec)
    code = experiment_command(
        settings="1", trials=2, methods="zero,prior", out=str(out), workers=0, progress=False
    )
    assert code == 0
    assert not list((out / "failures").glob("s*/*/*.json"))
    assert len(RunFolder(out).finished()) == 4


def _count_records(out: Path) -> int:
    return len([p for p in (out / "results").glob("s*/*/t*.json")]) if out.exists() else 0


def test_killed_sweep_resumes_to_the_uninterrupted_table(tmp_path):
    """SIGKILL a sweep mid-way, resume it: every trial once, the same table as in one go."""
    killed, whole = tmp_path / "killed", tmp_path / "whole"
    kwargs = dict(settings="1-2", trials=2, methods="zero,maxent,prior", workers=0)
    script = textwrap.dedent(
        f"""
        from birl.experiments import run_experiment
        if __name__ == "__main__":
            run_experiment(out={str(killed)!r}, progress=False, **{kwargs!r})
        """
    )
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=ROOT, env=env)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            if _count_records(killed) >= 3:
                proc.send_signal(signal.SIGKILL)
                break
            time.sleep(0.05)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    done_at_kill = _count_records(killed)
    assert 3 <= done_at_kill < 12

    resumed = run_experiment(out=killed, progress=False, **kwargs)
    assert resumed.ok and resumed.num_skipped == done_at_kill
    assert resumed.num_run == 12 - done_at_kill
    uninterrupted = run_experiment(out=whole, progress=False, **kwargs)
    assert _count_records(killed) == 12 and len(RunFolder(killed).finished()) == 12
    assert not resumed.results.duplicated(["setting", "trial", "method"]).any()
    pd.testing.assert_frame_equal(
        resumed.results[METRIC_COLUMNS],
        uninterrupted.results[METRIC_COLUMNS],
        check_exact=True,
    )
    pd.testing.assert_frame_equal(resumed.table("ile_p2"), uninterrupted.table("ile_p2"))


@pytest.mark.slow
def test_dask_cluster_gives_the_in_process_results(tmp_path):
    kwargs = dict(settings="1-2", trials=2, methods="zero,prior", progress=False)
    local = run_experiment(out=tmp_path / "local", workers=0, **kwargs)
    dask = run_experiment(out=tmp_path / "dask", workers=2, **kwargs)
    assert dask.ok and dask.num_run == 8
    pd.testing.assert_frame_equal(
        local.results[METRIC_COLUMNS], dask.results[METRIC_COLUMNS], check_exact=True
    )
    session = next((tmp_path / "dask" / "sessions").glob("*.json"))
    assert json.loads(session.read_text())["workers"] == 2


def test_report_of_a_small_run(tmp_path):
    out = tmp_path / "run"
    tiny = BIRLConfig(num_warmup=20, num_samples=40, thinning=2)
    result = run_experiment(
        settings="1",
        trials=2,
        methods="birl-exact,zero",
        out=out,
        workers=0,
        progress=False,
        method_configs={"birl-exact": tiny},
    )
    assert result.ok
    row = result.results.query("method == 'birl-exact' and trial == 0").iloc[0]
    assert row["posterior"] == "posteriors/s1/birl-exact/t0000.nc"
    assert row["mcmc_chains"] == 2 and row["mcmc_draws"] == 20
    page = build_report(out)
    report = out / "report"
    assert page == report / "index.html"
    for name in (
        "ile-p1.csv",
        "ile-p1.md",
        "ile-p1.tex",
        "ile-p2.md",
        "evd.tex",
        "table61.md",
        "table61.tex",
        "trials.csv",
        "runtime-per-trial.csv",
        "mcmc-diagnostics-trial-0.csv",
        "mcmc-diagnostics-all-trials.csv",
        "fig-s1-birl-exact.png",
        "trace-s1-birl-exact.png",
    ):
        assert (report / name).is_file(), name
    html = page.read_text()
    assert "fig-s1-birl-exact.png" in html and "Fig. 6.1." in html
    md = (report / "ile-p1.md").read_text()
    assert md.splitlines()[0] == "| setting | birl-exact | zero |"
    assert "over 2 trials" in md
    long = pd.read_csv(report / "ile-p1.csv")
    assert set(long["method"]) == {"birl-exact", "zero"} and set(long["n"]) == {2}
    with pytest.raises(FileNotFoundError, match="has no manifest.json"):
        build_report(tmp_path / "nowhere")

    # Another method run separately on fewer trials joins the tables.
    extra = tmp_path / "extra"
    run_experiment(settings="1", trials=1, methods="prior", out=extra, workers=0, progress=False)
    build_report(out, tmp_path / "both", extra_runs=[extra], figures=False)
    both = pd.read_csv(tmp_path / "both" / "ile-p1.csv")
    assert dict(zip(both["method"], both["n"])) == {"birl-exact": 2, "zero": 2, "prior": 1}
    assert "over 1–2 trials" in (tmp_path / "both" / "ile-p1.md").read_text()
    with pytest.raises(
        ValueError, match="setting 1 trial 0 birl-exact is in more than one of the runs"
    ):
        build_report(out, tmp_path / "dup", extra_runs=[out], figures=False)
    seeded = tmp_path / "seeded"
    run_experiment(settings="1", trials=1, methods="prior", out=seeded, root_seed=1, workers=0)
    with pytest.raises(ValueError, match="has root_seed 1 but"):
        build_report(out, tmp_path / "bad", extra_runs=[seeded], figures=False)


# --------------------------------------------------------------------------- committed table
# The methods the committed table was built with; the methods registered since (the
# converging PolicyWalk, NUTS) have no committed column yet (README).
TABLE61_METHODS = ("birl-exact", "birl-gp", "birl-trpo", "gpirl", "maxent", "zero", "prior")


def test_committed_table61_has_every_method_on_every_setting_times_100_trials():
    """``reports/table61/trials.csv`` (README): 5 settings × 100 trials × every method it was
    built with, each trial once, finite metrics, and each world the one its seed gives."""
    trials = pd.read_csv(ROOT / "reports" / "table61" / "trials.csv")
    index = list(zip(trials["setting"], trials["trial"], trials["method"], strict=True))
    assert set(TABLE61_METHODS) <= set(METHODS)
    expected = {(s, t, m) for s in range(1, 6) for t in range(100) for m in TABLE61_METHODS}
    assert len(index) == len(expected) and set(index) == expected
    assert np.isfinite(trials[["ile_p1", "ile_p2", "ile_inf", "evd"]].to_numpy()).all()
    for row in trials.drop_duplicates(["setting", "trial"]).itertuples():
        seeds = trial_seeds(int(row.root_seed), int(row.setting), int(row.trial), row.method)
        assert seeds.world_seed == row.world_seed
    # one world per (setting, trial), whichever run folder the method came from
    assert (trials.groupby(["setting", "trial"])["world_seed"].nunique() == 1).all()


def test_the_fold_signature_covers_the_package_sources(monkeypatch):
    """A fold fitted by other code (another source digest) has another signature."""
    import pandas as pd

    from birl.experiments import carfollowing_resume as cr

    df = pd.DataFrame({"pair_id": [1, 1], "gap_m": [10.0, 9.5]})
    job = dict(train=df, test=df, seed=0)
    a = cr.job_signature(job, "f/1")
    assert len(cr.source_digest()) == 64
    monkeypatch.setattr(cr, "source_digest", lambda: "0" * 64)
    assert cr.job_signature(job, "f/1") != a
