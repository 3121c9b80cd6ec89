"""Minimum bulk ESS per second of NUTS (:func:`birl.inference.run_nuts`) on BIRL posteriors.

Problems: Levine's Object-World with n = 16 (256 states, 5 actions, 16 × 8 demonstrated pairs)
and the thesis Object-World setting 5 (100 states, 16 candidates, 20 × 4 pairs). For each it
prints

* the cost of ``log p(D | R)`` and its gradient by ``jax.grad`` through
  :func:`birl.models.optimal_q` (policy iteration) and through
  :func:`birl.inference.differentiable_q` (its implicit derivative), both compiled, the
  latter also with a convergence check after every sweep (the reference: the package checks
  every ``SWEEPS_PER_CHECK``-th);
* NUTS: chains × (warm-up + draws), the wall-clock seconds of the chains (compilation
  excluded, warm-up included; ``--chain-method parallel``, the default, runs one chain per
  core, ``sequential`` all on one core), NUTS iterations per second, mean leapfrog steps, the
  worst split R-hat and the minimum bulk ESS over the reward's states, min-ESS per second of
  wall time and per core-second (wall time × the cores the chains ran on).

Usage::

    python benchmarks/ess_nuts.py [--problems levine16 thesis5] [--warmup 500] [--samples 1000]
        [--chain-method parallel|sequential] [--target-accept 0.8 0.65] [--reference]
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from birl.domains import objectworld
from birl.inference import differentiable_q, implicit_q, run_nuts
from birl.inference.nuts import available_cores
from birl.models import log_likelihood, optimal_q
from birl.reports.diagnostics import run_diagnostics

PROBLEMS = {
    "levine16": lambda seed: objectworld.levine(n=16, seed=seed),
    "thesis5": lambda seed: objectworld.thesis(setting=5, seed=seed),
}


def _per_call(fn, x, repeats=200):
    jax.block_until_ready(fn(x))
    start = time.perf_counter()
    for _ in range(repeats):
        out = fn(x)
    jax.block_until_ready(out)
    return (time.perf_counter() - start) / repeats


def gradient_costs(problem, demos, alpha):
    """Seconds per compiled ``value_and_grad`` of the log likelihood, by solver."""
    r = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, problem.num_states))
    r = r.astype(problem.transition.dtype)
    out = {}
    every = implicit_q.SWEEPS_PER_CHECK
    for name, q_fn, per_check in (
        ("jax.grad(optimal_q)", optimal_q, every),
        ("differentiable_q, check every sweep", differentiable_q, 1),
        (f"differentiable_q, every {every}th", differentiable_q, every),
    ):
        implicit_q.SWEEPS_PER_CHECK = per_check  # read when the program is traced
        try:
            fn = jax.jit(
                jax.value_and_grad(
                    lambda r, q_fn=q_fn: log_likelihood(problem, demos, q_fn(problem, r), alpha)
                )
            )
            out[name] = _per_call(fn, r)
        finally:
            implicit_q.SWEEPS_PER_CHECK = every
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problems", nargs="+", default=list(PROBLEMS), choices=list(PROBLEMS))
    ap.add_argument("--warmup", type=int, default=500)
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--chains", type=int, default=4)
    ap.add_argument("--alpha", type=float, default=5.0)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1000])
    ap.add_argument("--chain-method", default="parallel", choices=["parallel", "sequential"])
    ap.add_argument(
        "--target-accept",
        type=float,
        nargs="+",
        default=[0.8, 0.65],
        help="dual-averaging targets to run (0.8 is numpyro's and run_nuts's default)",
    )
    ap.add_argument("--max-tree-depth", type=int, default=10)
    ap.add_argument(
        "--reference",
        action="store_true",
        help="also run the same chains as before this release (all on one core, a convergence "
        "check after every sweep) and print the ratio",
    )
    args = ap.parse_args(argv)
    cores = min(args.chains, available_cores()) if args.chain_method == "parallel" else 1
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}; alpha = {args.alpha}; "
          f"chains {args.chain_method} on {cores} core(s)")  # fmt: skip
    for name in args.problems:
        for seed in args.seeds:
            world = PROBLEMS[name](seed)
            problem = world.problem.replace(features=None, info={})
            demos = world.demonstrations(jax.random.key(seed))
            costs = gradient_costs(problem, demos, args.alpha)
            print(f"\n{name} (seed {seed}): {problem}, {demos.num_pairs} pairs")
            for k, v in costs.items():
                print(f"  log-likelihood value+gradient, {k:36s} {1e3 * v:8.3f} ms")
            every = implicit_q.SWEEPS_PER_CHECK
            ratio = (
                costs["differentiable_q, check every sweep"]
                / costs[f"differentiable_q, every {every}th"]
            )
            print(f"  checking every {every}th sweep: {ratio:.2f}x faster")
            runs = {}
            for target in args.target_accept:
                runs[target] = _nuts(problem, demos, seed, args, args.chain_method, target)
                print(f"  target acceptance {target}:")
                _print_run(args, *runs[target], cores)
            if args.reference:
                every = implicit_q.SWEEPS_PER_CHECK
                implicit_q.SWEEPS_PER_CHECK = 1
                try:
                    target = args.target_accept[0]
                    ref, ref_diag = _nuts(problem, demos, seed, args, "sequential", target)
                finally:
                    implicit_q.SWEEPS_PER_CHECK = every
                print(f"  reference (target acceptance {target}, sequential chains, a check after "
                      "every sweep):")  # fmt: skip
                _print_run(args, ref, ref_diag, 1)
                run, diag = runs[target]
                rate = diag["ess_bulk_min"] / run.sampling_time
                ref_rate = ref_diag["ess_bulk_min"] / ref.sampling_time
                print(f"  min-ESS/s against the reference: {rate / ref_rate:.2f}x")


def _nuts(problem, demos, seed, args, chain_method, target):
    run = run_nuts(
        problem,
        demos,
        rng_key=jax.random.key(seed),
        num_warmup=args.warmup,
        num_samples=args.samples,
        num_chains=args.chains,
        alpha=args.alpha,
        chain_method=chain_method,
        target_accept_prob=target,
        max_tree_depth=args.max_tree_depth,
    )
    return run, run_diagnostics({"reward": run.reward})


def _print_run(args, run, diag, cores):
    iters = args.chains * (args.warmup + args.samples)
    steps = float(np.mean(run.sample_stats["num_steps"]))
    print(
        f"  NUTS {args.chains} x ({args.warmup} + {args.samples}): compile "
        f"{run.compile_time:.1f} s, sampling {run.sampling_time:.1f} s, "
        f"{iters / run.sampling_time:.1f} it/s, {steps:.1f} leapfrog steps/it, "
        f"{int(run.sample_stats['diverging'].sum())} divergences"
    )
    print(
        f"  worst R-hat {diag['rhat_max']:.4f}, min bulk ESS {diag['ess_bulk_min']:.0f}, "
        f"min tail ESS {diag['ess_tail_min']:.0f}; min-ESS/s "
        f"{diag['ess_bulk_min'] / run.sampling_time:.1f} (wall), "
        f"{diag['ess_bulk_min'] / (run.sampling_time * cores):.1f} (per core-second)"
    )


if __name__ == "__main__":
    main()
