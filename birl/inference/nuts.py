"""NUTS on the BIRL posterior, through a differentiable ``Q*(R)`` with an implicit derivative.

The potential and its derivative are :func:`birl.inference.implicit_q.differentiable_q`
(its module explains the derivative and the two solvers).

:func:`run_nuts` runs numpyro's NUTS kernel on :func:`nuts_model` (which is
:func:`birl.models.birl_model` with ``q_fn=differentiable_q``) in one compiled program —
initialisation, warm-up and sampling of every chain — with the demonstrations as its
argument, so that repeated runs on one problem (the trials of an experiment setting) share
one compilation.
"""

from __future__ import annotations

import hashlib
import time
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import numpyro.distributions as dist
from jax import lax
from numpyro.infer.hmc import hmc
from numpyro.infer.util import initialize_model

from birl.inference import implicit_q
from birl.inference.implicit_q import (
    NUTS_SOLVERS,
    differentiable_q,
    expect_transpose,
    reference_evaluation,
)
from birl.inference.laplace import given_start_and_mass
from birl.models.demonstrations import Demonstrations
from birl.models.likelihood import birl_model
from birl.models.problem import Problem
from birl.xla_threads import process_cpus, xla_cpu_threads

__all__ = [
    "CHAIN_METHODS",
    "NUTSAlgorithm",
    "NUTSInfo",
    "NUTSRun",
    "NUTS_SOLVERS",
    "available_cores",
    "build_nuts",
    "differentiable_q",
    "expect_transpose",
    "nuts_model",
    "run_nuts",
]


_CACHE: OrderedDict = OrderedDict()
_CACHE_SIZE = 8

CHAIN_METHODS = ("parallel", "sequential")
"""How :func:`run_nuts` runs its chains."""


def available_cores() -> int:
    """The chains this process can run at once: the CPU cores it may run on (its affinity
    mask, else ``os.cpu_count()``), and no more than XLA's CPU pool has threads
    (:func:`birl.xla_threads.xla_cpu_threads`: with one thread, chains run from several
    threads would all queue on it)."""
    return min(process_cpus(), xla_cpu_threads())


# --------------------------------------------------------------------------- model
def nuts_model(problem: Problem, demos: Demonstrations, reference=None, *,
               solver: str = "iterative", **kwargs):  # fmt: skip
    """:func:`birl.models.birl_model` with ``q_fn=differentiable_q`` (for ``NUTS`` or ``HMC``).

    ``kwargs`` are the model's (``prior``, ``r_max``, ``sigma``, ``alpha``, ``gp``);
    ``solver`` and ``reference`` (an (S, S) :func:`~birl.inference.implicit_q.
    reference_evaluation`, a model argument so that it may be traced) are
    :func:`differentiable_q`'s.
    """
    q_fn = partial(differentiable_q, solver=solver, reference=reference)
    return birl_model(problem, demos, q_fn=q_fn, **kwargs)


def _model_args(traced) -> tuple:
    """The model's dynamic arguments: ``(demos,)`` or ``(demos, reference)``."""
    return traced if isinstance(traced, tuple) else (traced,)


@jax.tree_util.register_pytree_node_class
class _TracedDemonstrations(Demonstrations):
    """Demonstrations whose arrays may be tracers, with the ``(N·L, K)`` emission precomputed,
    so that they can be an argument of the compiled chain."""

    def __init__(self, states, actions, emission):  # bypasses the numpy validation
        object.__setattr__(self, "states", states)
        object.__setattr__(self, "actions", actions)
        object.__setattr__(self, "emission", emission)

    def log_emission(self, problem):
        return self.emission

    def validate(self, problem):
        """Nothing to do: :func:`_traced_demos` validated the demonstrations it was built from
        (a traced copy is checked once, not inside the compiled potential)."""

    def tree_flatten(self):
        return (self.states, self.actions, self.emission), None

    @classmethod
    def tree_unflatten(cls, aux, children):
        return cls(*children)


