"""NUTS runs that stop when their chains have mixed (:func:`run_nuts_until_converged`).

The NUTS counterpart of :func:`birl.inference.run_until_converged`: :func:`birl.inference.run_nuts`
chains extended from where they stopped (``continue_from``) until the convergence thresholds
hold.
"""

from __future__ import annotations

import warnings
from typing import Any, NamedTuple

import numpy as np

from birl.inference.nuts import NUTSRun, run_nuts
from birl.models.demonstrations import Demonstrations
from birl.models.problem import Problem

__all__ = ["ConvergedNUTSRun", "run_nuts_until_converged"]


class ConvergedNUTSRun(NamedTuple):
    """The outcome of :func:`run_nuts_until_converged`."""

    run: NUTSRun
    """All draws (``run.reward``: (chain, draw, S)) and sample stats of every round, joined;
    ``run.sampling_time`` and ``run.compile_time`` are summed over the rounds and
    ``run.last_state`` is the last round's."""
    summary: Any
    """:class:`birl.inference.convergence.ConvergenceSummary` of the final draws (of the
    centred reward with ``centre=True``)."""
    stopped_by: str
    """``"converged"`` or ``"cap"`` (``max_samples`` reached first)."""
    num_samples: int
    """Draws per chain after warm-up."""
    history: tuple
    """``(num_samples, rhat_max, ess_bulk_min)`` of every check, in order."""
    raw_summary: Any
    """The same diagnostics of the reward as drawn (equal to ``summary`` unless ``centre``)."""

    @property
    def converged(self) -> bool:
        return self.stopped_by == "converged"


def _checked_draws(run: NUTSRun, centre: bool) -> np.ndarray:
    from birl.inference.converge import _draws_for_check  # lazily: it imports the package

    draws = np.asarray(run.reward, dtype=np.float64)
    if centre:
        draws = draws - draws.mean(-1, keepdims=True)
    alpha = run.samples.get("alpha")
    return _draws_for_check(draws, None if alpha is None else np.asarray(alpha, np.float64))


def _join(parts: list[NUTSRun]) -> NUTSRun:
    if len(parts) == 1:
        return parts[0]
    last = parts[-1]
    return last._replace(
        samples={k: np.concatenate([p.samples[k] for p in parts], 1) for k in last.samples},
        sample_stats={
            k: np.concatenate([p.sample_stats[k] for p in parts], 1) for k in last.sample_stats
        },
        sampling_time=float(sum(p.sampling_time for p in parts)),
        compile_time=float(sum(p.compile_time for p in parts)),
    )


