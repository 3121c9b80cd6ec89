"""NGSIM vehicle trajectories: a streaming, validating reader, a writer, smoothing, real pairs.

Two file formats are read, recognised from their content (never from the file name):

* the raw 18-column, whitespace-separated text of the NGSIM I-80 / US-101 downloads
  (``trajectories-0500-0515.txt``; thesis Table 5.1), optionally with a header line;
* the 25-column CSV export of data.transportation.gov (DOI 10.21949/1504477), with a header
  row naming the columns; any subset of columns in any order is accepted as long as the 18
  core ones are present (``O_Zone``, ..., ``Movement`` and ``Location`` are optional).

Either may be gzip-compressed (recognised from the gzip magic bytes). Columns come back in
snake_case with these types and units (the NGSIM data dictionary; also in
``df.attrs["units"]``):

===============  ======  =========================================================
column           dtype   unit / meaning
===============  ======  =========================================================
vehicle_id       int64   id, ascending by entry time; unique within one recording period
frame_id         int64   frame, 10 Hz (one frame = 0.1 s); restarts in every period
total_frames     int64   frames in which the vehicle appears
global_time      int64   ms since 1970-01-01 UTC (epoch); local time is America/Los_Angeles
local_x          float   ft, lateral, front centre, from the left edge of the section
local_y          float   ft, longitudinal, front centre, from the section's entry edge
global_x/_y      float   ft, California State Plane
v_length/_width  float   ft
v_class          int64   1 motorcycle, 2 automobile, 3 truck
v_vel            float   ft/s (instantaneous speed)
v_acc            float   ft/s² (instantaneous acceleration, clipped at ±11.2 by NGSIM)
lane_id          int64   1 = leftmost; on I-80, 6 = rightmost mainline, 7 = on-ramp
preceding        int64   vehicle_id of the leader in the same lane, 0 = none
following        int64   vehicle_id of the follower in the same lane, 0 = none
space_headway    float   ft, front-to-front distance to the leader
time_headway     float   s
===============  ======  =========================================================

CSV input adds ``location`` (str, e.g. ``"i-80"``), the optional zone columns as nullable
``Int64``, and ``session`` (int64): vehicle and frame ids repeat across locations and periods,
so a trajectory is keyed on ``(location, session, vehicle_id)``, never on ``vehicle_id``
alone. A session is one recording period, found from the frame clock: within one period
``global_time − 100·frame_id`` is constant, so rows whose offsets lie within 60 s of each
other at one location form one session (``df.attrs["sessions"]`` lists them). Rows are sorted
by ``(location, session, vehicle_id, frame_id)`` (CSV) or ``(vehicle_id, frame_id)`` (raw).

Validation reports the file name and the 1-based line number: wrong column count, a
non-numeric field, NaN/inf, a non-integer id, a physically impossible value (kind
``"negative"``: a negative id, frame count, speed, vehicle length/width or headway — the
columns of :data:`NON_NEGATIVE`; kind ``"out_of_range"``: ``v_Class`` other than 1–3, or
``Lane_ID`` outside 1–8 on the freeways — every raw-text file, CSV rows of I-80 and US-101 —
where 1 is the leftmost lane, 6 the I-80 rightmost mainline lane, 7 its on-ramp, and on
US-101 6–8 the auxiliary lane, on- and off-ramp; negative elsewhere, as the arterials number
turn bays 11, 12, 31, ...), frames going backwards within a vehicle (raw format; the CSV
export is unordered), a duplicate ``(vehicle, frame)`` row. ``strict=True`` raises
:class:`NGSIMFormatError`; ``strict=False`` drops the offending rows, counts them by kind in
``df.attrs["skipped"]`` (first line numbers in ``df.attrs["skipped_lines"]``) and emits an
:class:`NGSIMFormatWarning`. Row-level problems are raised as the stream reaches them; the
cross-row checks (order, duplicates) run once the file has been read.

A file that cannot be read as a whole raises in either mode, naming its path: a directory
(:class:`IsADirectoryError`), a truncated or corrupt gzip stream (:class:`NGSIMFormatError`
of kind ``"corrupt"``, with the line the stream broke at).
"""

