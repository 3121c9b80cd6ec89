"""Car following on real I-80 pairs: fit on training pairs, save, score on any pairs.

:func:`fit_carfollowing` learns everything from the **training pairs only**: the state bins
(:func:`~birl.domains.carfollowing.fit_binning`), the transition model, the demonstrations,
the BIRL posterior (:func:`birl.experiments.driving.fit_birl`, chains run until converged or
a cap), IDM by trajectory least squares from several starts in a physical box
(:func:`~birl.domains.idm.calibrate_idm`) and behaviour cloning. The fit is saved to a folder
(:func:`save_fit`: ``fit.json`` and ``fit.npz``) that :func:`evaluate_fit` needs alone to score
it on any pairs file.

Methods scored: the learned policy driven by its Boltzmann mean, its optimal candidate and its
posterior predictive mean (:data:`~birl.experiments.driving.BIRL_METHODS`), each held for the
decision step Δt; IDM (evaluated every frame); constant speed; behaviour cloning (held for Δt).
Per segment: the RMSE of the net gap and of the speed against the real follower, and whether
the simulated gap went below 0 (``collision``). The summary pairs every method with IDM over
the segments (two-sided Wilcoxon signed-rank test of the gap RMSE; segments where it is
closer than IDM).

Outputs of :func:`run_carfollowing` and :func:`evaluate_carfollowing` in ``out_dir``:
``metrics.csv`` (one row per segment × method: ``method, segment_id, rmse_gap_m,
rmse_speed_mps, collision`` and ``final_gap_error_m, min_gap_m, duration_s``),
``summary.csv``, ``carfollowing_spacing.png``, ``carfollowing_reward.png`` and ``index.html``.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import time
import warnings
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import numpy as np
import pandas as pd

from birl._validate import check_int
from birl.domains.carfollowing import (
    CarFollowingConfig,
    build_carfollowing_model,
    fit_binning,
    load_segments,
    read_pairs_file,
    segment_demonstrations,
    segment_episodes,
    split_pairs,
)
from birl.domains.idm import (
    BehaviourCloning,
    Binning,
    IDMParams,
    calibrate_idm,
    constant_speed_controller,
    evaluate_followers,
    idm_controller,
)
from birl.experiments.affinity import pin_next_core
from birl.experiments.carfollowing_features import (
    DEFAULT_FEATURES,
    FEATURE_METHOD,
    FeatureBIRLConfig,
    FeatureFollower,
    fit_feature_follower,
)
from birl.experiments.carfollowing_resume import job_signature, mark_fold, saved_fold
from birl.experiments.driving import BIRL_METHODS, BIRLFit, DrivingBIRLConfig, fit_birl
from birl.inference.converge import NotConvergedWarning

_HOW_IT_RAN = ("progress", "nuts_chain_method")  # not saved: how a fit ran, not what it fitted

__all__ = [
    "FIT_FORMAT",
    "IDM_METHOD",
    "CarFollowingFit",
    "CarFollowingResult",
    "crossvalidate_carfollowing",
    "evaluate_carfollowing",
    "evaluate_fit",
    "fit_carfollowing",
    "load_fit",
    "run_carfollowing",
    "save_fit",
    "summarise_metrics",
]

FIT_FORMAT = "birl.carfollowing-fit/1"
"""Format tag of ``fit.json``."""
IDM_METHOD = "IDM (calibrated on train)"
METRIC_COLUMNS = ["method", "segment_id", "rmse_gap_m", "rmse_speed_mps", "collision"]


@dataclass(frozen=True, eq=False)
class CarFollowingFit:
    """Everything learned from the training pairs; what :func:`evaluate_fit` drives."""

    config: CarFollowingConfig
    """The problem's choices, ``binning`` the one fitted on the training frames."""
    birl_config: DrivingBIRLConfig
    birl: BIRLFit
    idm: IDMParams
    idm_info: dict
    """``rmse_gap_m``, ``rmse_speed_mps``, ``cost``, ``num_starts``, ``bounds``, ``starts``."""
    bc: BehaviourCloning
    train_ids: list
    """Training pair ids."""
    seed: int
    transition: np.ndarray | None = None
    """(S, K, S) the transition model (kept for inspection; driving needs only the actions)."""
    demo_states: np.ndarray | None = None
    """(M,) training demonstration states."""
    features: FeatureFollower | None = None
    """The continuous-feature follower (:mod:`birl.experiments.carfollowing_features`), if
    fitted: driven as :data:`~birl.experiments.carfollowing_features.FEATURE_METHOD`."""

    @property
    def binning(self) -> Binning:
        return self.config.binning

    def controllers(self) -> tuple[dict, dict]:
        """``({method: factory stacked -> controller}, {method: hold in frames})``."""
        b, h = self.binning, self.config.hold
        ctl = {
            BIRL_METHODS[k]: partial(_policy_controller, self.birl.actions(k), b)
            for k in self.birl.kinds
        }
        ctl[IDM_METHOD] = lambda st: idm_controller(
            self.idm, st["y_lead"], st["v_lead"], st["len_lead"]
        )
        ctl["constant speed"] = lambda st: constant_speed_controller()
        ctl["behaviour cloning"] = partial(_policy_controller, self.bc.means, b)
        holds = {k: (1 if k == IDM_METHOD else h) for k in ctl}
        if self.features is not None:
            ctl[FEATURE_METHOD] = self.features.controller
            holds[FEATURE_METHOD] = self.features.hold
        return ctl, holds


