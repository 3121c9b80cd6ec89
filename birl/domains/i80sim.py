"""The I-80 Powell Street on-ramp simulated with Eclipse SUMO, written as NGSIM trajectories.

The NGSIM I-80 files cannot be downloaded where the package is built and tested, so the merge
pipeline runs on a SUMO simulation of the same study section, converted to the
raw 18-column NGSIM format. All SUMO input is generated at run time (plain XML → netconvert;
``sumo`` driven through TraCI); SUMO is the optional extra ``pip install "birl[sumo]"``,
imported only when a simulation runs.

Network (x along the freeway; NGSIM lane 1 = leftmost, SUMO lane index 0 = rightmost):

=========  ===============  ==================================================================
edge       x (m)            lanes
=========  ===============  ==================================================================
``up``     −400 … 0         7: SUMO 0 = the on-ramp behind a barrier (no lane change either
                            way), 1–6 mainline; vehicles enter here
``sec_a``  0 … 213.36       7: NGSIM lane 7 (SUMO 0) = the auxiliary lane, 700 ft, without
                            onward connection (ramp drivers must merge into lane 6 before it
                            ends; mainline drivers may not enter it)
``sec_b``  213.36 … 502.92  6: the rest of the 1,650 ft study section (only ``sec_a`` +
                            ``sec_b`` are recorded; ``local_y`` from x = 0)
``down``   + 50             6
``bn``     + 300            6: the bottleneck, a variable speed sign alternating "go" and
                            near-stop phases (times and speeds drawn from the seed)
=========  ===============  ==================================================================

700 ft for the auxiliary lane is a reading of the site (lane 7 = the Powell Street on-ramp),
not a measured value; lanes are 12 ft wide, the limit 65 mph (16 mph on ramp and auxiliary
lane: ramp traffic enters from a city street). Demand is oversaturated (1,300 veh/h per
mainline lane, 1,200 veh/h on the ramp, Poisson; what cannot enter within 2 s is dropped), so
the bottleneck sets the flow and the section sits in its queue, with stop-and-go waves.

Drivers (:data:`MAINLINE_DRIVERS`, :data:`RAMP_DRIVERS`; Krauss car following with a 1 s
action step, i.e. a reaction time, which makes the queue string-unstable; LC2013 lane
changing) differ in length, headway, acceleration, imperfection, speed factor and
cooperation. Two behaviours are added through TraCI (:class:`_Controller`):

* **forced merges**: a ramp driver past ``force_after_m`` *decides* to merge when the gap
  behind it in lane 6 is at least ``max(min_lag_m, 1 m + h·v_A + r_A)`` (``h`` = its
  ``forced_merge_headway_s``; ``r_A = Δv·lag_reaction_s + Δv²/(2·4 m/s²)``, room for the
  follower A to slow to B's speed, ``Δv = max(v_A − v_B, 0)``) and the gap ahead at least
  ``1 m + r_B`` (B's own room behind C, with its action step as reaction time); it changes
  lane ``commit_s`` later (the manoeuvre before NGSIM's lane id flips) if the gaps are then
  still ``0.5 m + execute_headway_s·v_A + r_A`` and ``1 m + r_B``, "avoiding immediate
  collisions" only (TraCI lane-change mode 1364), else it gives up 2 s later. SUMO's own
  safe-gap merges also occur.
* **non-cooperative gap closers** (``gap_closing_accel = a > 0``; ``lcCooperative = 0``): in
  lane 6, with a deciding ramp driver 0–``trigger_m`` ahead in the gap before them, they take
  a ``closing_tau_s`` headway and the target speed ``v + a·Δt`` each step (SUMO keeps it
  safe), until the ramp driver has merged or left the gap; their headway returns
  ``relax_s`` later.

Floating-car data (``--fcd-output``, 0.1 s) of the section become NGSIM rows
(:func:`fcd_to_ngsim`), written by :func:`birl.domains.ngsim.write_ngsim`. SUMO counts only
overlaps as collisions and keeps the vehicles (no teleport), so every trajectory stays
continuous; :class:`I80SimResult` reports how many there were.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np
import pandas as pd

from birl._validate import check_int, check_positive
from birl.domains.ngsim import write_ngsim

__all__ = [
    "AUX_LANE_FT",
    "MAINLINE_DRIVERS",
    "RAMP_DRIVERS",
    "SECTION_FT",
    "SHIPPED_FILE",
    "DriverType",
    "I80SimConfig",
    "I80SimResult",
    "fcd_to_ngsim",
    "main_simulate",
    "count_merges",
    "simulate_i80",
    "shipped_file",
    "simulate_i80_command",
]

from birl.domains.i80sim_drivers import (  # noqa: F401  (re-exported)
    _AUX_M,
    _FRAME_S,
    _SECTION_M,
    AUX_LANE_FT,
    LANE_FT,
    M_TO_FT,
    MAINLINE_DRIVERS,
    RAMP_DRIVERS,
    SECTION_FT,
    DriverType,
)
from birl.domains.i80sim_sumo import _run_sumo, fcd_to_ngsim

SHIPPED_FILE = "i80_sim_seed6_300s_lanes6-7.txt.gz"
_SUMO_HINT = 'the I-80 simulation needs Eclipse SUMO: pip install "birl[sumo]"'


@dataclass(frozen=True, kw_only=True)
class I80SimConfig:
    """Geometry, demand, bottleneck and gap-closing parameters of :func:`simulate_i80`."""

    mainline_vph_per_lane: float = 1300.0
    """Offered demand per mainline lane (veh/h; Poisson arrivals)."""
    ramp_vph: float = 1200.0
    """Offered on-ramp demand (veh/h)."""
    upstream_m: float = 400.0
    """Length of the entry edge ahead of the section (m)."""
    downstream_m: float = 50.0
    """Distance from the section's end to the bottleneck (m)."""
    bottleneck_m: float = 300.0
    """Length of the bottleneck edge (m)."""
    speed_limit_mps: float = 29.06
    """Mainline speed limit (65 mph)."""
    ramp_speed_mps: float = 7.0
    """Speed limit of the ramp beside the entry edge (m/s; 16 mph, from a city street)."""
    aux_speed_mps: float = 7.0
    """Speed limit of the auxiliary lane (m/s; 16 mph)."""
    go_speed_mps: tuple[float, float] = (16.0, 22.0)
    """Range of the bottleneck's "go" speed (m/s, uniform)."""
    stop_speed_mps: tuple[float, float] = (0.5, 2.5)
    """Range of the bottleneck's "stop" speed (m/s)."""
    go_s: tuple[float, float] = (40.0, 80.0)
    """Range of a "go" phase's duration (s)."""
    stop_s: tuple[float, float] = (10.0, 20.0)
    """Range of a "stop" phase's duration (s)."""
    fill_s: float = 60.0
    """Initial stop phase that builds the queue (s)."""
    trigger_m: float = 25.0
    """A gap closer reacts to a ramp vehicle whose front is 0–trigger_m ahead of its own."""
    closing_tau_s: float = 0.8
    """Headway a gap closer accepts while closing (s)."""
    lag_reaction_s: float = 0.0
    """Reaction time (s) a forced merger allows the follower when it judges the gap behind."""
    min_lag_m: float = 2.0
    """Smallest gap behind it (m) a forced merger decides to merge into, at any speed."""
    execute_headway_s: float = 0.2
    """Headway (s) of the follower a deciding merger still needs when it changes lane."""
    relax_s: float = 4.0
    """A gap closer returns to its own headway this long after it stopped closing (s)."""
    force_after_m: float = 10.0
    """Forced mergers decide only this far along the auxiliary lane (m)."""
    commit_s: float = 2.0
    """Time (s) from a forced merger's decision to its lane change."""
    max_depart_delay_s: float = 2.0
    """Offered vehicles that cannot enter within this time are dropped (s)."""
    mainline_drivers: tuple[DriverType, ...] = field(default=MAINLINE_DRIVERS)
    """Mainline vType distribution."""
    ramp_drivers: tuple[DriverType, ...] = field(default=RAMP_DRIVERS)
    """On-ramp vType distribution."""

    def __post_init__(self):
        for name in ("mainline_vph_per_lane", "ramp_vph", "upstream_m", "downstream_m",
                     "bottleneck_m", "speed_limit_mps", "ramp_speed_mps", "aux_speed_mps",
                     "trigger_m"):  # fmt: skip
            check_positive(name, getattr(self, name), allow_inf=True)
        for name in ("go_speed_mps", "stop_speed_mps", "go_s", "stop_s"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ValueError(f"{name} must be a range 0 < low <= high; got {(lo, hi)}")
        names = [d.name for d in (*self.mainline_drivers, *self.ramp_drivers)]
        if len(set(names)) != len(names) or not self.mainline_drivers or not self.ramp_drivers:
            raise ValueError(f"driver type names must be unique and both sets non-empty: {names}")

    @property
    def drivers(self) -> dict[str, DriverType]:
        """All driver types by name."""
        return {d.name: d for d in (*self.mainline_drivers, *self.ramp_drivers)}


@dataclass(frozen=True)
class I80SimResult:
    """What :func:`simulate_i80` wrote; path-like (``os.fspath(result)`` is the file).

    ``rows``/``vehicles``: written; ``section_vehicles``: seen in the section (all lanes);
    ``vehicles_per_15min``: those present at the start + the later entries scaled to 15 min
    (NGSIM's "vehicles tracked in 15 minutes"); ``ramp_vehicles``: seen in lane 7;
    ``merges``: lane 7 → 6 changes; ``gap_closing_episodes`` / ``forced_merges``: controller
    interventions over the whole run; ``collisions``: overlaps SUMO registered (kept, not
    teleported); ``mean_speed_mph`` over the section's rows; ``wall_s``.
    """

    path: Path
    seed: int
    minutes: float
    warmup_s: float
    lanes: tuple[int, ...] | None
    rows: int
    vehicles: int
    section_vehicles: int
    vehicles_per_15min: float
    ramp_vehicles: int
    merges: int
    gap_closing_episodes: int
    forced_merges: int
    collisions: int
    mean_speed_mph: float
    sumo_version: str
    wall_s: float

    def __fspath__(self) -> str:
        return os.fspath(self.path)


def _sumo_version(sumo) -> str:
    out = subprocess.run([os.path.join(sumo.SUMO_HOME, "bin", "sumo"), "--version"],
                         capture_output=True, text=True).stdout.split()  # fmt: skip
    return out[3] if len(out) > 3 and out[:3] == ["Eclipse", "SUMO", "sumo"] else "unknown"


def _import_sumo():
    """``(sumo, traci)``, or ImportError naming the extra to install."""
    try:
        import sumo
    except ImportError as err:
        raise ImportError(_SUMO_HINT) from err
    tools = os.path.join(sumo.SUMO_HOME, "tools")
    if tools not in sys.path:
        sys.path.append(tools)  # traci ships in SUMO_HOME/tools
    try:
        import traci
    except ImportError as err:
        raise ImportError(f"{_SUMO_HINT} (traci not found in {tools})") from err
    return sumo, traci


def _write(path: Path, lines) -> Path:
    path.write_text("\n".join(lines) + "\n")
    return path


def write_network(workdir, config: I80SimConfig, netconvert: str) -> Path:
    """Write the plain node/edge/connection XML and build ``i80.net.xml`` with netconvert."""
    d = Path(workdir)
    xs = {"n0": -config.upstream_m, "n1": 0.0, "n2": _AUX_M, "n3": _SECTION_M}
    xs["n4"] = _SECTION_M + config.downstream_m
    xs["n5"] = xs["n4"] + config.bottleneck_m
    _write(d / "i80.nod.xml", ["<nodes>", *(f'  <node id="{k}" x="{x:.2f}" y="0"/>'
                                           for k, x in xs.items()), "</nodes>"])  # fmt: skip
    v, w = config.speed_limit_mps, LANE_FT / M_TO_FT
    edge = '  <edge id="{}" from="{}" to="{}" numLanes="{}" speed="%s" width="%.4f">' % (v, w)  # noqa: UP031
    _write(d / "i80.edg.xml", [
        "<edges>",
        edge.format("up", "n0", "n1", 7),
        f'    <lane index="0" changeLeft="emergency" speed="{config.ramp_speed_mps}"/>',
        '    <lane index="1" changeRight="emergency"/>', "  </edge>",
        edge.format("sec_a", "n1", "n2", 7),
        f'    <lane index="0" speed="{config.aux_speed_mps}"/>',
        '    <lane index="1" changeRight="emergency"/>',
        "  </edge>",
        *(edge.format(e, a, b, 6) + "</edge>"
          for e, a, b in (("sec_b", "n2", "n3"), ("down", "n3", "n4"), ("bn", "n4", "n5"))),
        "</edges>",
    ])  # fmt: skip
    con = '  <connection from="{}" to="{}" fromLane="{}" toLane="{}"/>'
    _write(d / "i80.con.xml", [
        "<connections>", *(con.format("up", "sec_a", i, i) for i in range(7)),
        *(con.format("sec_a", "sec_b", i + 1, i) for i in range(6)),
        *(con.format(a, b, i, i) for a, b in (("sec_b", "down"), ("down", "bn")) for i in range(6)),
        "</connections>",
    ])  # fmt: skip
    net = d / "i80.net.xml"
    cmd = [netconvert, "-n", "i80.nod.xml", "-e", "i80.edg.xml", "-x", "i80.con.xml", "-o",
           net.name, "--no-internal-links", "--no-turnarounds", "--offset.disable-normalization",
           "--default.junctions.radius", "0", "--junctions.corner-detail", "0", "-W"]  # fmt: skip
    _check_call(cmd, d)
    return net


def _check_call(cmd: list[str], cwd: Path) -> None:
    proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True)
    if proc.returncode:
        raise RuntimeError(f"{Path(cmd[0]).name} failed ({proc.returncode}): {proc.stderr[-2000:]}")