from __future__ import annotations

import csv
import datetime as dt
import errno
import functools
import gzip
import io
import re
import warnings
import zlib
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pandas as pd

from birl._validate import check_int
from birl.domains.ngsim_format import (  # noqa: F401  (the format's names, re-exported)
    _FREEWAYS,
    _SESSION_GAP_MS,
    A_CLIP_FT,
    COLUMNS,
    FRAME_S,
    FREEWAY_LANES,
    INT_COLUMNS,
    NON_NEGATIVE,
    RAW_COLUMNS,
    SKIP_KINDS,
    TIMEZONE,
    UNITS,
    V_CLASSES,
    ZONE_COLUMNS,
    NGSIMFormatError,
    NGSIMFormatWarning,
    _codes,
    _Report,
)
from birl.domains.ngsim_pairs import read_pairs, write_ngsim
from birl.domains.ngsim_smooth import _sema, smooth_kinematics  # noqa: F401

__all__ = [
    "A_CLIP_FT", "COLUMNS", "FREEWAY_LANES", "FRAME_S", "NGSIMFormatError", "NGSIMFormatWarning",
    "NON_NEGATIVE", "RAW_COLUMNS", "SKIP_KINDS", "TIMEZONE", "UNITS", "V_CLASSES", "read_ngsim",
    "read_pairs", "smooth_kinematics", "write_ngsim",
]  # fmt: skip

# ----------------------------------------------------------------------------- streaming


def _open(path: Path):
    if path.is_dir():
        raise IsADirectoryError(
            errno.EISDIR, f"read_ngsim needs a trajectory file; {str(path)!r} is a directory"
        )
    with open(path, "rb") as fh:
        magic = fh.read(2)
    return gzip.open(path, "rb") if magic == b"\x1f\x8b" else open(path, "rb")


def _read(fh, size: int, path: Path, lines_done) -> bytes:
    """``fh.read(size)``; a broken gzip stream raises :class:`NGSIMFormatError` naming ``path``."""
    try:
        return fh.read(size)
    except (EOFError, gzip.BadGzipFile, zlib.error) as err:
        what = "truncated" if isinstance(err, EOFError) else "corrupt"
        raise NGSIMFormatError(
            str(path),
            lines_done() + 1,
            "corrupt",
            f"the gzip stream is {what} ({type(err).__name__}: {err}); the file is damaged "
            "or incomplete, e.g. an interrupted download: fetch or decompress it again",
        ) from err


def _blocks(fh, chunk_bytes: int, read=None) -> Iterator[bytes]:
    """Blocks of whole lines (each ends with ``\\n``) read from ``fh`` once, in order."""
    read = fh.read if read is None else read
    tail = b""
    while data := read(chunk_bytes):
        data = tail + data
        cut = data.rfind(b"\n") + 1
        tail = data[cut:]
        if cut:
            yield data[:cut]
    if tail:
        yield tail + b"\n"


def _field_counts(buf: bytes, sep: str) -> tuple[np.ndarray, np.ndarray]:
    """Per line of ``buf``: number of fields (shape (L,)) and whether it is blank (L,)."""
    a = np.frombuffer(buf, dtype=np.uint8)
    ends = np.flatnonzero(a == 10)
    if sep == "ws":  # a field starts where a byte > 32 follows a byte <= 32
        ws = a <= 32
        starts = np.flatnonzero(ws[:-1] > ws[1:])
        n = (
            np.diff(np.searchsorted(starts, ends), prepend=0)
            + np.r_[not ws[0], np.zeros(len(ends) - 1, bool)]
        )
        return n, n == 0
    comma = a == 44
    if b'"' in buf:
        comma &= ~np.logical_xor.accumulate(a == 34)
    n = np.diff(np.searchsorted(np.flatnonzero(comma), ends), prepend=0) + 1
    blank = n == 1
    for i in np.flatnonzero(blank):  # rare: lines without a comma
        blank[i] = not buf[(ends[i - 1] + 1 if i else 0) : ends[i]].strip()
    return n, blank


