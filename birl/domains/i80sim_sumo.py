"""Running SUMO under TraCI for the I-80 section, and its FCD output as NGSIM rows.

The controller, the run and :func:`fcd_to_ngsim` of :mod:`birl.domains.i80sim`, which
re-exports them.
"""

from __future__ import annotations

import contextlib
import io
import os
import subprocess
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from birl.domains.i80sim_drivers import (
    _AUX_M,
    _COMFORT_DECEL,
    _EPOCH_MS,
    _FRAME_S,
    _GLOBAL_X0,
    _GLOBAL_Y0,
    _NGSIM_CLASS,
    _NO_HEADWAY_S,
    LANE_FT,
    M_TO_FT,
    DriverType,
)
from birl.domains.ngsim import COLUMNS

if TYPE_CHECKING:
    from birl.domains.i80sim import I80SimConfig

__all__ = ["fcd_to_ngsim"]


class _Controller:
    """Per-step TraCI control beside the auxiliary lane: forced merges and gap closers.

    The rules are in the module docstring. Lane-change modes: 1621 is SUMO's default
    (strategic changes, others' safe gaps respected); a deciding merger gets 1364 (no
    strategic change of its own; a TraCI request is carried out avoiding immediate collisions
    only), so it moves over exactly when :meth:`step` asks it to.
    """

    _DEFAULT_LC, _FORCE_LC = 1621, 1364

    def __init__(self, conn, traci, config: I80SimConfig):
        self.conn, self.error, self.config = conn, traci.TraCIException, config
        tc = traci.constants
        self.keys = (tc.VAR_LANE_ID, tc.VAR_LANEPOSITION, tc.VAR_SPEED, tc.VAR_TYPE)
        # vehicles on the lane-6 stretch beside the auxiliary lane and on its neighbours
        conn.lane.subscribeContext("sec_a_1", tc.CMD_GET_VEHICLE_VARIABLE, 5.0, list(self.keys))
        drivers = config.drivers
        self.length = {k: d.length for k, d in drivers.items()}
        self.tau = {k: d.tau for k, d in drivers.items()}
        self.reaction = {k: d.action_step for k, d in drivers.items()}
        self.close = {k: d.gap_closing_accel for k, d in drivers.items() if d.gap_closing_accel}
        self.force = {k: d.forced_merge_headway_s for k, d in drivers.items()
                      if d.forced_merge_headway_s}  # fmt: skip
        self.closing: set[str] = set()
        self.commit: dict[str, float] = {}
        self.relax: dict[str, float] = {}
        self.t = 0.0
        self.episodes = 0
        """Times a gap closer started closing."""
        self.forced = 0
        """Forced merges decided."""

    def step(self) -> None:
        """Read the vehicles beside the auxiliary lane and set speeds / lane-change modes."""
        lane_k, pos_k, v_k, type_k = self.keys
        near = self.conn.lane.getContextSubscriptionResults("sec_a_1") or {}
        # a vehicle whose parameters TraCI changed drives a copy of its vType, "<type>@<id>"
        for v in near.values():
            v[type_k] = v[type_k].split("@", 1)[0]
        aux = [(v[pos_k], vid, v[type_k]) for vid, v in near.items() if v[lane_k] == "sec_a_0"]
        speed = {vid: v[v_k] for vid, v in near.items()}
        six = sorted((v[pos_k], v[v_k], vid, v[type_k]) for vid, v in near.items()
                     if v[lane_k] == "sec_a_1")  # fmt: skip
        closing = set()
        committed = [yb for yb, b, _ in aux if b in self.commit]
        for i, (y, v, vid, vtype) in enumerate(six):
            a = self.close.get(vtype)
            y_lead = six[i + 1][0] if i + 1 < len(six) else np.inf
            if a and any(y < yb < y_lead and yb - y <= self.config.trigger_m for yb in committed):
                if vid not in self.closing:
                    self.conn.vehicle.setTau(vid, self.config.closing_tau_s)
                    self.episodes += 1
                self.conn.vehicle.setSpeed(vid, v + a * _FRAME_S)
                closing.add(vid)
        self._release(self.closing - closing, lambda vid: self.conn.vehicle.setSpeed(vid, -1.0))
        self.relax.update({vid: self.t for vid in self.closing - closing})
        self.closing = closing
        due = [v for v, t0 in self.relax.items() if self.t - t0 >= self.config.relax_s]
        for vid in due:
            del self.relax[vid]
        self._release([v for v in due if v not in closing], self._restore_tau)
        self.t += _FRAME_S
        for yb, vid, vtype in aux:
            h, t0 = self.force.get(vtype), self.commit.get(vid)
            if not h or (t0 is None and yb < self.config.force_after_m):
                continue
            back = [(y, v, t) for y, v, _, t in six if y <= yb]
            front = [(y - self.length[t], v) for y, v, _, t in six if y > yb]
            (ya, va, _), vb = back[-1] if back else (-np.inf, 0.0, vtype), speed[vid]
            yc, vc = front[0] if front else (np.inf, vb)
            lag, dv, dvc = yb - self.length[vtype] - ya, max(va - vb, 0.0), max(vb - vc, 0.0)
            # room for the follower to notice (one action step) and slow down to B's speed
            brake = dv * self.config.lag_reaction_s + dv**2 / (2 * _COMFORT_DECEL)
            # and for B itself behind C
            lead_ok = yc - yb >= 1.0 + dvc * self.reaction[vtype] + dvc**2 / (2 * _COMFORT_DECEL)
            if t0 is None:
                need = max(self.config.min_lag_m, 1.0 + h * va + brake)
                if lag >= need and lead_ok:  # decide, signal, start moving over
                    self.commit[vid] = self.t
                    self.conn.vehicle.setLaneChangeMode(vid, self._FORCE_LC)
                    self.forced += 1
            elif self.t - t0 >= self.config.commit_s:
                if lag >= 0.5 + self.config.execute_headway_s * va + brake and lead_ok:
                    self.conn.vehicle.changeLane(vid, 1, _FRAME_S)  # a request for one step
                elif self.t - t0 >= self.config.commit_s + 2.0:  # the gap has gone: give up
                    self._release([vid], self._restore_lc)
                    del self.commit[vid]
        on_aux = {vid for _, vid, _ in aux}
        done = [vid for vid in self.commit if vid not in on_aux]
        self._release(done, self._restore_lc)
        for vid in done:
            del self.commit[vid]

    def _restore_lc(self, vid: str) -> None:
        self.conn.vehicle.setLaneChangeMode(vid, self._DEFAULT_LC)

    def _restore_tau(self, vid: str) -> None:
        self.conn.vehicle.setTau(vid, self.tau[self.conn.vehicle.getTypeID(vid).split("@")[0]])

    def _release(self, vids, undo) -> None:
        for vid in sorted(vids):
            with contextlib.suppress(self.error):  # the vehicle may have left the network
                undo(vid)


