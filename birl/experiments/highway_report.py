"""The report of the merge's leave-scenarios-out evaluation: CSVs, figures, an HTML index.

:func:`write_highway_report` writes, for a :class:`~birl.experiments.highway.HighwayCVResult`:
``metrics.csv`` (one row per scenario × method), ``summary.csv`` (per method), ``folds.csv``
(per fold: sizes, the chains' convergence, IDM's parameters), ``scenarios.csv``,
``expectation.csv`` and the figures below, with ``index.html`` (a convergence banner over all
folds' chains).

**The thesis's expectation.** A yields to a merging B when B is close and slower: in the
states with ``D_AB ≥ −25`` ft (B within the two nearest D_AB bins ahead of A) and
``V_AB ≥ 0`` ft/s (A at least as fast as B, i.e. B slower) the learned reward should be lower
than elsewhere and the learned policy should brake. ``expectation.csv`` gives, per fold and
over the states the fold's training demonstrations visit, the mean posterior-mean reward in
that "yield zone" and elsewhere, the posterior probability (share of draws) that the zone's
mean reward is the lower, and the mean of the learned Boltzmann-mean action in and out of it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from birl.domains.highway import HIGHWAY_BINNING

__all__ = [
    "expectation_table",
    "fold_diagnostics",
    "state_table",
    "write_highway_report",
    "yield_zone",
]

_DPI = 100


def yield_zone(binning=HIGHWAY_BINNING) -> np.ndarray:
    """(S,) bool: the states with B close ahead (D_AB ≥ −25 ft) and slower (V_AB ≥ 0): the
    bins from those of −25 ft and 0 ft/s up (bins 3–4 of the thesis's)."""
    b = binning.decode(np.arange(binning.num_states))
    i = binning.names.index
    lo = {v: int(np.digitize(x, binning.edges[i(v)])) for v, x in (("D_AB", -25.0), ("V_AB", 0.0))}
    return (b[:, i("D_AB")] >= lo["D_AB"]) & (b[:, i("V_AB")] >= lo["V_AB"])


def expectation_table(result) -> pd.DataFrame:
    """Per fold: the yield zone's reward and action against the visited states elsewhere."""
    zone, rows = yield_zone(result.binning), []
    for k, (fit, visited) in enumerate(zip(result.fits, result.visited)):
        z, o = zone & visited, ~zone & visited
        flat = fit.draws.reshape(-1, fit.draws.shape[-1])
        diff = flat[:, z].mean(1) - flat[:, o].mean(1) if z.any() and o.any() else np.nan
        act = fit.boltzmann_action
        rows.append(dict(fold=k, visited_states=int(visited.sum()), zone_states=int(z.sum()),
                         reward_zone=float(fit.reward_mean[z].mean()) if z.any() else np.nan,
                         reward_elsewhere=float(fit.reward_mean[o].mean()) if o.any() else np.nan,
                         p_zone_lower=float(np.mean(diff < 0)) if z.any() else np.nan,
                         action_zone=float(act[z].mean()) if z.any() else np.nan,
                         action_elsewhere=float(act[o].mean()) if o.any() else np.nan,
                         converged=bool(fit.convergence["converged"])))  # fmt: skip
    return pd.DataFrame(rows)


def state_table(result) -> pd.DataFrame:
    """One row per fold × state: posterior mean and sd, rank-normalised R-hat, bulk ESS and
    the training demonstrations in the state (0: the prior alone informs it); R-hat and bulk
    ESS also of the centred reward ``R − mean_s R`` (``_centred``), which is what a NUTS fit
    is judged on: ``Q*(R + c) = Q*(R) + c/(1 − γ)``, so only the prior pins the constant."""
    from birl.inference.convergence import ess_bulk, rank_normalised_rhat

    parts = []
    for k, (fit, visits) in enumerate(zip(result.fits, result.visits)):
        centred = fit.draws - fit.draws.mean(-1, keepdims=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            rhat, ess = rank_normalised_rhat(fit.draws), ess_bulk(fit.draws)
            rhat_c, ess_c = rank_normalised_rhat(centred), ess_bulk(centred)
        parts.append(pd.DataFrame(dict(fold=k, state=np.arange(fit.reward_mean.size),
                                       demonstrations=visits, mean=fit.reward_mean,
                                       sd=fit.reward_std, r_hat=rhat, ess_bulk=ess,
                                       r_hat_centred=rhat_c, ess_bulk_centred=ess_c)))  # fmt: skip
    return pd.concat(parts, ignore_index=True)


def fold_diagnostics(states: pd.DataFrame) -> pd.DataFrame:
    """Per fold: median R-hat, and worst R-hat and least bulk ESS over the demonstrated
    states (:func:`state_table`; raw and centred) beside those over all states."""
    rows = []
    for k, g in states.groupby("fold"):
        v = g.loc[g["demonstrations"] > 0]
        rows.append(dict(fold=k, rhat_median=float(g["r_hat"].median()),
                         rhat_max_visited=float(v["r_hat"].max()),
                         ess_bulk_min_visited=float(v["ess_bulk"].min()),
                         rhat_max_visited_centred=float(v["r_hat_centred"].max()),
                         ess_bulk_min_visited_centred=float(v["ess_bulk_centred"].min()),
                         visited_states=len(v)))  # fmt: skip
    return pd.DataFrame(rows)


def _cells(values, visited, binning):
    """Mean of ``values`` over the visited states of each (D_AB bin, V_AB bin) cell."""
    b = binning.decode(np.arange(binning.num_states))
    i = binning.names.index
    nd, nv = binning.sizes[i("D_AB")], binning.sizes[i("V_AB")]
    out = np.full((nd, nv), np.nan)
    for d in range(nd):
        for v in range(nv):
            m = (b[:, i("D_AB")] == d) & (b[:, i("V_AB")] == v) & visited
            if m.any():
                out[d, v] = values[m].mean()
    return out


def expectation_figure(result) -> Figure:
    """Reward mean, sd and the learned action by (D_AB, V_AB) bin, the yield zone outlined."""
    binning = result.binning
    visited = np.any(result.visited, axis=0)
    mean = np.mean([f.reward_mean for f in result.fits], 0)
    sd = np.mean([f.reward_std for f in result.fits], 0)
    act = np.mean([f.boltzmann_action for f in result.fits], 0)
    panels = [(mean, "posterior mean reward", "viridis"), (sd, "posterior sd", "magma"),
              (act, "learned action (ft/s²)", "coolwarm_r")]  # fmt: skip
    fig = Figure(figsize=(12.5, 3.9))
    axes = fig.subplots(1, 3)
    e = binning.edges[binning.names.index("D_AB")], binning.edges[binning.names.index("V_AB")]
    for ax, (v, name, cmap) in zip(axes, panels):
        c = _cells(v, visited, binning)
        lim = np.nanmax(np.abs(c)) if cmap == "coolwarm_r" else None
        im = ax.imshow(c, origin="lower", cmap=cmap, vmin=-lim if lim else None, vmax=lim)
        fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
        lo = [int(np.digitize(x, edges)) for x, edges in ((0.0, e[1]), (-25.0, e[0]))]
        ax.add_patch(_zone_patch(lo, c.shape))
        ax.set_xticks(range(c.shape[1]), [f"<{e[1][0]:g}", *[f"≥{x:g}" for x in e[1]]],
                      fontsize=7)  # fmt: skip
        ax.set_yticks(range(c.shape[0]), [f"<{e[0][0]:g}", *[f"≥{x:g}" for x in e[0]]],
                      fontsize=7)  # fmt: skip
        ax.set_xlabel("V_AB = V_A − V_B (ft/s)")
        ax.set_ylabel("D_AB = Y_A − Y_B (ft)")
        ax.set_title(name, fontsize=10)
    fig.suptitle("Learned merge behaviour by A–B bin (visited states, folds averaged); "
                 "box: B close and slower, where A should yield", fontsize=10)  # fmt: skip
    fig.tight_layout()
    return fig


def _zone_patch(lo, shape):
    from matplotlib.patches import Rectangle

    x, y = lo
    return Rectangle((x - 0.5, y - 0.5), shape[1] - x, shape[0] - y, fill=False, ec="black",
                     lw=2.0, ls="--")  # fmt: skip


def _reward_map(hf, result, verdict: str) -> Figure:
    """The folds' mean posterior mean and sd: the thesis's 25×25 map for 625 states, else a
    row of states."""
    mean = np.mean([f.reward_mean for f in result.fits], 0)
    sd = np.mean([f.reward_std for f in result.fits], 0)
    visited = np.flatnonzero(np.any(result.visited, axis=0))
    title = f"Learned reward of A, mean over the {len(result.fits)} folds' posteriors ({verdict})"
    if mean.size == 625:
        return hf.highway_reward_map(mean, std=sd, demo_states=visited, title=title)
    return hf.reward_grid_figure(mean, shape=(1, mean.size), row_label="", col_label="state",
                                 std=sd, marked_states=visited, title=title)  # fmt: skip


def rmse_figure(metrics: pd.DataFrame) -> Figure:
    """Box plot of A's position RMSE per method over the held-out scenarios."""
    methods = list(dict.fromkeys(metrics["method"]))
    fig = Figure(figsize=(8.0, 3.8))
    ax = fig.subplots()
    ax.boxplot([metrics.loc[metrics["method"] == m, "rmse_y_ft"] for m in methods],
               showmeans=True)  # fmt: skip
    ax.set_xticks(range(1, len(methods) + 1), [m.replace(" (", "\n(") for m in methods], fontsize=8)
    ax.set_yscale("log")
    ax.set_ylabel("A's position RMSE (ft, log scale)")
    ax.set_title("Held-out scenarios: A's position error per method (triangle: mean)", fontsize=10)
    fig.tight_layout()
    return fig


def write_highway_report(
    out_dir,
    result,
    *,
    title: str = "On-ramp merge, out of sample",
    command: str | None = None,
    position_figures: int = 3,
) -> Path:
    """Write the CSVs, figures and ``index.html`` of ``result`` into ``out_dir``."""
    from birl.reports import FigureBlock, TableBlock, write_html_report
    from birl.reports import highway_figures as hf

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    expect = expectation_table(result)
    states = state_table(result)
    folds = result.folds.merge(fold_diagnostics(states), on="fold")
    tables = dict(metrics=result.metrics, summary=result.summary, folds=folds,
                  scenarios=result.scenarios, expectation=expect,
                  posterior_states=states)  # fmt: skip
    for name in ("scenarios", "posterior_states"):  # the shown tables get their CSV copies
        tables[name].to_csv(out / f"{name}.csv", index=False)  # from write_html_report
    conv = result.convergence
    verdict = "converged" if conv["converged"] else "NOT CONVERGED"
    fig = _reward_map(hf, result, verdict)
    fig.savefig(out / "reward_map.png", dpi=_DPI)
    expectation_figure(result).savefig(out / "expectation.png", dpi=_DPI)
    rmse_figure(result.metrics).savefig(out / "rmse.png", dpi=_DPI)
    blocks = []
    birl = result.metrics.loc[result.metrics["method"].str.startswith("BIRL (Boltzmann")]
    for sid in birl.sort_values("rmse_y_ft")["scenario"].iloc[
        np.linspace(0, len(birl) - 1, min(position_figures, len(birl))).astype(int)
    ]:
        res = next(r for r in result.results if r.scenario_id == sid)
        name = f"a_position_{sid}.png"
        hf.a_position_figure(res.arrays["t"], res.arrays["y_A"], res.y,
                             title=f"held-out scenario {sid}: A's y, real vs methods",
                             path=out / name)  # fmt: skip
        cap = (
            f"Held-out scenario {sid}: A's position (ft) over time, real against every "
            "method, and each method's error (a best, median and worst BIRL case)."
        )
        blocks.append(FigureBlock(out / name, caption=cap))
    bad = "" if conv["converged"] else (
        " The BIRL chains did NOT converge (R-hat above its threshold or bulk ESS below it in "
        "some fold): the BIRL figures come from an unconverged posterior and are not a result."
    )  # fmt: skip
    intro = (f"{result.notes}. Every method is scored on scenarios its fit never saw: "
             f"K-fold leave-scenarios-out, one BIRL posterior per fold from the pooled "
             f"demonstrations of the training scenarios; IDM calibrated and behaviour cloning "
             f"fitted on the same training scenarios.{bad}"
             + (f" Command: {command}" if command else ""))  # fmt: skip
    # indexed frames: their CSV copies (written by write_html_report) keep the key as a column
    by_method, by_scenario = (
        result.summary.set_index("method"),
        result.metrics.set_index("scenario"),
    )
    by_fold, by_fold_e = folds.set_index("fold"), expect.set_index("fold")
    sections = {
        "Summary per method": [TableBlock(by_method, caption="Per method over the "
                               "held-out scenarios: A's position RMSE (mean, median; ft and m), "
                               "minimum net gaps to B (while B is in the merge lane) and to C, "
                               "collisions (a gap below 0), scenarios where the method is "
                               "closer than IDM and the paired Wilcoxon p of its RMSE against "
                               "IDM's.", name="summary"),
                               FigureBlock(out / "rmse.png", caption="A's position RMSE per "
                               "method over the held-out scenarios (box: quartiles; log "
                               "scale).")],
        "Learned reward against the expectation": [
            FigureBlock(out / "reward_map.png", caption="The 625-state reward of A (25×25: row "
                        "5·bin(V_AB) + bin(D_AB), column 5·bin(V_AC) + bin(D_AC)), posterior "
                        "mean and sd averaged over the folds; circles: states the training "
                        f"demonstrations visit. Chains {verdict}."),
            FigureBlock(out / "expectation.png", caption="Posterior mean reward, its sd and "
                        "the learned Boltzmann-mean action by D_AB and V_AB bin (visited "
                        "states, averaged over V_AC, D_AC and the folds); the dashed box is "
                        "where B is close and slower, where the thesis expects A to yield "
                        "(low reward, braking)."),
            TableBlock(by_fold_e, caption="Per fold, over the visited states: mean reward in the "
                       "yield zone and elsewhere, the posterior probability that the zone's "
                       "is lower, and the mean learned action (ft/s²) in and out of it.",
                       name="expectation"),
        ],
        "Folds and chains": [TableBlock(by_fold, caption="Per fold: scenarios trained on "
                             "and held out, demonstrations, the chains' worst R-hat and least "
                             "bulk ESS over all 625 states and over the states the "
                             "demonstrations visit, their median R-hat, IDM's calibrated "
                             "parameters (v0 in ft/s, headway in s, jam gap in ft, "
                             "accelerations in ft/s²).", name="folds")],
        "Held-out scenarios": [*blocks, TableBlock(by_scenario, caption="Per held-out "
                               "scenario × method (the scenario's fold and source file).",
                               name="metrics")],
    }  # fmt: skip
    links = [(f"{n}.csv", f"{n}.csv") for n in tables]
    page = write_html_report(out, title=title, sections=sections, intro=intro,
                             convergence=conv, links=links)  # fmt: skip
    return Path(page)