def write_demand(workdir, config: I80SimConfig, end_s: float, rng: np.random.Generator):
    """Write the routes (flows, vType distributions) and the bottleneck's speed-sign schedule.

    Returns ``(routes_path, additional_path)``. The schedule is a fill phase at the stop
    speed for ``fill_s``, then alternating go/stop phases with speeds and durations drawn
    uniformly from the config's ranges by ``rng``.
    """
    d = Path(workdir)
    lines = ["<routes>"]
    for name, pop in (("mainline", config.mainline_drivers), ("ramp", config.ramp_drivers)):
        lines += [f'  <vTypeDistribution id="{name}">', *("    " + t.to_xml() for t in pop),
                  "  </vTypeDistribution>"]  # fmt: skip
    lines.append('  <route id="i80" edges="up sec_a sec_b down bn"/>')
    flow = ('  <flow id="{}" type="{}" route="i80" begin="0" end="{:.1f}" period="exp({:.6f})" '
            'departLane="{}" departSpeed="max"/>')  # fmt: skip
    for lane in range(1, 7):  # SUMO lane 6 = NGSIM lane 1
        lines.append(flow.format(f"m{7 - lane}_", "mainline", end_s,
                                 config.mainline_vph_per_lane / 3600, lane))  # fmt: skip
    lines.append(flow.format("r_", "ramp", end_s, config.ramp_vph / 3600, 0))
    routes = _write(d / "i80.rou.xml", [*lines, "</routes>"])
    steps, t = [(0.0, rng.uniform(*config.stop_speed_mps))], config.fill_s
    while t < end_s:
        steps.append((t, rng.uniform(*config.go_speed_mps)))
        t += rng.uniform(*config.go_s)
        steps.append((t, rng.uniform(*config.stop_speed_mps)))
        t += rng.uniform(*config.stop_s)
    lanes = " ".join(f"bn_{i}" for i in range(6))
    add = _write(d / "i80.add.xml", [
        f'<additional>\n  <variableSpeedSign id="bottleneck" lanes="{lanes}">',
        *(f'    <step time="{a:.1f}" speed="{b:.2f}"/>' for a, b in steps),
        "  </variableSpeedSign>\n</additional>",
    ])  # fmt: skip
    return routes, add


