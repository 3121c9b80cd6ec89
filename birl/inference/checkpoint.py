"""Resumable PolicyWalk chains: blocks of draws, checkpointed atomically, bitwise reproducible.

:func:`run_policywalk` drives the :class:`birl.inference.PolicyWalk` kernel itself (its
``init`` and ``sample``, both pure) instead of through ``numpyro.infer.MCMC``, for two reasons:

* **Checkpoints.** The chain runs in blocks of ``checkpoint_every`` recorded draws. After each
  block the draws so far and the kernel's state (a NamedTuple of arrays) are written to one
  ``.npz`` file atomically (:mod:`birl.storage`). Killed at any moment and started
  again with the same arguments, the run continues from the last block: no draw is lost or
  repeated, and the final draws are bitwise those of an uninterrupted run, because every
  iteration is computed by the same compiled step from the same state.
* **One compilation per shape.** ``numpyro.infer.MCMC`` through its own loop compiles the
  chain for every new ``MCMC`` object, closed over the problem and the demonstrations. Here
  the chain is the compiled program of :mod:`birl.inference.policywalk_loop`, keyed on the
  kernel's options, the model and its keyword arguments and the static parts of the
  problem; the problem's arrays and the demonstrations are its *arguments*, so every trial
  of a setting (and every run on a problem of the same shapes) shares one compilation.

Chain ``c`` of ``num_chains`` starts from ``jax.random.split(rng_key, num_chains)[c]`` (the key
itself for one chain), as ``MCMC(..., chain_method="sequential")`` does; it runs ``num_warmup``
discarded iterations, then ``num_samples`` iterations of which every ``thinning``-th is
recorded (``num_samples / thinning`` draws). Every iteration counts, accepted or repeated.
"""

from __future__ import annotations

import hashlib
import json
import re
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from birl.inference import ExactSolver, PolicyWalk, policywalk_loop
from birl.inference.policywalk_loop import ArrayDemonstrations, demo_leaves
from birl.models import Demonstrations, Problem
from birl.models.likelihood import _positive
from birl.storage import atomic_write_npz, read_npz

__all__ = ["CHECKPOINT_FORMAT", "PolicyWalkRun", "clear_compiled_cache", "run_policywalk"]

CHECKPOINT_FORMAT = "birl.policywalk-checkpoint/4"
"""Format tag stored in every checkpoint file."""


class PolicyWalkRun(NamedTuple):
    """The outcome of :func:`run_policywalk`."""

    reward: np.ndarray
    """(chain, draw, S) — the recorded rewards."""
    alpha: np.ndarray | None
    """(chain, draw) — the recorded ``α`` when it has a hyperprior, else ``None``."""
    sample_stats: dict
    """Kernel extra fields (``accept_prob``, ``is_accepted``, ``lp``, ``solver_called``,
    ``num_switches``, ``num_solver_calls``, ``step_size``, ``alpha_accept_prob``), each
    (chain, draw), of the recorded iterations."""
    acceptance_rate: np.ndarray
    """(chain,) — mean MH acceptance probability over *all* iterations (warm-up included)."""
    num_solver_calls: np.ndarray
    """(chain,) — re-solves over all iterations (warm-up included)."""
    num_iterations: np.ndarray
    """(chain,) — kernel iterations run, ``num_warmup + num_samples``."""
    resumed_iterations: int
    """Iterations (over all chains) read back from the checkpoint instead of being run."""
    wall_time: float
    """Seconds this call took (compilation included)."""

    def to_inference_data(self, **kwargs):
        """ArviZ object of the draws (:func:`birl.inference.arviz_io.to_inference_data`)."""
        from birl.inference.arviz_io import to_inference_data

        draws = {"reward": self.reward}
        if self.alpha is not None:
            draws["alpha"] = self.alpha
        return to_inference_data(draws, sample_stats=dict(self.sample_stats), **kwargs)


# --------------------------------------------------------------------------- traced data
_ArrayDemonstrations = ArrayDemonstrations
_demo_leaves = demo_leaves


