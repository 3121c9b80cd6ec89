"""Pieces shared by the merge and car-following domains: state bins, kinematics, baselines.

* :class:`Binning`, the product of 1-D binnings that discretises both domains' states
  (``np.digitize`` semantics; in :mod:`birl.domains.binning`, re-exported here);
* the **Intelligent Driver Model** (Treiber, Hennecke & Helbing 2000) and its calibration by
  bounded least squares on simulated spacing and speed (:func:`calibrate_idm`);
* **constant speed** (acceleration 0) and **behaviour cloning** (the mean demonstrated
  acceleration of each discrete state, :class:`BehaviourCloning`);
* the follower rollout all of them, and the learned BIRL policies, are driven with
  (:func:`rollout`): the leader is replayed from data, the follower integrated exactly for a
  piecewise-constant acceleration at the frame step (0.1 s), the controller queried every
  ``hold`` frames and its action held in between; :func:`evaluate_followers` scores a set of
  controllers on a set of episodes (spacing and speed RMSE).

Kinematics of one step of length ``Δt`` with acceleration ``a`` (:func:`kinematic_step`),
speeds never negative: ``v' = v + aΔt``, ``Δy = vΔt + ½aΔt²`` when ``v + aΔt ≥ 0``, else the
vehicle stops inside the step: ``v' = 0``, ``Δy = v² / (2|a|)``.

Units are the caller's, consistently (m, m/s, m/s² for the real pairs; ft, ft/s, ft/s² for the
merge): :meth:`IDMParams.default` and :meth:`IDMParams.bounds` take ``units="m"`` or ``"ft"``.

References
----------
M. Treiber, A. Hennecke, D. Helbing. Congested traffic states in empirical observations and
microscopic simulations. Phys. Rev. E 62, 1805 (2000).
M. Treiber, A. Kesting. Traffic Flow Dynamics, Springer 2013, §11.3 and §16 (calibration).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from birl._validate import check_int, check_positive
from birl.domains.binning import BehaviourCloning, Binning

__all__ = [
    "A_MAX_FT",
    "A_MAX_M",
    "BehaviourCloning",
    "Binning",
    "FollowEpisode",
    "IDMFit",
    "IDMParams",
    "calibrate_idm",
    "idm_starts",
    "constant_speed_controller",
    "evaluate_followers",
    "idm_acceleration",
    "idm_controller",
    "kinematic_step",
    "rollout",
    "stack_episodes",
]

FT_PER_M = 1.0 / 0.3048
A_MAX_FT = 11.2
"""NGSIM's acceleration bound, ft/s² (the action range of the merge domain)."""
A_MAX_M = A_MAX_FT * 0.3048
"""The same bound in m/s² (3.414)."""
_MIN_GAP = 1e-3  # gaps below this (units of length) are treated as this in the IDM formula

#: ``controller(k, y, v) -> a``: frame index ``k`` (int), the follower's simulated positions
#: and speeds (E,) → accelerations (E,) (clipped to the bounds by :func:`rollout`).
Controller = Callable[[int, np.ndarray, np.ndarray], np.ndarray]


def kinematic_step(y, v, a, dt: float):
    """Exact step of length ``dt`` under constant acceleration ``a``, speed floored at 0.

    Parameters
    ----------
    y, v, a : array_like, broadcastable
        Position, speed (≥ 0) and acceleration.
    dt : float

    Returns
    -------
    (y', v') : arrays
        ``v' = max(0, v + a·dt)``; ``y' = y + v·dt + ½·a·dt²`` or, if the vehicle stops
        within the step, ``y + v²/(2|a|)``.

    Examples
    --------
    >>> [float(x) for x in kinematic_step(0.0, 10.0, 2.0, 1.0)]
    [11.0, 12.0]
    >>> [float(x) for x in kinematic_step(0.0, 2.0, -4.0, 1.0)]  # stops after 0.5 s, 0.5 on
    [0.5, 0.0]
    """
    y, v, a = (np.asarray(x, dtype=float) for x in (y, v, a))
    v_new = v + a * dt
    stop = v_new < 0
    dy = np.where(stop, v**2 / (2.0 * np.maximum(-a, 1e-12)), v * dt + 0.5 * a * dt**2)
    return y + dy, np.maximum(v_new, 0.0)


# ----------------------------------------------------------------------------- IDM