def _first_line(block: bytes) -> tuple[int, int, bytes | None]:
    """Blank lines heading ``block``: their number, byte length, and the next line (or None)."""
    pos = n = 0
    while pos < len(block):
        end = block.index(b"\n", pos)
        if block[pos:end].strip():
            return n, pos, block[pos:end]
        pos, n = end + 1, n + 1
    return n, pos, None


def _detect(first: bytes, source: str) -> tuple[str, list[str], bool]:
    """Format (``"raw18"`` or ``"csv"``), field names, whether ``first`` is a header line."""
    text = first.decode("utf-8", errors="replace").strip()
    is_header = "vehicle_id" in text.lower()
    if "," not in text:
        return "raw18", list(COLUMNS), is_header
    if not is_header:
        raise ValueError(
            f"{source}: a comma-separated file needs a header row naming the NGSIM columns "
            f"(Vehicle_ID, Frame_ID, ...); got first line {text[:80]!r}"
        )
    names = [f.strip().strip('"').strip().lower() for f in text.split(",")]
    missing = [c for c in COLUMNS if c not in names]
    if missing:
        raise ValueError(
            f"{source}: CSV header lacks NGSIM columns {missing}; expected at least {COLUMNS}"
        )
    known = set(COLUMNS) | set(ZONE_COLUMNS) | {"location"}
    dup = sorted({n for n in names if n in known and names.count(n) > 1})
    if dup:
        raise ValueError(f"{source}: CSV header names columns {dup} more than once")
    return "csv", [n if n in known else f"_ignored_{i}" for i, n in enumerate(names)], True