def _traced_demos(problem: Problem, demos: Demonstrations) -> _TracedDemonstrations:
    demos.validate(problem)
    s, a = demos.pairs()
    dtype = problem.transition.dtype
    emission = np.asarray(demos.log_emission(problem)).astype(dtype)
    actions = np.asarray(a, dtype=dtype if problem.is_continuous else np.int32)
    return _TracedDemonstrations(jnp.asarray(s, jnp.int32), jnp.asarray(actions), emission)


def _fingerprint(problem: Problem) -> str:
    h = hashlib.blake2b(digest_size=16)
    for a in (problem.transition, problem.means, problem.features):
        if a is None:
            h.update(b"<none>")
        else:
            arr = np.ascontiguousarray(np.asarray(a))
            h.update(f"{arr.dtype.str}{arr.shape}".encode())
            h.update(arr.tobytes())
    sp = problem.action_space
    h.update(repr((problem.gamma, problem.sigma, sp)).encode())
    return h.hexdigest()


def _model_key(value):
    """A hashable stand-in for a model keyword argument (a distribution by its parameters)."""
    if isinstance(value, dist.Distribution):
        params = sorted(
            (k, np.asarray(v).tobytes())
            for k, v in vars(value).items()
            if isinstance(v, jax.Array | np.ndarray | float | int)
        )
        return (type(value).__name__, tuple(params))
    try:
        hash(value)
    except TypeError:
        return ("id", id(value))
    return value


class NUTSRun(NamedTuple):
    """The outcome of :func:`run_nuts`."""

    samples: dict
    """Constrained draws by site: ``"reward"`` (chain, draw, S), ``"alpha"`` (chain, draw) when
    ``α`` has a hyperprior."""
    sample_stats: dict
    """Per draw (chain, draw): ``diverging``, ``num_steps`` (leapfrog steps), ``accept_prob``,
    ``energy``, ``tree_depth`` (``⌊log₂ num_steps⌋ + 1``)."""
    step_size: np.ndarray
    """(chain,) the step size adapted in warm-up."""
    inverse_mass_matrix: np.ndarray
    """(chain, D) or (chain, D, D) the adapted inverse mass matrix (unconstrained space)."""
    sampling_time: float
    """Wall-clock seconds of the compiled chains (warm-up and sampling, all chains; with
    ``chain_method="parallel"`` several chains at once)."""
    compile_time: float
    """Seconds spent tracing and compiling (0 when the compiled chain came from the cache)."""
    last_state: Any = None
    """The chains' last NUTS states (numpyro ``HMCState``, stacked over chains): pass the run
    as ``run_nuts(..., continue_from=run)`` to draw more from where it stopped."""

    @property
    def reward(self) -> np.ndarray:
        """(chain, draw, S) — the reward draws."""
        return self.samples["reward"]


class NUTSInfo(NamedTuple):
    """What one NUTS transition did (arrays only; ArviZ's sample-stat names)."""

    accept_prob: jax.Array
    """() — mean Metropolis acceptance over the trajectory's tree."""
    diverging: jax.Array
    """() bool — the trajectory diverged."""
    num_steps: jax.Array
    """() int — leapfrog steps."""
    energy: jax.Array
    """() — the Hamiltonian at the new state."""


class NUTSAlgorithm(NamedTuple):
    """NUTS on a BIRL posterior as pure functions (:func:`build_nuts`)."""

    init: Any
    """``(rng_key) -> HMCState`` — an over-dispersed start, the warm-up schedule set."""
    step: Any
    """``(rng_key, state) -> (HMCState, NUTSInfo)`` — one transition (adapting in warm-up)."""
    constrain: Any
    """``(state) -> dict`` — the state's sample in the model's space (``"reward"``, …)."""