@dataclass(frozen=True, kw_only=True)
class IDMParams:
    """Parameters of the Intelligent Driver Model (units of the data, consistently).

    ``a_IDM(v, Δv, s) = a [1 − (v/v0)^δ − (s*(v, Δv)/s)²]`` with the desired gap
    ``s* = s0 + max(0, v·T + v·Δv / (2√(a·b)))``, ``Δv = v − v_lead`` the approach rate and
    ``s`` the net (bumper-to-bumper) gap.
    """

    v0: float
    """Desired speed (length/s)."""
    T: float
    """Safe time headway (s)."""
    s0: float
    """Jam distance (length)."""
    a: float
    """Maximum acceleration (length/s²)."""
    b: float
    """Comfortable deceleration (length/s², positive)."""
    delta: float = 4.0
    """Acceleration exponent (4, fixed in calibration)."""

    def __post_init__(self):
        for name in ("v0", "T", "a", "b", "delta"):
            check_positive(f"IDM {name}", getattr(self, name), allow_inf=True)
        if not float(self.s0) >= 0:
            raise ValueError(f"IDM s0 must be >= 0; got {self.s0}")

    FIELDS = ("v0", "T", "s0", "a", "b")

    @classmethod
    def default(cls, units: str = "m") -> IDMParams:
        """Treiber & Kesting's highway values: v0 = 30 m/s, T = 1.5 s, s0 = 2 m, a = 1 m/s²,
        b = 1.5 m/s² (converted to ft when ``units="ft"``)."""
        f = _unit_factor(units)
        return cls(v0=30.0 * f, T=1.5, s0=2.0 * f, a=1.0 * f, b=1.5 * f)

    @staticmethod
    def bounds(units: str = "m") -> tuple[np.ndarray, np.ndarray]:
        """Calibration box for ``(v0, T, s0, a, b)``: v0 1–70 m/s, T 0.1–5 s, s0 0–10 m,
        a 0.1–5 m/s², b 0.1–8 m/s² (converted for ``units="ft"``)."""
        f = _unit_factor(units)
        lo = np.array([1.0 * f, 0.1, 0.0, 0.1 * f, 0.1 * f])
        hi = np.array([70.0 * f, 5.0, 10.0 * f, 5.0 * f, 8.0 * f])
        return lo, hi

    @staticmethod
    def physical_bounds(units: str = "m") -> tuple[np.ndarray, np.ndarray]:
        """A narrower box of physically plausible drivers for ``(v0, T, s0, a, b)``: v0 5–45
        m/s, T 0.3–3 s, s0 0.5–6 m, a 0.3–4 m/s², b 0.5–5 m/s² (converted for ``units="ft"``).

        Least squares on spacing alone can trade a zero jam distance against a small
        comfortable deceleration (both lengthen the simulated gap); this box keeps the
        calibrated driver one that could exist (Treiber & Kesting 2013, Table 11.2)."""
        f = _unit_factor(units)
        lo = np.array([5.0 * f, 0.3, 0.5 * f, 0.3 * f, 0.5 * f])
        hi = np.array([45.0 * f, 3.0, 6.0 * f, 4.0 * f, 5.0 * f])
        return lo, hi

    def as_array(self) -> np.ndarray:
        return np.array([float(getattr(self, n)) for n in self.FIELDS])

    @classmethod
    def from_array(cls, x, delta: float = 4.0) -> IDMParams:
        return cls(**{n: float(v) for n, v in zip(cls.FIELDS, np.asarray(x, float))}, delta=delta)


def _unit_factor(units: str) -> float:
    if units not in ("m", "ft"):
        raise ValueError(f"units must be 'm' or 'ft'; got {units!r}")
    return FT_PER_M if units == "ft" else 1.0


def idm_acceleration(params: IDMParams, v, dv, s):
    """IDM acceleration (see :class:`IDMParams`), broadcast over ``v``, ``dv``, ``s``.

    ``s = inf`` (or NaN: no leader) gives the free-road term ``a [1 − (v/v0)^δ]``; gaps below
    1e-3 are taken as 1e-3 (a huge braking demand, clipped by the caller).

    Examples
    --------
    >>> p = IDMParams(v0=30.0, T=1.5, s0=2.0, a=1.0, b=1.5)
    >>> round(float(idm_acceleration(p, 10.0, 2.0, 20.0)), 6)
    -0.595534
    """
    v, dv, s = (np.asarray(x, dtype=float) for x in (v, dv, s))
    s = np.where(np.isnan(s), np.inf, np.maximum(s, _MIN_GAP))
    s_star = params.s0 + np.maximum(
        0.0, v * params.T + v * dv / (2.0 * np.sqrt(params.a * params.b))
    )
    free = (np.maximum(v, 0.0) / params.v0) ** params.delta
    return params.a * (1.0 - free - (s_star / s) ** 2)


