"""A–B–C on-ramp merge scenarios from NGSIM-format trajectories (thesis §5.2.5).

B merges from the on-ramp (lane 7 on I-80) into the rightmost mainline lane (6) between a
follower A (the expert whose behaviour is learned) and a leader C. From a trajectory frame
such as :func:`birl.domains.ngsim.read_ngsim` returns (ft, ft/s, 10 Hz):

1. **mergers B**: vehicles seen in ``ramp_lane`` and later in ``merge_lane``; B's
   *reference frame* ``t_ref`` is its first frame in ``merge_lane`` after its first frame in
   ``ramp_lane`` (the first frame at which NGSIM assigns it to the mainline lane);
2. at ``t_ref``, among the other vehicles in ``merge_lane``: **A** = the one just behind B
   (largest ``local_y`` below B's), **C** = the one just ahead (smallest ``local_y`` above);
   a merger lacking either is listed in ``rejected`` with the reason;
3. the **full** trajectories of A, B and C (all lanes) are joined on the frames common to the
   three: one wide row per (scenario, frame) with the 13 attributes of :data:`ROLE_ATTRIBUTES`
   per vehicle, prefixed ``A_``, ``B_``, ``C_`` — the 39 attributes of thesis Fig. 5.8 —
   plus ``A_v_vel_smooth`` … when the input has smoothed kinematics, and the state variables

   ``D_AC = Y_A − Y_C``, ``D_AB = Y_A − Y_B`` (ft), ``V_AC = V_A − V_C``, ``V_AB = V_A − V_B``
   (ft/s), with ``Y = local_y`` and ``V`` the speed column (smoothed by default);
4. the **risk-prone** verdict (A speeds up to keep B from merging in front of it), by the
   documented, parameterised :class:`RiskRule`, with the numbers behind it.

Trajectories are keyed on ``(location, session, vehicle_id)`` when those columns exist (CSV
input), so ids repeated across locations and recording periods never meet.

**Smoothing rule** (:func:`smoothing_default`, the one rule of ``birl ngsim extract``,
``birl highway fit``, the demo and notebook 03): a file written by ``birl simulate-i80`` is read
as it is, since SUMO's kinematics are exact and the ~4 s acceleration smoother would spread the
braking after a cut-in back into the window before it; measured NGSIM is smoothed
(:func:`~birl.domains.ngsim.smooth_kinematics`), since differentiating noisy positions
amplifies the noise. ``smooth=True``/``False`` overrides the default. A simulated file is
recognised by the simulator's signature: ``global_x − local_y`` is one constant on every row
(the simulator's fixed offset; real State Plane coordinates never satisfy it).

Several files (:func:`read_scenarios`) pool their scenarios, numbered ``0..`` across files in
the order given, each with its ``source`` (the file name) and ``source_scenario_id``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from birl._validate import check_positive
from birl.domains.ngsim import FRAME_S

__all__ = [
    "ROLE_ATTRIBUTES",
    "STATE_VARIABLES",
    "ABCScenarios",
    "RiskRule",
    "extract_abc",
    "find_mergers",
    "is_simulated",
    "pool_scenarios",
    "read_scenarios",
    "risk_verdict",
    "smoothing_default",
]

ROLE_ATTRIBUTES = (
    "vehicle_id", "frame_id", "local_x", "local_y", "v_length", "v_width", "v_class", "v_vel",
    "v_acc", "lane_id", "preceding", "following", "space_headway",
)  # fmt: skip
"""The 13 NGSIM fields kept per vehicle (Table 5.1 less Total_Frames, Global_Time, Global_X,
Global_Y and Time_Headway): 3 × 13 = 39 attributes."""
STATE_VARIABLES = ("D_AC", "D_AB", "V_AC", "V_AB")
_SMOOTH = ("v_vel_smooth", "v_acc_smooth")


@dataclass(frozen=True, kw_only=True)
class RiskRule:
    """When a scenario is *risk-prone*: A speeds up to keep B from merging in front of it.

    Over the window ``[t_ref − window_s, t_ref]`` before B's first frame in the merge lane
    (the frames of it that A, B and C share, first ``t₀`` and last ``t₁``):

    * ``mean_acc_A`` = A's mean acceleration over the window > ``a_min``; by default
      (``mean_acceleration="speed"``) ``ΔV_A / Δt``, the exact mean of the acceleration,
      which the ~4 s acceleration smoother cannot contaminate with the hard braking that
      follows a cut-in; ``"column"`` averages the acceleration column instead;
    * ``dv_A = V_A(t₁) − V_A(t₀)`` > ``dv_min``;
    * if ``gap_closing``: ``d_DAB = D_AB(t₁) − D_AB(t₀) > 0`` (A gains on B; ``D_AB < 0``
      while A is behind);

    ``require="both"`` needs the two kinematic criteria, ``"either"`` one of them; a window
    the three share for less than ``min_coverage·window_s`` gives no verdict (not
    risk-prone, reason "window not covered"). Defaults: 3 s, 1.0 ft/s² (≈ 0.3 m/s², above the
    noise floor of smoothed NGSIM accelerations), 2.0 ft/s (≈ 1.4 mph).
    """

    window_s: float = 3.0
    """Window length before ``t_ref`` (s)."""
    a_min: float = 1.0
    """Threshold on A's mean acceleration over the window (ft/s²)."""
    dv_min: float = 2.0
    """Threshold on the rise of A's speed over the window (ft/s)."""
    require: str = "both"
    """``"both"``: acceleration and speed criteria; ``"either"``: at least one."""
    gap_closing: bool = True
    """Also require A to gain on B over the window."""
    min_coverage: float = 0.5
    """Fraction of the window the three vehicles must share for a verdict."""
    mean_acceleration: str = "speed"
    """``"speed"``: ``ΔV_A/Δt`` over the window; ``"column"``: mean of A's acceleration."""

    def __post_init__(self):
        check_positive("window_s", self.window_s)
        if self.require not in ("both", "either"):
            raise ValueError(f"require must be 'both' or 'either'; got {self.require!r}")
        if self.mean_acceleration not in ("speed", "column"):
            raise ValueError(
                f"mean_acceleration must be 'speed' or 'column'; got {self.mean_acceleration!r}"
            )
        if not 0 <= self.min_coverage <= 1:
            raise ValueError(f"min_coverage must be in [0, 1]; got {self.min_coverage}")


