"""The files of one sweep: manifest, per-trial records, posteriors, failures.

Layout (under the run folder)::

    manifest.json                                     the sweep's configuration
    results/s{setting}/{method}/t{trial:04d}.json     one record per finished trial
    posteriors/s{setting}/{method}/t{trial:04d}.nc    posterior draws (BIRL methods, ArviZ)
    failures/s{setting}/{method}/t{trial:04d}.json    error and traceback of a failed trial
    .lock                                             held by the sweep writing the folder

Every file is written atomically (:mod:`birl.storage`), the posterior before the
record, so a trial is finished exactly when its record exists and can be read.

**One writer.** A sweep holds :meth:`RunFolder.lock` (an OS lock, ``fcntl.flock``, on
``.lock``) for its whole life; a second sweep on the same folder is refused with
:class:`RunFolderInUse`, which names the holder's pid, host and start time. The OS drops the
lock when its holder ends, killed or not, so a stale ``.lock`` never blocks a resume.

**Verified on resume.** :meth:`RunFolder.verify` reads every record (it must parse, name the
trial of its path and hold the metrics and the learned reward) and opens every posterior it
names (the draws must read back with the record's shape ``(chains, draws, S)``). A bad
record or posterior is reported by path, moved aside (``NAME.corrupt``) and its trial counts
as not finished, so the sweep runs it again.
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
import socket
import sys
import time
import warnings
from datetime import UTC, datetime
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pandas as pd

from birl.storage import (
    CorruptFileError,
    atomic_write,
    atomic_write_json,
    clean_temporary,
    is_temporary,
    read_json,
)

__all__ = [
    "LOCK_NAME",
    "MANIFEST_FORMAT",
    "BadArtefact",
    "RunFolder",
    "RunFolderError",
    "RunFolderInUse",
    "TrialFailure",
    "load_posterior",
]

MANIFEST_FORMAT = "birl.experiment/1"
"""Format tag of ``manifest.json``."""

LOCK_NAME = ".lock"
"""The lock file of a run folder (:meth:`RunFolder.lock`)."""

RECORD_KEYS = ("setting", "trial", "method", "ile_p1", "ile_p2", "ile_inf", "evd", "learned_reward")
"""Keys every trial record has (:meth:`birl.experiments.TrialOutcome.row`)."""


class RunFolderError(ValueError):
    """A folder that cannot be used as this sweep's run folder (the message says why).

    The ``birl`` command ends with a one-line error and exit status :attr:`exit_status` on it.
    """

    exit_status = 2


class RunFolderInUse(RunFolderError):
    """Another sweep holds the run folder's lock.

    ``holder`` is what the holder wrote into the lock file (``pid``, ``host``, ``started``,
    ``command``; empty when it could not be read).
    """

    def __init__(self, root, holder: dict):
        self.root = str(root)
        self.holder = dict(holder)
        if holder:
            who = (
                f"pid {holder.get('pid', '?')} on {holder.get('host', '?')}, started "
                f"{holder.get('started', '?')}"
            )
        else:
            who = "a process that has not said who it is"
        super().__init__(
            f"{self.root!r} is in use by another sweep ({who}): one sweep writes into a run "
            "folder at a time; wait for it to end, or stop it, then resume"
        )


class BadArtefact(NamedTuple):
    """A file of a run folder that failed :meth:`RunFolder.verify`."""

    path: str
    """The bad file."""
    reason: str
    """What is wrong with it."""
    record: str
    """The record of the trial (moved aside with the bad file so the trial runs again)."""


def load_posterior(path):
    """The posterior draws ``reward`` of a run's NetCDF file, shape ``(chain, draw, S)``.

    Raises
    ------
    FileNotFoundError
        No such file (the message names it).
    CorruptFileError
        The file exists but does not read as a posterior: empty, truncated, damaged or without
        a ``posterior/reward`` variable (the message names it and says why).
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no posterior file at {str(path)!r}")
    if path.is_dir():
        raise CorruptFileError(path, "a folder, not a NetCDF posterior file")
    if path.stat().st_size == 0:
        raise CorruptFileError(path, "the file is empty (a write that did not finish?)")
    try:
        try:
            import h5py
        except ImportError:  # pragma: no cover - h5netcdf needs h5py
            import xarray as xr

            with xr.open_dataset(path, group="posterior") as ds:
                if "reward" not in ds:
                    raise KeyError("posterior/reward") from None
                return np.asarray(ds["reward"].values)
        with h5py.File(path, "r") as f:
            if "posterior" not in f or "reward" not in f["posterior"]:
                raise KeyError("no posterior/reward variable")
            return np.asarray(f["posterior"]["reward"][()])
    except Exception as err:  # h5py's OSError, a KeyError, a decoding error, ...
        raise CorruptFileError(
            path, f"cannot read the posterior draws ({type(err).__name__}: {err})"
        ) from err