# ----------------------------------------------------------------------------- episodes


@dataclass(frozen=True, eq=False)
class FollowEpisode:
    """A real follower behind a replayed leader, one row per frame (shapes (n,)).

    ``y``, ``v`` are the follower's real position (front, along the road) and speed;
    ``y_lead``, ``v_lead``, ``len_lead`` the leader's position (front), speed and length per
    frame (the leader may change, e.g. when B merges in front of A; NaN = no leader). The
    net gap is ``y_lead − len_lead − y``.
    """

    id: str
    t: np.ndarray
    y: np.ndarray
    v: np.ndarray
    y_lead: np.ndarray
    v_lead: np.ndarray
    len_lead: np.ndarray

    def __post_init__(self):
        arrs = {
            f.name: np.asarray(getattr(self, f.name), dtype=float)
            for f in dataclasses.fields(self)
            if f.name != "id"
        }
        shapes = {k: a.shape for k, a in arrs.items()}
        if len(set(shapes.values())) != 1 or arrs["t"].ndim != 1 or len(arrs["t"]) < 2:
            raise ValueError(f"FollowEpisode arrays must be 1-D of one length >= 2; got {shapes}")
        for k, a in arrs.items():
            object.__setattr__(self, k, a)

    def __len__(self) -> int:
        return len(self.t)

    @property
    def gap(self) -> np.ndarray:
        """Real net gap, shape (n,)."""
        return self.y_lead - self.len_lead - self.y


def stack_episodes(episodes: Sequence[FollowEpisode]) -> dict[str, np.ndarray]:
    """Pad episodes to the longest (NaN after the end): arrays (E, n) and ``mask`` (E, n)."""
    if not episodes:
        raise ValueError("need at least one FollowEpisode; got none")
    n = max(len(e) for e in episodes)
    out = {}
    for name in ("y", "v", "y_lead", "v_lead", "len_lead"):
        a = np.full((len(episodes), n), np.nan)
        for i, e in enumerate(episodes):
            a[i, : len(e)] = getattr(e, name)
        out[name] = a
    out["mask"] = np.arange(n)[None, :] < np.array([len(e) for e in episodes])[:, None]
    return out


def rollout(
    controller: Controller,
    y0,
    v0,
    num_frames: int,
    *,
    dt: float = 0.1,
    hold: int = 1,
    a_bounds: tuple[float, float] = (-A_MAX_FT, A_MAX_FT),
):
    """Drive ``E`` followers for ``num_frames`` frames (leaders replayed by the controller).

    At frames ``k = 0, hold, 2·hold, …`` the action ``a_k = clip(controller(k, y_k, v_k))`` is
    chosen and held for ``hold`` frames; each frame is integrated exactly
    (:func:`kinematic_step`, length ``dt``).

    Parameters
    ----------
    controller : callable ``(k, y (E,), v (E,)) -> a (E,)``
    y0, v0 : array_like (E,)
        Initial positions and speeds (the real ones at frame 0).
    num_frames : int
    dt : float
        Frame length (s), 0.1 for NGSIM.
    hold : int
        Frames per decision step.
    a_bounds : (low, high)
        Every action is clipped to it (default ±11.2, ft/s²: pass ±:data:`A_MAX_M` in m).

    Returns
    -------
    y, v, a : arrays (E, num_frames)
        Simulated positions, speeds and the action in force at each frame.
    """
    y0, v0 = np.atleast_1d(np.asarray(y0, float)), np.atleast_1d(np.asarray(v0, float))
    if y0.shape != v0.shape or y0.ndim != 1:
        raise ValueError(f"y0 and v0 must be 1-D of one shape; got {y0.shape}, {v0.shape}")
    check_int("hold", hold)
    check_int("num_frames", num_frames)
    n, e = int(num_frames), len(y0)
    y, v, acc = np.empty((e, n)), np.empty((e, n)), np.zeros((e, n))
    y[:, 0], v[:, 0] = y0, v0
    a = np.zeros(e)
    for k in range(n):
        if k % hold == 0:
            a = np.asarray(controller(k, y[:, k], v[:, k]), dtype=float).reshape(e)
            a = np.clip(np.nan_to_num(a, nan=0.0), *a_bounds)
        acc[:, k] = a
        if k + 1 < n:
            y[:, k + 1], v[:, k + 1] = kinematic_step(y[:, k], v[:, k], a, dt)
    return y, v, acc


def constant_speed_controller() -> Controller:
    """The constant-speed baseline: acceleration 0 (the follower keeps its initial speed)."""
    return lambda k, y, v: np.zeros_like(v)


