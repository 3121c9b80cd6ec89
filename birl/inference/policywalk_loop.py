"""PolicyWalk's compiled chain programs: one compilation per shape and static options.

A chain is a loop of :meth:`birl.inference.PolicyWalk.sample` calls (the pure step of
:func:`~birl.inference.build_policywalk` on the chain's state and key). Compiled as a
closure over the problem and the demonstrations (what ``numpyro.infer.MCMC`` does: its
``fori_collect`` wraps a fresh ``jit`` around a fresh loop body on every ``run``), every run
compiles it anew. Here the loop is one module-level program (:func:`collect`) whose static
arguments are the kernel's options, the model and its keyword arguments, and the static
parts of the problem (``γ``, its layout, the action space); the problem's arrays, the
demonstrations and the chain's state are traced arguments. Every chain of the same shapes
and options reuses one compilation, in this process.

* :func:`collect` runs ``skip`` iterations, then ``count`` blocks of ``steps`` iterations,
  recording chosen fields of the state after each block.
* :func:`init` is the kernel's ``init`` compiled the same way. A full-Gaussian reward prior
  (``birl_model(prior="gp")``) is read from the model's site with NumPy (the precision in
  float64) and enters the program as data: its mean, Cholesky factor and precision.
* ``MCMC(PolicyWalk(...), progress_bar=False).run`` runs its chains through :func:`collect`:
  the loop of ``numpyro.infer.mcmc`` is routed here for a PolicyWalk kernel (any other
  kernel, a progress bar, a model argument that is not a ``(Problem, Demonstrations)`` pair,
  or a run under a JAX transformation keeps numpyro's own loop). The draws are those of
  numpyro's loop: the same iterations, recorded after the same ones.

With the package's :func:`birl.models.birl_model` and a Gaussian reward prior, the step
leaves the prior's site out (the kernel scores it incrementally from its state), so the
features and the GP's hyperparameters do not enter the compiled step: the chains of every
GP prior on one problem shape share one compilation.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import inspect
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
import numpyro.infer.mcmc as _numpyro_mcmc
from jax import lax
from numpyro.util import nested_attrgetter

from birl.inference import _compile_ahead
from birl.inference._threefry import unrolled_threefry
from birl.inference.policywalk_core import _is_typed_key
from birl.models.demonstrations import Demonstrations
from birl.models.likelihood import birl_model
from birl.models.problem import Problem

__all__ = [
    "ArrayDemonstrations",
    "clear_compiled",
    "collect",
    "demo_leaves",
    "init",
    "problem_leaves",
]


# --------------------------------------------------------------------------- traced data
@jax.tree_util.register_pytree_node_class
class ArrayDemonstrations(Demonstrations):
    """Demonstrations whose arrays may be JAX tracers, with a precomputed emission.

    :func:`birl.models.log_likelihood` reads ``pairs()`` and ``log_emission(problem)``; this
    subclass returns its stored ``(N·L, K)`` emission instead of recomputing it in NumPy, so
    the demonstrations can be an argument of a compiled chain.
    """

    def __init__(self, states, actions, emission):  # noqa: D107 - bypasses numpy validation
        object.__setattr__(self, "states", states)
        object.__setattr__(self, "actions", actions)
        object.__setattr__(self, "emission", emission)

    def log_emission(self, problem):
        return self.emission

    def tree_flatten(self):
        return (self.states, self.actions, self.emission), None

    @classmethod
    def tree_unflatten(cls, aux, children):
        return cls(*children)


def demo_leaves(problem: Problem, demos: Demonstrations):
    """``(states, actions, emission)`` of ``demos`` as arrays (validated against ``problem``)."""
    demos.validate(problem)
    s, a = demos.pairs()
    emission = np.asarray(demos.log_emission(problem))
    dtype = problem.transition.dtype
    actions = np.asarray(a, dtype=dtype if problem.is_continuous else np.int32)
    return (np.asarray(s, np.int32), actions, emission.astype(dtype))


class _ProblemStatic(NamedTuple):
    gamma: float
    dense: bool
    action_space: Any
    sigma: Any
    features: Any


def problem_leaves(problem: Problem):
    """``(arrays, static)``: the problem's arrays (traced) and the rest (static)."""
    arrays = (problem.transition, problem.neighbours, problem.local_transition, problem.means)
    static = _ProblemStatic(
        float(problem.gamma),
        bool(problem._dense),
        problem.action_space,
        problem.sigma,
        problem.features,
    )
    return arrays, static