class TrialFailure(NamedTuple):
    """A trial that raised."""

    setting: int
    trial: int
    method: str
    error: str
    """``Type: message`` of the exception."""
    path: str
    """The failure file (with the traceback)."""


class RunFolder:
    """The files of one sweep (see the module docstring for the layout)."""

    def __init__(self, root):
        self.root = Path(root)

    @staticmethod
    def _stem(setting: int, trial: int, method: str) -> Path:
        return Path(f"s{setting}") / method / f"t{trial:04d}"

    def result_path(self, setting: int, trial: int, method: str) -> Path:
        """The record of a trial (JSON)."""
        return self.root / "results" / self._stem(setting, trial, method).with_suffix(".json")

    def posterior_path(self, setting: int, trial: int, method: str) -> Path:
        """The posterior draws of a BIRL trial (NetCDF, :func:`birl.reports.save_netcdf`)."""
        return self.root / "posteriors" / self._stem(setting, trial, method).with_suffix(".nc")

    def failure_path(self, setting: int, trial: int, method: str) -> Path:
        """The error and traceback of a failed trial (JSON)."""
        return self.root / "failures" / self._stem(setting, trial, method).with_suffix(".json")

    @property
    def manifest_path(self) -> Path:
        return self.root / "manifest.json"

    @property
    def lock_path(self) -> Path:
        return self.root / LOCK_NAME

    def manifest(self) -> dict:
        """The parsed ``manifest.json``.

        Raises ``FileNotFoundError`` if the folder has none and :class:`CorruptFileError`
        (naming the file) if it does not parse or is not a manifest.
        """
        if not self.manifest_path.exists():
            raise FileNotFoundError(
                f"{str(self.root)!r} is not an experiment run folder: it has no manifest.json"
            )
        manifest = read_json(self.manifest_path)
        if not isinstance(manifest, dict) or not isinstance(manifest.get("config"), dict):
            raise CorruptFileError(
                self.manifest_path,
                f"not a run manifest (expected a JSON object with a 'config' object, format "
                f"{MANIFEST_FORMAT!r})",
            )
        return manifest

    def _check_usable(self) -> None:
        """Refuse a path that cannot be a run folder: a file, or a folder of something else."""
        for parent in (self.root, *self.root.parents):
            if parent.exists() or parent.is_symlink():
                if not parent.is_dir():
                    where = "is" if parent == self.root else f"is under {str(parent)!r}, which is"
                    raise RunFolderError(
                        f"cannot use {str(self.root)!r} as a run folder: it {where} a file, "
                        "not a folder; choose another output folder"
                    )
                break
        if self.root.is_dir() and not self.manifest_path.exists():
            others = [
                p.name for p in self.root.iterdir() if not is_temporary(p) and p.name != LOCK_NAME
            ]
            if others:
                raise RunFolderError(
                    f"{str(self.root)!r} exists, is not empty and has no manifest.json: it is "
                    "not an experiment run folder; choose another output folder"
                )

    @contextlib.contextmanager
    def lock(self):
        """Hold the folder's lock (``fcntl.flock`` on ``.lock``) for the ``with`` block.

        Creates the folder if needed. The lock file records the holder's pid, host, start
        time and command line, which a refused sweep reports.

        Raises
        ------
        RunFolderInUse
            Another process holds the lock.
        RunFolderError
            The path is a file, is under a file, or is a non-empty folder without a manifest.
        """
        self._check_usable()
        self.root.mkdir(parents=True, exist_ok=True)
        try:
            import fcntl
        except ImportError:  # pragma: no cover - not POSIX: no lock
            yield
            return
        fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:  # held elsewhere
                raise RunFolderInUse(self.root, _read_holder(fd)) from None
            except OSError as err:  # a file system without locks (ENOLCK, EOPNOTSUPP, ...)
                warnings.warn(
                    f"{str(self.lock_path)!r}: cannot lock the run folder ({err}); nothing "
                    "stops a second sweep from writing into it at the same time",
                    RuntimeWarning,
                    stacklevel=3,
                )
                yield
                return
            holder = {
                "pid": os.getpid(),
                "host": socket.gethostname(),
                "started": datetime.now(UTC).isoformat(timespec="seconds"),
                "command": " ".join(sys.argv)[:500],
            }
            data = (json.dumps(holder) + "\n").encode("utf-8")
            os.ftruncate(fd, 0)
            os.pwrite(fd, data, 0)
            os.fsync(fd)
            try:
                yield
            finally:
                with contextlib.suppress(OSError):
                    os.ftruncate(fd, 0)  # released: the file no longer names a holder
        finally:
            os.close(fd)  # closing the only descriptor releases the lock

    def prepare(self, config: dict) -> None:
        """Write the manifest of a new run, or check it against ``config`` to resume one.

        Call it while holding :meth:`lock`: resuming removes the temporary files of writers
        that are gone (:func:`birl.storage.clean_temporary`).
        """
        self._check_usable()
        if self.manifest_path.exists():
            saved = self.manifest()["config"]
            if saved != config:
                keys = sorted(k for k in set(saved) | set(config) if saved.get(k) != config.get(k))
                detail = "; ".join(
                    f"{k}: folder {saved.get(k)!r}, now {config.get(k)!r}" for k in keys
                )
                raise RunFolderError(
                    f"{str(self.root)!r} holds a run with a different configuration ({detail}); "
                    "resume it with its own configuration, or choose another output folder"
                )
            clean_temporary(self.root)
            return
        atomic_write_json(
            self.manifest_path,
            {
                "format": MANIFEST_FORMAT,
                "config": config,
                "created": datetime.now(UTC).isoformat(timespec="seconds"),
                "python": platform.python_version(),
            },
        )

    def finished(self) -> set[tuple[int, int, str]]:
        """``(setting, trial, method)`` of every trial with a sound record (posteriors are
        not opened; :meth:`verify` does that)."""
        return self.verify(posteriors=False)[0]

    def _check_record(self, path: Path, posteriors: bool):
        """``(key, None)`` for a sound record, ``(None, BadArtefact)`` otherwise."""

        def bad(reason, culprit=path):
            return None, BadArtefact(str(culprit), reason, str(path))

        try:
            row = read_json(path)
        except CorruptFileError as err:
            return bad(err.reason)
        except OSError as err:
            return bad(f"cannot be read ({type(err).__name__}: {err})")
        if not isinstance(row, dict):
            return bad(f"not a trial record (a JSON {type(row).__name__}, expected an object)")
        missing = [k for k in RECORD_KEYS if k not in row]
        if missing:
            return bad(f"not a complete trial record (no {', '.join(missing)})")
        try:
            key = (int(row["setting"]), int(row["trial"]), str(row["method"]))
            reward = np.asarray(row["learned_reward"], dtype=float)
        except (TypeError, ValueError) as err:
            return bad(f"not a trial record ({err})")
        if self.result_path(*key) != path:
            return bad(
                f"the record of setting {key[0]} trial {key[1]} {key[2]} is not at its place "
                f"({self.result_path(*key)})"
            )
        if reward.ndim != 1 or reward.size == 0:
            return bad(f"learned_reward has shape {reward.shape}; expected (S,)")
        posterior = row.get("posterior")
        if posteriors and isinstance(posterior, str):
            nc = self.root / posterior
            try:
                draws = load_posterior(nc)
            except CorruptFileError as err:
                return bad(err.reason, nc)
            except FileNotFoundError:
                return bad("the posterior file the record names is missing", nc)
            except OSError as err:
                return bad(f"cannot be read ({type(err).__name__}: {err})", nc)
            mcmc = row.get("mcmc") or {}
            want = (mcmc.get("chains"), mcmc.get("draws"), reward.size)
            if draws.ndim != 3 or any(w is not None and w != d for w, d in zip(want, draws.shape)):
                shape = tuple("?" if w is None else w for w in want)
                return bad(f"posterior draws have shape {draws.shape}; expected {shape}", nc)
        return key, None

    def verify(self, *, posteriors: bool = True):
        """Check every trial record and (with ``posteriors``) every posterior it names.

        Returns
        -------
        finished : set of (setting, trial, method)
            Trials whose record (and posterior) are sound.
        bad : list of BadArtefact
            The files that are not, with the reason (the folder is not changed; see
            :meth:`set_aside`).
        """
        done, bad = set(), []
        for path in sorted((self.root / "results").glob("s*/*/t*.json")):
            if is_temporary(path):
                continue
            key, problem = self._check_record(path, posteriors)
            if problem is None:
                done.add(key)
            else:
                bad.append(problem)
        return done, bad

    def set_aside(self, bad: BadArtefact) -> list[str]:
        """Move a bad file and its trial's record aside (``NAME.corrupt``); returns the new
        paths. The trial is then not finished and runs again."""
        moved = []
        for name in dict.fromkeys((bad.path, bad.record)):
            source = Path(name)
            if source.exists():
                target = source.with_name(source.name + ".corrupt")
                os.replace(source, target)
                moved.append(str(target))
        return moved

    def write_outcome(self, outcome, *, cpu_time: float | None = None) -> dict:
        """Store a finished trial: the posterior (if any), then the record. Returns the row.

        ``cpu_time``: the worker's CPU seconds for the trial, stored as ``cpu_time``.
        """
        from birl.reports import run_diagnostics, save_netcdf, to_inference_data

        key = (outcome.setting, outcome.trial, outcome.method)
        row = outcome.row()
        row["posterior"] = None
        row["cpu_time"] = None if cpu_time is None else float(cpu_time)
        res = outcome.result
        if res.posterior is not None:
            idata = to_inference_data(
                {"reward": res.posterior},
                sample_stats=dict(res.sample_stats or {}),
                demos=outcome.demos,
                constant_data={"true_reward": outcome.true_reward},
            )
            path = self.posterior_path(*key)
            atomic_write(path, lambda tmp: save_netcdf(idata, tmp))
            row["posterior"] = path.relative_to(self.root).as_posix()
            row["mcmc"] = run_diagnostics(idata)
        row["finished"] = datetime.now(UTC).isoformat(timespec="seconds")
        atomic_write_json(self.result_path(*key), row)
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.failure_path(*key))
        return row

    def write_failure(self, setting, trial, method, error: str, tb: str) -> TrialFailure:
        """Record a failed trial (its error and traceback)."""
        path = self.failure_path(setting, trial, method)
        atomic_write_json(
            path,
            {
                "setting": setting,
                "trial": trial,
                "method": method,
                "error": error,
                "traceback": tb,
                "time": datetime.now(UTC).isoformat(timespec="seconds"),
            },
        )
        return TrialFailure(setting, trial, method, error, str(path))

    def failures(self) -> list[TrialFailure]:
        """The failures on record (trials that raised and have not finished since).

        A failure file that cannot be read is skipped with a warning naming it.
        """
        out = []
        for path in sorted((self.root / "failures").glob("s*/*/t*.json")):
            if is_temporary(path):
                continue
            try:
                f = read_json(path)
                out.append(
                    TrialFailure(f["setting"], f["trial"], f["method"], f["error"], str(path))
                )
            except (OSError, ValueError, KeyError, TypeError) as err:
                warnings.warn(
                    f"{str(path)!r}: unreadable failure record, skipped ({err})",
                    RuntimeWarning,
                    stacklevel=2,
                )
        return out

    def results(self) -> pd.DataFrame:
        """All records as a frame, one row per trial (diagnostics flattened as ``diag_*``,
        MCMC diagnostics as ``mcmc_*``), sorted by setting, method, trial."""
        rows = []
        for path in (self.root / "results").glob("s*/*/t*.json"):
            if is_temporary(path):
                continue
            row = read_json(path)
            if not isinstance(row, dict):
                raise CorruptFileError(path, "not a trial record (expected a JSON object)")
            row.pop("learned_reward", None)
            for group, prefix in (("diagnostics", "diag_"), ("mcmc", "mcmc_")):
                for k, v in (row.pop(group, None) or {}).items():
                    row[prefix + k] = v
            rows.append(row)
        frame = pd.DataFrame(rows)
        if frame.empty:
            return pd.DataFrame(columns=["setting", "trial", "method"])
        return frame.sort_values(["setting", "method", "trial"], kind="stable").reset_index(
            drop=True
        )

    def learned_reward(self, setting: int, trial: int, method: str) -> np.ndarray:
        """The learned reward of a finished trial, shape (S,)."""
        path = self.result_path(setting, trial, method)
        row = read_json(path)
        try:
            return np.asarray(row["learned_reward"], dtype=float)
        except (KeyError, TypeError, ValueError) as err:
            raise CorruptFileError(path, f"no readable learned_reward ({err})") from err


def _read_holder(fd: int) -> dict:
    """What the lock's holder wrote into the lock file (it may be writing it right now)."""
    for _ in range(20):
        try:
            data = os.pread(fd, 4096, 0)
            holder = json.loads(data.decode("utf-8"))
            if isinstance(holder, dict):
                return holder
        except (OSError, ValueError):
            pass
        time.sleep(0.05)
    return {}
