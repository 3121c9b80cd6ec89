"""Object-World, thesis variant: a grid with a continuous heading-angle action.

An ``N × N`` grid (state ``s = y·N + x``) holds objects on distinct random cells, each with an
outer colour: 1 (blue), 2 (red), 3 (distractors, optional). With ``d_c(s)`` the distance from
cell ``s`` to the nearest object of colour ``c`` (∞ if there is none):

    R(s) = +1  if d_1(s) ≤ 2 and d_2(s) ≤ 1,
           −1  if d_1(s) ≤ 2 and d_2(s) > 1,
            0  otherwise.

Action: an angle ``θ ∈ [0, 2π)``. With probability ``move_prob`` (0.9) the agent moves one unit
along ``θ``, otherwise along an angle drawn uniformly from ``[0, 2π)``; the landing point
``(x + cos φ, y + sin φ)`` falls in the nearest cell, i.e. ``(x + rint(cos φ), y + rint(sin φ))``,
clamped coordinate-wise to the grid. So the move direction is one of the 8 neighbours and the
circle splits into sectors centred on ``j·π/4`` (``j = 0..7``, east first, counter-clockwise):
the 4 axis sectors have half-width ``π/6`` (``round(cos φ) = 1`` iff ``|φ| < π/3``) and the 4
diagonal sectors half-width ``π/12``; e.g. east is ``(−π/6, π/6)``, north-east
``(π/6, π/3)``. (``move_rule="compass"`` instead snaps ``φ`` to the nearest of the 8 compass
directions: 8 sectors of half-width ``π/8``.)

The exact transition tensor integrates the wrapped normal ``N(μ_k, σ²)`` over each sector,

    P_j(k) = move_prob · Σ_m [Φ((b_j + 2πm − μ_k)/σ) − Φ((a_j + 2πm − μ_k)/σ)]
             + (1 − move_prob) · (b_j − a_j) / 2π,
    T[s, k, s'] = Σ_j P_j(k) · 1[s' = clamp(s + d_j)],

and the online Monte Carlo model (:class:`birl.models.MonteCarloTransitionModel`) estimates it
from the same simulator that rolls out demonstrations.
"""

from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.special import ndtr

from birl._validate import check_int, check_positive
from birl.domains.objectworld_grid import (
    METRICS,
    check_objects,
    clamp_step,
    make_objects,
    nearest_distance,
    rng_from_key,
    solve_policy,
)
from birl.models import ActionSpace, Demonstrations, MonteCarloTransitionModel, Problem

__all__ = [
    "DIRECTIONS",
    "SETTINGS",
    "ThesisConfig",
    "ThesisSetting",
    "ThesisWorld",
    "sector_bounds",
    "sector_probabilities",
    "build_thesis",
    "simulate",
    "thesis",
    "thesis_reward",
]

_TWO_PI = 2.0 * math.pi

#: The 8 neighbour displacements ``(dx, dy)``, sector ``j`` centred on the angle ``j·π/4``.
DIRECTIONS = np.array([(1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1)])

MOVE_RULES = ("nearest_cell", "compass")
TRANSITIONS = ("exact", "monte_carlo")


@dataclass(frozen=True)
class ThesisSetting:
    """One row of the ILE table's settings."""

    n: int
    """Grid side ``N``."""
    num_colour1: int
    """Objects of colour 1 (blue)."""
    num_colour2: int
    """Objects of colour 2 (red)."""
    num_trajectories: int
    """Demonstrated trajectories."""
    length: int
    """Pairs per trajectory."""


#: The five settings of the ILE table (the package's own; the thesis does not publish its own).
SETTINGS: dict[int, ThesisSetting] = {
    1: ThesisSetting(4, 1, 1, 8, 4),
    2: ThesisSetting(5, 2, 1, 10, 4),
    3: ThesisSetting(6, 2, 2, 12, 4),
    4: ThesisSetting(8, 3, 3, 16, 4),
    5: ThesisSetting(10, 4, 4, 20, 4),
}


