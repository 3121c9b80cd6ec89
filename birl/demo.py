"""The embedded default run behind ``make demo`` / ``birl demo``.

Thesis Object-World setting 2 (5×5, two blue and one red object, K = 16 angle candidates,
10 demonstrations of length 4), BIRL with PolicyWalk and the exact solver, run by
:func:`birl.experiments.converge.run_until_converged`: 4 chains from over-dispersed starts,
5,000 warm-up iterations adapting the lattice step (target acceptance 0.3), then rounds of
20,000 iterations (doubling) until every state's rank-normalised split R-hat ≤ 1.05 and bulk
ESS ≥ 400, capped at 320,000 per chain; uniform prior on [−1, 1], α = 5. The report's first
line says whether the chains converged (and, if not, the worst R-hat and ESS; the same
warning goes to stderr).
Writes an HTML report with the reward map, the ILE, the diagnostics table and the trace
plot; when the highway pipeline is available it adds a section on the shipped simulated I-80 file.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

__all__ = ["run_demo"]


def _objectworld_sections(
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
    from birl.experiments.converge import run_until_converged
    from birl.models import birl_model
    from birl.reports import (
        diagnostics_table,
        learning_metrics,
        trace_plot,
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
    banner = (
        f"Convergence: {out.summary.message()} — 4 chains × {out.num_samples} iterations "
        f"after warm-up (adapted step {float(np.mean(out.step_size)):.3f})."
    )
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
    fig_map = world_reward_map_figure(
        world, reward, demos=demos, rng=np.random.default_rng(seed), title="Object-World setting 2"
    )
    fig_trace = trace_plot(idata)
    text = (
        f"Thesis Object-World setting 2 (5×5, {len(world.objects)} objects, K = "
        f"{world.problem.num_actions} angle candidates), {demos.shape[0]} demonstrations of "
        f"length {demos.shape[1]}. PolicyWalk with the exact solver, 4 chains × "
        f"({num_warmup} warm-up iterations adapting the step + {out.num_samples} iterations, "
        f"every {thinning}th kept), uniform prior on [−1, 1], α = 5; sampling took "
        f"{wall:.1f} s. ILE is ‖V*_E − V_L‖ under the true reward."
    )
    return (
        [
            ("Convergence", [banner]),
            ("Object-World: posterior over the reward", [text, fig_map]),
            ("Inverse learning error", [metrics]),
            ("Chain diagnostics", [diag, fig_trace]),
        ],
        {
            "ile_p1": learned["ile_p1"],
            "ile_p2": learned["ile_p2"],
            "wall_s": wall,
            "converged": out.converged,
            "banner": banner,
        },
    )


def _highway_sections(out_dir: Path, seed: int):
    try:
        from birl.domains.highway import run_highway_demo
    except ImportError:
        return [], {}
    # Two scenarios and short chains keep the whole demo within a few minutes.
    result = run_highway_demo(
        out_dir / "highway", seed=seed, max_scenarios=2, num_warmup=200, num_samples=1000
    )
    blocks = [result.get("summary", "Highway on-ramp merge on the shipped simulated I-80 file.")]
    blocks += [Path(p) for p in result.get("figures", [])]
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
    )
    print(summary["banner"])
    print(
        f"ILE (p=1) of the posterior-mean reward: {summary['ile_p1']:.3f}; "
        f"report written to {Path(index).resolve()}"
    )
    return Path(index)