def run_nuts_until_converged(
    problem: Problem,
    demos: Demonstrations,
    *,
    rng_key,
    num_warmup: int = 500,
    num_samples: int = 400,
    max_samples: int = 3200,
    rhat_max: float = 1.01,
    ess_min: float = 400,
    centre: bool = False,
    warn: bool = True,
    callback=None,
    resume: ConvergedNUTSRun | None = None,
    **nuts_kwargs,
) -> ConvergedNUTSRun:
    """NUTS chains extended from where they stopped until they have mixed.

    Runs :func:`run_nuts` (``num_chains`` chains from over-dispersed starts, ``num_warmup``
    adaptation iterations, then ``num_samples`` draws), then checks every coordinate's
    rank-normalised split R-hat (``≤ rhat_max``, 1.01 by default, the threshold for NUTS) and
    bulk ESS (``≥ ess_min``) over all the draws so far; until both hold or ``max_samples``
    draws per chain, it doubles the draws with ``run_nuts(..., continue_from=...)`` (the
    adapted step size and mass kept, no new warm-up: the draws are those of one longer run).
    ``α``, when it has a hyperprior, is checked as a coordinate too.

    ``centre=True`` judges the centred reward ``R − mean_s R``: ``Q*(R + c) = Q*(R) +
    c/(1 − γ)``, so neither the likelihood nor any policy depends on the constant ``c``, which
    only the prior pins (under a GP prior NUTS moves slowly along it while everything the data
    identify has mixed); ``raw_summary`` keeps the uncentred diagnostics.

    A run that stops at the cap warns (:class:`birl.inference.NotConvergedWarning`, naming the
    worst R-hat and ESS) unless ``warn=False``. ``callback(num_samples, summary)`` is called
    after every check. ``nuts_kwargs`` go to :func:`run_nuts` (``num_chains``, ``prior``,
    ``alpha``, ``max_tree_depth``, ``chain_method``, …).

    ``resume``: the result of an earlier call with the same arguments and a smaller
    ``max_samples`` that stopped at its cap. Its chains go on from their last states under the
    same doubling rule, so the draws, checks and verdict are those of one call with the
    larger cap (bit for bit; tested), without redrawing what the earlier call drew.

    Examples
    --------
    >>> import jax, numpy as np
    >>> from birl.models import Demonstrations, Problem
    >>> T = np.zeros((2, 2, 2)); T[:, 0, 0] = 1.0; T[:, 1, 1] = 1.0
    >>> p = Problem.from_tabular(T, gamma=0.9)
    >>> d = Demonstrations(states=np.array([0, 1, 1]), actions=np.array([1, 1, 1]))
    >>> out = run_nuts_until_converged(p, d, rng_key=jax.random.key(0), num_warmup=200,
    ...                                num_samples=200, max_samples=800, alpha=5.0)
    >>> out.converged, out.run.reward.shape[1] == out.num_samples
    (True, True)
    """
    from birl.inference.converge import NotConvergedWarning, _round_sizes
    from birl.inference.convergence import summarise_convergence

    num_warmup, num_samples, max_samples, _, _ = _round_sizes(
        num_warmup, num_samples, max_samples, nuts_kwargs.get("num_chains", 4), 1
    )
    if resume is None:
        run = run_nuts(problem, demos, rng_key=rng_key, num_warmup=num_warmup,
                       num_samples=num_samples, **nuts_kwargs)  # fmt: skip
        parts, history = [run], []
    elif not isinstance(resume, ConvergedNUTSRun):
        raise TypeError(
            f"resume must be a ConvergedNUTSRun from run_nuts_until_converged; got "
            f"{type(resume).__name__}"
        )
    elif resume.converged or resume.num_samples >= max_samples:
        raise ValueError(
            f"resume extends a run that stopped at a smaller cap: it "
            f"{'converged' if resume.converged else 'stopped'} at {resume.num_samples} draws "
            f"per chain, and max_samples is {max_samples}"
        )
    else:  # the earlier call's last check is made again below, with the same draws
        run, history = resume.run, list(resume.history[:-1])
        parts = [run]
    while True:
        joined = _join(parts)
        summary = summarise_convergence(_checked_draws(joined, centre), rhat_max=rhat_max,
                                        ess_min=ess_min)  # fmt: skip
        done = joined.reward.shape[1]
        history.append((done, summary.rhat_max, summary.ess_bulk_min))
        if callback is not None:
            callback(done, summary)
        more = min(done, max_samples - done)
        if summary.converged or more <= 0:
            break
        run = run_nuts(problem, demos, rng_key=rng_key, num_warmup=num_warmup,
                       num_samples=more, continue_from=run, **nuts_kwargs)  # fmt: skip
        parts.append(run)
    raw = summarise_convergence(_checked_draws(joined, False), rhat_max=rhat_max,
                                ess_min=ess_min) if centre else summary  # fmt: skip
    stopped = "converged" if summary.converged else "cap"
    if warn and not summary.converged:
        warnings.warn(
            f"NUTS posterior {summary.message()} after {done} draws per chain (max_samples="
            f"{max_samples}); the draws are not a converged posterior",
            NotConvergedWarning,
            stacklevel=2,
        )
    return ConvergedNUTSRun(joined, summary, stopped, int(done), tuple(history), raw)
