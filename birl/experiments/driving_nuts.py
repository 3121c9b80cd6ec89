"""NUTS for :func:`birl.experiments.driving.fit_birl` (``sampler="nuts"``).

The Laplace approximation's mass and starts (``nuts_mass="laplace"``), the rounds of
:func:`birl.inference.nuts_converge.run_nuts_until_converged` judged on the centred reward,
and the sentence the fit's convergence record keeps. Split from :mod:`birl.experiments.driving`,
which calls it; ``resume`` extends an earlier call's chains under a larger cap.
"""

from __future__ import annotations

import sys
import time
import warnings

import numpy as np

from birl.models import Demonstrations, Problem

__all__ = ["fit_nuts"]


def fit_nuts(problem: Problem, demos: Demonstrations, rng_key, config, label: str, gp, *,
             resume=None):  # fmt: skip
    """NUTS for :func:`~birl.experiments.driving.fit_birl` (``config``: its
    ``DrivingBIRLConfig``): ``(draws, stats, wall, convergence, acceptance, leapfrog steps,
    ConvergedNUTSRun)``. ``resume``: the ``ConvergedNUTSRun`` of an earlier call with the same
    arguments and a smaller cap, whose chains go on (the Laplace approximation is recomputed:
    it is deterministic, and the potential needs its mass and reference policy)."""
    from birl.inference.converge import NotConvergedWarning
    from birl.inference.nuts_converge import run_nuts_until_converged

    if config.progress:
        what = (f"{config.num_chains} chains × ({config.nuts_warmup} warm-up + "
                f"{config.nuts_samples}) iterations" if resume is None else
                f"{config.num_chains} chains extended from {resume.num_samples} draws")  # fmt: skip
        print(f"{label}: NUTS, {what}, tree depth <= {config.max_tree_depth} ...",
              file=sys.stderr, flush=True)  # fmt: skip
    t0 = time.perf_counter()
    whitened, laplace_note = {}, ""
    if config.nuts_mass == "laplace":
        import jax

        from birl.inference.laplace import laplace_approximation, laplace_start

        lap = laplace_approximation(problem, demos, prior=config.prior, gp=gp,
                                    alpha=config.alpha)  # fmt: skip
        seed = int(jax.random.randint(rng_key, (), 0, 2**31 - 1))
        whitened = dict(init_params=laplace_start(lap, config.num_chains, seed),
                        inverse_mass_matrix=lap.covariance,
                        reference_policy=lap.policy)  # fmt: skip
        laplace_note = (
            f"; fixed mass H^-1 of the Laplace approximation at the MAP ({lap.iterations} "
            f"L-BFGS iterations, Hessian eigenvalues {lap.eigenvalues[0]:.3g} to "
            f"{lap.eigenvalues[1]:.3g}, {lap.floored} floored at the prior's), starts from its "
            f"draws x2, the potential's solves started from the MAP's policy ({lap.wall_s:.0f} s)"
        )
        if config.progress:
            print(f"{label}: Laplace approximation{laplace_note[1:]}", file=sys.stderr,
                  flush=True)  # fmt: skip

    def report(done, s):
        more = min(done, config.nuts_max_samples - done)
        if config.progress and not s.converged and more > 0:
            print(f"{label}: NUTS after {done} draws per chain: {s.message()} (centred "
                  f"reward); {more} more ...", file=sys.stderr, flush=True)  # fmt: skip

    out = run_nuts_until_converged(
        problem, demos, rng_key=rng_key, num_warmup=config.nuts_warmup,
        num_samples=config.nuts_samples, max_samples=config.nuts_max_samples,
        rhat_max=config.rhat_max, ess_min=config.ess_min, centre=True, warn=False,
        callback=report, prior=config.prior, r_max=config.r_max, alpha=config.alpha, gp=gp,
        max_tree_depth=config.max_tree_depth, dense_mass=config.dense_mass,
        target_accept_prob=config.target_accept_prob, num_chains=config.num_chains,
        chain_method=config.nuts_chain_method, resume=resume, **whitened,
    )  # fmt: skip
    wall = time.perf_counter() - t0
    s, raw, done = out.summary, out.raw_summary, out.num_samples
    draws = np.asarray(out.run.reward, dtype=np.float64)
    stats = {k: np.asarray(v) for k, v in out.run.sample_stats.items()}
    divergences = int(np.sum(stats["diverging"]))
    stopped = (
        "convergence" if s.converged else f"the cap nuts_max_samples={config.nuts_max_samples}"
    )
    detail = (
        f"NUTS: {config.num_chains} chains × {done} draws after {config.nuts_warmup} warm-up "
        f"(stopped by {stopped}), tree depth <= {config.max_tree_depth}, "
        f"{np.mean(stats['num_steps']):.0f} leapfrog steps a draw, {divergences} divergences; "
        f"convergence judged on the centred reward R - mean_s R (raw worst R-hat "
        f"{raw.rhat_max:.3f}, along the constant that the likelihood does not see)"
        f"{laplace_note}"
    )
    convergence = s.record(num_samples=int(done), num_chains=int(config.num_chains),
                           detail=detail, sampler="nuts", rhat_max_raw=float(raw.rhat_max),
                           ess_bulk_min_raw=float(raw.ess_bulk_min),
                           divergences=divergences)  # fmt: skip
    if config.progress:
        print(f"{label}: NUTS {s.message()} (centred reward), {wall:.0f} s", file=sys.stderr)
    if not s.converged:
        warnings.warn(
            f"{label}: NUTS posterior {s.message()} (centred reward) after {done} draws per "
            f"chain (nuts_max_samples={config.nuts_max_samples}); the BIRL figures are not a "
            "converged posterior",
            NotConvergedWarning,
            stacklevel=3,
        )
    return (draws, stats, wall, convergence, float(np.mean(stats["accept_prob"])),
            int(np.sum(stats["num_steps"])), out)  # fmt: skip