def _policy_controller(action, binning: Binning, st):
    def control(k, y, v):
        gap = st["y_lead"][:, k] - st["len_lead"][:, k] - y
        vals = np.stack([gap, v - st["v_lead"][:, k], v], axis=-1)
        return action[binning.index(np.nan_to_num(vals))]

    return control


def fit_carfollowing(train: pd.DataFrame, *, seed: int = 0,
                     config: CarFollowingConfig | None = None,
                     birl: DrivingBIRLConfig | None = None, idm_starts: int = 6,
                     idm_max_nfev: int = 60,
                     features: FeatureBIRLConfig | None = DEFAULT_FEATURES,
                     ) -> CarFollowingFit:  # fmt: skip
    """Fit bins, transition model, BIRL, IDM and behaviour cloning on training pairs only.

    Parameters
    ----------
    train : DataFrame
        Training pairs (:func:`~birl.domains.carfollowing.read_pairs_file` output, metres).
    seed : int
        Seeds the transition estimate (``np.random.default_rng(seed)``), the chains
        (``jax.random.key(seed)``) and IDM's Latin-hypercube starts.
    config : CarFollowingConfig, optional
        With ``fit_bins`` (default) its ``binning`` is replaced by the training quantiles'.
    birl : DrivingBIRLConfig, optional
    idm_starts, idm_max_nfev
        IDM least-squares starts (box :meth:`~birl.domains.idm.IDMParams.physical_bounds`)
        and residual evaluations per start.
    features : FeatureBIRLConfig or None
        The continuous-feature follower's settings
        (:func:`~birl.experiments.carfollowing_features.fit_feature_follower`, seeded ``seed``);
        ``None``: not fitted.
    """
    import jax

    config = CarFollowingConfig() if config is None else config
    birl = DrivingBIRLConfig() if birl is None else birl
    seg = load_segments(train, min_segment_s=config.min_segment_s)
    if seg.empty:
        raise ValueError(
            f"no training segment of at least min_segment_s = {config.min_segment_s} s"
        )
    if config.fit_bins:
        config = dataclasses.replace(config, binning=fit_binning(seg))
    problem, _ = build_carfollowing_model(seg, config=config, rng=np.random.default_rng(seed))
    demos = segment_demonstrations(seg, config)
    fit = fit_birl(problem, demos, jax.random.key(seed), config=birl, label="car following BIRL")
    lo, hi = IDMParams.physical_bounds("m")
    idm = calibrate_idm(segment_episodes(seg), units="m", bounds=(lo, hi), num_starts=idm_starts,
                        max_nfev=idm_max_nfev, seed=seed)  # fmt: skip
    info = dict(
        rmse_gap_m=idm.rmse_gap,
        rmse_speed_mps=idm.rmse_speed,
        cost=idm.cost,
        num_starts=int(idm_starts),
        bounds=[lo.tolist(), hi.tolist()],
        starts=[dict(start=s.tolist(), end=e.tolist(), cost=c) for s, e, c in idm.starts],
    )
    s, a = demos.pairs()
    bc = BehaviourCloning.fit(s, a, num_states=config.binning.num_states)
    follower = None if features is None else fit_feature_follower(seg, seed=seed, config=features)
    return CarFollowingFit(config=config, birl_config=birl, birl=fit, idm=idm.params,
                           idm_info=info, bc=bc, train_ids=sorted(seg["pair_id"].unique().tolist()),
                           seed=int(seed), transition=np.asarray(problem.transition),
                           demo_states=np.asarray(s), features=follower)  # fmt: skip


