"""Reliability of runs: exit codes, one writer per run folder, bad files named and recomputed,
an unreachable scheduler (issue 13, items 2, 3, 4 and 8)."""

from __future__ import annotations

import dataclasses
import gzip
import json
import os
import socket
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from birl import storage
from birl.cli import main
from birl.experiments import METHODS, RunFolder, TrialResult, build_report, run_experiment
from birl.experiments.folder import RunFolderError, RunFolderInUse, load_posterior
from birl.experiments.runner import SchedulerUnreachable, check_scheduler
from birl.storage import CorruptFileError, read_json, read_npz

ROOT = Path(__file__).resolve().parents[1]
NGSIM_GZ = ROOT / "birl" / "data" / "i80_sim" / "i80_sim_seed6_300s_lanes6-7.txt.gz"
FAST = dict(settings="1", workers=0, progress=False)


def cli(argv, capsys):
    """``(exit code, stdout, stderr)`` of ``birl ARGV`` in this process."""
    try:
        main([str(a) for a in argv])
        code = 0
    except SystemExit as e:
        code = 0 if e.code is None else int(e.code)
    out = capsys.readouterr()
    return code, out.out, out.err


def _error_lines(err: str) -> list[str]:
    return [line for line in err.splitlines() if line.startswith("error: ")]


@pytest.fixture
def posterior_method(monkeypatch):
    """``zero`` replaced by a cheap method with (2 chains, 6 draws, S) of draws (S = 16)."""
    spec = METHODS["zero"]

    def fake(world, demos, rng_key, config):
        draws = np.random.default_rng(0).uniform(-1, 1, (2, 6, world.problem.num_states))
        stats = {"lp": np.zeros((2, 6)), "accept_prob": np.full((2, 6), 0.5)}
        return TrialResult(
            method="zero",
            reward=draws.mean((0, 1)),
            wall_time=0.0,
            posterior=draws,
            sample_stats=stats,
        )

    monkeypatch.setitem(METHODS, "zero", dataclasses.replace(spec, run=fake))
    return "zero"


# --------------------------------------------------------------------------- exit codes
def test_cli_exits_1_with_the_count_and_first_error_when_trials_fail(tmp_path, monkeypatch, capsys):
    def broken(world, demos, rng_key, config):
        raise RuntimeError("solver diverged")

    monkeypatch.setitem(METHODS, "zero", dataclasses.replace(METHODS["zero"], run=broken))
    argv = ["experiment", "objectworld", "--settings", "1", "--trials", "2", "--methods",
            "zero,prior", "--workers", "0", "--no-progress", "--out", tmp_path / "run"]  # fmt: skip
    code, out, err = cli(argv, capsys)
    assert code == 1, (out, err)
    [line] = _error_lines(err)
    assert "2 of 4 trials failed" in line and "RuntimeError: solver diverged" in line
    assert "setting 1 trial 0 zero" in line


def test_cli_exits_0_when_every_trial_finished(tmp_path, capsys):
    argv = ["experiment", "objectworld", "--settings", "1", "--trials", "1", "--methods",
            "zero", "--workers", "0", "--no-progress", "--out", tmp_path / "run"]  # fmt: skip
    code, out, err = cli(argv, capsys)
    assert code == 0 and "1 trials finished" in out and not _error_lines(err)


def test_cli_keeps_the_exit_code_of_a_command(monkeypatch, capsys):
    import birl.experiments as experiments

    monkeypatch.setattr(experiments, "experiment_command", lambda **kw: 3)
    code, _, _ = cli(["experiment", "objectworld", "--settings", "1"], capsys)
    assert code == 3


def test_unexpected_exceptions_keep_their_traceback(monkeypatch, capsys):
    """A TypeError from a library (a bug) is not turned into a one-line usage error."""
    import birl.experiments as experiments

    def buggy(**kwargs):
        return np.zeros(2) + "a"  # numpy raises, not a check of birl's

    monkeypatch.setattr(experiments, "experiment_command", buggy)
    with pytest.raises(TypeError):
        main(["experiment", "objectworld", "--settings", "1"])


def test_debug_prints_the_traceback_of_an_expected_error(tmp_path, capsys):
    code, _, err = cli(["--debug", "ngsim", "extract", tmp_path], capsys)
    assert code == 2 and "Traceback (most recent call last)" in err
    assert _error_lines(err) == [f"error: {tmp_path} is a folder; expected a file"]