def _nuts_binder(problem, model_kwargs, settings, traced, rng_key):
    """``bind(demos) -> NUTSAlgorithm``: the model initialised once on the concrete
    demonstrations ``traced``; ``bind`` takes demonstrations of the same shapes (tracers
    inside a compiled program) as the potential's argument."""
    num_warmup, _, target, depth, dense, solver, radius, _ = settings
    model = partial(nuts_model, problem, solver=solver, **model_kwargs)
    info, potential_fn_gen, postprocess_fn, _ = initialize_model(
        rng_key, model, model_args=_model_args(traced), dynamic_args=True
    )
    init_kernel, sample_kernel = hmc(potential_fn_gen=potential_fn_gen, algo="NUTS")
    prototype = info.z
    return partial(_bind, init_kernel, sample_kernel, postprocess_fn, prototype, settings)


def _bind(init_kernel, sample_kernel, postprocess_fn, prototype, settings, demos):
    num_warmup, _, target, depth, dense, _, radius, (given_start, given_mass) = settings
    args = _model_args(demos)

    def init(start):
        # ``start``: a chain's key, or with a given start or mass ``(key, z0, mass)`` (the
        # reward's unconstrained start, the fixed inverse mass matrix; either may be None)
        key, z_given, mass = start if (given_start or given_mass) else (start, None, None)
        k_init, k_chain = jax.random.split(key)
        leaves, tree = jax.tree.flatten(prototype)
        keys = jax.random.split(k_init, len(leaves))
        z0 = jax.tree.unflatten(
            tree,
            [
                jax.random.uniform(k, jnp.shape(x), jnp.result_type(x), -radius, radius)
                for k, x in zip(keys, leaves)
            ],
        )
        if given_start:
            z0 = dict(z0, reward=jnp.asarray(z_given, jnp.result_type(z0["reward"])))
        fixed = {}
        if given_mass:
            fixed = dict(inverse_mass_matrix=mass, adapt_mass_matrix=False)
        return init_kernel(
            z0,
            num_warmup,
            dense_mass=dense,
            target_accept_prob=target,
            max_tree_depth=depth,
            model_args=args,
            rng_key=k_chain,
            **fixed,
        )

    def step(key, state):
        new = sample_kernel(state._replace(rng_key=key), model_args=args)
        return new, NUTSInfo(new.accept_prob, new.diverging, new.num_steps, new.energy)

    constrain = postprocess_fn(*args)
    return NUTSAlgorithm(init, step, lambda state: constrain(state.z))


def build_nuts(
    problem: Problem,
    demos: Demonstrations,
    *,
    rng_key=None,
    num_warmup: int = 500,
    target_accept_prob: float = 0.8,
    max_tree_depth: int = 10,
    dense_mass: bool = False,
    solver: str = "iterative",
    init_radius: float = 2.0,
    **model_kwargs,
) -> NUTSAlgorithm:
    """NUTS on the BIRL posterior as pure ``(init, step, constrain)`` functions.

    The same shape as :func:`birl.inference.build_policywalk`: ``init(rng_key) -> state``,
    ``step(rng_key, state) -> (state, NUTSInfo)``, both jit-able; the state is numpyro's
    ``HMCState`` (the step's key replaces the one it carries, so the step is a function of
    its arguments). The kernel is numpyro's NUTS on :func:`nuts_model` (what
    :func:`run_nuts` compiles end to end; driving ``step`` with each state's own
    ``rng_key`` reproduces its chains). ``rng_key`` (default ``key(0)``) only seeds the
    model's trace; ``model_kwargs`` are the model's (``prior``, ``r_max``, ``alpha``, …).

    Examples
    --------
    >>> import jax, numpy as np
    >>> from birl.models import Demonstrations, Problem
    >>> T = np.zeros((2, 2, 2)); T[:, 0, 0] = 1.0; T[:, 1, 1] = 1.0
    >>> p = Problem.from_tabular(T, gamma=0.9)
    >>> d = Demonstrations(states=np.array([0, 1, 1]), actions=np.array([1, 1, 1]))
    >>> init, step, constrain = build_nuts(p, d, num_warmup=10, alpha=5.0)
    >>> state, info = jax.jit(step)(jax.random.key(1), init(jax.random.key(0)))
    >>> constrain(state)["reward"].shape, bool(info.diverging)
    ((2,), False)
    """
    if not isinstance(problem, Problem):
        raise TypeError(f"build_nuts needs a birl Problem; got {type(problem).__name__}")
    if not isinstance(demos, Demonstrations):
        raise TypeError(f"build_nuts needs birl Demonstrations; got {type(demos).__name__}")
    if solver not in NUTS_SOLVERS:
        raise ValueError(f"unknown solver {solver!r}; expected one of {NUTS_SOLVERS}")
    settings = (int(num_warmup), 0, float(target_accept_prob), int(max_tree_depth),
                bool(dense_mass), solver, float(init_radius), (False, False))  # fmt: skip
    kwargs = dict(dict(prior="uniform", r_max=1.0, sigma=1.0, alpha=1.0, gp=None), **model_kwargs)
    key = jax.random.key(0) if rng_key is None else rng_key
    traced = _traced_demos(problem, demos)
    return _nuts_binder(problem, kwargs, settings, traced, key)(traced)