# ----------------------------------------------------------------------------- saving


def _config_dict(config: CarFollowingConfig) -> dict:
    d = {f.name: getattr(config, f.name) for f in dataclasses.fields(config) if f.name != "binning"}
    b = config.binning
    d["binning"] = dict(names=list(b.names), edges=[list(e) for e in b.edges],
                        limits=[list(x) for x in b.limits])  # fmt: skip
    return d


def save_fit(fit: CarFollowingFit, fit_dir) -> Path:
    """Write ``fit.json`` (choices, IDM, convergence) and ``fit.npz`` (arrays) into ``fit_dir``.

    Nothing of the wall time or of the test pairs goes in: two fits on the same training
    pairs with the same seed write identical files.
    """
    out = Path(fit_dir)
    out.mkdir(parents=True, exist_ok=True)
    f = fit.birl
    meta = dict(
        format=FIT_FORMAT,
        seed=fit.seed,
        config=_config_dict(fit.config),
        birl_config=dataclasses.asdict(fit.birl_config) | dict.fromkeys(_HOW_IT_RAN),
        convergence=f.convergence,
        acceptance_rate=f.acceptance_rate,
        solver_calls=f.solver_calls,
        alpha=f.alpha,
        idm=dict(dataclasses.asdict(fit.idm), **fit.idm_info),
        bc_fallback=fit.bc.fallback,
        train_ids=list(fit.train_ids),
        methods=[BIRL_METHODS[k] for k in f.kinds],
        features=None if fit.features is None else fit.features.meta(),
    )
    (out / "fit.json").write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
    arrays = dict(draws=f.draws, reward_mean=f.reward_mean, reward_std=f.reward_std, q=f.q,
                  policy=f.policy, action=f.action, boltzmann_action=f.boltzmann_action,
                  bc_means=fit.bc.means, bc_counts=fit.bc.counts)  # fmt: skip
    if f.predictive_action is not None:
        arrays["predictive_action"] = f.predictive_action
    if fit.transition is not None:
        arrays["transition"] = fit.transition
    if fit.demo_states is not None:
        arrays["demo_states"] = fit.demo_states
    if fit.features is not None:
        arrays.update(fit.features.arrays())
    np.savez_compressed(out / "fit.npz", **arrays)
    return out


