"""Discrete driving states and the baseline that reads them: :class:`Binning` (the product of
1-D binnings, ``np.digitize`` semantics) and :class:`BehaviourCloning` (the mean demonstrated
acceleration of each discrete state).

Shared by the merge and car-following domains; :mod:`birl.domains.idm` re-exports both.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

__all__ = ["BehaviourCloning", "Binning"]


# ----------------------------------------------------------------------------- cloning


@dataclass(frozen=True, eq=False)
class BehaviourCloning:
    """Per-state mean acceleration of the demonstrations (a tabular behaviour-cloning policy).

    ``means[s] = mean{a_i : s_i = s}`` where ``count[s] > 0``, else ``fallback`` (the mean of
    all demonstrated actions).

    Examples
    --------
    >>> bc = BehaviourCloning.fit([0, 0, 1, 3], [1.0, 3.0, -2.0, 5.0], num_states=4)
    >>> bc.means.tolist(), bc.counts.tolist()
    ([2.0, -2.0, 1.75, 5.0], [2, 1, 0, 1])
    """

    means: np.ndarray
    """(S,) action per state."""
    counts: np.ndarray
    """(S,) demonstrations per state."""
    fallback: float
    """Action of the states never demonstrated."""

    @classmethod
    def fit(cls, states, actions, *, num_states: int) -> BehaviourCloning:
        """Fit from demonstrated ``states`` (int, (M,)) and ``actions`` (float, (M,))."""
        s = np.asarray(states).reshape(-1)
        a = np.asarray(actions, dtype=float).reshape(-1)
        if s.shape != a.shape or s.size == 0:
            raise ValueError(
                f"states and actions must be non-empty and of one size; got {s.shape}, {a.shape}"
            )
        if not np.issubdtype(s.dtype, np.integer) or s.min() < 0 or s.max() >= num_states:
            raise ValueError(
                f"states must be integers in [0, {num_states}); got dtype {s.dtype}, range "
                f"[{s.min()}, {s.max()}]"
            )
        counts = np.bincount(s, minlength=num_states)
        sums = np.bincount(s, weights=a, minlength=num_states)
        fallback = float(a.mean())
        means = np.where(counts > 0, sums / np.maximum(counts, 1), fallback)
        return cls(means=means, counts=counts, fallback=fallback)

    def action(self, states) -> np.ndarray:
        """Actions of ``states`` (int array), same shape."""
        return self.means[np.asarray(states)]


# ----------------------------------------------------------------------------- state bins


@dataclass(frozen=True)
class Binning:
    """A product of 1-D binnings; the first variable is the most significant digit.

    ``index = Σ_i b_i · Π_{j>i} n_j`` with ``b_i = np.digitize(x_i, edges_i)`` (bin ``b``
    holds ``edges[b−1] ≤ x < edges[b]``) and ``n_i = len(edges_i) + 1``.
    ``limits[i] = (lo, hi)`` bound the outer bins for uniform draws (``lo < edges[0]``,
    ``hi > edges[-1]``).

    Examples
    --------
    >>> b = Binning(names=("d", "v"), edges=((-10.0, 0.0), (1.0,)), limits=((-20, 5), (0, 2)))
    >>> b.sizes, b.num_states
    ((3, 2), 6)
    >>> b.bins(np.array([[-10.0, 1.0], [-10.1, 0.5]])).tolist()  # left-closed bins
    [[1, 1], [0, 0]]
    >>> b.index({"d": [-10.0, 3.0], "v": [1.0, 1.5]}).tolist()  # 2·bin(d) + bin(v)
    [3, 5]
    """

    names: tuple[str, ...]
    edges: tuple[tuple[float, ...], ...]
    limits: tuple[tuple[float, float], ...]

    def __post_init__(self):
        if not (len(self.names) == len(self.edges) == len(self.limits) >= 1):
            raise ValueError(
                f"names, edges and limits must have one entry per variable; got "
                f"{len(self.names)}, {len(self.edges)}, {len(self.limits)}"
            )
        for n, e, (lo, hi) in zip(self.names, self.edges, self.limits):
            e = np.asarray(e, float)
            if e.ndim != 1 or len(e) < 1 or np.any(np.diff(e) <= 0):
                raise ValueError(f"edges of {n} must be strictly increasing; got {tuple(e)}")
            if not lo < e[0] or not hi > e[-1]:
                raise ValueError(
                    f"limits of {n} must enclose its edges {tuple(e)}; got ({lo}, {hi})"
                )

    @property
    def sizes(self) -> tuple[int, ...]:
        return tuple(len(e) + 1 for e in self.edges)

    @property
    def num_states(self) -> int:
        return int(np.prod(self.sizes))

    def _values(self, values) -> np.ndarray:
        if isinstance(values, Mapping):
            missing = [n for n in self.names if n not in values]
            if missing:
                raise ValueError(f"values lack variables {missing}; expected {self.names}")
            values = np.stack(
                np.broadcast_arrays(*[np.asarray(values[n], float) for n in self.names]), axis=-1
            )
        x = np.asarray(values, dtype=float)
        if x.shape[-1:] != (len(self.names),):
            raise ValueError(
                f"values must have a last axis of {len(self.names)} variables {self.names}; "
                f"got shape {x.shape}"
            )
        if not np.all(np.isfinite(x)):
            raise ValueError("values must be finite to be binned; got NaN or inf")
        return x

    def bins(self, values) -> np.ndarray:
        """Bin of each variable, int array (..., V); ``values`` (..., V) or a mapping."""
        x = self._values(values)
        return np.stack([np.digitize(x[..., i], e) for i, e in enumerate(self.edges)], axis=-1)

    def index(self, values) -> np.ndarray:
        """State index (...,) of continuous ``values`` (..., V) or a mapping name → array."""
        return self.index_of_bins(self.bins(values))

    def index_of_bins(self, bins) -> np.ndarray:
        """State index of per-variable bins (..., V)."""
        b = np.asarray(bins, dtype=np.int64)
        out = np.zeros(b.shape[:-1], dtype=np.int64)
        for i, n in enumerate(self.sizes):
            out = out * n + b[..., i]
        return out

    def decode(self, states) -> np.ndarray:
        """Per-variable bins (..., V) of state indices (...)."""
        s = np.asarray(states, dtype=np.int64)
        if np.any((s < 0) | (s >= self.num_states)):
            raise ValueError(f"states must lie in [0, {self.num_states}); got {s.min()}..{s.max()}")
        out = []
        for n in reversed(self.sizes):
            out.append(s % n)
            s = s // n
        return np.stack(out[::-1], axis=-1)

    def boxes(self) -> np.ndarray:
        """Lower and upper bounds of every bin: (V, max bins, 2), outer bins at the limits."""
        w = max(self.sizes)
        out = np.full((len(self.names), w, 2), np.nan)
        for i, (e, lim) in enumerate(zip(self.edges, self.limits)):
            b = np.r_[lim[0], e, lim[1]]
            out[i, : len(b) - 1] = np.stack([b[:-1], b[1:]], axis=-1)
        return out

    def sample_uniform(self, states, rng: np.random.Generator) -> np.ndarray:
        """A continuous point drawn uniformly in each state's box, shape (M, V)."""
        b, box = self.decode(states), self.boxes()
        lo = np.stack([box[i, b[:, i], 0] for i in range(len(self.names))], axis=-1)
        hi = np.stack([box[i, b[:, i], 1] for i in range(len(self.names))], axis=-1)
        return lo + (hi - lo) * rng.random(lo.shape)

    def centres(self) -> np.ndarray:
        """Centre of every state's box, (S, V)."""
        b, box = self.decode(np.arange(self.num_states)), self.boxes()
        return np.stack([box[i, b[:, i]].mean(-1) for i in range(len(self.names))], axis=-1)

    def features(self) -> np.ndarray:
        """State features (S, V): box centres scaled to [0, 1] per variable."""
        c = self.centres()
        return (c - c.min(0)) / (c.max(0) - c.min(0))