# --------------------------------------------------------------------------- fingerprints
def _digest(*parts) -> str:
    h = hashlib.blake2b(digest_size=16)
    for p in parts:
        if p is None:
            h.update(b"<none>")
        elif isinstance(p, np.ndarray | jax.Array):
            arr = np.ascontiguousarray(np.asarray(p))
            h.update(f"{arr.dtype.str}{arr.shape}".encode())
            h.update(arr.tobytes())
        else:
            h.update(_stable_repr(p).encode())
        h.update(b"|")
    return h.hexdigest()


def problem_fingerprint(problem: Problem) -> str:
    """Content hash of everything but ``info`` (free-form metadata no model reads)."""
    return _digest(
        problem.transition,
        problem.gamma,
        problem.action_space,
        problem.means,
        problem.sigma,
        problem.features,
    )


def _kwargs_fingerprint(model_kwargs: dict) -> str:
    return _digest(*[(k, _digest(v)) for k, v in sorted(model_kwargs.items())])


def _stable_repr(obj) -> str:
    """``repr`` without memory addresses (they differ between processes)."""
    return re.sub(r" at 0x[0-9a-fA-F]+", "", repr(obj))


def clear_compiled_cache() -> None:
    """Forget the compiled chains of :func:`run_policywalk` (e.g. to bound memory)."""
    policywalk_loop.clear_compiled()


# --------------------------------------------------------------------------- compiled chain
class _Compiled(NamedTuple):
    kernel: PolicyWalk
    problem: Problem
    fields: tuple
    init: Callable
    collect: Callable
    keep: tuple


def _compiled(model, problem, solver, kernel_options, leaves, model_kwargs, capacity):
    """The ``init`` and ``collect`` of one chain configuration.

    ``collect(state, demos, count, steps)`` runs ``count · steps`` iterations and records the
    state after every ``steps`` of them (``count ≤ capacity``); warm-up is ``count = 1`` with
    the draw discarded. Both are the programs of :mod:`birl.inference.policywalk_loop`,
    compiled once per shape and static options: the problem's arrays, the demonstrations
    and the trip counts are their arguments, so every block size, thinning and trial of a
    setting (and, with a Gaussian reward prior, every prior) runs one compiled step.
    """
    del leaves  # the programs are keyed on the shapes of the arrays they are given
    kernel = PolicyWalk(model, solver=solver, **kernel_options)
    fields = tuple(f for f in kernel.default_fields if f != "z")
    kwargs = dict(model_kwargs)

    def init(rng_key, demo_leaves, num_warmup):
        return policywalk_loop.init(
            kernel, rng_key, num_warmup, problem, demo_leaves, kwargs, ahead=(("z", *fields), ())
        )

    def collect(state, demo_leaves, count, steps):
        state, acc, values = policywalk_loop.collect(
            kernel,
            state,
            problem,
            demo_leaves,
            kwargs,
            skip=0,
            count=count,
            steps=steps,
            capacity=capacity,
            fields=("z", *fields),
        )
        return state, acc, values[0], dict(zip(fields, values[1:]))

    return _Compiled(kernel, problem, fields, init, collect, (model, solver))


# --------------------------------------------------------------------------- state I/O
def _is_typed_key(x) -> bool:
    return jnp.issubdtype(jnp.asarray(x).dtype, jax.dtypes.prng_key)


def _state_arrays(state, prefix: str) -> dict:
    out = {}
    for i, leaf in enumerate(jax.tree.leaves(state)):
        if _is_typed_key(leaf):
            out[f"{prefix}{i}"] = np.asarray(jax.random.key_data(leaf))
            out[f"{prefix}{i}_impl"] = np.array(str(jax.random.key_impl(leaf)))
        else:
            out[f"{prefix}{i}"] = np.asarray(leaf)
    return out


