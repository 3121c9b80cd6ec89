"""The on-ramp merge as a 625-state lifted MDP: bins, simulator, scenarios.

**States.** Four variables of each A–B–C frame (:func:`~birl.domains.highway_extract.extract_abc`;
ft, ft/s): ``D_AC = Y_A − Y_C``, ``D_AB = Y_A − Y_B``, ``V_AC = V_A − V_C``, ``V_AB = V_A − V_B``,
each cut into 5 bins by the edges

=========  ========================  ===========================
variable   edges                     outer limits (uniform draws)
=========  ========================  ===========================
D_AC       −85, −65, −50, −35        −125, −15
D_AB       −45, −35, −25, −15        −65, 15
V_AC       −5, −2, 0, 3              −10, 8
V_AB       −5, −2, 0, 3              −10, 8
=========  ========================  ===========================

with ``np.digitize`` semantics: bin ``i`` holds ``edges[i−1] ≤ x < edges[i]`` (left-closed; a
value on an edge belongs to the bin above it), bin 0 is ``x < edges[0]`` and bin 4 is
``x ≥ edges[3]``. The state index is the thesis's, 0-based:
``s = 125·vab + 25·dab + 5·vac + dac`` (625 states; drawn as a 25×25 map with row
``s // 25 = 5·vab + dab`` and column ``s % 25 = 5·vac + dac``). The outer limits are this
package's choice and are used only to draw a continuous state in an outer bin that holds no
data (D_AC ≤ −15: C's length; D_AB up to +15: B beside A before it merges).

>>> s = HIGHWAY_BINNING.index({"V_AB": -6.0, "D_AB": -40.0, "V_AC": 1.0, "D_AC": -60.0})
>>> int(s), HIGHWAY_BINNING.decode(s).tolist()  # 125·0 + 25·1 + 5·3 + 2; (vab, dab, vac, dac)
(42, [0, 1, 3, 2])

**Action.** A's acceleration in ``[−11.2, 11.2]`` ft/s², ``K`` candidates ``N(μ_k, σ²)`` with
means on ``linspace(−11.2, 11.2, K)`` (default K = 15, spacing 1.6 ft/s², σ = 0.8 ft/s²).

**Transition** (thesis Alg. 8, made consistent), over one decision step ``Δt`` (default 1 s: the
candidates then move the relative speeds by −11.2…+11.2 ft/s, across the 2–3 ft/s wide speed
bins, where 0.1 s would leave nearly every candidate in its bin):
the continuous state of bin ``s`` is one of the data frames observed in it, drawn uniformly
(uniform within the bin's box where none is, A's speed then drawn from all frames); A moves
with the sampled acceleration ``a``, B and C keep their speed (``leader_accel="constant"``) or
keep the acceleration of the drawn frame (``"empirical"``):
``V'_AX = V_AX + (a − a_X)Δt``, ``D'_AX = D_AX + V_AX·Δt + ½(a − a_X)Δt²`` for X = B, C, speeds
floored at 0 (:func:`birl.domains.idm.kinematic_step`). It is a
:class:`~birl.models.MonteCarloTransitionModel` simulator (:class:`BinnedKinematicSimulator`).

**Demonstrations** of A per scenario: every ``Δt`` along the scenario's longest run of
consecutive frames, the state index and A's smoothed acceleration averaged over the step,
clipped to ±11.2 ft/s² (complete steps only).

The BIRL fits, the driving of A by the learned policies and the baselines are experiments
(:mod:`birl.experiments.highway`); this module imports :mod:`birl.models` and other domain
modules only.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from birl._validate import check_int, check_positive
from birl.domains.carfollowing import BinnedKinematicSimulator, check_step
from birl.domains.idm import (
    A_MAX_FT,
    Binning,
    FollowEpisode,
    IDMParams,
    idm_acceleration,
    kinematic_step,
)
from birl.models import ActionSpace, Demonstrations, MonteCarloTransitionModel, Problem

__all__ = [
    "HIGHWAY_BINNING",
    "BinnedKinematicSimulator",
    "HighwayConfig",
    "HighwayModel",
    "build_highway_model",
    "merge_episode",
    "shipped_simulation",
    "synthetic_merges",
    "scenario_arrays",
    "scenario_demonstrations",
]


HIGHWAY_BINNING = Binning(
    names=("V_AB", "D_AB", "V_AC", "D_AC"),
    edges=(
        (-5.0, -2.0, 0.0, 3.0),
        (-45.0, -35.0, -25.0, -15.0),
        (-5.0, -2.0, 0.0, 3.0),
        (-85.0, -65.0, -50.0, -35.0),
    ),
    limits=((-10.0, 8.0), (-65.0, 15.0), (-10.0, 8.0), (-125.0, -15.0)),
)
"""The thesis's 625 states: ``index = 125·vab + 25·dab + 5·vac + dac`` (ft, ft/s)."""


