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
  expanded around ``δ = 4``, and the comfort term ``−a²``.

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
    "feature_demonstrations",
    "lookahead_features",
    "lookahead_state",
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

_MIN_GAP = 0.5


def lookahead_state(gap, dv, v, a, horizon: float):
    """The state after holding acceleration ``a`` for ``horizon`` seconds, the leader at its
    speed ``v − Δv`` and the follower stopping at 0 m/s (it does not reverse).

    Arrays broadcast. Returns ``(s_H, Δv_H, v_H)``.

    >>> [round(float(x), 3) for x in lookahead_state(10.0, 2.0, 10.0, -1.0, 2.0)]
    [8.0, 0.0, 8.0]
    >>> [round(float(x), 3) for x in lookahead_state(5.0, -1.0, 1.0, -2.0, 2.0)]  # stops at 0.5 s
    [8.75, -2.0, 0.0]
    """
    gap, dv, v, a = (np.asarray(x, float) for x in (gap, dv, v, a))
    lead = v - dv
    v_h = np.maximum(v + a * horizon, 0.0)
    t_stop = np.where(a < 0, np.minimum(horizon, v / np.maximum(-a, 1e-9)), horizon)
    travelled = v * t_stop + 0.5 * a * t_stop**2 + v_h * (horizon - t_stop)
    s_h = gap + lead * horizon - travelled
    return s_h, v_h - lead, v_h


def lookahead_features(gap, dv, v, candidates, horizon: float):
    """Features ``φ(x, a)`` of states ``x`` (arrays of shape (N,)) and candidate accelerations
    ``a`` (shape (K,)): an array (N, K, F), F = ``len(FEATURE_NAMES)``.

    >>> f = lookahead_features(np.array([10.0]), np.array([0.0]), np.array([10.0]),
    ...                        np.array([0.0, 1.0]), 1.0)
    >>> f.shape
    (1, 2, 20)
    >>> [round(float(x), 4) for x in f[0, 1, [0, 10, 11, 12]]]  # a·1, −a², −Δv_H², −(s_H/10)²
    [1.0, -1.0, -1.0, -0.9025]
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
    return np.stack(np.broadcast_arrays(*feats), axis=-1)


def feature_demonstrations(segments: pd.DataFrame, hold: int, *, frame_s: float = 0.1):
    """Every ``hold`` frames of every segment, the state and the follower's mean acceleration
    over the next ``hold`` frames (``(v[k + hold] − v[k]) / (hold · frame_s)``, the action a
    controller holding it would have taken), as the index of the nearest candidate.

    Parameters
    ----------
    segments : DataFrame
        :func:`~birl.domains.carfollowing.load_segments` output (``segment_id``, ``gap``,
        ``dv``, ``v_vel``).
    hold : int
        Frames per decision.

    Returns
    -------
    states : array (N, 3)
        ``(gap, Δv, v)`` at the decision frames.
    actions : array (N,) int
        Index into :data:`CANDIDATES`.
    """
    check_int("hold", hold)
    missing = [c for c in ("segment_id", "gap", "dv", "v_vel") if c not in segments]
    if missing:
        raise ValueError(
            f"segments need the columns {missing} (birl.domains.carfollowing.load_segments)"
        )
    states, accel = [], []
    for _, g in segments.groupby("segment_id", sort=True):
        s, dv, v = (g[c].to_numpy(float) for c in ("gap", "dv", "v_vel"))
        k = np.arange(0, len(g) - hold, hold)
        states.append(np.stack([s[k], dv[k], v[k]], axis=-1))
        accel.append((v[k + hold] - v[k]) / (hold * frame_s))
    if not states:
        raise ValueError("no segment to take demonstrations from")
    x, a = np.concatenate(states), np.concatenate(accel)
    a = np.clip(a, CANDIDATES[0], CANDIDATES[-1])
    return x, np.abs(a[:, None] - CANDIDATES[None, :]).argmin(axis=1)