def shipped_file() -> Path:
    """The simulated file shipped with the package (see ``birl/data/i80_sim/README.md``)."""
    return Path(str(resources.files("birl") / "data" / "i80_sim" / SHIPPED_FILE))


def count_merges(df: pd.DataFrame) -> int:
    """Lane 7 → lane 6 changes between consecutive frames of one vehicle."""
    df = df.sort_values(["vehicle_id", "frame_id"], kind="stable")
    same = df["vehicle_id"].eq(df["vehicle_id"].shift())
    return int((same & df["lane_id"].eq(6) & df["lane_id"].shift().eq(7)).sum())


def _check_lanes(lanes) -> tuple[int, ...] | None:
    if lanes is None:
        return None
    try:
        out = tuple(sorted({int(x) for x in lanes}))
    except (TypeError, ValueError) as err:
        raise TypeError(f"lanes must be None or a sequence of lane ids; got {lanes!r}") from err
    if not out or out[0] < 1 or out[-1] > 7:
        raise ValueError(f"lanes must be non-empty ids in 1..7 (7 = on-ramp); got {lanes!r}")
    return out


def simulate_i80(
    minutes: float = 5.0,
    seed: int = 0,
    out="i80_sim.txt.gz",
    *,
    lanes=None,
    gzip: bool = True,
    warmup_s: float = 300.0,
    config: I80SimConfig | None = None,
) -> I80SimResult:
    """Simulate the I-80 on-ramp section and write its NGSIM trajectories to ``out``.

    Runs ``warmup_s + 60·minutes`` simulated seconds (0.1 s steps) and records the section
    after the warm-up: ``minutes`` × 600 frames. All randomness comes from ``seed`` (SUMO's
    ``--seed`` and the bottleneck schedule's ``np.random.default_rng(seed)``): the same
    seed writes the same file.

    Parameters
    ----------
    minutes : float
        Recorded simulated time (min), > 0.
    seed : int
        Seed, >= 0.
    out : str or Path
        Output file; must end in ``.gz`` exactly when ``gzip`` is true.
    lanes : sequence of int, optional
        Keep the vehicles ever seen in these NGSIM lanes, with all their rows (lanes 6–7
        hold every A, B and C of the merge; frames then stay consecutive per vehicle, and
        rows in other lanes may name neighbours that are not in the file). ``None``: all.
    gzip : bool
        Gzip-compress the output.
    warmup_s : float
        Simulated seconds before recording (the queue takes ≈ 4 minutes to settle), >= 0.
    config : I80SimConfig, optional

    Returns
    -------
    I80SimResult
        Path-like summary: rows, vehicles, merges, vehicles per 15 minutes, wall time.

    Raises
    ------
    ImportError
        SUMO is not installed (``pip install "birl[sumo]"``).
    ValueError
        Bad ``minutes``, ``seed``, ``warmup_s``, ``lanes`` or a suffix not matching ``gzip``.

    Examples
    --------
    >>> res = simulate_i80(6, seed=1, out="i80.txt.gz", lanes=(6, 7))  # doctest: +SKIP
    >>> res.merges, res.vehicles_per_15min  # doctest: +SKIP
    """
    t0 = time.perf_counter()
    check_positive("minutes", minutes)
    check_int("seed", seed, 0)
    if not warmup_s >= 0:
        raise ValueError(f"warmup_s must be >= 0 (s); got {warmup_s}")
    out = Path(out)
    if (out.suffix == ".gz") != bool(gzip):
        raise ValueError(f"out {out.name!r} must end in '.gz' exactly when gzip=True; got "
                         f"gzip={gzip}")  # fmt: skip
    lanes = _check_lanes(lanes)
    config = I80SimConfig() if config is None else config
    sumo, traci = _import_sumo()
    end_s = warmup_s + 60.0 * minutes
    with tempfile.TemporaryDirectory(prefix="birl-i80-") as tmp:
        work = Path(tmp)
        net = write_network(work, config, os.path.join(sumo.SUMO_HOME, "bin", "netconvert"))
        routes, add = write_demand(work, config, end_s, np.random.default_rng(seed))
        fcd, control = _run_sumo(sumo, traci, work, net, routes, add, config, int(seed),
                                  warmup_s, end_s)  # fmt: skip
        df = fcd_to_ngsim(fcd, config.drivers, warmup_s=warmup_s)
    section_vehicles = int(df["vehicle_id"].nunique())
    at_start = int((df["frame_id"] == 1).sum())  # in the section when recording starts
    ramp_vehicles = int(df.loc[df["lane_id"] == 7, "vehicle_id"].nunique())
    mean_mph = float(df["v_vel"].mean() / M_TO_FT * 3600 / 1609.344) if len(df) else 0.0
    if lanes is not None:
        keep = df.loc[df["lane_id"].isin(lanes), "vehicle_id"].unique()
        df = df.loc[df["vehicle_id"].isin(keep)].reset_index(drop=True)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_ngsim(df, out, decimals=2)
    return I80SimResult(
        path=out, seed=int(seed), minutes=float(minutes), warmup_s=float(warmup_s),
        lanes=lanes, rows=len(df), vehicles=int(df["vehicle_id"].nunique()),
        section_vehicles=section_vehicles,
        vehicles_per_15min=at_start + (section_vehicles - at_start) * 15.0 / float(minutes),
        ramp_vehicles=ramp_vehicles, merges=count_merges(df),
        gap_closing_episodes=control.episodes, forced_merges=control.forced,
        collisions=control.collisions,
        mean_speed_mph=mean_mph, sumo_version=_sumo_version(sumo),
        wall_s=time.perf_counter() - t0,
    )  # fmt: skip


