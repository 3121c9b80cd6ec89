"""Smoothing of NGSIM speeds and accelerations along each vehicle's frames.

Re-exported by :mod:`birl.domains.ngsim`.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from birl._validate import check_positive
from birl.domains.ngsim_format import A_CLIP_FT, FRAME_S, _codes

__all__ = ["smooth_kinematics"]


def _segments(df: pd.DataFrame, keys: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """Position in and distance to the end of each contiguous (step-1 frame) run, shape (N,)."""
    frame = df["frame_id"].to_numpy()
    start = np.r_[True, np.diff(frame) != 1]
    for k in keys:
        v = df[k].to_numpy()
        start[1:] |= v[1:] != v[:-1]
    idx = np.arange(len(frame))
    first = np.maximum.accumulate(np.where(start, idx, 0))
    end = np.r_[np.flatnonzero(start)[1:], len(frame)] - 1
    last = end[np.cumsum(start) - 1]
    return idx - first, last - idx


def _sema(x: np.ndarray, pos: np.ndarray, rem: np.ndarray, width: float, dt_s: float):
    """Symmetric exponential moving average (Thiemann et al. 2008, eq. 1), per segment.

    ``x̃ᵢ = Σ_{|k|≤Dᵢ} x_{i+k} wᵏ / Σ_{|k|≤Dᵢ} wᵏ`` with ``w = e^{−1/Δ}``, ``Δ = width/dt``,
    ``Dᵢ = min(3Δ, pos_i, rem_i)`` (the window shrinks symmetrically at a segment's ends).
    In O(N): with ``F(i) = Σ_{k≥0} wᵏ x_{i+k}`` and ``B(i) = Σ_{k≥0} wᵏ x_{i−k}`` (two
    first-order recursions over the whole array), ``Σ_{k=0}^{D} wᵏ x_{i+k} = F(i) −
    w^{D+1} F(i+D+1)``, likewise for B, and ``Σ_{|k|≤D} w^{|k|} = 1 + 2w(1 − w^D)/(1 − w)``.
    """
    from scipy.signal import lfilter

    delta = width / dt_s
    w = np.exp(-1.0 / delta)
    d = np.minimum(np.minimum(pos, rem), int(round(3 * delta)))
    x = np.asarray(x, dtype=float)
    i = np.arange(len(x))
    fwd = np.r_[lfilter([1.0], [1.0, -w], x[::-1])[::-1], 0.0]  # fwd[i] = F(i), F(N) = 0
    bwd = np.r_[0.0, lfilter([1.0], [1.0, -w], x)]  # bwd[i + 1] = B(i), B(-1) = 0
    wd = w ** (d + 1.0)
    num = fwd[i] - wd * fwd[i + d + 1] + bwd[i + 1] - wd * bwd[i - d] - x
    return num / (1.0 + 2.0 * w * (1.0 - w**d) / (1.0 - w))


def _diff(x: np.ndarray, pos: np.ndarray, rem: np.ndarray, dt_s: float) -> np.ndarray:
    """Central differences inside a segment, one-sided at its ends, 0 on single points."""
    nxt = np.r_[x[1:], x[-1:]] if len(x) else x
    prv = np.r_[x[:1], x[:-1]] if len(x) else x
    hi = np.where(rem > 0, nxt, x)
    lo = np.where(pos > 0, prv, x)
    span = ((rem > 0).astype(float) + (pos > 0)) * dt_s
    return np.divide(hi - lo, span, out=np.zeros(len(x)), where=span > 0)


def smooth_kinematics(
    df: pd.DataFrame,
    method: str = "ema",
    *,
    width_x: float = 0.5,
    width_v: float = 1.0,
    width_a: float = 4.0,
    window_s: float = 2.0,
    polyorder: int = 3,
    a_max: float = A_CLIP_FT,
    position: str = "local_y",
    frame_s: float = FRAME_S,
) -> pd.DataFrame:
    """Speed and acceleration recomputed from positions, per vehicle; adds two columns.

    Differentiating noisy positions amplifies the noise (Thiemann, Treiber & Kesting 2008),
    so the raw ``v_vel``/``v_acc`` are kept and ``v_vel_smooth``, ``v_acc_smooth`` added
    (units of ``position`` per s, per s²). Each trajectory is cut into runs of consecutive
    frames (grouped by ``location``, ``session``, ``vehicle_id`` where present; the frame must
    be sorted within a vehicle) and smoothed run by run:

    * ``"ema"``: the symmetric exponential moving average of Thiemann et al. (see
      :func:`_sema`): positions with width ``width_x`` (0.5 s, their position width),
      velocity = central difference of the smoothed positions, smoothed with ``width_v``
      (1 s), acceleration = central difference of that, smoothed with ``width_a`` (4 s);
      the v/a widths are those of the NGSIM.jl implementation of the same filter.
    * ``"savgol"``: Savitzky–Golay on positions, window ``window_s`` (rounded to an odd number
      of frames, shrunk on short runs), polynomial order ``polyorder``; v and a are the
      filter's first and second derivatives.

    Accelerations are clipped to ``±a_max`` (11.2 ft/s², NGSIM's own bound).

    Parameters
    ----------
    df : DataFrame with ``frame_id``, ``vehicle_id`` and ``position`` (shape (N, ...))
    method : {"ema", "savgol"}

    Returns
    -------
    DataFrame
        A copy of ``df`` with ``v_vel_smooth`` and ``v_acc_smooth`` (N,).

    References
    ----------
    C. Thiemann, M. Treiber, A. Kesting, "Estimating acceleration and lane-changing dynamics
    from Next Generation Simulation trajectory data", TRR 2088 (2008); arXiv:0804.0108.
    """
    if method not in ("ema", "savgol"):
        raise ValueError(f"method must be 'ema' or 'savgol'; got {method!r}")
    missing = [c for c in ("vehicle_id", "frame_id", position) if c not in df]
    if missing:
        raise ValueError(f"smooth_kinematics needs columns {missing}; got {list(df.columns)}")
    widths = dict(width_x=width_x, width_v=width_v, width_a=width_a, window_s=window_s,
                  frame_s=frame_s, a_max=a_max)  # fmt: skip
    for name, value in widths.items():
        check_positive(name, value, allow_inf=True)
    keys = [c for c in ("location", "session", "vehicle_id") if c in df]
    order = np.lexsort([_codes(df[c]) for c in reversed([*keys, "frame_id"])])
    ordered = bool(np.all(order == np.arange(len(df))))
    sdf = df if ordered else df.iloc[order]
    pos, rem = _segments(sdf, keys)
    y = sdf[position].to_numpy(dtype=float)
    if method == "ema":
        ys = _sema(y, pos, rem, width_x, frame_s)
        v = _sema(_diff(ys, pos, rem, frame_s), pos, rem, width_v, frame_s)
        a = _sema(_diff(v, pos, rem, frame_s), pos, rem, width_a, frame_s)
    else:
        from scipy.signal import savgol_filter

        v, a = _diff(y, pos, rem, frame_s), np.zeros(len(y))
        w0 = int(round(window_s / frame_s)) // 2 * 2 + 1  # odd number of frames
        w0 = max(w0, polyorder + 2 + polyorder % 2)
        for s in np.flatnonzero(pos == 0):
            n = rem[s] + 1
            w = min(w0, n if n % 2 else n - 1)
            if w <= polyorder:
                continue
            seg = slice(s, s + n)
            v[seg] = savgol_filter(y[seg], w, polyorder, deriv=1, delta=frame_s)
            a[seg] = savgol_filter(y[seg], w, polyorder, deriv=2, delta=frame_s)
    a = np.clip(a, -a_max, a_max)
    if not ordered:
        v[order], a[order] = v.copy(), a.copy()
    out = df.copy(deep=False)  # copy-on-write: the caller's frame is left as it was
    out["v_vel_smooth"] = v
    out["v_acc_smooth"] = a
    return out