def _state_from_arrays(template, data, prefix: str):
    leaves, treedef = jax.tree.flatten(template)
    restored = []
    for i, leaf in enumerate(leaves):
        arr = data[f"{prefix}{i}"]
        if _is_typed_key(leaf):
            restored.append(
                jax.random.wrap_key_data(jnp.asarray(arr), impl=jax.random.key_impl(leaf))
            )
        else:
            if arr.shape != np.shape(leaf) or arr.dtype != np.asarray(leaf).dtype:
                raise ValueError(
                    f"checkpoint state leaf {i} has shape {arr.shape} and dtype {arr.dtype}; "
                    f"expected {np.shape(leaf)} and {np.asarray(leaf).dtype}"
                )
            restored.append(jnp.asarray(arr))
    return jax.tree.unflatten(treedef, restored)


def _key_repr(rng_key) -> list:
    data = jax.random.key_data(rng_key) if _is_typed_key(rng_key) else rng_key
    return np.asarray(data).astype(np.int64).ravel().tolist()


# --------------------------------------------------------------------------- validation
def _count(name: str, value, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}; got {value!r}")
    return int(value)


def _check_run_inputs(problem, demos) -> None:
    if not isinstance(problem, Problem):
        raise TypeError(f"problem must be a birl Problem; got {type(problem).__name__}")
    if not isinstance(demos, Demonstrations):
        raise TypeError(f"demos must be birl Demonstrations; got {type(demos).__name__}")


def _kernel_options(
    step_size, adapt_step_size, target_accept_prob, redraw_prob, shift_move
) -> dict:
    """The :class:`PolicyWalk` arguments of a run (they key its compiled program); the step
    is checked here, before anything is compiled."""
    return {
        "step_size": _positive("step_size", step_size),
        "adapt_step_size": adapt_step_size,
        "target_accept_prob": float(target_accept_prob),
        "redraw_prob": float(redraw_prob),
        "shift_move": bool(shift_move),
    }


def _load_checkpoint(path: Path, signature: str):
    try:
        data = read_npz(path)
    except (OSError, ValueError) as err:  # CorruptFileError is a ValueError naming the file
        raise ValueError(
            f"cannot read the checkpoint {str(path)!r} ({err}); delete it to start afresh"
        ) from err
    if "signature" not in data:
        raise ValueError(
            f"the checkpoint {str(path)!r} has no run signature (format "
            f"{data.get('format')!r}; expected {CHECKPOINT_FORMAT!r}); delete it to start afresh"
        )
    found = str(data.get("format", ""))
    if found != CHECKPOINT_FORMAT and found.startswith(CHECKPOINT_FORMAT.rsplit("/", 1)[0] + "/"):
        raise ValueError(
            f"the checkpoint {str(path)!r} was written by another version of birl (format "
            f"{found!r}; this version reads {CHECKPOINT_FORMAT!r}); delete it to start afresh"
        )
    if found != CHECKPOINT_FORMAT:
        raise ValueError(
            f"{str(path)!r} is not a PolicyWalk checkpoint (format {data.get('format')!r}; "
            f"expected {CHECKPOINT_FORMAT!r})"
        )
    saved = json.loads(str(data["signature"]))
    wanted = json.loads(signature)
    if saved != wanted:
        diff = sorted(k for k in set(saved) | set(wanted) if saved.get(k) != wanted.get(k))
        detail = "; ".join(f"{k}: checkpoint {saved.get(k)!r}, now {wanted.get(k)!r}" for k in diff)
        raise ValueError(
            f"the checkpoint {str(path)!r} belongs to a different run ({detail}); use the same "
            "arguments to resume it, or another checkpoint path to start a new run"
        )
    return data


