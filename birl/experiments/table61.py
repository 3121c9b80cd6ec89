"""The report of a sweep: ILE tables, reward maps, MCMC diagnostics, runtimes, an HTML index.

:func:`build_report` reads a run folder (:mod:`birl.experiments.runner`) and writes, into
``run_dir/report`` unless told otherwise:

* ``ile-p1``, ``ile-p2``, ``evd`` — the settings × methods table of each metric (mean ± 95%
  Student-t interval over the trials) as ``.csv`` (long numeric form), ``.md`` and ``.tex``
  (:mod:`birl.reports.tables`), and all three in ``table61.md`` / ``table61.tex``;
* ``fig-s{setting}-{method}.png`` — for trial 0 of every setting and for each BIRL method and
  GPIRL, the thesis's Figs 6.1–6.10 layout (:func:`birl.reports.world_reward_map_figure`):
  the demonstrations, the true reward beside the learned one, the posterior standard
  deviation, a trajectory of the learned policy; and a trace plot per BIRL method for the
  largest setting;
* ``mcmc-diagnostics-trial-0.csv`` — R-hat, bulk/tail ESS, acceptance and solver calls of
  trial 0 of every setting (:func:`birl.reports.diagnostics_table` on the saved NetCDF
  posteriors) and ``mcmc-diagnostics-all-trials.csv``, summarised over all trials;
* ``uncertainty-s{setting}-{method}.png`` and ``posterior-s{setting}-{method}.csv`` — for
  trial 0 of the largest setting and each BIRL method with a saved posterior, maps of the
  posterior standard deviation and 90% HDI and the per-state table (mean, sd, HDI, R-hat,
  bulk ESS; :func:`birl.reports.state_summary`);
* ``runtime-per-trial.csv`` — seconds per trial of each method and setting; ``trials.csv`` —
  every trial's record (metrics, wall time, diagnostics);
* ``index.html`` linking all of it (:func:`birl.reports.write_html_report`), with a banner
  giving the share of BIRL trials whose chains converged and the worst R-hat / least ESS.

``birl report RUN_DIR`` calls ``build_report(RUN_DIR)``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from birl.experiments.folder import RunFolder, load_posterior
from birl.experiments.table61_tables import (  # noqa: F401  (re-exported)
    _LABELS,
    _STEMS,
    ESS_MIN,
    METRICS,
    RHAT_MAX,
    _trial_converged,
    converged_shares,
    convergence_overview,
    convergence_warning,
    diagnostics_summary,
    paired_comparison,
    rhat_threshold,
    runtime_table,
)
from birl.experiments.trials import build_trial
from birl.storage import CorruptFileError, is_temporary, read_json

__all__ = [
    "build_report",
    "convergence_overview",
    "diagnostics_summary",
    "runtime_table",
]


def _load_netcdf(path: Path):
    """A run's posterior file as the installed ArviZ's object; a bad file is named."""
    from birl.reports import load_netcdf

    load_posterior(path)  # FileNotFoundError or CorruptFileError naming the file
    try:
        return load_netcdf(path)
    except Exception as err:
        raise CorruptFileError(
            path, f"cannot read the posterior ({type(err).__name__}: {err})"
        ) from err


def _trial0_diagnostics(folders: list[RunFolder], results: pd.DataFrame) -> pd.DataFrame:
    from birl.reports import diagnostics_table

    runs = {}
    rows = results[(results["trial"] == 0) & results["posterior"].notna()]
    for row in rows.itertuples(index=False):
        path = folders[row.run].root / row.posterior
        runs[f"{row.method} / setting {row.setting}"] = _load_netcdf(path)
    if not runs:
        return pd.DataFrame()
    table = diagnostics_table(runs)
    table.index.name = "method / setting"
    return table


def _sessions(folder: RunFolder) -> list[dict]:
    out = []
    for path in sorted((folder.root / "sessions").glob("*.json")):
        if not is_temporary(path):
            out.append(read_json(path))
    return out


def _samples(folders: list[RunFolder], row):
    """Posterior draws of a record (its NetCDF), or its point estimate as one draw."""
    folder = folders[int(row["run"])]
    if isinstance(row.get("posterior"), str):
        return _load_netcdf(folder.root / row["posterior"])
    return folder.learned_reward(int(row["setting"]), 0, row["method"])[None, None, :]


def _figures(folders, results: pd.DataFrame, config: dict, methods, out: Path) -> list:
    """Reward maps of trial 0 of each setting (BIRL methods and GPIRL), and trace plots."""
    from birl.reports import FigureBlock, trace_plot, world_reward_map_figure

    shown = [m for m in methods if m.startswith("birl-") or m == "gpirl"]
    blocks, number = [], 0
    settings = list(dict.fromkeys(results["setting"]))
    for setting in settings:
        rows = results[(results["setting"] == setting) & (results["trial"] == 0)]
        present = [m for m in shown if m in set(rows["method"])]
        if not present:
            continue
        world, demos, world_seed = build_trial(config["domain"], setting, 0, config["root_seed"])
        cfg = world.config
        for method in present:
            row = rows[rows["method"] == method].iloc[0]
            if int(row["world_seed"]) != world_seed:
                raise ValueError(
                    f"the record of setting {setting} trial 0 {method} has world seed "
                    f"{row['world_seed']}, but the seeds give {world_seed}: the run folder "
                    "was made by another version of the seed derivation"
                )
            number += 1
            name = f"fig-s{setting}-{method}.png"
            world_reward_map_figure(
                world,
                _samples(folders, row),
                demos=demos,
                rng=np.random.default_rng([int(config["root_seed"]), int(setting)]),
                path=out / name,
                title=f"Setting {setting}, trial 0 — {method}",
            )
            caption = (
                f"Fig. 6.{number}. Setting {setting} ({cfg.n}×{cfg.n}, {cfg.num_colour1} blue / "
                f"{cfg.num_colour2} red objects, {cfg.num_trajectories} demonstrations of "
                f"length {cfg.length}), trial 0, {method}: the demonstrations, the true reward, "
                "the learned reward (posterior mean; the point estimate for GPIRL), the "
                "posterior standard deviation (0 for a point estimate) and a trajectory of the "
                "learned policy from the first demonstration's start. "
                f"ILE (p = 1) {row['ile_p1']:.3f}."
            )
            blocks.append(FigureBlock(out / name, caption=caption))
    last = settings[-1]
    rows = results[(results["setting"] == last) & (results["trial"] == 0)]
    for _, row in rows[rows["posterior"].notna()].iterrows():
        name = f"trace-s{last}-{row['method']}.png"
        trace_plot(_samples(folders, row), path=out / name)
        blocks.append(
            FigureBlock(
                out / name,
                caption=f"Reward traces of 4 states, setting {last}, trial 0, {row['method']} "
                "(all chains overlaid, recorded draws).",
            )
        )
    return blocks


def _uncertainty(folders, results: pd.DataFrame, config: dict, out: Path):
    """Posterior sd / 90% HDI maps and per-state tables of trial 0 of the largest setting, for
    each BIRL method with a saved posterior; returns the blocks and the CSV links."""
    from birl.reports import (
        FigureBlock,
        Paragraph,
        state_summary,
        state_table_blocks,
        uncertainty_map_figure,
    )

    if results.empty or "posterior" not in results.columns:
        return [], []
    last = list(dict.fromkeys(results["setting"]))[-1]
    rows = results[
        (results["setting"] == last) & (results["trial"] == 0) & results["posterior"].notna()
    ]
    if rows.empty:
        return [], []
    world, _, _ = build_trial(config["domain"], last, 0, config["root_seed"])
    blocks, links = [], []
    for _, row in rows.iterrows():
        method = row["method"]
        source = folders[int(row["run"])].root / row["posterior"]
        summary = state_summary(_load_netcdf(source), hdi_prob=0.9)
        csv = f"posterior-s{last}-{method}.csv"
        summary.to_csv(out / csv, index=False)
        name = f"uncertainty-s{last}-{method}.png"
        uncertainty_map_figure(
            int(world.n),
            None,
            objects=getattr(world, "objects", None),
            summary=summary,
            path=out / name,
            title=f"Setting {last}, trial 0 — {method}",
        )
        blocks.append(
            Paragraph(
                f"Setting {last}, trial 0, {method}: the posterior saved in the run folder "
                f"as {row['posterior']} (ArviZ NetCDF, every chain's kept draws)."
            )
        )
        blocks.append(
            FigureBlock(
                out / name,
                caption=f"Posterior uncertainty of the reward per state, setting {last}, trial "
                f"0, {method}, from all chains and kept draws: (a) the standard deviation, "
                "(b, c) the bounds of the 90% highest-density interval (ArviZ's az.hdi, on one "
                "colour scale), (d) the interval's width.",
            )
        )
        blocks += state_table_blocks(
            summary, full_csv=csv, max_rows=25, name=f"posterior-worst-s{last}-{method}"
        )
        links.append((f"Per-state posterior, setting {last}, trial 0, {method} (CSV)", csv))
    return blocks, links


def _summary(folders, sessions, results, settings, methods, num_failed, config) -> str:
    """One paragraph: what ran, on what, for how long, under which load; what the metrics are."""
    counts = results.groupby("method", sort=False)["trial"].size()
    per_method = ", ".join(f"{m} {int(counts[m])}" for m in methods)
    runs = []
    for i, folder in enumerate(folders):
        own = [s for j, s in sessions if j == i]
        wall = sum(float(s.get("wall_time", 0.0)) for s in own)
        loads = [s.get(k) for s in own for k in ("load_average_start", "load_average_end")]
        loads = [x[0] for x in loads if x]
        workers = {s.get("workers") for s in own}
        text = f"{folder.root.name}: {wall / 60:.1f} min wall time in {len(own)} invocation(s)"
        if workers == {0}:
            text += " in one process"
        elif workers:
            text += f" on {', '.join(str(w) for w in sorted(workers, key=str))} worker process(es)"
        if loads:
            cores = own[-1].get("cpu_count")
            text += f", 1-minute load average {min(loads):.1f}–{max(loads):.1f} on {cores} cores"
        runs.append(text)
    return (
        f"{len(results)} trials finished over settings {', '.join(map(str, settings))} "
        f"(trials per method: {per_method}; {num_failed} failed), root seed "
        f"{config['root_seed']}, domain {config['domain']} (the thesis Object-World, §6.1 of "
        f"the thesis). {'; '.join(runs)}. ILE_p = ‖V^{{π*_E}} − V^{{π_L}}‖_p and EVD = mean_s "
        "(V^{π*_E} − V^{π_L}), both under the true reward on the expert's lifted MDP; π_L is "
        "the optimal policy of the learned reward (the posterior mean for BIRL)."
    )


def _write_text(path: Path, text: str) -> None:
    from birl.storage import atomic_write

    def write(tmp):
        Path(tmp).write_text(text, encoding="utf-8")

    atomic_write(path, write)


def _with_reference(results, methods, config, path, wanted):
    """``results`` with the rows of ``wanted`` methods from a report's ``trials.csv``."""
    path = Path(path)
    try:
        ref = pd.read_csv(path)
    except (OSError, ValueError) as err:
        raise CorruptFileError(path, f"cannot read the reference trials ({err})") from err
    need = {"setting", "trial", "method", "root_seed", "world_seed"}
    if not need <= set(ref.columns):
        raise CorruptFileError(
            path, f"not a report's trials.csv: missing columns {sorted(need - set(ref.columns))}"
        )
    seeds = set(ref["root_seed"].unique())
    if seeds != {config["root_seed"]}:
        raise ValueError(
            f"{str(path)!r} has root seed(s) {sorted(seeds)} but the run has "
            f"{config['root_seed']}; only the same worlds can be compared"
        )
    keys = set(zip(results["setting"], results["trial"], strict=True))
    pick = ref[ref["method"].isin(wanted)]
    pick = pick[[k in keys for k in zip(pick["setting"], pick["trial"], strict=True)]]
    pick = pick[~pick["method"].isin(set(results["method"]))]
    if pick.empty:
        return results, methods
    ours = results.drop_duplicates(["setting", "trial"]).set_index(["setting", "trial"])
    theirs = pick.drop_duplicates(["setting", "trial"]).set_index(["setting", "trial"])
    same = ours["world_seed"].reindex(theirs.index) == theirs["world_seed"]
    if not same.all():
        raise ValueError(f"{str(path)!r} holds other worlds than the run (world seeds differ)")
    merged = pd.concat([results, pick.assign(run=-1)], ignore_index=True)
    return merged, [*methods, *[m for m in wanted if m in set(pick["method"])]]


