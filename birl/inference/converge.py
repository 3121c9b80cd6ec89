"""PolicyWalk runs that stop when their chains have mixed.

:func:`run_until_converged` runs ``num_chains ≥ 2`` (default 4) chains from over-dispersed
starts (each a uniform lattice point of the prior's box, or a prior draw for an unbounded
prior; ``α``, when it has a hyperprior, starts from a hyperprior draw), adapts the lattice
step during warm-up, then extends all chains together until every coordinate's
rank-normalised split R-hat is at most ``rhat_max`` and its bulk ESS at least ``ess_min``
(:mod:`birl.inference.convergence`), or until ``max_samples`` iterations per chain. The
first round draws ``num_samples`` iterations per chain; each further round doubles the
length (so the last check's draws are at least half of all draws). The result records which
criterion stopped the run and the diagnostics of every check.

The chains are the compiled program of :func:`birl.inference.checkpoint.run_policywalk`
(one compilation per shape, options and block size: every round and every later run of
the same shapes reuses it), driven round by round. With ``chain_method="parallel"`` (the
default) as many chains run at once, each from a thread of its own, as the process has
cores and XLA pool threads (:func:`birl.inference.nuts.available_cores`: one in the pinned
worker processes of a sweep, which then run their chains one after the other); the draws are
those of ``"sequential"``, bit for bit. Levine n = 16 (256 states) on this 2-core machine:
two chains side by side made 24,700–25,600 proposals/s together against 11,100–11,800 for
one alone.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from birl.inference import ExactSolver
from birl.inference import nuts as _nuts
from birl.inference.checkpoint import (
    PolicyWalkRun,
    _check_run_inputs,
    _compiled,
    _count,
    _demo_leaves,
    _kernel_options,
)
from birl.inference.convergence import ConvergenceSummary, summarise_convergence
from birl.models import Demonstrations, Problem

__all__ = ["ConvergedRun", "NotConvergedWarning", "run_mcmc_until_converged", "run_until_converged"]


class NotConvergedWarning(UserWarning):
    """A posterior whose chains did not meet the R-hat/ESS thresholds."""


class ConvergedRun(NamedTuple):
    """The outcome of :func:`run_until_converged`."""

    run: PolicyWalkRun
    """The draws of every chain (``run.reward``: (chain, draw, S)) and their stats."""
    summary: ConvergenceSummary
    """Worst R-hat and least bulk ESS of the final draws against the thresholds."""
    stopped_by: str
    """``"converged"`` or ``"cap"`` (``max_samples`` reached first)."""
    num_samples: int
    """Iterations per chain after warm-up."""
    history: tuple
    """``(num_samples, rhat_max, ess_bulk_min)`` of every check, in order."""
    step_size: np.ndarray
    """(chain, S) — the frozen lattice steps of each chain."""

    @property
    def converged(self) -> bool:
        return self.stopped_by == "converged"


def _round_sizes(num_warmup, num_samples, max_samples, num_chains, thinning):
    """The run lengths checked: counts, ``thinning`` dividing ``num_samples``, a cap at least
    the first round."""
    num_warmup = _count("num_warmup", num_warmup, 0)
    num_samples = _count("num_samples", num_samples, 1)
    max_samples = _count("max_samples", max_samples, 1)
    num_chains = _count("num_chains", num_chains, 2)
    thinning = _count("thinning", thinning, 1)
    if num_samples % thinning:
        raise ValueError(f"num_samples ({num_samples}) must be a multiple of thinning ({thinning})")
    if max_samples < num_samples:
        raise ValueError(
            f"max_samples ({max_samples}) must be at least num_samples ({num_samples})"
        )
    return num_warmup, num_samples, max_samples, num_chains, thinning


def _draws_for_check(reward: np.ndarray, alpha: np.ndarray | None) -> np.ndarray:
    if alpha is None:
        return reward
    return np.concatenate([reward, alpha[..., None]], axis=-1)


def _check_round(reward, alpha, done, history, *, rhat_max, ess_min, num_samples, max_samples,
                 callback):  # fmt: skip
    """Diagnose the draws after ``done`` iterations per chain (appended to ``history``, then
    ``callback``). Returns ``(summary, stopped, blocks)``: ``stopped`` is ``"converged"``,
    ``"cap"`` or ``None``, and then the next round is ``blocks`` rounds of ``num_samples``
    (doubling, up to ``max_samples``)."""
    summary = summarise_convergence(
        _draws_for_check(reward, alpha), rhat_max=rhat_max, ess_min=ess_min
    )
    history.append((done, summary.rhat_max, summary.ess_bulk_min))
    if callback is not None:
        callback(done, summary)
    if summary.converged:
        return summary, "converged", 0
    blocks = min(done, max_samples - done) // num_samples
    return summary, ("cap" if blocks < 1 else None), blocks


def run_until_converged(
    model,
    problem: Problem,
    demos: Demonstrations,
    *,
    rng_key,
    num_warmup: int = 5000,
    num_samples: int = 20000,
    max_samples: int = 320000,
    num_chains: int = 4,
    thinning: int = 10,
    rhat_max: float = 1.05,
    ess_min: float = 400,
    step_size: float = 0.1,
    adapt_step_size=True,
    target_accept_prob: float = 0.3,
    redraw_prob: float = 0.5,
    shift_move: bool = True,
    solver=None,
    warn: bool = True,
    callback: Callable[[int, ConvergenceSummary], None] | None = None,
    chain_method: str = "parallel",
    **model_kwargs,
) -> ConvergedRun:
    """Run PolicyWalk chains until they have mixed, or to a cap (see the module docstring).

    Parameters
    ----------
    model, problem, demos
        As :func:`birl.inference.checkpoint.run_policywalk`.
    rng_key : jax.Array
        Chain ``c`` starts from ``jax.random.split(rng_key, num_chains)[c]``.
    num_warmup : int
        Warm-up iterations per chain (the step adapts, then is frozen).
    num_samples : int
        Iterations per chain of the first round; a multiple of ``thinning``.
    max_samples : int
        Cap on the iterations per chain after warm-up.
    num_chains : int
        At least 2; 4 or more is the protocol.
    thinning : int
        Every ``thinning``-th iteration is recorded.
    rhat_max, ess_min : float
        The thresholds (1.05 and 400 for PolicyWalk).
    warn : bool
        Emit a :class:`NotConvergedWarning` naming the worst R-hat and ESS when the cap
        stopped the run.
    callback : callable, optional
        ``callback(num_samples, summary)`` after every check.
    chain_method : {"parallel", "sequential"}
        ``"parallel"`` (default): up to :func:`~birl.inference.nuts.available_cores` chains
        at once, each in a thread of its own (XLA releases the GIL while a chain runs; the
        chains are initialised on the calling thread, since reading the model's sites runs
        NumPyro's handlers, and the first call of the chain program is made alone, so it
        compiles once).
        ``"sequential"``: one chain after the other. The draws are the same, bit for bit.
    **model_kwargs
        The model's keyword arguments (``prior``, ``r_max``, ``alpha``, …).

    Examples
    --------
    >>> import jax, numpy as np
    >>> from birl.models import Demonstrations, Problem, birl_model
    >>> T = np.zeros((2, 2, 2)); T[:, 0, 0] = 1.0; T[:, 1, 1] = 1.0
    >>> problem = Problem.from_tabular(T, gamma=0.9)
    >>> demos = Demonstrations(states=np.array([0, 1, 1]), actions=np.array([1, 1, 1]))
    >>> out = run_until_converged(birl_model, problem, demos, rng_key=jax.random.key(0),
    ...                           num_warmup=500, num_samples=4000, thinning=2, step_size=0.5,
    ...                           alpha=2.0)
    >>> out.stopped_by, out.run.reward.shape[0]
    ('converged', 4)
    """
    start = time.perf_counter()
    _check_run_inputs(problem, demos)
    num_warmup, num_samples, max_samples, num_chains, thinning = _round_sizes(
        num_warmup, num_samples, max_samples, num_chains, thinning
    )
    if not (np.isfinite(rhat_max) and rhat_max >= 1.0):
        raise ValueError(f"rhat_max must be a number >= 1; got {rhat_max!r}")
    if not (np.isfinite(ess_min) and ess_min > 0):
        raise ValueError(f"ess_min must be a positive number; got {ess_min!r}")
    if chain_method not in _nuts.CHAIN_METHODS:
        raise ValueError(
            f"unknown chain_method {chain_method!r}; expected one of {_nuts.CHAIN_METHODS}"
        )
    threads = min(num_chains, _nuts.available_cores()) if chain_method == "parallel" else 1
    options = _kernel_options(
        step_size, adapt_step_size, target_accept_prob, redraw_prob, shift_move
    )
    solver = ExactSolver() if solver is None else solver
    block = num_samples // thinning
    leaves = _demo_leaves(problem, demos)
    comp = _compiled(model, problem, solver, options, leaves, model_kwargs, block)
    leaves = tuple(jnp.asarray(x) for x in leaves)
    keys = list(jax.random.split(rng_key, num_chains))

    pool = ThreadPoolExecutor(max_workers=threads) if threads > 1 else None
    ran = False  # whether the chain program (one for warm-up and rounds) has run yet

    def each_chain(step):
        """``step(c)`` for every chain: side by side in the pool, but chain 0 alone first
        when the chain program has not run yet (two threads would both compile it)."""
        nonlocal ran
        todo = list(range(num_chains))
        if pool is None:
            for c in todo:
                step(c)
            return
        if not ran:
            step(todo.pop(0))
            ran = True
        list(pool.map(step, todo))

    states, accept = [None] * num_chains, np.zeros(num_chains)
    rewards = [[] for _ in range(num_chains)]
    alphas = [[] for _ in range(num_chains)]
    stats = [{f: [] for f in comp.fields} for _ in range(num_chains)]

    def warm_up(c):
        states[c], acc, _, _ = comp.collect(states[c], leaves, 1, num_warmup)
        accept[c] += float(acc)

    def extend(c, blocks: int):
        for _ in range(blocks):
            st, acc, rew, sts = comp.collect(states[c], leaves, block, thinning)
            states[c] = st
            accept[c] += float(acc)
            rewards[c].append(np.asarray(rew["reward"]))
            if "alpha" in rew:
                alphas[c].append(np.asarray(rew["alpha"]))
            for f in comp.fields:
                stats[c][f].append(np.asarray(sts[f]))

    done, history = 0, []
    blocks = 1
    check = dict(rhat_max=rhat_max, ess_min=ess_min, num_samples=num_samples,
                 max_samples=max_samples, callback=callback)  # fmt: skip
    try:
        for c in range(num_chains):  # on this thread: reading the model's sites traces it
            states[c] = comp.init(keys[c], leaves, num_warmup)
        if num_warmup:
            each_chain(warm_up)
        has_alpha = "alpha" in states[0].z
        while True:
            each_chain(lambda c, b=blocks: extend(c, b))
            done += blocks * num_samples
            reward = np.stack([np.concatenate(r) for r in rewards])
            alpha = np.stack([np.concatenate(a) for a in alphas]) if has_alpha else None
            summary, stopped, blocks = _check_round(reward, alpha, done, history, **check)
            if stopped:
                break
    finally:
        if pool is not None:
            pool.shutdown()
    iterations = np.full(num_chains, num_warmup + done)
    run = PolicyWalkRun(
        reward=reward,
        alpha=alpha,
        sample_stats={
            f: np.stack([np.concatenate(stats[c][f]) for c in range(num_chains)])
            for f in comp.fields
        },
        acceptance_rate=accept / iterations,
        num_solver_calls=np.array([int(st.num_solver_calls) for st in states]),
        num_iterations=iterations,
        resumed_iterations=0,
        wall_time=time.perf_counter() - start,
    )
    if stopped == "cap" and warn:
        warnings.warn(
            f"PolicyWalk posterior {summary.message()} after {done} iterations per chain "
            f"(max_samples={max_samples}); its figures are not a converged posterior",
            NotConvergedWarning,
            stacklevel=2,
        )
    return ConvergedRun(
        run=run,
        summary=summary,
        stopped_by=stopped,
        num_samples=done,
        history=tuple(history),
        step_size=np.stack([np.asarray(st.steps) for st in states]),
    )


def run_mcmc_until_converged(
    kernel,
    problem: Problem,
    demos: Demonstrations,
    *,
    rng_key,
    num_warmup: int = 500,
    num_samples: int = 1000,
    max_samples: int = 8000,
    num_chains: int = 4,
    thinning: int = 1,
    rhat_max: float = 1.05,
    ess_min: float = 400,
    extra_fields: tuple = (),
    warn: bool = True,
    callback: Callable[[int, ConvergenceSummary], None] | None = None,
    **model_kwargs,
) -> ConvergedRun:
    """:func:`run_until_converged` for any NumPyro kernel of the package (e.g.
    :class:`birl.inference.DelayedAcceptance`), through ``numpyro.infer.MCMC``.

    The chains (``chain_method="sequential"``, chain ``c`` from
    ``jax.random.split(rng_key, num_chains)[c]``, as ``MCMC`` does) run ``num_warmup`` then
    ``num_samples`` iterations; while the worst R-hat exceeds ``rhat_max`` or the least bulk
    ESS is under ``ess_min``, every chain is extended from its last state
    (``mcmc.post_warmup_state = mcmc.last_state``) by as many iterations again as it has
    (doubling), up to ``max_samples`` per chain. A single round
    (``max_samples == num_samples``) gives exactly the draws of one ``MCMC.run``.

    Parameters
    ----------
    kernel : numpyro.infer.mcmc.MCMCKernel
        A kernel whose model's first two arguments are ``problem`` and ``demos``; its
        ``"reward"`` (and ``"alpha"``, if sampled) draws are checked.
    extra_fields : tuple of str
        Fields recorded beside the kernel's default ones (``accept_prob`` is always kept).
    Other parameters
        As :func:`run_until_converged`.

    Returns
    -------
    ConvergedRun
        ``run.acceptance_rate`` is the mean ``accept_prob`` of the recorded iterations;
        ``run.num_solver_calls`` the sum of ``trpo_solved`` (or ``solver_called``) when
        recorded, else zeros; ``step_size`` the kernel's ``step_size`` in every state.
    """
    from numpyro.infer import MCMC

    start = time.perf_counter()
    _check_run_inputs(problem, demos)
    num_warmup, num_samples, max_samples, num_chains, thinning = _round_sizes(
        num_warmup, num_samples, max_samples, num_chains, thinning
    )
    fields = tuple(dict.fromkeys(("accept_prob", *extra_fields)))
    mcmc = MCMC(
        kernel,
        num_warmup=num_warmup,
        num_samples=num_samples,
        num_chains=num_chains,
        thinning=thinning,
        chain_method="sequential",
        progress_bar=False,
    )
    mcmc.run(rng_key, problem, demos, extra_fields=fields, **model_kwargs)
    parts = [(mcmc.get_samples(group_by_chain=True), mcmc.get_extra_fields(group_by_chain=True))]
    done, history = num_samples, []
    while True:
        draws = {k: np.concatenate([np.asarray(p[0][k]) for p in parts], 1) for k in parts[0][0]}
        reward, alpha = draws["reward"], draws.get("alpha")
        summary, stopped, blocks = _check_round(
            reward, alpha, done, history, rhat_max=rhat_max, ess_min=ess_min,
            num_samples=num_samples, max_samples=max_samples, callback=callback,
        )  # fmt: skip
        if stopped:
            break
        mcmc.num_samples = blocks * num_samples
        mcmc.post_warmup_state = mcmc.last_state
        mcmc.run(mcmc.post_warmup_state.rng_key, problem, demos, extra_fields=fields,
                 **model_kwargs)  # fmt: skip
        parts.append(
            (mcmc.get_samples(group_by_chain=True), mcmc.get_extra_fields(group_by_chain=True))
        )
        done += blocks * num_samples
    stats = {k: np.concatenate([np.asarray(p[1][k]) for p in parts], 1) for k in parts[0][1]}
    solved = stats.get("trpo_solved", stats.get("solver_called"))
    n = problem.num_states
    step = float(getattr(kernel, "step_size", np.nan))
    run = PolicyWalkRun(
        reward=reward,
        alpha=alpha,
        sample_stats=stats,
        acceptance_rate=np.asarray(stats["accept_prob"], float).mean(axis=1),
        num_solver_calls=(
            np.zeros(num_chains, int) if solved is None else np.asarray(solved).sum(axis=1)
        ),
        num_iterations=np.full(num_chains, num_warmup + done),
        resumed_iterations=0,
        wall_time=time.perf_counter() - start,
    )
    if stopped == "cap" and warn:
        warnings.warn(
            f"{type(kernel).__name__} posterior {summary.message()} after {done} iterations per "
            f"chain (max_samples={max_samples}); its figures are not a converged posterior",
            NotConvergedWarning,
            stacklevel=2,
        )
    return ConvergedRun(
        run=run,
        summary=summary,
        stopped_by=stopped,
        num_samples=done,
        history=tuple(history),
        step_size=np.full((num_chains, n), step),
    )