def _rebuild_problem(arrays, static: _ProblemStatic) -> Problem:
    """A :class:`Problem` around (possibly traced) arrays, without validation."""
    transition, neighbours, local_transition, means = arrays
    p = object.__new__(Problem)
    fields = {
        "transition": transition,
        "gamma": static.gamma,
        "action_space": static.action_space,
        "means": means,
        "sigma": static.sigma,
        "features": static.features,
        "info": {},
        "neighbours": neighbours,
        "local_transition": local_transition,
        "_dense": static.dense,
    }
    for name, value in fields.items():
        object.__setattr__(p, name, value)
    return p


# --------------------------------------------------------------------------- static keys
class _Static:
    """A static ``jit`` argument compared by ``key`` that carries the objects it stands for.

    The compiled program traces with the ``value`` of the first key it sees; an equal key
    promises the same program.
    """

    __slots__ = ("key", "value")

    def __init__(self, key, value):
        self.key = key
        self.value = value

    def __hash__(self):
        return hash(self.key)

    def __eq__(self, other):
        return isinstance(other, _Static) and self.key == other.key


def _fingerprint(obj):
    """A hashable description of ``obj`` by content (identity for unknown objects)."""
    if obj is None or isinstance(obj, bool | int | float | complex | str):
        return (type(obj).__name__, obj)
    if isinstance(obj, np.ndarray | jax.Array | np.generic):
        arr = np.ascontiguousarray(np.asarray(obj))
        digest = hashlib.blake2b(arr.tobytes(), digest_size=16).hexdigest()
        return ("array", arr.dtype.str, arr.shape, digest)
    if isinstance(obj, tuple | list):
        return (type(obj).__name__, tuple(_fingerprint(x) for x in obj))
    if isinstance(obj, dict):
        return ("dict", tuple(sorted((str(k), _fingerprint(v)) for k, v in obj.items())))
    if isinstance(obj, dist.Distribution):
        try:
            leaves, aux = jax.tree_util.tree_flatten(obj)
        except Exception:  # a distribution that is no pytree: compared by identity
            return ("id", id(obj))
        return ("dist", str(aux), tuple(_fingerprint(x) for x in leaves))
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        values = tuple(
            (f.name, _fingerprint(getattr(obj, f.name))) for f in dataclasses.fields(obj) if f.init
        )
        return ("dataclass", type(obj), values)
    try:
        hash(obj)
    except TypeError:
        return ("id", id(obj))
    return ("object", obj)


def _leaves_gaussian_site_out(model) -> bool:
    """The model reads the features and ``gp=`` for its reward site only (the package's)."""
    return model is birl_model


def _sample_spec(kernel, problem: Problem, model_kwargs: dict, gaussian: bool) -> _Static:
    """The static argument of :func:`collect`: what the compiled step depends on."""
    static = problem_leaves(problem)[1]
    kwargs = dict(model_kwargs)
    key_kwargs, key_features = _without_gaussian_site(kernel, kwargs, static, gaussian)
    key = (
        kernel._sample_key(),
        _fingerprint(key_kwargs),
        static._replace(features=None),
        _fingerprint(key_features),
        gaussian,
    )
    return _Static(key, (kernel, kwargs, static))


def _init_spec(kernel, problem: Problem, model_kwargs: dict, gaussian: bool) -> _Static:
    """The static argument of :func:`init` (a Gaussian reward site's values are data)."""
    static = problem_leaves(problem)[1]
    kwargs = dict(model_kwargs)
    key_kwargs, key_features = _without_gaussian_site(kernel, kwargs, static, gaussian)
    key = (
        kernel._init_key(),
        _fingerprint(key_kwargs),
        static._replace(features=None),
        _fingerprint(key_features),
        gaussian,
    )
    return _Static(key, (kernel, kwargs, static))