@dataclass(frozen=True, kw_only=True)
class ThesisConfig:
    """Everything that defines a thesis Object-World instance except the placement seed."""

    n: int
    """Grid side ``N`` (``≥ 2``); ``N²`` states."""
    num_colour1: int
    """Objects of outer colour 1 (``≥ 1``: without one the reward is identically 0)."""
    num_colour2: int
    """Objects of outer colour 2 (``≥ 0``)."""
    num_distractors: int = 0
    """Objects of colour 3, which the reward ignores."""
    num_trajectories: int
    """Default number of demonstrated trajectories."""
    length: int = 4
    """Default trajectory length."""
    num_candidates: int = 16
    """``K`` candidate distributions, means ``2πk/K`` on the circle."""
    sigma: float = 0.1
    """Standard deviation (radians) of every candidate ``N(μ_k, σ²)``."""
    gamma: float = 0.9
    """Discount."""
    move_prob: float = 0.9
    """Probability of moving along the chosen angle (otherwise along a uniform angle)."""
    metric: str = "euclidean"
    """Distance in the reward rule: ``"euclidean"``, ``"manhattan"`` or ``"chebyshev"``."""
    move_rule: str = "nearest_cell"
    """``"nearest_cell"`` (round the landing point) or ``"compass"`` (8 equal sectors)."""
    transition: str = "exact"
    """``"exact"`` tensor or its ``"monte_carlo"`` estimate for ``world.problem``."""
    num_samples: int = 1000
    """Monte Carlo samples per ``(s, k)`` when ``transition="monte_carlo"``."""
    setting: int | None = None
    """The table setting the defaults came from, if any."""

    def __post_init__(self):
        check_int("n", self.n, 2)
        check_int("num_colour1", self.num_colour1, 1)
        check_int("num_colour2", self.num_colour2, 0)
        check_int("num_distractors", self.num_distractors, 0)
        check_int("num_trajectories", self.num_trajectories, 1)
        check_int("length", self.length, 1)
        check_int("num_candidates", self.num_candidates, 1)
        check_int("num_samples", self.num_samples, 1)
        total = self.num_objects
        if total > self.n**2:
            raise ValueError(
                f"{total} objects do not fit on distinct cells of a {self.n}x{self.n} grid "
                f"({self.n**2} cells); use fewer objects or a larger n"
            )
        check_positive("sigma", self.sigma)
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"gamma must lie in [0, 1); got {self.gamma!r}")
        if not 0.0 <= self.move_prob <= 1.0:
            raise ValueError(f"move_prob must lie in [0, 1]; got {self.move_prob!r}")
        if self.metric not in METRICS:
            raise ValueError(f"metric must be one of {METRICS}; got {self.metric!r}")
        if self.move_rule not in MOVE_RULES:
            raise ValueError(f"move_rule must be one of {MOVE_RULES}; got {self.move_rule!r}")
        if self.transition not in TRANSITIONS:
            raise ValueError(f"transition must be one of {TRANSITIONS}; got {self.transition!r}")
        if self.setting is not None and self.setting not in SETTINGS:
            raise ValueError(f"setting must be one of {sorted(SETTINGS)}; got {self.setting!r}")

    @property
    def num_objects(self) -> int:
        return self.num_colour1 + self.num_colour2 + self.num_distractors

    @property
    def num_colours(self) -> int:
        """Outer colours in play: 1, 2 and, with distractors, 3."""
        return 3 if self.num_distractors else 2


def sector_bounds(move_rule: str = "nearest_cell") -> np.ndarray:
    """Angle intervals ``(a_j, b_j)`` that move the agent to neighbour ``DIRECTIONS[j]``.

    Returns
    -------
    numpy.ndarray, shape (8, 2)
        ``a_j < b_j``, centred on ``j·π/4``; they tile an interval of length ``2π``.
    """
    if move_rule not in MOVE_RULES:
        raise ValueError(f"move_rule must be one of {MOVE_RULES}; got {move_rule!r}")
    centre = np.arange(8) * math.pi / 4
    if move_rule == "compass":
        half = np.full(8, math.pi / 8)
    else:
        half = np.where(np.arange(8) % 2 == 0, math.pi / 6, math.pi / 12)
    return np.stack([centre - half, centre + half], axis=1)


