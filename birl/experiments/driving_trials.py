"""Trials of the driving domains: one cross-validation fold, every method scored by one fit.

A **car-following** trial (:func:`carfollowing_trials`) is fold ``k`` of
:func:`~birl.experiments.carfollowing.crossvalidate_carfollowing` with ``seed = root_seed``:
the pair ids (sorted) are permuted by ``default_rng(root_seed)`` and cut into ``K`` groups
(``numpy.array_split``); fold ``k`` fits bins, transition model, BIRL, IDM and behaviour
cloning on the other groups (:func:`~birl.experiments.carfollowing.fit_carfollowing`, seed
``root_seed + k``) and drives every method on the segments of group ``k``
(:func:`~birl.experiments.carfollowing.evaluate_fit`). A **merge** trial
(:func:`merge_trials`) is fold ``k`` of :func:`~birl.experiments.highway.crossvalidate_highway`
with ``seed = root_seed``: the same folds (:func:`~birl.experiments.highway.scenario_folds`),
transition estimate (``default_rng(root_seed + k)``), chain key
(``jax.random.split(jax.random.key(root_seed), K)[k]``) and IDM starts. So trial ``k`` of a
sweep gives the numbers of fold ``k`` of the cross-validation run with the same seed and
configuration.

Each method's record (:class:`DrivingOutcome`) holds the fold's summary for that method over
its held-out segments or scenarios (the driving pipeline's own summary:
:func:`~birl.experiments.carfollowing.summarise_metrics`,
:func:`~birl.experiments.highway.summarise_merge_metrics`), the per-segment (per-scenario)
rows, and in ``diagnostics`` the BIRL chains' convergence (``converged``, ``rhat_max``,
``ess_bulk_min``, thresholds, iterations) or IDM's calibrated parameters. A BIRL record of
chains that did not converge has ``converged: false`` and a ``warning`` saying so. No
posterior file is written: the record keeps the posterior-mean reward (``learned_reward``).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from birl.experiments.domains import CARFOLLOWING_METHODS, DOMAINS, MERGE_METHODS
from birl.experiments.folder import BadArtefact, RunFolder
from birl.storage import CorruptFileError, read_json

__all__ = [
    "CarFollowingTrialConfig",
    "DrivingOutcome",
    "DrivingRunFolder",
    "MergeTrialConfig",
    "build_driving_report",
    "carfollowing_trials",
    "merge_trials",
    "summarise_run",
    "trial_birl_config",
    "trial_config",
]

SEED_DERIVATION = {
    "carfollowing": "as crossvalidate_carfollowing(seed=root_seed, folds=K): pair ids sorted, "
    "permuted by numpy default_rng(root_seed), numpy array_split into K groups; fold k = "
    "trial k fitted with seed root_seed + k",
    "merge": "as crossvalidate_highway(seed=root_seed, folds=K): scenario_folds(ids, K, "
    "root_seed); fold k: transition default_rng(root_seed + k), chains "
    "jax.random.split(jax.random.key(root_seed), K)[k], IDM starts seed root_seed + k",
}


def trial_birl_config(**changes):
    """The chains of a driving trial unless the configuration says otherwise: 4 chains of 500
    warm-up + 1,000 iterations, extended to at most 4,000 until R-hat ≤ 1.05 and bulk ESS ≥
    400, every 10th kept, 50 draws for the posterior predictive policy, no progress bar (the
    pipelines' own default runs up to 16,000)."""
    from birl.experiments.driving import DrivingBIRLConfig

    base = dict(num_warmup=500, num_samples=1000, max_samples=4000, num_chains=4, thinning=10,
                predictive_draws=50, progress=False)  # fmt: skip
    return DrivingBIRLConfig(**{**base, **changes})


def trial_config(domain: str, *, data=None, folds: int | None = None,
                 num_warmup: int | None = None, num_samples: int | None = None,
                 max_samples: int | None = None, sampler: str | None = None,
                 prior: str | None = None):  # fmt: skip
    """The trial configuration of a driving domain from the command line's choices.

    ``data``: the pairs file (car following) or NGSIM file(s) (merge); ``num_samples`` sets
    the thinning (:func:`~birl.experiments.driving.thinning_for`) and, unless given,
    ``max_samples = 4 · num_samples``; ``sampler`` and ``prior`` are
    :class:`~birl.experiments.driving.DrivingBIRLConfig`'s; what is not given keeps
    :func:`trial_birl_config`'s.
    """
    from birl.experiments.driving import thinning_for

    changes = {} if num_warmup is None else {"num_warmup": int(num_warmup)}
    if num_samples is not None:
        changes.update(num_samples=int(num_samples), thinning=thinning_for(num_samples),
                       max_samples=4 * int(num_samples))  # fmt: skip
    if max_samples is not None:
        changes["max_samples"] = int(max_samples)
    for name, value in (("sampler", sampler), ("prior", prior)):
        if value is not None:
            changes[name] = str(value)
    birl = trial_birl_config(**changes)
    data = None if data is None else str(data)
    if domain == "carfollowing":
        return CarFollowingTrialConfig(folds=folds, pairs=data, birl=birl)
    if domain == "merge":
        return MergeTrialConfig(folds=folds, data=data, birl=birl)
    raise ValueError(f"trial_config is for the driving domains ('carfollowing', 'merge'); got "
                     f"{domain!r}")  # fmt: skip


@dataclass(frozen=True, kw_only=True)
class CarFollowingTrialConfig:
    """A car-following trial: the pairs, the folds and the fit's choices."""

    folds: int | None = None
    """K; ``None``: the sweep's number of trials (``run_experiment``), 5 for a trial alone."""
    pairs: str | None = None
    """A pairs file (``.parquet`` or ``.csv``, the shipped schema); ``None``: the shipped
    real I-80 pairs."""
    max_pairs: int | None = None
    """Use only the first pairs (sorted ids): quick runs and tests."""
    max_seconds: float | None = None
    """Cut every pair to its first seconds (``time < max_seconds``): quick runs and tests."""
    birl: Any = None
    """:class:`~birl.experiments.driving.DrivingBIRLConfig`; ``None``: :func:`trial_birl_config`."""
    config: Any = None
    """:class:`~birl.domains.carfollowing.CarFollowingConfig`; ``None``: its default."""
    idm_starts: int = 6
    idm_max_nfev: int = 60


@dataclass(frozen=True, kw_only=True)
class MergeTrialConfig:
    """A merge trial: the data, the folds and the fit's choices."""

    folds: int | None = None
    """K; ``None``: the sweep's number of trials (``run_experiment``), 5 for a trial alone."""
    data: Any = None
    """An NGSIM file (or several, or a folder) read by
    :func:`~birl.domains.highway_extract.read_scenarios`; ``None``: the shipped simulated
    I-80 file (:func:`~birl.domains.highway.shipped_simulation`)."""
    max_scenarios: int | None = None
    """Use only the longest risk-prone scenarios (quick runs and tests)."""
    window_s: tuple[float, float] | None = (-15.0, 15.0)
    smooth: bool | None = None
    birl: Any = None
    """:class:`~birl.experiments.driving.DrivingBIRLConfig`; ``None``: :func:`trial_birl_config`."""
    config: Any = None
    """:class:`~birl.domains.highway.HighwayConfig`; ``None``: its default."""
    idm_starts: int = 1


class DrivingResult(NamedTuple):
    """What :meth:`RunFolder.write_outcome` reads of a result: no posterior file."""

    posterior: None = None
    sample_stats: None = None


class DrivingOutcome(NamedTuple):
    """One method's scores on the held-out part of one fold."""

    domain: str
    setting: int
    trial: int
    method: str
    label: str
    """The method's name in the driving pipeline's tables."""
    root_seed: int
    fold: int
    folds: int
    metrics: dict
    """The fold's summary of this method (the domain's :attr:`DomainSpec.metrics`)."""
    held_out: list
    """One dict per held-out segment (scenario): the pipeline's per-unit metrics."""
    test_ids: list
    """The held-out pair (scenario) ids."""
    diagnostics: dict
    """BIRL: the chains' convergence; IDM: its parameters; the fold's sizes."""
    converged: bool | None
    """BIRL: whether the chains converged; ``None`` for the baselines."""
    learned_reward: np.ndarray | None
    """BIRL: the posterior-mean reward (S,)."""
    wall_time: float
    """Seconds of the whole fold (fit and driving), shared by its methods."""
    result: DrivingResult = DrivingResult()

    def row(self) -> dict[str, Any]:
        """The trial's record (JSON-able)."""
        row = {
            "domain": self.domain, "setting": self.setting, "trial": self.trial,
            "method": self.method, "label": self.label, "root_seed": self.root_seed,
            "fold": self.fold, "folds": self.folds,
            **{k: _plain(v) for k, v in self.metrics.items()},
            "converged": self.converged, "wall_time": float(self.wall_time),
            "diagnostics": {k: _plain(v) for k, v in self.diagnostics.items()},
            "test_ids": [_plain(i) for i in self.test_ids],
            "held_out": [{k: _plain(v) for k, v in r.items()} for r in self.held_out],
            "learned_reward": (None if self.learned_reward is None
                               else np.asarray(self.learned_reward, float).tolist()),
        }  # fmt: skip
        if self.converged is False:
            d = self.diagnostics
            row["warning"] = (
                f"NOT CONVERGED: the BIRL chains stopped at the cap with worst R-hat "
                f"{d.get('rhat_max', float('nan')):.3g} (threshold {d.get('rhat_threshold')}) "
                f"and least bulk ESS {d.get('ess_bulk_min', float('nan')):.0f} (threshold "
                f"{d.get('ess_threshold')})"
            )
        return row


_COUNTS = ("segments", "scenarios", "collisions", "closer_than_idm")


def _number(key: str, v):
    v = float(v)
    return int(v) if key in _COUNTS and np.isfinite(v) else v


def _plain(v):
    if isinstance(v, np.generic):
        return v.item()
    return v


# ----------------------------------------------------------------------------- the run folder
class DrivingRunFolder(RunFolder):
    """A run folder of a driving domain: its records hold the domain's metrics, not ILE."""

    def __init__(self, root, domain: str):
        super().__init__(root)
        self.domain = domain
        self.record_keys = ("setting", "trial", "method", "fold", *DOMAINS[domain].metrics)

    def _check_record(self, path, posteriors: bool):
        def bad(reason):
            return None, BadArtefact(str(path), reason, str(path))

        try:
            row = read_json(path)
        except CorruptFileError as err:
            return bad(err.reason)
        except OSError as err:
            return bad(f"cannot be read ({type(err).__name__}: {err})")
        if not isinstance(row, dict):
            return bad(f"not a trial record (a JSON {type(row).__name__}, expected an object)")
        missing = [k for k in self.record_keys if k not in row]
        if missing:
            return bad(f"not a complete {self.domain} trial record (no {', '.join(missing)})")
        try:
            key = (int(row["setting"]), int(row["trial"]), str(row["method"]))
        except (TypeError, ValueError) as err:
            return bad(f"not a trial record ({err})")
        if self.result_path(*key) != path:
            return bad(
                f"the record of setting {key[0]} trial {key[1]} {key[2]} is not at its place "
                f"({self.result_path(*key)})"
            )
        return key, None

    def learned_reward(self, setting: int, trial: int, method: str) -> np.ndarray:
        """The posterior-mean reward of a BIRL method's record (empty for a baseline)."""
        row = read_json(self.result_path(setting, trial, method))
        return np.asarray(row.get("learned_reward") or [], dtype=float)


# ----------------------------------------------------------------------------- folds
def _folds(config, n: int) -> int:
    folds = 5 if config.folds is None else config.folds
    if isinstance(folds, bool) or not isinstance(folds, int | np.integer):
        raise TypeError(f"folds must be an integer; got {folds!r}")
    if not 2 <= int(folds) <= n:
        raise ValueError(f"folds must be in [2, {n}] (the units cross-validated); got {folds}")
    return int(folds)


def _check_fold(trial, folds: int) -> int:
    if isinstance(trial, bool) or not isinstance(trial, int | np.integer) or trial < 0:
        raise ValueError(f"trial must be an integer >= 0; got {trial!r}")
    if trial >= folds:
        raise ValueError(
            f"trial {trial} is not a fold of the {folds}-fold cross-validation (trials are "
            f"folds 0..{folds - 1}; set folds in the trial configuration)"
        )
    return int(trial)


def _birl(config):
    return trial_birl_config() if config.birl is None else config.birl


def _outcomes(domain, setting, trial, methods, root_seed, folds, labels, per_unit, summary,
              unit, test_ids, fit, idm_diag, wall) -> tuple:  # fmt: skip
    """One :class:`DrivingOutcome` per method from the fold's tables."""
    spec = DOMAINS[domain]
    summary = summary.set_index("method")
    conv = dict(fit.convergence or {})
    birl_diag = dict(conv, acceptance_rate=fit.acceptance_rate, solver_calls=fit.solver_calls,
                     birl_wall_s=fit.wall_s)  # fmt: skip
    out = []
    for name in methods:
        label = labels[name]
        if label not in summary.index:
            raise ValueError(
                f"{domain}: the fit produced no {label!r} ({name}); "
                + ("set predictive_draws > 0 in the BIRL configuration"
                   if name == "birl-predictive" else "")
            )  # fmt: skip
        row = summary.loc[label]
        metrics = {k: _number(k, row[k]) if k in row.index else float("nan")
                   for k in spec.metrics}  # fmt: skip
        is_birl = name.startswith("birl-")
        rows = per_unit.loc[per_unit["method"] == label].drop(columns=["method"])
        out.append(DrivingOutcome(
            domain=domain, setting=int(setting), trial=int(trial), method=name, label=label,
            root_seed=int(root_seed), fold=int(trial), folds=int(folds), metrics=metrics,
            held_out=rows.to_dict("records"), test_ids=sorted(test_ids),
            diagnostics=(birl_diag if is_birl else idm_diag if name == "idm" else {})
            | {f"test_{unit}": len(test_ids)},
            converged=bool(conv.get("converged", False)) if is_birl else None,
            learned_reward=np.asarray(fit.reward_mean) if is_birl else None,
            wall_time=wall,
        ))  # fmt: skip
    return tuple(out)


def carfollowing_trials(setting, trial, methods, root_seed=0, config=None) -> tuple:
    """Fold ``trial`` of the car-following cross-validation; one outcome per method."""
    from birl.domains.carfollowing import check_pairs, read_pairs_file
    from birl.experiments.carfollowing import evaluate_fit, fit_carfollowing, summarise_metrics

    t0 = time.perf_counter()
    config = CarFollowingTrialConfig() if config is None else config
    if not isinstance(config, CarFollowingTrialConfig):
        raise TypeError(f"a carfollowing trial takes a CarFollowingTrialConfig; got {config!r}")
    df = read_pairs_file(config.pairs)
    if config.max_seconds is not None:
        df = df.loc[df["time"] < float(config.max_seconds)]
    ids = sorted(df["pair_id"].unique().tolist())
    if config.max_pairs is not None:
        ids = ids[: int(config.max_pairs)]
        df = df.loc[df["pair_id"].isin(ids)]
    df = df.reset_index(drop=True)
    folds = _folds(config, len(ids))
    k = _check_fold(trial, folds)
    groups = np.array_split(np.random.default_rng(root_seed).permutation(len(ids)), folds)
    test_ids = {ids[i] for i in groups[k]}
    held = df["pair_id"].isin(test_ids)
    train, test = check_pairs(df.loc[~held], "train"), check_pairs(df.loc[held], "test")
    fit = fit_carfollowing(train, seed=int(root_seed) + k, config=config.config,
                           birl=_birl(config), idm_starts=config.idm_starts,
                           idm_max_nfev=config.idm_max_nfev)  # fmt: skip
    metrics, _, _ = evaluate_fit(fit, test)
    summary = summarise_metrics(metrics)
    idm = dict(dataclasses.asdict(fit.idm), train_rmse_gap_m=fit.idm_info["rmse_gap_m"],
               train_rmse_speed_mps=fit.idm_info["rmse_speed_mps"],
               idm_starts=fit.idm_info["num_starts"])  # fmt: skip
    idm["train_pairs"] = len(fit.train_ids)
    return _outcomes("carfollowing", setting, k, methods, root_seed, folds, CARFOLLOWING_METHODS,
                     metrics, summary, "pairs", test_ids, fit.birl, idm,
                     time.perf_counter() - t0)  # fmt: skip


def merge_trials(setting, trial, methods, root_seed=0, config=None) -> tuple:
    """Fold ``trial`` of the merge's leave-scenarios-out cross-validation; one outcome per
    method (the body of :func:`~birl.experiments.highway.crossvalidate_highway` for fold k)."""
    import jax
    import pandas as pd

    from birl.domains.highway import (
        HighwayConfig,
        build_highway_model,
        merge_episode,
        scenario_arrays,
        shipped_simulation,
    )
    from birl.domains.highway_extract import ABCScenarios, read_scenarios
    from birl.domains.idm import BehaviourCloning, calibrate_idm
    from birl.experiments.driving import fit_birl
    from birl.experiments.highway import (
        IDM_TRAIN,
        evaluate_scenario,
        pooled_demonstrations,
        scenario_folds,
        summarise_merge_metrics,
    )

    t0 = time.perf_counter()
    config = MergeTrialConfig() if config is None else config
    if not isinstance(config, MergeTrialConfig):
        raise TypeError(f"a merge trial takes a MergeTrialConfig; got {config!r}")
    data = config.data if config.data is not None else shipped_simulation()
    if data is None:
        raise FileNotFoundError(
            "no simulated I-80 file under birl/data/i80_sim/; set data in the MergeTrialConfig "
            "(an NGSIM file)"
        )
    hw = HighwayConfig() if config.config is None else config.config
    birl = _birl(config)
    abc = data if isinstance(data, ABCScenarios) else read_scenarios(data, smooth=config.smooth)
    lane = int(abc.scenarios.attrs.get("merge_lane", 6))
    traj = abc.risk_prone.trajectories
    window = config.window_s
    shown = traj if window is None else traj.loc[traj["t"].between(*window)]
    arrays = {int(s): scenario_arrays(shown, s) for s in shown["scenario_id"].unique()}
    arrays = {s: a for s, a in arrays.items() if len(a["t"]) > 2 * hw.hold}
    ids = sorted(arrays, key=lambda s: (-len(arrays[s]["t"]), s))[: config.max_scenarios]
    folds = _folds(config, len(ids))
    k = _check_fold(trial, folds)
    fold_of = scenario_folds(ids, folds, root_seed)
    key = jax.random.split(jax.random.key(int(root_seed)), folds)[k]
    train = sorted(s for s in ids if fold_of[s] != k)
    test = sorted(s for s in ids if fold_of[s] == k)
    model = build_highway_model(traj.loc[traj["scenario_id"].isin(train)], config=hw,
                                rng=np.random.default_rng(int(root_seed) + k))  # fmt: skip
    demos = pooled_demonstrations([arrays[s] for s in train], hold=hw.hold, binning=model.binning)
    fit = fit_birl(model.problem, demos, key, config=birl,
                   label=f"merge BIRL fold {k + 1}/{folds}")  # fmt: skip
    episodes = [merge_episode(arrays[s], merge_lane=lane, id=s) for s in train]
    idm = calibrate_idm(episodes, units="ft", num_starts=config.idm_starts, seed=int(root_seed) + k)
    bc = BehaviourCloning.fit(demos.states, demos.actions, num_states=model.binning.num_states)
    frames = [
        evaluate_scenario(arrays[s], fit=fit, binning=model.binning, hold=hw.hold, idm=idm, bc=bc,
                          merge_lane=lane, scenario_id=s, idm_label=IDM_TRAIN).metrics
        for s in test
    ]  # fmt: skip
    metrics = pd.concat(frames, ignore_index=True).rename(columns={"scenario_id": "scenario"})
    summary = summarise_merge_metrics(metrics, reference=IDM_TRAIN)
    idm_diag = dict(dataclasses.asdict(idm.params), train_rmse_gap_ft=idm.rmse_gap,
                    train_scenarios=len(train), demonstrations=demos.num_pairs)  # fmt: skip
    return _outcomes("merge", setting, k, methods, root_seed, folds, MERGE_METHODS, metrics,
                     summary, "scenarios", test, fit, idm_diag,
                     time.perf_counter() - t0)  # fmt: skip


# ----------------------------------------------------------------------------- summary, report
SUMMARY_METRICS = {
    "carfollowing": ("mean_rmse_gap_m", "median_rmse_gap_m", "mean_rmse_speed_mps",
                     "median_rmse_speed_mps"),
    "merge": ("mean_rmse_y_ft", "median_rmse_y_ft"),
}  # fmt: skip
"""The metrics of a driving run's per-method table (:func:`summarise_run`)."""


def summarise_run(results, domain: str):
    """Per method over a driving run's trials (folds): trials, mean and median over trials of
    :data:`SUMMARY_METRICS`, collisions (sum), held-out units, and for BIRL the share of
    trials whose chains converged (``NaN`` for the baselines).

    ``results``: :meth:`RunFolder.results` of the run (one row per trial × method).
    """
    import pandas as pd

    if results.empty:
        return pd.DataFrame(columns=["method", "trials"])
    unit = "segments" if domain == "carfollowing" else "scenarios"
    rows = []
    for method, g in results.groupby("method", sort=False):
        row = {"method": method, "trials": len(g), unit: int(g[unit].sum())}
        for m in SUMMARY_METRICS[domain]:
            row[f"{m} (mean over trials)"] = float(g[m].mean())
            row[f"{m} (median over trials)"] = float(g[m].median())
        row["collisions"] = int(g["collisions"].sum())
        conv = g["converged"] if "converged" in g else pd.Series([None] * len(g))
        known = conv.dropna()
        row["converged share"] = float(known.astype(bool).mean()) if len(known) else float("nan")
        rows.append(row)
    return pd.DataFrame(rows)


def build_driving_report(run_dir, out_dir=None):
    """The report of a driving run folder: a per-method summary table over its trials
    (:func:`summarise_run`), the per-trial table and the chains' convergence, as an HTML page
    (:func:`birl.reports.write_html_report`). Returns the path of ``index.html``."""
    from pathlib import Path

    from birl.reports import TableBlock, write_html_report

    root = Path(run_dir)
    manifest = RunFolder(root).manifest()
    config = manifest["config"]
    domain = config["domain"]
    folder = DrivingRunFolder(root, domain)
    results = folder.results().drop(columns=["held_out", "test_ids"], errors="ignore")
    if results.empty:
        raise ValueError(f"{str(root)!r} has no finished trial to report")
    summary = summarise_run(results, domain)
    out = Path(out_dir) if out_dir is not None else root / "report"
    out.mkdir(parents=True, exist_ok=True)
    keep = ["trial", "method", *SUMMARY_METRICS[domain], "collisions", "converged",
            "diag_rhat_max", "diag_ess_bulk_min", "wall_time"]  # fmt: skip
    per_trial = results[[c for c in keep if c in results.columns]]
    birl = results.loc[results["method"].str.startswith("birl-")]
    trials = birl.drop_duplicates("trial")
    conv = None
    if not trials.empty and "diag_rhat_max" in trials:
        conv = dict(
            converged=bool(trials["converged"].astype(bool).all()),
            rhat_max=float(trials["diag_rhat_max"].astype(float).max()),
            ess_bulk_min=float(trials["diag_ess_bulk_min"].astype(float).min()),
            rhat_threshold=float(trials["diag_rhat_threshold"].iloc[0]),
            ess_threshold=float(trials["diag_ess_threshold"].iloc[0]),
            detail=f"{int(trials['converged'].astype(bool).sum())} of {len(trials)} folds' "
            "BIRL chains converged",
        )
    failures = folder.failures()
    what = DOMAINS[domain]
    intro = (
        f"{what.description}. A trial is {what.trial}. {config['trials']} trials (folds of "
        f"{config['domain_config'].get('folds')}), root seed {config['root_seed']}; "
        f"{len(results)} method × trial records, {len(failures)} failed."
    )
    caption = ("Per method: mean and median over the trials (folds) of each fold's mean and "
               "median over its held-out units; collisions summed; the share of folds whose "
               "BIRL chains converged.")  # fmt: skip
    sections = [
        ("Summary per method", [TableBlock(summary, caption=caption, name="summary")]),
        ("Per trial", [TableBlock(per_trial, caption="One row per fold × method.",
                                  name="trials")]),
    ]  # fmt: skip
    links = [("summary per method", "summary.csv"), ("one row per trial", "trials.csv")]
    return Path(write_html_report(out, title=f"birl experiment {domain}", sections=sections,
                                  intro=intro, convergence=conv, links=links))  # fmt: skip
