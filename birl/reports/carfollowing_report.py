"""The car-following report page and figures (:mod:`birl.experiments.carfollowing`'s outputs).

``fit`` is a :class:`~birl.experiments.carfollowing.CarFollowingFit`; nothing here fits.
"""

from __future__ import annotations

import inspect
from pathlib import Path

__all__ = ["carfollowing_figures", "write_carfollowing_report"]


def carfollowing_figures(out: Path, fit, episodes, sims, figure_pairs: int, title: str) -> list:
    """The spacing figure of the first ``figure_pairs`` segments and the binned reward map."""
    from birl.reports import highway_figures as hf

    panels = []
    for i, ep in enumerate(episodes[: int(figure_pairs)]):
        m = slice(0, len(ep))
        panels.append(dict(id=ep.id, t=ep.t, gap_real=ep.gap, v_real=ep.v,
                           gaps={k: gv[0][i, m] for k, gv in sims.items()},
                           speeds={k: gv[1][i, m] for k, gv in sims.items()}))  # fmt: skip
    paths = [out / "carfollowing_spacing.png", out / "carfollowing_reward.png"]
    hf.spacing_figure(panels, units="m", title=title, path=paths[0])
    b, f = fit.binning, fit.birl
    hf.reward_grid_figure(f.reward_mean, shape=(b.sizes[0], b.sizes[1] * b.sizes[2]),
                          std=f.reward_std, row_label="bin(gap)",
                          col_label=f"{b.sizes[2]}·bin(Δv) + bin(v)",
                          marked_states=fit.demo_states, block=(None, b.sizes[2]),
                          path=paths[1], title="Car following: learned reward")  # fmt: skip
    return paths


def write_carfollowing_report(out: Path, *, title: str, intro: str, fit, summary, metrics,
                              figures, notes: str) -> Path:  # fmt: skip
    """``out/index.html``: the summary, both posteriors' convergence, figures, baselines."""
    from birl.reports import write_html_report

    conv = fit.birl.convergence or {}
    verdict = (
        f"BIRL chains: worst R-hat {conv.get('rhat_max', float('nan')):.3f} (threshold "
        f"{conv.get('rhat_threshold', float('nan')):g}), least bulk ESS "
        f"{conv.get('ess_bulk_min', float('nan')):.0f} (threshold "
        f"{conv.get('ess_threshold', float('nan')):g}); {conv.get('detail', '')}."
    )
    if not conv.get("converged", False):
        verdict = "WARNING — the BIRL posterior did NOT converge. " + verdict
    verdicts = [verdict]
    feat = getattr(fit, "features", None)
    if feat is not None:
        fc = feat.convergence
        text = (
            f"Continuous-feature BIRL (decision every {feat.hold / 10:g} s, look-ahead "
            f"{feat.horizon:g} s, prior sd {feat.prior_sd:g}, chosen by inner cross-validation "
            f"over the training pairs; {feat.demonstrations} demonstrations): worst R-hat "
            f"{fc['rhat_max']:.3f} (threshold {fc['rhat_threshold']:g}), least bulk ESS "
            f"{fc['ess_bulk_min']:.0f} (threshold {fc['ess_threshold']:g}); {fc['detail']}."
        )
        if not fc["converged"]:
            text = "WARNING — the continuous-feature posterior did NOT converge. " + text
        verdicts += [text, feat.selection]
    idm = fit.idm
    idm_text = (
        f"IDM calibrated on the training pairs by trajectory least squares from "
        f"{fit.idm_info.get('num_starts', 1)} starts in the box {fit.idm_info.get('bounds')}: "
        f"v0 = {idm.v0:.2f} m/s, T = {idm.T:.2f} s, s0 = {idm.s0:.2f} m, a = {idm.a:.2f} m/s², "
        f"b = {idm.b:.2f} m/s²."
    )
    sections = [
        ("Summary", [summary, notes]),
        ("Convergence", verdicts),
        ("Figures", [Path(p) for p in figures]),
        ("Baselines", [idm_text]),
        ("Per segment", [metrics]),
    ]
    kwargs = {}
    params = inspect.signature(write_html_report).parameters
    if "convergence" in params and conv:
        keys = ("converged", "rhat_max", "ess_bulk_min", "rhat_threshold", "ess_threshold",
                "detail")  # fmt: skip
        banner = {k: conv[k] for k in keys if k in conv}
        if feat is not None and not feat.convergence["converged"]:  # the worse of the two
            banner = {k: feat.convergence[k] for k in keys if k in feat.convergence}
        kwargs["convergence"] = banner
    if "links" in params:
        names = [("per-segment metrics", "metrics.csv"), ("summary per method", "summary.csv"),
                 ("saved fit: choices, IDM, convergence", "fit.json"),
                 ("saved fit: arrays (reward draws, policies)", "fit.npz")]  # fmt: skip
        kwargs["links"] = [(label, name) for label, name in names if (out / name).is_file()]
    return Path(write_html_report(out, title=title, sections=sections, intro=intro, **kwargs))