def sector_probabilities(
    means, sigma: float, *, move_prob: float = 0.9, move_rule: str = "nearest_cell"
) -> np.ndarray:
    """Probability of each of the 8 move directions under each candidate.

    ``P[k, j] = move_prob · P(φ ∈ sector j | φ ~ wrapped N(μ_k, σ²))
    + (1 − move_prob) · |sector j| / 2π``, the wrapped normal's mass being a sum of
    differences of normal CDFs over the images ``2πm``, ``|m| ≤ 2 + ⌈6σ/2π⌉``.

    Returns
    -------
    numpy.ndarray, shape (K, 8); rows sum to 1.
    """
    bounds = sector_bounds(move_rule)
    mu = np.mod(np.atleast_1d(np.asarray(means, dtype=float)), _TWO_PI)
    m = 2 + math.ceil(6.0 * sigma / _TWO_PI)
    shifts = _TWO_PI * np.arange(-m, m + 1)
    lo = (bounds[None, :, 0, None] + shifts - mu[:, None, None]) / sigma
    hi = (bounds[None, :, 1, None] + shifts - mu[:, None, None]) / sigma
    gauss = (ndtr(hi) - ndtr(lo)).sum(-1)
    gauss /= gauss.sum(-1, keepdims=True)
    uniform = (bounds[:, 1] - bounds[:, 0]) / _TWO_PI
    return move_prob * gauss + (1.0 - move_prob) * uniform[None, :]


def thesis_reward(d1, d2) -> np.ndarray:
    """``R = +1`` where ``d1 ≤ 2`` and ``d2 ≤ 1``, ``−1`` where ``d1 ≤ 2`` only, else 0.

    ``d1``, ``d2``: distances to the nearest colour-1 and colour-2 object (∞ if none).
    """
    d1, d2 = np.asarray(d1, dtype=float), np.asarray(d2, dtype=float)
    return np.where(d1 <= 2.0, np.where(d2 <= 1.0, 1.0, -1.0), 0.0)


