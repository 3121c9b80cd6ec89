"""``birl-trpo``: the thesis's method as a valid MCMC — PolicyWalk on ``Q_TRPO`` with delayed
acceptance.

The chain targets the lattice posterior ``p(R) Π_i p(a_i | s_i; α Q_TRPO(R))``, where
``Q_TRPO(R)`` is the Q of the Gaussian policy a TRPO solve finds for ``R`` from an
``R``-dependent start with random numbers fixed for the whole chain
(:class:`birl.inference.solvers.trpo.TRPOSolver`, ``resolve="scratch"``), so the likelihood is a
function of the reward alone. Each proposal is screened by the exact lifted solver's
posterior and a TRPO solve runs only for the proposals that pass, with the second-stage ratio
that keeps the TRPO posterior invariant (:class:`birl.inference.DelayedAcceptance`,
Christen & Fox 2005).

A trial runs ``num_chains`` chains from random lattice points one after another through the
sampling layer's :func:`birl.inference.converge.run_mcmc_until_converged` (one round of
``num_samples``; with ``converge=True`` extended, doubling, until the chains have mixed or
``max_samples``), reports the worst-state rank-normalised R-hat
and the least bulk ESS against the PolicyWalk thresholds (1.05, 400), the share of proposals
that reached the second stage and the TRPO solves per 1,000 proposals, and — beside the
posterior-mean reward's ILE that every method gets — the ILE of the TRPO policy itself: a
cold TRPO solve for the posterior-mean reward, evaluated under the true reward on the exact
dynamics (thesis Object-World, closed-form ``T_π``).

Every distinct proposed reward that passes stage 1 costs a TRPO solve, so a trial is far
slower than one of ``birl-exact`` (``benchmarks/trpo_ile.py`` measures it).
"""

from __future__ import annotations

import time

import jax
import numpy as np

from birl.experiments.method_configs import BIRLConfig, TrialResult
from birl.inference.convergence import summarise_convergence
from birl.models import Demonstrations, birl_model

__all__ = ["trpo_trial"]


def _trpo_policy_ile(world, solver, problem, reward_mean, seed: int) -> dict:
    """ILE (p = 1, 2) of the TRPO policy for ``reward_mean`` under the true reward."""
    from birl.inference.solvers.trpo_policy import policy_means, trpo_policy_value
    from birl.inference.solvers.trpo_transition import thesis_policy_transition

    result = solver.solve(problem, np.asarray(reward_mean, dtype=np.float64), seed=seed)
    means, std = policy_means(problem, result.params, solver.config)
    t_pi = thesis_policy_transition(world.config)(means, std)
    v = trpo_policy_value(problem, world.true_reward, result.params, transition=t_pi)
    gap = np.asarray(world.expert_value, dtype=np.float64) - np.asarray(v, dtype=np.float64)
    return {
        "trpo_policy_ile_p1": float(np.abs(gap).sum()),
        "trpo_policy_ile_p2": float(np.sqrt((gap**2).sum())),
    }


def trpo_trial(world, demos: Demonstrations, rng_key, config: BIRLConfig, solver) -> TrialResult:
    """One ``birl-trpo`` trial (module docstring): delayed-acceptance chains on ``Q_TRPO``."""
    from birl.inference import DelayedAcceptance
    from birl.inference.converge import run_mcmc_until_converged

    start = time.perf_counter()
    problem = world.problem
    kernel = DelayedAcceptance(birl_model, trpo_solver=solver, step_size=config.step_size)
    chain_key, solve_key = jax.random.split(rng_key)
    out = run_mcmc_until_converged(
        kernel,
        problem,
        demos,
        rng_key=chain_key,
        num_warmup=config.num_warmup,
        num_samples=config.num_samples,
        max_samples=config.max_samples if config.converge else config.num_samples,
        num_chains=config.num_chains,
        thinning=config.thinning,
        rhat_max=config.rhat_max,
        ess_min=config.ess_min,
        extra_fields=("passed_first", "trpo_solved", "accept_prob", "is_accepted"),
        warn=False,
        prior=config.prior,
        r_max=config.r_max,
        alpha=config.alpha,
    )
    draws = np.asarray(out.run.reward, dtype=np.float64)
    extra = out.run.sample_stats
    passed = np.asarray(extra["passed_first"])
    summary = summarise_convergence(draws, rhat_max=config.rhat_max, ess_min=config.ess_min)
    reward = draws.reshape(-1, draws.shape[-1]).mean(axis=0)
    seed = int(jax.random.randint(solve_key, (), 0, 2**31 - 1))
    diagnostics = {
        "converged": bool(summary.converged),
        "rhat_max": float(summary.rhat_max),
        "ess_bulk_min": float(summary.ess_bulk_min),
        "acceptance_rate": float(np.mean(np.asarray(extra["accept_prob"]))),
        "stage2_share": float(passed.mean()),
        "trpo_solves_per_1000": 1000.0 * float(np.asarray(extra["trpo_solved"]).mean()),
        **_trpo_policy_ile(world, solver, problem, reward, seed),
    }
    stats = {
        "accept_prob": np.asarray(extra["accept_prob"]),
        "is_accepted": np.asarray(extra["is_accepted"]),
        "passed_first": passed,
        "trpo_solved": np.asarray(extra["trpo_solved"]),
    }
    return TrialResult(
        method="birl-trpo",
        reward=reward,
        wall_time=time.perf_counter() - start,
        posterior=draws,
        sample_stats=stats,
        diagnostics=diagnostics,
    )
