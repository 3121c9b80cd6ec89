"""Effective samples per second: tuned PolicyWalk against the fixed-step PolicyWalk.

For each problem, two chains of the compiled PolicyWalk + ExactSolver (run one after the
other through :func:`birl.inference.checkpoint.run_policywalk`), compile excluded (a short
call with the same block size compiles first): the fixed lattice step the package used
before adaptation, and the step adapted during warm-up (target acceptance 0.3, with the shift
move and the redraw move). Prints proposals/s, the minimum bulk ESS over states and min-ESS
per second of one core, and the ratio tuned / fixed measured in the same process.

    python benchmarks/ess.py [--samples 1000000] [--variants fixed tuned per-state]

A million iterations per chain by default: at 100,000 the Levine chains (256 states, box ±10)
are far shorter than their autocorrelation time and the ratio is noise (0.9–1.4× measured).
About 10 minutes for the two problems up to 256 states (``--max-states 300``), about 25 with
the 625-state one.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=1")

import jax  # noqa: E402
import numpy as np  # noqa: E402

from birl.domains import objectworld  # noqa: E402
from birl.inference.checkpoint import run_policywalk  # noqa: E402
from birl.inference.convergence import ess_bulk, rank_normalised_rhat  # noqa: E402
from birl.models import birl_model  # noqa: E402

BLOCK = 500  # recorded draws per compiled block
VARIANTS = {"fixed": False, "tuned": True, "per-state": "per_state"}


def measure(problem, demos, *, step, adapt, warmup, samples, thinning, r_max, alpha, key=0):
    kw = dict(
        num_chains=2,
        thinning=thinning,
        step_size=step,
        adapt_step_size=adapt,
        # "fixed" is the kernel before adaptation: ±δ moves only, no redraw, no shift.
        redraw_prob=0.5 if adapt else 0.0,
        shift_move=adapt is True,  # per-state steps have no shift move
        checkpoint_every=BLOCK,
        prior="uniform",
        r_max=r_max,
        alpha=alpha,
    )
    # Compile with the same block size (one block of draws), then time the real run.
    run_policywalk(
        birl_model,
        problem,
        demos,
        rng_key=jax.random.key(99),
        num_warmup=warmup,
        num_samples=BLOCK * thinning,
        **kw,
    )
    t0 = time.perf_counter()
    run = run_policywalk(
        birl_model,
        problem,
        demos,
        rng_key=jax.random.key(key),
        num_warmup=warmup,
        num_samples=samples,
        **kw,
    )
    seconds = time.perf_counter() - t0
    ess = ess_bulk(run.reward)
    ess_min = float(np.nanmin(ess)) if np.all(np.isfinite(ess)) else 0.0
    rhat = float(np.nanmax(rank_normalised_rhat(run.reward)))
    proposals = 2 * (warmup + samples)
    return {
        "proposals_per_s": proposals / seconds,
        "ess_min": ess_min,
        "ess_per_s": ess_min / seconds,
        "rhat_max": rhat,
        "step": float(np.mean(run.sample_stats["step_size"])),
        "acceptance": float(np.mean(run.sample_stats["accept_prob"])),
        "seconds": seconds,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--samples", type=int, default=1_000_000, help="iterations per chain after warm-up"
    )
    ap.add_argument("--warmup", type=int, default=20_000)
    ap.add_argument("--max-states", type=int, default=10_000, help="skip larger problems")
    ap.add_argument(
        "--variants",
        nargs="+",
        default=["fixed", "tuned"],
        choices=list(VARIANTS),
        help="kernels to run: fixed (the step before adaptation, ±δ only), tuned (one adapted "
        "step, redraw and shift moves), per-state (one adapted step per state, redraw move)",
    )
    args = ap.parse_args()
    cases = []
    w = objectworld.levine(n=16, determinism=0.7, seed=0)
    demos = w.demonstrations(jax.random.key(1), num_trajectories=16, length=8)
    cases.append(("Levine n=16 (S=256, A=5)", w.problem, demos, 0.5, 10.0))
    w = objectworld.thesis(setting=5, seed=0)
    demos = w.demonstrations(jax.random.key(1))
    cases.append(("thesis setting 5 (S=100, K=16)", w.problem, demos, 0.1, 1.0))
    w = objectworld.thesis(n=25, num_colour1=8, num_colour2=8, num_candidates=32, seed=0)
    demos = w.demonstrations(jax.random.key(1), num_trajectories=50, length=4)
    cases.append(("thesis 25x25 (S=625, K=32)", w.problem, demos, 0.05, 1.0))
    print(f"jax {jax.__version__}; 2 chains one after the other, compile excluded")
    for name, problem, demos, step, r_max in cases:
        if problem.num_states > args.max_states:
            continue
        problem = problem.replace(features=None, info={})
        out = {}
        for label in args.variants:
            adapt = VARIANTS[label]
            out[label] = measure(
                problem,
                demos,
                step=step,
                adapt=adapt,
                warmup=args.warmup,
                samples=args.samples,
                thinning=20,
                r_max=r_max,
                alpha=5.0,
            )
            r = out[label]
            print(
                f"{name:32s} {label}: step {r['step']:.3f} acc {r['acceptance']:.2f} "
                f"{r['proposals_per_s']:9,.0f} prop/s | min bulk ESS {r['ess_min']:7.1f} "
                f"| {r['ess_per_s']:8.2f} min-ESS/s | worst R-hat {r['rhat_max']:.3f}",
                flush=True,
            )
        if "fixed" not in out:
            continue
        for label in out:
            if label != "fixed":
                ratio = out[label]["ess_per_s"] / max(out["fixed"]["ess_per_s"], 1e-12)
                print(f"{name:32s} {label} / fixed min-ESS/s: {ratio:.1f}x", flush=True)


if __name__ == "__main__":
    main()