def simulate(cfg: ThesisConfig, states, actions, rng: np.random.Generator) -> np.ndarray:
    """One step of the thesis Object-World for each of ``M`` (state, angle) pairs.

    With probability ``move_prob`` the agent moves along ``actions``, otherwise along a
    uniform angle ``φ``; it lands in the nearest cell of ``(x + cos φ, y + sin φ)`` (or the
    nearest compass direction's neighbour), clamped coordinate-wise to the grid. With
    ``cfg`` bound (``functools.partial``) it is a :data:`birl.models.Simulator`.

    Parameters
    ----------
    states : array of int, shape (M,)
    actions : array of float, shape (M,)
        Angles in radians (any real value; only ``φ mod 2π`` matters).
    rng : numpy.random.Generator

    Returns
    -------
    numpy.ndarray of int64, shape (M,)
    """
    states = np.asarray(states, dtype=np.int64)
    actions = np.asarray(actions, dtype=float)
    if states.shape != actions.shape:
        raise ValueError(
            f"states and actions must have the same shape; got {states.shape} and {actions.shape}"
        )
    if states.size and np.any((states < 0) | (states >= cfg.n**2)):
        raise ValueError(
            f"states must lie in [0, {cfg.n**2}); got min {states.min()}, max {states.max()}"
        )
    follow = rng.random(states.shape) < cfg.move_prob
    phi = np.where(follow, actions, rng.uniform(0.0, _TWO_PI, states.shape))
    if cfg.move_rule == "compass":
        dx, dy = DIRECTIONS[np.mod(np.rint(phi / (math.pi / 4)), 8).astype(np.int64)].T
    else:
        dx, dy = np.rint(np.cos(phi)).astype(np.int64), np.rint(np.sin(phi)).astype(np.int64)
    return clamp_step(cfg.n, states, dx, dy)


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class ThesisWorld:
    """One placement of the thesis Object-World, its lifted MDP and its expert.

    Build it with :func:`thesis`. Arrays are read-only.

    Attributes
    ----------
    config : ThesisConfig
    seed : int
        The placement seed (also seeds the Monte Carlo transition model).
    objects : numpy.ndarray of OBJECT_DTYPE, shape (M,)
        ``x``, ``y``, ``outer`` colour (1, 2, 3), ``inner`` = 0.
    true_reward : numpy.ndarray, shape (S,)
    features : numpy.ndarray, shape (S, F)
        Distances to the nearest object of each outer colour (``√2·N`` if absent), then
        ``x/(N−1)``, ``y/(N−1)``; names in ``feature_names``.
    exact_transition : numpy.ndarray, shape (S, K, S)
        The exact tensor (also the expert's dynamics when ``problem`` is Monte Carlo).
    problem : Problem
        The lifted MDP (exact or Monte Carlo tensor, per ``config.transition``).
    expert_policy : numpy.ndarray of int64, shape (S,)
        Optimal candidate per state under ``true_reward`` and the exact dynamics.
    expert_value : numpy.ndarray, shape (S,)
        ``V^{π*}`` under the true reward.
    monte_carlo : MonteCarloTransitionModel or None
        The online model behind ``problem`` when ``config.transition == "monte_carlo"``; add
        candidates (random walks, TRPO means) or samples to it and call its ``problem()``.
    """

    config: ThesisConfig
    seed: int
    objects: np.ndarray
    true_reward: np.ndarray
    features: np.ndarray
    feature_names: tuple[str, ...]
    exact_transition: np.ndarray
    problem: Problem
    expert_policy: np.ndarray
    expert_value: np.ndarray
    monte_carlo: MonteCarloTransitionModel | None = field(default=None, repr=False)

    @property
    def n(self) -> int:
        return self.config.n

    @property
    def num_states(self) -> int:
        return self.config.n**2

    @property
    def means(self) -> np.ndarray:
        """Candidate means ``2πk/K``, shape (K,)."""
        return ActionSpace.angle().grid(self.config.num_candidates)

    def coords(self, s):
        """``(x, y)`` of state ``s = y·n + x`` (ints, or arrays for an array ``s``)."""
        s = np.asarray(s)
        x, y = s % self.n, s // self.n
        return (int(x), int(y)) if s.ndim == 0 else (x, y)

    def index(self, x, y):
        """State ``y·n + x`` of cell ``(x, y)``."""
        s = np.asarray(y) * self.n + np.asarray(x)
        return int(s) if s.ndim == 0 else s

    def simulator(self, states, actions, rng: np.random.Generator) -> np.ndarray:
        """One step for each of ``M`` (state, angle) pairs; see :func:`simulate`."""
        return simulate(self.config, states, actions, rng)

    #: The same callable as :meth:`simulator`.
    step = simulator

    def demonstrations(self, rng_key, num_trajectories=None, length=None) -> Demonstrations:
        """Expert trajectories from uniform random starts.

        ``s_0 ~ U{0..S−1}``, ``a_t ~ N(μ_{π*(s_t)}, σ²)`` wrapped on ``[0, 2π)``,
        ``s_{t+1} = simulator(s_t, a_t)``.

        Parameters
        ----------
        rng_key
            A JAX PRNG key; the same key gives the same demonstrations.
        num_trajectories, length
            Default: the configuration's ``num_trajectories`` and ``length``.

        Returns
        -------
        Demonstrations
            ``states`` int64 and ``actions`` float64, shape (N, L).
        """
        cfg = self.config
        num = cfg.num_trajectories if num_trajectories is None else num_trajectories
        length = cfg.length if length is None else length
        check_int("num_trajectories", num, 1)
        check_int("length", length, 1)
        rng = rng_from_key(rng_key)
        space = self.problem.action_space
        states = np.empty((num, length), dtype=np.int64)
        actions = np.empty((num, length), dtype=float)
        s = rng.integers(0, self.num_states, size=num)
        for t in range(length):
            a = space.sample(rng, self.means[self.expert_policy[s]], cfg.sigma)
            states[:, t], actions[:, t] = s, a
            s = self.simulator(s, a, rng)
        return Demonstrations(states, actions)

    def __repr__(self) -> str:
        cfg = self.config
        return (
            f"ThesisWorld(n={cfg.n}, colour1={cfg.num_colour1}, colour2={cfg.num_colour2}, "
            f"K={cfg.num_candidates}, transition={cfg.transition!r}, seed={self.seed})"
        )


