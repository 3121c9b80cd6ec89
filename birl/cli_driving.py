"""The ``birl ngsim``, ``birl highway`` and ``birl carfollowing`` commands (driving data and fits).

Registered on the sub-commands of :data:`birl.cli.app` when :mod:`birl.cli` is imported; the
exit status and error rules are those of :mod:`birl.cli`.
"""

from __future__ import annotations

import zlib
from pathlib import Path

import typer

from birl.cli import (
    InputError,
    UsageError,
    _check_input_file,
    _check_output_folder,
    _flags,
    _read_error,
    cf_app,
    highway_app,
    ngsim_app,
)

_SMOOTH_HELP = (
    "smooth speeds and accelerations (--smooth) or read them as they are (--no-smooth); "
    "default: not for a file written by `birl simulate-i80` (SUMO's kinematics are exact), "
    "yes for measured NGSIM (noisy positions)"
)


@ngsim_app.command("extract")
def ngsim_extract(
    path: Path = typer.Argument(
        ..., metavar="FILE", help="NGSIM file (18-column text or 25-column CSV, .gz ok)"
    ),
    out: Path = typer.Option(Path("abc"), metavar="FOLDER", help="output folder"),
    fmt: str = typer.Option("parquet", "--format", metavar="FORMAT", help="parquet or csv"),
    strict: bool = typer.Option(True, help="stop at the first malformed row (else skip, count)"),
    location: str = typer.Option(
        None, metavar="NAME", help="CSV export: keep this location, e.g. 'i-80'"
    ),
    smooth: bool | None = typer.Option(None, "--smooth/--no-smooth", help=_SMOOTH_HELP),
):
    """Extract A–B–C on-ramp merge scenarios (and the risk-prone verdicts) from NGSIM data."""
    from birl.domains.highway_extract import read_scenarios

    if fmt not in ("parquet", "csv"):
        raise UsageError(f"--format must be 'parquet' or 'csv'; got {fmt!r}")
    _check_input_file(path)
    _check_output_folder(out)
    try:
        scen = read_scenarios(path, smooth=smooth, strict=strict, location=location)
    except (EOFError, OSError, zlib.error, ValueError) as err:  # truncated, damaged, malformed
        raise _read_error(path, err) from err
    paths = scen.to_parquet(out) if fmt == "parquet" else scen.to_csv(out)
    n_all, n_risk = len(scen.scenarios), len(scen.risk_prone.scenarios)
    smoothed = "smoothed" if scen.scenarios.attrs["smoothed"][path.name] else "not smoothed"
    print(
        f"{n_all} merge scenarios, {n_risk} risk-prone ({smoothed}); "
        f"wrote {', '.join(map(str, paths.values()))}"
    )