def _run_sumo(sumo, traci, workdir: Path, net, routes, add, config, seed, warmup_s, end_s):
    """Run SUMO under TraCI with the gap-closing controller; FCD of the section to CSV."""
    (workdir / "section.sel.txt").write_text("edge:sec_a\nedge:sec_b\n")
    fcd = workdir / "fcd.csv"
    cmd = [os.path.join(sumo.SUMO_HOME, "bin", "sumo"), "-n", str(net), "-r", str(routes),
           "-a", str(add), "--step-length", str(_FRAME_S), "--seed", str(seed), "--begin", "0",
           "--end", f"{end_s:.1f}", "--max-depart-delay", str(config.max_depart_delay_s),
           "--time-to-teleport", "-1", "--fcd-output", str(fcd), "--fcd-output.acceleration",
           "--fcd-output.filter-edges.input-file", str(workdir / "section.sel.txt"),
           "--fcd-output.attributes", "id,type,speed,acceleration,lane,pos",
           "--device.fcd.begin", f"{warmup_s:.1f}", "--precision", "3",
           "--collision.mingap-factor", "0", "--collision.action", "warn",
           "--collision-output", str(workdir / "collisions.xml"),
           "--no-step-log", "--no-warnings", "--threads", "1"]  # fmt: skip
    label = f"birl-i80-{os.getpid()}-{time.monotonic_ns()}"
    with contextlib.redirect_stdout(io.StringIO()):  # traci prints its connection retries
        traci.start(cmd, label=label, stdout=subprocess.DEVNULL)
    conn = traci.getConnection(label)
    control = _Controller(conn, traci, config)
    try:
        for _ in range(int(round(end_s / _FRAME_S))):
            conn.simulationStep()
            control.step()
    finally:
        conn.close()
    collisions = workdir / "collisions.xml"
    control.collisions = collisions.read_text().count("<collision ") if collisions.exists() else 0
    return fcd, control