def _parse_block(buf, lines, fmt, names, report) -> pd.DataFrame:
    """Parse and validate one block; ``lines`` (L,) are the file line numbers of its lines."""
    nf, blank = _field_counts(buf, "ws" if fmt == "raw18" else ",")
    bad = ~blank & (nf != len(names))
    report.flag("column_count", lines[bad],
                lambda i: f"expected {len(names)} columns, got {nf[bad][i]}")  # fmt: skip
    keep = ~blank & ~bad
    report.blank += int(blank.sum())
    if not keep.all():
        parts = buf.split(b"\n")
        buf = b"\n".join([parts[i] for i in np.flatnonzero(keep)]) + b"\n"
        lines = lines[keep]
    if len(lines) == 0:
        return pd.DataFrame()
    use = [n for n in names if not n.startswith("_ignored_")]
    raw = fmt == "raw18"  # a quoted "1,113,433,136,100" in the CSV is a number
    df = pd.read_csv(
        io.BytesIO(buf), sep=r"\s+" if raw else ",", header=None, names=names, usecols=use,
        quoting=csv.QUOTE_NONE if raw else csv.QUOTE_MINIMAL, thousands=None if raw else ",",
        dtype={"location": str} if "location" in use else None, low_memory=False,
    )  # fmt: skip
    if len(df) != len(lines):  # guards the line bookkeeping; cannot happen for valid input
        raise RuntimeError(f"parsed {len(df)} rows from {len(lines)} lines")
    code = np.zeros(len(df), dtype=np.int8)  # 0 ok, else 1 + index into kinds
    where = np.zeros(len(df), dtype=np.int16)
    kinds = ("non_numeric", "nan", "non_integer")
    cols = [c for c in use if c != "location"]
    raw_text = {}
    for j, col in enumerate(cols):
        s = df[col]
        nonnum = np.zeros(len(df), dtype=bool)
        if s.dtype.kind not in "iuf":
            raw_text[col] = s
            num = pd.to_numeric(s, errors="coerce")
            nonnum = (num.isna() & s.notna()).to_numpy()
            s = df[col] = num.astype(float)
        v = s.to_numpy(dtype=float)
        finite = np.isfinite(v)
        nan = ~finite & ~nonnum if col in COLUMNS else np.isinf(v)
        nonint = finite & (v != np.round(v)) & (col in INT_COLUMNS or col in ZONE_COLUMNS)
        for k, m in enumerate((nonnum, nan, nonint), start=1):
            m = m & (code == 0)
            code[m], where[m] = k, j
    if "location" in use:
        m = df["location"].isna().to_numpy() & (code == 0)
        code[m], where[m] = 2, len(cols)
    # physical ranges, on the rows that passed the checks above
    kinds += ("negative", "out_of_range")
    freeway = np.ones(len(df), dtype=bool)
    if "location" in use:
        loc = df["location"].fillna("").str.lower().str.replace(r"[^a-z0-9]", "", regex=True)
        freeway = loc.isin(_FREEWAYS).to_numpy()
    lo_lane, hi_lane = FREEWAY_LANES
    expect = {}
    for j, col in enumerate(cols):
        if col not in NON_NEGATIVE and col not in ("v_class", "lane_id"):
            continue
        v = df[col].to_numpy(dtype=float)
        m = (code == 0) & (v < 0)
        code[m], where[m] = kinds.index("negative") + 1, j
        if col == "v_class":
            bad = ~np.isin(v, V_CLASSES)
            expect[col] = lambda r: "1 (motorcycle), 2 (automobile) or 3 (truck)"
        elif col == "lane_id":
            bad = freeway & ((v < lo_lane) | (v > hi_lane))
            expect[col] = lambda r: (
                f"{lo_lane}..{hi_lane} on the freeways I-80 and US-101 (1 = leftmost; on I-80 "
                "6 = rightmost mainline lane, 7 = on-ramp)"
            )
        else:
            continue
        m = (code == 0) & bad
        code[m], where[m] = kinds.index("out_of_range") + 1, j
    for k, kind in enumerate(kinds, start=1):
        rows = np.flatnonzero(code == k)

        def detail(i, rows=rows, kind=kind):
            r = rows[i]
            col = (cols + ["location"])[where[r]]
            name = RAW_COLUMNS[COLUMNS.index(col)] if col in COLUMNS else col
            val = raw_text[col].iloc[r] if col in raw_text else df[col].iloc[r]
            val = repr(val) if isinstance(val, str) else str(val)
            where_ = f"in column {name} (field {names.index(col) + 1})"
            if kind == "negative":
                return f"negative value {val} {where_}; expected a value >= 0"
            if kind == "out_of_range":
                return f"value {val} out of range {where_}; expected {expect[col](r)}"
            what = {"non_numeric": "non-numeric value", "nan": "missing or non-finite value",
                    "non_integer": "non-integer value"}[kind]  # fmt: skip
            return f"{what} {val} {where_}"

        report.flag(kind, lines[rows], detail)
    ok = code == 0
    if not ok.all():
        df, lines = df.loc[ok].reset_index(drop=True), lines[ok]
    for col in cols:
        df[col] = df[col].astype(
            "Int64" if col in ZONE_COLUMNS else np.int64 if col in INT_COLUMNS else np.float64
        )
    df["_line"] = lines
    return df