def _load_runs(run_dirs):
    """The folders, the main manifest's config, and their records with a ``run`` column."""
    folders = [RunFolder(d) for d in run_dirs]
    configs = [f.manifest()["config"] for f in folders]
    main = configs[0]
    for folder, cfg in zip(folders[1:], configs[1:]):
        for key in ("domain", "root_seed"):
            if cfg[key] != main[key]:
                raise ValueError(
                    f"{str(folder.root)!r} has {key} {cfg[key]!r} but {str(folders[0].root)!r} "
                    f"has {main[key]!r}; only runs of the same domain and root seed (the same "
                    "worlds and demonstrations) can share a table"
                )
    frames = []
    for i, folder in enumerate(folders):
        frame = folder.results()
        if not frame.empty:
            frames.append(frame.assign(run=i))
    results = pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()
    if results.empty:
        raise ValueError(
            f"{', '.join(repr(str(f.root)) for f in folders)} hold no finished trial yet; "
            "nothing to report"
        )
    dup = results.duplicated(["setting", "trial", "method"])
    if dup.any():
        first = results[dup].iloc[0]
        raise ValueError(
            f"setting {first['setting']} trial {first['trial']} {first['method']} is in more "
            "than one of the runs; give each method's trials in one run only"
        )
    methods = list(dict.fromkeys(m for cfg in configs for m in cfg["methods"]))
    methods = [m for m in methods if m in set(results["method"])]
    settings = list(dict.fromkeys(s for cfg in configs for s in cfg["settings"]))
    settings = [s for s in settings if s in set(results["setting"])]
    order = {m: i for i, m in enumerate(methods)}
    results = results.sort_values(
        ["setting", "method", "trial"], key=lambda c: c.map(order) if c.name == "method" else c
    ).reset_index(drop=True)
    return folders, main, results, settings, methods


