"""TRPO solver: cold vs warm solve times, re-solve rate and PolicyWalk throughput.

For each problem (thesis Object-World settings 2 and 5, and a 25×25 = 625-state variant, all
with K = 16 candidates and the exact lifted tensor):

* **cold** — a solve from fresh parameters for the true reward, as the kernel's host callback
  runs it: behaviour cloning onto the lifted optimum, ``cold_iterations`` TRPO iterations,
  then the Monte Carlo ``T_π``, ``(I − γT_π)⁻¹`` and the random-walk candidates' rows;
* **warm** — the same after a one-step reward change ``R + δ e_j`` (δ = 0.05), warm-started
  from the cold policy as the kernel does it (the improvement step towards the candidates
  that lead under the new reward, at most ``warm_iterations`` TRPO iterations — fewer once
  an iteration gains less than ``warm_tol`` — then the same cache).
  The target is warm ≤ 10% of cold. The TRPO part alone is shown too (``trpo``);
* **PolicyWalk** — a jitted chain (``lax.scan`` over a block of proposals, compile and a first
  block excluded) with δ = 0.05, α = 5, a uniform prior on [−1, 1]: re-solves per 1,000
  proposals and proposals per second (and, for scale, the rate of the same chain with the
  staleness check switched off: the kernel's own cost per proposal).

Every number is wall-clock on this machine's CPU (torch and XLA on one thread each).
Run: ``python benchmarks/trpo.py [--proposals N] [--large-proposals N]``.
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import replace

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault(
    "XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from birl.domains import objectworld  # noqa: E402
from birl.inference import PolicyWalk  # noqa: E402
from birl.inference.trpo import TRPOConfig, TRPOSolver  # noqa: E402
from birl.inference.trpo_kernel import (  # noqa: E402
    assemble_state,
    improvement_targets,
    num_parameters,
    policy_inputs,
    rank_one_update,
)
from birl.models import birl_model  # noqa: E402


def solve_times(world, solver, *, delta=0.05, seed=0, repeats=3):
    """``(cold, warm, cold_trpo, warm_trpo)`` seconds of host solves (see the docstring).

    After one untimed warm-up solve; cold is the best of two, warm the median of ``repeats``.
    """
    problem, reward = world.problem, world.true_reward
    n_params = num_parameters(policy_inputs(problem).shape[1], solver.config.hidden_sizes)
    solver.solve(problem, reward, seed=seed, iterations=1)  # torch / L-BFGS warm-up

    def timed(*args):
        t0 = time.perf_counter()
        out = solver.resolve_on_host(problem, *args)
        return time.perf_counter() - t0, out

    colds = [timed(False, np.zeros(n_params), reward, seed + i) for i in range(2)]
    t_cold, cold = min(colds, key=lambda c: c[0])
    j = problem.num_states // 2
    moved = reward.copy()
    moved[j] += delta
    # the kernel's improvement targets for the moved reward, from the cold policy's cache
    dtype = problem.transition.dtype
    state = assemble_state(problem, jnp.asarray(reward, dtype), cold[:-1],
                           baseline=solver.config.staleness_baseline)  # fmt: skip
    state = rank_one_update(problem, state, j, jnp.asarray(delta, dtype))
    targets = np.asarray(improvement_targets(problem, state, jnp.asarray(moved, dtype),
                                             solver.config))  # fmt: skip
    t_warm = float(
        np.median([timed(True, cold[0], moved, seed + 10 + i, targets)[0] for i in range(repeats)])
    )
    cold_trpo = solver.solve(problem, reward, seed=seed)
    warm_trpo = solver.solve(problem, moved, seed=seed + 1, params=cold_trpo.params)
    return t_cold, t_warm, cold_trpo.seconds, warm_trpo.seconds


def chain_rate(world, solver, *, num, key=0):
    """``(re-solves per 1,000 proposals, proposals/s, acceptance)`` of a jitted chain."""
    demos = world.demonstrations(jax.random.key(1))
    kernel = PolicyWalk(birl_model, solver=solver, step_size=0.05)
    args, kwargs = (world.problem, demos), dict(prior="uniform", r_max=1.0, alpha=5.0)
    state = kernel.init(jax.random.key(key), 0, None, args, kwargs)

    @jax.jit
    def block(state):
        def body(st, _):
            st = kernel.sample(st, args, kwargs)
            return st, (st.solver_called, st.is_accepted)

        return jax.lax.scan(body, state, None, length=num)

    state, _ = jax.block_until_ready(block(state))  # compile + a first block
    t0 = time.perf_counter()
    state, (called, accepted) = jax.block_until_ready(block(state))
    dt = time.perf_counter() - t0
    return 1000.0 * float(np.mean(called)), num / dt, float(np.mean(accepted))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--proposals", type=int, default=1000, help="per block, settings 2 and 5")
    ap.add_argument("--large-proposals", type=int, default=200, help="per block, 625 states")
    args = ap.parse_args()
    cases = [
        ("setting 2 (5×5, S=25)", objectworld.thesis(setting=2, seed=0), args.proposals),
        ("setting 5 (10×10, S=100)", objectworld.thesis(setting=5, seed=0), args.proposals),
        (
            "25×25 (S=625)",
            objectworld.thesis(n=25, num_colour1=8, num_colour2=8, num_trajectories=50, seed=0),
            args.large_proposals,
        ),
    ]
    config = TRPOConfig()
    print(f"jax {jax.__version__}; TRPO: {config.cold_iterations} cold / "
          f"{config.warm_iterations} warm iterations, batch {config.batch_size}")  # fmt: skip
    rows = []
    for name, world, num in cases:
        solver = TRPOSolver(world.simulator, config=config)
        cold, warm, cold_trpo, warm_trpo = solve_times(world, solver)
        per_1000, rate, acc = chain_rate(world, solver, num=num)
        never = TRPOSolver(world.simulator, config=replace(config, staleness_tol=1e9))
        _, bare, _ = chain_rate(world, never, num=num)
        rows.append((name, cold, warm, per_1000, rate, bare))
        print(
            f"{name:26s} cold {cold:6.2f} s | warm {warm:5.2f} s ({100 * warm / cold:4.1f}% of "
            f"cold; trpo alone {warm_trpo:5.2f} / {cold_trpo:5.2f} s) | re-solves/1000 "
            f"proposals {per_1000:6.1f} | {rate:7.1f} proposals/s (accept {acc:.2f}; "
            f"{bare:7.0f}/s without re-solves)",
            flush=True,
        )
    return rows


if __name__ == "__main__":
    main()