def _sample(alg: NUTSAlgorithm, state, num_samples: int):
    """``num_samples`` transitions from ``state``, each with the state's own key (numpyro's
    ``sample_kernel`` exactly): draws, stats, the adapted step size and mass, the last state."""

    def step(s, _):
        s, info = alg.step(s.rng_key, s)
        stats = (info.diverging, info.num_steps, info.accept_prob, info.energy)
        return s, (alg.constrain(s), stats)

    last, (draws, stats) = lax.scan(step, state, None, length=num_samples)
    adapt = last.adapt_state
    return draws, stats, adapt.step_size, adapt.inverse_mass_matrix, last


def _compiled_chains(problem, model_kwargs, settings, traced, args, *, resume: bool = False):
    """``(chains, compile_time)``: the compiled program ``chains(args, demos)`` for a problem,
    model, NUTS settings and the shapes of ``args`` (cached), and the seconds it took to
    build it. ``args`` are the chains' keys (start, warm up, sample), or with ``resume`` their
    last states (``settings[1]`` more transitions from each, no warm-up)."""
    key = repr(
        (
            resume,
            implicit_q.SWEEPS_PER_CHECK,  # read when the potential is traced
            _fingerprint(problem),
            [(np.shape(x), str(x.dtype)) for x in jax.tree.leaves(traced)],
            tuple(sorted((k, _model_key(v)) for k, v in model_kwargs.items())),
            settings,
            [(np.shape(x), str(x.dtype)) for x in jax.tree.leaves(args)],
        )
    )
    if key in _CACHE:
        _CACHE.move_to_end(key)
        return _CACHE[key], 0.0
    start = time.perf_counter()
    if resume:  # no warm-up: nothing adapts whatever the state's iteration count
        settings = (0, *settings[1:])
    num_warmup, num_samples = settings[:2]
    bind = _nuts_binder(problem, model_kwargs, settings, traced, jax.random.key(0))

    def one_chain(key, demos):
        # The NUTS functions of these (traced) demonstrations; each step with the state's
        # own key, which is numpyro's sample_kernel exactly.
        alg = bind(demos)
        state = alg.init(key)
        state = lax.fori_loop(0, num_warmup, lambda i, s: alg.step(s.rng_key, s)[0], state)
        return _sample(alg, state, num_samples)

    def chains(keys, demos):
        return lax.map(lambda k: one_chain(k, demos), keys)

    def resumed(states, demos):
        alg = bind(demos)
        # numpyro's sample kernel reads settings its init kernel records when traced (tree
        # depth, warm-up length); the init's own result is unused, so it is compiled away
        alg.init(_dummy_start(settings, states))
        return lax.map(lambda st: _sample(alg, st, num_samples), states)

    compiled = jax.jit(resumed if resume else chains).lower(args, traced).compile()
    _CACHE[key] = compiled
    while len(_CACHE) > _CACHE_SIZE:
        _CACHE.popitem(last=False)
    return _CACHE[key], time.perf_counter() - start


