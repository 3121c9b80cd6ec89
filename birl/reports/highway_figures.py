"""Highway and car-following figures (thesis Figs 6.11–6.28).

* :func:`highway_reward_map` — the learned reward of the 625-state merge problem as a 25×25
  map (row ``s // 25 = 5·vab + dab``, column ``s % 25 = 5·vac + dac``), posterior mean beside
  its standard deviation, demonstrated states marked;
* :func:`reward_grid_figure` — the same for any reward laid out on a ``rows × cols`` grid
  (the car-following states);
* :func:`abc_trajectory_figure` — y-coordinates of A (real and learned), B and C over time;
* :func:`a_position_figure` — A's y-coordinate over time, real against each method, and the
  error of each;
* :func:`spacing_figure` — real against simulated spacing (and speed) for a few pairs.

Figures are ``matplotlib.figure.Figure`` objects (no ``pyplot``); ``path=`` also saves a PNG.
The functions take plain arrays, so this module needs nothing from ``birl.domains``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from matplotlib.figure import Figure

from birl.reports.figures import _save

__all__ = [
    "a_position_figure",
    "abc_trajectory_figure",
    "highway_reward_map",
    "reward_grid_figure",
    "spacing_figure",
]

_METHOD_STYLE = {
    "real": dict(color="black", lw=2.0),
    "BIRL": dict(color="tab:red", lw=1.6),
    "BIRL (Boltzmann mean)": dict(color="tab:red", lw=1.6),
    "BIRL (optimal candidate)": dict(color="darkred", ls="--", lw=1.3),
    "constant speed": dict(color="tab:gray", ls="--", lw=1.2),
    "behaviour cloning": dict(color="tab:green", ls="-.", lw=1.2),
}


def _style(name: str) -> dict:
    if name in _METHOD_STYLE:
        return _METHOD_STYLE[name]
    if name.startswith("IDM"):
        return dict(color="tab:blue", ls=":", lw=1.6)
    return {}


def _grid_panel(fig, ax, values, title, cmap, block, vmin=None, vmax=None, label="reward"):
    rows, cols = values.shape
    im = ax.imshow(values, origin="lower", cmap=cmap, vmin=vmin, vmax=vmax, aspect="auto",
                   interpolation="nearest")  # fmt: skip
    row_block, col_block = block if isinstance(block, tuple) else (block, block)
    ax.set_xticks(range(0, cols, col_block or max(1, cols // 5)))
    ax.set_yticks(range(0, rows, row_block or max(1, rows // 5)))
    for b in range(col_block, cols, col_block) if col_block else ():
        ax.axvline(b - 0.5, color="white", lw=0.8)
    for b in range(row_block, rows, row_block) if row_block else ():
        ax.axhline(b - 0.5, color="white", lw=0.8)
    ax.set_title(title, fontsize=10)
    bar = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
    bar.set_label(label)


def reward_grid_figure(
    reward,
    *,
    shape: tuple[int, int],
    row_label: str,
    col_label: str,
    std=None,
    marked_states=None,
    block: int | tuple | None = None,
    title: str | None = None,
    path=None,
) -> Figure:
    """A state reward laid out row-major on a ``rows × cols`` grid (state ``s`` at
    row ``s // cols``, column ``s % cols``), with its posterior std beside it (below it when
    the two would not fit a page side by side) if given.

    Parameters
    ----------
    reward : array (S,), S = rows·cols
    shape : (rows, cols)
    row_label, col_label : str
        What a row and a column index.
    std : array (S,), optional
    marked_states : int array, optional
        States to mark with a dot (e.g. the demonstrated ones).
    block : int or (int or None, int or None), optional
        Draw separating lines every ``block`` rows and columns (or ``(rows, cols)``).
    """
    reward = np.asarray(reward, dtype=float).reshape(-1)
    rows, cols = (int(x) for x in shape)
    if reward.size != rows * cols:
        raise ValueError(f"reward has {reward.size} states; shape {shape} needs {rows * cols}")
    panels = [(reward, "posterior mean reward", "viridis", "reward")]
    if std is not None:
        std = np.asarray(std, dtype=float).reshape(-1)
        if std.shape != reward.shape:
            raise ValueError(f"std must have shape {reward.shape}; got {std.shape}")
        panels.append((std, "posterior std", "magma", "sd of the reward"))
    width = min(9.0, max(4.0, 0.22 * cols)) + 1.2
    height = min(6.0, max(2.6, 0.22 * rows)) + 1.4
    # Side by side while the figure fits a page (about 12 in); else one panel a row.
    stacked = width * len(panels) > 12.5
    nrows, ncols = (len(panels), 1) if stacked else (1, len(panels))
    fig = Figure(figsize=(width * ncols, height * nrows))
    axes = fig.subplots(nrows, ncols, squeeze=False).ravel()
    for ax, (v, name, cmap, label) in zip(axes, panels):
        _grid_panel(fig, ax, v.reshape(rows, cols), name, cmap, block, label=label)
        ax.set_xlabel(col_label)
        ax.set_ylabel(row_label)
        if marked_states is not None and len(marked_states):
            s = np.unique(np.asarray(marked_states, dtype=np.int64))
            ax.plot(
                s % cols, s // cols, "o", ms=3, mfc="none", mec="red", mew=0.8, label="demonstrated"
            )
    if marked_states is not None and len(marked_states):
        axes[0].legend(loc="upper left", bbox_to_anchor=(0.0, -0.12), fontsize=7, frameon=False)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def highway_reward_map(reward, *, std=None, demo_states=None, title=None, path=None) -> Figure:
    """The merge problem's reward as the thesis's 25×25 map (5×5 blocks of 5×5 cells).

    Row ``5·vab + dab`` (V_AB bin, then D_AB bin inside the block), column
    ``5·vac + dac`` (V_AC bin, then D_AC bin), i.e. ``reward.reshape(25, 25)`` of the state
    index ``125·vab + 25·dab + 5·vac + dac``.
    """
    return reward_grid_figure(
        reward,
        shape=(25, 25),
        row_label="5·bin(V_AB) + bin(D_AB)",
        col_label="5·bin(V_AC) + bin(D_AC)",
        std=std,
        marked_states=demo_states,
        block=5,
        title=title,
        path=path,
    )


def abc_trajectory_figure(
    t,
    *,
    y_a,
    y_b,
    y_c,
    y_a_learned=None,
    lane_b=None,
    merge_lane=6,
    units: str = "ft",
    title=None,
    path=None,
) -> Figure:
    """Y-coordinates of A (real, and driven by the learned policy), B and C over time.

    ``lane_b`` (n,), if given, draws B's ramp part dotted and its merge-lane part solid.
    """
    t = np.asarray(t, dtype=float)
    fig = Figure(figsize=(7.5, 4.2))
    ax = fig.subplots()
    ax.plot(t, y_c, color="tab:purple", lw=1.4, label="C (leader)")
    if lane_b is None:
        ax.plot(t, y_b, color="tab:orange", lw=1.4, label="B (merging)")
    else:
        on = np.asarray(lane_b) == merge_lane
        ax.plot(
            t, np.where(on, np.nan, y_b), color="tab:orange", ls=":", lw=1.4, label="B on the ramp"
        )
        ax.plot(t, np.where(on, y_b, np.nan), color="tab:orange", lw=1.4, label="B merged")
    ax.plot(t, y_a, label="A real", **_METHOD_STYLE["real"])
    if y_a_learned is not None:
        ax.plot(t, y_a_learned, label="A learned (BIRL)", **_METHOD_STYLE["BIRL"])
    ax.set_xlabel("time from B's merge (s)")
    ax.set_ylabel(f"local y ({units})")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return _save(fig, path)


def a_position_figure(
    t, y_real, y_methods: Mapping[str, np.ndarray], *, units: str = "ft", title=None, path=None
) -> Figure:
    """A's y over time, real against each method (top), and ``y_method − y_real`` (bottom)."""
    t, y_real = np.asarray(t, float), np.asarray(y_real, float)
    fig = Figure(figsize=(7.5, 6.0))
    top, bottom = fig.subplots(2, 1, sharex=True, gridspec_kw=dict(height_ratios=(2, 1)))
    top.plot(t, y_real, label="real", **_METHOD_STYLE["real"])
    for name, y in y_methods.items():
        y = np.asarray(y, float)
        if y.shape != y_real.shape:
            raise ValueError(f"{name}: y has shape {y.shape}; expected {y_real.shape}")
        top.plot(t, y, label=name, **_style(name))
        bottom.plot(t, y - y_real, label=name, **_style(name))
    bottom.axhline(0.0, color="black", lw=0.8)
    top.set_ylabel(f"A's local y ({units})")
    bottom.set_ylabel(f"error ({units})")
    bottom.set_xlabel("time from B's merge (s)")
    top.legend(fontsize=8)
    for ax in (top, bottom):
        ax.grid(alpha=0.3)
    if title:
        top.set_title(title)
    fig.tight_layout()
    return _save(fig, path)