# ----------------------------------------------------------------------------- configs


@dataclass(frozen=True, kw_only=True)
class HighwayConfig:
    """The merge problem's modelling choices (module docstring)."""

    binning: Binning = HIGHWAY_BINNING
    """The state bins: any :class:`Binning` of the four variables (the thesis's by default)."""
    decision_s: float = 1.0
    """Decision step Δt (s): a multiple of the 0.1 s frame."""
    num_candidates: int = 15
    """K candidate means on ``linspace(−11.2, 11.2, K)``."""
    sigma: float = 0.8
    """Candidate standard deviation (ft/s²)."""
    samples_per_candidate: int = 200
    """Monte Carlo samples per (state, candidate)."""
    gamma: float = 0.9
    leader_accel: str = "constant"
    """``"constant"``: B and C keep their speed over a step; ``"empirical"``: their observed
    acceleration in the drawn frame."""
    frame_s: float = 0.1

    def __post_init__(self):
        check_step(self.decision_s, self.frame_s, self.leader_accel)
        if set(self.binning.names) != set(HIGHWAY_BINNING.names):
            raise ValueError(
                f"binning must bin the variables {HIGHWAY_BINNING.names}; got {self.binning.names}"
            )
        check_int("num_candidates", self.num_candidates, 2)
        check_positive("sigma", self.sigma)

    @property
    def hold(self) -> int:
        """Frames per decision step."""
        return int(round(self.decision_s / self.frame_s))


# ----------------------------------------------------------------------------- the model


@dataclass(frozen=True, eq=False)
class HighwayModel:
    """The lifted merge MDP and the pieces it was built from."""

    problem: Problem
    transition_model: MonteCarloTransitionModel
    simulator: BinnedKinematicSimulator
    binning: Binning
    config: HighwayConfig


def _columns(traj: pd.DataFrame) -> tuple[str, str]:
    speed = traj.attrs.get("speed") or ("v_vel_smooth" if "A_v_vel_smooth" in traj else "v_vel")
    accel = traj.attrs.get("accel") or ("v_acc_smooth" if "A_v_acc_smooth" in traj else "v_acc")
    return speed, accel


def build_highway_model(trajectories: pd.DataFrame, *, config: HighwayConfig | None = None,
                        rng: np.random.Generator) -> HighwayModel:  # fmt: skip
    """The 625-state problem whose bins are conditioned on every frame of ``trajectories``.

    Parameters
    ----------
    trajectories : DataFrame
        :attr:`ABCScenarios.trajectories` (all scenarios pooled: the frames populate bins).
    config : HighwayConfig, optional
        Default ``HighwayConfig()``.
    rng : numpy Generator
        Drives the Monte Carlo transition estimate.

    Returns
    -------
    HighwayModel
        ``problem``: S = 625, K = ``config.num_candidates``, features = normalised bin centres.
    """
    config = HighwayConfig() if config is None else config
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy Generator; got {type(rng).__name__}")
    if len(trajectories) == 0:
        raise ValueError("trajectories are empty: no A–B–C frame to condition the bins on")
    speed, accel = _columns(trajectories)
    b = config.binning
    points = trajectories[list(b.names)].to_numpy(float)
    acc = None
    if config.leader_accel == "empirical":
        acc = trajectories[[f"C_{accel}", f"B_{accel}"]].to_numpy(float)
    i = b.names.index  # pairs: (D_AC, V_AC) for C and (D_AB, V_AB) for B, D = +(Y_A − Y_X)
    pairs = ((i("D_AC"), i("V_AC"), 1.0), (i("D_AB"), i("V_AB"), 1.0))
    sim = BinnedKinematicSimulator(b, points, trajectories[f"A_{speed}"].to_numpy(float),
                                   pairs=pairs, dt=config.decision_s, other_accel=acc)  # fmt: skip
    space = ActionSpace(low=-A_MAX_FT, high=A_MAX_FT)
    tm = MonteCarloTransitionModel(sim, b.num_states, space, config.sigma,
                                   samples_per_candidate=config.samples_per_candidate,
                                   rng=rng)  # fmt: skip
    tm.add(space.grid(config.num_candidates))
    info = dict(domain="highway", decision_s=config.decision_s, units="ft, ft/s, ft/s^2",
                state_variables=b.names, points=len(points))  # fmt: skip
    problem = tm.problem(config.gamma, features=b.features(), info=info)
    return HighwayModel(problem, tm, sim, b, config)