def fcd_to_ngsim(fcd, drivers: dict[str, DriverType], *, warmup_s: float = 0.0) -> pd.DataFrame:
    """Convert SUMO's section FCD (CSV) to NGSIM rows (snake_case columns, ft, ft/s).

    ``local_y`` = front position from the section's entry, ``local_x`` = centre of the lane
    from the left edge (``(lane − ½)·12`` ft; lane changes are instantaneous in SUMO's default
    model), ``global_x = X₀ + local_y``, ``global_y = Y₀ − local_x`` (a fixed offset),
    ``frame_id = round((t − warmup_s)/0.1) + 1``, ``global_time`` = 17:00 PDT 13 April 2005 +
    100 ms per frame, ids 1.. by first appearance. ``preceding``/``following`` are the nearest
    vehicles ahead/behind in the same lane and frame (0 = none), ``space_headway`` the
    front-to-front distance to the preceding one and ``time_headway = space_headway / v``
    (9999.99 when ``v = 0``, as in NGSIM; 0 without a preceding vehicle).

    Returns
    -------
    DataFrame, shape (N, 18)
        Sorted by ``(vehicle_id, frame_id)``.
    """
    raw = pd.read_csv(fcd, sep=";").dropna(subset=["vehicle_id"])
    if raw.empty:
        return pd.DataFrame({c: pd.Series(dtype=float) for c in COLUMNS})
    edge, idx = raw["vehicle_lane"].str.rsplit("_", n=1, expand=True).to_numpy().T
    idx, on_a = idx.astype(int), edge == "sec_a"
    lane = np.where(on_a, 7 - idx, 6 - idx)
    y = (raw["vehicle_pos"].to_numpy() + np.where(on_a, 0.0, _AUX_M)) * M_TO_FT
    frame = np.rint((raw["timestep_time"].to_numpy() - warmup_s) / _FRAME_S).astype(np.int64) + 1
    sid = raw["vehicle_id"].to_numpy()
    first = pd.DataFrame({"sid": sid, "f": frame}).groupby("sid")["f"].min().reset_index()
    first = first.sort_values(["f", "sid"], kind="stable")
    ids = dict(zip(first["sid"], range(1, len(first) + 1)))
    types = raw["vehicle_type"].str.split("@", n=1).str[0].map(drivers)  # "<type>@<id>" copies
    if types.isna().any():
        raise ValueError(f"FCD names vTypes {sorted(set(raw['vehicle_type'][types.isna()]))} "
                         f"not among the driver types {sorted(drivers)}")  # fmt: skip
    df = pd.DataFrame({
        "vehicle_id": np.array([ids[s] for s in sid], dtype=np.int64), "frame_id": frame,
        "global_time": _EPOCH_MS + 100 * (frame - 1), "local_x": (lane - 0.5) * LANE_FT,
        "local_y": y, "v_length": [t.length * M_TO_FT for t in types],
        "v_width": [t.width * M_TO_FT for t in types],
        "v_class": [_NGSIM_CLASS[t.vclass] for t in types],
        "v_vel": raw["vehicle_speed"].to_numpy() * M_TO_FT,
        "v_acc": raw["vehicle_acceleration"].to_numpy() * M_TO_FT, "lane_id": lane,
    })  # fmt: skip
    df["global_x"] = _GLOBAL_X0 + df["local_y"]
    df["global_y"] = _GLOBAL_Y0 - df["local_x"]
    df = df.sort_values(["frame_id", "lane_id", "local_y"], kind="stable").reset_index(drop=True)
    same = (df["frame_id"].to_numpy()[1:] == df["frame_id"].to_numpy()[:-1]) & (
        df["lane_id"].to_numpy()[1:] == df["lane_id"].to_numpy()[:-1]
    )
    vid, yy, v = df["vehicle_id"].to_numpy(), df["local_y"].to_numpy(), df["v_vel"].to_numpy()
    prec = np.zeros(len(df), dtype=np.int64)
    foll = np.zeros(len(df), dtype=np.int64)
    prec[:-1] = np.where(same, vid[1:], 0)
    foll[1:] = np.where(same, vid[:-1], 0)
    gap = np.zeros(len(df))
    gap[:-1] = np.where(same, yy[1:] - yy[:-1], 0.0)
    df["preceding"], df["following"], df["space_headway"] = prec, foll, gap
    th = np.divide(gap, v, out=np.full(len(df), _NO_HEADWAY_S), where=v > 0)
    df["time_headway"] = np.where(prec > 0, np.minimum(th, _NO_HEADWAY_S), 0.0)
    df["total_frames"] = df.groupby("vehicle_id")["frame_id"].transform("size")
    df = df.sort_values(["vehicle_id", "frame_id"], kind="stable").reset_index(drop=True)
    return df[list(COLUMNS)]