def spacing_figure(
    panels: Sequence[Mapping],
    *,
    units: str = "m",
    speed: bool = True,
    unscaled: Sequence[str] = ("constant speed",),
    title=None,
    path=None,
) -> Figure:
    """Real against simulated spacing (and speed) for a few pairs, one column per pair.

    Parameters
    ----------
    panels : sequence of mappings
        Each with ``id`` (str), ``t`` (n,), ``gap_real`` (n,), ``gaps`` (method → (n,)) and,
        when ``speed``, ``v_real`` (n,) and ``speeds`` (method → (n,)).
    unscaled : sequence of str
        Methods drawn but left out of the axis limits (constant speed drifts far off).
    """
    if not panels:
        raise ValueError("spacing_figure needs at least one panel; got none")
    rows = 2 if speed else 1
    fig = Figure(figsize=(4.2 * len(panels), 3.2 * rows))
    axes = fig.subplots(rows, len(panels), squeeze=False, sharex="col")
    for j, p in enumerate(panels):
        t = np.asarray(p["t"], float)
        pairs = [("gap_real", "gaps", f"spacing (net gap, {units})")]
        if speed:
            pairs.append(("v_real", "speeds", f"follower speed ({units}/s)"))
        for i, (real, sims, label) in enumerate(pairs):
            ax = axes[i, j]
            ax.plot(t, p[real], label="real", **_METHOD_STYLE["real"])
            shown = [np.asarray(p[real], float)]
            for name, x in p[sims].items():
                ax.plot(t, x, label=name, **_style(name))
                if name not in unscaled:
                    shown.append(np.asarray(x, float))
            lo, hi = np.nanmin(np.concatenate(shown)), np.nanmax(np.concatenate(shown))
            pad = 0.08 * (hi - lo) + 1e-6
            ax.set_ylim(lo - pad, hi + pad)
            ax.set_ylabel(label if j == 0 else "")
            ax.grid(alpha=0.3)
        axes[0, j].set_title(f"pair {p['id']}", fontsize=10)
        axes[-1, j].set_xlabel("time (s)")
    axes[0, 0].legend(fontsize=7)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)
