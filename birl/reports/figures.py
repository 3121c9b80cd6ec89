"""Figures: MCMC trace plots and grid-world reward maps (thesis Figs 6.1–6.5).

Figures are built with ``matplotlib.figure.Figure`` directly (no ``pyplot``, no global
state, no display needed); save them with ``fig.savefig`` or the ``path=`` argument.

Grid convention: ``n × n`` cells, state ``s = y·n + x``; maps are drawn with ``x`` to the
right and ``y`` up, so an angle action ``θ`` moves along ``(cos θ, sin θ)`` on the page.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np
from matplotlib.figure import Figure

from birl._validate import check_int
from birl.inference.arviz_io import posterior_reward
from birl.reports.metrics import policy_trajectory

__all__ = [
    "object_rows",
    "reward_map_figure",
    "trace_plot",
    "world_reward_map_figure",
]

_COLOURS = {1: "tab:blue", 2: "tab:red"}
_OTHER_COLOURS = ("tab:green", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:olive")


def _save(fig: Figure, path) -> Figure:
    if path is not None:
        path = os.fspath(path)
        parent = os.path.dirname(path)
        if parent:
            os.makedirs(parent, exist_ok=True)
        fig.savefig(path, dpi=120, bbox_inches="tight")
    return fig


# --------------------------------------------------------------------------- trace plots
def trace_plot(source, states: Sequence[int] | None = None, *, path=None, max_states: int = 4):
    """Reward traces of a few states (all chains overlaid) with their marginal histograms.

    Parameters
    ----------
    source : InferenceData, DataTree, MCMC, dict or array
        Posterior reward draws (see :func:`birl.reports.posterior_reward`).
    states : sequence of int, optional
        States to show; default ``max_states`` states evenly spaced over ``0..S-1``.
    path : str or PathLike, optional
        Also save the figure there (PNG by the suffix).

    Returns
    -------
    matplotlib.figure.Figure
        One row per state: the trace (draw against reward, one line per chain) and the
        histogram of each chain's draws.
    """
    draws = posterior_reward(source)
    chains, n_draws, n = draws.shape
    if states is None:
        states = np.unique(np.linspace(0, n - 1, min(int(max_states), n)).round().astype(int))
    states = [int(s) for s in states]
    bad = [s for s in states if not 0 <= s < n]
    if bad or not states:
        raise ValueError(f"states must be a non-empty list of indices in [0, {n}); got {states}")
    fig = Figure(figsize=(9.0, 1.9 * len(states) + 0.4), layout="constrained")
    axes = fig.subplots(len(states), 2, squeeze=False, width_ratios=[3, 1], sharey="row")
    step = np.arange(n_draws)
    for row, s in enumerate(states):
        ax_t, ax_h = axes[row]
        lo, hi = draws[:, :, s].min(), draws[:, :, s].max()
        bins = np.linspace(lo - 0.5, hi + 0.5, 2) if lo == hi else np.linspace(lo, hi, 31)
        for c in range(chains):
            colour = f"C{c % 10}"
            ax_t.plot(step, draws[c, :, s], lw=0.7, color=colour, label=f"chain {c}")
            ax_h.hist(
                draws[c, :, s], bins=bins, histtype="step", color=colour, orientation="horizontal"
            )
        ax_t.set_ylabel(f"R(state {s})")
        ax_h.tick_params(labelleft=False)
        if row == len(states) - 1:
            ax_t.set_xlabel("draw")
            ax_h.set_xlabel("count")
    if chains > 1:
        axes[0, 0].legend(loc="upper right", fontsize="small", ncols=min(chains, 4))
    fig.suptitle("Reward traces")
    return _save(fig, path)


# --------------------------------------------------------------------------- objects
def object_rows(objects) -> np.ndarray:
    """Objects of a grid world as an array of rows ``(x, y, outer, inner)``, shape (M, 4).

    Accepts ``None`` (no objects), an array of rows ``(x, y, outer[, inner])``, a numpy
    structured array with fields ``x``, ``y``, ``outer`` (``inner``) as Object-World has, or a
    sequence of objects with attributes ``x``, ``y``, ``outer`` (and optionally ``inner``;
    also ``outer_colour``/``outer_color``, ``inner_colour``/``inner_color``), or of
    mappings with those keys. A missing inner colour is stored as -1.
    """
    if objects is None:
        return np.zeros((0, 4), dtype=int)
    if isinstance(objects, np.ndarray) and objects.dtype.names:
        names = objects.dtype.names
        missing = [f for f in ("x", "y", "outer") if f not in names]
        if missing:
            raise ValueError(f"structured objects need fields x, y, outer; missing {missing}")
        inner = objects["inner"] if "inner" in names else np.full(len(objects), -1)
        return np.column_stack([objects["x"], objects["y"], objects["outer"], inner]).astype(int)
    if isinstance(objects, np.ndarray):
        arr = np.asarray(objects)
        if arr.size == 0:
            return np.zeros((0, 4), dtype=int)
        if arr.ndim != 2 or arr.shape[1] < 3:
            raise ValueError(
                f"objects as an array must have rows (x, y, outer[, inner]); got shape {arr.shape}"
            )
        rows = arr[:, :4].astype(int)
        if rows.shape[1] == 3:
            rows = np.column_stack([rows, np.full(len(rows), -1)])
        return rows

    def field(obj, *names, default=None):
        for name in names:
            if isinstance(obj, dict) and name in obj:
                return obj[name]
            if hasattr(obj, name):
                return getattr(obj, name)
        if default is not None:
            return default
        raise ValueError(
            f"object {obj!r} has none of the fields {names}; expected x, y, outer[, inner]"
        )

    rows = []
    for obj in objects:
        if isinstance(obj, tuple | list | np.ndarray) and not hasattr(obj, "_fields"):
            vals = list(obj) + [-1] * (4 - len(obj))
            if len(obj) < 3:
                raise ValueError(f"object row {obj!r} needs (x, y, outer[, inner])")
            rows.append([int(v) for v in vals[:4]])
            continue
        rows.append(
            [
                int(field(obj, "x")),
                int(field(obj, "y")),
                int(field(obj, "outer", "outer_colour", "outer_color")),
                int(field(obj, "inner", "inner_colour", "inner_color", default=-1)),
            ]
        )
    return np.asarray(rows, dtype=int).reshape(-1, 4)


def _colour(c: int) -> str:
    return _COLOURS.get(int(c), _OTHER_COLOURS[int(c) % len(_OTHER_COLOURS)])


def _draw_objects(ax, rows: np.ndarray) -> None:
    for x, y, outer, inner in rows:
        ax.scatter(
            [x], [y], s=260, facecolors="none", edgecolors=_colour(outer), linewidths=2.5, zorder=4
        )
        if inner >= 0:
            ax.scatter([x], [y], s=60, color=_colour(inner), zorder=5)


# --------------------------------------------------------------------------- reward maps
def _grid(n: int, values: np.ndarray) -> np.ndarray:
    return np.asarray(values, dtype=float).reshape(n, n)  # [y, x]


def _xy(n: int, states) -> tuple[np.ndarray, np.ndarray]:
    s = np.asarray(states, dtype=int)
    return s % n, s // n


def _heat(fig, ax, n, values, title, cmap="viridis", vmin=None, vmax=None, label="reward"):
    im = ax.imshow(
        _grid(n, values),
        origin="lower",
        cmap=cmap,
        vmin=vmin,
        vmax=vmax,
        extent=(-0.5, n - 0.5, -0.5, n - 0.5),
        interpolation="nearest",
    )
    ax.set_title(title)
    _grid_ticks(ax, n)
    bar = fig.colorbar(im, ax=ax, shrink=0.85)
    bar.set_label(label)
    return im


def _grid_ticks(ax, n):
    step = max(1, int(np.ceil(n / 10)))
    ax.set_xticks(range(0, n, step))
    ax.set_yticks(range(0, n, step))
    ax.set_xlabel("x")
    ax.set_ylabel("y", rotation=0, labelpad=8)


def _blank_grid(ax, n, title):
    ax.set_xlim(-0.5, n - 0.5)
    ax.set_ylim(-0.5, n - 0.5)
    ax.set_aspect("equal")
    ax.set_xticks(np.arange(-0.5, n, 1.0), minor=True)
    ax.set_yticks(np.arange(-0.5, n, 1.0), minor=True)
    ax.grid(which="minor", color="0.8", lw=0.6)
    _grid_ticks(ax, n)
    ax.set_title(title)


def _draw_path(ax, n, states, colour, start_marker=True, bold=False):
    x, y = _xy(n, states)
    if len(x) > 1:
        ax.quiver(
            x[:-1],
            y[:-1],
            np.diff(x),
            np.diff(y),
            angles="xy",
            scale_units="xy",
            scale=1,
            color=colour,
            width=0.022 if bold else 0.008,
            edgecolor="black" if bold else colour,
            linewidth=1.0 if bold else 0.0,
            alpha=1.0 if bold else 0.8,
            zorder=6,
        )
    if start_marker:
        ax.scatter(x[:1], y[:1], marker="s", s=90 if bold else 40, color=colour,
                   edgecolors="black" if bold else colour, zorder=7)  # fmt: skip
    if bold and len(x) > 1:
        ax.scatter(x[-1:], y[-1:], marker="*", s=220, color=colour, edgecolors="black", zorder=7)


def _demo_arrays(demos):
    if demos is None:
        return None, None
    if hasattr(demos, "states") and hasattr(demos, "actions"):
        s, a = np.asarray(demos.states), np.asarray(demos.actions)
    else:
        s, a = (np.asarray(v) for v in demos)
    if s.ndim == 1:
        s, a = s[None], a[None]
    return s, a


def reward_map_figure(
    n: int,
    true_reward,
    reward_samples,
    *,
    demos=None,
    objects=None,
    trajectory=None,
    problem=None,
    start: int | None = None,
    length: int | None = None,
    rng: np.random.Generator | None = None,
    simulator=None,
    angle_actions: bool | None = None,
    path=None,
    title: str | None = None,
) -> Figure:
    """Reward-map figure of a grid world (thesis Figs 6.1–6.5).

    Panels, at most three a row: the demonstrations on the grid (each trajectory's path, a
    square at its start; arrows of the action direction for an angle action), the true
    reward and the learned reward (posterior mean) on one colour scale, with the objects
    marked, the posterior standard deviation, and a trajectory of the learned policy (white
    arrows, a square at the start and a star at the end) on the learned reward. The
    demonstrations and the trajectory are drawn only when their data are given.

    Parameters
    ----------
    n : int
        Grid side; ``S = n²`` and state ``s = y·n + x``.
    true_reward : array_like, shape (S,)
    reward_samples : array_like (draws, S) or (chain, draw, S), or an ArviZ object / MCMC
    demos : Demonstrations or (states, actions), optional
        States of shape (N, L) (or (M,)); actions real angles or discrete indices.
    objects : optional
        Anything :func:`object_rows` reads: outer colour as a ring, inner as a dot.
    trajectory : array_like of int or Trajectory, optional
        States of a learned-policy rollout. If absent and ``problem`` and ``rng`` are given,
        one is rolled out by :func:`birl.reports.policy_trajectory` from ``start`` (default:
        the first demonstration's start, else state 0) for ``length`` steps (default ``2n``)
        under the posterior-mean reward, through ``simulator`` when given.
    angle_actions : bool, optional
        Draw demonstration actions as direction arrows (default: when ``problem`` is
        continuous, or when the actions are not integers).
    path : str or PathLike, optional
        Also save the figure there.

    Returns
    -------
    matplotlib.figure.Figure
    """
    n = check_int("grid side n", n)
    size = n * n
    r_true = np.asarray(true_reward, dtype=float)
    if r_true.shape != (size,):
        raise ValueError(f"true_reward must have shape (n²,) = ({size},); got {r_true.shape}")
    draws = posterior_reward(reward_samples)
    if draws.shape[-1] != size:
        raise ValueError(
            f"reward_samples must hold draws of shape (..., n²) = (..., {size}); got {draws.shape}"
        )
    draws = draws.reshape(-1, size)
    mean, sd = draws.mean(axis=0), draws.std(axis=0)
    rows = object_rows(objects)
    d_states, d_actions = _demo_arrays(demos)
    if d_states is not None and (d_states.min() < 0 or d_states.max() >= size):
        raise ValueError(f"demonstration states must lie in [0, {size}); got {d_states.max()}")

    traj_states = None
    if trajectory is not None:
        traj_states = np.asarray(getattr(trajectory, "states", trajectory), dtype=int)
    elif problem is not None and rng is not None:
        if start is None:
            start = int(d_states[0, 0]) if d_states is not None else 0
        steps = 2 * n if length is None else int(length)
        traj_states = policy_trajectory(
            problem, mean, int(start), steps, rng, simulator=simulator
        ).states
    if traj_states is not None and (traj_states.min() < 0 or traj_states.max() >= size):
        raise ValueError(f"trajectory states must lie in [0, {size}); got {traj_states}")

    panels = (["demos"] if d_states is not None else []) + ["true", "mean", "sd"]
    panels += ["traj"] if traj_states is not None else []
    # At most three panels a row, so that each keeps a readable size on a page.
    ncols = min(3, len(panels))
    nrows = -(-len(panels) // ncols)
    fig = Figure(figsize=(3.9 * ncols, 3.5 * nrows + (0.3 if title else 0.0)), layout="constrained")
    grid = fig.subplots(nrows, ncols, squeeze=False).ravel()
    for extra in grid[len(panels) :]:
        fig.delaxes(extra)
    axes = grid[: len(panels)]
    vmin, vmax = min(r_true.min(), mean.min()), max(r_true.max(), mean.max())
    letter = iter("abcdefg")
    for ax, kind in zip(axes, panels):
        if kind == "demos":
            _blank_grid(ax, n, f"({next(letter)}) demonstrations")
            use_angles = angle_actions
            if use_angles is None:
                use_angles = bool(problem is not None and problem.is_continuous) or not (
                    np.issubdtype(np.asarray(d_actions).dtype, np.integer)
                )
            for i, traj in enumerate(d_states):
                _draw_path(ax, n, traj, f"C{i % 10}")
            if use_angles:
                x, y = _xy(n, d_states.ravel())
                theta = np.asarray(d_actions, dtype=float).ravel()
                ax.quiver(
                    x,
                    y,
                    0.4 * np.cos(theta),
                    0.4 * np.sin(theta),
                    angles="xy",
                    scale_units="xy",
                    scale=1,
                    color="k",
                    width=0.006,
                    zorder=8,
                )
            _draw_objects(ax, rows)
        elif kind == "true":
            _heat(fig, ax, n, r_true, f"({next(letter)}) true reward", vmin=vmin, vmax=vmax)
            _draw_objects(ax, rows)
        elif kind == "mean":
            _heat(fig, ax, n, mean, f"({next(letter)}) learned reward (mean)", vmin=vmin, vmax=vmax)
            _draw_objects(ax, rows)
        elif kind == "sd":
            _heat(fig, ax, n, sd, f"({next(letter)}) posterior std", cmap="magma",
                  label="sd of the reward")  # fmt: skip
        else:
            _heat(fig, ax, n, mean, f"({next(letter)}) learned policy", vmin=vmin, vmax=vmax,
                  label="learned reward")  # fmt: skip
            _draw_path(ax, n, traj_states, "white", bold=True)
            _draw_objects(ax, rows)
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def world_reward_map_figure(
    world,
    reward_samples,
    *,
    demos=None,
    trajectory=None,
    start: int | None = None,
    length: int | None = None,
    rng: np.random.Generator | None = None,
    path=None,
    title: str | None = None,
) -> Figure:
    """:func:`reward_map_figure` of an Object-World (``birl.domains.objectworld``).

    Reads ``world.n``, ``world.true_reward``, ``world.objects`` and ``world.problem``; the
    learned-policy rollout of a continuous (thesis) world goes through
    ``world.simulator``, that of a discrete (Levine) world through the transition tensor.
    """
    for name in ("n", "true_reward", "problem"):
        if not hasattr(world, name):
            raise TypeError(
                f"world must be an Object-World with attributes n, true_reward, objects and "
                f"problem; {type(world).__name__} has no {name!r}"
            )
    problem = world.problem
    simulator = getattr(world, "simulator", None) if problem.is_continuous else None
    return reward_map_figure(
        int(world.n),
        np.asarray(world.true_reward),
        reward_samples,
        demos=demos,
        objects=getattr(world, "objects", None),
        trajectory=trajectory,
        problem=problem,
        start=start,
        length=length,
        rng=rng,
        simulator=simulator,
        path=path,
        title=title,
    )