def load_fit(fit_dir) -> CarFollowingFit:
    """Read a folder written by :func:`save_fit`."""
    d = Path(fit_dir)
    if not (d / "fit.json").is_file() or not (d / "fit.npz").is_file():
        raise FileNotFoundError(
            f"{d} holds no saved car-following fit (fit.json and fit.npz); write one with "
            "`birl carfollowing fit --out FOLDER`"
        )
    meta = json.loads((d / "fit.json").read_text())
    if meta.get("format") != FIT_FORMAT:
        raise ValueError(
            f"{d / 'fit.json'}: format {meta.get('format')!r}; expected {FIT_FORMAT!r}"
        )
    with np.load(d / "fit.npz") as z:
        arr = {k: z[k] for k in z.files}
    cfg = dict(meta["config"])
    b = cfg.pop("binning")
    binning = Binning(names=tuple(b["names"]), edges=tuple(tuple(e) for e in b["edges"]),
                      limits=tuple(tuple(x) for x in b["limits"]))  # fmt: skip
    config = CarFollowingConfig(binning=binning, **cfg)
    bcfg = {k: v for k, v in meta["birl_config"].items() if k not in _HOW_IT_RAN}
    fields = {f.name for f in dataclasses.fields(IDMParams)}
    idm = IDMParams(**{k: v for k, v in meta["idm"].items() if k in fields})
    info = {k: v for k, v in meta["idm"].items() if k not in fields}
    birl = BIRLFit(draws=arr["draws"], reward_mean=arr["reward_mean"], reward_std=arr["reward_std"],
                   q=arr["q"], policy=arr["policy"], action=arr["action"],
                   boltzmann_action=arr["boltzmann_action"], sample_stats={}, wall_s=float("nan"),
                   alpha=float(meta["alpha"]), predictive_action=arr.get("predictive_action"),
                   convergence=meta["convergence"], acceptance_rate=meta["acceptance_rate"],
                   solver_calls=int(meta["solver_calls"]))  # fmt: skip
    bc = BehaviourCloning(means=arr["bc_means"], counts=arr["bc_counts"],
                          fallback=float(meta["bc_fallback"]))  # fmt: skip
    return CarFollowingFit(config=config, birl_config=DrivingBIRLConfig(**bcfg, progress=False),
                           birl=birl, idm=idm, idm_info=info, bc=bc,
                           train_ids=list(meta["train_ids"]), seed=int(meta["seed"]),
                           transition=arr.get("transition"),
                           demo_states=arr.get("demo_states"),
                           features=None if meta.get("features") is None else
                           FeatureFollower.from_saved(meta["features"], arr))  # fmt: skip


# ----------------------------------------------------------------------------- scoring


def evaluate_fit(fit: CarFollowingFit, pairs: pd.DataFrame):
    """Drive every segment of ``pairs`` with the fit's methods.

    Returns ``(metrics, sims, episodes)``: the per segment × method table
    (:func:`~birl.domains.idm.evaluate_followers`, columns led by :data:`METRIC_COLUMNS`),
    ``{method: (gap (E, n), speed (E, n))}`` and the segments' episodes.
    """
    seg = load_segments(pairs, min_segment_s=fit.config.min_segment_s)
    if seg.empty:
        raise ValueError(
            f"no segment of at least min_segment_s = {fit.config.min_segment_s} s to score"
        )
    episodes = segment_episodes(seg)
    controllers, holds = fit.controllers()
    metrics, sims = evaluate_followers(episodes, controllers, hold=holds)
    rest = [c for c in metrics.columns if c not in METRIC_COLUMNS]
    return metrics[METRIC_COLUMNS + rest], sims, episodes


def summarise_metrics(metrics: pd.DataFrame, *, reference: str = IDM_METHOD) -> pd.DataFrame:
    """Per method: segments, mean and median gap and speed RMSE, collisions, and against
    ``reference`` over the same segments: segments where it is closer (gap RMSE) and the
    two-sided Wilcoxon signed-rank p-value of the paired gap RMSEs (NaN for the reference)."""
    from scipy.stats import wilcoxon

    g = metrics.groupby("method", sort=False)
    out = g.size().rename("segments").to_frame()
    for c in ("rmse_gap_m", "rmse_speed_mps"):
        out[f"mean_{c}"] = g[c].mean()
        out[f"median_{c}"] = g[c].median()
    out["collisions"] = g["collision"].sum().astype(int)
    wide = metrics.pivot(index="segment_id", columns="method", values="rmse_gap_m")
    closer, pvals = {}, {}
    for m in out.index:
        if m == reference or reference not in wide:
            closer[m], pvals[m] = np.nan, np.nan
            continue
        d = (wide[m] - wide[reference]).dropna()
        closer[m] = int((d < 0).sum())
        pvals[m] = float(wilcoxon(d).pvalue) if len(d) and np.any(d != 0) else np.nan
    out[f"closer_than_{'idm' if reference == IDM_METHOD else 'reference'}"] = pd.Series(closer)
    out["wilcoxon_p_gap_vs_idm" if reference == IDM_METHOD else "wilcoxon_p"] = pd.Series(pvals)
    return out.reset_index()