@highway_app.command("fit")
def highway_fit(
    path: list[Path] = typer.Option(
        None,
        metavar="FILE",
        help="NGSIM file or a folder of them; repeat to pool several (default: the shipped "
        "simulated I-80 file)",
    ),
    out: Path = typer.Option(Path("runs/highway"), metavar="FOLDER", help="output folder"),
    folds: int = typer.Option(5, min=2, metavar="K", help="folds of scenarios"),
    max_scenarios: int = typer.Option(
        None, min=2, metavar="N", help="use only the N longest risk-prone scenarios"
    ),
    seed: int = typer.Option(0, metavar="SEED", help="fold, transition, chain and IDM seed"),
    samples: int = typer.Option(
        1000,
        min=4,
        metavar="N",
        help="iterations per chain of the first round (the chains are extended, doubling, "
        "until R-hat <= 1.05 and bulk ESS >= 400, or --max-samples)",
    ),
    max_samples: int = typer.Option(
        None, min=4, metavar="N", help="cap on the iterations per chain (default 4 × --samples)"
    ),
    warmup: int = typer.Option(200, min=0, metavar="N", help="warm-up iterations per chain"),
    chains: int = typer.Option(4, min=2, metavar="N", help="chains per fold"),
    sampler: str = typer.Option(
        "nuts",
        metavar="NAME",
        help="nuts (default): NUTS under the GP prior with the Laplace mass (--nuts-warmup, "
        "--nuts-samples, extended until converged or --nuts-max-samples; about 20 minutes a "
        "fold of 76 training scenarios on 2 cores; it converges); policywalk: PolicyWalk under "
        "the uniform prior (--warmup, --samples, --max-samples; minutes, and it does not "
        "converge on 625 states)",
    ),
    nuts_warmup: int = typer.Option(150, min=0, metavar="N", help="NUTS warm-up per chain"),
    nuts_samples: int = typer.Option(400, min=4, metavar="N", help="NUTS draws per chain"),
    nuts_max_samples: int = typer.Option(
        None,
        min=4,
        metavar="N",
        help="cap on the NUTS draws per chain (default 8 × --nuts-samples); a rerun with a "
        "larger cap extends the chains of the folds that stopped at theirs unconverged (--resume)",
    ),
    smooth: bool | None = typer.Option(None, "--smooth/--no-smooth", help=_SMOOTH_HELP),
    progress: bool = typer.Option(True, help="show a progress bar while sampling"),
    resume: bool = typer.Option(
        True,
        "--resume/--no-resume",
        help="load the folds already sampled into OUT/checkpoints by a run of the same data "
        "and settings (each fold's posterior is saved there when its chains finish); "
        "--no-resume samples every fold again",
    ),
):
    """Learn A's reward out of sample: K folds of risk-prone merge scenarios, one BIRL
    posterior per fold from its training scenarios, every method (BIRL, IDM, behaviour
    cloning, constant speed) scored on the held-out scenarios; CSVs, figures, index.html."""
    from birl.experiments.driving import DrivingBIRLConfig, thinning_for
    from birl.experiments.highway import crossvalidate_highway
    from birl.experiments.highway_report import write_highway_report

    paths = list(path or [])
    for p in paths:
        if not p.exists():
            raise UsageError(f"--path {p}: no such file or folder")
    if not paths:
        from birl.domains.highway import shipped_simulation

        shipped = shipped_simulation()
        if shipped is None:
            raise UsageError("no shipped simulated I-80 file; pass --path FILE")
        paths = [shipped]
    _check_output_folder(out)
    with _flags(
        max_scenarios="--max-scenarios",
        folds="--folds",
        num_samples="--samples",
        max_samples="--max-samples",
        num_warmup="--warmup",
        num_chains="--chains",
        sampler="--sampler",
        nuts_warmup="--nuts-warmup",
        nuts_samples="--nuts-samples",
        nuts_max_samples="--nuts-max-samples",
    ):
        nuts = {}
        if sampler == "nuts":  # NUTS on the merge: the GP prior, the Laplace mass
            nuts = dict(prior="gp", nuts_mass="laplace", nuts_warmup=nuts_warmup,
                        nuts_samples=nuts_samples, nuts_max_samples=8 * nuts_samples
                        if nuts_max_samples is None else nuts_max_samples)  # fmt: skip
        birl = DrivingBIRLConfig(
            num_warmup=warmup,
            num_samples=samples,
            max_samples=4 * samples if max_samples is None else max_samples,
            num_chains=chains,
            thinning=thinning_for(samples),
            predictive_draws=20,
            progress=progress,
            sampler=sampler,
            **nuts,
        )
        try:
            result = crossvalidate_highway(
                paths, folds=folds, seed=seed, birl=birl, max_scenarios=max_scenarios,
                smooth=smooth, checkpoint=out / "checkpoints", resume=resume,
            )  # fmt: skip
        except (EOFError, OSError, zlib.error) as err:
            raise InputError(str(err)) from err
    page = write_highway_report(out, result)
    cols = ["method", "scenarios", "mean_rmse_y_ft", "median_rmse_y_ft", "mean_rmse_y_m",
            "collisions", "closer_than_idm", "wilcoxon_p_vs_idm"]  # fmt: skip
    print(result.notes)
    print(result.summary[cols].to_string(index=False, float_format=lambda x: f"{x:.3g}"))
    c = result.convergence
    verdict = "converged" if c["converged"] else "NOT CONVERGED"
    print(
        f"BIRL chains {verdict}: worst R-hat {c['rhat_max']:.3f}, least bulk ESS "
        f"{c['ess_bulk_min']:.0f} ({c['detail']})"
    )
    print(f"metrics.csv, summary.csv, folds.csv, figures and {Path(page).name} written to {out}")