def idm_controller(params: IDMParams, y_lead, v_lead, len_lead) -> Controller:
    """IDM behind replayed leaders: ``y_lead``, ``v_lead``, ``len_lead`` of shape (E, n)."""
    y_lead, v_lead, len_lead = (
        np.atleast_2d(np.asarray(x, float)) for x in (y_lead, v_lead, len_lead)
    )

    def control(k, y, v):
        gap = y_lead[:, k] - len_lead[:, k] - y
        dv = np.where(np.isnan(v_lead[:, k]), 0.0, v - v_lead[:, k])
        return idm_acceleration(params, v, dv, gap)

    return control


def _rms(x) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def evaluate_followers(episodes: Sequence[FollowEpisode], controllers: Mapping, *,
                       hold: Mapping | int = 10, frame_s: float = 0.1,
                       a_bounds=(-A_MAX_M, A_MAX_M)) -> tuple[pd.DataFrame, dict]:  # fmt: skip
    """Drive every episode's follower with each controller; per-episode errors (metres).

    ``controllers`` maps a method name to a factory ``stacked -> controller`` (the padded
    arrays of :func:`stack_episodes`); ``hold`` is frames per decision (per method, or one
    for all); actions are clipped to ``a_bounds`` (±3.414 m/s²). Returns the metrics (one row
    per episode and method: ``rmse_gap_m`` = ``sqrt(mean_t (s_sim − s_real)²)`` of the net
    gap, ``rmse_speed_mps``, ``final_gap_error_m``, ``min_gap_m``, ``collision`` (simulated
    gap < 0 at some frame), ``duration_s``) and ``{method: (gap (E, n), speed (E, n))}``.
    """
    st = stack_episodes(episodes)
    mask, n = st["mask"], st["y"].shape[1]
    real_gap = st["y_lead"] - st["len_lead"] - st["y"]
    rows, sims = [], {}
    for name, make in controllers.items():
        h = hold[name] if isinstance(hold, Mapping) else int(hold)
        y, v, _ = rollout(make(st), st["y"][:, 0], st["v"][:, 0], n, dt=frame_s, hold=h,
                          a_bounds=a_bounds)  # fmt: skip
        gap = st["y_lead"] - st["len_lead"] - y
        sims[name] = (gap, v)
        for i, ep in enumerate(episodes):
            m = mask[i]
            eg, ev = gap[i, m] - real_gap[i, m], v[i, m] - st["v"][i, m]
            low = float(gap[i, m].min())
            rows.append(dict(segment_id=ep.id, method=name, rmse_gap_m=_rms(eg),
                             rmse_speed_mps=_rms(ev), final_gap_error_m=float(eg[-1]),
                             min_gap_m=low, collision=low < 0,
                             duration_s=frame_s * m.sum()))  # fmt: skip
    return pd.DataFrame(rows), sims


# ----------------------------------------------------------------------------- calibration


@dataclass(frozen=True, eq=False)
class IDMFit:
    """Result of :func:`calibrate_idm`."""

    params: IDMParams
    """Calibrated parameters (the best start's)."""
    rmse_gap: float
    """RMS gap (spacing) error of the calibrated model on the calibration episodes."""
    rmse_speed: float
    """RMS speed error on the calibration episodes."""
    cost: float
    """Final least-squares cost ``½ Σ r²`` of the best start."""
    num_evaluations: int
    """Residual evaluations over all starts (finite-difference Jacobians not counted)."""
    success: bool
    message: str
    starts: tuple = ()
    """``(start (5,), end (5,), cost)`` of every start, in order (the best is ``params``)."""
    bounds: tuple | None = None
    """The box ``(lo (5,), hi (5,))`` the parameters were bounded to."""


def _simulate_idm(x, stacked, dt, hold, a_bounds, delta):
    p = IDMParams.from_array(x, delta=delta)
    ctl = idm_controller(p, stacked["y_lead"], stacked["v_lead"], stacked["len_lead"])
    y, v, _ = rollout(
        ctl,
        stacked["y"][:, 0],
        stacked["v"][:, 0],
        stacked["y"].shape[1],
        dt=dt,
        hold=hold,
        a_bounds=a_bounds,
    )
    return y, v