def risk_verdict(t, acc_a, v_a, d_ab, rule: RiskRule) -> dict:
    """Apply ``rule`` to the window's samples (each shape (W,), times ``t`` in s, ascending).

    Returns
    -------
    dict
        ``mean_acc_A`` (ft/s²), ``dv_A`` (ft/s), ``d_DAB`` (ft), ``window_covered_s`` (s),
        ``risk_prone`` (bool) and ``reason`` (str: the criteria and their values).

    Examples
    --------
    >>> t = np.arange(31) * 0.1
    >>> v = risk_verdict(t, np.full(31, 4.0), 30 + 4 * t, -40 + 2 * t**2, RiskRule())
    >>> bool(v["risk_prone"]), round(v["dv_A"], 6)
    (True, 12.0)
    """
    t, acc_a, v_a, d_ab = (np.asarray(x, dtype=float) for x in (t, acc_a, v_a, d_ab))
    if not (t.shape == acc_a.shape == v_a.shape == d_ab.shape and t.ndim == 1):
        raise ValueError(
            f"t, acc_a, v_a, d_ab must be 1-D of one length; got {t.shape}, {acc_a.shape}, "
            f"{v_a.shape}, {d_ab.shape}"
        )
    covered = float(t[-1] - t[0]) if len(t) else 0.0
    out = dict(mean_acc_A=np.nan, dv_A=np.nan, d_DAB=np.nan, window_covered_s=covered)
    if len(t) < 2 or covered < rule.min_coverage * rule.window_s - 1e-9:
        return out | dict(risk_prone=False, reason=f"window not covered ({covered:.1f} s)")
    dv = float(v_a[-1] - v_a[0])
    mean_acc = dv / covered if rule.mean_acceleration == "speed" else float(acc_a.mean())
    out.update(mean_acc_A=mean_acc, dv_A=dv)
    out["d_DAB"] = float(d_ab[-1] - d_ab[0])
    ok_a, ok_v = out["mean_acc_A"] > rule.a_min, out["dv_A"] > rule.dv_min
    kin = (ok_a and ok_v) if rule.require == "both" else (ok_a or ok_v)
    gap = out["d_DAB"] > 0 or not rule.gap_closing
    why = [
        f"mean a_A {out['mean_acc_A']:.2f} {'>' if ok_a else '<='} {rule.a_min} ft/s^2",
        f"dV_A {out['dv_A']:.2f} {'>' if ok_v else '<='} {rule.dv_min} ft/s",
        f"D_AB {'closing' if out['d_DAB'] > 0 else 'opening'} by {abs(out['d_DAB']):.1f} ft",
    ]
    return out | dict(risk_prone=bool(kin and gap), reason="; ".join(why))


