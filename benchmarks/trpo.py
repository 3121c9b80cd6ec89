"""TRPO solver and the TRPO chain: likelihood noise, cold solves, delayed acceptance.

On thesis Object-World settings (K = 16, exact lifted tensor, α = 5, uniform prior on [−1, 1]):

* **noise** — the demonstrations' log-likelihood at the true reward, scored with the ``Q`` of
  10 TRPO solves. *Before*: the former chain's solver (lifted start, single-path batch, Monte
  Carlo ``T_π``), each solve with fresh random numbers, as each re-solve of that chain drew
  them (``resolve="warm"``). *After*: ``Q_TRPO(R)`` (``resolve="scratch"``) of one chain,
  solved 10 times from scratch without the memo — bit-equal, so sd 0 — and, for scale, of
  10 chains' seeds (each chain has its own target; their spread is the solver's randomness).
* **cold** — a cold solve for the true reward from the random and the lifted start: seconds
  and the relative L1 gap of ``V`` (closed-form ``T_π``) to the lifted optimum.
* **warm re-solve cache** — on the 625-state, K = 32 thesis world, the random-walk
  candidates' Monte Carlo rows of a ``resolve="warm"`` re-solve (11 sites × 625 states):
  each drawn on its own (``cache_pooling=1``, 200 samples a site) against one pool shared by
  multiple importance sampling (the default ``cache_pooling=3``, 67 a site): seconds,
  simulator calls, the rows' mean L1 error against the closed-form rows and their median
  effective sample size; then a whole warm re-solve (TRPO iterations included) both ways.
* **delayed acceptance** — a chain of :class:`~birl.inference.DelayedAcceptance` (lattice
  step ``--step-size``, random-init TRPO): the share of proposals that reach stage 2, TRPO
  solves per 1,000 proposals, acceptance and proposals per second.

Wall-clock on this machine's CPU (torch and XLA on one thread each).
Run: ``python benchmarks/trpo.py [--settings 1,2] [--proposals N] [--solves N]
[--step-size δ] [--only-chain] [--only-cache]``.
"""

from __future__ import annotations