def _write_outputs(out: Path, fit, metrics, sims, episodes, *, title, intro, notes,
                   figure_pairs) -> tuple[pd.DataFrame, list]:  # fmt: skip
    from birl.reports.carfollowing_report import carfollowing_figures, write_carfollowing_report

    summary = summarise_metrics(metrics)
    metrics.to_csv(out / "metrics.csv", index=False)
    summary.to_csv(out / "summary.csv", index=False)
    figures = carfollowing_figures(out, fit, episodes, sims, figure_pairs,
                                   f"{title}: real vs simulated")  # fmt: skip
    page = write_carfollowing_report(out, title=title, intro=intro, fit=fit, summary=summary,
                                     metrics=metrics, figures=figures, notes=notes)  # fmt: skip
    return summary, [*figures, page]


# ----------------------------------------------------------------------------- drivers


@dataclass(frozen=True, eq=False)
class CarFollowingResult:
    """What :func:`run_carfollowing` or :func:`evaluate_carfollowing` learned and measured."""

    fit: CarFollowingFit
    metrics: pd.DataFrame
    """Per segment × method."""
    summary: pd.DataFrame
    """Per method (:func:`summarise_metrics`)."""
    test_ids: list
    """Scored pair ids."""
    files: list = field(default_factory=list)
    """Figures and the HTML page written."""
    timings: dict = field(default_factory=dict)
    notes: str = ""


def _pairs(frame_or_path, what: str) -> pd.DataFrame:
    if isinstance(frame_or_path, pd.DataFrame):
        from birl.domains.carfollowing import check_pairs

        return check_pairs(frame_or_path, what)
    return read_pairs_file(frame_or_path)


def run_carfollowing(
    out_dir,
    *,
    train=None,
    test=None,
    seed: int = 0,
    train_fraction: float = 0.7,
    config: CarFollowingConfig | None = None,
    birl: DrivingBIRLConfig | None = None,
    idm_starts: int = 6,
    idm_max_nfev: int = 60,
    figure_pairs: int = 4,
    features: FeatureBIRLConfig | None = DEFAULT_FEATURES,
    fit: CarFollowingFit | None = None,
) -> CarFollowingResult:
    """Fit on training pairs, save the fit, score it on test pairs; write the outputs.

    Parameters
    ----------
    out_dir : path
        The fit (``fit.json``, ``fit.npz``), ``metrics.csv``, ``summary.csv``, figures,
        ``index.html`` and ``timings.json``.
    train, test : path, ``"shipped"``, DataFrame or None
        Pairs files in the shipped schema. Both ``None``: the shipped pairs split by a seeded
        permutation of pair ids (``train_fraction``); only ``test``: train on all shipped
        pairs; only ``train``: that file split as the shipped one would be.
    seed : int
        Seeds the split, the transition estimate, the chains and IDM's starts.
    config, birl, idm_starts, idm_max_nfev, features
        As :func:`fit_carfollowing`.
    figure_pairs : int
        Test segments in the spacing figure.
    """
    t0 = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    source = "the shipped pairs"
    if test is None:
        pool = _pairs(train, "train")
        tr_ids, te_ids = split_pairs(pool["pair_id"], train_fraction=train_fraction, seed=seed)
        train_df = pool.loc[pool["pair_id"].isin(tr_ids)]
        test_df = pool.loc[pool["pair_id"].isin(te_ids)]
        source = (f"{'the shipped pairs' if train is None else train}, split by seed {seed} "
                  f"({train_fraction:g} of the pairs to train on)")  # fmt: skip
    else:
        train_df, test_df = _pairs(train, "train"), _pairs(test, "test")
        source = f"train {train if train is not None else 'the shipped pairs'}, test {test}"
    shared = sorted(set(train_df["pair_id"]) & set(test_df["pair_id"]))
    if shared:
        warnings.warn(
            f"{len(shared)} test pairs are also training pairs (e.g. {shared[:3]}): the test "
            "metrics are not out of sample",
            UserWarning,
            stacklevel=2,
        )
    if fit is None:  # else a saved fit of these inputs (a resumed cross-validation fold)
        fit = fit_carfollowing(train_df, seed=seed, config=config, birl=birl,
                               idm_starts=idm_starts, idm_max_nfev=idm_max_nfev,
                               features=features)  # fmt: skip
    t_fit = time.perf_counter()
    save_fit(fit, out)
    metrics, sims, episodes = evaluate_fit(fit, test_df)
    test_ids = sorted(test_df["pair_id"].unique().tolist())
    notes = (
        f"Data: {source}. {len(fit.train_ids)} training pairs, {len(test_ids)} test pairs "
        f"({metrics['segment_id'].nunique()} segments of at least {fit.config.min_segment_s:g} s). "
        f"Bins, candidates, transition model, IDM and behaviour cloning were fitted on the "
        f"training pairs only; seed {seed}."
    )
    intro = (
        "The follower of each held-out pair is driven behind its real, replayed leader from its "
        "real first frame; gap (net spacing) and speed RMSE against the real follower."
    )
    summary, files = _write_outputs(out, fit, metrics, sims, episodes,
                                    title="Car following on held-out I-80 pairs", intro=intro,
                                    notes=notes, figure_pairs=figure_pairs)  # fmt: skip
    timings = dict(fit_s=t_fit - t0, birl_s=fit.birl.wall_s, total_s=time.perf_counter() - t0)
    (out / "timings.json").write_text(json.dumps(timings, indent=1) + "\n")
    return CarFollowingResult(fit, metrics, summary, test_ids, files=files, timings=timings,
                              notes=notes)  # fmt: skip