_PAIRS_HELP = (
    "a car-following pairs file (.parquet or .csv) in the shipped pairs' schema and units "
    "(m, m/s, m/s^2), or 'shipped'"
)


def _check_pairs_option(path: Path | None, option: str) -> None:
    if path is not None and str(path) != "shipped":
        if not path.exists():
            raise UsageError(f"{option} {path}: no such file")
        if path.is_dir():
            raise UsageError(f"{option} {path} is a folder; expected a pairs file")


def _print_carfollowing(result, out: Path) -> None:
    conv = result.fit.birl.convergence or {}
    cols = ["method", "mean_rmse_gap_m", "median_rmse_gap_m", "mean_rmse_speed_mps",
            "collisions", "closer_than_idm", "wilcoxon_p_gap_vs_idm"]  # fmt: skip
    with_width = result.summary[cols].to_string(index=False, float_format=lambda x: f"{x:.3g}")
    print(with_width)
    verdict = "converged" if conv.get("converged") else "NOT CONVERGED"
    print(
        f"BIRL chains {verdict}: worst R-hat {conv.get('rhat_max', float('nan')):.3f}, least "
        f"bulk ESS {conv.get('ess_bulk_min', float('nan')):.0f} ({conv.get('detail', '')})"
    )
    feat = result.fit.features
    if feat is not None:
        fc = feat.convergence
        print(
            f"Continuous-feature BIRL (every {feat.hold / 10:g} s, look-ahead {feat.horizon:g} s, "
            f"prior sd {feat.prior_sd:g}) {'converged' if fc['converged'] else 'NOT CONVERGED'}: "
            f"worst R-hat {fc['rhat_max']:.3f}, least bulk ESS {fc['ess_bulk_min']:.0f} "
            f"({fc['detail']})"
        )
    print(f"metrics.csv, summary.csv, figures and index.html written to {out}")


_SAMPLER_HELP = (
    "nuts (default): NUTS on the continuous posterior, --nuts-warmup + --nuts-samples per "
    "chain, extended (doubling, at most 1,600 draws) until the centred reward has mixed; "
    "policywalk: adapted PolicyWalk extended until converged (--warmup, --samples, "
    "--max-samples)"
)
_SAMPLER_FLAGS = dict(sampler="--sampler", prior="--prior", nuts_warmup="--nuts-warmup",
                      nuts_samples="--nuts-samples")  # fmt: skip
"""``DrivingBIRLConfig``'s names of the sampler options, for :func:`birl.cli._flags`."""


def _sampler_flags():
    """Typer options shared by ``carfollowing fit`` and ``crossvalidate``.

    Their defaults, NUTS under the GP prior, are the chains that converge on the shipped
    pairs (PolicyWalk's single-coordinate moves on 120 states do not within 16,000
    iterations per chain; under the uniform prior NUTS's chains split between two modes of
    equal likelihood). See ``reports/carfollowing/README.md``."""
    return dict(
        sampler=typer.Option("nuts", metavar="NAME", help=_SAMPLER_HELP),
        prior=typer.Option(
            "gp", metavar="NAME", help="reward prior: gp (over the bins) or uniform (box ±1)"
        ),
        nuts_warmup=typer.Option(300, min=0, metavar="N", help="NUTS warm-up per chain"),
        nuts_samples=typer.Option(400, min=4, metavar="N", help="NUTS draws per chain"),
        features=typer.Option(
            True,
            help="also fit the continuous-feature BIRL follower (reward linear in features of "
            "the gap, relative speed, own speed and acceleration, H-second look-ahead; decision "
            "interval, H and prior scale chosen by inner cross-validation on the training pairs)",
        ),
    )