import argparse
import math
import os
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault(
    "XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from birl.domains import objectworld  # noqa: E402
from birl.inference.delayed_acceptance import delayed_acceptance  # noqa: E402
from birl.inference.solvers.trpo import TRPOConfig, TRPOSolver  # noqa: E402
from birl.inference.solvers.trpo_cache import coupled_rows, pooled_rows  # noqa: E402
from birl.inference.solvers.trpo_config import walk_reach  # noqa: E402
from birl.inference.solvers.trpo_policy import (  # noqa: E402
    num_parameters,
    policy_inputs,
    policy_means,
)
from birl.inference.solvers.trpo_transition import thesis_policy_transition  # noqa: E402
from birl.models import birl_model, log_likelihood, policy_iteration  # noqa: E402

#: The solver as the former chain ran it: lifted start, single-path rollouts, Monte Carlo T_π.
LEGACY = TRPOConfig(
    resolve="warm", sampling="paths", init_policy="lifted", explore_fraction=0.0,
    onehot_max_states=0, staleness_baseline=True,
)  # fmt: skip


def _q(problem, reward, t_pi):
    v = np.linalg.solve(np.eye(problem.num_states) - problem.gamma * t_pi, reward)
    return reward[:, None] + problem.gamma * np.asarray(problem.transition, float) @ v


def likelihood_noise(world, demos, *, solves):
    """``(sd before, sd after one chain, sd across chains)`` of the log-likelihood at R_true."""
    problem, r = world.problem, world.true_reward

    def ll(q):
        return float(log_likelihood(problem, demos, jnp.asarray(q, jnp.float32), alpha=5.0))

    legacy = TRPOSolver(world.simulator, config=LEGACY, policy_transition=None)
    n_params = num_parameters(policy_inputs(problem, LEGACY).shape[1], LEGACY.hidden_sizes)
    before = [
        ll(_q(problem, r, np.asarray(legacy.resolve_on_host(problem, False, np.zeros(n_params),
                                                             r, seed).policy_transition, float)))
        for seed in range(solves)
    ]  # fmt: skip
    solver = TRPOSolver(world.simulator, config=TRPOConfig(init_policy="random", memo_size=0))
    after = [ll(solver.q_function(problem, r, seed=7)) for _ in range(solves)]
    chains = [ll(solver.q_function(problem, r, seed=seed)) for seed in range(solves)]
    return float(np.std(before)), float(np.std(after)), float(np.std(chains))


def cold_solves(world):
    """``{start: (seconds, relative L1 gap of V)}`` for the random and the lifted start."""
    problem, r = world.problem, world.true_reward
    v_star = np.asarray(policy_iteration(problem, r)[1], float)
    out = {}
    for start in ("random", "lifted"):
        cfg = TRPOConfig(init_policy=start)
        res = TRPOSolver(world.simulator, config=cfg).solve(problem, r, seed=1)
        means, std = policy_means(problem, res.params, cfg)
        t_pi = thesis_policy_transition(world.config)(means, std)
        v = np.linalg.solve(np.eye(problem.num_states) - problem.gamma * t_pi, r)
        out[start] = (res.seconds, float(np.abs(v - v_star).sum() / np.abs(v_star).sum()))
    return out


def da_chain(world, demos, *, proposals, step_size=0.1, block=50, key=0):
    """``(stage-2 share, TRPO solves per 1,000 proposals, acceptance, proposals/s)``."""
    from numpyro.infer.util import log_density

    problem = world.problem
    kw = dict(prior="uniform", r_max=1.0, alpha=5.0)

    def lp(reward, q):
        return log_density(birl_model, (problem, demos), {**kw, "q_values": q},
                           {"reward": reward})[0]  # fmt: skip

    solver = TRPOSolver(world.simulator, config=TRPOConfig(init_policy="random"))
    init, step = delayed_acceptance(problem=problem, trpo_solver=solver, log_density_fn=lp,
                                    step_size=step_size, lower=-1.0, upper=1.0)  # fmt: skip
    k_init, k_lat, k_run = jax.random.split(jax.random.key(key), 3)
    m = round(1.0 / step_size)
    state = init(k_init, jax.random.randint(k_lat, (problem.num_states,), -m, m + 1))

    @jax.jit
    def run(st, k):
        def body(s, kk):
            s, info = step(kk, s)
            return s, (info.passed_first, info.is_accepted, info.trpo_solved)

        return jax.lax.scan(body, st, jax.random.split(k, block))

    stats, t0 = [], time.perf_counter()
    for b in range(max(1, proposals // block)):
        state, out = jax.block_until_ready(run(state, jax.random.fold_in(k_run, b)))
        stats.append(np.asarray(out))
    dt = time.perf_counter() - t0
    passed, accepted, solved = np.concatenate(stats, axis=1)
    n = passed.size
    return float(passed.mean()), 1000.0 * solved.sum() / n, float(accepted.mean()), n / dt


def warm_cache(*, reps=3):
    """The random walk's rows of a warm re-solve on S = 625, each site alone vs pooled (MIS)."""
    world = objectworld.thesis(n=25, num_colour1=8, num_colour2=8, num_candidates=32, seed=0)
    problem, S = world.problem, world.num_states
    space, sigma = problem.action_space, problem.sigma
    pooled_cfg = TRPOConfig(resolve="warm")
    alone_cfg = TRPOConfig(resolve="warm", cache_pooling=1.0)
    r, h = walk_reach(pooled_cfg.walk_steps), pooled_cfg.walk_step_size
    n_params = num_parameters(policy_inputs(problem, pooled_cfg).shape[1],
                              pooled_cfg.hidden_sizes)  # fmt: skip
    params = 0.1 * np.random.default_rng(0).standard_normal(n_params)
    means, _ = policy_means(problem, params, pooled_cfg)
    sites = space.wrap(means)[:, None] + h * np.arange(-r, r + 1)[None, :]
    C = sites.shape[1]
    exact_of = thesis_policy_transition(world.config)
    exact = np.stack([exact_of(sites[:, c], sigma) for c in range(C)], axis=1)
    n_alone = alone_cfg.cache_samples
    n_pool = math.ceil(n_alone / pooled_cfg.cache_pooling)
    out = {}
    for name, fn, n in (("alone", coupled_rows, n_alone), ("pooled", pooled_rows, n_pool)):
        times, errs, ess = [], [], float(n)
        for seed in range(reps):
            t0 = time.perf_counter()
            rows = fn(world.simulator, space, sites, [sigma] * C, n, seed)
            times.append(time.perf_counter() - t0)
            errs.append(np.abs(rows - exact).sum(-1).mean())
        if name == "pooled":
            ess = float(np.median(pooled_rows(world.simulator, space, sites, [sigma] * C, n, 0,
                                              return_ess=True)[1]))  # fmt: skip
        out[name] = (float(np.median(times)), S * C * n, float(np.mean(errs)), ess)
    resolve = {}
    for name, cfg in (("alone", alone_cfg), ("pooled", pooled_cfg)):
        solver = TRPOSolver(world.simulator, config=cfg)
        times = []
        for seed in range(reps):
            t0 = time.perf_counter()
            solver.resolve_on_host(problem, True, params, world.true_reward, seed)
            times.append(time.perf_counter() - t0)
        resolve[name] = float(np.median(times))
    return out, resolve


def report_cache(reps):
    """Print :func:`warm_cache`."""
    rows, resolve = warm_cache(reps=reps)
    print(f"warm re-solve cache, S = 625, 11 walk sites (median of {reps}):", flush=True)
    for name, (sec, calls, err, ess) in rows.items():
        print(f"  {name:6s}: {sec:.3f} s, {calls:,} simulator calls, rows' mean L1 error "
              f"{err:.4f}, median effective samples per row {ess:.0f}", flush=True)  # fmt: skip
    a, p = rows["alone"], rows["pooled"]
    print(f"  pooled/alone: {a[0] / p[0]:.2f}x faster, {a[1] / p[1]:.2f}x fewer simulator "
          f"calls, L1 error ratio {p[2] / a[2]:.2f}", flush=True)  # fmt: skip
    print(f"  whole warm re-solve: alone {resolve['alone']:.3f} s, pooled "
          f"{resolve['pooled']:.3f} s ({resolve['alone'] / resolve['pooled']:.2f}x)",
          flush=True)  # fmt: skip


def report_solves(world, demos, setting, solves):
    """Print the likelihood noise and the cold solves of one setting."""
    before, after, chains = likelihood_noise(world, demos, solves=solves)
    print(f"setting {setting}: log-likelihood sd at R_true over {solves} solves — "
          f"before {before:.3f} nats, after {after:.3f} (one chain), {chains:.3f} across "
          f"chains' seeds", flush=True)  # fmt: skip
    cold = cold_solves(world)
    print("  cold solves: " + ", ".join(
        f"{k} start {s:.2f} s, V gap {100 * g:.2f}%" for k, (s, g) in cold.items()
    ), flush=True)  # fmt: skip


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--settings", default="1,2")
    ap.add_argument("--proposals", type=int, default=400, help="delayed-acceptance proposals")
    ap.add_argument("--solves", type=int, default=10, help="solves of the noise measurement")
    ap.add_argument("--step-size", type=float, default=0.1, help="lattice step (divides 1)")
    ap.add_argument("--only-chain", action="store_true", help="the delayed-acceptance chain only")
    ap.add_argument("--only-cache", action="store_true", help="the warm re-solve cache only")
    ap.add_argument("--reps", type=int, default=3, help="repeats of the cache timings")
    args = ap.parse_args()
    print(f"jax {jax.__version__}")
    if not args.only_chain:
        report_cache(args.reps)
    if args.only_cache:
        return
    for setting in [int(s) for s in args.settings.split(",")]:
        world = objectworld.thesis(setting=setting, seed=0)
        demos = world.demonstrations(jax.random.key(1))
        if not args.only_chain:
            report_solves(world, demos, setting, args.solves)
        share, per_1000, acc, rate = da_chain(
            world, demos, proposals=args.proposals, step_size=args.step_size
        )
        print(f"setting {setting}: delayed acceptance (δ = {args.step_size:g}): stage-2 share "
              f"{share:.3f}, TRPO solves per 1,000 proposals {per_1000:.0f}, acceptance "
              f"{acc:.3f}, {rate:.1f} proposals/s", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
