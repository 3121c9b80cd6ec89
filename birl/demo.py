"""The embedded default run behind ``make demo`` / ``birl demo``.

Thesis Object-World setting 2 (5×5, two blue and one red object, K = 16 angle candidates,
10 demonstrations of length 4), BIRL with PolicyWalk and the exact solver, run by
:func:`birl.inference.converge.run_until_converged`: 4 chains from over-dispersed starts,
5,000 warm-up iterations adapting the lattice step (target acceptance 0.3), then rounds of
20,000 iterations (doubling) until every state's rank-normalised split R-hat ≤ 1.05 and bulk
ESS ≥ 400, capped at 320,000 per chain; uniform prior on [−1, 1], α = 5. The report's first
banner says whether the chains converged, with the worst R-hat and the least bulk ESS (a
warning goes to stderr when they did not).
Writes an HTML report with the reward map, the posterior uncertainty (standard deviation and
90% HDI maps, a per-state table of mean, sd, HDI, R-hat and ESS), the ILE, the diagnostics
table and the trace plot, and beside it the posterior as ArviZ NetCDF (``posterior.nc``) and
the tables as CSV; when the highway pipeline is available it adds a section on the shipped
simulated I-80 file.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

__all__ = ["run_demo"]


def _objectworld_sections(
    out_dir: Path,
    *,
    seed: int,
    num_warmup: int,
    num_samples: int,
    max_samples: int,
    thinning: int,
    progress: bool,
):
    import jax
    import numpy as np
    import pandas as pd

    from birl.domains import objectworld
    from birl.inference.converge import run_until_converged
    from birl.models import birl_model
    from birl.reports import (
        FigureBlock,
        TableBlock,
        diagnostics_table,
        learning_metrics,
        save_netcdf,
        state_summary,
        state_table_blocks,
        trace_plot,
        uncertainty_map_figure,
        world_reward_map_figure,
    )

    world = objectworld.thesis(setting=2, seed=seed)
    demos = world.demonstrations(jax.random.key(seed + 1))
    t0 = time.perf_counter()

    def report(done, summary):
        if progress:
            print(f"  {done} iterations per chain: {summary.message()}", file=sys.stderr)

    out = run_until_converged(
        birl_model,
        world.problem.replace(features=None, info={}),
        demos,
        rng_key=jax.random.key(seed + 2),
        num_warmup=num_warmup,
        num_samples=num_samples,
        max_samples=max(max_samples, num_samples),
        num_chains=4,
        thinning=thinning,
        step_size=0.1,
        warn=False,
        callback=report,
        prior="uniform",
        r_max=1.0,
        alpha=5.0,
    )
    wall = time.perf_counter() - t0
    reward = np.asarray(out.run.reward).reshape(-1, world.problem.num_states)
    idata = out.run.to_inference_data()
    s = out.summary
    convergence = {
        "converged": bool(out.converged),
        "rhat_max": float(s.rhat_max),
        "ess_bulk_min": float(s.ess_bulk_min),
        "rhat_threshold": float(s.rhat_threshold),
        "ess_threshold": float(s.ess_threshold),
        "detail": f"4 chains × {out.num_samples} iterations per chain after {num_warmup} "
        f"warm-up iterations (adapted step {float(np.mean(out.step_size)):.3f}); "
        f"rank-normalised split R-hat and bulk ESS of every state's reward, checked after "
        f"each round of sampling ({len(out.history)} check(s)).",
    }
    banner = f"Convergence: {s.message()} — 4 chains × {out.num_samples} iterations after warm-up."
    if not out.converged:
        banner = "WARNING — " + banner + " The figures below are not a converged posterior."
        print(banner, file=sys.stderr)
    learned = learning_metrics(world.problem, world.true_reward, reward.mean(0))
    zero = learning_metrics(world.problem, world.true_reward, np.zeros_like(reward[0]))
    metrics = pd.DataFrame(
        [
            {"reward": "BIRL posterior mean", **learned},
            {"reward": "zero reward (reference)", **zero},
        ]
    ).set_index("reward")
    diag = diagnostics_table(idata)
    per_state = state_summary(idata, hdi_prob=0.9)
    save_netcdf(idata, out_dir / "posterior.nc")
    per_state.to_csv(out_dir / "posterior-per-state.csv", index=False)
    n = int(world.n)
    setting = (
        f"Thesis Object-World setting 2 ({n}×{n}, {len(world.objects)} objects, K = "
        f"{world.problem.num_actions} angle candidates), {demos.shape[0]} demonstrations of "
        f"length {demos.shape[1]}"
    )
    sampling = (
        f"PolicyWalk with the exact solver, 4 chains × ({num_warmup} warm-up iterations "
        f"adapting the step + {out.num_samples} iterations, every {thinning}th kept), uniform "
        f"prior on [−1, 1], α = 5"
    )
    fig_map = world_reward_map_figure(
        world, reward, demos=demos, rng=np.random.default_rng(seed), title="Object-World setting 2"
    )
    map_caption = (
        f"{setting}. The demonstrations (one colour per trajectory, a square at its start, "
        "black arrows the demonstrated angle); the true reward and the learned reward (the "
        "posterior mean over all chains and kept draws) on one colour scale, objects as rings "
        "(outer colour) and dots (inner colour); the posterior standard deviation of each "
        "state's reward; and a rollout of the optimal policy of the learned reward through "
        "the world's simulator (white arrows, from the first demonstration's start to the "
        "star). x and y are the grid coordinates, state s = y·n + x."
    )
    fig_unc = uncertainty_map_figure(n, idata, objects=world.objects, summary=per_state)
    unc_caption = (
        "Posterior uncertainty of the reward per state, from all chains and kept draws: (a) "
        "the standard deviation, (b, c) the bounds of the 90% highest-density interval "
        "(ArviZ's az.hdi, on one colour scale), (d) the interval's width."
    )
    fig_trace = trace_plot(idata)
    table_blocks = state_table_blocks(per_state, full_csv="posterior-per-state.csv")
    text = (
        f"{setting}. {sampling}; sampling took {wall:.1f} s. ILE is ‖V*_E − V_L‖_p under the "
        "true reward, V_L the value of the optimal policy of the learned reward."
    )
    return (
        [
            (
                "Object-World: posterior over the reward",
                [text, FigureBlock(fig_map, caption=map_caption, name="reward-map")],
            ),
            (
                "Posterior uncertainty",
                [FigureBlock(fig_unc, caption=unc_caption, name="uncertainty-map"), *table_blocks],
            ),
            (
                "Inverse learning error",
                [
                    TableBlock(
                        metrics,
                        caption="ILE (p = 1, 2, ∞) and EVD of the posterior-mean reward, and of "
                        "the all-zero reward for reference (lower is better).",
                        name="ile",
                    )
                ],
            ),
            (
                "Chain diagnostics",
                [
                    TableBlock(
                        diag,
                        caption="Rank-normalised split R-hat and bulk/tail ESS (ArviZ) of every "
                        "state's reward, summarised over the states by the worst and the "
                        "median; mean Metropolis–Hastings acceptance probability, share of "
                        "accepted proposals and policy re-solves, over the kept draws.",
                        name="diagnostics",
                    ),
                    FigureBlock(
                        fig_trace,
                        caption="Reward draws of four states (evenly spaced over 0..S−1) "
                        "against the kept draw index, one colour per chain, with each chain's "
                        "histogram on the right.",
                        name="trace",
                    ),
                ],
            ),
        ],
        {
            "ile_p1": learned["ile_p1"],
            "ile_p2": learned["ile_p2"],
            "wall_s": wall,
            "converged": out.converged,
            "banner": banner,
            "convergence": convergence,
            "links": [
                ("Posterior draws (ArviZ NetCDF)", "posterior.nc"),
                ("Per-state posterior summary (CSV)", "posterior-per-state.csv"),
                ("ILE and EVD (CSV)", "ile.csv"),
                ("Chain diagnostics (CSV)", "diagnostics.csv"),
            ],
        },
    )


_HIGHWAY_CAPTIONS = {
    "reward": "the learned reward of the merge problem's 625 states as the 25×25 map (rows "
    "5·bin(V_AB) + bin(D_AB), columns 5·bin(V_AC) + bin(D_AC)): posterior mean and standard "
    "deviation, demonstrated states circled",
    "abc": "the y-coordinates of A (real and driven by the learned policy), B and C over time",
    "a_position": "A's y-coordinate over time, real against each method, and each method's error",
}


def _highway_caption(path: Path) -> str | None:
    """What a figure of the highway pipeline shows, from its file name ``{kind}_{scenario}``."""
    kind, _, scenario = path.stem.rpartition("_")
    text = _HIGHWAY_CAPTIONS.get(kind)
    return f"Scenario {scenario}: {text}." if text else None


def _highway_sections(out_dir: Path, seed: int):
    try:
        from birl.experiments.highway import run_highway_demo
    except ImportError:
        return [], {}
    # Two scenarios and short chains keep the whole demo within a few minutes.
    result = run_highway_demo(
        out_dir / "highway", seed=seed, max_scenarios=2, num_warmup=200, num_samples=1000
    )
    from birl.reports import FigureBlock

    blocks = [result.get("summary", "Highway on-ramp merge on the shipped simulated I-80 file.")]
    blocks += [
        FigureBlock(Path(p), caption=_highway_caption(Path(p))) for p in result.get("figures", [])
    ]
    blocks += list(result.get("tables", []))
    return [("Highway on-ramp merge (simulated I-80)", blocks)], {"highway": True}


def run_demo(
    out_dir="reports/demo",
    *,
    seed: int = 0,
    num_warmup: int = 5000,
    num_samples: int = 20_000,
    max_samples: int = 320_000,
    thinning: int = 20,
    progress: bool = True,
    highway: bool = True,
) -> Path:
    """Run the demo and write ``out_dir/index.html``; returns its path."""
    os.environ.setdefault("MPLBACKEND", "Agg")
    from birl.reports import write_html_report

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    sections, summary = _objectworld_sections(
        out,
        seed=seed,
        num_warmup=num_warmup,
        num_samples=num_samples,
        max_samples=max_samples,
        thinning=thinning,
        progress=progress,
    )
    if highway:
        more, info = _highway_sections(out, seed)
        sections += more
        summary.update(info)
    index = write_html_report(
        out,
        title="birl demo",
        sections=sections,
        intro=f"Generated by `birl demo` (seed {seed}) in {time.perf_counter() - t0:.0f} s.",
        convergence=summary["convergence"],
        links=summary["links"],
    )
    print(summary["banner"])
    print(
        f"ILE (p=1) of the posterior-mean reward: {summary['ile_p1']:.3f}; "
        f"report written to {Path(index).resolve()}"
    )
    return Path(index)
