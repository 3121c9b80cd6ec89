"""The Gaussian policy's transition ``T_π`` in closed form, where the domain gives one.

A Gaussian policy ``a = wrap(mean_s + std·ε)`` of the thesis Object-World moves
to neighbour ``j`` with the sector probability

    P_j(s) = move_prob · P(φ ∈ sector j | φ ~ wrapped N(mean_s, std²))
             + (1 − move_prob) · |sector j| / 2π,
    T_π[s, s'] = Σ_j P_j(s) · 1[s' = clamp(s + d_j)],

the same integral as the world's exact lifted tensor, with the policy's mean and std in
place of a candidate's (the domain's ``sector_probabilities``, restated here from the
world's configuration: ``birl.inference`` does not import the domains). With
it ``V^π = (I − γT_π)⁻¹ R`` carries no Monte Carlo noise at all, and the TRPO likelihood is a
function of the reward without any random numbers in ``T_π``.

:func:`closed_form_policy_transition` recognises the thesis world's simulator (its bound
method ``world.simulator``/``world.step`` or ``functools.partial(simulate, config)``) and
returns ``None`` for any other, where the solver falls back to the common-random-number
Monte Carlo estimate (it compares module and function names; nothing is imported). numpy
and scipy only.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import numpy as np
from scipy.special import ndtr

__all__ = [
    "PolicyTransition",
    "ThesisDynamics",
    "closed_form_policy_transition",
    "thesis_policy_transition",
]

#: ``(means (S,) in action units, std) -> T_π (S, S)``.
PolicyTransition = Callable[[np.ndarray, float], np.ndarray]

_THESIS_MODULE = "birl.domains.objectworld_thesis"
_TWO_PI = 2.0 * math.pi

#: The world's 8 neighbour displacements ``(dx, dy)``, sector ``j`` centred on ``j·π/4``
#: (``birl.domains.objectworld_thesis.DIRECTIONS``; ``birl.inference`` does not import the
#: domains, the tests check the two agree).
DIRECTIONS = np.array([(1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1)])


def sector_bounds(move_rule: str) -> np.ndarray:
    """``(a_j, b_j)`` of the angles that move to ``DIRECTIONS[j]``, shape (8, 2): half-widths
    ``π/6`` (axes) and ``π/12`` (diagonals) for ``"nearest_cell"``, ``π/8`` for ``"compass"``."""
    centre = np.arange(8) * math.pi / 4
    if move_rule == "compass":
        half = np.full(8, math.pi / 8)
    elif move_rule == "nearest_cell":
        half = np.where(np.arange(8) % 2 == 0, math.pi / 6, math.pi / 12)
    else:
        raise ValueError(f"move_rule must be 'nearest_cell' or 'compass'; got {move_rule!r}")
    return np.stack([centre - half, centre + half], axis=1)


def sector_probabilities(bounds, means, std: float, move_prob: float) -> np.ndarray:
    """``P[s, j] = move_prob · P(φ ∈ sector j | φ ~ wrapped N(means[s], std²)) + (1 − move_prob)
    · |sector j| / 2π``, shape (S, 8): the wrapped normal's mass as differences of normal CDFs
    over the images ``2πm``, ``|m| ≤ 2 + ⌈6·std/2π⌉``."""
    mu = np.mod(np.atleast_1d(np.asarray(means, dtype=float)), _TWO_PI)
    m = 2 + math.ceil(6.0 * std / _TWO_PI)
    shifts = _TWO_PI * np.arange(-m, m + 1)
    lo = (bounds[None, :, 0, None] + shifts - mu[:, None, None]) / std
    hi = (bounds[None, :, 1, None] + shifts - mu[:, None, None]) / std
    gauss = (ndtr(hi) - ndtr(lo)).sum(-1)
    gauss /= gauss.sum(-1, keepdims=True)
    uniform = (bounds[:, 1] - bounds[:, 0]) / _TWO_PI
    return move_prob * gauss + (1.0 - move_prob) * uniform[None, :]


class ThesisDynamics:
    """Closed-form dynamics of a thesis Object-World for the Gaussian policy (numpy).

    Calling it gives ``T_π`` of a Gaussian policy (:data:`PolicyTransition`);
    :meth:`action_rows` gives the successor distribution of single actions, which the
    ``sampling="vine"`` TRPO batch uses for its exact one-step ``Q``.
    """

    def __init__(self, config):
        self.n, self.move_prob = int(config.n), float(config.move_prob)
        self.move_rule = config.move_rule
        n = self.n
        states = np.arange(n * n)
        x, y = states % n, states // n
        # successor of each state along each of the 8 directions, clamped to the grid
        self.successors = np.stack(
            [np.clip(y + dy, 0, n - 1) * n + np.clip(x + dx, 0, n - 1) for dx, dy in DIRECTIONS],
            axis=1,
        )
        self._flat = (states[:, None] * (n * n) + self.successors).reshape(-1)
        self._lookup = np.full((3, 3), -1)  # (dx + 1, dy + 1) -> direction index
        for j, (dx, dy) in enumerate(DIRECTIONS):
            self._lookup[dx + 1, dy + 1] = j
        self._bounds = sector_bounds(self.move_rule)
        self._uniform = (self._bounds[:, 1] - self._bounds[:, 0]) / _TWO_PI

    def __call__(self, means, std) -> np.ndarray:
        S = self.n * self.n
        means = np.asarray(means, dtype=float)
        if means.shape != (S,):
            raise ValueError(f"means must have shape ({S},); got {means.shape}")
        p = sector_probabilities(self._bounds, means, float(std), self.move_prob)
        return np.bincount(self._flat, weights=p.reshape(-1), minlength=S * S).reshape(S, S)

    def direction(self, actions) -> np.ndarray:
        """Index ``j`` of the neighbour an angle moves to (the simulator's rule), shape (M,)."""
        a = np.asarray(actions, dtype=float)
        if self.move_rule == "compass":
            return np.mod(np.rint(a / (np.pi / 4)), 8).astype(np.int64)
        dx, dy = np.rint(np.cos(a)).astype(np.int64), np.rint(np.sin(a)).astype(np.int64)
        return self._lookup[dx + 1, dy + 1]

    def action_rows(self, states, actions) -> np.ndarray:
        """``P(s' | s, a)`` of single actions, shape (M, S): ``move_prob`` along ``a``, the
        rest spread over the sectors by their widths."""
        states = np.asarray(states, dtype=np.int64)
        M, S = states.shape[0], self.n * self.n
        p = np.broadcast_to((1.0 - self.move_prob) * self._uniform, (M, 8)).copy()
        p[np.arange(M), self.direction(actions)] += self.move_prob
        rows = np.zeros((M, S))
        np.add.at(rows, (np.repeat(np.arange(M), 8), self.successors[states].reshape(-1)),
                  p.reshape(-1))  # fmt: skip
        return rows


def thesis_policy_transition(config) -> ThesisDynamics:
    """Closed-form ``T_π`` of a Gaussian policy on a thesis Object-World of ``config``.

    Parameters
    ----------
    config : ThesisConfig
        Read for ``n``, ``move_prob`` and ``move_rule``.

    Returns
    -------
    ThesisDynamics
        A callable ``(means (S,), std) -> (S, S)`` (rows sum to 1), with
        :meth:`~ThesisDynamics.action_rows`.

    Examples
    --------
    >>> import numpy as np
    >>> from birl.domains.objectworld_thesis import ThesisConfig
    >>> cfg = ThesisConfig(n=2, num_colour1=1, num_colour2=0, num_trajectories=1,
    ...                    move_prob=1.0)
    >>> t = thesis_policy_transition(cfg)(np.zeros(4), 1e-3)  # due east, no slip
    >>> t.argmax(1).tolist()  # cells (0,0)→(1,0), (1,0) stays, (0,1)→(1,1), (1,1) stays
    [1, 1, 3, 3]
    """
    return ThesisDynamics(config)


def closed_form_policy_transition(simulator) -> PolicyTransition | None:
    """The closed-form ``T_π`` of a recognised simulator, else ``None``.

    Recognised: the thesis Object-World's ``world.simulator`` (or ``world.step``) and
    ``functools.partial(objectworld_thesis.simulate, config)``.
    """
    owner = getattr(simulator, "__self__", None)
    if owner is not None and type(owner).__module__ == _THESIS_MODULE:
        config = getattr(owner, "config", None)
        return None if config is None else thesis_policy_transition(config)
    if isinstance(simulator, functools.partial) and not simulator.keywords:
        func = simulator.func
        if (
            getattr(func, "__module__", None) == _THESIS_MODULE
            and getattr(func, "__name__", None) == "simulate"
            and len(simulator.args) == 1
        ):
            return thesis_policy_transition(simulator.args[0])
    return None