def _session_keys(df: pd.DataFrame) -> list[str]:
    return [c for c in ("location", "session") if c in df]


def find_mergers(df: pd.DataFrame, *, merge_lane: int = 6, ramp_lane: int = 7) -> pd.DataFrame:
    """Vehicles seen in ``ramp_lane`` and later in ``merge_lane`` (the B candidates).

    Returns
    -------
    DataFrame
        One row per merger: the session keys (if any), ``vehicle_id``, ``ramp_frame`` (first
        frame in ``ramp_lane``), ``ref_frame`` (first frame in ``merge_lane`` after it) and
        ``y_ref`` (its ``local_y`` there, ft); sorted by session, ``ref_frame``, id.
    """
    _require(df, ("vehicle_id", "frame_id", "lane_id", "local_y"))
    keys = [*_session_keys(df), "vehicle_id"]
    ramp = df.loc[df["lane_id"] == ramp_lane].groupby(keys, sort=False)["frame_id"].min()
    ramp = ramp.rename("ramp_frame").reset_index()
    m = df.loc[df["lane_id"] == merge_lane, [*keys, "frame_id", "local_y"]].merge(ramp, on=keys)
    m = m.loc[m["frame_id"] > m["ramp_frame"]]
    first = m.loc[m.groupby(keys, sort=False)["frame_id"].idxmin()]
    out = first.rename(columns={"frame_id": "ref_frame", "local_y": "y_ref"})
    out = out[[*keys, "ramp_frame", "ref_frame", "y_ref"]]
    return out.sort_values([*keys[:-1], "ref_frame", "vehicle_id"]).reset_index(drop=True)


def _require(df: pd.DataFrame, cols) -> None:
    missing = [c for c in cols if c not in df]
    if missing:
        raise ValueError(f"trajectory frame lacks columns {missing}; got {list(df.columns)}")


@dataclass(frozen=True, eq=False)
class ABCScenarios:
    """Extracted A–B–C scenarios (all of them; :attr:`risk_prone` gives the subset).

    Attributes
    ----------
    scenarios : DataFrame, one row per scenario
        ``scenario_id``, session keys, ``b_id``, ``a_id``, ``c_id``, ``ramp_frame``,
        ``ref_frame``, ``first_frame``, ``last_frame``, ``n_frames``, the state variables at
        ``ref_frame`` (``D_AC_ref`` …), the :func:`risk_verdict` numbers (``mean_acc_A``,
        ``dv_A``, ``d_DAB``, ``window_covered_s``), ``risk_prone`` and ``reason``.
    trajectories : DataFrame, one row per (scenario, common frame)
        ``scenario_id``, session keys, ``frame_id``, ``t`` (s from ``ref_frame``, negative
        before the merge), ``A_*``/``B_*``/``C_*`` (13 attributes each, + smoothed
        kinematics if present), ``D_AC``, ``D_AB`` (ft), ``V_AC``, ``V_AB`` (ft/s).
    rejected : DataFrame
        Mergers without a complete triple: session keys, ``b_id``, ``ref_frame``, ``reason``.
    rule : RiskRule
    """

    scenarios: pd.DataFrame
    trajectories: pd.DataFrame
    rejected: pd.DataFrame
    rule: RiskRule

    @property
    def risk_prone(self) -> ABCScenarios:
        """The risk-prone scenarios and their trajectories."""
        keep = self.scenarios.loc[self.scenarios["risk_prone"], "scenario_id"]
        traj = self.trajectories.loc[self.trajectories["scenario_id"].isin(keep)]
        return dataclasses.replace(
            self,
            scenarios=self.scenarios.loc[self.scenarios["risk_prone"]].reset_index(drop=True),
            trajectories=traj.reset_index(drop=True),
        )

    def _tables(self) -> dict[str, pd.DataFrame]:
        return dict(scenarios=self.scenarios, trajectories=self.trajectories,
                    rejected=self.rejected)  # fmt: skip

    def to_parquet(self, directory, *, prefix: str = "abc") -> dict[str, Path]:
        """Write ``<prefix>_{scenarios,trajectories,rejected}.parquet``; return the paths."""
        return self._write(directory, prefix, "parquet")

    def to_csv(self, directory, *, prefix: str = "abc") -> dict[str, Path]:
        """Write ``<prefix>_{scenarios,trajectories,rejected}.csv``; return the paths."""
        return self._write(directory, prefix, "csv")

    def _write(self, directory, prefix: str, kind: str) -> dict[str, Path]:
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        out = {}
        for name, tab in self._tables().items():
            out[name] = d / f"{prefix}_{name}.{kind}"
            if kind == "parquet":
                tab.to_parquet(out[name], index=False)
            else:
                tab.to_csv(out[name], index=False)
        return out


