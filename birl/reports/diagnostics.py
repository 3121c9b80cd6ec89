"""MCMC diagnostics of PolicyWalk runs: R-hat, ESS, acceptance and solver calls.

R-hat is ArviZ's rank-normalised split R-hat and the effective sample sizes are its bulk and
tail ESS (Vehtari et al. 2021), computed per state of the reward and summarised over the
states. The solver-call rate is the share of recorded iterations whose proposal made the
cached policy stale (a re-solve), per 1,000 iterations.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping

import numpy as np
import pandas as pd
import xarray as xr

from birl.inference.arviz_io import _arviz, _is_mcmc, get_group, to_inference_data

__all__ = ["DIAGNOSTIC_COLUMNS", "DiagnosticsTable", "diagnostics_table", "run_diagnostics"]

DIAGNOSTIC_COLUMNS = (
    "chains",
    "draws",
    "states",
    "rhat_max",
    "rhat_median",
    "ess_bulk_min",
    "ess_bulk_median",
    "ess_tail_min",
    "ess_tail_median",
    "acceptance_rate",
    "accepted_fraction",
    "solver_calls",
    "solver_calls_per_1000",
)
"""Columns of :func:`diagnostics_table`, in order."""


class DiagnosticsTable(pd.DataFrame):
    """The frame of :func:`diagnostics_table`: a ``pandas.DataFrame`` whose text form
    (``print``, ``str``, ``repr``) shows every column instead of pandas' truncated view.

    Operations on it (selection, arithmetic) return plain DataFrames.
    """

    @property
    def _constructor(self):
        return pd.DataFrame

    def __repr__(self) -> str:
        return self.to_string()


def _is_arviz(obj) -> bool:
    return isinstance(obj, xr.DataTree) or callable(getattr(obj, "groups", None))


def _as_idata(run):
    if _is_arviz(run):
        return run
    return to_inference_data(run)


def _summary(values: np.ndarray, how) -> float:
    v = np.asarray(values, dtype=float).ravel()
    v = v[np.isfinite(v)]
    return float(how(v)) if v.size else float("nan")


def run_diagnostics(run, *, var_name: str = "reward") -> dict[str, float]:
    """Diagnostics of one chain set as a dict with the keys of :data:`DIAGNOSTIC_COLUMNS`.

    Parameters
    ----------
    run : InferenceData, DataTree, numpyro.infer.MCMC, dict or array
        Anything :func:`birl.reports.to_inference_data` converts.
    var_name : str
        The posterior variable, of dims (chain, draw, state).

    Notes
    -----
    ``rhat_*`` and ``ess_*`` summarise ArviZ's per-state values over the states (states
    whose draws never change give NaN and are left out). ``acceptance_rate`` is the mean MH
    acceptance probability, ``accepted_fraction`` the share of accepted proposals,
    ``solver_calls`` the number of recorded iterations that re-solved the policy.
    """
    idata = _as_idata(run)
    post = get_group(idata, "posterior")
    if post is None or var_name not in post:
        raise ValueError(f"the run has no posterior variable {var_name!r}")
    ds = post[[var_name]]
    chains, draws = int(ds.sizes["chain"]), int(ds.sizes["draw"])
    az = _arviz()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        rhat = np.asarray(az.rhat(ds)[var_name].values)
        ess_bulk = np.asarray(az.ess(ds, method="bulk")[var_name].values)
        ess_tail = np.asarray(az.ess(ds, method="tail")[var_name].values)
    row = {
        "chains": chains,
        "draws": draws,
        "states": int(np.prod([ds.sizes[d] for d in ds[var_name].dims[2:]] or [1])),
        "rhat_max": _summary(rhat, np.max),
        "rhat_median": _summary(rhat, np.median),
        "ess_bulk_min": _summary(ess_bulk, np.min),
        "ess_bulk_median": _summary(ess_bulk, np.median),
        "ess_tail_min": _summary(ess_tail, np.min),
        "ess_tail_median": _summary(ess_tail, np.median),
        "acceptance_rate": float("nan"),
        "accepted_fraction": float("nan"),
        "solver_calls": float("nan"),
        "solver_calls_per_1000": float("nan"),
    }
    stats = get_group(idata, "sample_stats")
    if stats is not None:
        if "acceptance_rate" in stats:
            row["acceptance_rate"] = float(np.mean(stats["acceptance_rate"].values))
        if "is_accepted" in stats:
            row["accepted_fraction"] = float(np.mean(stats["is_accepted"].values))
        if "solver_called" in stats:
            calls = int(np.sum(stats["solver_called"].values))
            row["solver_calls"] = calls
            row["solver_calls_per_1000"] = 1000.0 * calls / (chains * draws)
    return row


def diagnostics_table(runs, *, var_name: str = "reward") -> pd.DataFrame:
    """Summary table of MCMC diagnostics, one row per chain set.

    Parameters
    ----------
    runs : run or Mapping[str, run]
        One run (``InferenceData``/``DataTree``, a numpyro MCMC run, a dict of posterior
        arrays) or a mapping from a label to runs, each becoming a row.
    var_name : str
        The posterior variable to diagnose.

    Returns
    -------
    pandas.DataFrame
        Index ``run`` (the labels, or ``"run"``), columns :data:`DIAGNOSTIC_COLUMNS`.
        ``print`` shows every column (:class:`DiagnosticsTable`); render it with
        :func:`birl.reports.to_markdown` or :func:`birl.reports.write_html_report`.

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> table = diagnostics_table({"a": {"reward": rng.normal(size=(2, 100, 3))}})
    >>> int(table.loc["a", "chains"]), bool(table.loc["a", "rhat_max"] < 1.1)
    (2, True)
    """
    if (
        not _is_arviz(runs)
        and isinstance(runs, Mapping)
        and runs
        and all(_is_arviz(v) or _is_mcmc(v) or isinstance(v, Mapping) for v in runs.values())
    ):
        labelled = dict(runs)
    else:
        labelled = {"run": runs}
    rows = {str(k): run_diagnostics(v, var_name=var_name) for k, v in labelled.items()}
    frame = pd.DataFrame.from_dict(rows, orient="index", columns=list(DIAGNOSTIC_COLUMNS))
    frame.index.name = "run"
    for col in ("chains", "draws", "states"):
        frame[col] = frame[col].astype(int)
    return DiagnosticsTable(frame)
