"""Writing NGSIM files, and the real I-80 car-following pairs shipped with the package.

Re-exported by :mod:`birl.domains.ngsim`.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import numpy as np
import pandas as pd

from birl.domains.ngsim_format import _PAIRS_FILE, COLUMNS, FRAME_S, INT_COLUMNS

__all__ = ["read_pairs", "write_ngsim"]


def write_ngsim(df: pd.DataFrame, path, *, decimals: int = 3) -> Path:
    """Write ``df`` (snake_case NGSIM columns) as raw 18-column text, gzip if ``.gz``.

    Fields are separated by one space, integers written as integers and the floats rounded
    to ``decimals`` decimals (NGSIM itself uses ≤ 3; trailing zeros are not written); rows in
    the order of ``df``; no header.
    Reading the file back with :func:`read_ngsim` returns the same values rounded to
    ``decimals``.

    Raises
    ------
    ValueError
        A missing column, or a missing/non-finite/non-integral value where an integer or a
        number is needed.
    """
    path = Path(path)
    missing = [c for c in COLUMNS if c not in df]
    if missing:
        raise ValueError(f"write_ngsim needs columns {missing}; expected all of {COLUMNS}")
    import pyarrow as pa
    from pyarrow import csv as pacsv

    cols = {}
    for c in COLUMNS:
        v = pd.to_numeric(df[c], errors="coerce").to_numpy(dtype=float)
        bad = ~np.isfinite(v) | ((v != np.round(v)) if c in INT_COLUMNS else False)
        if bad.any():
            r = int(np.argmax(bad))
            val = df[c].iloc[r]
            val = val.item() if isinstance(val, np.generic) else val
            need = "an integer" if c in INT_COLUMNS else "a finite number"
            raise ValueError(f"write_ngsim: column {c} row {r} is {val!r}; need {need}")
        cols[c] = v.astype(np.int64) if c in INT_COLUMNS else np.round(v, int(decimals))
    table = pa.table(cols)
    opts = pacsv.WriteOptions(include_header=False, delimiter=" ", quoting_style="none")
    with pa.output_stream(path, compression="gzip" if path.suffix == ".gz" else None) as fh:
        pacsv.write_csv(table, fh, opts)
    return path


_PAIR_LENGTHS = ("local_x", "local_y", "v_length", "v_width", "space_headway")
_PAIR_LENGTHS += ("preceding_local_y", "preceding_length", "preceding_width")
_PAIR_INTS = ("vehicle_id", "frame_id", "v_class", "lane_id", "preceding", "preceding_class")


def read_pairs(path=None, *, units: str = "m") -> pd.DataFrame:
    """The shipped real NGSIM I-80 car-following pairs (4:00–4:15 pm, 13 April 2005).

    100 follower–leader pairs, 47,908 rows at 10 Hz (``data/ngsim/README.md`` gives the
    lineage and the CC BY-SA 4.0 attribution to U.S. DOT FHWA). The file is in metric units
    (m, m/s, m/s²); ``units="ft"`` converts lengths, speeds and accelerations to ft, ft/s,
    ft/s² (÷ 0.3048), the units of raw NGSIM and of the highway domain.

    Parameters
    ----------
    path : str or Path, optional
        Defaults to the packaged ``birl/data/ngsim/i80_0400_0415_carfollowing_pairs.parquet``.
    units : {"m", "ft"}

    Returns
    -------
    DataFrame (47908, 22) for the packaged file
        ``pair_id`` ("follower-leader"), ``time`` (s since the pair's start), ``duration``
        (s), the follower's NGSIM fields and the leader's (``preceding_*``); ids, frame,
        class and lane as int64; ``attrs["units"]``; ``attrs["frame_gaps"]`` lists the frames
        that follow a hole in a pair. In the packaged file two pairs have one: 398-390 jumps
        from frame 1632 to 1719 and 1175-1167 from 3346 to 3407 while ``time`` steps 0.1 s
        (positions jump ~64 m); split such pairs at the gap before simulating over ``time``.

    Examples
    --------
    >>> pairs = read_pairs(units="ft")
    >>> pairs.shape, pairs["pair_id"].nunique(), pairs.attrs["units"]["v_vel"]
    ((47908, 22), 100, 'ft/s')
    """
    if units not in ("m", "ft"):
        raise ValueError(f"units must be 'm' or 'ft'; got {units!r}")
    if path is None:
        ref = resources.files("birl") / "data" / "ngsim" / _PAIRS_FILE
        with resources.as_file(ref) as p:
            df = pd.read_parquet(p)
    else:
        df = pd.read_parquet(path)
    need = {"pair_id", "time", "v_vel", "v_acc", "preceding_vel", *_PAIR_LENGTHS, *_PAIR_INTS}
    missing = sorted(need - set(df.columns))
    if missing:
        raise ValueError(f"car-following pairs file lacks columns {missing}")
    for c in _PAIR_INTS:
        df[c] = pd.to_numeric(df[c].astype(str) if df[c].dtype == "category" else df[c])
        df[c] = df[c].astype(np.int64)
    df["pair_id"] = df["pair_id"].astype(str)
    f = 1 / 0.3048 if units == "ft" else 1.0
    u = "ft" if units == "ft" else "m"
    for c in _PAIR_LENGTHS + ("v_vel", "preceding_vel", "v_acc", "preceding_acc"):
        df[c] = df[c].astype(float) * f
    df.attrs["units"] = {
        **{c: u for c in _PAIR_LENGTHS},
        **{c: f"{u}/s" for c in ("v_vel", "preceding_vel")},
        **{c: f"{u}/s^2" for c in ("v_acc", "preceding_acc")},
        **{c: "s" for c in ("time", "duration", "time_headway")},
    }
    df.attrs["frame_s"] = FRAME_S
    step = df.groupby("pair_id", sort=False)["frame_id"].diff()
    gaps = df.loc[step.gt(1).to_numpy(), ["pair_id", "frame_id"]].assign(missing=step - 1)
    df.attrs["frame_gaps"] = [
        dict(pair_id=p, frame_id=int(f), frames_missing=int(m)) for p, f, m in gaps.to_numpy()
    ]
    return df
