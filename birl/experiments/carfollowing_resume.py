"""Folds of a car-following cross-validation that a rerun does not fit again.

A 5-fold ``birl carfollowing crossvalidate`` takes about half an hour on two cores, nearly
all of it the fits. When a fold finishes, :func:`mark_fold` writes ``job.json`` beside its
saved fit: a signature of everything the fold's fit depends on — the training and test
pairs (their values), the seed, the configurations (the NUTS chain method aside: it does
not change a draw), the package's version and fit format, and a digest of the package's
sources (so a fold fitted by other code is fitted again). A later run into the same folder
(:func:`saved_fold`) loads the fit of every fold whose signature matches and only scores it
again; a fold killed before it finished, or one of other inputs, is fitted. Pass
``resume=False`` (``--no-resume``) to fit every fold again.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import sys
from pathlib import Path

import pandas as pd

__all__ = ["JOB_FILE", "job_signature", "mark_fold", "saved_fold", "source_digest"]

JOB_FILE = "job.json"
"""The signature file a finished fold leaves in its folder."""


def _config_repr(cfg) -> str:
    if cfg is None:
        return "None"
    if dataclasses.is_dataclass(cfg):
        fields = dataclasses.asdict(cfg)
        fields.pop("progress", None)  # how a fit reports, not what it computes
        fields.pop("nuts_chain_method", None)  # the same draws, computed in another order
        return f"{type(cfg).__name__}{sorted(fields.items())!r}"
    return repr(cfg)


@functools.lru_cache(maxsize=1)
def source_digest() -> str:
    """SHA-256 of the package's Python sources (every ``birl/**/*.py``, by relative path),
    so that a fold fitted by other code is never loaded."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes())
    return h.hexdigest()


def job_signature(job: dict, fit_format: str) -> str:
    """SHA-256 of a fold's inputs (``train``, ``test``, ``seed``, the configurations, the IDM
    settings) with the package's version, its sources (:func:`source_digest`) and the saved
    fits' ``fit_format``.

    >>> import pandas as pd
    >>> df = pd.DataFrame({"pair_id": [1, 1], "gap_m": [10.0, 9.5]})
    >>> a = job_signature(dict(train=df, test=df, seed=0), "f/1")
    >>> a == job_signature(dict(train=df, test=df, seed=0), "f/1"), a == job_signature(
    ...     dict(train=df, test=df, seed=1), "f/1")
    (True, False)
    """
    from birl import __version__

    h = hashlib.sha256(f"{__version__}|{fit_format}|{source_digest()}".encode())
    for key in sorted(job):
        value = job[key]
        if key == "out_dir":
            continue
        if isinstance(value, pd.DataFrame):
            h.update(key.encode() + b"|" + ",".join(map(str, value.columns)).encode())
            h.update(pd.util.hash_pandas_object(value, index=False).values.tobytes())
        else:
            h.update(f"|{key}={_config_repr(value)}".encode())
    return h.hexdigest()


def saved_fold(out_dir, signature: str, load_fit):
    """``load_fit(out_dir)``, the saved fit of a finished fold whose signature is
    ``signature``, else ``None`` (no ``job.json``, another signature, or an unreadable fit:
    it is fitted again)."""
    path = Path(out_dir) / JOB_FILE
    try:
        saved = json.loads(path.read_text()).get("signature")
    except (OSError, ValueError, AttributeError):
        return None
    if saved != signature:
        return None
    try:
        return load_fit(out_dir)
    except Exception as err:  # a damaged fit is fitted again, and says so
        print(f"warning: {out_dir}: unreadable saved fit ({err}); fitting again",
              file=sys.stderr, flush=True)  # fmt: skip
        return None


def mark_fold(out_dir, signature: str) -> Path:
    """Write ``out_dir/job.json`` (atomically) once the fold's fit and outputs are written."""
    from birl.storage import atomic_write_json

    return atomic_write_json(Path(out_dir) / JOB_FILE, {"signature": signature})