def _parse_period(period) -> tuple[int, int]:
    """``(start, end)`` local times of day → milliseconds after local midnight."""
    if not (isinstance(period, tuple | list) and len(period) == 2):
        raise ValueError(f"period must be a (start, end) pair of times of day; got {period!r}")
    out = []
    for p in period:
        if isinstance(p, str):
            try:
                p = dt.time.fromisoformat(p.strip())
            except ValueError:
                raise ValueError(f"period bound {p!r} is not a time of day 'HH:MM[:SS]'") from None
        if not isinstance(p, dt.time):
            raise TypeError(f"period bounds must be datetime.time or 'HH:MM'; got {type(p)}")
        out.append(((p.hour * 60 + p.minute) * 60 + p.second) * 1000 + p.microsecond // 1000)
    if out[0] == out[1]:
        raise ValueError(f"period {period!r} is empty: start equals end")
    return out[0], out[1]


def _local_time_of_day_ms(global_time: np.ndarray) -> np.ndarray:
    local = pd.DatetimeIndex(pd.to_datetime(global_time, unit="ms", utc=True)).tz_convert(TIMEZONE)
    return ((local.hour * 60 + local.minute) * 60 + local.second) * 1000 + local.microsecond // 1000


def _norm_location(s) -> str:
    return re.sub(r"[^a-z0-9]", "", str(s).lower())


# ----------------------------------------------------------------------------- public reader


def read_ngsim(
    path,
    *,
    strict: bool = True,
    location: str | None = None,
    period=None,
    smooth: bool = True,
    smooth_method: str = "ema",
    check_order: bool | None = None,
    chunk_bytes: int = 1 << 24,
) -> pd.DataFrame:
    """Read an NGSIM trajectory file (raw 18-column text or 25-column CSV, plain or gzip).

    The file is streamed once in blocks of ``chunk_bytes`` (whole lines); each block's field
    counts are checked with numpy, its numbers parsed by pandas' C reader and validated, and
    only the rows kept by ``location``/``period`` are held. Column types, units and the
    validation rules are in the module docstring.

    Parameters
    ----------
    path : str or Path
    strict : bool
        ``True``: the first malformed row raises :class:`NGSIMFormatError` naming the file and
        line. ``False``: malformed rows are dropped and counted (``attrs["skipped"]``), with
        an :class:`NGSIMFormatWarning`.
    location : str, optional
        Keep the CSV rows of this location; compared case-insensitively on letters and digits
        (``"I-80"`` == ``"i80"``). For raw text (no Location column) it only labels
        ``attrs["location"]``.
    period : (start, end), optional
        Keep rows whose ``global_time``, converted from epoch ms (UTC) to America/Los_Angeles
        local time (PDT in April 2005, UTC−7), falls in ``[start, end)``; bounds are
        ``datetime.time`` or ``"HH:MM[:SS]"`` strings; ``start > end`` wraps past midnight.
        NB: the 5:00–5:15 I-80 recording starts at 16:59:27 local time. Trajectories crossing
        a bound are cut there.
    smooth : bool
        Add ``v_vel_smooth`` and ``v_acc_smooth`` with :func:`smooth_kinematics`.
    smooth_method : {"ema", "savgol"}
    check_order : bool, optional
        Require frames to increase within each vehicle in file order. Default: on for raw
        text, off for CSV (the data.transportation.gov export is not ordered).
    chunk_bytes : int
        Block size of the stream.

    Returns
    -------
    pandas.DataFrame
        One row per (vehicle, frame), sorted; ``attrs``: ``source``, ``format``
        (``"ngsim-raw-18"`` | ``"ngsim-csv"``), ``units``, ``skipped``, ``skipped_lines``,
        ``rows_read`` (rows passing the row checks, before the filters), ``blank_lines``
        (ignored), ``location``, ``period``, ``frame_s`` (0.1) and, for CSV, ``sessions``.

    Raises
    ------
    NGSIMFormatError
        A malformed row (``strict=True``): ``"<file> line <n>: expected 18 columns, got 17"``;
        in either mode, a truncated or corrupt gzip stream (kind ``"corrupt"``, the full path
        as ``source``).
    IsADirectoryError
        ``path`` is a directory.
    ValueError
        An unrecognised format, or no row left after the ``location``/``period`` filters.

    Examples
    --------
    >>> df = read_ngsim("trajectories-0500-0515.txt.gz")  # doctest: +SKIP
    >>> ramp = df.loc[df.lane_id == 7, ["vehicle_id", "frame_id", "v_vel_smooth"]]  # doctest: +SKIP
    """
    path = Path(path)
    source = path.name
    check_int("chunk_bytes", chunk_bytes)
    window = None if period is None else _parse_period(period)
    report = _Report(source, strict)
    parts: list[pd.DataFrame] = []
    seen_locations: set[str] = set()
    fmt, names, offset, rows_read = None, None, 0, 0
    with _open(path) as fh:
        read = functools.partial(_read, fh, path=path, lines_done=lambda: offset)
        for block in _blocks(fh, chunk_bytes, read):
            if fmt is None:  # blank lines, then a header or the first data line
                block = block.removeprefix(b"\xef\xbb\xbf") if offset == 0 else block
                n_blank, pos, first = _first_line(block)
                offset += n_blank
                if first is None:
                    continue
                fmt, names, header = _detect(first, source)
                block = block[pos + (len(first) + 1) * header :]
                offset += header
                if not block:
                    continue
            nlines = block.count(b"\n")
            line_no = np.arange(offset + 1, offset + nlines + 1, dtype=np.int64)
            offset += nlines
            df = _parse_block(block, line_no, fmt, names, report)
            rows_read += len(df)
            if len(df) and "location" in df:
                seen_locations.update(df["location"].unique().tolist())
                if location is not None:
                    norm = df["location"].str.lower().str.replace(r"[^a-z0-9]", "", regex=True)
                    df = df.loc[(norm == _norm_location(location)).to_numpy()]
            if len(df) and window is not None:
                tod = _local_time_of_day_ms(df["global_time"].to_numpy())
                lo, hi = window
                inside = (tod >= lo) & (tod < hi) if lo < hi else (tod >= lo) | (tod < hi)
                df = df.loc[inside]
            if len(df):
                parts.append(df)
    if fmt is None:
        raise ValueError(f"{source}: the file holds no data lines")
    if not parts:
        what = f"location {location!r} (present: {sorted(seen_locations)})" if location else ""
        what += f"{' and ' if what else ''}period {period!r} ({TIMEZONE})" if window else ""
        raise ValueError(f"{source}: no valid rows{' match ' + what if what else ''}")
    df = pd.concat(parts, ignore_index=True)
    if fmt == "csv" and "location" not in df:
        df["location"] = ""
    keys = _finish_keys(df, fmt)
    df = _check_rows(df, keys, report, fmt == "raw18" if check_order is None else check_order)
    order = np.lexsort([_codes(df[c]) for c in reversed([*keys, "frame_id"])])
    df = df.take(order).drop(columns="_line").reset_index(drop=True)
    df = df[[c for c in dict.fromkeys((*COLUMNS, *keys, *ZONE_COLUMNS)) if c in df]]
    if smooth:
        df = smooth_kinematics(df, method=smooth_method)
    if any(report.counts.values()):
        counts = {k: v for k, v in report.counts.items() if v}
        warnings.warn(
            f"{source}: skipped {sum(counts.values())} malformed rows {counts}; first lines "
            f"{ {k: report.lines[k][:5] for k in counts} }",
            NGSIMFormatWarning,
            stacklevel=2,
        )
    df.attrs.update(
        source=str(path),
        format="ngsim-raw-18" if fmt == "raw18" else "ngsim-csv",
        units={c: u for c, u in UNITS.items() if c in df},
        skipped=report.counts,
        skipped_lines=report.lines,
        rows_read=rows_read,
        blank_lines=report.blank,
        location=location,
        period=None if period is None else [str(p) for p in period],
        frame_s=FRAME_S,
        timezone=TIMEZONE,
    )
    if fmt == "csv":
        df.attrs["sessions"] = _sessions_table(df)
    return df


def _finish_keys(df: pd.DataFrame, fmt: str) -> list[str]:
    """Add ``session`` to CSV rows (see module docstring); return the trajectory key columns."""
    if fmt == "raw18":
        return ["vehicle_id"]
    loc_code = pd.factorize(df["location"], sort=True)[0]
    t0 = df["global_time"].to_numpy() - 100 * df["frame_id"].to_numpy()
    order = np.lexsort((t0, loc_code))
    lc, t = loc_code[order], t0[order]
    new = np.r_[True, (np.diff(lc) != 0) | (np.diff(t) > _SESSION_GAP_MS)]
    session = np.empty(len(df), dtype=np.int64)
    session[order] = np.cumsum(new) - 1
    df["session"] = session
    return ["location", "session", "vehicle_id"]


def _sessions_table(df: pd.DataFrame) -> list[dict]:
    t0 = (df["global_time"] - 100 * df["frame_id"]).rename("frame0_epoch_ms")
    g = df.assign(frame0_epoch_ms=t0).groupby("session", sort=True)
    tab = g.agg(location=("location", "first"), frame0_epoch_ms=("frame0_epoch_ms", "min"),
                rows=("frame_id", "size"), vehicles=("vehicle_id", "nunique"))  # fmt: skip
    local = pd.to_datetime(tab["frame0_epoch_ms"], unit="ms", utc=True).dt.tz_convert(TIMEZONE)
    tab["frame0_local"] = local.map(pd.Timestamp.isoformat)
    return tab.reset_index().astype({"location": str}).to_dict("records")


def _check_rows(df: pd.DataFrame, keys: list[str], report: _Report, check_order: bool):
    """Flag duplicate (key, frame) rows and, if asked, frames going back within a vehicle."""
    line = df["_line"].to_numpy()
    frame = df["frame_id"].to_numpy()
    kcols = [_codes(df[c]) for c in keys]

    def who(r: int) -> str:
        v = [df[c].iloc[r] for c in reversed(keys)]
        v = [repr(x) if isinstance(x, str) else int(x) for x in v]
        return ", ".join(f"{c.replace('_id', '')} {x}" for c, x in zip(reversed(keys), v))

    o = np.lexsort([line, frame, *reversed(kcols)])
    same = np.ones(len(o), dtype=bool)
    for k in kcols:
        same &= np.r_[False, k[o][1:] == k[o][:-1]]
    dup_s = same & np.r_[False, frame[o][1:] == frame[o][:-1]]
    dup = np.zeros(len(df), dtype=bool)
    dup[o[dup_s]] = True
    first_line = np.empty(len(df), dtype=np.int64)
    first_line[o[dup_s]] = line[o[np.flatnonzero(dup_s) - 1]]
    back = np.zeros(len(df), dtype=bool)
    prev_max = np.zeros(len(df), dtype=np.int64)
    if check_order:
        o = np.lexsort([line, *reversed(kcols)])
        start = np.ones(len(o), dtype=bool)
        start[1:] = False
        for k in kcols:
            start |= np.r_[True, k[o][1:] != k[o][:-1]]
        gid = np.cumsum(start) - 1
        f = frame[o] - frame.min()
        run = np.maximum.accumulate(gid * (1 << 32) + f) - gid * (1 << 32)
        prev = np.r_[0, run[:-1]]
        back_s = ~start & (f < prev)
        back[o[back_s]] = True
        prev_max[o[back_s]] = prev[back_s] + frame.min()
        back &= ~dup
    rows = np.flatnonzero(dup)
    report.flag(
        "duplicate",
        line[rows],
        lambda i: (
            f"duplicate row for {who(rows[i])} frame {frame[rows[i]]} "
            f"(first at line {first_line[rows[i]]})"
        ),
    )
    rows_b = np.flatnonzero(back)
    report.flag(
        "frame_order",
        line[rows_b],
        lambda i: (
            f"frame {frame[rows_b[i]]} of {who(rows_b[i])} comes after frame "
            f"{prev_max[rows_b[i]]}; frames must increase within a vehicle"
        ),
    )
    bad = dup | back
    return df.loc[~bad].reset_index(drop=True) if bad.any() else df