def _without_gaussian_site(kernel, kwargs, static, gaussian):
    """The keyword arguments and features that key a program: with a Gaussian reward site
    of :func:`birl.models.birl_model`, neither ``gp=`` nor the features (they only build
    that site, which the programs take as data or leave out)."""
    if gaussian and _leaves_gaussian_site_out(kernel.model):
        return {k: v for k, v in kwargs.items() if k != "gp"}, None
    return kwargs, static.features


# --------------------------------------------------------------------------- Gaussian site
def _gaussian_site(kernel, problem: Problem, demos, model_kwargs: dict):
    """``(site distribution, GaussianPrior)`` of a full-Gaussian reward site (its constants
    read with NumPy), or ``None`` for any other prior."""
    from birl.inference.policywalk_core import _gaussian_from_site

    n, k = problem.num_states, problem.num_actions
    dtype = problem.transition.dtype
    kwargs = dict(model_kwargs, q_values=jnp.zeros((n, k), dtype))
    seeded = numpyro.handlers.seed(kernel.model, jax.random.key(0))

    def reward_fn(d):
        site = numpyro.handlers.trace(seeded).get_trace(problem, d, **kwargs).get("reward")
        return site["fn"] if site is not None and site["type"] == "sample" else None

    if isinstance(demos, ArrayDemonstrations):
        # Abstractly first: running the model eagerly compiles each of its ops, and only a
        # full-Gaussian prior needs the concrete look below.
        kinds = []
        traced = ArrayDemonstrations(*(jnp.asarray(x) for x in demos.tree_flatten()[0]))
        try:
            jax.eval_shape(lambda d: kinds.append(type(reward_fn(d))) or 0, traced)
        except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
            kinds = [dist.MultivariateNormal]  # the model reads its arguments with NumPy
        if not issubclass(kinds[-1], dist.MultivariateNormal):
            return None
    fn = reward_fn(demos)
    gaussian = None if fn is None else _gaussian_from_site(fn, n, dtype)
    return None if gaussian is None else (fn, gaussian)


class _ReplaceSite:
    """``model`` with the distribution of its sample site ``name`` replaced by ``fn``."""

    def __init__(self, model, name, fn):
        self.model, self.name, self.fn = model, name, fn
        functools.update_wrapper(self, model)

    def __call__(self, *args, **kwargs):
        with _SiteFn(self.name, self.fn):
            return self.model(*args, **kwargs)


class _SiteFn(numpyro.primitives.Messenger):
    def __init__(self, name, fn):
        self.name, self.site_fn = name, fn
        super().__init__()

    def process_message(self, msg):
        if msg["type"] == "sample" and msg["name"] == self.name:
            msg["fn"] = self.site_fn


# --------------------------------------------------------------------------- programs
def _record(state, fields, remove_sites):
    """The recorded fields of ``state`` (``"z"`` without ``remove_sites``), as a tuple."""
    values = []
    for name in fields:
        v = nested_attrgetter(name)(state)
        if name == "z" and remove_sites:
            v = {k: x for k, x in v.items() if k not in remove_sites}
        values.append(v)
    return tuple(values)


#: Rows one call of the compiled loop records: :func:`collect` runs a longer record in
#: calls of this many rows, so every run length shares one compilation.
RECORD_ROWS = 1024