def idm_starts(x0, lo, hi, num_starts: int, seed: int = 0) -> np.ndarray:
    """``num_starts`` starting points (num_starts, 5) in the box ``[lo, hi]``: ``x0`` first,
    then a seeded Latin hypercube (one draw per stratum of each coordinate)."""
    n = check_int("num_starts", num_starts)
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    inner = lambda x: np.clip(x, lo + 1e-9 * (hi - lo), hi - 1e-9 * (hi - lo))  # noqa: E731
    out = [inner(np.asarray(x0, float))]
    if n > 1:
        rng = np.random.default_rng(seed)
        u = (rng.permuted(np.tile(np.arange(n - 1), (len(lo), 1)), axis=1).T
             + rng.random((n - 1, len(lo)))) / (n - 1)  # fmt: skip
        out += list(inner(lo + u * (hi - lo)))
    return np.stack(out)


def calibrate_idm(
    episodes: Sequence[FollowEpisode],
    *,
    units: str = "m",
    x0: IDMParams | None = None,
    speed_weight: float = 1.0,
    dt: float = 0.1,
    a_bounds: tuple[float, float] | None = None,
    max_nfev: int = 60,
    bounds: tuple | None = None,
    num_starts: int = 1,
    seed: int = 0,
) -> IDMFit:
    """Calibrate the IDM on real follower trajectories by bounded least squares.

    Every episode is simulated from the follower's real initial position and speed behind
    its replayed leader (IDM evaluated every frame, clipped to ``a_bounds``); the residuals
    over all valid frames are ``[y_sim − y_real, w·(v_sim − v_real)]`` (the spacing error
    equals the position error, the leader being the real one), ``w = speed_weight`` in s.
    ``scipy.optimize.least_squares`` (trust-region reflective, box ``bounds``, 2-point
    finite differences) minimises ``½ Σ r²`` over ``(v0, T, s0, a, b)``; δ = 4. With
    ``num_starts > 1`` it runs from ``x0`` and from ``num_starts − 1`` Latin-hypercube points
    of the box (:func:`idm_starts`) and keeps the lowest cost: the spacing cost has several
    local optima (a zero jam distance traded against a small deceleration, for one).

    Parameters
    ----------
    episodes : sequence of FollowEpisode
    units : {"m", "ft"}
        Units of the data (sets the default start and the box).
    x0 : IDMParams, optional
        First start (default :meth:`IDMParams.default`), clipped into the box.
    a_bounds : (low, high), optional
        Acceleration clip; default ±11.2 ft/s² in the given units.
    max_nfev : int
        Budget of residual evaluations per start (each one simulates every episode once).
    bounds : (lo (5,), hi (5,)), optional
        The box of ``(v0, T, s0, a, b)``; default :meth:`IDMParams.bounds` (wide);
        :meth:`IDMParams.physical_bounds` is the box of plausible drivers.
    num_starts : int
        Starts of the optimiser (the best is kept).
    seed : int
        Seeds the Latin-hypercube starts.

    Returns
    -------
    IDMFit
    """
    from scipy.optimize import least_squares

    stacked = stack_episodes(episodes)
    lo, hi = IDMParams.bounds(units) if bounds is None else (np.asarray(b, float) for b in bounds)
    if lo.shape != (5,) or hi.shape != (5,) or np.any(lo >= hi):
        raise ValueError(f"bounds must be two arrays (5,) with lo < hi; got {lo}, {hi}")
    x0 = IDMParams.default(units) if x0 is None else x0
    amax = A_MAX_M if units == "m" else A_MAX_FT
    a_bounds = (-amax, amax) if a_bounds is None else a_bounds
    mask = stacked["mask"]

    def residuals(x):
        y, v = _simulate_idm(x, stacked, dt, 1, a_bounds, x0.delta)
        r = np.concatenate([(y - stacked["y"])[mask], speed_weight * (v - stacked["v"])[mask]])
        return np.nan_to_num(r, nan=1e6)

    runs, nfev = [], 0
    for start in idm_starts(x0.as_array(), lo, hi, num_starts, seed):
        res = least_squares(
            residuals, start, bounds=(lo, hi), x_scale=hi - lo, max_nfev=max_nfev, diff_step=1e-3
        )
        runs.append((start, res))
        nfev += int(res.nfev)
    best = min(runs, key=lambda r: r[1].cost)[1]
    y, v = _simulate_idm(best.x, stacked, dt, 1, a_bounds, x0.delta)
    return IDMFit(
        params=IDMParams.from_array(best.x, delta=x0.delta),
        rmse_gap=float(np.sqrt(np.mean((y - stacked["y"])[mask] ** 2))),
        rmse_speed=float(np.sqrt(np.mean((v - stacked["v"])[mask] ** 2))),
        cost=float(best.cost),
        num_evaluations=nfev,
        success=bool(best.success),
        message=str(best.message),
        starts=tuple((s, r.x, float(r.cost)) for s, r in runs),
        bounds=(lo, hi),
    )
