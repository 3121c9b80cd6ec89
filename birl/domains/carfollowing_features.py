"""Car following with a reward over continuous features: the features and the demonstrations.

The binned car-following MDP (:mod:`birl.domains.carfollowing`) gives a policy that is constant
over each of its 120 bins and decides once a second; its gap error out of sample is the
binned policy's (the binned fits lose to IDM on their own training pairs). This module is the
continuous alternative: a reward ``R(x, a) = wᵀ φ(x, a)`` linear in features of the
**continuous** state ``x = (gap s, relative speed Δv = v − v_lead, own speed v)`` and of the
candidate acceleration ``a``, scored by an ``H``-second look-ahead:

* **look-ahead features** of the state reached by holding ``a`` for ``H`` seconds behind a
  leader that keeps its speed (:func:`lookahead_state`): ``−Δv_H²``, ``−(s_H/10)²``,
  ``s_H/10``, ``−(v_H/10)²``, ``s_H v_H/100``, ``v_H/10``, ``−1/s_H``, ``−max(Δv_H, 0)/s_H``,
  ``s_H Δv_H/100`` (``s_H`` floored at 0.5 m);
* **action features** ``a·b(x)`` for the basis ``b(x) = (1, (v/10)⁴, 1/s², (v/10)/s²,
  (v/10)²/s², (v/10)Δv/s², (v/10)²Δv/s², ((v/10)Δv)²/s², Δv, s/10)`` (``s`` floored at
  0.5 m), whose span holds IDM's acceleration law for any ``(v₀ = 10 m/s·c, T, s₀, a, b)``
  expanded around ``δ = 4``, and the comfort term ``−a²``;
* optionally (``history=``), three features of the recent past: the **jerk** term
  ``−(a − a_prev)²``, with ``a_prev`` the follower's mean acceleration over the previous
  decision interval, and the look-ahead behind a leader that keeps its **current
  acceleration** ``a_lead`` (its mean over the last :data:`LEAD_WINDOW` frames; it stops at
  0 m/s): ``−Δv'_H²`` and ``−max(Δv'_H, 0)/s'_H``.

**Feasible candidates.** A candidate whose look-ahead gap behind a leader that keeps its
current acceleration is negative (``s'_H < 0``: the follower would be in its leader within
``H`` s) is not chosen: :func:`feasible_candidates` gives the mask, the likelihood is
Boltzmann over the feasible candidates, and the hardest braking is always feasible. The data
never show a collision, so the reward says nothing about states past the leader; without the
mask a learned follower that came too close could accelerate into (and through) its leader.

With the Boltzmann likelihood ``p(a | x) ∝ exp(Q(x, a))``, ``Q = wᵀφ`` (the rationality α is the
scale of ``w``, which the prior pins) this is Bayesian IRL whose planner is the ``H``-second
look-ahead instead of the infinite-horizon MDP: :mod:`birl.experiments.carfollowing_features`
samples ``w``. Units: m, m/s, m/s² (the pairs' schema).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from birl._validate import check_int, check_positive
from birl.domains.idm import A_MAX_M

__all__ = [
    "CANDIDATES",
    "FEATURE_NAMES",
    "HISTORY_FEATURE_NAMES",
    "LEAD_WINDOW",
    "feature_names",
    "feasible_candidates",
    "feature_demonstrations",
    "lookahead_features",
    "lookahead_state",
    "lead_acceleration",
    "past_accelerations",
]

CANDIDATES = np.linspace(-A_MAX_M, A_MAX_M, 35)
"""The candidate accelerations (m/s²): 35 evenly spaced in ±3.414 m/s² (NGSIM's ±11.2 ft/s²)."""

_BASIS = ("1", "(v/10)^4", "1/s^2", "(v/10)/s^2", "(v/10)^2/s^2", "(v/10)dv/s^2",
          "(v/10)^2 dv/s^2", "((v/10)dv)^2/s^2", "dv", "s/10")  # fmt: skip
FEATURE_NAMES = (
    *(f"a*{b}" for b in _BASIS),
    "-a^2",
    "-dv_H^2",
    "-(s_H/10)^2",
    "s_H/10",
    "-(v_H/10)^2",
    "s_H v_H/100",
    "v_H/10",
    "-1/s_H",
    "-max(dv_H,0)/s_H",
    "s_H dv_H/100",
)
"""Names of the features, in the order of the last axis of :func:`lookahead_features`."""

HISTORY_FEATURE_NAMES = ("-(a-a_prev)^2", "-dv'_H^2", "-max(dv'_H,0)/s'_H")
"""Names of the three features ``history=`` appends (``'``: behind an accelerating leader)."""

LEAD_WINDOW = 5
"""Frames (0.5 s) over which the leader's current acceleration is its mean."""

_MIN_GAP = 0.5


def feature_names(history: bool = False) -> tuple:
    """The names of :func:`lookahead_features`' features, with or without ``history``."""
    return FEATURE_NAMES + (HISTORY_FEATURE_NAMES if history else ())


def feasible_candidates(gap, dv, v, candidates, horizon: float, a_lead=None) -> np.ndarray:
    """(N, K) bool: the candidates whose look-ahead gap behind a leader that keeps its
    acceleration ``a_lead`` ((N,), default 0: its speed; :func:`lookahead_state`) is not
    negative; the first (hardest braking) is always feasible.

    >>> feasible_candidates(np.array([1.0]), np.array([2.0]), np.array([10.0]),
    ...                     np.array([-3.0, 0.0, 2.0]), 1.0).tolist()
    [[True, False, False]]
    >>> feasible_candidates(np.array([2.0]), np.array([0.0]), np.array([10.0]),
    ...                     np.array([-3.0, 0.0, 2.0]), 1.0, a_lead=np.array([-3.0])).tolist()
    [[True, True, False]]
    """
    gap, dv, v = (np.asarray(x, float)[:, None] for x in (gap, dv, v))
    lead = 0.0 if a_lead is None else np.asarray(a_lead, float)[:, None]
    s_h, _, _ = lookahead_state(gap, dv, v, np.asarray(candidates, float)[None, :], horizon,
                                a_lead=lead)  # fmt: skip
    ok = s_h >= 0.0
    ok[:, 0] = True
    return ok


def _travelled(v, a, horizon):
    """Distance and final speed after holding ``a`` for ``horizon`` s from speed ``v``,
    stopping at 0 m/s (no reversing)."""
    v_h = np.maximum(v + a * horizon, 0.0)
    t_stop = np.where(a < 0, np.minimum(horizon, v / np.maximum(-a, 1e-9)), horizon)
    return v * t_stop + 0.5 * a * t_stop**2 + v_h * (horizon - t_stop), v_h


def lookahead_state(gap, dv, v, a, horizon: float, a_lead=0.0):
    """The state after holding acceleration ``a`` for ``horizon`` seconds, the leader
    starting at speed ``v − Δv`` with acceleration ``a_lead`` (default 0: it keeps its speed),
    both stopping at 0 m/s (they do not reverse).

    Arrays broadcast. Returns ``(s_H, Δv_H, v_H)``.

    >>> [round(float(x), 3) for x in lookahead_state(10.0, 2.0, 10.0, -1.0, 2.0)]
    [8.0, 0.0, 8.0]
    >>> [round(float(x), 3) for x in lookahead_state(5.0, -1.0, 1.0, -2.0, 2.0)]  # stops at 0.5 s
    [8.75, -2.0, 0.0]
    >>> [round(float(x), 3) for x in lookahead_state(10.0, 0.0, 10.0, 0.0, 2.0, a_lead=-1.0)]
    [8.0, 2.0, 10.0]
    """
    gap, dv, v, a, a_lead = (np.asarray(x, float) for x in (gap, dv, v, a, a_lead))
    lead_travelled, lead_h = _travelled(v - dv, a_lead, horizon)
    travelled, v_h = _travelled(v, a, horizon)
    return gap + lead_travelled - travelled, v_h - lead_h, v_h


def lookahead_features(gap, dv, v, candidates, horizon: float, history=None):
    """Features ``φ(x, a)`` of states ``x`` (arrays of shape (N,)) and candidate accelerations
    ``a`` (shape (K,)): an array (N, K, F), F = ``len(feature_names(history is not None))``.

    ``history``, optional: ``(a_prev, a_lead)``, arrays (N,) of the follower's previous and
    the leader's current acceleration; appends :data:`HISTORY_FEATURE_NAMES`.

    >>> f = lookahead_features(np.array([10.0]), np.array([0.0]), np.array([10.0]),
    ...                        np.array([0.0, 1.0]), 1.0)
    >>> f.shape
    (1, 2, 20)
    >>> [round(float(x), 4) for x in f[0, 1, [0, 10, 11, 12]]]  # a·1, −a², −Δv_H², −(s_H/10)²
    [1.0, -1.0, -1.0, -0.9025]
    >>> past = (np.array([1.0]), np.array([-1.0]))  # a_prev, a_lead
    >>> g = lookahead_features(np.array([10.0]), np.array([0.0]), np.array([10.0]),
    ...                        np.array([0.0, 1.0]), 1.0, history=past)
    >>> g.shape
    (1, 2, 23)
    >>> [round(float(x), 4) for x in g[0, 0, 20:]]  # −(a − a_prev)², −Δv'_H², −max(Δv'_H, 0)/s'_H
    [-1.0, -1.0, -0.1053]
    """
    check_positive("horizon", horizon)
    gap, dv, v = (np.asarray(x, float)[:, None] for x in (gap, dv, v))
    a = np.asarray(candidates, float)[None, :]
    s = np.maximum(gap, _MIN_GAP)
    vv = v / 10.0
    basis = (np.ones_like(s), vv**4, 1 / s**2, vv / s**2, vv**2 / s**2, vv * dv / s**2,
             vv**2 * dv / s**2, (vv * dv) ** 2 / s**2, dv, gap / 10.0)  # fmt: skip
    s_h, dv_h, v_h = lookahead_state(gap, dv, v, a, horizon)
    s_c = np.maximum(s_h, _MIN_GAP)
    feats = (
        *(a * b for b in basis),
        -(a**2),
        -(dv_h**2),
        -((s_h / 10) ** 2),
        s_h / 10,
        -((v_h / 10) ** 2),
        s_h * v_h / 100,
        v_h / 10,
        -1.0 / s_c,
        -np.maximum(dv_h, 0.0) / s_c,
        s_h * dv_h / 100,
    )
    if history is not None:
        a_prev, a_lead = (np.asarray(x, float)[:, None] for x in history)
        s_l, dv_l, _ = lookahead_state(gap, dv, v, a, horizon, a_lead=a_lead)
        barrier = -np.maximum(dv_l, 0.0) / np.maximum(s_l, _MIN_GAP)
        feats += (-((a - a_prev) ** 2), -(dv_l**2), barrier)
    return np.stack(np.broadcast_arrays(*feats), axis=-1)


def feature_demonstrations(segments: pd.DataFrame, hold: int, *, frame_s: float = 0.1,
                           history: bool = False):  # fmt: skip
    """Every ``hold`` frames of every segment, the state and the follower's mean acceleration
    over the next ``hold`` frames (``(v[k + hold] − v[k]) / (hold · frame_s)``, the action a
    controller holding it would have taken), as the index of the nearest candidate.

    Parameters
    ----------
    segments : DataFrame
        :func:`~birl.domains.carfollowing.load_segments` output (``segment_id``, ``gap``,
        ``dv``, ``v_vel``; with ``history``, ``preceding_vel`` too).
    hold : int
        Frames per decision.
    history : bool
        Also return the follower's previous mean acceleration ``a_prev = (v[k] − v[k − hold])
        / (hold · frame_s)`` and the leader's current one ``a_lead`` (its mean over the last
        ``min(k, LEAD_WINDOW)`` frames); both 0 at a segment's first frame, where a follower
        driven from that frame knows no past either (:func:`~birl.experiments.
        carfollowing_features.FeatureFollower.controller` computes them the same way).

    Returns
    -------
    states : array (N, 3), or (N, 5) with ``history``
        ``(gap, Δv, v)`` at the decision frames, then ``(a_prev, a_lead)``.
    actions : array (N,) int
        Index into :data:`CANDIDATES`.
    """
    check_int("hold", hold)
    need = ("segment_id", "gap", "dv", "v_vel") + (("preceding_vel",) if history else ())
    missing = [c for c in need if c not in segments]
    if missing:
        raise ValueError(
            f"segments need the columns {missing} (birl.domains.carfollowing.load_segments)"
        )
    states, accel = [], []
    for _, g in segments.groupby("segment_id", sort=True):
        s, dv, v = (g[c].to_numpy(float) for c in ("gap", "dv", "v_vel"))
        k = np.arange(0, len(g) - hold, hold)
        cols = [s[k], dv[k], v[k]]
        if history:
            cols += list(past_accelerations(k, v, g["preceding_vel"].to_numpy(float), hold,
                                            frame_s))  # fmt: skip
        states.append(np.stack(cols, axis=-1))
        accel.append((v[k + hold] - v[k]) / (hold * frame_s))
    if not states:
        raise ValueError("no segment to take demonstrations from")
    x, a = np.concatenate(states), np.concatenate(accel)
    a = np.clip(a, CANDIDATES[0], CANDIDATES[-1])
    return x, np.abs(a[:, None] - CANDIDATES[None, :]).argmin(axis=1)


def past_accelerations(k, v, v_lead, hold: int, frame_s: float = 0.1):
    """``(a_prev, a_lead)`` at frames ``k`` (int array) of the speed histories ``v`` and
    ``v_lead`` (last axis: frames; the frames before ``k`` are read, never after): the
    follower's mean acceleration over the previous ``hold`` frames and the leader's over the
    last ``min(k, LEAD_WINDOW)``; 0 where no past frame exists (``k = 0``, or ``k < hold`` for
    ``a_prev``) and where the leader's speed is NaN.

    >>> v = np.array([10.0, 10.1, 10.2, 10.3, 10.4, 10.5]); lead = 8.0 - 0.2 * np.arange(6)
    >>> [np.round(x, 3).tolist() for x in past_accelerations(np.array([0, 2, 4]), v, lead, 2)]
    [[0.0, 1.0, 1.0], [0.0, -2.0, -2.0]]
    """
    k = np.asarray(k, int)
    v, v_lead = np.asarray(v, float), np.asarray(v_lead, float)
    prev = np.maximum(k - hold, 0)
    a_prev = np.where(k >= hold, (v[..., k] - v[..., prev]) / (hold * frame_s), 0.0)
    return a_prev, lead_acceleration(k, v_lead, frame_s)


def lead_acceleration(k, v_lead, frame_s: float = 0.1):
    """The leader's mean acceleration over the ``min(k, LEAD_WINDOW)`` frames before frame
    ``k`` (int or int array) of ``v_lead`` (last axis: frames); 0 at ``k = 0`` and where a
    speed is NaN."""
    k = np.asarray(k, int)
    v_lead = np.asarray(v_lead, float)
    back = np.maximum(k - LEAD_WINDOW, 0)
    span = np.maximum(k - back, 1) * frame_s
    a_lead = np.where(k > 0, (v_lead[..., k] - v_lead[..., back]) / span, 0.0)
    return np.nan_to_num(a_lead, nan=0.0)