def run_policywalk(
    model,
    problem: Problem,
    demos: Demonstrations,
    *,
    rng_key,
    num_warmup: int,
    num_samples: int,
    num_chains: int = 1,
    thinning: int = 1,
    step_size: float = 0.1,
    adapt_step_size=True,
    target_accept_prob: float = 0.3,
    redraw_prob: float = 0.5,
    shift_move: bool = True,
    solver=None,
    checkpoint=None,
    checkpoint_every: int | None = None,
    callback: Callable[[int, int], None] | None = None,
    **model_kwargs,
) -> PolicyWalkRun:
    """Run PolicyWalk chains in checkpointed blocks (see the module docstring).

    Parameters
    ----------
    model : callable
        A NumPyro model such as :func:`birl.models.birl_model` (first arguments
        ``(problem, demos)``, accepts ``q_values=``).
    problem : Problem
    demos : Demonstrations
    rng_key : jax.Array
        The run's key (typed or raw); chain ``c`` uses ``split(rng_key, num_chains)[c]``.
    num_warmup : int
        Discarded iterations per chain.
    num_samples : int
        Iterations per chain after warm-up; a multiple of ``thinning``.
    num_chains : int
        Chains, run one after the other.
    thinning : int
        Every ``thinning``-th iteration is recorded: ``num_samples / thinning`` draws.
    step_size : float
        Lattice step ``δ`` of the kernel (its initial value when adapted).
    adapt_step_size, target_accept_prob, redraw_prob, shift_move
        As :class:`birl.inference.PolicyWalk`: ``δ`` adapts during warm-up (default) and is
        then frozen; half of the coordinate moves redraw from the box; a shift move follows.
    solver : optional
        The policy solver (default :class:`birl.inference.ExactSolver`).
    checkpoint : str or PathLike, optional
        File (``.npz``) written atomically after every block; if it exists when the run
        starts, the run resumes from it (it must come from the same arguments, else
        ``ValueError``). A finished run's checkpoint returns its draws without running.
    checkpoint_every : int, optional
        Recorded draws per block (default: all draws of a chain in one block). Warm-up runs
        in blocks of ``checkpoint_every · thinning`` iterations.
    callback : callable, optional
        ``callback(done, total)`` after every block, in kernel iterations over all chains.
    **model_kwargs
        The model's keyword arguments (``prior``, ``r_max``, ``alpha``, …).

    Returns
    -------
    PolicyWalkRun

    Examples
    --------
    >>> import jax, numpy as np
    >>> from birl.models import Demonstrations, Problem, birl_model
    >>> T = np.zeros((2, 2, 2)); T[:, 0, 0] = 1.0; T[:, 1, 1] = 1.0
    >>> problem = Problem.from_tabular(T, gamma=0.9)
    >>> demos = Demonstrations(states=np.array([0, 1, 1]), actions=np.array([1, 1, 1]))
    >>> run = run_policywalk(birl_model, problem, demos, rng_key=jax.random.key(0),
    ...                      num_warmup=10, num_samples=20, num_chains=2, step_size=0.5,
    ...                      alpha=2.0)
    >>> run.reward.shape, run.sample_stats["accept_prob"].shape
    ((2, 20, 2), (2, 20))
    """
    start_time = time.perf_counter()
    _check_run_inputs(problem, demos)
    num_warmup = _count("num_warmup", num_warmup, 0)
    num_samples = _count("num_samples", num_samples, 1)
    num_chains = _count("num_chains", num_chains, 1)
    thinning = _count("thinning", thinning, 1)
    if num_samples % thinning:
        raise ValueError(
            f"num_samples ({num_samples}) must be a multiple of thinning ({thinning}) so that "
            f"every chain records num_samples / thinning draws"
        )
    num_draws = num_samples // thinning
    options = _kernel_options(
        step_size, adapt_step_size, target_accept_prob, redraw_prob, shift_move
    )
    block = (
        num_draws if checkpoint_every is None else _count("checkpoint_every", checkpoint_every, 1)
    )
    block = min(block, num_draws)
    solver = ExactSolver() if solver is None else solver
    leaves = _demo_leaves(problem, demos)
    comp = _compiled(model, problem, solver, options, leaves, model_kwargs, block)
    leaves = tuple(jnp.asarray(x) for x in leaves)
    keys = [rng_key] if num_chains == 1 else list(jax.random.split(rng_key, num_chains))
    signature = json.dumps(
        {
            "model": f"{getattr(model, '__module__', '')}.{getattr(model, '__qualname__', '')}",
            "solver": _stable_repr(solver),
            "kernel": _stable_repr(sorted(options.items())),
            "problem": problem_fingerprint(problem),
            "demos": _digest(*leaves),
            "model_kwargs": _kwargs_fingerprint(model_kwargs),
            "rng_key": _key_repr(rng_key),
            "num_warmup": num_warmup,
            "num_samples": num_samples,
            "num_chains": num_chains,
            "thinning": thinning,
        },
        sort_keys=True,
    )

    n_states = problem.num_states
    total = num_chains * (num_warmup + num_samples)
    template = comp.init(keys[0], leaves, num_warmup)
    reward = np.zeros((num_chains, num_draws, n_states), np.asarray(template.z["reward"]).dtype)
    alpha = None
    if "alpha" in template.z:
        alpha = np.zeros((num_chains, num_draws), np.asarray(template.z["alpha"]).dtype)
    stats = {
        f: np.zeros((num_chains, num_draws), np.asarray(getattr(template, f)).dtype)
        for f in comp.fields
    }
    accept_sum = np.zeros(num_chains, np.float64)
    chain, warm_done, draws_done = 0, 0, 0
    states: dict[int, Any] = {}
    path = None if checkpoint is None else Path(checkpoint)
    resumed = 0
    if path is not None and path.exists():
        data = _load_checkpoint(path, signature)
        chain, warm_done, draws_done = (int(data[k]) for k in ("chain", "warm_done", "draws_done"))
        reward[...] = data["reward"]
        if alpha is not None:
            alpha[...] = data["alpha"]
        for f in comp.fields:
            stats[f][...] = data[f"stat_{f}"]
        accept_sum[...] = data["accept_sum"]
        for c in range(min(chain + 1, num_chains)):
            states[c] = _state_from_arrays(template, data, f"state{c}_")
        resumed = chain * (num_warmup + num_samples) + warm_done + draws_done * thinning
        resumed = min(resumed, total)

    def save():
        if path is None:
            return
        arrays = {
            "format": np.array(CHECKPOINT_FORMAT),
            "signature": np.array(signature),
            "chain": np.array(chain),
            "warm_done": np.array(warm_done),
            "draws_done": np.array(draws_done),
            "reward": reward,
            **({} if alpha is None else {"alpha": alpha}),
            "accept_sum": accept_sum,
            **{f"stat_{f}": v for f, v in stats.items()},
        }
        for c, st in states.items():
            arrays.update(_state_arrays(st, f"state{c}_"))
        atomic_write_npz(path, arrays)

    def report():
        if callback is not None:
            done = chain * (num_warmup + num_samples) + warm_done + draws_done * thinning
            callback(min(done, total), total)

    warm_block = block * thinning
    while chain < num_chains:
        state = states.get(chain)
        if state is None:
            state = template if chain == 0 else comp.init(keys[chain], leaves, num_warmup)
            states[chain] = state
        while warm_done < num_warmup:
            n = min(warm_block, num_warmup - warm_done)
            state, acc, _, _ = comp.collect(state, leaves, 1, n)
            accept_sum[chain] += float(acc)
            warm_done += n
            states[chain] = state
            save()
            report()
        while draws_done < num_draws:
            n = min(block, num_draws - draws_done)
            state, acc, rew, sts = comp.collect(state, leaves, n, thinning)
            reward[chain, draws_done : draws_done + n] = np.asarray(rew["reward"])[:n]
            if alpha is not None:
                alpha[chain, draws_done : draws_done + n] = np.asarray(rew["alpha"])[:n]
            for f in comp.fields:
                stats[f][chain, draws_done : draws_done + n] = np.asarray(sts[f])[:n]
            accept_sum[chain] += float(acc)
            draws_done += n
            states[chain] = state
            save()
            report()
        if chain + 1 < num_chains:
            chain, warm_done, draws_done = chain + 1, 0, 0
        else:
            break
    iterations = np.full(num_chains, num_warmup + num_samples)
    solver_calls = np.array([int(states[c].num_solver_calls) for c in range(num_chains)])
    return PolicyWalkRun(
        reward=reward,
        alpha=alpha,
        sample_stats=stats,
        acceptance_rate=accept_sum / iterations,
        num_solver_calls=solver_calls,
        num_iterations=iterations,
        resumed_iterations=int(resumed),
        wall_time=time.perf_counter() - start_time,
    )