def evaluate_carfollowing(fit_dir, pairs, out_dir, *, figure_pairs: int = 4) -> CarFollowingResult:
    """Score the fit saved in ``fit_dir`` on ``pairs`` (a path, ``"shipped"`` or a DataFrame);
    write ``metrics.csv``, ``summary.csv``, figures and ``index.html`` into ``out_dir``."""
    t0 = time.perf_counter()
    fit = load_fit(fit_dir)
    df = _pairs(pairs, "pairs")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    metrics, sims, episodes = evaluate_fit(fit, df)
    ids = sorted(df["pair_id"].unique().tolist())
    seen = sorted(set(ids) & set(fit.train_ids))
    notes = (
        f"The fit of {fit_dir} ({len(fit.train_ids)} training pairs, seed {fit.seed}) scored on "
        f"{pairs if not isinstance(pairs, pd.DataFrame) else 'a pairs table'}: {len(ids)} pairs, "
        f"{metrics['segment_id'].nunique()} segments; {len(seen)} of them were training pairs."
    )
    summary, files = _write_outputs(out, fit, metrics, sims, episodes,
                                    title="Car following: a saved fit scored", intro=notes,
                                    notes=notes, figure_pairs=figure_pairs)  # fmt: skip
    return CarFollowingResult(
        fit,
        metrics,
        summary,
        ids,
        files=files,
        timings=dict(total_s=time.perf_counter() - t0),
        notes=notes,
    )


def _run_fold(job: dict, signature: str, resume: bool) -> CarFollowingResult:
    """One cross-validation fold, maybe in a worker process: a finished fold of the same
    inputs is loaded and scored again (:mod:`birl.experiments.carfollowing_resume`)."""
    saved = saved_fold(job["out_dir"], signature, load_fit) if resume else None
    result = run_carfollowing(**job, fit=saved)
    mark_fold(job["out_dir"], signature)
    if saved is not None:  # a fit warns when it ends unconverged; a loaded one warns here
        _warn_unconverged(Path(job["out_dir"]).name, result)
    return result


def _warn_unconverged(fold: str, result: CarFollowingResult):
    c = result.fit.birl.convergence or {}
    if not c.get("converged", False):
        warnings.warn(
            f"{fold}: BIRL chains NOT CONVERGED: worst R-hat {c.get('rhat_max', np.nan):.3f}, "
            f"minimum bulk ESS {c.get('ess_bulk_min', np.nan):.0f}; the fold's BIRL figures "
            "are not a converged posterior",
            NotConvergedWarning,
            stacklevel=3,
        )


