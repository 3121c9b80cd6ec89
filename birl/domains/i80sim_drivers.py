"""The simulated I-80 section's geometry and its driver populations.

Used by :mod:`birl.domains.i80sim` (network, demand, the command) and
:mod:`birl.domains.i80sim_sumo` (the TraCI controller and the FCD conversion).
"""

from __future__ import annotations

from dataclasses import dataclass

from birl._validate import check_positive

M_TO_FT = 1.0 / 0.3048
SECTION_FT = 1650.0
AUX_LANE_FT = 700.0
LANE_FT = 12.0
_SECTION_M = SECTION_FT / M_TO_FT
_AUX_M = AUX_LANE_FT / M_TO_FT
_FRAME_S = 0.1
_EPOCH_MS = 1_113_436_800_000  # 13 April 2005, 17:00 PDT: the nominal start of a recording
_GLOBAL_X0, _GLOBAL_Y0 = 6_042_000.0, 2_133_000.0  # ft, a fixed offset (no real alignment)
_COMFORT_DECEL = 4.0  # m/s², the follower's braking a forced merger allows for
_NO_HEADWAY_S = 9999.99  # NGSIM's time headway when the follower stands still


@dataclass(frozen=True, kw_only=True)
class DriverType:
    """One SUMO vType of a driver/vehicle population (SI units, as SUMO takes them)."""

    name: str
    """vType id (not in the NGSIM file; ``v_Class`` comes from ``vclass``)."""
    probability: float
    """Share within its distribution (mainline or ramp)."""
    vclass: str = "passenger"
    """SUMO vClass: ``passenger``, ``truck`` or ``motorcycle`` (NGSIM class 2, 3, 1)."""
    length: float = 4.6
    """Vehicle length (m)."""
    width: float = 1.8
    """Vehicle width (m)."""
    min_gap: float = 2.0
    """Standstill gap to the leader (m)."""
    tau: float = 2.1
    """Krauss desired time headway (s)."""
    accel: float = 2.2
    """Maximum acceleration (m/s²)."""
    decel: float = 3.4
    """Comfortable deceleration (m/s²)."""
    sigma: float = 0.5
    """Krauss driver imperfection in [0, 1]."""
    speed_factor: tuple[float, float] = (1.0, 0.1)
    """Mean and sd of the individual speed-limit factor (normal, cut at mean ± 0.3)."""
    lc_cooperative: float = 0.8
    """LC2013 willingness to slow down for a merging vehicle (0 = never)."""
    lc_speed_gain: float = 1.0
    """LC2013 eagerness to change lane for speed."""
    lc_assertive: float = 1.0
    """LC2013 gap acceptance divisor (> 1 accepts smaller gaps)."""
    action_step: float = 1.0
    """Interval between decisions (s; ``actionStepLength``), a reaction time (stop-and-go)."""
    gap_closing_accel: float = 0.0
    """> 0: a non-cooperative gap closer's acceleration (m/s²) in lane 6 (module docstring)."""
    forced_merge_headway_s: float = 0.0
    """> 0: a forced merger's headway ``h`` (s, module docstring); 0 = SUMO's safe gaps only."""

    def __post_init__(self):
        if self.vclass not in _NGSIM_CLASS:
            raise ValueError(f"vclass must be one of {sorted(_NGSIM_CLASS)}; got {self.vclass!r}")
        if not 0 < self.probability <= 1:
            raise ValueError(f"probability must be in (0, 1]; got {self.probability}")
        for name in ("length", "width", "tau", "accel", "decel"):
            check_positive(f"{self.name}: {name}", getattr(self, name), allow_inf=True)
        if not 0 <= self.sigma <= 1 or min(self.gap_closing_accel, self.forced_merge_headway_s) < 0:
            raise ValueError(f"{self.name}: need sigma in [0, 1], gap_closing_accel >= 0 and "
                             "forced_merge_headway_s >= 0")  # fmt: skip

    def to_xml(self) -> str:
        """The ``<vType>`` element."""
        m, s = self.speed_factor
        attrs = dict(
            id=self.name, probability=self.probability, vClass=self.vclass,
            carFollowModel="Krauss", actionStepLength=self.action_step,
            length=self.length, width=self.width, minGap=self.min_gap, tau=self.tau,
            accel=self.accel, decel=self.decel, emergencyDecel=7.0, sigma=self.sigma,
            speedFactor=f"normc({m},{s},{max(m - 0.3, 0.5)},{m + 0.3})",
            lcCooperative=self.lc_cooperative, lcSpeedGain=self.lc_speed_gain,
            lcAssertive=self.lc_assertive,
        )  # fmt: skip
        if self.vclass == "truck":
            attrs["maxSpeed"] = 25.0
        return "<vType " + " ".join(f'{k}="{v}"' for k, v in attrs.items()) + "/>"