# ----------------------------------------------------------------------------- scenarios


def scenario_arrays(traj: pd.DataFrame, scenario_id=None, *,
                    window_s: tuple[float, float] | None = None) -> dict:  # fmt: skip
    """One scenario's longest run of consecutive frames as arrays (n,), ft / ft/s / ft/s².

    ``scenario_id`` selects it from all the trajectories (else ``traj`` must hold one);
    ``window_s = (lo, hi)`` keeps the frames with ``lo ≤ t ≤ hi`` (s from B's merge).
    Keys: ``frame_id``, ``t``, ``y_A``, ``v_A``, ``a_A``, ``y_B``, ``v_B``, ``len_B``,
    ``lane_B``, ``y_C``, ``v_C``, ``len_C``, ``lane_C``, ``lane_A`` and the four state variables.
    """
    if scenario_id is not None:
        traj = traj.loc[traj["scenario_id"] == scenario_id]
    if window_s is not None:
        traj = traj.loc[traj["t"].between(*window_s)]
    if traj["scenario_id"].nunique() != 1:
        raise ValueError(
            f"expected the frames of one scenario; got scenarios "
            f"{sorted(traj['scenario_id'].unique().tolist())[:5]}"
        )
    traj = traj.sort_values("frame_id")
    f = traj["frame_id"].to_numpy()
    run = np.cumsum(np.r_[True, np.diff(f) != 1])
    longest = np.bincount(run).argmax()
    traj = traj.loc[run == longest]
    speed, accel = _columns(traj)
    col = lambda c: traj[c].to_numpy(float)  # noqa: E731
    out = dict(frame_id=traj["frame_id"].to_numpy(), t=col("t"), y_A=col("A_local_y"),
               v_A=col(f"A_{speed}"), a_A=col(f"A_{accel}"), y_B=col("B_local_y"),
               v_B=col(f"B_{speed}"), len_B=col("B_v_length"), lane_B=col("B_lane_id"),
               y_C=col("C_local_y"), v_C=col(f"C_{speed}"), len_C=col("C_v_length"),
               lane_C=col("C_lane_id"), lane_A=col("A_lane_id"))  # fmt: skip
    out |= {v: col(v) for v in HIGHWAY_BINNING.names}
    return out


def scenario_demonstrations(
    arr: Mapping[str, np.ndarray], *, hold: int, binning: Binning = HIGHWAY_BINNING
) -> Demonstrations:
    """A's demonstrations (1, L): the state at frames ``0, hold, …`` and the mean of A's
    acceleration over the step's ``hold`` frames, clipped to ±11.2 ft/s² (complete steps)."""
    n = len(arr["t"])
    steps = (n - 1) // hold
    if steps < 1:
        raise ValueError(f"a scenario of {n} frames has no complete decision step of {hold}")
    k = np.arange(steps) * hold
    states = binning.index({v: arr[v][k] for v in binning.names})
    acc = arr["a_A"][: steps * hold].reshape(steps, hold).mean(1)
    return Demonstrations(states=states[None], actions=np.clip(acc, -A_MAX_FT, A_MAX_FT)[None])


def merge_episode(arr: Mapping[str, np.ndarray], *, merge_lane: int = 6, id="") -> FollowEpisode:
    """A as a follower: its leader is B once B is in ``merge_lane`` ahead of A, else C."""
    b_leads = (arr["lane_B"] == merge_lane) & (arr["y_B"] > arr["y_A"])
    pick = lambda b, c: np.where(b_leads, arr[b], arr[c])  # noqa: E731
    return FollowEpisode(str(id), arr["t"], arr["y_A"], arr["v_A"], pick("y_B", "y_C"),
                         pick("v_B", "v_C"), pick("len_B", "len_C"))  # fmt: skip


