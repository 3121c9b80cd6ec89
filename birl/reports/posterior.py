"""Posterior uncertainty of the reward: a per-state table and maps of its spread.

* :func:`state_summary` — per state the posterior mean, standard deviation, the bounds of
  the highest-density interval (HDI, ArviZ's ``az.hdi``), the rank-normalised split R-hat
  and the bulk ESS (ArviZ's ``az.rhat``/``az.ess``, Vehtari et al. 2021), one row per state,
  with the column names of ``az.summary``;
* :func:`worst_states` — the rows with the highest R-hat (then the lowest ESS), for pages
  where a table of every state would be too long;
* :func:`uncertainty_map_figure` — the posterior standard deviation, the HDI's lower and
  upper bounds and its width on an ``n × n`` grid world.

The ArviZ calls go through :mod:`birl.inference.arviz_io`, which speaks to ArviZ 0.x and 1.x.
"""

from __future__ import annotations

import warnings

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from birl._validate import check_int
from birl.inference.arviz_io import _arviz, get_group
from birl.reports.diagnostics import _as_idata
from birl.reports.figures import _draw_objects, _heat, _save, object_rows

__all__ = [
    "hdi_columns",
    "state_summary",
    "state_table_blocks",
    "uncertainty_map_figure",
    "worst_states",
]


def _check_prob(hdi_prob) -> float:
    try:
        prob = float(hdi_prob)
    except (TypeError, ValueError):
        prob = float("nan")
    if not 0.0 < prob < 1.0:
        raise ValueError(f"hdi_prob must be a probability in (0, 1); got {hdi_prob!r}")
    return prob


def hdi_columns(hdi_prob: float = 0.9) -> tuple[str, str]:
    """The names ``az.summary`` gives the HDI bounds, e.g. ``("hdi_5%", "hdi_95%")``."""
    prob = _check_prob(hdi_prob)
    return f"hdi_{100 * (1 - prob) / 2:g}%", f"hdi_{100 * (1 + prob) / 2:g}%"


def state_summary(source, *, var_name: str = "reward", hdi_prob: float = 0.9) -> pd.DataFrame:
    """Posterior summary of every state of the reward, computed with ArviZ.

    Parameters
    ----------
    source : InferenceData, DataTree, numpyro.infer.MCMC, dict or array
        Anything :func:`birl.reports.to_inference_data` converts; the variable has dims
        (chain, draw, state).
    var_name : str
        The posterior variable.
    hdi_prob : float
        Probability of the highest-density interval (0.9: the 90% HDI, bounds named
        ``hdi_5%`` and ``hdi_95%``).

    Returns
    -------
    pandas.DataFrame
        Columns ``state``, ``mean``, ``sd`` (over all chains and draws, ``ddof=1`` as
        ``az.summary``), the two HDI bounds (:func:`hdi_columns`), ``r_hat`` and
        ``ess_bulk``; one row per state, in state order. A state whose draws never change
        has R-hat NaN.

    Examples
    --------
    >>> import numpy as np
    >>> draws = np.random.default_rng(0).normal(size=(2, 400, 3))
    >>> table = state_summary({"reward": draws})
    >>> list(table.columns)
    ['state', 'mean', 'sd', 'hdi_5%', 'hdi_95%', 'r_hat', 'ess_bulk']
    >>> bool((table["hdi_5%"] < table["mean"]).all() and (table["mean"] < table["hdi_95%"]).all())
    True
    """
    lo_name, hi_name = hdi_columns(hdi_prob)
    idata = _as_idata(source)
    post = get_group(idata, "posterior")
    if post is None or var_name not in post:
        have = [] if post is None else sorted(map(str, post.data_vars))
        raise ValueError(f"the run has no posterior variable {var_name!r}; it has {have}")
    ds = post[[var_name]]
    da = ds[var_name]
    extra = [d for d in da.dims if d not in ("chain", "draw")]
    if len(extra) != 1:
        raise ValueError(
            f"posterior variable {var_name!r} must have dims (chain, draw, state); got {da.dims}"
        )
    draws = np.asarray(da.transpose("chain", "draw", extra[0]).values, dtype=float)
    az = _arviz()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        lower, upper = az.hdi(ds, float(hdi_prob))
        rhat = np.asarray(az.rhat(ds)[var_name].values, dtype=float)
        ess = np.asarray(az.ess(ds, method="bulk")[var_name].values, dtype=float)
    flat = draws.reshape(-1, draws.shape[-1])
    return pd.DataFrame(
        {
            "state": np.arange(draws.shape[-1]),
            "mean": flat.mean(axis=0),
            "sd": flat.std(axis=0, ddof=1) if flat.shape[0] > 1 else np.zeros(flat.shape[1]),
            lo_name: np.asarray(lower[var_name].values, dtype=float),
            hi_name: np.asarray(upper[var_name].values, dtype=float),
            "r_hat": rhat,
            "ess_bulk": ess,
        }
    )