_SF = _sampler_flags()


@cf_app.command("fit")
def carfollowing_fit(
    train: Path = typer.Option(
        None,
        metavar="PAIRS",
        help=f"training pairs: {_PAIRS_HELP} (default: the shipped pairs; split by --seed "
        "when --test is not given)",
    ),
    test: Path = typer.Option(
        None, metavar="PAIRS", help=f"test pairs: {_PAIRS_HELP} (default: the split's rest)"
    ),
    out: Path = typer.Option(
        Path("runs/carfollowing"), metavar="FOLDER", help="output folder (holds the saved fit)"
    ),
    seed: int = typer.Option(0, metavar="SEED", help="split, transition, chain and IDM seed"),
    train_fraction: float = typer.Option(
        0.7,
        min=0.05,
        max=0.95,
        metavar="FRACTION",
        help="share of the pairs to train on when --test is not given",
    ),
    samples: int = typer.Option(
        4000,
        min=4,
        metavar="N",
        help="iterations per chain of the first round (the chains are extended, doubling, "
        "until R-hat <= 1.05 and bulk ESS >= 400, or --max-samples)",
    ),
    max_samples: int = typer.Option(
        16000, min=4, metavar="N", help="cap on the iterations per chain after warm-up"
    ),
    warmup: int = typer.Option(1000, min=0, metavar="N", help="warm-up iterations per chain"),
    chains: int = typer.Option(4, min=2, metavar="N", help="PolicyWalk chains"),
    idm_starts: int = typer.Option(
        6, min=1, metavar="N", help="starts of IDM's trajectory least squares"
    ),
    sampler: str = _SF["sampler"],
    prior: str = _SF["prior"],
    nuts_warmup: int = _SF["nuts_warmup"],
    nuts_samples: int = _SF["nuts_samples"],
    features: bool = _SF["features"],
    progress: bool = typer.Option(True, help="show a progress bar while sampling"),
):
    """Fit BIRL, IDM and behaviour cloning on training pairs; score them on test pairs.

    Bins, transition model, IDM and behaviour cloning are fitted on the training pairs only;
    the fit is saved in --out (fit.json, fit.npz) for `birl carfollowing evaluate`.
    """
    from birl.experiments.carfollowing import run_carfollowing
    from birl.experiments.carfollowing_features import DEFAULT_FEATURES
    from birl.experiments.driving import DrivingBIRLConfig, thinning_for

    _check_pairs_option(train, "--train")
    _check_pairs_option(test, "--test")
    _check_output_folder(out)
    with _flags(
        train_fraction="--train-fraction",
        num_samples="--samples",
        max_samples="--max-samples",
        num_warmup="--warmup",
        num_chains="--chains",
        num_starts="--idm-starts",
        **_SAMPLER_FLAGS,
    ):
        birl = DrivingBIRLConfig(
            num_warmup=warmup,
            num_samples=samples,
            max_samples=max_samples,
            num_chains=chains,
            thinning=thinning_for(samples),
            progress=progress,
            sampler=sampler,
            prior=prior,
            nuts_warmup=nuts_warmup,
            nuts_samples=nuts_samples,
        )
        result = run_carfollowing(
            out,
            train=train,
            test=test,
            seed=seed,
            train_fraction=train_fraction,
            birl=birl,
            idm_starts=idm_starts,
            features=DEFAULT_FEATURES if features else None,
        )
    _print_carfollowing(result, out)


