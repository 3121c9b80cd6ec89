"""Car following on real NGSIM I-80 pairs: the data, its checks and the lifted MDP.

The follower of each leader–follower pair (the shipped file,
:func:`birl.domains.ngsim.read_pairs`, or any file in its schema, :func:`read_pairs_file`;
metric units: m, m/s, m/s²) is the expert. This module also holds the data-conditioned
kinematic simulator (:class:`BinnedKinematicSimulator`) that the merge domain
(:mod:`birl.domains.highway`) reuses, car following being the A–C half of the merge model.
The BIRL fit, the evaluation and the reports are experiments:
:mod:`birl.experiments.carfollowing`. This module imports :mod:`birl.models` and other
domain modules only.

**Schema** (:data:`PAIRS_COLUMNS`, :func:`check_pairs`): ``pair_id``, ``frame_id``, ``time``
(s), ``local_y``, ``preceding_local_y``, ``preceding_length`` (m), ``v_vel``,
``preceding_vel`` (m/s), ``v_acc``, ``preceding_acc`` (m/s²); a file whose speeds, lengths or
accelerations look like ft or km/h is refused with the column, what was received and what
was expected.

**Segments.** A pair whose frames have a hole (in the shipped file 398-390 misses 86 frames,
1175-1167 misses 60) is **split** at the hole into segments ``"<pair>#0"``, ``"<pair>#1"``;
segments shorter than ``min_segment_s`` (10 s) are dropped. Pairs (not segments) are split
into train and test sets by a seeded permutation (:func:`split_pairs`).

**States**: net gap ``s = y_lead − len_lead − y`` (6 bins), relative speed
``Δv = v − v_lead`` (5 bins), own speed ``v`` (4 bins): ``s = 20·gap + 4·Δv + v``, 120 states
(``np.digitize`` semantics, left-closed bins). The edges are fitted on the training frames
(:func:`fit_binning`: equal-count bins of each variable); :data:`CF_BINNING` is a fixed
alternative (gap 7, 10, 13, 17, 22 m; Δv ±0.5, ±1.5 m/s; v 6, 9, 12 m/s).

**Action**: the follower's acceleration in ±3.414 m/s² (NGSIM's ±11.2 ft/s²), K = 15 candidate
means on the grid, σ = 0.25 m/s². **Transition**: over Δt = 1 s the follower moves with the
sampled acceleration and the leader keeps its speed (or its observed acceleration), from a
data frame of the bin (:class:`BinnedKinematicSimulator`). **Demonstrations**: every Δt along
each training segment, the state and the follower's acceleration (``v_acc``) averaged over the
step, clipped.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from birl._validate import check_positive
from birl.domains.idm import A_MAX_M, Binning, FollowEpisode, kinematic_step
from birl.models import ActionSpace, Demonstrations, MonteCarloTransitionModel
from birl.models.host_mdp import host_policy_iteration

__all__ = [
    "CF_BINNING",
    "PAIRS_COLUMNS",
    "BinnedKinematicSimulator",
    "CarFollowingConfig",
    "build_carfollowing_model",
    "check_pairs",
    "check_step",
    "fit_binning",
    "load_segments",
    "optimal_q_numpy",
    "read_pairs_file",
    "segment_demonstrations",
    "segment_episodes",
    "split_pairs",
]

# ----------------------------------------------------------------------------- simulator


class BinnedKinematicSimulator:
    """Kinematic next-bin simulator over data-conditioned bins (thesis Alg. 8).

    Parameters
    ----------
    binning : Binning
    points : array (P, V)
        Observed continuous states (the binning's variables, in its order).
    speed : array (P,)
        The follower's own speed at each point (needed for the speed floor).
    pairs : sequence of (d_var, w_var, sign)
        Per other vehicle X: the index of its distance and relative-speed variables and the
        sign of the distance: ``d = sign·(Y_A − Y_X) + const``, ``w = V_A − V_X``.
    dt : float
        Decision step (s).
    other_accel : array (P, len(pairs)), optional
        Accelerations of the other vehicles at each point (``"empirical"``); default 0
        (they keep their speed).
    speed_var : int, optional
        Index of the follower's own speed among the variables, if it is one (then it is
        updated and ``speed`` is ignored for drawn points).

    Calling it, ``sim(states (M,), actions (M,), rng) -> next states (M,)``: each state's
    continuous point is drawn uniformly among the points in its bin (uniformly in the bin's
    box if it holds none, with a speed drawn from all points), then

        v' = max(0, v + aΔt),  Δy_A from :func:`kinematic_step`, likewise for X
        d'  = d + sign·(Δy_A − Δy_X),  w' = v' − v_X'.
    """

    def __init__(self, binning: Binning, points, speed, *, pairs, dt: float, other_accel=None,
                 speed_var: int | None = None):  # fmt: skip
        self.binning = binning
        self.points = binning._values(points).reshape(-1, len(binning.names))
        self.speed = np.asarray(speed, dtype=float).reshape(-1)
        if len(self.points) < 1 or self.speed.shape != (len(self.points),):
            raise ValueError(
                f"need P >= 1 points (P, V) and speeds (P,); got {self.points.shape}, "
                f"{self.speed.shape}"
            )
        self.pairs = tuple((int(d), int(w), float(s)) for d, w, s in pairs)
        self.dt = check_positive("dt", dt)
        acc = np.zeros((len(self.points), len(self.pairs))) if other_accel is None else other_accel
        self.other_accel = np.asarray(acc, dtype=float).reshape(len(self.points), len(self.pairs))
        self.speed_var = speed_var
        state = binning.index(self.points)
        self._order = np.argsort(state, kind="stable")
        self.counts = np.bincount(state, minlength=binning.num_states)
        self._start = np.r_[0, np.cumsum(self.counts)[:-1]]

    def draw(self, states, rng: np.random.Generator):
        """Continuous points (M, V), own speeds (M,) and other accelerations for ``states``."""
        s = np.asarray(states, dtype=np.int64)
        n = self.counts[s]
        pick = self._start[s] + (rng.random(len(s)) * n).astype(np.int64)
        j = self._order[np.minimum(pick, len(self.points) - 1)]
        has = n > 0
        x = np.where(has[:, None], self.points[j], self.binning.sample_uniform(s, rng))
        spd = np.where(has, self.speed[j], self.speed[rng.integers(len(self.speed), size=len(s))])
        if self.speed_var is not None:
            spd = x[:, self.speed_var]
        acc = np.where(has[:, None], self.other_accel[j], 0.0)
        return x, spd, acc

    def step(self, x, speed, acc_other, a):
        """Advance continuous points (M, V) by one decision step under accelerations ``a``."""
        x = np.array(x, dtype=float)
        dy_a, v_new = kinematic_step(0.0, speed, a, self.dt)
        for i, (d, w, sign) in enumerate(self.pairs):
            v_x = np.maximum(speed - x[:, w], 0.0)
            dy_x, v_x_new = kinematic_step(0.0, v_x, acc_other[:, i], self.dt)
            x[:, d] += sign * (dy_a - dy_x)
            x[:, w] = v_new - v_x_new
        if self.speed_var is not None:
            x[:, self.speed_var] = v_new
        return x

    def __call__(self, states, actions, rng: np.random.Generator) -> np.ndarray:
        x, spd, acc = self.draw(states, rng)
        return self.binning.index(self.step(x, spd, acc, np.asarray(actions, dtype=float)))


def optimal_q_numpy(transition, gamma: float, reward, *, tol: float = 1e-10, max_iter=1000,
                    policy=None):  # fmt: skip
    """``Q*(s, k) = R(s) + γ Σ_s' T[s, k, s'] V*(s')`` by policy iteration in float64 numpy.

    ``transition`` (S, K, S), ``reward`` (S,) → Q* (S, K). A state switches only when its
    advantage exceeds ``tol`` (ties keep the current candidate; the start is ``policy`` (S,),
    default candidate 0 everywhere: a nearby reward's policy saves iterations):
    :func:`birl.models.host_mdp.host_policy_iteration`.
    """
    return host_policy_iteration(
        transition, gamma, reward, tol=tol, max_iter=max_iter, policy=policy
    ).q


# ----------------------------------------------------------------------------- the problem

CF_BINNING = Binning(
    names=("gap", "dv", "v"),
    edges=((7.0, 10.0, 13.0, 17.0, 22.0), (-1.5, -0.5, 0.5, 1.5), (6.0, 9.0, 12.0)),
    limits=((0.5, 40.0), (-5.0, 5.0), (0.0, 20.0)),
)
"""Car-following states (m, m/s): ``index = 20·bin(gap) + 4·bin(Δv) + bin(v)``, 120 states."""


def check_step(decision_s: float, frame_s: float, leader_accel: str) -> None:
    """Validate a decision step (a positive multiple of the frame) and the leaders' model."""
    hold = decision_s / frame_s
    if not decision_s > 0 or abs(hold - round(hold)) > 1e-9:
        raise ValueError(
            f"decision_s must be a positive multiple of frame_s = {frame_s} s; got {decision_s}"
        )
    if leader_accel not in ("constant", "empirical"):
        raise ValueError(f"leader_accel must be 'constant' or 'empirical'; got {leader_accel!r}")


@dataclass(frozen=True, kw_only=True)
class CarFollowingConfig:
    """The car-following problem's modelling choices (module docstring)."""

    binning: Binning = CF_BINNING
    """The state bins (used as they are when ``fit_bins`` is false)."""
    fit_bins: bool = True
    """The experiment driver replaces ``binning`` by :func:`fit_binning` of the training
    frames (equal-count bins); false: ``binning`` as given."""
    decision_s: float = 1.0
    """Decision step Δt (s), a multiple of the 0.1 s frame."""
    num_candidates: int = 15
    sigma: float = 0.25
    """Candidate standard deviation (m/s²)."""
    samples_per_candidate: int = 200
    gamma: float = 0.9
    leader_accel: str = "constant"
    """``"constant"``: the leader keeps its speed over a step; ``"empirical"``: its observed
    acceleration in the drawn frame."""
    min_segment_s: float = 10.0
    """Segments (pairs split at frame holes) shorter than this are dropped (s)."""
    frame_s: float = 0.1

    def __post_init__(self):
        check_step(self.decision_s, self.frame_s, self.leader_accel)
        if tuple(self.binning.names) != ("gap", "dv", "v"):
            raise ValueError(f"binning must bin ('gap', 'dv', 'v'); got {self.binning.names}")

    @property
    def hold(self) -> int:
        return int(round(self.decision_s / self.frame_s))


def load_segments(pairs: pd.DataFrame | None = None, *, min_segment_s: float = 10.0):
    """The pairs cut into segments of consecutive frames, with the gap and Δv columns.

    Parameters
    ----------
    pairs : DataFrame, optional
        :func:`~birl.domains.ngsim.read_pairs` output in metres (default: the shipped file).
    min_segment_s : float
        Shorter segments are dropped.

    Returns
    -------
    DataFrame
        ``pairs`` plus ``segment_id`` (the pair id, ``"#k"`` appended when a pair was split),
        ``gap`` (m) and ``dv`` (m/s); ``attrs["split_pairs"]`` and ``attrs["dropped"]`` list
        what was split and dropped.
    """
    from birl.domains.ngsim import read_pairs

    df = read_pairs(units="m") if pairs is None else pairs.copy()
    df = df.sort_values(["pair_id", "frame_id"], kind="stable").reset_index(drop=True)
    step = df.groupby("pair_id", sort=False)["frame_id"].diff()
    part = (step.ne(1) & step.notna()).groupby(df["pair_id"]).cumsum().astype(int)
    parts = part.groupby(df["pair_id"]).transform("max")
    df["segment_id"] = np.where(parts > 0, df["pair_id"] + "#" + part.astype(str), df["pair_id"])
    df["gap"] = df["preceding_local_y"] - df["preceding_length"] - df["local_y"]
    df["dv"] = df["v_vel"] - df["preceding_vel"]
    split = sorted(df.loc[parts > 0, "pair_id"].unique().tolist())
    length = df.groupby("segment_id")["frame_id"].transform("size") * 0.1
    dropped = sorted(df.loc[length < min_segment_s, "segment_id"].unique().tolist())
    df = df.loc[length >= min_segment_s].reset_index(drop=True)
    df.attrs["split_pairs"], df.attrs["dropped"] = split, dropped
    return df


PAIRS_COLUMNS = {
    "pair_id": "-", "frame_id": "frame (0.1 s)", "time": "s", "local_y": "m",
    "preceding_local_y": "m", "preceding_length": "m", "v_vel": "m/s", "preceding_vel": "m/s",
    "v_acc": "m/s^2", "preceding_acc": "m/s^2",
}  # fmt: skip
"""The columns a car-following pairs file needs, with their units (the shipped file's)."""

# (column, statistic, upper bound in the expected unit, what a larger value suggests)
_UNIT_CHECKS = (
    ("v_vel", 0.99, 45.0, "ft/s (× 3.28) or km/h (× 3.6)"),
    ("preceding_vel", 0.99, 45.0, "ft/s (× 3.28) or km/h (× 3.6)"),
    ("v_acc", 0.99, 6.0, "ft/s^2 (× 3.28)"),
    ("preceding_acc", 0.99, 6.0, "ft/s^2 (× 3.28)"),
    ("preceding_length", 0.5, 9.0, "ft (× 3.28)"),
)


def check_pairs(df: pd.DataFrame, source: str = "pairs") -> pd.DataFrame:
    """Check a pairs table against :data:`PAIRS_COLUMNS`; return it typed (a copy).

    Refused, with ``source``, the column, what was received and what was expected: a missing
    column; a non-numeric or non-finite value; speeds whose 99th percentile of ``|v|`` exceeds
    45 m/s, accelerations whose 99th percentile of ``|a|`` exceeds 6 m/s², leader lengths
    whose median exceeds 9 m (ft or km/h where m is expected); speeds that disagree with the
    positions (the median of ``Δlocal_y / (0.1 s · v_vel)``, or of the leader's
    ``Δpreceding_local_y / (0.1 s · preceding_vel)``, over consecutive frames outside
    0.8–1.25: positions and speeds in different units).

    Examples
    --------
    >>> from birl.domains.ngsim import read_pairs
    >>> bad = read_pairs().assign(v_vel=lambda d: d["v_vel"] * 3.6)
    >>> check_pairs(bad, "kmh.parquet")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ValueError: kmh.parquet: column v_vel looks like ft/s (× 3.28) or km/h (× 3.6): ...
    """
    missing = [c for c in PAIRS_COLUMNS if c not in df.columns]
    if missing:
        raise ValueError(
            f"{source}: missing columns {missing}; a car-following pairs file needs "
            f"{list(PAIRS_COLUMNS)} (units {PAIRS_COLUMNS})"
        )
    if len(df) == 0:
        raise ValueError(f"{source}: no rows; expected the frames of at least one pair")
    out = df.copy()
    out["pair_id"] = out["pair_id"].astype(str)
    for c in PAIRS_COLUMNS:
        if c == "pair_id":
            continue
        col = out[c].astype(str) if out[c].dtype == "category" else out[c]
        v = pd.to_numeric(col, errors="coerce").to_numpy(dtype=float)
        bad = ~np.isfinite(v)
        if bad.any():
            r = int(np.argmax(bad))
            val = df[c].iloc[r]
            val = val.item() if isinstance(val, np.generic) else val
            raise ValueError(
                f"{source}: column {c} row {r} is {val!r}; expected a finite number "
                f"({PAIRS_COLUMNS[c]})"
            )
        out[c] = v
    if np.any(out["frame_id"] != np.round(out["frame_id"])):
        raise ValueError(f"{source}: column frame_id holds non-integers; expected frame numbers")
    out["frame_id"] = out["frame_id"].astype(np.int64)
    for c, q, limit, unit in _UNIT_CHECKS:
        got = float(np.quantile(np.abs(out[c]), q))
        if got > limit:
            what = f"the {q * 100:.0f}th percentile of |{c}|" if q != 0.5 else f"the median {c}"
            raise ValueError(
                f"{source}: column {c} looks like {unit}: {what} is {got:.1f}; expected "
                f"{PAIRS_COLUMNS[c]}, at most {limit:g}"
            )
    o = out.sort_values(["pair_id", "frame_id"], kind="stable")
    same = (o["pair_id"].to_numpy()[1:] == o["pair_id"].to_numpy()[:-1]) & (
        np.diff(o["frame_id"].to_numpy()) == 1
    )
    for y, v in (("local_y", "v_vel"), ("preceding_local_y", "preceding_vel")):
        speed = o[v].to_numpy()[:-1]
        keep = same & (speed > 1.0)
        if keep.sum() < 10:
            continue
        ratio = float(np.median(np.diff(o[y].to_numpy())[keep] / (0.1 * speed[keep])))
        if not 0.8 <= ratio <= 1.25:
            hints = {1 / 3.6: f"{v} looks like km/h (× 3.6)", 0.3048: f"{v} looks like ft/s",
                     1 / 0.3048: f"{y} looks like ft"}  # fmt: skip
            near = min(hints, key=lambda r: abs(np.log(ratio / r)))
            hint = f": {hints[near]}" if abs(np.log(ratio / near)) < 0.1 else ""
            raise ValueError(
                f"{source}: columns {v} and {y} disagree: the median of Δ{y} / (0.1 s · {v}) "
                f"is {ratio:.3f}; expected 1 (positions in m, speeds in m/s, frames of 0.1 s)"
                f"{hint}"
            )
    return out


def read_pairs_file(path=None) -> pd.DataFrame:
    """A pairs file (``.parquet`` or ``.csv``) checked by :func:`check_pairs`; ``None`` or
    ``"shipped"``: the shipped real I-80 pairs (:func:`birl.domains.ngsim.read_pairs`)."""
    if path is None or str(path) == "shipped":
        from birl.domains.ngsim import read_pairs

        return check_pairs(read_pairs(units="m"), "the shipped pairs")
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"no such pairs file: {p}")
    if p.suffix.lower() == ".csv" or p.name.lower().endswith(".csv.gz"):
        df = pd.read_csv(p)
    elif p.suffix.lower() in (".parquet", ".pq"):
        df = pd.read_parquet(p)
    else:
        raise ValueError(f"{p}: unknown format {p.suffix!r}; expected .parquet or .csv")
    return check_pairs(df, str(p))


def _equal_count_edges(x, bins: int) -> tuple[float, ...]:
    e = np.unique(np.round(np.quantile(np.asarray(x, float), np.arange(1, bins) / bins), 3))
    return tuple(float(v) for v in e)


def fit_binning(segments: pd.DataFrame, *, sizes=(6, 5, 4)) -> Binning:
    """Equal-count bins of (gap, Δv, v) over the frames of ``segments`` (training only).

    The edges of a variable cut into ``n`` bins are its ``1/n, …, (n−1)/n`` quantiles (rounded
    to 1 mm or 1 mm/s; repeated edges merged); the outer limits extend the observed range by
    half a unit. ``sizes`` default (6, 5, 4): as many states as :data:`CF_BINNING` (120).
    """
    cols = ("gap", "dv", "v_vel")
    if len(segments) < max(sizes):
        raise ValueError(f"fit_binning needs at least {max(sizes)} frames; got {len(segments)}")
    edges, limits = [], []
    for c, n in zip(cols, sizes):
        x = segments[c].to_numpy(float)
        e = _equal_count_edges(x, int(n))
        edges.append(e)
        limits.append((float(min(x.min(), e[0]) - 0.5), float(max(x.max(), e[-1]) + 0.5)))
    return Binning(names=("gap", "dv", "v"), edges=tuple(edges), limits=tuple(limits))


def split_pairs(pair_ids, *, train_fraction: float, seed: int) -> tuple[list, list]:
    """Seeded split of distinct pair ids into (train, test) lists, both non-empty."""
    ids = sorted(pd.unique(np.asarray(pair_ids, dtype=object)).tolist())
    if not 0 < train_fraction < 1 or len(ids) < 2:
        raise ValueError(
            f"need train_fraction in (0, 1) and >= 2 pairs; got {train_fraction}, {len(ids)} pairs"
        )
    perm = np.random.default_rng(seed).permutation(len(ids))
    n = min(max(1, int(round(train_fraction * len(ids)))), len(ids) - 1)
    return sorted(ids[i] for i in perm[:n]), sorted(ids[i] for i in perm[n:])


def segment_episodes(segments: pd.DataFrame) -> list[FollowEpisode]:
    """One :class:`FollowEpisode` per segment (the follower behind its real leader)."""
    return [
        FollowEpisode(
            str(sid),
            g["time"].to_numpy(),
            g["local_y"].to_numpy(),
            g["v_vel"].to_numpy(),
            g["preceding_local_y"].to_numpy(),
            g["preceding_vel"].to_numpy(),
            g["preceding_length"].to_numpy(),
        )
        for sid, g in segments.groupby("segment_id", sort=True)
    ]


def segment_demonstrations(segments: pd.DataFrame, config: CarFollowingConfig) -> Demonstrations:
    """Loose demonstrations (M,): every ``hold`` frames of each segment, the state and the
    follower's acceleration averaged over the step (complete steps), clipped to ±3.414 m/s²."""
    states, actions = [], []
    h = config.hold
    for _, g in segments.groupby("segment_id", sort=True):
        steps = (len(g) - 1) // h
        if steps < 1:
            continue
        k = np.arange(steps) * h
        states.append(config.binning.index(g[["gap", "dv", "v_vel"]].to_numpy()[k]))
        actions.append(g["v_acc"].to_numpy()[: steps * h].reshape(steps, h).mean(1))
    if not states:
        raise ValueError(f"no segment holds a complete decision step of {h} frames")
    a = np.clip(np.concatenate(actions), -A_MAX_M, A_MAX_M)
    return Demonstrations(states=np.concatenate(states), actions=a)


def build_carfollowing_model(segments: pd.DataFrame, *, config: CarFollowingConfig, rng):
    """The lifted car-following MDP conditioned on the frames of ``segments`` (training).

    Returns ``(problem, simulator)``: S = 120, K = ``config.num_candidates``, features = the
    normalised bin centres.
    """
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy Generator; got {type(rng).__name__}")
    b = config.binning
    acc = (
        segments[["preceding_acc"]].to_numpy(float) if config.leader_accel == "empirical" else None
    )
    sim = BinnedKinematicSimulator(
        b,
        segments[["gap", "dv", "v_vel"]].to_numpy(float),
        segments["v_vel"].to_numpy(float),
        pairs=((0, 1, -1.0),),
        dt=config.decision_s,
        other_accel=acc,
        speed_var=2,
    )
    space = ActionSpace(low=-A_MAX_M, high=A_MAX_M)
    tm = MonteCarloTransitionModel(
        sim,
        b.num_states,
        space,
        config.sigma,
        samples_per_candidate=config.samples_per_candidate,
        rng=rng,
    )
    tm.add(space.grid(config.num_candidates))
    info = dict(domain="carfollowing", decision_s=config.decision_s, units="m, m/s, m/s^2")
    return tm.problem(config.gamma, features=b.features(), info=info), sim
