"""BIRL with TRPO vs BIRL with the exact solver: ILE on thesis Object-World settings 1–2.

For each trial (a fresh placement and demonstrations from its seed) both chains run on the
same demonstrations: PolicyWalk + ExactSolver, and the delayed-acceptance chain whose target
is the TRPO posterior (:class:`~birl.inference.DelayedAcceptance`: the exact lifted
posterior screens, ``Q_TRPO`` of a random-init TRPO solve decides), 2 chains each, the same
number of iterations and the same fixed lattice step. Printed per setting: the mean ILE
(p = 1, under the true reward) of the exact optimal policy for each chain's posterior-mean
reward, the ILE of the TRPO policy itself (a cold TRPO solve for the TRPO chain's
posterior-mean reward, its value under the true reward estimated with 20,000 Monte Carlo
samples per state), and the ratio TRPO / exact. Target (TRPO issue): within 25%.

Run: ``python benchmarks/trpo_ile.py [--trials 10] [--warmup 100] [--samples 400]``.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault(
    "XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
)

import jax  # noqa: E402
import numpy as np  # noqa: E402
from numpyro.infer import MCMC  # noqa: E402

from birl.domains import objectworld  # noqa: E402
from birl.inference import DelayedAcceptance, ExactSolver, PolicyWalk  # noqa: E402
from birl.inference.solvers.trpo import TRPOConfig, TRPOSolver  # noqa: E402
from birl.inference.solvers.trpo_policy import trpo_policy_value  # noqa: E402
from birl.models import birl_model  # noqa: E402
from birl.reports import ile, policy_value  # noqa: E402
from birl.reports.metrics import optimal_policy  # noqa: E402


def chain(kernel, world, demos, key, warmup, samples):
    mcmc = MCMC(
        kernel,
        num_warmup=warmup,
        num_samples=samples,
        num_chains=2,
        chain_method="sequential",
        progress_bar=False,
    )
    mcmc.run(key, world.problem, demos, prior="uniform", r_max=1.0, alpha=5.0)
    return mcmc


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=100)
    ap.add_argument("--samples", type=int, default=400)
    ap.add_argument("--settings", default="1,2")
    args = ap.parse_args()
    config = TRPOConfig(init_policy="random")
    print(f"{args.trials} trials, 2 chains × ({args.warmup} + {args.samples}) iterations each")
    for setting in [int(s) for s in args.settings.split(",")]:
        rows = []
        t0 = time.perf_counter()
        for trial in range(args.trials):
            # every trial compiles its own chains (the problem is a constant of the program):
            # drop them, or the process runs out of memory maps after some 60 chains
            jax.clear_caches()
            world = objectworld.thesis(setting=setting, seed=trial)
            demos = world.demonstrations(jax.random.key(1000 + trial))
            key = jax.random.key(2000 + trial)
            plain = PolicyWalk(birl_model, solver=ExactSolver(), step_size=0.1,
                               adapt_step_size=False)  # fmt: skip
            exact = chain(plain, world, demos, key, args.warmup, args.samples)
            trpo_solver = TRPOSolver(world.simulator, config=config)
            da = DelayedAcceptance(birl_model, trpo_solver=trpo_solver, step_size=0.1)
            trpo = chain(da, world, demos, key, args.warmup, args.samples)
            p, r_true = world.problem, world.true_reward
            ile_exact = ile(p, r_true, np.asarray(exact.get_samples()["reward"]).mean(0))
            ile_trpo = ile(p, r_true, np.asarray(trpo.get_samples()["reward"]).mean(0))
            v_star = policy_value(p, r_true, optimal_policy(p, r_true))
            # the TRPO learner's own policy: a cold TRPO solve for the TRPO chain's
            # posterior-mean reward, valued under the true reward (20,000 samples per state)
            r_mean = np.asarray(trpo.get_samples()["reward"], float).mean(0)
            solved = trpo_solver.solve(p, r_mean, seed=3000 + trial)
            v_trpo = trpo_policy_value(p, r_true, solved.params, simulator=world.simulator,
                                       rng=np.random.default_rng(trial), config=config,
                                       num_samples=20000)  # fmt: skip
            ile_policy = float(np.abs(v_star - v_trpo).sum())
            calls = int(np.asarray(trpo.get_extra_fields()["trpo_solved"]).sum())
            rows.append((ile_exact, ile_trpo, ile_policy, calls))
            print(
                f"  setting {setting} trial {trial}: ILE exact {ile_exact:.3f}, TRPO chain "
                f"{ile_trpo:.3f}, TRPO policy {ile_policy:.3f}, TRPO solves {calls}",
                flush=True,
            )
        r = np.asarray(rows)
        med = np.median(r, axis=0)
        print(
            f"setting {setting}: mean ILE exact {r[:, 0].mean():.3f} | TRPO chain "
            f"{r[:, 1].mean():.3f} (ratio {r[:, 1].mean() / r[:, 0].mean():.2f}) | TRPO policy "
            f"{r[:, 2].mean():.3f} | medians {med[0]:.3f} / {med[1]:.3f} / {med[2]:.3f} | "
            f"TRPO solves per trial {r[:, 3].mean():.0f} | wall {time.perf_counter() - t0:.0f} s",
            flush=True,
        )


if __name__ == "__main__":
    main()