def build_report(
    run_dir,
    out_dir=None,
    *,
    extra_runs=(),
    figures: bool = True,
    confidence: float = 0.95,
    reference_trials=None,
    reference_methods=("gpirl",),
):
    """Tables, figures, diagnostics and an HTML index of a run folder (module docstring).

    Parameters
    ----------
    run_dir : str or PathLike
        A folder written by :func:`birl.experiments.run_experiment` (finished or not: the
        report covers the trials finished so far).
    out_dir : str or PathLike, optional
        Where to write; default ``run_dir/report``.
    extra_runs : sequence of str or PathLike
        More run folders of the same domain and root seed (so trial ``t`` of a setting is the
        same world and demonstrations in every run) whose methods join the tables, e.g. an
        expensive method run on fewer trials; the interval of each cell is over that
        method's own trials.
    figures : bool
        Draw the reward maps and trace plots (the slow part).
    confidence : float
        Confidence of the intervals over trials.
    reference_trials : str or PathLike, optional
        A ``trials.csv`` of an earlier report (e.g. the committed ``reports/table61``) whose
        rows of ``reference_methods`` join the tables for the (setting, trial) pairs this
        run has — the same worlds when its ``root_seed`` and ``domain`` match (checked), so
        that a method run later is compared, trial by trial, with the baseline.
    reference_methods : sequence of str
        The methods taken from ``reference_trials`` (default GPIRL).

    Returns
    -------
    pathlib.Path
        The report's ``index.html``.

    A run folder of a driving domain (``birl experiment carfollowing|merge``) gets its own
    page instead: a per-method summary over its trials (folds) with the chains' convergence
    share (:func:`birl.experiments.driving_trials.build_driving_report`); the Object-World
    options (``extra_runs``, ``reference_trials``, ...) do not apply to it.
    """
    domain = RunFolder(run_dir).manifest()["config"].get("domain", "objectworld")
    if domain != "objectworld":
        if extra_runs or reference_trials is not None:
            raise ValueError(
                f"{str(run_dir)!r} is a {domain!r} run: its report has no --with or "
                "--reference (they join Object-World tables)"
            )
        from birl.experiments.driving_trials import build_driving_report

        return build_driving_report(run_dir, out_dir)
    from birl.reports import (
        Paragraph,
        TableBlock,
        ile_table,
        mark_unconverged,
        to_latex,
        to_markdown,
        write_html_report,
    )

    folders, config, results, settings, methods = _load_runs([run_dir, *extra_runs])
    if reference_trials is not None:
        results, methods = _with_reference(
            results, methods, config, reference_trials, reference_methods
        )
    folder = folders[0]
    out = Path(out_dir) if out_dir is not None else folder.root / "report"
    out.mkdir(parents=True, exist_ok=True)
    failures = [f for fo in folders for f in fo.failures()]
    sessions = [(i, s) for i, fo in enumerate(folders) for s in _sessions(fo)]

    tables = {
        metric: ile_table(
            results, metric=metric, confidence=confidence, settings=settings, methods=methods
        )
        for metric in METRICS
    }
    shares = {}
    if "mcmc_rhat_max" in results.columns:
        shares = {(s, m): v for (m, s), v in converged_shares(results).items()}
    for table in tables.values():
        mark_unconverged(table, shares)
    warning = convergence_warning(results)
    if warning:
        print(warning, file=sys.stderr)
    md_parts, tex_parts = [], []
    for metric, table in tables.items():
        stem = _STEMS[metric]
        md = to_markdown(table)
        tex = to_latex(table, label=f"tab:table61-{stem}")
        _write_text(out / f"{stem}.md", md)
        _write_text(out / f"{stem}.tex", tex)
        md_parts.append(md)
        tex_parts.append(tex)
    runtime = runtime_table(results, methods)
    summary = _summary(folders, sessions, results, settings, methods, len(failures), config)
    _write_text(
        out / "table61.md",
        "# Table 6.1 — ILE on the thesis Object-World\n\n"
        + summary
        + "\n\n"
        + "\n".join(md_parts)
        + "\n## Seconds per trial\n\n"
        + (to_markdown(runtime, digits=2) if not runtime.empty else "")
        + "\n",
    )
    _write_text(out / "table61.tex", "\n".join(tex_parts))
    trials_csv = results.copy()
    trials_csv.to_csv(out / "trials.csv", index=False)

    diag_all = diagnostics_summary(results)
    # Rows joined from reference trials (run = -1) have no files in the run folders.
    own = results[results["run"] >= 0]
    own_methods = [m for m in methods if m in set(own["method"])]
    diag_0 = _trial0_diagnostics(folders, own)
    fig_blocks = _figures(folders, own, config, own_methods, out) if figures else []
    unc_blocks, unc_links = _uncertainty(folders, own, config, out) if figures else ([], [])

    captions = {
        "ile_p1": "ILE, p = 1 (sum over states of the value lost)",
        "ile_p2": "ILE, p = 2",
        "evd": "EVD (mean over states of the value lost; Levine's valuescore)",
    }
    ile_blocks = ([Paragraph(warning)] if warning else []) + [Paragraph(summary)]
    for metric, table in tables.items():
        ile_blocks.append(TableBlock(table, caption=None, name=_STEMS[metric]))
        ile_blocks.append(Paragraph(captions[metric] + "; cells mean ± 95% interval half-width."))
    paired = paired_comparison(results)
    if not paired.empty:
        paired.to_csv(out / "paired-vs-gpirl.csv")
        ile_blocks += [
            TableBlock(paired, name="paired-vs-gpirl"),
            Paragraph(
                "Each method against GPIRL on the same worlds and demonstrations (ILE, p = 1): "
                "medians, the paired difference (method − GPIRL; negative favours the "
                "method), the share of trials the method wins, and the two-sided Wilcoxon "
                "signed-rank p-value of the differences."
            ),
        ]
    sections = [("Inverse learning error", ile_blocks)]
    if not runtime.empty:
        sections.append(
            (
                "Runtime",
                [
                    TableBlock(runtime, name="runtime-per-trial"),
                    Paragraph(
                        "Wall seconds of one worker per trial (the method's fit, compilation "
                        "included; the world's construction and the metrics not). On a shared "
                        "machine they grow with its load (see above); the CPU column, where "
                        "recorded, does not."
                    ),
                ],
            )
        )
    diag_blocks = []
    if not diag_all.empty:
        diag_blocks += [TableBlock(diag_all, name="mcmc-diagnostics-all-trials"), Paragraph(
            "Over all trials of each BIRL method and setting: split R-hat and ESS of the reward "
            "per state, summarised per trial by the median and the worst state, then by the "
            "median over trials; the mean MH acceptance probability over all iterations and "
            "the re-solves per 1,000 proposals; the share of trials whose worst R-hat and least "
            "bulk ESS met the protocol's thresholds (R-hat ≤ 1.05 for PolicyWalk, ≤ 1.01 for "
            "NUTS; ESS ≥ 400)."
        )]  # fmt: skip
    if not diag_0.empty:
        diag_blocks += [TableBlock(diag_0, name="mcmc-diagnostics-trial-0"), Paragraph(
            "Trial 0 of each setting, from the saved NetCDF posterior (recorded draws only)."
        )]  # fmt: skip
    if diag_blocks:
        sections.append(("MCMC diagnostics", diag_blocks))
    if fig_blocks:
        sections.append(("Reward maps", fig_blocks))
    if unc_blocks:
        sections.append(("Posterior uncertainty", unc_blocks))
    if failures:
        frame = pd.DataFrame([f._asdict() for f in failures])
        sections.append(("Failures", [TableBlock(frame, name="failures")]))
    for i, fo in enumerate(folders):
        cfg = fo.manifest()["config"]
        frame = pd.DataFrame([{"key": k, "value": json.dumps(v)} for k, v in cfg.items()])
        title = "Run configuration" + (f" ({fo.root.name})" if len(folders) > 1 else "")
        sections.append((title, [TableBlock(frame.set_index("key"), name=f"configuration-{i}")]))
    links = [
        ("Every trial's record (CSV)", "trials.csv"),
        ("ILE and EVD tables (Markdown)", "table61.md"),
        ("ILE and EVD tables (LaTeX)", "table61.tex"),
        *[(f"{_LABELS[m]} table (CSV)", f"{_STEMS[m]}.csv") for m in METRICS],
    ]
    if not runtime.empty:
        links.append(("Seconds per trial (CSV)", "runtime-per-trial.csv"))
    if not diag_all.empty:
        links.append(("MCMC diagnostics, all trials (CSV)", "mcmc-diagnostics-all-trials.csv"))
    if not diag_0.empty:
        links.append(("MCMC diagnostics, trial 0 (CSV)", "mcmc-diagnostics-trial-0.csv"))
    if not paired.empty:
        links.append(("Paired comparison with GPIRL (CSV)", "paired-vs-gpirl.csv"))
    links += unc_links
    return Path(
        write_html_report(
            out,
            title="Table 6.1 — ILE on the thesis Object-World",
            sections=sections,
            intro=f"Run folder(s) {', '.join(str(f.root) for f in folders)}; the posteriors "
            "of the BIRL trials are in each run folder's posteriors/ (ArviZ NetCDF).",
            convergence=convergence_overview(results),
            links=links,
        )
    )
