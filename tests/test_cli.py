"""The ``birl`` command line: help texts, one-line errors with exit code 2, and ``report``."""

from __future__ import annotations

import re

import pytest

from birl.cli import main
from birl.experiments import run_experiment


def run(argv, capsys):
    """``(exit code, stdout, stderr)`` of ``birl ARGV`` in this process."""
    try:
        main(argv)
        code = 0
    except SystemExit as e:
        code = 0 if e.code is None else int(e.code)
    out = capsys.readouterr()
    return code, out.out, out.err


def test_help_lists_every_command(capsys):
    code, out, _ = run(["--help"], capsys)
    assert code == 0
    for name in ("demo", "experiment", "report", "simulate-i80", "ngsim", "highway"):
        assert name in out
    code, out, _ = run(["experiment", "--help"], capsys)
    assert code == 0 and "--settings" in out and "--scheduler" in out and "--methods" in out
    code, out, _ = run(["report", "--help"], capsys)
    assert code == 0 and "--with" in out


@pytest.mark.parametrize(
    "argv, message",
    [
        (["experiment", "mars", "--out", "{tmp}/a"], "unknown domain"),
        (["experiment", "objectworld", "--settings", "9", "--out", "{tmp}/b"], "setting"),
        (["experiment", "objectworld", "--methods", "magic", "--out", "{tmp}/c"], "magic"),
        (["report", "{tmp}/nowhere"], "does not exist"),
        (["ngsim", "extract", "{tmp}/missing.txt"], "no such file"),
        (["ngsim", "extract", "{tmp}/missing.txt", "--format", "xls"], "--format"),
    ],
)
def test_bad_arguments_give_one_line_and_exit_2(argv, message, tmp_path, capsys):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    code, out, err = run(argv, capsys)
    assert code == 2, (out, err)
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert message in lines[0]


def test_option_out_of_range_is_a_usage_error(capsys):
    code, _, err = run(["experiment", "objectworld", "--trials", "0"], capsys)
    assert code == 2 and "--trials" in err


def test_report_joins_runs(tmp_path, capsys):
    main_run, extra = tmp_path / "run", tmp_path / "extra"
    run_experiment(settings="1", trials=2, methods="zero", out=main_run, workers=0, progress=False)
    run_experiment(settings="1", trials=1, methods="prior", out=extra, workers=0, progress=False)
    code, out, _ = run(
        ["report", str(main_run), "--with", str(extra), "--out", str(tmp_path / "rep"),
         "--no-figures"],
        capsys,
    )  # fmt: skip
    assert code == 0 and "report written to" in out
    table = (tmp_path / "rep" / "ile-p1.md").read_text()
    assert table.splitlines()[0] == "| setting | zero | prior |"


def test_version(capsys):
    import birl

    code, out, _ = run(["--version"], capsys)
    assert code == 0 and out.strip() == f"birl {birl.__version__}"


def test_methods_help_lists_the_registered_methods(capsys):
    from birl.experiments.methods import available_methods

    code, out, _ = run(["experiment", "--help"], capsys)
    assert code == 0
    flat = " ".join(out.split()).replace("- ", "-")  # the help wraps lines at hyphens too
    for name in available_methods():
        assert name in flat, name
    assert "{registered methods}" not in out


@pytest.mark.parametrize(
    "argv",
    [
        [],
        ["demo"],
        ["experiment"],
        ["report"],
        ["simulate-i80"],
        ["ngsim", "extract"],
        ["highway", "fit"],
        ["carfollowing", "fit"],
    ],
    ids=lambda a: "-".join(a) or "birl",
)
def test_help_shows_plain_metavars(argv, capsys):
    code, out, _ = run([*argv, "--help"], capsys)
    assert code == 0
    assert not re.search(r"<[a-z]|\{[a-z]", out), out  # typer's "<int range>", "<bool>", "{domain}"
    assert "…" not in out, out  # nothing cut to fit a box


def test_help_names_arguments_in_capitals(capsys):
    _, out, _ = run(["experiment", "--help"], capsys)
    assert "Usage: birl experiment [OPTIONS] DOMAIN" in out
    assert "--trials N " in out and "--out FOLDER " in out


@pytest.mark.parametrize(
    "argv, flag",
    [
        (["demo", "--samples", "100", "--thinning", "30", "--out", "{tmp}/d"], "--samples"),
        (["experiment", "objectworld", "--methods", "zero", "--workers", "0",
          "--root-seed", "-1", "--out", "{tmp}/e"], "--root-seed"),
    ],
)  # fmt: skip
def test_errors_name_the_flag_as_typed(argv, flag, tmp_path, capsys):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    code, _, err = run(argv, capsys)
    assert code == 2, err
    (line,) = [line for line in err.splitlines() if line.strip()]
    assert line.startswith("error: ") and flag in line, line
    assert "num_samples" not in line and "root_seed" not in line, line


def test_sweep_without_dask_names_the_extra(tmp_path, capsys, monkeypatch):
    import birl

    real = birl.has_module
    monkeypatch.setattr(birl, "has_module", lambda name: name != "distributed" and real(name))
    argv = ["experiment", "objectworld", "--methods", "zero", "--trials", "1", "--settings", "1"]
    code, _, err = run([*argv, "--workers", "1", "--out", str(tmp_path / "a")], capsys)
    assert code == 2, err
    (line,) = [line for line in err.splitlines() if line.strip()]
    assert "pip install 'birl[experiments]'" in line and "--workers 0" in line, line
    code, out, err = run([*argv, "--workers", "0", "--no-progress", "--out", str(tmp_path / "b")],
                         capsys)  # fmt: skip
    assert code == 0, err
