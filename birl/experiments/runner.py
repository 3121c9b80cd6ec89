"""Sweeps of settings × trials × methods on Dask, resumable trial by trial.

A sweep is a set of independent trials (:func:`birl.experiments.run_trial`), one task each. By
default they run on a ``distributed.LocalCluster`` of ``workers`` processes with one thread
each (BLAS, OpenMP and XLA limited to one thread per process: these problems are small, and
oversubscribed threads made them several times slower); ``scheduler=ADDRESS`` sends them to an
existing cluster instead, and ``workers=0`` runs them one by one in this process.

**Domains** (:data:`birl.experiments.domains.DOMAINS`): ``objectworld`` runs one task per
trial and method (the layout below, ILE and EVD). In ``carfollowing`` and ``merge`` a trial is
a cross-validation fold and one task runs it: one fit scores every method of the sweep, each
written as its own record (the domain's metrics, the chains' convergence; no posterior file,
:mod:`birl.experiments.driving_trials`); a fold that raises is recorded as failed for each of
its methods, and a resumed sweep re-runs a fold that misses any method's record.

**The run folder** (``out``)::

    manifest.json                  the sweep's configuration, written first
    results/s{setting}/{method}/t{trial:04d}.json     one record per finished trial
    posteriors/s{setting}/{method}/t{trial:04d}.nc    posterior draws (BIRL methods, ArviZ)
    failures/s{setting}/{method}/t{trial:04d}.json    error and traceback of a failed trial
    sessions/{time}.json           wall time, workers and machine load of each invocation
    results.parquet, results.csv   all records, rewritten at the end of each invocation

Only this process writes into the folder, each file atomically
(:mod:`birl.storage`), the posterior before the record: a trial is finished
exactly when its record exists. It holds the folder's lock (:meth:`RunFolder.lock`) from
start to end: a second sweep on the same folder is refused (:class:`RunFolderInUse`, naming
the holder's pid and start time) instead of recomputing trials and removing the first one's
temporary files. Killed at any point and started again with the same arguments, a sweep
skips the finished trials and runs the others, so no trial is lost or run twice; temporary
files of writers that are gone are removed. On resume every record and posterior is verified
(:meth:`RunFolder.verify`): a bad one is reported by path (a ``RuntimeWarning``), moved aside
and its trial run again. A folder made with another configuration is refused
(:class:`RunFolderError`, a ``ValueError`` listing the differences). A failed trial is
recorded in ``failures/`` (and retried by the next invocation); :class:`ExperimentResult`
lists the failures, and every trial of the sweep is accounted for as finished or failed.

``scheduler=ADDRESS`` is tried first, for ``scheduler_timeout`` seconds: an address that does
not answer ends the call with :class:`SchedulerUnreachable` before the folder is touched.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import sys
import time
import traceback
import uuid
import warnings
from collections.abc import Iterable
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pandas as pd

from birl import require_extra
from birl.experiments.domains import get_domain
from birl.experiments.folder import (
    MANIFEST_FORMAT,
    RunFolder,
    RunFolderError,
    RunFolderInUse,
    TrialFailure,
)
from birl.experiments.methods import get_method
from birl.experiments.tasks import (  # noqa: F401  (re-exported)
    DEFAULT_SCHEDULER_TIMEOUT,
    WORKER_ENVIRONMENT,
    SchedulerUnreachable,
    TrialTask,
    _check_timeout,
    _run_tasks,
    check_scheduler,
    execute_trial,
)
from birl.experiments.trials import check_domain, domain_settings
from birl.storage import atomic_write, atomic_write_json

__all__ = [
    "DEFAULT_METHODS",
    "MANIFEST_FORMAT",
    "ExperimentResult",
    "RunFolder",
    "RunFolderError",
    "RunFolderInUse",
    "SchedulerUnreachable",
    "TrialFailure",
    "experiment_command",
    "parse_methods",
    "parse_settings",
    "run_experiment",
]

DEFAULT_METHODS = ("birl-exact", "gpirl", "maxent", "zero", "prior")
"""The methods of Table 6.1 (``birl-gp`` and ``birl-trpo``, when available, are added by name:
they compile or solve per trial and cost several times more)."""

SEED_DERIVATION = (
    "numpy SeedSequence(root_seed, spawn_key=(setting, trial, 0)) -> placement seed; "
    "(setting, trial, 1) -> demonstrations key; (setting, trial, 2, crc32(method)) -> "
    "method key (threefry2x32 from two 32-bit words)"
)


# --------------------------------------------------------------------------- parsing
def parse_settings(settings, domain: str = "objectworld") -> tuple[int, ...]:
    """Settings from ``"1-5"``, ``"1,3,5"``, ``"1-3,5"``, an int or a sequence of ints.

    Examples
    --------
    >>> parse_settings("1-3,5")
    (1, 2, 3, 5)
    """
    allowed = domain_settings(domain)
    if isinstance(settings, str):
        out: list[int] = []
        for part in settings.replace(" ", "").split(","):
            try:
                if "-" in part:
                    lo, hi = (int(x) for x in part.split("-"))
                    if lo > hi:
                        raise ValueError
                    out.extend(range(lo, hi + 1))
                else:
                    out.append(int(part))
            except ValueError:
                raise ValueError(
                    f"cannot read settings {settings!r}: expected a range like '1-5', a list "
                    f"like '1,3,5' or both ('1-3,5')"
                ) from None
    elif isinstance(settings, int | np.integer) and not isinstance(settings, bool):
        out = [int(settings)]
    elif isinstance(settings, Iterable):
        out = [int(s) for s in settings]
    else:
        raise TypeError(f"settings must be a string, an int or ints; got {settings!r}")
    bad = [s for s in out if s not in allowed]
    if bad or not out:
        raise ValueError(f"settings {bad or out} not available for {domain!r}; expected {allowed}")
    return tuple(dict.fromkeys(out))


def parse_methods(methods, domain: str = "objectworld") -> tuple[str, ...]:
    """Method names from ``"birl-exact,gpirl"`` or a sequence; unknown names raise ValueError.

    The names are the domain's (:attr:`DomainSpec.check_methods`): Object-World's learners
    (:data:`METHODS`), or the driven methods of ``carfollowing`` and ``merge``
    (``birl-boltzmann``, ``birl-optimal``, ``birl-predictive``, ``idm``, ``constant-speed``,
    ``behaviour-cloning``).
    """
    return get_domain(domain).check_methods(methods)


# --------------------------------------------------------------------------- config
def _config_dict(config) -> dict:
    plain = dataclasses.asdict(config) if dataclasses.is_dataclass(config) else dict(config)
    return json.loads(json.dumps(plain, default=repr))


# --------------------------------------------------------------------------- the sweep
@dataclasses.dataclass(frozen=True)
class ExperimentResult:
    """The state of a sweep after :func:`run_experiment`."""

    run_dir: Path
    """The run folder."""
    results: pd.DataFrame
    """One row per finished trial (:meth:`RunFolder.results`)."""
    failures: tuple[TrialFailure, ...]
    """Trials that raised (their records are in ``failures/``)."""
    num_run: int
    """Trials run by this call (finished or failed)."""
    num_skipped: int
    """Trials found finished in the folder and skipped."""
    wall_time: float
    """Seconds this call took."""
    recomputed: tuple[str, ...] = ()
    """Bad files found on resume (:meth:`RunFolder.verify`) whose trials ran again."""
    domain: str = "objectworld"

    @property
    def ok(self) -> bool:
        """Every trial of the sweep finished."""
        return not self.failures

    def table(self, metric: str = "ile_p1"):
        """The settings × methods :func:`birl.reports.ile_table` of ``metric``."""
        from birl.reports import ile_table

        return ile_table(self.results, metric=metric)

    def summary(self):
        """A driving run's per-method table over its trials (folds):
        :func:`~birl.experiments.driving_trials.summarise_run`."""
        from birl.experiments.driving_trials import summarise_run

        return summarise_run(self.results, self.domain)


def _load_average() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except (AttributeError, OSError):
        return None


def run_experiment(
    domain: str = "objectworld",
    settings=None,
    trials: int | None = None,
    methods=None,
    out="runs/table61",
    root_seed: int = 0,
    scheduler: str | None = None,
    workers: int = 2,
    progress: bool = True,
    method_configs: dict | None = None,
    scheduler_timeout: float = DEFAULT_SCHEDULER_TIMEOUT,
    domain_config=None,
) -> ExperimentResult:
    """Run (or resume) a sweep of ``settings × trials × methods``; see the module docstring.

    Parameters
    ----------
    domain : str
        A name in :data:`birl.experiments.domains.DOMAINS`: ``"objectworld"`` (the thesis
        Object-World), ``"carfollowing"`` or ``"merge"`` (a trial is a cross-validation fold,
        :mod:`birl.experiments.driving_trials`).
    settings : str, int or sequence of int, optional
        Table rows, e.g. ``(1, 2, 3, 4, 5)`` or ``"1-5"`` (:func:`parse_settings`); default
        all of the domain's (Object-World 1..5, the driving domains 1).
    trials : int, optional
        Trials per setting, numbered ``0..trials-1``; default the domain's (Object-World 100;
        the driving domains 5: the folds). In a driving domain trial ``k`` is fold ``k`` of a
        ``K``-fold cross-validation with ``K = domain_config.folds``, or ``K = trials`` when
        that is ``None``.
    methods : str or sequence of str, optional
        Method names of the domain (:func:`parse_methods`); default the domain's
        (Object-World :data:`DEFAULT_METHODS`; the driving domains the three BIRL drivings
        and IDM).
    out : str or PathLike
        The run folder (created; an existing one is resumed).
    root_seed : int
        The one seed every trial's seeds derive from (:mod:`birl.experiments.trials`).
    scheduler : str, optional
        Address of a running Dask scheduler (its workers must reach ``out`` only through the
        results sent back: this process writes every file).
    workers : int
        Processes of the local cluster (one thread each) when ``scheduler`` is None; ``0``
        runs the trials in this process, one after the other.
    progress : bool
        Show a progress bar over trials (tqdm).
    method_configs : dict, optional
        Object-World: method name → configuration replacing the registered default (recorded
        in the manifest).
    domain_config : optional
        A driving domain's trial configuration
        (:class:`~birl.experiments.driving_trials.CarFollowingTrialConfig`,
        :class:`~birl.experiments.driving_trials.MergeTrialConfig`; default the domain's),
        recorded in the manifest with its chains' settings resolved.
    scheduler_timeout : float
        Seconds to wait for ``scheduler`` to answer (:func:`check_scheduler`).

    Returns
    -------
    ExperimentResult

    Raises
    ------
    RunFolderInUse
        Another sweep holds the folder's lock.
    RunFolderError
        ``out`` is a file, is under a file, is a folder of something else or holds a run of
        another configuration.
    SchedulerUnreachable
        ``scheduler`` cannot be read or does not answer within ``scheduler_timeout``.
    birl.MissingExtraError
        ``workers > 0`` or a ``scheduler`` without dask and distributed installed (the
        ``experiments`` extra).
    """
    start = time.perf_counter()
    load_start = _load_average()
    started = datetime.now(UTC).isoformat(timespec="seconds")
    domain = check_domain(domain)
    spec = get_domain(domain)
    settings = parse_settings(spec.settings if settings is None else settings, domain)
    methods = parse_methods(spec.default_methods if methods is None else methods, domain)
    trials = spec.default_trials if trials is None else trials
    if isinstance(trials, bool) or not isinstance(trials, int | np.integer) or trials < 1:
        raise ValueError(f"trials must be an integer >= 1; got {trials!r}")
    if isinstance(workers, bool) or not isinstance(workers, int | np.integer) or workers < 0:
        raise ValueError(f"workers must be an integer >= 0; got {workers!r}")
    if isinstance(root_seed, bool) or not isinstance(root_seed, int | np.integer) or root_seed < 0:
        raise ValueError(f"root_seed must be an integer >= 0; got {root_seed!r}")
    if scheduler is not None or workers > 0:
        require_extra(
            "a sweep on Dask workers",
            ("dask", "distributed"),
            "experiments",
            hint="or run the trials in this process with workers=0 (birl experiment --workers 0)",
        )
    scheduler_timeout = _check_timeout(scheduler_timeout)
    if spec.grouped:
        configs, config = _grouped_config(spec, settings, trials, methods, root_seed,
                                          method_configs, domain_config)  # fmt: skip
        from birl.experiments.driving_trials import DrivingRunFolder

        folder = DrivingRunFolder(out, domain)
    else:
        if domain_config is not None:
            raise ValueError(
                f"domain_config is for the driving domains; {domain!r} takes method_configs"
            )
        overrides = dict(method_configs or {})
        unknown = sorted(set(overrides) - set(methods))
        if unknown:
            raise ValueError(f"method_configs names methods not in the sweep: {unknown}")
        configs = {m: overrides.get(m, get_method(m).config) for m in methods}
        config = {
            "domain": domain,
            "settings": list(settings),
            "trials": int(trials),
            "methods": list(methods),
            "root_seed": int(root_seed),
            "method_configs": {m: _config_dict(c) for m, c in configs.items()},
            "seed_derivation": SEED_DERIVATION,
        }
        folder = RunFolder(out)
    if scheduler is not None:
        check_scheduler(scheduler, scheduler_timeout)
    with folder.lock():
        return _sweep(
            folder,
            config,
            configs,
            scheduler=scheduler,
            workers=int(workers),
            timeout=scheduler_timeout,
            progress=progress,
            clock=(start, started, load_start),
        )


def _grouped_config(spec, settings, trials, methods, root_seed, method_configs, domain_config):
    """``(configs, manifest config)`` of a driving sweep: one trial configuration for every
    method, its folds resolved (``None``: the trials) and its chains' settings filled in."""
    from birl.experiments.driving_trials import SEED_DERIVATION as DRIVING_SEEDS
    from birl.experiments.driving_trials import trial_birl_config

    if method_configs:
        raise ValueError(
            f"method_configs is for Object-World; a {spec.name!r} sweep takes one "
            f"domain_config ({spec.config.split(':')[1]})"
        )
    cfg = spec.default_config() if domain_config is None else domain_config
    cls = type(spec.default_config())
    if not isinstance(cfg, cls):
        raise TypeError(f"domain_config of {spec.name!r} must be a {cls.__name__}; got {cfg!r}")
    if cfg.folds is None:
        cfg = dataclasses.replace(cfg, folds=int(trials))
    if cfg.birl is None:
        cfg = dataclasses.replace(cfg, birl=trial_birl_config())
    if isinstance(cfg.folds, bool) or not isinstance(cfg.folds, int) or cfg.folds < 2:
        raise ValueError(
            f"folds must be an integer >= 2 (a K-fold cross-validation); got {cfg.folds!r} "
            "(with folds unset, K is the number of trials; set folds to run only some folds)"
        )
    if int(trials) > cfg.folds:
        raise ValueError(
            f"trials ({trials}) must be at most the folds ({cfg.folds}) of the "
            f"cross-validation: trial k is fold k"
        )
    config = {
        "domain": spec.name,
        "settings": list(settings),
        "trials": int(trials),
        "methods": list(methods),
        "root_seed": int(root_seed),
        "domain_config": _config_dict(cfg),
        "seed_derivation": DRIVING_SEEDS[spec.name],
    }
    return {m: cfg for m in methods}, config


def _tasks(domain: str, todo, root_seed: int, configs: dict) -> list[TrialTask]:
    """One task per trial and method; in a grouped domain one per trial (its methods)."""
    if not get_domain(domain).grouped:
        return [TrialTask(domain, s, t, m, root_seed, configs[m]) for s, t, m in todo]
    groups: dict = {}
    for s, t, m in todo:
        groups.setdefault((s, t), []).append(m)
    return [
        TrialTask(domain, s, t, tuple(ms), root_seed, configs[ms[0]])
        for (s, t), ms in groups.items()
    ]


def _sweep(folder: RunFolder, config: dict, configs: dict, *, scheduler, workers: int,
           timeout: float, progress: bool, clock) -> ExperimentResult:  # fmt: skip
    """The body of :func:`run_experiment`, run while holding the folder's lock.

    ``clock``: ``(perf_counter at the start, ISO start time, load average at the start)``.
    """
    start, started, load_start = clock
    domain, settings, trials = config["domain"], config["settings"], config["trials"]
    methods, root_seed = config["methods"], config["root_seed"]
    folder.prepare(config)
    done, bad = folder.verify()
    recomputed = []
    for item in bad:
        moved = folder.set_aside(item)
        warnings.warn(
            f"{item.path!r}: {item.reason}; the trial runs again (moved aside: "
            f"{', '.join(repr(m) for m in moved) or 'nothing'})",
            RuntimeWarning,
            stacklevel=3,
        )
        recomputed.append(item.path)
    wanted = [(s, t, m) for s in settings for t in range(int(trials)) for m in methods]
    todo = [k for k in wanted if k not in done]
    tasks = _tasks(domain, todo, int(root_seed), configs)

    from tqdm.auto import tqdm

    failures: list[TrialFailure] = []
    bar = tqdm(total=len(wanted), initial=len(wanted) - len(todo), unit="trial",
               desc="trials", disable=not progress, dynamic_ncols=True)  # fmt: skip
    try:
        for task, payload in _run_tasks(tasks, scheduler, workers, timeout):
            names = task.method if isinstance(task.method, tuple) else (task.method,)
            if payload["status"] == "ok":
                outcomes = payload["outcomes"] if "outcomes" in payload else [payload["outcome"]]
                for outcome in outcomes:
                    key = (task.setting, task.trial, outcome.method)
                    try:
                        folder.write_outcome(outcome, cpu_time=payload.get("cpu_time"))
                    except Exception as err:  # e.g. a posterior that cannot be written
                        tb = traceback.format_exc()
                        error = f"{type(err).__name__}: {err}"
                        failures.append(folder.write_failure(*key, error, tb))
            else:
                for name in names:
                    key = (task.setting, task.trial, name)
                    error, tb = payload["error"], payload["traceback"]
                    failures.append(folder.write_failure(*key, error, tb))
            bar.update(len(names))
            if failures:
                bar.set_postfix(failed=len(failures))
    finally:
        bar.close()

    finished = folder.finished()
    failed = {(f.setting, f.trial, f.method) for f in failures}
    for key in wanted:  # every trial is accounted for: finished or failed, never dropped
        if key not in finished and key not in failed:
            failures.append(folder.write_failure(*key, "RuntimeError: trial did not run", ""))
    results = folder.results()
    results = results[results["method"].isin(methods)].reset_index(drop=True)
    results = results.drop(columns=["held_out", "test_ids"], errors="ignore")  # lists
    if not results.empty:
        atomic_write(folder.root / "results.parquet", lambda tmp: results.to_parquet(tmp))
        atomic_write(folder.root / "results.csv", lambda tmp: results.to_csv(tmp, index=False))
    wall = time.perf_counter() - start
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S") + f"-{uuid.uuid4().hex[:4]}"
    atomic_write_json(
        folder.root / "sessions" / f"{stamp}.json",
        {
            "wall_time": wall,
            "trials_run": len(todo),
            "trials_skipped": len(wanted) - len(todo),
            "failures": len(failures),
            "recomputed": recomputed,
            "workers": workers if scheduler is None else None,
            "scheduler": scheduler,
            "cpu_count": os.cpu_count(),
            "started": started,
            "load_average_start": load_start,
            "load_average_end": _load_average(),
            "host": platform.node(),
        },
    )
    return ExperimentResult(
        run_dir=folder.root,
        results=results,
        failures=tuple(failures),
        num_run=len(todo),
        num_skipped=len(wanted) - len(todo),
        wall_time=wall,
        recomputed=tuple(recomputed),
        domain=domain,
    )


def experiment_command(
    domain: str = "objectworld",
    settings: str | None = None,
    trials: int | None = None,
    methods: str | None = None,
    out: str = "runs/table61",
    scheduler: str | None = None,
    workers: int = 2,
    root_seed: int = 0,
    progress: bool = True,
    scheduler_timeout: float = DEFAULT_SCHEDULER_TIMEOUT,
    domain_config=None,
) -> int:
    """``birl experiment DOMAIN --settings 1-5 --trials 100 --methods a,b --out DIR ...``.

    Runs :func:`run_experiment` with the parsed values (``None``: the domain's defaults),
    prints a summary (trials, failures, the ILE table; a driving domain's per-method table)
    and returns the exit status: 0 when every trial finished, 1 otherwise (the count of
    failed trials and the first error are printed to stderr). Bad arguments raise
    ``ValueError`` naming what is allowed.
    """
    spec = get_domain(domain)
    result = run_experiment(
        domain=domain,
        settings=parse_settings(spec.settings if settings is None else settings, domain),
        trials=trials,
        methods=parse_methods(spec.default_methods if methods is None else methods, domain),
        domain_config=domain_config,
        out=out,
        root_seed=root_seed,
        scheduler=scheduler,
        workers=workers,
        progress=progress,
        scheduler_timeout=scheduler_timeout,
    )
    print(
        f"{len(result.results)} trials finished in {result.run_dir} ({result.num_run} run now, "
        f"{result.num_skipped} found finished) in {result.wall_time:.1f} s"
    )
    if result.recomputed:
        print(f"{len(result.recomputed)} bad file(s) found on resume; their trials ran again")
    if not result.results.empty:
        from birl.reports import to_markdown

        table = result.summary() if spec.grouped else result.table("ile_p1")
        print(to_markdown(table, index=not spec.grouped))
    if result.failures:
        shown = 20
        print(f"{len(result.failures)} trial(s) failed:")
        for f in result.failures[:shown]:
            print(f"  setting {f.setting} trial {f.trial} {f.method}: {f.error} ({f.path})")
        if len(result.failures) > shown:
            print(f"  ... and {len(result.failures) - shown} more (see {result.run_dir}/failures)")
        first = result.failures[0]
        total = len(result.results) + len(result.failures)
        print(
            f"error: {len(result.failures)} of {total} trials failed; the first: setting "
            f"{first.setting} trial {first.trial} {first.method}: {first.error} ({first.path})",
            file=sys.stderr,
        )
        return 1
    return 0