def _place(cfg: ThesisConfig, rng: np.random.Generator) -> np.ndarray:
    cells = rng.choice(cfg.n**2, size=cfg.num_objects, replace=False)
    colours = np.repeat([1, 2, 3], [cfg.num_colour1, cfg.num_colour2, cfg.num_distractors])
    return make_objects([(c % cfg.n, c // cfg.n, k) for c, k in zip(cells, colours)])


def _exact_tensor(cfg: ThesisConfig) -> np.ndarray:
    s_count = cfg.n**2
    means = ActionSpace.angle().grid(cfg.num_candidates)
    p = sector_probabilities(means, cfg.sigma, move_prob=cfg.move_prob, move_rule=cfg.move_rule)
    states = np.arange(s_count)
    t = np.zeros((s_count, cfg.num_candidates, s_count))
    ks = np.arange(cfg.num_candidates)
    for j, (dx, dy) in enumerate(DIRECTIONS):
        nxt = clamp_step(cfg.n, states, dx, dy)
        t[states[:, None], ks[None, :], nxt[:, None]] += p[None, :, j]
    return t


def thesis(
    setting: int | None = None,
    *,
    n: int | None = None,
    num_colour1: int | None = None,
    num_colour2: int | None = None,
    num_distractors: int | None = None,
    num_trajectories: int | None = None,
    length: int | None = None,
    num_candidates: int = 16,
    sigma: float = 0.1,
    gamma: float = 0.9,
    move_prob: float = 0.9,
    metric: str = "euclidean",
    move_rule: str = "nearest_cell",
    transition: str = "exact",
    num_samples: int = 1000,
    objects=None,
    seed: int = 0,
) -> ThesisWorld:
    """Build a thesis Object-World instance.

    Parameters
    ----------
    setting
        1..5: a row of :data:`SETTINGS` fills ``n``, the object counts and the demonstration
        sizes not given explicitly. With neither ``setting`` nor ``n``, setting 1 is used;
        with ``n`` alone the defaults are 1 / 1 objects and ``2n`` trajectories (the
        settings' own ratio) of length 4.
    n, num_colour1, num_colour2, num_distractors, num_trajectories, length, num_candidates,
    sigma, gamma, move_prob, metric, move_rule, transition, num_samples
        See :class:`ThesisConfig`.
    objects
        A hand-built placement (rows ``(x, y, outer)``, see
        :func:`birl.domains.objectworld.make_objects`) instead of a random one; the object
        counts are then read from it (explicit counts must agree).
    seed
        Seeds the placement and the Monte Carlo transition model (``numpy.random.SeedSequence``).

    Returns
    -------
    ThesisWorld

    Examples
    --------
    >>> import jax
    >>> world = thesis(setting=2, seed=0)
    >>> world.problem.num_states, world.problem.num_actions, len(world.objects)
    (25, 16, 3)
    >>> world.demonstrations(jax.random.key(0)).shape
    (10, 4)
    """
    if setting is not None and setting not in SETTINGS:
        raise ValueError(f"setting must be one of {sorted(SETTINGS)}; got {setting!r}")
    if setting is None and n is not None:
        base = ThesisSetting(n, 1, 1, 2 * n if isinstance(n, int) and n > 0 else 1, 4)
    else:
        base = SETTINGS[1 if setting is None else setting]
    placed = None
    if objects is not None:
        placed = make_objects(objects)
        counts = [int(np.sum(placed["outer"] == c)) for c in (1, 2, 3)]
        given = {"num_colour1": num_colour1, "num_colour2": num_colour2}
        given["num_distractors"] = num_distractors
        for (name, value), got in zip(given.items(), counts):
            if value is not None and value != got:
                raise ValueError(
                    f"{name}={value} disagrees with the given objects, which hold {got}"
                )
        num_colour1, num_colour2, num_distractors = counts
    cfg = ThesisConfig(
        n=base.n if n is None else n,
        num_colour1=base.num_colour1 if num_colour1 is None else num_colour1,
        num_colour2=base.num_colour2 if num_colour2 is None else num_colour2,
        num_distractors=0 if num_distractors is None else num_distractors,
        num_trajectories=base.num_trajectories if num_trajectories is None else num_trajectories,
        length=base.length if length is None else length,
        num_candidates=num_candidates,
        sigma=sigma,
        gamma=gamma,
        move_prob=move_prob,
        metric=metric,
        move_rule=move_rule,
        transition=transition,
        num_samples=num_samples,
        setting=setting,
    )
    return build_thesis(cfg, seed=seed, objects=placed)


def build_thesis(cfg: ThesisConfig, *, seed: int = 0, objects=None) -> ThesisWorld:
    """Build a :class:`ThesisWorld` from a configuration (see :func:`thesis`).

    ``objects``: a hand-built placement, or ``None`` for a random one drawn from ``seed``.
    """
    if not isinstance(cfg, ThesisConfig):
        raise TypeError(f"cfg must be a ThesisConfig; got {type(cfg).__name__}")
    check_int("seed", seed, 0)
    place_seq, mc_seq = np.random.SeedSequence(int(seed)).spawn(2)
    if objects is None:
        objects = _place(cfg, np.random.default_rng(place_seq))
    else:
        objects = make_objects(objects)
        check_objects(objects, cfg.n, max_colour=3)
        counts = tuple(int(np.sum(objects["outer"] == c)) for c in (1, 2, 3))
        if counts != (cfg.num_colour1, cfg.num_colour2, cfg.num_distractors):
            raise ValueError(
                f"the objects hold {counts} objects of colours (1, 2, 3); the configuration "
                f"expects {(cfg.num_colour1, cfg.num_colour2, cfg.num_distractors)}"
            )
    n = cfg.n
    colours = list(range(1, cfg.num_colours + 1))
    dist = nearest_distance(n, objects, colours, metric=cfg.metric)
    reward = thesis_reward(dist[:, 0], dist[:, 1])
    feat_dist = nearest_distance(n, objects, colours, metric="euclidean", absent=math.sqrt(2) * n)
    s = np.arange(n * n)
    features = np.column_stack([feat_dist, (s % n) / (n - 1), (s // n) / (n - 1)])
    names = tuple(f"distance_colour{c}" for c in colours) + ("x", "y")

    exact = _exact_tensor(cfg)
    policy, value, _ = solve_policy(exact, reward, cfg.gamma)
    space = ActionSpace.angle()
    means = space.grid(cfg.num_candidates)
    info = {"domain": "objectworld-thesis", "seed": int(seed), **asdict(cfg)}
    mc = None
    if cfg.transition == "exact":
        problem = Problem.continuous(
            exact,
            action_space=space,
            means=means,
            sigma=cfg.sigma,
            gamma=cfg.gamma,
            features=features,
            info=info,
        )
    else:
        mc = MonteCarloTransitionModel(
            functools.partial(simulate, cfg),
            n * n,
            space,
            cfg.sigma,
            samples_per_candidate=cfg.num_samples,
            rng=np.random.default_rng(mc_seq),
        )
        mc.add(means)
        problem = mc.problem(cfg.gamma, features=features, info=info)
    return ThesisWorld(
        config=cfg,
        seed=int(seed),
        objects=_readonly(objects),
        true_reward=_readonly(reward),
        features=_readonly(features),
        feature_names=names,
        exact_transition=_readonly(exact),
        problem=problem,
        expert_policy=_readonly(policy),
        expert_value=_readonly(value),
        monte_carlo=mc,
    )