# --------------------------------------------------------------------------- one writer
def test_second_sweep_on_a_locked_folder_is_refused_with_the_holder(tmp_path, capsys):
    out = tmp_path / "run"
    run_experiment(trials=1, methods="zero", out=out, **FAST)
    with RunFolder(out).lock():
        holder = json.loads((out / ".lock").read_text())
        assert holder["pid"] == os.getpid() and holder["started"]
        with pytest.raises(RunFolderInUse, match=rf"in use by another sweep \(pid {os.getpid()}"):
            run_experiment(trials=1, methods="zero", out=out, **FAST)
        argv = ["experiment", "objectworld", "--settings", "1", "--trials", "1", "--methods",
                "zero", "--workers", "0", "--no-progress", "--out", out]  # fmt: skip
        code, _, err = cli(argv, capsys)
        [line] = _error_lines(err)
        assert code == 2 and f"pid {os.getpid()}" in line and holder["started"] in line
    # released: the lock file names no holder, and the sweep resumes
    assert (out / ".lock").read_text() == ""
    again = run_experiment(trials=1, methods="zero", out=out, **FAST)
    assert again.ok and again.num_skipped == 1


def test_lock_held_by_another_process(tmp_path):
    """A real second process: flock is per open file, and the refused sweep names its pid."""
    out = tmp_path / "run"
    run_experiment(trials=1, methods="zero", out=out, **FAST)
    script = (
        "import fcntl, json, os, sys, time\n"
        f"fd = os.open({str(out / '.lock')!r}, os.O_RDWR)\n"
        "fcntl.flock(fd, fcntl.LOCK_EX)\n"
        "os.write(fd, json.dumps({'pid': os.getpid(), 'host': 'h', 'started': 'T0'}).encode())\n"
        "print('locked', flush=True)\n"
        "time.sleep(60)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "locked"
        with pytest.raises(RunFolderInUse, match=rf"pid {proc.pid} on h, started T0"):
            run_experiment(trials=1, methods="zero", out=out, **FAST)
    finally:
        proc.kill()
        proc.wait()
    assert run_experiment(trials=1, methods="zero", out=out, **FAST).ok  # killed: released


def test_a_starting_sweep_leaves_live_writers_temporaries_alone(tmp_path):
    out = tmp_path / "run"
    run_experiment(trials=1, methods="zero", out=out, **FAST)
    folder = out / "results" / "s1" / "zero"
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)  # fmt: skip
    host = storage._HOST
    live = folder / f".t0000.json.tmp-{host}_{os.getpid()}_abc"  # this (live) process
    other_live = folder / f".t0000.json.tmp-{host}_1_abc"  # pid 1 always runs
    gone = folder / f".t0000.json.tmp-{host}_{int(dead.stdout)}_abc"
    elsewhere = folder / ".t0000.json.tmp-otherhost_12_abc"
    legacy = folder / ".t0000.json.tmp-x1y2z3"  # before per-writer names
    for p in (live, other_live, gone, elsewhere, legacy):
        p.write_text("{")
    assert storage.temporary_writer(gone) == (host, int(dead.stdout))
    again = run_experiment(trials=1, methods="zero", out=out, **FAST)
    assert again.ok and again.num_skipped == 1
    assert live.exists() and other_live.exists() and elsewhere.exists()
    assert not gone.exists() and not legacy.exists()


def test_temporary_files_name_their_writer(tmp_path):
    seen = []

    def write(tmp):
        seen.append(Path(tmp).name)
        Path(tmp).write_text("x")

    storage.atomic_write(tmp_path / "a.txt", write)
    assert storage.temporary_writer(seen[0]) == (storage._HOST, os.getpid())


def test_run_folder_under_a_file_is_refused(tmp_path):
    (tmp_path / "f").write_text("x")
    with pytest.raises(RunFolderError, match="is under .*, which is a file"):
        run_experiment(trials=1, methods="zero", out=tmp_path / "f" / "run", **FAST)
    with pytest.raises(RunFolderError, match="it is a file"):
        run_experiment(trials=1, methods="zero", out=tmp_path / "f", **FAST)