@functools.partial(jax.jit, static_argnums=(0, 1))
def _collect_program(spec, record, state, problem_arrays, demo_arrays, acc, count, steps):
    kernel, kwargs, static = spec.value
    capacity, fields, remove_sites = record
    args = (_rebuild_problem(problem_arrays, static), ArrayDemonstrations(*demo_arrays))

    def one(_, carry):
        st, acc = carry
        st = kernel.sample(st, args, kwargs)
        return st, acc + st.accept_prob

    def draw(i, carry):
        st, acc, rows = carry
        st, acc = lax.fori_loop(0, steps, one, (st, acc))
        rows = jax.tree.map(lambda r, v: r.at[i].set(v), rows, _record(st, fields, remove_sites))
        return st, acc, rows

    def empty(x):
        x = jnp.asarray(x)
        return jnp.zeros((capacity, *x.shape), dtype=x.dtype) * x[None, ...]

    # One copy of the step: the warm-up (``skip``) is a call of its own, a single block of
    # ``skip`` steps whose row is dropped (two loops would compile the step twice).
    rows = jax.tree.map(empty, _record(state, fields, remove_sites))
    return lax.fori_loop(0, count, draw, (state, acc, rows))


def collect(
    kernel,
    state,
    problem: Problem,
    demo_arrays,
    model_kwargs: dict,
    *,
    skip,
    count,
    steps,
    capacity: int,
    fields: tuple,
    remove_sites: tuple = (),
):
    """Run a chain: ``skip`` iterations, then ``count`` blocks of ``steps`` iterations.

    Returns ``(state, accept_sum, rows)``: the last state, the sum of ``accept_prob`` over
    all iterations run, and per field of ``fields`` (attribute names of the state, dotted
    for nested ones; ``"z"`` drops ``remove_sites``) an array of ``capacity`` rows, row
    ``i < count`` the field after block ``i`` (rows past ``count`` are zeros). ``skip``,
    ``count`` and ``steps`` are traced and the record is filled :data:`RECORD_ROWS` rows per
    call of the compiled loop: one compilation serves every run length.
    """
    _compile_ahead.wait()  # a compilation that :func:`init` started
    gaussian = getattr(state, "gaussian", None) is not None
    spec = _sample_spec(kernel, problem, model_kwargs, gaussian)
    record = (RECORD_ROWS, tuple(fields), tuple(remove_sites))
    arrays = problem_leaves(problem)[0]
    i32 = functools.partial(jnp.asarray, dtype=jnp.int32)
    demo_arrays = tuple(jnp.asarray(x) for x in demo_arrays)
    count, capacity = int(count), int(capacity)
    if not 0 <= count <= capacity:
        raise ValueError(f"count must lie in [0, capacity={capacity}]; got {count}")
    acc = jnp.zeros(jnp.shape(state.accept_prob), state.lp.dtype)

    def run(state, acc, n, steps):  # the hash unrolled: faster, the same bits
        with unrolled_threefry():
            return _collect_program(
                spec, record, state, arrays, demo_arrays, acc, i32(n), i32(steps)
            )

    if int(skip) > 0:
        state, acc, _ = run(state, acc, 1, skip)
    pieces = []
    for lo in range(0, max(count, 1), RECORD_ROWS):  # one call even for count = 0
        state, acc, rows = run(state, acc, min(RECORD_ROWS, count - lo), steps)
        pieces.append(rows)
    if len(pieces) == 1 and capacity == RECORD_ROWS:
        return state, acc, pieces[0]

    def join(*parts):  # on the host: slicing on the device would compile for every length
        out = np.zeros((capacity, *parts[0].shape[1:]), parts[0].dtype)
        for i, part in enumerate(parts):
            lo = i * RECORD_ROWS
            hi = min(lo + RECORD_ROWS, count)
            out[lo:hi] = np.asarray(part)[: hi - lo]
        return jax.device_put(out)  # (``jnp.asarray`` would compile a copy per shape)

    return state, acc, jax.tree.map(join, *pieces)


@functools.partial(jax.jit, static_argnums=0)
def _init_program(spec, rng_key, problem_arrays, demo_arrays, num_warmup, site):
    kernel, kwargs, static = spec.value
    args = (_rebuild_problem(problem_arrays, static), ArrayDemonstrations(*demo_arrays))
    if site is None:
        return kernel.init(rng_key, num_warmup, None, args, kwargs)
    # A full-Gaussian reward site: its constants are arguments, and the model draws the
    # reward from a distribution with those (traced) parameters.
    (loc, scale_tril), gaussian = site
    fn = dist.MultivariateNormal(loc, scale_tril=scale_tril)
    model = _ReplaceSite(kernel.model, "reward", fn)
    return kernel.init_with(
        rng_key, num_warmup, None, args, kwargs, model=model, gaussian_prior=gaussian
    )