@cf_app.command("evaluate")
def carfollowing_evaluate(
    fit_dir: Path = typer.Argument(
        ..., metavar="FIT_DIR", help="a folder written by `birl carfollowing fit`"
    ),
    pairs: Path = typer.Option(..., metavar="PAIRS", help=f"pairs to score: {_PAIRS_HELP}"),
    out: Path = typer.Option(
        Path("runs/carfollowing-evaluate"), metavar="FOLDER", help="output folder"
    ),
):
    """Score a saved car-following fit on a pairs file (it needs nothing else)."""
    from birl.experiments.carfollowing import evaluate_carfollowing

    if not fit_dir.is_dir():
        raise UsageError(
            f"FIT_DIR {fit_dir} is not a folder; expected a `birl carfollowing fit` --out"
        )
    _check_pairs_option(pairs, "--pairs")
    _check_output_folder(out)
    result = evaluate_carfollowing(fit_dir, pairs, out)
    _print_carfollowing(result, out)


@cf_app.command("crossvalidate")
def carfollowing_crossvalidate(
    pairs: Path = typer.Option(
        None, metavar="PAIRS", help=f"pairs to cut into folds: {_PAIRS_HELP} (default: shipped)"
    ),
    folds: int = typer.Option(5, min=2, metavar="K", help="folds of pairs"),
    out: Path = typer.Option(
        Path("runs/carfollowing-cv"), metavar="FOLDER", help="output folder (fold-k/ per fold)"
    ),
    seed: int = typer.Option(0, metavar="SEED", help="fold assignment seed (fold k: SEED + k)"),
    samples: int = typer.Option(4000, min=4, metavar="N", help="first-round iterations per chain"),
    max_samples: int = typer.Option(16000, min=4, metavar="N", help="cap on iterations per chain"),
    warmup: int = typer.Option(1000, min=0, metavar="N", help="warm-up iterations per chain"),
    sampler: str = _SF["sampler"],
    prior: str = _SF["prior"],
    nuts_warmup: int = _SF["nuts_warmup"],
    nuts_samples: int = _SF["nuts_samples"],
    features: bool = _SF["features"],
    workers: int = typer.Option(
        1, min=1, metavar="N", help="folds fitted at once (processes; results do not change)"
    ),
    progress: bool = typer.Option(True, help="show a progress bar while sampling"),
    resume: bool = typer.Option(
        True, help="load the folds an earlier run of the same inputs finished (job.json)"
    ),
):
    """K-fold cross-validation over pairs: each pair scored by a fit that never saw it.

    A killed run goes on: the folds it finished are loaded and scored again, not fitted
    (--no-resume fits every fold)."""
    from birl.experiments.carfollowing import crossvalidate_carfollowing
    from birl.experiments.carfollowing_features import DEFAULT_FEATURES
    from birl.experiments.driving import DrivingBIRLConfig, thinning_for

    _check_pairs_option(pairs, "--pairs")
    _check_output_folder(out)
    with _flags(num_samples="--samples", max_samples="--max-samples", num_warmup="--warmup",
                **_SAMPLER_FLAGS):  # fmt: skip
        birl = DrivingBIRLConfig(num_warmup=warmup, num_samples=samples, max_samples=max_samples,
                                 thinning=thinning_for(samples), progress=progress,
                                 sampler=sampler, prior=prior, nuts_warmup=nuts_warmup,
                                 nuts_samples=nuts_samples)  # fmt: skip
        feature_config = DEFAULT_FEATURES if features else None
        result = crossvalidate_carfollowing(out, pairs=pairs, folds=folds, seed=seed, birl=birl,
                                            workers=workers, features=feature_config,
                                            resume=resume)  # fmt: skip
    cols = ["method", "mean_rmse_gap_m", "median_rmse_gap_m", "mean_rmse_speed_mps",
            "collisions", "closer_than_idm", "wilcoxon_p_gap_vs_idm"]  # fmt: skip
    print(result.summary[cols].to_string(index=False, float_format=lambda x: f"{x:.3g}"))
    print(result.notes)
    print(f"metrics.csv, summary.csv and fold-k/ written to {out}")