def _dummy_start(settings, states):
    """A start of the right structure for tracing a resumed chain's (unused) init."""
    given_start, given_mass = settings[-1]
    key = jax.random.key(0)
    if not (given_start or given_mass):
        return key
    mass = states.adapt_state.inverse_mass_matrix
    mass = mass[("reward",)] if isinstance(mass, dict) else mass
    z = states.z["reward"]
    return (key, z[0] if given_start else None, mass[0] if given_mass else None)


def run_nuts(
    problem: Problem,
    demos: Demonstrations,
    *,
    rng_key,
    num_warmup: int = 500,
    num_samples: int = 500,
    num_chains: int = 4,
    prior: str = "uniform",
    r_max: float = 1.0,
    sigma: float = 1.0,
    alpha=1.0,
    gp=None,
    target_accept_prob: float = 0.8,
    max_tree_depth: int = 10,
    dense_mass: bool = False,
    solver: str = "iterative",
    init_radius: float = 2.0,
    continue_from: NUTSRun | None = None,
    chain_method: str = "parallel",
    init_params=None,
    inverse_mass_matrix=None,
    reference_policy=None,
) -> NUTSRun:
    """NUTS on the BIRL posterior (numpyro's NUTS kernel), compiled end to end.

    The target is ``p(R, α | D) ∝ p(R) p(α) Π_i p(a_i | s_i, R, α)``
    (:func:`birl.models.birl_model`); NUTS samples it in numpyro's unconstrained space (the
    uniform box through a logit transform, ``α`` through a log), with a diagonal (or dense)
    mass matrix and step size adapted during warm-up (Stan's windowed adaptation, dual
    averaging towards ``target_accept_prob``). The gradient of ``log p(D | R)`` is the
    implicit derivative of :func:`differentiable_q` (module docstring): one value iteration
    and one adjoint solve per leapfrog step.

    Parameters
    ----------
    problem, demos
        The lifted MDP and the expert's pairs.
    rng_key : jax.Array
        The run's key (typed or raw); chain ``c`` uses ``split(rng_key, num_chains)[c]``.
    num_warmup, num_samples : int
        Warm-up (adaptation, discarded) and recorded iterations per chain.
    num_chains : int
        Chains, each from its own over-dispersed start, uniform on
        ``[−init_radius, init_radius]`` in the unconstrained space (for the uniform prior on
        ``[−r_max, r_max]`` that is ``r ∈ ±r_max·tanh(init_radius / 2)`` = ±0.76 r_max).
    prior, r_max, sigma, alpha, gp
        The model's prior and rationality (:func:`birl.models.birl_model`; ``alpha`` a float
        or a hyperprior distribution, then ``"alpha"`` is sampled too).
    target_accept_prob, max_tree_depth, dense_mass
        NUTS settings.
    solver : {"iterative", "lu"}
        :func:`differentiable_q`'s solver.
    continue_from : NUTSRun, optional
        A run of the same problem, demonstrations and settings: its chains go on from their
        last states (``last_state``) for ``num_samples`` more draws, with the step size and
        mass matrix they adapted (no warm-up: ``num_warmup``, ``rng_key``, ``num_chains`` and
        ``init_radius`` are not used). The draws are exactly those a single run of the summed
        length would have made after the first run's.
    chain_method : {"parallel", "sequential"}
        ``"parallel"`` (default): one compiled single-chain program, run for as many chains
        at once as the process has cores and XLA pool threads (:func:`available_cores`),
        each call in its own thread (XLA releases the GIL while it runs). ``"sequential"``:
        all chains one after the other inside one compiled program (``lax.map``). The draws
        are the same, bit for bit (tested); on one core, or inside a pool of worker processes
        that already fills the cores, ``"sequential"`` avoids the threads.
    init_params : array (num_chains, S), optional
        The chains' starts in the reward's unconstrained space (the reward itself under the
        Gaussian and GP priors), instead of the uniform draws of ``init_radius``; e.g. draws
        from an inflated Laplace approximation (:func:`birl.inference.laplace_start`).
    inverse_mass_matrix : array (S, S) or (S,), optional
        A fixed inverse mass matrix over the unconstrained reward (dense, or its diagonal):
        the warm-up then adapts only the step size. With the covariance of the Laplace
        approximation (:func:`birl.inference.laplace_approximation`) this is NUTS in
        coordinates that whiten the posterior's Gaussian approximation, which leaves the
        target unchanged (the mass matrix is the kinetic energy's, not the posterior's)
        and takes the leapfrog steps a draw from the tree-depth cap to a few dozen where the
        likelihood's curvature spans orders of magnitude (the on-ramp merge). Not with a
        hyperprior on ``alpha`` (the mass covers the reward only).
    reference_policy : array (S,) of action indices, optional
        A policy the posterior sits near (the Laplace approximation's ``policy``): the
        potential's value and adjoint iterations start from its solution
        (:func:`~birl.inference.implicit_q.reference_evaluation`), the same target in fewer
        sweeps (the changelog has the figures). Needs ``solver="iterative"``.

    Returns
    -------
    NUTSRun
        Draws ``samples["reward"]`` (chain, draw, S), sample stats (chain, draw), the adapted
        step sizes and mass matrices, and the sampling and compile times.

    Notes
    -----
    This is numpyro's NUTS (``numpyro.infer.hmc.hmc(algo="NUTS")``, the kernel behind
    ``MCMC(NUTS(model))``) driven by one ``jax.jit`` program: initialisation, warm-up and
    sampling of one chain (``"parallel"``) or of all (``"sequential"``). ``numpyro.infer.MCMC``
    would compile its loop again for every
    chain and every new set of demonstrations; here the
    program is cached per (problem content, demonstration shapes, model settings, NUTS
    settings) and the demonstrations are its argument, so the trials of an experiment
    setting compile once. ``MCMC(NUTS(nuts_model), ...).run(key, problem, demos)`` also
    works for one-off use.

    Examples
    --------
    >>> import jax, numpy as np
    >>> from birl.models import Demonstrations, Problem
    >>> T = np.zeros((2, 2, 2)); T[:, 0, 0] = 1.0; T[:, 1, 1] = 1.0
    >>> p = Problem.from_tabular(T, gamma=0.9)
    >>> d = Demonstrations(states=np.array([0, 1, 1]), actions=np.array([1, 1, 1]))
    >>> run = run_nuts(p, d, rng_key=jax.random.key(0), num_warmup=100, num_samples=100,
    ...                num_chains=2, alpha=5.0)
    >>> run.reward.shape, run.sample_stats["diverging"].shape
    ((2, 100, 2), (2, 100))
    """
    if not isinstance(problem, Problem):
        raise TypeError(f"run_nuts needs a birl Problem; got {type(problem).__name__}")
    if not isinstance(demos, Demonstrations):
        raise TypeError(f"run_nuts needs birl Demonstrations; got {type(demos).__name__}")
    for name, v, low in (
        ("num_warmup", num_warmup, 0),
        ("num_samples", num_samples, 1),
        ("num_chains", num_chains, 1),
        ("max_tree_depth", max_tree_depth, 1),
    ):
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < low:
            raise ValueError(f"{name} must be an integer >= {low}; got {v!r}")
    if not 0.0 < float(target_accept_prob) < 1.0:
        raise ValueError(f"target_accept_prob must lie in (0, 1); got {target_accept_prob}")
    if not float(init_radius) > 0:
        raise ValueError(f"init_radius must be positive; got {init_radius}")
    if solver not in NUTS_SOLVERS:
        raise ValueError(f"unknown solver {solver!r}; expected one of {NUTS_SOLVERS}")
    if chain_method not in CHAIN_METHODS:
        raise ValueError(f"unknown chain_method {chain_method!r}; expected one of {CHAIN_METHODS}")
    traced = _traced_demos(problem, demos)
    if reference_policy is not None:
        if solver != "iterative":
            raise ValueError(f"reference_policy needs solver='iterative'; got {solver!r}")
        m = reference_evaluation(problem, reference_policy)
        traced = (traced, jnp.asarray(m, problem.transition.dtype))
    model_kwargs = dict(prior=prior, r_max=r_max, sigma=sigma, alpha=alpha, gp=gp)
    start, mass = given_start_and_mass(problem, init_params, inverse_mass_matrix,
                                       int(num_chains), alpha, continue_from)  # fmt: skip
    if mass is not None:
        dense_mass = mass.ndim == 2
    settings = (
        int(num_warmup),
        int(num_samples),
        float(target_accept_prob),
        int(max_tree_depth),
        bool(dense_mass),
        solver,
        float(init_radius),
        (start is not None, mass is not None),
    )
    key = rng_key
    if not jax.dtypes.issubdtype(jnp.asarray(key).dtype, jax.dtypes.prng_key):
        key = jax.random.wrap_key_data(jnp.asarray(key, jnp.uint32))
    if continue_from is None:
        args = jax.random.split(key, int(num_chains))
        if start is not None or mass is not None:
            args = (args, start, None if mass is None else jnp.broadcast_to(
                mass, (int(num_chains), *mass.shape)))  # fmt: skip
    elif not isinstance(continue_from, NUTSRun) or continue_from.last_state is None:
        raise TypeError("continue_from must be a NUTSRun returned by run_nuts")
    else:
        args = continue_from.last_state
    resume = continue_from is not None
    n = int(jax.tree.leaves(args)[0].shape[0])
    threads = min(n, available_cores()) if chain_method == "parallel" else 1
    if threads <= 1:
        chains, compile_time = _compiled_chains(problem, model_kwargs, settings, traced, args,
                                                resume=resume)  # fmt: skip
        start = time.perf_counter()
        out = jax.block_until_ready(chains(args, traced))
    else:
        per_chain = [jax.tree.map(lambda x, i=i: x[i : i + 1], args) for i in range(n)]
        chains, compile_time = _compiled_chains(problem, model_kwargs, settings, traced,
                                                per_chain[0], resume=resume)  # fmt: skip
        start = time.perf_counter()
        with ThreadPoolExecutor(max_workers=threads) as pool:
            parts = list(pool.map(lambda a: jax.block_until_ready(chains(a, traced)), per_chain))
        out = jax.tree.map(lambda *xs: jnp.concatenate(xs), *parts)
    draws, stats, step_size, inv_mass, last = out
    sampling_time = time.perf_counter() - start
    diverging, num_steps, accept_prob, energy = (np.asarray(x) for x in stats)
    sample_stats = {
        "diverging": diverging.astype(bool),
        "num_steps": num_steps.astype(np.int64),
        "accept_prob": accept_prob,
        "energy": energy,
        "tree_depth": np.floor(np.log2(np.maximum(num_steps, 1))).astype(np.int64) + 1,
    }
    return NUTSRun(
        samples={k: np.asarray(v) for k, v in draws.items()},
        sample_stats=sample_stats,
        step_size=np.asarray(step_size),
        inverse_mass_matrix=np.asarray(inv_mass),
        sampling_time=sampling_time,
        compile_time=compile_time,
        last_state=last,
    )
