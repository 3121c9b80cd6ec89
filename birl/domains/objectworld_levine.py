"""Object-World of Levine, Popović & Koltun (NIPS 2011), the GPIRL benchmark.

An ``n × n`` grid (state ``s = y·n + x``) with 5 discrete actions, in this order:

    0 stay, 1 +x, 2 −x, 3 +y, 4 −y.

The intended move happens with probability ``determinism``; each of the other 4 moves (stay
included) with probability ``(1 − determinism)/4``; a move off the grid is clamped
coordinate-wise (the agent stays on its row or column edge):

    T[s, a, s'] = Σ_m (det · 1[m = a] + (1 − det)/4 · 1[m ≠ a]) · 1[s' = clamp(s + move_m)].

Each cell holds an object with probability ``placement_prob`` (0.05); an object's outer and
inner colours are each uniform among ``1..num_colours`` (c1 = c2 = 2). If no cell is drawn,
one object is forced on a uniformly drawn cell (with uniform colours), so every instance
has at least one object. With ``d^out_c(s)`` / ``d^in_c(s)`` the Euclidean distance from
``s`` to the nearest object of outer / inner colour ``c``:

    R(s) = +5   if d^out_1(s) < 3 and d^out_2(s) < 2,
           −10  if d^out_1(s) < 3 and d^out_2(s) ≥ 2,
            0   otherwise                (a colour with no object is at distance ∞).

Continuous features: ``[d^out_1, …, d^out_C, d^in_1, …, d^in_C]`` (``√2·n`` where a colour is
absent), F = 2C. Discrete features: for each of those 2C distances ``j`` and ``d = 1..n−1``
the indicator ``1[distance_j < d]``, column ``j·(n−1) + (d−1)``, F = 2C(n−1).

Demonstrations start in uniformly drawn cells and follow the deterministic optimal policy
(policy iteration on the true reward) under the stochastic dynamics; Levine's own code
samples the MaxEnt policy instead — with its deterministic expert the package's demonstrations
are the Boltzmann expert's ``α → ∞`` limit.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from birl._validate import check_int
from birl.domains.objectworld_grid import (
    check_objects,
    clamp_step,
    make_objects,
    nearest_distance,
    rng_from_key,
    solve_policy,
)
from birl.models import Demonstrations, Problem

__all__ = [
    "ACTIONS",
    "MOVES",
    "LevineConfig",
    "LevineWorld",
    "build_levine",
    "levine",
    "levine_features",
    "levine_reward",
    "levine_step",
]

#: Action names, in index order.
ACTIONS = ("stay", "+x", "-x", "+y", "-y")
#: Displacement ``(dx, dy)`` of each action.
MOVES = np.array([(0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)])


@dataclass(frozen=True, kw_only=True)
class LevineConfig:
    """Everything that defines a Levine Object-World instance except the placement seed."""

    n: int = 16
    """Grid side (``≥ 2``); ``n²`` states."""
    determinism: float = 0.7
    """Probability of the intended move."""
    num_colours: int = 2
    """Outer and inner colours (c1 = c2, ``≥ 2``: the reward needs outer colours 1 and 2)."""
    placement_prob: float = 0.05
    """Probability that a cell holds an object."""
    discrete_features: bool = False
    """Indicator features ``distance < d`` instead of the distances themselves."""
    gamma: float = 0.9
    """Discount."""
    num_trajectories: int = 16
    """Default number of demonstrated trajectories."""
    length: int = 8
    """Default trajectory length."""

    def __post_init__(self):
        check_int("n", self.n, 2)
        check_int("num_colours", self.num_colours, 2)
        check_int("num_trajectories", self.num_trajectories, 1)
        check_int("length", self.length, 1)
        if not 0.0 <= self.determinism <= 1.0:
            raise ValueError(f"determinism must lie in [0, 1]; got {self.determinism!r}")
        if not 0.0 < self.placement_prob <= 1.0:
            raise ValueError(f"placement_prob must lie in (0, 1]; got {self.placement_prob!r}")
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"gamma must lie in [0, 1); got {self.gamma!r}")
        if not isinstance(self.discrete_features, bool | np.bool_):
            raise TypeError(
                f"discrete_features must be a bool; got {type(self.discrete_features).__name__}"
            )

    @property
    def num_features(self) -> int:
        c = 2 * self.num_colours
        return c * (self.n - 1) if self.discrete_features else c


def levine_reward(objects: np.ndarray, n: int) -> np.ndarray:
    """``R(s)``: +5 / −10 / 0 by the rule in the module docstring, shape (n²,)."""
    d = nearest_distance(n, objects, [1, 2], field="outer")
    return np.where(d[:, 0] < 3.0, np.where(d[:, 1] < 2.0, 5.0, -10.0), 0.0)


def levine_features(objects: np.ndarray, n: int, num_colours: int, *, discrete: bool = False):
    """Distance features (or their ``distance < d`` indicators), shape (n², F).

    Returns
    -------
    features : numpy.ndarray, shape (n², 2C) or (n², 2C(n−1))
    names : tuple of str
    """
    colours = list(range(1, num_colours + 1))
    absent = math.sqrt(2.0) * n
    dist = np.column_stack(
        [
            nearest_distance(n, objects, colours, field="outer", absent=absent),
            nearest_distance(n, objects, colours, field="inner", absent=absent),
        ]
    )
    names = tuple(f"distance_outer{c}" for c in colours)
    names += tuple(f"distance_inner{c}" for c in colours)
    if not discrete:
        return dist, names
    thresholds = np.arange(1, n)
    ind = (dist[:, :, None] < thresholds[None, None, :]).astype(float)
    names = tuple(f"{name}<{d}" for name in names for d in thresholds)
    return ind.reshape(n * n, -1), names


def levine_step(cfg: LevineConfig, states, actions, rng: np.random.Generator) -> np.ndarray:
    """One step of the dynamics for each of ``M`` (state, action) pairs, shape (M,).

    The taken move is ``actions`` with probability ``determinism``, otherwise
    ``(a + 1 + U{0..3}) mod 5`` — each other move with ``(1 − det)/4`` — clamped to the grid.
    """
    states = np.asarray(states, dtype=np.int64)
    actions = np.asarray(actions)
    if states.shape != actions.shape:
        raise ValueError(
            f"states and actions must have the same shape; got {states.shape} and {actions.shape}"
        )
    if not np.issubdtype(actions.dtype, np.integer) or (
        actions.size and (actions.min() < 0 or actions.max() >= len(MOVES))
    ):
        raise ValueError(
            f"actions must be integers in [0, {len(MOVES)}) (order {ACTIONS}); got {actions}"
        )
    if states.size and np.any((states < 0) | (states >= cfg.n**2)):
        raise ValueError(
            f"states must lie in [0, {cfg.n**2}); got min {states.min()}, max {states.max()}"
        )
    slip = rng.random(states.shape) >= cfg.determinism
    other = (actions + 1 + rng.integers(0, len(MOVES) - 1, size=states.shape)) % len(MOVES)
    move = np.where(slip, other, actions)
    return clamp_step(cfg.n, states, MOVES[move, 0], MOVES[move, 1])


def _transition(cfg: LevineConfig) -> np.ndarray:
    num_states, num_moves = cfg.n**2, len(MOVES)
    states = np.arange(num_states)
    succ = clamp_step(cfg.n, states[:, None], MOVES[None, :, 0], MOVES[None, :, 1])  # (S, 5)
    weight = np.full((num_moves, num_moves), (1.0 - cfg.determinism) / (num_moves - 1))
    np.fill_diagonal(weight, cfg.determinism)  # weight[a, m] = P(move m | action a)
    t = np.zeros((num_states, num_moves, num_states))
    acts = np.arange(num_moves)
    for m in range(num_moves):
        t[states[:, None], acts[None, :], succ[:, m, None]] += weight[None, :, m]
    return t


def _place(cfg: LevineConfig, rng: np.random.Generator) -> np.ndarray:
    cells = np.flatnonzero(rng.random(cfg.n**2) < cfg.placement_prob)
    if cells.size == 0:
        cells = rng.integers(0, cfg.n**2, size=1)
    outer = rng.integers(1, cfg.num_colours + 1, size=cells.size)
    inner = rng.integers(1, cfg.num_colours + 1, size=cells.size)
    return make_objects([(c % cfg.n, c // cfg.n, o, i) for c, o, i in zip(cells, outer, inner)])


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class LevineWorld:
    """One placement of Levine's Object-World, its MDP and its expert.

    Build it with :func:`levine`. Arrays are read-only.

    Attributes
    ----------
    config : LevineConfig
    seed : int
    objects : numpy.ndarray of OBJECT_DTYPE, shape (M,), M ≥ 1
    true_reward : numpy.ndarray, shape (S,)
    features : numpy.ndarray, shape (S, F); names in ``feature_names``
    problem : Problem
        Discrete, 5 actions in the order of :data:`ACTIONS`.
    expert_policy : numpy.ndarray of int64, shape (S,)
        Optimal action per state under ``true_reward``.
    expert_value : numpy.ndarray, shape (S,)
    """

    config: LevineConfig
    seed: int
    objects: np.ndarray
    true_reward: np.ndarray
    features: np.ndarray
    feature_names: tuple[str, ...]
    problem: Problem
    expert_policy: np.ndarray
    expert_value: np.ndarray

    @property
    def n(self) -> int:
        return self.config.n

    @property
    def num_states(self) -> int:
        return self.config.n**2

    def coords(self, s):
        """``(x, y)`` of state ``s = y·n + x`` (ints, or arrays for an array ``s``)."""
        s = np.asarray(s)
        x, y = s % self.n, s // self.n
        return (int(x), int(y)) if s.ndim == 0 else (x, y)

    def index(self, x, y):
        """State ``y·n + x`` of cell ``(x, y)``."""
        s = np.asarray(y) * self.n + np.asarray(x)
        return int(s) if s.ndim == 0 else s

    def step(self, states, actions, rng: np.random.Generator) -> np.ndarray:
        """Next states for ``M`` (state, action) pairs; see :func:`levine_step`."""
        return levine_step(self.config, states, actions, rng)

    #: The same callable as :meth:`step`.
    simulator = step

    def demonstrations(self, rng_key, num_trajectories=None, length=None) -> Demonstrations:
        """Expert trajectories: ``s_0 ~ U{0..S−1}``, ``a_t = π*(s_t)``, ``s_{t+1} ~ T[s_t, a_t]``.

        Parameters
        ----------
        rng_key
            A JAX PRNG key; the same key gives the same demonstrations.
        num_trajectories, length
            Default: the configuration's (16 and 8).

        Returns
        -------
        Demonstrations
            ``states`` and ``actions`` int64, shape (N, L).
        """
        cfg = self.config
        num = cfg.num_trajectories if num_trajectories is None else num_trajectories
        length = cfg.length if length is None else length
        check_int("num_trajectories", num, 1)
        check_int("length", length, 1)
        rng = rng_from_key(rng_key)
        states = np.empty((num, length), dtype=np.int64)
        actions = np.empty((num, length), dtype=np.int64)
        s = rng.integers(0, self.num_states, size=num)
        for t in range(length):
            a = self.expert_policy[s]
            states[:, t], actions[:, t] = s, a
            s = self.step(s, a, rng)
        return Demonstrations(states, actions)

    def __repr__(self) -> str:
        cfg = self.config
        return (
            f"LevineWorld(n={cfg.n}, determinism={cfg.determinism}, objects={len(self.objects)}, "
            f"features={self.features.shape[1]}, seed={self.seed})"
        )


def levine(
    n: int = 16,
    determinism: float = 0.7,
    seed: int = 0,
    *,
    discrete_features: bool = False,
    num_colours: int = 2,
    placement_prob: float = 0.05,
    gamma: float = 0.9,
    num_trajectories: int = 16,
    length: int = 8,
    objects=None,
) -> LevineWorld:
    """Build a Levine Object-World instance.

    Parameters
    ----------
    n, determinism, discrete_features, num_colours, placement_prob, gamma, num_trajectories,
    length
        See :class:`LevineConfig`.
    seed
        Seeds the placement.
    objects
        A hand-built placement (rows ``(x, y, outer, inner)``) instead of a random one.

    Returns
    -------
    LevineWorld

    Examples
    --------
    >>> import jax
    >>> world = levine(n=16, determinism=0.7, seed=0)
    >>> world.problem.num_states, world.problem.num_actions, world.features.shape
    (256, 5, (256, 4))
    >>> world.demonstrations(jax.random.key(0)).shape
    (16, 8)
    """
    cfg = LevineConfig(
        n=n,
        determinism=determinism,
        num_colours=num_colours,
        placement_prob=placement_prob,
        discrete_features=discrete_features,
        gamma=gamma,
        num_trajectories=num_trajectories,
        length=length,
    )
    return build_levine(cfg, seed=seed, objects=objects)


def build_levine(cfg: LevineConfig, *, seed: int = 0, objects=None) -> LevineWorld:
    """Build a :class:`LevineWorld` from a configuration (see :func:`levine`)."""
    if not isinstance(cfg, LevineConfig):
        raise TypeError(f"cfg must be a LevineConfig; got {type(cfg).__name__}")
    check_int("seed", seed, 0)
    if objects is None:
        objects = _place(cfg, np.random.default_rng(np.random.SeedSequence(int(seed))))
    else:
        objects = make_objects(objects)
        check_objects(objects, cfg.n, max_colour=cfg.num_colours)
        if objects.size == 0:
            raise ValueError("objects is empty; expected at least one object")
    reward = levine_reward(objects, cfg.n)
    features, names = levine_features(
        objects, cfg.n, cfg.num_colours, discrete=cfg.discrete_features
    )
    t = _transition(cfg)
    policy, value, _ = solve_policy(t, reward, cfg.gamma)
    info = {"domain": "objectworld-levine", "seed": int(seed), **asdict(cfg)}
    problem = Problem.from_tabular(t, cfg.gamma, features=features, info=info)
    return LevineWorld(
        config=cfg,
        seed=int(seed),
        objects=_readonly(objects),
        true_reward=_readonly(reward),
        features=_readonly(features),
        feature_names=names,
        problem=problem,
        expert_policy=_readonly(policy),
        expert_value=_readonly(value),
    )