def _format(res: I80SimResult) -> str:
    return (f"wrote {res.path}: {res.rows} rows, {res.vehicles} vehicles"
            f" (lanes {'all' if res.lanes is None else ','.join(map(str, res.lanes))});"
            f" section: {res.section_vehicles} vehicles ({res.vehicles_per_15min:.0f} per 15 min),"
            f" {res.ramp_vehicles} in lane 7, {res.merges} merges 7->6,"
            f" {res.gap_closing_episodes} gap-closing episodes, {res.collisions} collisions,"
            f" mean {res.mean_speed_mph:.1f} mph;"
            f" SUMO {res.sumo_version}, {res.wall_s:.1f} s")  # fmt: skip


def simulate_i80_command(
    minutes: float = 5.0,
    seed: int = 0,
    out: str = "i80_sim.txt.gz",
    lanes: str | None = None,
    warmup_s: float = 300.0,
) -> I80SimResult:
    """``birl simulate-i80``: run :func:`simulate_i80` and print its summary.

    ``lanes`` is a comma-separated list (``"6,7"``) or empty for all lanes; the output is
    gzip-compressed when ``out`` ends in ``.gz``. Plain typed keyword arguments, so the
    function can be registered as a typer command as it is.
    """
    lane_ids = None if not lanes else [s for s in str(lanes).split(",") if s.strip()]
    res = simulate_i80(minutes, seed, out, lanes=lane_ids, gzip=str(out).endswith(".gz"),
                       warmup_s=warmup_s)  # fmt: skip
    print(_format(res))
    return res


def main_simulate(argv=None) -> int:
    """Command line: ``python -m birl.domains.i80sim --minutes M --seed S --out FILE``."""
    p = argparse.ArgumentParser(prog="birl simulate-i80", description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=5.0, help="recorded simulated minutes")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="i80_sim.txt.gz", help="output (.gz = gzip-compressed)")
    p.add_argument("--lanes", default=None, help="comma-separated NGSIM lanes, e.g. 6,7")
    p.add_argument("--warmup-s", type=float, default=300.0, help="simulated warm-up seconds")
    a = p.parse_args(argv)
    simulate_i80_command(a.minutes, a.seed, a.out, a.lanes, a.warmup_s)
    return 0


if __name__ == "__main__":
    raise SystemExit(main_simulate())
