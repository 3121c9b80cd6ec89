"""ILE of converged BIRL posteriors against the likelihood's α (fixed 1, 5, 20, or inferred).

Thesis Object-World, one setting, worlds from training seeds (not the table's trial seeds):
for each world, :func:`birl.inference.converge.run_until_converged` (4 chains, adapted
step) with α fixed at 1, 5 and 20, and with α under the hyperprior ``LogNormal(log 5, 1)``.
Prints, per α, the mean and median ILE (p = 1) of the posterior-mean reward, the share of
converged runs, the worst R-hat, and the posterior median of α when it is inferred.

    python benchmarks/alpha_sensitivity.py [--setting 2] [--worlds 5]
"""

from __future__ import annotations

import argparse
import math
import time

import jax
import jax.numpy as jnp
import numpy as np
import numpyro.distributions as dist

from birl.domains import objectworld
from birl.inference.converge import run_until_converged
from birl.models import birl_model
from birl.reports import ile


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--setting", type=int, default=2)
    ap.add_argument("--worlds", type=int, default=5)
    ap.add_argument("--first-seed", type=int, default=5000, help="training seeds from here")
    ap.add_argument("--max-samples", type=int, default=160_000)
    args = ap.parse_args()
    alphas = {
        "1": 1.0,
        "5": 5.0,
        "20": 20.0,
        "inferred": dist.LogNormal(math.log(5.0), 1.0),
    }
    rows = {name: [] for name in alphas}
    for w in range(args.worlds):
        seed = args.first_seed + w
        world = objectworld.thesis(setting=args.setting, seed=seed)
        demos = world.demonstrations(jax.random.key(seed + 1))
        problem = world.problem.replace(features=None, info={})
        for name, alpha in alphas.items():
            t0 = time.perf_counter()
            out = run_until_converged(
                birl_model,
                problem,
                demos,
                rng_key=jax.random.key(seed + 2),
                num_warmup=5000,
                num_samples=20000,
                max_samples=args.max_samples,
                thinning=20,
                warn=False,
                prior="uniform",
                r_max=1.0,
                alpha=alpha,
            )
            mean = jnp.asarray(out.run.reward.reshape(-1, problem.num_states).mean(0))
            a_med = float(np.median(out.run.alpha)) if out.run.alpha is not None else float("nan")
            rows[name].append(
                (
                    float(ile(world.problem, world.true_reward, mean, p=1)),
                    out.converged,
                    out.summary.rhat_max,
                    a_med,
                )
            )
            print(
                f"world {seed} α={name:8s} ILE {rows[name][-1][0]:7.3f} "
                f"{out.summary.message()} ({out.num_samples} it/chain, "
                f"{time.perf_counter() - t0:.0f} s)"
                + (f", posterior median α {a_med:.1f}" if out.run.alpha is not None else ""),
                flush=True,
            )
    print(f"\nsetting {args.setting}, {args.worlds} worlds (seeds {args.first_seed}…)")
    print("| α | mean ILE (p=1) | median ILE | converged | worst R-hat | median α |")
    print("| --- | --- | --- | --- | --- | --- |")
    for name, r in rows.items():
        x = np.array([v[0] for v in r])
        conv = np.mean([v[1] for v in r])
        worst = max(v[2] for v in r)
        a = np.median([v[3] for v in r])
        a_text = "–" if not np.isfinite(a) else f"{a:.1f}"
        print(
            f"| {name} | {x.mean():.3f} | {np.median(x):.3f} | {100 * conv:.0f}% | "
            f"{worst:.3f} | {a_text} |"
        )


if __name__ == "__main__":
    main()