_NGSIM_CLASS = {"motorcycle": 1, "passenger": 2, "truck": 3}

MAINLINE_DRIVERS = (
    DriverType(name="car", probability=0.37, tau=1.8, lc_cooperative=0.3),
    DriverType(name="car_timid", probability=0.15, length=4.8, min_gap=2.5, tau=2.2,
               accel=1.6, decel=3.0, sigma=0.6, speed_factor=(0.9, 0.1), lc_cooperative=0.8),
    DriverType(name="car_brisk", probability=0.08, length=4.4, tau=1.4, accel=2.8,
               sigma=0.3, speed_factor=(1.05, 0.1), lc_cooperative=0.2, lc_speed_gain=3.0),
    DriverType(name="noncoop_mild", probability=0.16, tau=1.6, accel=3.0, sigma=0.3,
               speed_factor=(1.1, 0.1), lc_cooperative=0.0, lc_speed_gain=0.1,
               gap_closing_accel=1.2),
    DriverType(name="noncoop_strong", probability=0.16, length=4.8, tau=1.4, accel=3.2,
               sigma=0.2, speed_factor=(1.15, 0.1), lc_cooperative=0.0, lc_speed_gain=0.1,
               gap_closing_accel=2.0),
    DriverType(name="truck", probability=0.04, vclass="truck", length=9.0, width=2.5,
               min_gap=3.0, tau=2.1, accel=1.0, decel=3.0, sigma=0.4, speed_factor=(0.9, 0.05)),
    DriverType(name="semi", probability=0.03, vclass="truck", length=16.0, width=2.6,
               min_gap=3.0, tau=2.2, accel=0.8, decel=2.8, sigma=0.4, speed_factor=(0.9, 0.05)),
    DriverType(name="moto", probability=0.01, vclass="motorcycle", length=2.2, width=0.8,
               min_gap=1.5, tau=1.2, accel=3.0, sigma=0.3),
)  # fmt: skip
"""Mainline population: 32 % non-cooperative gap closers (two strengths), 7 % trucks."""

RAMP_DRIVERS = (
    DriverType(name="ramp_car", probability=0.45, tau=1.6, accel=2.4,
               forced_merge_headway_s=0.5),
    DriverType(name="ramp_rival", probability=0.25, tau=1.6, accel=2.6, lc_cooperative=0.0,
               forced_merge_headway_s=0.5, gap_closing_accel=1.2),
    DriverType(name="ramp_pushy", probability=0.25, tau=1.3, accel=2.8, sigma=0.3,
               lc_cooperative=0.0, forced_merge_headway_s=0.5, gap_closing_accel=1.5),
    DriverType(name="ramp_truck", probability=0.05, vclass="truck", length=12.0, width=2.5,
               min_gap=3.0, tau=2.1, accel=1.0, decel=3.0, sigma=0.4,
               forced_merge_headway_s=0.5),
)  # fmt: skip
"""On-ramp population: all forced mergers (h = 0.5 s), half of them non-cooperative once
they are in lane 6 (``ramp_rival``, ``ramp_pushy``)."""