def extract_abc(
    df: pd.DataFrame,
    *,
    merge_lane: int = 6,
    ramp_lane: int = 7,
    rule: RiskRule | None = None,
    speed: str = "auto",
    accel: str = "auto",
    frame_s: float = FRAME_S,
) -> ABCScenarios:
    """Extract the A–B–C merge scenarios of ``df`` (steps 1–4 of the module docstring).

    Parameters
    ----------
    df : DataFrame
        NGSIM trajectories (:func:`~birl.domains.ngsim.read_ngsim`), at least
        :data:`ROLE_ATTRIBUTES`; ``frame_id`` sorted or not.
    merge_lane, ramp_lane : int
        Lane ids of the rightmost mainline lane and the on-ramp (6 and 7 on I-80).
    rule : RiskRule, optional
        The risk-prone rule (default ``RiskRule()``).
    speed, accel : str
        Columns for ``V`` and A's acceleration; ``"auto"`` = ``v_vel_smooth`` /
        ``v_acc_smooth`` when present, else the raw ``v_vel`` / ``v_acc``.
    frame_s : float
        Seconds per frame (0.1).

    Returns
    -------
    ABCScenarios
        ``scenarios`` numbered 0.. in order of (session, ``ref_frame``, B's id).
    """
    rule = RiskRule() if rule is None else rule
    _require(df, ROLE_ATTRIBUTES)
    speed = ("v_vel_smooth" if "v_vel_smooth" in df else "v_vel") if speed == "auto" else speed
    accel = ("v_acc_smooth" if "v_acc_smooth" in df else "v_acc") if accel == "auto" else accel
    _require(df, (speed, accel))
    sk = _session_keys(df)
    extra = [c for c in dict.fromkeys((*_SMOOTH, speed, accel)) if c not in ROLE_ATTRIBUTES]
    extra = [c for c in extra if c in df]
    df = df.sort_values([*sk, "vehicle_id", "frame_id"], kind="stable").reset_index(drop=True)
    mergers = find_mergers(df, merge_lane=merge_lane, ramp_lane=ramp_lane)
    a_c, rejected = _neighbours(df, mergers, sk, merge_lane)

    # row range of each vehicle's trajectory in the sorted frame
    k = [*sk, "vehicle_id"]
    start = np.flatnonzero(~df.duplicated(k).to_numpy())
    spans = df.loc[start, k].assign(lo=start, hi=np.r_[start[1:], len(df)])
    cols = {c: df[c].to_numpy() for c in (*ROLE_ATTRIBUTES, *extra)}
    parts, rows = [], []
    for sid, sc in enumerate(a_c.itertuples(index=False)):
        ranges = {r: _span(spans, sk, sc, getattr(sc, f"{r.lower()}_id")) for r in "ABC"}
        frames = [cols["frame_id"][slice(*ranges[r])] for r in "ABC"]
        common = np.intersect1d(np.intersect1d(frames[0], frames[1]), frames[2])
        part = {"scenario_id": np.full(len(common), sid)}
        part |= {c: np.full(len(common), getattr(sc, c), dtype=object) for c in sk}
        part |= {"frame_id": common, "t": (common - sc.ref_frame) * frame_s}
        for r, f in zip("ABC", frames):
            idx = ranges[r][0] + np.searchsorted(f, common)
            part |= {f"{r}_{c}": cols[c][idx] for c in (*ROLE_ATTRIBUTES, *extra)}
        part["D_AC"] = part["A_local_y"] - part["C_local_y"]
        part["D_AB"] = part["A_local_y"] - part["B_local_y"]
        part["V_AC"] = part[f"A_{speed}"] - part[f"C_{speed}"]
        part["V_AB"] = part[f"A_{speed}"] - part[f"B_{speed}"]
        lo = sc.ref_frame - int(round(rule.window_s / frame_s))
        w = (common >= lo) & (common <= sc.ref_frame)
        verdict = risk_verdict(part["t"][w], part[f"A_{accel}"][w], part[f"A_{speed}"][w],
                               part["D_AB"][w], rule)  # fmt: skip
        at = int(np.searchsorted(common, sc.ref_frame))
        rows.append(
            dict(scenario_id=sid, **{c: getattr(sc, c) for c in sk}, b_id=sc.b_id,
                 a_id=sc.a_id, c_id=sc.c_id, ramp_frame=sc.ramp_frame, ref_frame=sc.ref_frame,
                 first_frame=int(common[0]), last_frame=int(common[-1]), n_frames=len(common),
                 **{f"{v}_ref": float(part[v][at]) for v in STATE_VARIABLES}, **verdict)
        )  # fmt: skip
        parts.append(pd.DataFrame(part))
    traj = pd.concat(parts, ignore_index=True) if parts else _empty_trajectories(sk, extra)
    for c in sk:
        traj[c] = traj[c].astype(df[c].dtype)
    scen = pd.DataFrame(rows) if rows else pd.DataFrame(columns=["scenario_id", "risk_prone"])
    scen["risk_prone"] = scen["risk_prone"].astype(bool)
    units = {"t": "s", "D_AC": "ft", "D_AB": "ft", "V_AC": "ft/s", "V_AB": "ft/s"}
    traj.attrs.update(units=units, speed=speed, accel=accel, frame_s=frame_s)
    scen.attrs.update(rule=dataclasses.asdict(rule), merge_lane=merge_lane, ramp_lane=ramp_lane)
    return ABCScenarios(scen, traj, rejected, rule)