def worst_states(summary: pd.DataFrame, k: int = 10) -> pd.DataFrame:
    """The ``k`` rows of a :func:`state_summary` with the highest R-hat, then lowest bulk ESS.

    States with R-hat NaN (draws that never change) come last.
    """
    missing = [c for c in ("state", "r_hat", "ess_bulk") if c not in summary.columns]
    if missing:
        raise ValueError(
            f"worst_states expects a state_summary table; missing columns {missing}, "
            f"got {list(summary.columns)}"
        )
    check_int("k", k)
    order = summary.sort_values(["r_hat", "ess_bulk"], ascending=[False, True], na_position="last")
    return order.head(int(k)).reset_index(drop=True)


def state_table_blocks(
    summary: pd.DataFrame,
    *,
    full_csv: str | None = None,
    max_rows: int = 25,
    name: str = "posterior-states",
) -> list:
    """Report blocks of a :func:`state_summary`: the table of every state when it has at most
    ``max_rows`` rows, else the ``max_rows`` worst states (:func:`worst_states`).

    ``full_csv`` names the file (relative to the report) that holds every state, for the
    caption; write it yourself (``summary.to_csv(path, index=False)``).
    """
    from birl.reports.html import TableBlock

    hdi = [c for c in summary.columns if str(c).startswith("hdi_")]
    if len(hdi) != 2:
        raise ValueError(
            f"state_table_blocks expects a state_summary table with two HDI columns; got "
            f"columns {list(summary.columns)}"
        )
    width = float(hdi[1][4:-1]) - float(hdi[0][4:-1])
    caption = (
        f"Posterior of each state's reward over all chains and kept draws: mean, standard "
        f"deviation, the bounds of the {width:g}% highest-density interval (ArviZ az.hdi), "
        "rank-normalised split R-hat (az.rhat) and bulk ESS (az.ess)."
    )
    shown = summary
    if len(summary) > int(max_rows):
        shown = worst_states(summary, int(max_rows))
        caption += (
            f" The {len(shown)} of {len(summary)} states with the highest R-hat (then the "
            "lowest ESS)" + (f"; every state is in {full_csv}." if full_csv else ".")
        )
    elif full_csv:
        caption += f" Also in {full_csv}."
    return [TableBlock(shown, caption=caption, name=name, index=False)]


def uncertainty_map_figure(
    n: int,
    reward_samples,
    *,
    hdi_prob: float = 0.9,
    objects=None,
    summary: pd.DataFrame | None = None,
    path=None,
    title: str | None = None,
) -> Figure:
    """Maps of the posterior spread of the reward on an ``n × n`` grid (``s = y·n + x``).

    Panels in a 2 × 2 grid: (a) the posterior standard deviation, (b) the lower and (c) the
    upper bound of the ``hdi_prob`` highest-density interval (on one colour scale), (d) the
    interval's width. Objects (``objects``, see :func:`birl.reports.object_rows`) are marked
    on (b) and (c).

    Parameters
    ----------
    n : int
        Grid side.
    reward_samples : InferenceData, DataTree, MCMC, dict or array
        Posterior draws, dims (chain, draw, state) with ``n²`` states.
    summary : pandas.DataFrame, optional
        A :func:`state_summary` of the same draws (computed when absent).
    path : str or PathLike, optional
        Also save the figure there.
    """
    n = check_int("grid side n", n)
    lo_name, hi_name = hdi_columns(hdi_prob)
    if summary is None:
        summary = state_summary(reward_samples, hdi_prob=hdi_prob)
    if len(summary) != n * n:
        raise ValueError(f"the posterior has {len(summary)} states but an {n}×{n} grid has {n * n}")
    lower, upper = summary[lo_name].to_numpy(), summary[hi_name].to_numpy()
    rows = object_rows(objects)
    pct = f"{100 * float(hdi_prob):g}%"
    fig = Figure(figsize=(7.8, 6.6), layout="constrained")
    axes = fig.subplots(2, 2).ravel()
    _heat(fig, axes[0], n, summary["sd"].to_numpy(), "(a) posterior sd", "magma",
          label="sd of the reward")  # fmt: skip
    lo, hi = float(np.min(lower)), float(np.max(upper))
    _heat(fig, axes[1], n, lower, f"(b) {pct} HDI lower bound", vmin=lo, vmax=hi, label="reward")
    _draw_objects(axes[1], rows)
    _heat(fig, axes[2], n, upper, f"(c) {pct} HDI upper bound", vmin=lo, vmax=hi, label="reward")
    _draw_objects(axes[2], rows)
    _heat(fig, axes[3], n, upper - lower, f"(d) {pct} HDI width", "magma",
          label="width (reward units)")  # fmt: skip
    if title:
        fig.suptitle(title)
    return _save(fig, path)
