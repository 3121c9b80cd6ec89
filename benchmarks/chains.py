"""Chains side by side: ``run_until_converged`` with ``chain_method="parallel"`` against
``"sequential"``, end to end as a user calls it.

For each problem (thesis Object-World setting 2, 100 states; Levine n = 16, 256 states), one
call of each chain method compiles the programs, then both run the same fixed-length job
(4 chains × (5,000 warm-up + 20,000) iterations, one round: ``max_samples = num_samples``),
alternated, ``--repeats`` times each. Printed: seconds, proposals per second over the four
chains, the ratio, the XLA pool threads and the chains run at once
(:func:`birl.inference.nuts.available_cores`), and whether the two draws agree bit for bit.

Run: ``python benchmarks/chains.py [--repeats 2] [--samples 20000] [--warmup 5000]``.
"""

from __future__ import annotations

import argparse
import os
import time
import warnings

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import numpy as np  # noqa: E402

from birl.domains import objectworld  # noqa: E402
from birl.inference.converge import NotConvergedWarning, run_until_converged  # noqa: E402
from birl.inference.nuts import available_cores  # noqa: E402
from birl.models import birl_model  # noqa: E402
from birl.xla_threads import xla_cpu_threads  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--samples", type=int, default=20_000)
    ap.add_argument("--warmup", type=int, default=5_000)
    args = ap.parse_args()
    print(
        f"jax {jax.__version__}, XLA CPU pool threads {xla_cpu_threads()}, chains at once "
        f"{available_cores()}"
    )
    cases = [
        ("thesis setting 2 (S=100)", objectworld.thesis(setting=2, seed=0), 0.1, {}),
        ("Levine n=16 (S=256)", objectworld.levine(n=16, seed=0), 0.5, {"r_max": 10.0}),
    ]
    for name, world, step, extra in cases:
        demos = world.demonstrations(jax.random.key(1), num_trajectories=16, length=8)
        job = dict(rng_key=jax.random.key(0), num_warmup=args.warmup, num_samples=args.samples,
                   max_samples=args.samples, thinning=20, step_size=step, alpha=5.0, warn=False,
                   **extra)  # fmt: skip
        small = dict(job, num_warmup=10, num_samples=200, max_samples=200, thinning=10)
        for method in ("sequential", "parallel"):  # compile (and prime) both
            run_until_converged(birl_model, world.problem, demos, chain_method=method, **small)
        times = {"sequential": [], "parallel": []}
        runs = {}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NotConvergedWarning)
            for _ in range(args.repeats):
                for method in times:
                    t0 = time.perf_counter()
                    runs[method] = run_until_converged(
                        birl_model, world.problem, demos, chain_method=method, **job
                    )
                    times[method].append(time.perf_counter() - t0)
        same = np.array_equal(runs["sequential"].run.reward, runs["parallel"].run.reward)
        proposals = 4 * (args.warmup + args.samples)
        seq, par = min(times["sequential"]), min(times["parallel"])
        print(
            f"{name}: 4 chains x ({args.warmup:,} + {args.samples:,})\n"
            f"  sequential {seq:6.2f} s ({proposals / seq:9,.0f} proposals/s)  "
            f"[{', '.join(f'{t:.2f}' for t in times['sequential'])}]\n"
            f"  parallel   {par:6.2f} s ({proposals / par:9,.0f} proposals/s)  "
            f"[{', '.join(f'{t:.2f}' for t in times['parallel'])}]\n"
            f"  parallel / sequential x{seq / par:.2f}; draws bit for bit equal: {same}; "
            f"worst R-hat {runs['parallel'].summary.rhat_max:.3f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