# --------------------------------------------------------------------------- bad files
def test_bad_posteriors_and_records_are_reported_and_recomputed(tmp_path, posterior_method):
    out = tmp_path / "run"
    first = run_experiment(trials=4, methods="zero", out=out, **FAST)
    assert first.ok and first.results["posterior"].notna().all()
    folder = RunFolder(out)
    truncated = folder.posterior_path(1, 0, "zero")
    truncated.write_bytes(truncated.read_bytes()[:2000])
    missing = folder.posterior_path(1, 1, "zero")
    missing.unlink()
    empty = folder.result_path(1, 2, "zero")
    empty.write_text("")
    half = folder.result_path(1, 3, "zero")
    half.write_text(half.read_text()[:40])
    with pytest.warns(RuntimeWarning) as caught:
        again = run_experiment(trials=4, methods="zero", out=out, **FAST)
    messages = "\n".join(str(w.message) for w in caught)
    for path in (truncated, missing, empty, half):
        assert repr(str(path)) in messages, messages
    assert "truncated file" in messages and "is empty" in messages and "not valid JSON" in messages
    assert again.ok and again.num_run == 4 and again.num_skipped == 0
    assert sorted(again.recomputed) == sorted(map(str, (truncated, missing, empty, half)))
    assert (truncated.parent / "t0000.nc.corrupt").exists()
    assert (empty.parent / "t0002.json.corrupt").exists()
    for t in range(4):
        assert load_posterior(folder.posterior_path(1, t, "zero")).shape == (2, 6, 16)
    done, bad = folder.verify()
    assert len(done) == 4 and not bad
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # nothing left to report
        assert run_experiment(trials=4, methods="zero", out=out, **FAST).num_skipped == 4


def test_posterior_of_the_wrong_shape_is_recomputed(tmp_path, posterior_method):
    out = tmp_path / "run"
    run_experiment(trials=1, methods="zero", out=out, **FAST)
    record = RunFolder(out).result_path(1, 0, "zero")
    row = read_json(record)
    row["mcmc"]["draws"] = 7
    record.write_text(json.dumps(row))
    with pytest.warns(RuntimeWarning, match=r"shape \(2, 6, 16\); expected \(2, 7, 16\)"):
        assert run_experiment(trials=1, methods="zero", out=out, **FAST).num_run == 1


