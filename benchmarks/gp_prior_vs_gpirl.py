"""BIRL with a GP prior vs plain BIRL vs GPIRL vs MaxEnt on Levine's Object-World (EVD).

Levine, Popović & Koltun's benchmark (NIPS 2011): ``objectworld.levine(n=16,
determinism=0.7, seed=s)``, 16 demonstrations of length 8 from the optimal expert, rewards
+5 / −10 / 0. Each learner's reward is scored by the expected value difference
(:func:`birl.reports.evd`: ``mean_s V^{π*}(s) − V^{π_L}(s)`` under the true reward, ``π_L``
optimal for the learned reward; lower is better, 0 is perfect).

Learners (one row each):

* ``BIRL gaussian`` — PolicyWalk, ``R ~ N(0, σ² I)``: a state no demonstration visits keeps
  its prior.
* ``BIRL GP`` — PolicyWalk, ``R ~ N(0, K)``, ``K`` the ARD RBF kernel over the world's
  continuous features (distances to the nearest object of each colour), hyperparameters by
  :func:`birl.models.gp_prior.fit_gp_hyperparameters`'s heuristic (median length scales,
  ``σ_f = r_max / 2``) with a fixed nugget ``ε``.
* ``BIRL GP (discrete)`` — the same over the discrete indicator features GPIRL uses.
* ``BIRL GP (EB)`` (``--eb``) — two-stage empirical Bayes: the GP's hyperparameters by
  type-II maximum likelihood on the ``BIRL GP`` chain's posterior mean at the demonstrated
  states (nugget ≥ step²), then a second chain (its time includes the first).
* ``GPIRL`` — :func:`birl.inference.gpirl_fit.fit_gpirl` on the discrete features (the paper's
  setting), ``MaxEnt`` — :func:`birl.inference.lbfgs.fit_maxent` on the same features.

BIRL's reward is the posterior mean of one chain started at ``R = 0`` (``--warmup`` +
``--draws`` proposals, step ``--step``, rationality ``--alpha``). Wall times include
compilation. One XLA thread, as in ``benchmarks/policywalk.py``.

Run: ``python benchmarks/gp_prior_vs_gpirl.py [--seeds 0,1,2,3] [--draws 40000]``.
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
from birl.inference import ExactSolver, PolicyWalk  # noqa: E402
from birl.inference.gpirl_fit import fit_gpirl  # noqa: E402
from birl.inference.lbfgs import fit_maxent  # noqa: E402
from birl.models import birl_model  # noqa: E402
from birl.models.gp_prior import GPPrior, fit_gp_hyperparameters  # noqa: E402
from birl.reports import evd  # noqa: E402

METHODS = (
    "BIRL gaussian",
    "BIRL GP",
    "BIRL GP (discrete)",
    "BIRL GP (EB)",
    "GPIRL",
    "MaxEnt",
)


def posterior_mean(problem, demos, *, key, warmup, draws, step, alpha, **prior):
    """PolicyWalk posterior mean of the reward (one chain) and its acceptance rate."""
    mcmc = MCMC(
        PolicyWalk(birl_model, solver=ExactSolver(), step_size=step),
        num_warmup=warmup,
        num_samples=draws,
        progress_bar=False,
    )
    init = {"reward": np.zeros(problem.num_states)}  # every learner starts from R = 0
    mcmc.run(key, problem, demos, alpha=alpha, init_params=init, **prior)
    acc = float(np.mean(mcmc.get_extra_fields()["is_accepted"]))
    return np.asarray(mcmc.get_samples()["reward"]).mean(0), acc


def compare(
    seed: int,
    *,
    n: int = 16,
    num_trajectories: int = 16,
    length: int = 8,
    warmup: int = 10_000,
    draws: int = 40_000,
    step: float = 0.5,
    alpha: float = 5.0,
    variance: float = 25.0,
    jitter: float = 1.0,
    methods=METHODS,
) -> list[dict]:
    """One Object-World instance: EVD, wall time and acceptance of each learner in ``methods``."""
    world = objectworld.levine(n=n, determinism=0.7, seed=seed)
    world_d = objectworld.levine(n=n, determinism=0.7, seed=seed, discrete_features=True)
    if not np.array_equal(world.true_reward, world_d.true_reward):
        raise RuntimeError("the continuous and discrete worlds differ; expected one placement")
    demos = world.demonstrations(jax.random.key(1000 + seed), num_trajectories, length)
    problem, truth = world.problem, world.true_reward
    r_max = 2.0 * np.sqrt(variance)
    chain = dict(warmup=warmup, draws=draws, step=step, alpha=alpha)
    key = jax.random.key(seed)
    rows, cache = [], {}

    def record(method, seconds, reward, acc=float("nan")):
        rows.append(
            {
                "seed": seed,
                "method": method,
                "evd": evd(problem, truth, reward),
                "seconds": seconds,
                "accept": acc,
            }
        )

    def cached_chain(name, **prior):
        """A chain run once per instance, shared by the rows that need it."""
        if name not in cache:
            t0 = time.perf_counter()
            r, acc = posterior_mean(problem, demos, key=key, **prior, **chain)
            cache[name] = dict(reward=r, accept=acc, seconds=time.perf_counter() - t0)
        return cache[name]

    heuristic = fit_gp_hyperparameters(world.features, r_max=r_max, jitter=jitter)

    for method in methods:
        t0 = time.perf_counter()
        if method == "BIRL gaussian":
            c = cached_chain(method, prior="gaussian", sigma=np.sqrt(variance))
            record(method, c["seconds"], c["reward"], c["accept"])
        elif method == "BIRL GP":
            c = cached_chain(method, prior="gp", gp=heuristic)
            record(method, c["seconds"], c["reward"], c["accept"])
        elif method == "BIRL GP (discrete)":
            fit = fit_gp_hyperparameters(world_d.features, r_max=r_max, jitter=jitter)
            gp = GPPrior(
                lengthscales=fit.lengthscales,
                variance=fit.variance,
                jitter=fit.jitter,
                features=world_d.features,
            )
            r, acc = posterior_mean(problem, demos, key=key, prior="gp", gp=gp, **chain)
            record(method, time.perf_counter() - t0, r, acc)
        elif method == "BIRL GP (EB)":
            first = cached_chain("BIRL GP", prior="gp", gp=heuristic)
            t0 = time.perf_counter()
            visited = np.unique(np.asarray(demos.states))
            gp = fit_gp_hyperparameters(
                world.features, reward=first["reward"], states=visited, min_jitter=step**2
            )
            r, acc = posterior_mean(problem, demos, key=key, prior="gp", gp=gp, **chain)
            record(method, first["seconds"] + time.perf_counter() - t0, r, acc)
        elif method == "GPIRL":
            r = fit_gpirl(world_d.problem, demos, rng_key=key).reward
            record(method, time.perf_counter() - t0, r)
        elif method == "MaxEnt":
            r = fit_maxent(world_d.problem, demos, rng_key=key).reward
            record(method, time.perf_counter() - t0, r)
        else:
            raise ValueError(f"unknown method {method!r}; expected one of {METHODS}")
    return rows


def print_table(rows: list[dict]) -> None:
    seeds = sorted({r["seed"] for r in rows})
    methods = [m for m in METHODS if any(r["method"] == m for r in rows)]
    head = f"{'method':20s}" + "".join(f" EVD s={s:<3d}" for s in seeds)
    print(head + "   mean EVD ± sd   mean time/s  accept")
    for m in methods:
        sel = [r for r in rows if r["method"] == m]
        by_seed = {r["seed"]: r for r in sel}
        e = np.array([r["evd"] for r in sel])
        line = f"{m:20s}" + "".join(f" {by_seed[s]['evd']:9.3f}" for s in seeds)
        acc = np.nanmean([r["accept"] for r in sel]) if m.startswith("BIRL") else float("nan")
        line += f"   {e.mean():6.3f} ± {e.std(ddof=1) if len(e) > 1 else 0.0:5.3f}"
        line += f"   {np.mean([r['seconds'] for r in sel]):9.1f}   {acc:5.2f}"
        print(line, flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1,2,3")
    ap.add_argument("--n", type=int, default=16)
    ap.add_argument("--warmup", type=int, default=10_000)
    ap.add_argument("--draws", type=int, default=40_000)
    ap.add_argument("--step", type=float, default=0.5)
    ap.add_argument("--alpha", type=float, default=5.0)
    ap.add_argument("--variance", type=float, default=25.0)
    ap.add_argument("--jitter", type=float, default=1.0)
    ap.add_argument("--eb", action="store_true", help="add the empirical-Bayes GP row")
    args = ap.parse_args(argv)
    methods = tuple(m for m in METHODS if args.eb or m != "BIRL GP (EB)")
    print(
        f"Levine Object-World n={args.n}, det 0.7, 16 × 8 demos; PolicyWalk {args.warmup} + "
        f"{args.draws} proposals, step {args.step}, α = {args.alpha}, prior variance "
        f"{args.variance}, GP nugget {args.jitter}",
        flush=True,
    )
    rows = []
    for s in (int(v) for v in args.seeds.split(",")):
        out = compare(
            s,
            n=args.n,
            warmup=args.warmup,
            draws=args.draws,
            step=args.step,
            alpha=args.alpha,
            variance=args.variance,
            jitter=args.jitter,
            methods=methods,
        )
        for r in out:
            print(
                f"  seed {s} {r['method']:20s} EVD {r['evd']:7.3f}  {r['seconds']:6.1f} s",
                flush=True,
            )
        rows += out
    print_table(rows)
    return rows


if __name__ == "__main__":
    main()