def _span(spans: pd.DataFrame, sk: list[str], sc, vid) -> tuple[int, int]:
    m = spans["vehicle_id"].to_numpy() == vid
    for c in sk:
        m &= spans[c].to_numpy() == getattr(sc, c)
    i = int(np.flatnonzero(m)[0])
    return int(spans["lo"].iloc[i]), int(spans["hi"].iloc[i])


def _empty_trajectories(sk: list[str], extra: list[str]) -> pd.DataFrame:
    cols = ["scenario_id", *sk, "frame_id", "t"]
    cols += [f"{r}_{c}" for r in "ABC" for c in (*ROLE_ATTRIBUTES, *extra)]
    return pd.DataFrame(columns=[*cols, *STATE_VARIABLES])


def _neighbours(df, mergers, sk, merge_lane) -> tuple[pd.DataFrame, pd.DataFrame]:
    """A (just behind) and C (just ahead) of each merger in the merge lane at its ref frame."""
    lane = df.loc[df["lane_id"] == merge_lane, [*sk, "frame_id", "vehicle_id", "local_y"]]
    m = mergers.rename(columns={"vehicle_id": "b_id"})
    cand = m.merge(lane, left_on=[*sk, "ref_frame"], right_on=[*sk, "frame_id"])
    cand = cand.loc[cand["vehicle_id"] != cand["b_id"]]
    dy = cand["local_y"] - cand["y_ref"]
    key = [*sk, "b_id"]
    behind = cand.loc[dy < 0]
    ahead = cand.loc[dy > 0]
    a = behind.loc[behind.groupby(key)["local_y"].idxmax(), [*key, "vehicle_id"]]
    c = ahead.loc[ahead.groupby(key)["local_y"].idxmin(), [*key, "vehicle_id"]]
    out = m.merge(a.rename(columns={"vehicle_id": "a_id"}), on=key, how="left")
    out = out.merge(c.rename(columns={"vehicle_id": "c_id"}), on=key, how="left")
    miss_a, miss_c = out["a_id"].isna(), out["c_id"].isna()
    reason = np.where(miss_a & miss_c, "no merge-lane vehicle behind or ahead of B",
                      np.where(miss_a, "no merge-lane vehicle behind B (A)",
                               "no merge-lane vehicle ahead of B (C)"))  # fmt: skip
    bad = miss_a | miss_c
    rejected = out.loc[bad, [*key, "ref_frame"]].assign(reason=reason[bad.to_numpy()])
    ok = out.loc[~bad].astype({"a_id": np.int64, "c_id": np.int64})
    return ok.reset_index(drop=True), rejected.reset_index(drop=True)


# ----------------------------------------------------------------------------- files


