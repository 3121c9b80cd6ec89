"""The NGSIM trajectory format: column names, units, bounds and the format error.

Shared by the reader (:mod:`birl.domains.ngsim`), the smoothing
(:mod:`birl.domains.ngsim_smooth`) and the writer and shipped pairs
(:mod:`birl.domains.ngsim_pairs`). Imports nothing of the package.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

RAW_COLUMNS = (
    "Vehicle_ID", "Frame_ID", "Total_Frames", "Global_Time", "Local_X", "Local_Y", "Global_X",
    "Global_Y", "v_Length", "v_Width", "v_Class", "v_Vel", "v_Acc", "Lane_ID", "Preceding",
    "Following", "Space_Headway", "Time_Headway",
)  # fmt: skip
COLUMNS = tuple(c.lower() for c in RAW_COLUMNS)
INT_COLUMNS = frozenset(("vehicle_id", "frame_id", "total_frames", "global_time", "v_class",
                         "lane_id", "preceding", "following"))  # fmt: skip
ZONE_COLUMNS = ("o_zone", "d_zone", "int_id", "section_id", "direction", "movement")
FRAME_S = 0.1
A_CLIP_FT = 11.2
TIMEZONE = "America/Los_Angeles"
SKIP_KINDS = ("column_count", "non_numeric", "nan", "non_integer", "negative", "out_of_range",
              "frame_order", "duplicate")  # fmt: skip
#: Columns whose values cannot be negative (ids, counts, speed, sizes, headways).
NON_NEGATIVE = ("vehicle_id", "frame_id", "total_frames", "v_length", "v_width", "v_vel",
                "preceding", "following", "space_headway", "time_headway")  # fmt: skip
#: ``v_Class``: 1 motorcycle, 2 automobile, 3 truck.
V_CLASSES = (1, 2, 3)
#: ``Lane_ID`` on the freeways (I-80: 1–6 mainline, 7 on-ramp; US-101: 1–5, 6 auxiliary,
#: 7 on-ramp, 8 off-ramp).
FREEWAY_LANES = (1, 8)
_FREEWAYS = ("i80", "us101")
_FT, _FPS, _FPS2, _NONE = "ft", "ft/s", "ft/s^2", "-"
UNITS = {
    "vehicle_id": _NONE, "frame_id": "frame (0.1 s)", "total_frames": "frames",
    "global_time": "ms since 1970-01-01 UTC", "local_x": _FT, "local_y": _FT, "global_x": _FT,
    "global_y": _FT, "v_length": _FT, "v_width": _FT, "v_class": _NONE, "v_vel": _FPS,
    "v_acc": _FPS2, "lane_id": _NONE, "preceding": _NONE, "following": _NONE,
    "space_headway": _FT, "time_headway": "s", "v_vel_smooth": _FPS, "v_acc_smooth": _FPS2,
}  # fmt: skip
_SESSION_GAP_MS = 60_000
_PAIRS_FILE = "i80_0400_0415_carfollowing_pairs.parquet"


class NGSIMFormatError(ValueError):
    """A malformed NGSIM file; ``source``, ``line`` (1-based) and ``kind`` locate it."""

    def __init__(self, source: str, line: int, kind: str, detail: str):
        self.source, self.line, self.kind = source, int(line), kind
        super().__init__(f"{source} line {line}: {detail}")


class NGSIMFormatWarning(UserWarning):
    """Rows were skipped by ``read_ngsim(..., strict=False)``; counts in ``attrs["skipped"]``."""


class _Report:
    """Skip counts by kind and the first line numbers of each (``strict=False``)."""

    def __init__(self, source: str, strict: bool):
        self.source, self.strict = source, strict
        self.counts = dict.fromkeys(SKIP_KINDS, 0)
        self.lines: dict[str, list[int]] = {k: [] for k in SKIP_KINDS}
        self.blank = 0

    def flag(self, kind: str, lines: np.ndarray, detail) -> None:
        """Raise for the first of ``lines`` (strict) or count them all; ``detail(i)`` explains."""
        if len(lines) == 0:
            return
        i = int(np.argmin(lines))
        if self.strict:
            raise NGSIMFormatError(self.source, int(lines[i]), kind, detail(i))
        self.counts[kind] += len(lines)
        self.lines[kind] = sorted(self.lines[kind] + np.sort(lines)[:20].tolist())[:20]


def _codes(s: pd.Series) -> np.ndarray:
    return s.to_numpy() if s.dtype.kind in "iu" else pd.factorize(s, sort=True)[0]