def _compile_collect_ahead(kernel, problem, model_kwargs, shape, arrays, demo_arrays, ahead):
    """Start compiling :func:`collect`'s program for a state of ``shape`` recording
    ``ahead = (fields, remove_sites)`` (:mod:`birl.inference._compile_ahead`)."""
    spec = _sample_spec(kernel, problem, model_kwargs, getattr(shape, "gaussian", None) is not None)
    acc = jax.ShapeDtypeStruct(jnp.shape(shape.accept_prob), shape.lp.dtype)
    i32 = jax.ShapeDtypeStruct((), jnp.int32)
    args = (spec, (RECORD_ROWS, *map(tuple, ahead)), shape, arrays, demo_arrays, acc, i32, i32)
    try:  # traced here: NumPyro's handlers are not thread-safe
        with unrolled_threefry():
            lowered = _collect_program.lower(*args)
    except Exception:  # collect's own call raises it
        return
    _compile_ahead.submit(lowered.compile)


def init(kernel, rng_key, num_warmup, problem: Problem, demo_arrays, model_kwargs: dict, *,
         ahead: tuple | None = None):  # fmt: skip
    """The kernel's initial state, compiled once per shape and options.

    A full-Gaussian reward site (read with NumPy, the precision in float64) enters the
    program as data: its mean, Cholesky factor and precision are arguments. ``ahead``: the
    chain's record ``(fields, remove_sites)``, whose :func:`collect` then compiles beside.
    """
    num_warmup = jnp.asarray(num_warmup, jnp.int32)
    demo_arrays = tuple(jnp.asarray(x) for x in demo_arrays)
    gaussian = _gaussian_site(kernel, problem, ArrayDemonstrations(*demo_arrays), model_kwargs)
    site = None
    if gaussian is not None:
        fn, constants = gaussian
        site = ((jnp.asarray(fn.loc), jnp.asarray(fn.scale_tril)), constants)
    spec = _init_spec(kernel, problem, model_kwargs, gaussian is not None)
    arrays = problem_leaves(problem)[0]
    try:
        if ahead is not None and _compile_ahead.ENABLED:
            shape = _init_program.eval_shape(spec, rng_key, arrays, demo_arrays, num_warmup, site)
            _compile_collect_ahead(kernel, problem, model_kwargs, shape, arrays, demo_arrays, ahead)
        return _init_program(spec, rng_key, arrays, demo_arrays, num_warmup, site)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        # A model that reads its arguments with NumPy: initialised eagerly.
        args = (problem, ArrayDemonstrations(*demo_arrays))
        return kernel.init(rng_key, num_warmup, None, args, dict(model_kwargs))


def init_plan(rng_key, init_params, model_args, model_kwargs):
    """``(problem, demos, kwargs)`` when a kernel's ``init`` can run :func:`init` (one key,
    no ``init_params``, a ``(Problem, Demonstrations)`` pair, called outside any JAX
    transformation), else ``None``."""
    if init_params is not None or _under_transform():
        return None
    if jnp.ndim(rng_key) != (0 if _is_typed_key(rng_key) else 1):
        return None
    args, kwargs = tuple(model_args or ()), dict(model_kwargs or {})
    if not (
        len(args) == 2
        and isinstance(args[0], Problem)
        and isinstance(args[1], Demonstrations)
        and not ({"problem", "demos"} & set(kwargs))
    ):
        return None
    return args[0], args[1], kwargs


def clear_compiled() -> None:
    """Forget the compiled chain programs (e.g. to bound memory)."""
    _compile_ahead.wait()
    _collect_program.clear_cache()
    _init_program.clear_cache()


# --------------------------------------------------------------------------- MCMC's loop
_NUMPYRO_FORI_COLLECT = getattr(
    _numpyro_mcmc.fori_collect, "_numpyro_fori_collect", _numpyro_mcmc.fori_collect
)