def is_simulated(df: pd.DataFrame) -> bool:
    """Whether ``df`` was written by ``birl simulate-i80``: ``global_x − local_y`` constant.

    >>> df = pd.DataFrame(dict(local_y=[0.0, 3.5, 9.0], global_x=[6042000.0, 6042003.5, 6042009.0]))
    >>> is_simulated(df), is_simulated(df.assign(global_x=[1.0, 5.0, 2.0]))
    (True, False)
    """
    if not {"global_x", "local_y"} <= set(df.columns) or len(df) == 0:
        return False
    d = df["global_x"].to_numpy(float) - df["local_y"].to_numpy(float)
    return bool(np.ptp(d) < 0.05)  # the text format keeps 2 decimals


def smoothing_default(df: pd.DataFrame, smooth: bool | None = None) -> bool:
    """The smoothing rule (module docstring): ``smooth`` if given, else not for a simulated file
    and yes for measured NGSIM."""
    return (not is_simulated(df)) if smooth is None else bool(smooth)


def pool_scenarios(parts, sources) -> ABCScenarios:
    """Scenarios of several files as one :class:`ABCScenarios` (ids ``0..`` in order).

    ``parts`` are the files' :class:`ABCScenarios`, ``sources`` their names; the pooled
    ``scenarios`` and ``trajectories`` gain ``source`` and ``source_scenario_id``.
    """
    parts, sources = list(parts), [str(s) for s in sources]
    if not parts or len(parts) != len(sources):
        raise ValueError(f"need one source name per part; got {len(parts)} parts, {len(sources)}")
    kinds = {bool(set(_SMOOTH) & {c[2:] for c in p.trajectories.columns}) for p in parts}
    if len(kinds) > 1:
        raise ValueError(
            "cannot pool smoothed and unsmoothed files (their speed columns differ); pass "
            "smooth=True or smooth=False (--smooth / --no-smooth) to read them all alike"
        )
    scen, traj, rej, offset = [], [], [], 0
    for part, src in zip(parts, sources):
        ids = part.scenarios["scenario_id"].to_numpy(int)
        new = {int(i): offset + k for k, i in enumerate(ids)}
        sc = part.scenarios.assign(source=src, source_scenario_id=ids)
        sc["scenario_id"] = [new[int(i)] for i in ids]
        tr = part.trajectories.assign(source=src)
        tr["source_scenario_id"] = tr["scenario_id"].to_numpy(int)
        tr["scenario_id"] = tr["source_scenario_id"].map(new).to_numpy(int)
        scen.append(sc)
        traj.append(tr)
        rej.append(part.rejected.assign(source=src))
        offset += len(ids)
    out_s = pd.concat(scen, ignore_index=True)
    out_t = pd.concat(traj, ignore_index=True)
    out_s.attrs.update(parts[0].scenarios.attrs, sources=sources)
    out_t.attrs.update(parts[0].trajectories.attrs)
    return ABCScenarios(out_s, out_t, pd.concat(rej, ignore_index=True), parts[0].rule)


def read_scenarios(paths, *, smooth: bool | None = None, rule: RiskRule | None = None,
                   strict: bool = True, location: str | None = None) -> ABCScenarios:  # fmt: skip
    """Read NGSIM files (or every ``*.txt[.gz]``/``*.csv[.gz]`` of a folder) and pool their
    A–B–C scenarios; each file smoothed by :func:`smoothing_default` unless ``smooth`` says.

    ``scenarios.attrs["smoothed"]`` maps each file name to whether it was smoothed.
    """
    from birl.domains.ngsim import read_ngsim, smooth_kinematics

    files = []
    for p in [paths] if isinstance(paths, str | Path) else list(paths):
        p = Path(p)
        if p.is_dir():
            found = sorted(q for q in p.iterdir() if q.name.endswith(_NGSIM_SUFFIXES))
            if not found:
                raise ValueError(f"folder {p} holds no NGSIM file (*{', *'.join(_NGSIM_SUFFIXES)})")
            files += found
        else:
            files.append(p)
    if not files:
        raise ValueError("no NGSIM file given")
    parts, smoothed = [], {}
    for f in files:
        df = read_ngsim(f, smooth=False, strict=strict, location=location)
        smoothed[f.name] = smoothing_default(df, smooth)
        if smoothed[f.name]:
            df = smooth_kinematics(df)
        parts.append(extract_abc(df, rule=rule))
    out = pool_scenarios(parts, [f.name for f in files])
    out.scenarios.attrs["smoothed"] = smoothed
    return out


_NGSIM_SUFFIXES = (".txt", ".txt.gz", ".csv", ".csv.gz")