def crossvalidate_carfollowing(out_dir, *, pairs=None, folds: int = 5, seed: int = 0,
                               config: CarFollowingConfig | None = None,
                               birl: DrivingBIRLConfig | None = None, idm_starts: int = 6,
                               idm_max_nfev: int = 60, workers: int = 1,
                               features: FeatureBIRLConfig | None = DEFAULT_FEATURES,
                               resume: bool = True) -> CarFollowingResult:  # fmt: skip
    """K-fold cross-validation over pairs: every pair is scored once, by a fit that never saw it.

    The pair ids are cut into ``folds`` groups by a seeded permutation; fold ``k`` trains on
    the others (:func:`run_carfollowing` into ``out_dir/fold-k``) and scores group ``k``.
    ``workers > 1`` fits that many folds at once in spawned processes pinned one per core
    (:mod:`birl.experiments.affinity`); folds are seeded ``seed + k``, whatever ``workers``.
    ``out_dir/metrics.csv`` pools the folds' test metrics (a ``fold`` column added) and
    ``out_dir/summary.csv`` summarises them over all pairs (:func:`summarise_metrics`).
    With ``resume`` a fold that finished in an earlier run of the same inputs is loaded and
    only scored again (:mod:`birl.experiments.carfollowing_resume`), so a killed run goes on.
    """
    df = _pairs(pairs, "pairs")
    ids = sorted(df["pair_id"].unique().tolist())
    if not 2 <= int(folds) <= len(ids):
        raise ValueError(f"folds must be in [2, {len(ids)}] (the pairs); got {folds}")
    perm = np.random.default_rng(seed).permutation(len(ids))
    groups = np.array_split(perm, int(folds))
    out, workers, jobs = Path(out_dir), check_int("workers", workers), []
    out.mkdir(parents=True, exist_ok=True)
    for k, g in enumerate(groups):
        test_ids = {ids[i] for i in g}
        jobs.append(dict(out_dir=out / f"fold-{k}", train=df.loc[~df["pair_id"].isin(test_ids)],
                         test=df.loc[df["pair_id"].isin(test_ids)], seed=seed + k,
                         config=config, birl=birl, idm_starts=idm_starts,
                         idm_max_nfev=idm_max_nfev, features=features))  # fmt: skip
    signatures = [job_signature(job, FIT_FORMAT) for job in jobs]
    if workers == 1 or len(jobs) == 1:
        results = [_run_fold(job, sig, resume) for job, sig in zip(jobs, signatures)]
    else:
        for job in jobs:  # the worker processes fill the cores: no NUTS threads inside them
            job["birl"] = dataclasses.replace(job["birl"] or DrivingBIRLConfig(),
                                              nuts_chain_method="sequential")  # fmt: skip
        spawn = multiprocessing.get_context("spawn")  # not fork: XLA's threads do not survive it
        pool_kw = dict(mp_context=spawn, initializer=pin_next_core, initargs=(spawn.Value("i", 0),))
        with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), **pool_kw) as pool:
            futures = [pool.submit(_run_fold, job, sig, resume)
                       for job, sig in zip(jobs, signatures)]  # fmt: skip
            results = [f.result() for f in futures]
        for k, res in enumerate(results):  # a worker's warnings do not reach this process
            _warn_unconverged(f"fold-{k}", res)
    tables = [res.metrics.assign(fold=k) for k, res in enumerate(results)]
    metrics = pd.concat(tables, ignore_index=True)
    summary = summarise_metrics(metrics)
    metrics.to_csv(out / "metrics.csv", index=False)
    summary.to_csv(out / "summary.csv", index=False)
    conv = [r.fit.birl.convergence or {} for r in results]
    notes = (
        f"{folds}-fold cross-validation over {len(ids)} pairs (seed {seed}); BIRL chains "
        f"converged in {sum(bool(c.get('converged')) for c in conv)} of {folds} folds, worst "
        f"R-hat {max(c.get('rhat_max', np.nan) for c in conv):.3f}, least bulk ESS "
        f"{min(c.get('ess_bulk_min', np.nan) for c in conv):.0f}."
    )
    feat = [r.fit.features.convergence for r in results if r.fit.features is not None]
    if feat:
        notes += (
            f" Continuous-feature BIRL chains converged in {sum(c['converged'] for c in feat)} "
            f"of {len(feat)} folds, worst R-hat {max(c['rhat_max'] for c in feat):.3f}, least "
            f"bulk ESS {min(c['ess_bulk_min'] for c in feat):.0f}."
        )
    (out / "notes.txt").write_text(notes + "\n")
    return CarFollowingResult(results[-1].fit, metrics, summary, ids, notes=notes)