def test_resume_warning_is_one_line_on_the_command_line(tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["experiment", "objectworld", "--settings", "1", "--trials", "1", "--methods",
            "zero", "--workers", "0", "--no-progress", "--out", out]  # fmt: skip
    assert cli(argv, capsys)[0] == 0
    record = RunFolder(out).result_path(1, 0, "zero")
    record.write_text("")
    code, out_text, err = cli(argv, capsys)
    assert code == 0 and "1 bad file(s) found on resume" in out_text
    [line] = [line for line in err.splitlines() if line.startswith("warning: ")]
    assert str(record) in line and "the trial runs again" in line


def test_report_on_a_corrupt_posterior_names_the_file(tmp_path, posterior_method, capsys):
    out = tmp_path / "run"
    run_experiment(trials=1, methods="zero", out=out, **FAST)
    nc = RunFolder(out).posterior_path(1, 0, "zero")
    nc.write_bytes(nc.read_bytes()[:1000])
    with pytest.raises(CorruptFileError, match="t0000.nc.*truncated file"):
        build_report(out, tmp_path / "rep", figures=False)
    code, _, err = cli(["report", out, "--out", tmp_path / "rep", "--no-figures"], capsys)
    [line] = _error_lines(err)
    assert code == 1 and str(nc) in line and "Traceback" not in err


@pytest.mark.parametrize("content", ["", "{", "[1, 2]"])
def test_corrupt_manifest_is_named(tmp_path, content, capsys):
    out = tmp_path / "run"
    run_experiment(trials=1, methods="zero", out=out, **FAST)
    (out / "manifest.json").write_text(content)
    with pytest.raises(CorruptFileError, match="manifest.json"):
        run_experiment(trials=1, methods="zero", out=out, **FAST)
    code, _, err = cli(["report", out, "--no-figures"], capsys)
    [line] = _error_lines(err)
    assert code == 1 and str(out / "manifest.json") in line


def test_corrupt_failure_record_is_skipped_with_a_warning(tmp_path):
    out = tmp_path / "run"
    run_experiment(trials=1, methods="zero", out=out, **FAST)
    bad = RunFolder(out).failure_path(1, 0, "prior")
    bad.parent.mkdir(parents=True)
    bad.write_text("{")
    with pytest.warns(RuntimeWarning, match="unreadable failure record"):
        assert RunFolder(out).failures() == []


def test_json_and_npz_readers_name_the_file(tmp_path):
    path = tmp_path / "a.json"
    path.write_text('{"a": ')
    with pytest.raises(CorruptFileError, match=r"a\.json.*not valid JSON"):
        read_json(path)
    path.write_bytes(b"\xff\xfe")
    with pytest.raises(CorruptFileError, match="a.json"):
        read_json(path)
    npz = tmp_path / "c.npz"
    storage.atomic_write_npz(npz, {"a": np.arange(1000)})
    np.testing.assert_array_equal(read_npz(npz)["a"], np.arange(1000))
    data = npz.read_bytes()
    for cut in (0, 10, len(data) // 2, len(data) - 10):
        npz.write_bytes(data[:cut])
        with pytest.raises(CorruptFileError, match=r"c\.npz.*not a readable \.npz"):
            read_npz(npz)
    with pytest.raises(IsADirectoryError):
        read_npz(tmp_path)


# --------------------------------------------------------------------------- ngsim extract
@pytest.fixture
def truncated_gz(tmp_path) -> Path:
    with gzip.open(NGSIM_GZ, "rb") as fh:
        head = fh.read(200_000)
    path = tmp_path / "cut.txt.gz"
    path.write_bytes(gzip.compress(head)[:30_000])
    return path


def test_ngsim_extract_on_a_truncated_gz_is_one_line_exit_1(truncated_gz, tmp_path, capsys):
    code, _, err = cli(["ngsim", "extract", truncated_gz, "--out", tmp_path / "o"], capsys)
    assert code == 1, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and str(truncated_gz) in lines[0]
    assert "aborted" not in err


def test_ngsim_extract_paths_of_the_wrong_kind(tmp_path, capsys):
    regular = tmp_path / "file"
    regular.write_text("x")
    code, _, err = cli(["ngsim", "extract", tmp_path], capsys)
    assert code == 2 and _error_lines(err) == [f"error: {tmp_path} is a folder; expected a file"]
    for out, what in ((regular / "sub", f"is under {regular}, a file"), (regular, "is a file")):
        code, _, err = cli(["ngsim", "extract", NGSIM_GZ, "--out", out], capsys)
        [line] = _error_lines(err)
        assert code == 2 and what in line and "Traceback" not in err


# --------------------------------------------------------------------------- scheduler
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_dead_scheduler_is_one_line_after_the_timeout(tmp_path, capsys):
    address = f"tcp://127.0.0.1:{_free_port()}"
    argv = ["experiment", "objectworld", "--settings", "1", "--trials", "1", "--methods",
            "zero", "--scheduler", address, "--scheduler-timeout", "0.5", "--out",
            tmp_path / "run"]  # fmt: skip
    start = time.perf_counter()
    code, _, err = cli(argv, capsys)
    assert time.perf_counter() - start < 5
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1 and address in lines[0], err
    assert not (tmp_path / "run").exists()  # refused before the folder was touched
    with pytest.raises(SchedulerUnreachable, match="cannot read the scheduler address"):
        check_scheduler("no-port-here")
    with pytest.raises(ValueError, match="scheduler_timeout must be a number of seconds > 0"):
        run_experiment(trials=1, methods="zero", out=tmp_path / "x", scheduler_timeout=0, **FAST)


def test_silent_or_foreign_server_is_not_taken_for_a_scheduler(tmp_path):
    """Something accepts the connection but never answers (``distributed.Client`` would wait
    forever), or answers garbage: a clear error within the timeout."""
    with socket.socket() as silent, socket.socket() as chatty:
        for s in (silent, chatty):
            s.bind(("127.0.0.1", 0))
            s.listen(8)

        def serve():  # the probe connects twice: a socket, then a Dask comm
            for _ in range(2):
                conn, _ = chatty.accept()
                with conn:
                    conn.sendall(b"HTTP/1.0 200 OK\r\n\r\nhello" * 8)

        threading.Thread(target=serve, daemon=True).start()
        address = f"tcp://127.0.0.1:{silent.getsockname()[1]}"
        start = time.perf_counter()
        with pytest.raises(SchedulerUnreachable, match=f"at '{address}' within 0.5 s"):
            run_experiment(trials=1, methods="zero", out=tmp_path / "run", scheduler=address,
                           scheduler_timeout=0.5, settings="1", progress=False)  # fmt: skip
        assert time.perf_counter() - start < 5 and not (tmp_path / "run").exists()
        address = f"tcp://127.0.0.1:{chatty.getsockname()[1]}"
        with pytest.raises(SchedulerUnreachable, match="does not answer as a Dask scheduler"):
            check_scheduler(address, 2.0)


def test_a_live_scheduler_runs_the_sweep(tmp_path):
    from distributed import LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, protocol="tcp",
                      dashboard_address=None) as cluster:  # fmt: skip
        check_scheduler(cluster.scheduler_address, 2.0)
        result = run_experiment(trials=1, methods="zero", out=tmp_path / "run", settings="1",
                                scheduler=cluster.scheduler_address, progress=False)  # fmt: skip
    assert result.ok and result.num_run == 1