# ----------------------------------------------------------------------------- synthetic data


def synthetic_merges(num_merges: int, rng: np.random.Generator, *, duration_s: float = 16.0,
                     risk_prone_fraction: float = 0.6) -> pd.DataFrame:  # fmt: skip
    """NGSIM-format frames of ``num_merges`` isolated, kinematically generated merges.

    Each merge lives in its own block of frames (no two interact): C drives in lane 6 at a
    slowly varying speed; B runs on the ramp (lane 7) 35–50 ft behind C, 2–5 ft/s faster, and
    moves to lane 6 at ``t = duration_s / 2``; A follows in lane 6, 45–60 ft behind B, by the
    IDM (v0 = 65 ft/s, T = 1.2 s, s0 = 6.6 ft, a = 4, b = 5 ft/s²) behind C, then behind B once
    it has merged. Over the 3 s before the merge and 1 s after it a risk-prone A (probability
    ``risk_prone_fraction``) accelerates at ``max(a_IDM, 0) + 3`` ft/s², any other A brakes at
    ``min(a_IDM, 0) − 1``. Positions carry 0.1 ft of noise. A generator for tests,
    benchmarks and demonstrations without a recording.
    """
    n = int(round(duration_s * 10)) + 1
    p = IDMParams(v0=65.0, T=1.2, s0=6.6, a=4.0, b=5.0)
    rows = []
    for m in range(int(num_merges)):
        f0, t = 1 + m * (n + 50), np.arange(n) * 0.1
        k_ref = n // 2
        v_c = rng.uniform(20, 40) + 1.5 * np.sin(t / rng.uniform(2, 4))
        y_c = 300.0 + np.r_[0, np.cumsum(v_c[:-1] * 0.1)]
        v_b = np.full(n, v_c[0] + rng.uniform(2, 5))
        y_b = y_c[0] - rng.uniform(35, 50) + np.r_[0, np.cumsum(v_b[:-1] * 0.1)]
        risky = rng.random() < risk_prone_fraction
        y_a, v_a = np.empty(n), np.empty(n)
        y_a[0], v_a[0] = y_b[0] - rng.uniform(45, 60), v_c[0] - rng.uniform(2, 5)
        for k in range(n - 1):
            y_l, v_l = (y_b[k], v_b[k]) if k >= k_ref else (y_c[k], v_c[k])
            a = float(idm_acceleration(p, v_a[k], v_a[k] - v_l, y_l - 15.0 - y_a[k]))
            if k_ref - 30 <= k < k_ref + 10:
                a = max(a, 0.0) + 3.0 if risky else min(a, 0.0) - 1.0
            y_a[k + 1], v_a[k + 1] = kinematic_step(y_a[k], v_a[k], np.clip(a, -11.2, 11.2), 0.1)
        lanes = dict(A=np.full(n, 6), B=np.where(np.arange(n) < k_ref, 7, 6), C=np.full(n, 6))
        for j, (r, y, v) in enumerate((("A", y_a, v_a), ("B", y_b, v_b), ("C", y_c, v_c))):
            frames = f0 + np.arange(n)
            rows.append(pd.DataFrame(dict(
                vehicle_id=3 * m + j + 1, frame_id=frames, total_frames=n,
                global_time=1113433136100 + 100 * frames,
                local_x=np.where(lanes[r] == 7, 78.0, 66.0), local_y=y + rng.normal(0, 0.1, n),
                global_x=0.0, global_y=0.0, v_length=15.0,
                v_width=6.0, v_class=2, v_vel=v, v_acc=np.r_[np.diff(v) / 0.1, 0.0],
                lane_id=lanes[r], preceding=0, following=0, space_headway=0.0,
                time_headway=0.0)))  # fmt: skip
    return pd.concat(rows, ignore_index=True)


# ----------------------------------------------------------------------------- data


def shipped_simulation() -> Path | None:
    """The simulated I-80 file shipped under ``birl/data/i80_sim/`` (NGSIM format), if any."""
    from importlib import resources

    d = resources.files("birl") / "data" / "i80_sim"
    if not d.is_dir():
        return None
    found = sorted(
        str(p) for p in d.iterdir() if p.name.endswith((".txt", ".txt.gz", ".csv", ".csv.gz"))
    )
    return Path(found[0]) if found else None
