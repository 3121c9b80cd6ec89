"""The numbers of a sweep's report: metric, runtime and diagnostics tables, the paired test
against GPIRL, and which trials' chains converged.

:mod:`birl.experiments.table61` builds the report from these and re-exports them.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

__all__ = [
    "ESS_MIN",
    "METRICS",
    "RHAT_MAX",
    "converged_shares",
    "convergence_overview",
    "convergence_warning",
    "diagnostics_summary",
    "paired_comparison",
    "rhat_threshold",
    "runtime_table",
]

METRICS = ("ile_p1", "ile_p2", "evd")
"""The metrics tabulated, as ``learning_metrics`` names them."""

_STEMS = {"ile_p1": "ile-p1", "ile_p2": "ile-p2", "evd": "evd"}
_LABELS = {"ile_p1": "ILE (p = 1)", "ile_p2": "ILE (p = 2)", "evd": "EVD"}


def runtime_table(results: pd.DataFrame, methods=None) -> pd.DataFrame:
    """Mean seconds per trial of each method (rows) in each setting (columns), and overall.

    The ``total (s)`` column is the method's summed wall time over all its trials (one worker
    process per trial). Where the records have it, ``CPU per trial (s)`` is the mean CPU time
    of a whole trial (world, fit and metrics) in its worker: on a shared machine, what a trial
    costs on a core of its own.
    """
    if results.empty:
        return pd.DataFrame()
    mean = results.pivot_table(
        index="method", columns="setting", values="wall_time", aggfunc="mean"
    )
    mean.columns = [f"setting {s} (s)" for s in mean.columns]
    mean["all (s)"] = results.groupby("method")["wall_time"].mean()
    mean["median (s)"] = results.groupby("method")["wall_time"].median()
    mean["total (s)"] = results.groupby("method")["wall_time"].sum()
    mean["trials"] = results.groupby("method")["wall_time"].size()
    if "cpu_time" in results.columns and results["cpu_time"].notna().any():
        mean["CPU per trial (s)"] = results.groupby("method")["cpu_time"].mean()
    order = list(dict.fromkeys(results["method"])) if methods is None else list(methods)
    out = mean.reindex([m for m in order if m in mean.index])
    out.index.name = "method"
    return out


def diagnostics_summary(results: pd.DataFrame) -> pd.DataFrame:
    """MCMC diagnostics of the BIRL trials summarised per (method, setting).

    From each trial's record (ArviZ's split R-hat and bulk/tail ESS per state, summarised over
    the states by their median and their worst): the median over trials of each, the worst
    R-hat of any trial, the mean acceptance rate over all iterations and the re-solves per
    1,000 proposals.
    """
    need = ["mcmc_rhat_max", "mcmc_rhat_median", "mcmc_ess_bulk_min", "diag_acceptance_rate"]
    if results.empty or any(c not in results.columns for c in need):
        return pd.DataFrame()
    birl = results[results["mcmc_rhat_max"].notna()]
    if birl.empty:
        return pd.DataFrame()
    grouped = birl.groupby(["method", "setting"], sort=False)
    if "diag_solver_calls_per_1000" in birl.columns:  # NUTS makes no solver calls
        calls = grouped["diag_solver_calls_per_1000"].mean()
    else:
        calls = pd.Series(np.nan, index=grouped.size().index)
    out = pd.DataFrame(
        {
            "trials": grouped.size(),
            "chains": grouped["mcmc_chains"].first().astype(int),
            "draws": grouped["mcmc_draws"].median().astype(int),  # NUTS runs vary
            "rhat_median (median)": grouped["mcmc_rhat_median"].median(),
            "rhat_max (median)": grouped["mcmc_rhat_max"].median(),
            "rhat_max (worst)": grouped["mcmc_rhat_max"].max(),
            "ess_bulk_median (median)": grouped["mcmc_ess_bulk_median"].median(),
            "ess_bulk_min (median)": grouped["mcmc_ess_bulk_min"].median(),
            "ess_tail_min (median)": grouped["mcmc_ess_tail_min"].median(),
            "acceptance_rate": grouped["diag_acceptance_rate"].mean(),
            "solver_calls_per_1000": calls,
            "converged share": converged_shares(birl).reindex(grouped.size().index),
        }
    )
    return out


def paired_comparison(
    results: pd.DataFrame, reference: str = "gpirl", metric: str = "ile_p1"
) -> pd.DataFrame:
    """Each method against ``reference`` on the same (setting, trial) worlds.

    Per (method, setting): the number of paired trials, the mean and median of the method's
    ``metric``, the mean and median paired difference (method − reference; negative: the
    method is better), the share of trials the method wins, and the two-sided Wilcoxon
    signed-rank p-value of the differences (``nan`` when fewer than 5 pairs or all zero).
    """
    from scipy.stats import wilcoxon

    if results.empty or reference not in set(results["method"]):
        return pd.DataFrame()
    ref = results[results["method"] == reference].set_index(["setting", "trial"])[metric]
    rows = []
    for (method, setting), group in results.groupby(["method", "setting"], sort=False):
        if method == reference:
            continue
        g = group.set_index(["setting", "trial"])[metric]
        both = pd.concat([g, ref], axis=1, keys=["m", "r"], join="inner").dropna()
        d = (both["m"] - both["r"]).to_numpy(dtype=float)
        p = float("nan")
        if d.size >= 5 and np.any(d != 0):
            p = float(wilcoxon(d).pvalue)
        rows.append(
            {
                "method": method,
                "setting": setting,
                "pairs": int(d.size),
                f"{metric} mean": float(both["m"].mean()) if d.size else float("nan"),
                f"{metric} median": float(both["m"].median()) if d.size else float("nan"),
                f"{reference} median": float(both["r"].median()) if d.size else float("nan"),
                "mean difference": float(d.mean()) if d.size else float("nan"),
                "median difference": float(np.median(d)) if d.size else float("nan"),
                "wins": float(np.mean(d < 0)) if d.size else float("nan"),
                "wilcoxon p": p,
            }
        )
    if not rows:
        return pd.DataFrame()
    return pd.DataFrame(rows).set_index(["method", "setting"])


#: R-hat thresholds of the convergence protocol (R-hat ≤ 1.01 for NUTS as Vehtari et al.
#: 2021 recommend; 1.05 for the lattice random walk of PolicyWalk); bulk ESS ≥ :data:`ESS_MIN`.
RHAT_MAX = {"nuts": 1.01, "policywalk": 1.05}
ESS_MIN = 400.0


def rhat_threshold(method: str) -> float:
    """The R-hat a trial of ``method`` must reach: 1.01 for NUTS, 1.05 for PolicyWalk."""
    return RHAT_MAX["nuts"] if "nuts" in str(method) else RHAT_MAX["policywalk"]


def _trial_converged(birl: pd.DataFrame) -> pd.Series:
    """Per BIRL trial: did its worst R-hat and least bulk ESS meet the thresholds?"""
    limit = birl["method"].map(rhat_threshold)
    ok = (birl["mcmc_rhat_max"] <= limit) & (birl["mcmc_ess_bulk_min"] >= ESS_MIN)
    if "diag_converged" in birl.columns:
        # A converging run's own verdict (:mod:`birl.inference.convergence`, which also
        # counts a coordinate every chain holds at one value as known exactly).
        own = birl["diag_converged"]
        ok = ok.where(own.isna(), own.astype(bool))
    return ok.astype(bool)


def converged_shares(results: pd.DataFrame) -> pd.Series:
    """Share of each (method, setting)'s BIRL trials whose worst R-hat and least bulk ESS met
    the thresholds (:func:`rhat_threshold`, :data:`ESS_MIN`)."""
    birl = results[results["mcmc_rhat_max"].notna()]
    if birl.empty:
        return pd.Series(dtype=float)
    ok = _trial_converged(birl)
    return ok.astype(float).groupby([birl["method"], birl["setting"]], sort=False).mean()


def convergence_overview(results: pd.DataFrame, minimum: float = 0.95) -> dict | None:
    """The report's convergence banner (:func:`birl.reports.write_html_report`): converged
    when every BIRL trial's chains met the thresholds; the worst R-hat and least bulk ESS of
    any trial; the detail gives the share of converged trials. ``None`` without BIRL trials.
    """
    if "mcmc_rhat_max" not in results.columns:
        return None
    birl = results[results["mcmc_rhat_max"].notna()]
    if birl.empty:
        return None
    ok = _trial_converged(birl)
    worst = birl.loc[birl["mcmc_rhat_max"].idxmax()]
    by_threshold: dict[float, set] = {}
    for method in birl["method"]:
        by_threshold.setdefault(rhat_threshold(method), set()).add(method)
    shares = converged_shares(results)
    marked = int((shares < minimum).sum())
    rule = "; ".join(
        f"R-hat ≤ {t:g} for {', '.join(sorted(ms))}" for t, ms in sorted(by_threshold.items())
    )
    detail = (
        f"{int(ok.sum())} of {len(ok)} BIRL trials ({100 * ok.mean():.0f}%) converged ({rule}; "
        f"bulk ESS ≥ {ESS_MIN:g}); the worst R-hat is that of {worst['method']} setting "
        f"{worst['setting']} trial {worst['trial']}. "
        + (
            f"{marked} (method, setting) cell(s) had fewer than {100 * minimum:g}% converged "
            "trials and are marked † in the ILE tables."
            if marked
            else f"Every (method, setting) cell has at least {100 * minimum:g}% converged trials."
        )
    )
    return {
        "converged": bool(ok.all()),
        "rhat_max": float(birl["mcmc_rhat_max"].max()),
        "ess_bulk_min": float(birl["mcmc_ess_bulk_min"].min()),
        "rhat_threshold": float(rhat_threshold(worst["method"])),
        "ess_threshold": float(ESS_MIN),
        "detail": detail,
    }


def convergence_warning(results: pd.DataFrame, minimum: float = 0.95) -> str | None:
    """A warning naming every (method, setting) cell below ``minimum`` converged trials."""
    if "mcmc_rhat_max" not in results.columns:
        return None
    shares = converged_shares(results)
    bad = shares[shares < minimum]
    if bad.empty:
        return None
    birl = results[results["mcmc_rhat_max"].notna()]
    parts = []
    for (method, setting), share in bad.items():
        cell = birl[(birl["method"] == method) & (birl["setting"] == setting)]
        parts.append(
            f"{method} setting {setting}: {100 * share:.0f}% converged, worst R-hat "
            f"{cell['mcmc_rhat_max'].max():.3g} (threshold {rhat_threshold(method):g}), "
            f"median minimum bulk ESS {cell['mcmc_ess_bulk_min'].median():.0f} (threshold "
            f"{ESS_MIN:g})"
        )
    return (
        "WARNING — posteriors that did not converge (cells marked † in the ILE tables): "
        + "; ".join(parts)
        + "."
    )