def _under_transform() -> bool:
    from jax._src.core import trace_state_clean

    return not trace_state_clean()


def _mcmc_plan(body_fun, init_val, transform, progbar, return_last_val):
    """``(kernel, state, args, kwargs, fields, remove_sites)`` when MCMC runs a PolicyWalk
    chain that :func:`collect` can run, else ``None``."""
    if progbar or not return_last_val or _under_transform():
        return None
    if not isinstance(body_fun, functools.partial):
        return None
    if getattr(body_fun.func, "__name__", "") != "_sample_fn_nojit_args":
        return None
    kernel = body_fun.keywords.get("sampler")
    if not callable(getattr(kernel, "_sample_key", None)):
        return None
    if type(kernel).postprocess_fn is not _kernel_postprocess(kernel):
        return None
    args, kwargs = body_fun.keywords.get("args"), body_fun.keywords.get("kwargs")
    if not (
        isinstance(args, tuple)
        and len(args) == 2
        and isinstance(args[0], Problem)
        and isinstance(args[1], Demonstrations)
        and isinstance(kwargs, dict)
        and not ({"problem", "demos"} & set(kwargs))
    ):
        return None
    try:
        names = inspect.getclosurevars(transform).nonlocals
        fields, remove_sites = names["collect_fields"], names["remove_sites"]
        post = names["postprocess_fn"]
        owner = inspect.getclosurevars(post.func).nonlocals.get("self")
    except (KeyError, TypeError, AttributeError):
        return None
    if owner is None or getattr(owner, "postprocess_fn", True) is not None:
        return None
    if not (isinstance(init_val, tuple) and len(init_val) == 1):
        return None
    return kernel, init_val[0], args, kwargs, tuple(fields), tuple(remove_sites)


#: Kernel classes whose chains :func:`collect` runs (:class:`birl.inference.PolicyWalk`
#: registers itself with :func:`register_kernel`, so this module does not import it).
_LOOP_KERNELS: list[type] = []


def register_kernel(cls: type) -> type:
    """Route ``MCMC(cls(...), progress_bar=False)`` chains of ``cls`` (and its subclasses)
    through :func:`collect`."""
    if cls not in _LOOP_KERNELS:
        _LOOP_KERNELS.append(cls)
    return cls


def _kernel_postprocess(kernel):
    for cls in _LOOP_KERNELS:
        if isinstance(kernel, cls):
            return cls.postprocess_fn
    return None


def _fori_collect(
    lower,
    upper,
    body_fun,
    init_val,
    transform=lambda x: x,
    progbar=True,
    progress_rate=None,
    return_last_val=False,
    collection_size=None,
    thinning=1,
    **progbar_opts,
):
    """numpyro's ``fori_collect``, run by :func:`collect` for a PolicyWalk chain."""
    plan = _mcmc_plan(body_fun, init_val, transform, progbar, return_last_val)
    if plan is None:
        return _NUMPYRO_FORI_COLLECT(
            lower,
            upper,
            body_fun,
            init_val,
            transform=transform,
            progbar=progbar,
            progress_rate=progress_rate,
            return_last_val=return_last_val,
            collection_size=collection_size,
            thinning=thinning,
            **progbar_opts,
        )
    kernel, state, (problem, demos), kwargs, fields, remove_sites = plan
    rows = (upper - lower) // thinning
    capacity = rows if collection_size is None else collection_size
    last, _, values = collect(
        kernel,
        state,
        problem,
        demo_leaves(problem, demos),
        kwargs,
        skip=lower + (upper - lower) % thinning,
        count=rows,
        steps=thinning,
        capacity=capacity,
        fields=fields,
        remove_sites=remove_sites,
    )
    collection = list(values) if len(fields) > 1 else values[0]
    return collection, (last,)


_fori_collect._numpyro_fori_collect = _NUMPYRO_FORI_COLLECT
_numpyro_mcmc.fori_collect = _fori_collect
