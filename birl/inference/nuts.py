"""NUTS on the BIRL posterior, through a differentiable ``Q*(R)`` with an implicit derivative.

The BIRL log posterior ``log p(R) + Σ_i log softmax(α Q*(s_i, ·; R))[a_i]`` is piecewise
smooth in ``R``: on the set of rewards where one deterministic policy ``π`` is optimal,

    V = (I − γ T_π)⁻¹ R,        Q = R 1ᵀ + γ T V      (T V)[s, k] = Σ_s' T[s, k, s'] V[s'],

is linear in ``R``, and ``Q*`` is continuous across the boundaries (a maximum of linear
functions). Its derivative, which NUTS needs at every leapfrog step, follows from the
implicit-function theorem at the fixed point ``V = max_k Q[·, k]``: for a cotangent ``g`` of
shape (S, K) (``∂L/∂Q``),

    c   = Σ_{s,k} g[s, k] T[s, k, :]                        (the transpose of ``expect``)
    w   = (I − γ T_π)⁻ᵀ (γ c)                               (one adjoint linear solve)
    ∂L/∂R = Σ_k g[:, k] + w.

:func:`differentiable_q` is ``Q*`` with that derivative as a ``jax.custom_vjp``; neither pass
runs policy iteration from scratch or differentiates through a solver's iterations.

* ``solver="iterative"`` (the default): the forward pass is value iteration from
  ``V₀ = R / (1 − γ)`` down to the floating-point floor (relative change 1e-6 in float32,
  1e-12 in float64; about 80–110 sweeps at γ = 0.9), each sweep O(S·K·U) on a sparse problem
  (``U`` the largest number of successors of a state). The adjoint solve is the Neumann
  iteration ``w ← γ c + γ T_πᵀ w``, a contraction since ``T_π`` is row-stochastic, O(S·U) a
  sweep; ``T_πᵀ w`` is a gather through the inverted neighbour table (a scatter-add over
  ``Problem.neighbours`` when that table is traced).
* ``solver="lu"``: value iteration, then one exact policy evaluation of the greedy policy
  with an LU factorisation of ``I − γ T_π`` (policy-iteration steps follow if the greedy
  policy can still be improved), whose factors solve the adjoint system
  (``lu_solve(…, trans=1)``). Exact to round-off, O(S³).

Measured (float32, compiled ``value_and_grad`` of the log likelihood, on this package's
shared 2-core machine): Levine n = 16 (256 states, 5 actions) 0.42 ms iterative, 1.8 ms LU,
4.9 ms by ``jax.grad`` through :func:`birl.models.optimal_q`; thesis setting 5 (100 states,
16 candidates) 0.37 ms, 0.71 ms and 1.7 ms. Hence the default.

:func:`run_nuts` runs numpyro's NUTS kernel on :func:`nuts_model` (which is
:func:`birl.models.birl_model` with ``q_fn=differentiable_q``) in one compiled program —
initialisation, warm-up and sampling of every chain — with the demonstrations as its
argument, so that repeated runs on one problem (the trials of an experiment setting) share
one compilation.
"""

from __future__ import annotations

import hashlib
import math
import time
from collections import OrderedDict
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import numpyro.distributions as dist
from jax import lax
from jax.scipy.linalg import lu_factor, lu_solve
from numpyro.infer.hmc import hmc
from numpyro.infer.util import initialize_model

from birl.models.demonstrations import Demonstrations
from birl.models.likelihood import birl_model
from birl.models.mdp import improvement_tolerance
from birl.models.problem import Problem

__all__ = [
    "NUTSRun",
    "NUTS_SOLVERS",
    "differentiable_q",
    "expect_transpose",
    "nuts_model",
    "run_nuts",
]

NUTS_SOLVERS = ("lu", "iterative")
"""The forward/adjoint solvers of :func:`differentiable_q`."""

_CACHE: OrderedDict = OrderedDict()
_CACHE_SIZE = 8


# --------------------------------------------------------------------------- linear algebra
def expect_transpose(problem: Problem, g):
    """``c[t] = Σ_{s,k} g[s, k] T[s, k, t]`` for ``g`` of shape (S, K) → (S,).

    The transpose of :meth:`birl.models.Problem.expect`: a dense contraction, or on a sparse
    problem a scatter-add of ``Σ_k g[s, k] T[s, k, nbr[s, u]]`` onto ``nbr[s, u]``.
    """
    if problem._dense:
        return jnp.einsum("sk,skt->t", g, problem.transition)
    local = jnp.einsum("sk,sku->su", g, problem.local_transition)
    return jnp.zeros(problem.num_states, local.dtype).at[problem.neighbours].add(local)


def _expect(problem: Problem, v):
    """``(T v)[s, k]``, as :meth:`Problem.expect`; on a sparse problem a sum over the ``U``
    neighbour slots (one fused elementwise kernel, faster on CPU than a batched product)."""
    if problem._dense:
        return problem.expect(v)
    lt, nbr = problem.local_transition, problem.neighbours
    return sum(lt[:, :, u] * v[nbr[:, u]][:, None] for u in range(nbr.shape[1]))


def _q_values(problem: Problem, reward, v):
    return reward[:, None] + problem.gamma * _expect(problem, v)


def _inverse_neighbours(problem: Problem):
    """For each state ``t``, the flat slots ``s·U + u`` with ``neighbours[s, u] = t`` (padded
    with ``S·U``, a zero slot), so that ``T_πᵀ w`` is a gather; ``None`` if the neighbour
    table is traced."""
    if isinstance(problem.neighbours, jax.core.Tracer):
        return None
    nbr = np.asarray(problem.neighbours)
    n, width = nbr.shape
    flat = nbr.reshape(-1)
    real = np.asarray(problem.local_transition).sum(1).reshape(-1) > 0
    counts = np.bincount(flat[real], minlength=n)
    out = np.full((n, max(int(counts.max()), 1)), n * width, dtype=np.int32)
    fill = np.zeros(n, dtype=np.int64)
    for slot in np.flatnonzero(real):
        t = flat[slot]
        out[t, fill[t]] = slot
        fill[t] += 1
    return out  # numpy: a constant of whatever trace uses it


def _policy_rows(problem: Problem, policy):
    """``T_π`` as (S, S) dense rows, or as (S, U) rows over ``neighbours`` on a sparse problem."""
    s = jnp.arange(problem.num_states)
    if problem._dense:
        return problem.transition[s, policy]
    return problem.local_transition[s, policy]


def _policy_matvec_t(problem: Problem, rows, w, inverse=None):
    """``T_πᵀ w`` from :func:`_policy_rows` (a gather through ``inverse``, else a scatter-add)."""
    if problem._dense:
        return rows.T @ w
    if inverse is None:
        return jnp.zeros_like(w).at[problem.neighbours].add(rows * w[:, None])
    contrib = jnp.concatenate([(rows * w[:, None]).reshape(-1), jnp.zeros(1, w.dtype)])
    return jnp.sum(contrib[inverse], axis=1)


def _tolerances(dtype, gamma, tol):
    eps = float(jnp.finfo(dtype).eps)
    rtol = (1e-6 if eps > 1e-10 else 1e-12) if tol is None else float(tol)
    # A sweep cannot change V by less than a few ulps of its largest entry: the floor keeps
    # the loops from spinning at round-off.
    rtol = max(rtol, 8.0 * eps)
    max_iter = int(math.ceil(math.log(rtol * (1.0 - gamma) / 4.0) / math.log(max(gamma, 1e-3))))
    return rtol, 4 * max(max_iter, 1) + 16


def _value_iteration(problem: Problem, reward, rtol, max_iter):
    """``V ← max_k (R + γ T V)`` from ``V₀ = R / (1 − γ)`` until the sweep's change is below
    ``rtol · max|R| / (1 − γ)``; returns ``(V, Q = R + γ T V)``."""
    g = problem.gamma
    scale = jnp.max(jnp.abs(reward)) / (1.0 - g) + jnp.finfo(reward.dtype).tiny
    atol = rtol * scale

    def cond(c):
        return (c[2] > atol) & (c[3] < max_iter)

    def body(c):
        v, _, _, it = c
        q = _q_values(problem, reward, v)
        v_new = jnp.max(q, axis=1)
        return v_new, q, jnp.max(jnp.abs(v_new - v)), it + 1

    v0 = reward / (1.0 - g)
    q0 = _q_values(problem, reward, v0)
    v, q, _, _ = lax.while_loop(cond, body, (v0, q0, jnp.array(jnp.inf, reward.dtype), 0))
    return v, problem.q_values(reward, v)


def _lu_forward(problem: Problem, reward, rtol, max_iter):
    """Value iteration, then exact policy evaluation of the greedy policy (LU), improved by
    policy-iteration steps until no state gains more than the improvement tolerance."""
    n = problem.num_states
    eye = jnp.eye(n, dtype=reward.dtype)
    s = jnp.arange(n)
    tol = improvement_tolerance(reward.dtype)
    _, q = _value_iteration(problem, reward, rtol, max_iter)

    def evaluate(pol):
        factors = lu_factor(eye - problem.gamma * problem.transition[s, pol])
        v = lu_solve(factors, reward)
        return factors, problem.q_values(reward, v)

    pol = jnp.argmax(q, axis=1).astype(jnp.int32)
    factors, q = evaluate(pol)

    def cond(c):
        pol, _, q, it = c
        return (jnp.max(q - q[s, pol][:, None]) > tol) & (it < n + 10)

    def body(c):
        pol, _, q, it = c
        adv = jnp.max(q, axis=1) - q[s, pol]
        new = jnp.where(adv > tol, jnp.argmax(q, axis=1).astype(jnp.int32), pol)
        factors, q = evaluate(new)
        return new, factors, q, it + 1

    pol, factors, q, _ = lax.while_loop(cond, body, (pol, factors, q, 0))
    return q, (pol, factors)


def _neumann_adjoint(problem: Problem, policy, b, rtol, max_iter, inverse=None):
    """``w = (I − γ T_π)⁻ᵀ b`` by ``w ← b + γ T_πᵀ w`` until the change is below
    ``rtol · max|w|``."""
    rows = _policy_rows(problem, policy)
    g = problem.gamma

    def cond(c):
        w, delta, it = c
        return (delta > rtol * jnp.max(jnp.abs(w))) & (it < max_iter)

    def body(c):
        w, _, it = c
        w_new = b + g * _policy_matvec_t(problem, rows, w, inverse)
        return w_new, jnp.max(jnp.abs(w_new - w)), it + 1

    w, _, _ = lax.while_loop(cond, body, (b, jnp.array(jnp.inf, b.dtype), 0))
    return w


def differentiable_q(problem: Problem, reward, *, solver: str = "iterative", tol=None):
    """``Q*(s, k; R)`` of shape (S, K), differentiable in ``R`` by the implicit-function theorem.

    Parameters
    ----------
    problem : Problem
        The lifted MDP (dense or sparse, discrete or continuous-action).
    reward : array (S,)
        The state reward ``R``.
    solver : {"iterative", "lu"}
        ``"iterative"`` (default): value iteration to the floating-point floor for ``Q*`` and a
        Neumann iteration for the adjoint ``(I − γ T_π)⁻ᵀ``, O(S·K·U) per sweep with no
        factorisation. ``"lu"``: value iteration, then one exact policy evaluation with an LU
        factorisation of ``I − γ T_π`` (plus policy-iteration steps if the greedy policy can
        still be improved), whose factors also solve the adjoint system — O(S³), exact to
        round-off.
    tol : float, optional
        Relative tolerance of the iterations (default 1e-6 in float32, 1e-12 in float64; never
        below 8 ulps).

    Returns
    -------
    jax.Array (S, K)
        ``Q* = R 1ᵀ + γ T V*``; its vector-Jacobian product for a cotangent ``g`` is
        ``Σ_k g[:, k] + (I − γ T_π)⁻ᵀ (γ Σ_{s,k} g[s, k] T[s, k, :])``, ``π`` the optimal
        policy (module docstring). At a reward where two policies tie, this is the
        derivative of the branch of the policy the forward pass found.

    Examples
    --------
    >>> import jax, numpy as np
    >>> from birl.models import Problem, optimal_q
    >>> T = np.zeros((2, 2, 2)); T[:, 0, 0] = 1.0; T[:, 1, 1] = 1.0
    >>> p = Problem.from_tabular(T, gamma=0.5)
    >>> r = jax.numpy.array([0.0, 1.0])
    >>> bool(np.allclose(differentiable_q(p, r), optimal_q(p, r), atol=1e-5))
    True
    >>> # Q*(0, 0) = R0 + γ V*(0), V*(0) = R0 + γ V*(1), V*(1) = R1 / (1 − γ)
    >>> np.round(np.asarray(jax.grad(lambda r: differentiable_q(p, r)[0, 0])(r)), 4)
    array([1.5, 0.5], dtype=float32)
    """
    if not isinstance(problem, Problem):
        raise TypeError(f"differentiable_q needs a birl Problem; got {type(problem).__name__}")
    if solver not in NUTS_SOLVERS:
        raise ValueError(f"unknown solver {solver!r}; expected one of {NUTS_SOLVERS}")
    reward = jnp.asarray(reward, dtype=problem.transition.dtype)
    if reward.shape != (problem.num_states,):
        raise ValueError(
            f"reward must have shape (S,) = ({problem.num_states},); got {reward.shape}"
        )
    rtol, max_iter = _tolerances(reward.dtype, problem.gamma, tol)
    g = problem.gamma

    @jax.custom_vjp
    def q_star(r):
        return fwd(r)[0]

    if solver == "lu":

        def fwd(r):
            return _lu_forward(problem, r, rtol, max_iter)

        def bwd(res, ct):
            _, factors = res
            w = lu_solve(factors, g * expect_transpose(problem, ct), trans=1)
            return (jnp.sum(ct, axis=1) + w,)

    else:
        inverse = None if problem._dense else _inverse_neighbours(problem)

        def fwd(r):
            _, q = _value_iteration(problem, r, rtol, max_iter)
            return q, jnp.argmax(q, axis=1).astype(jnp.int32)

        def bwd(policy, ct):
            b = g * expect_transpose(problem, ct)
            w = _neumann_adjoint(problem, policy, b, rtol, max_iter, inverse)
            return (jnp.sum(ct, axis=1) + w,)

    q_star.defvjp(fwd, bwd)
    return q_star(reward)


# --------------------------------------------------------------------------- model
def nuts_model(problem: Problem, demos: Demonstrations, *, solver: str = "iterative", **kwargs):
    """:func:`birl.models.birl_model` with ``q_fn=differentiable_q`` (for ``NUTS`` or ``HMC``).

    ``kwargs`` are the model's (``prior``, ``r_max``, ``sigma``, ``alpha``, ``gp``);
    ``solver`` is :func:`differentiable_q`'s.
    """
    return birl_model(problem, demos, q_fn=partial(differentiable_q, solver=solver), **kwargs)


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
    """Seconds of the compiled chains (warm-up and sampling, all chains)."""
    compile_time: float
    """Seconds spent tracing and compiling (0 when the compiled chain came from the cache)."""

    @property
    def reward(self) -> np.ndarray:
        """(chain, draw, S) — the reward draws."""
        return self.samples["reward"]


def _compiled_chains(problem, model_kwargs, settings, traced, keys):
    """``(chains, compile_time)``: the compiled program ``chains(keys, demos)`` for a problem,
    model, NUTS settings and number of chains (cached), and the seconds it took to build it."""
    key = repr(
        (
            _fingerprint(problem),
            [(np.shape(x), str(x.dtype)) for x in jax.tree.leaves(traced)],
            tuple(sorted((k, _model_key(v)) for k, v in model_kwargs.items())),
            settings,
            keys.shape,
        )
    )
    if key in _CACHE:
        _CACHE.move_to_end(key)
        return _CACHE[key], 0.0
    start = time.perf_counter()
    num_warmup, num_samples, target, depth, dense, solver, radius = settings
    model = partial(nuts_model, problem, solver=solver, **model_kwargs)
    info, potential_fn_gen, postprocess_fn, _ = initialize_model(
        keys[0], model, model_args=(traced,), dynamic_args=True
    )
    init_kernel, sample_kernel = hmc(potential_fn_gen=potential_fn_gen, algo="NUTS")
    prototype = info.z

    def one_chain(key, demos):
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
        args = (demos,)
        state = init_kernel(
            z0,
            num_warmup,
            dense_mass=dense,
            target_accept_prob=target,
            max_tree_depth=depth,
            model_args=args,
            rng_key=k_chain,
        )
        state = lax.fori_loop(0, num_warmup, lambda i, s: sample_kernel(s, model_args=args), state)
        constrain = postprocess_fn(demos)

        def step(s, _):
            s = sample_kernel(s, model_args=args)
            stats = (s.diverging, s.num_steps, s.accept_prob, s.energy)
            return s, (constrain(s.z), stats)

        last, (draws, stats) = lax.scan(step, state, None, length=num_samples)
        adapt = last.adapt_state
        return draws, stats, adapt.step_size, adapt.inverse_mass_matrix

    def chains(keys, demos):
        return lax.map(lambda k: one_chain(k, demos), keys)

    compiled = jax.jit(chains).lower(keys, traced).compile()
    _CACHE[key] = compiled
    while len(_CACHE) > _CACHE_SIZE:
        _CACHE.popitem(last=False)
    return _CACHE[key], time.perf_counter() - start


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
        Chains, run one after the other inside one compiled program (``lax.map``: the
        package's machines have few cores), each from its own over-dispersed start, uniform on
        ``[−init_radius, init_radius]`` in the unconstrained space (for the uniform prior on
        ``[−r_max, r_max]`` that is ``r ∈ ±r_max·tanh(init_radius / 2)`` = ±0.76 r_max).
    prior, r_max, sigma, alpha, gp
        The model's prior and rationality (:func:`birl.models.birl_model`; ``alpha`` a float
        or a hyperprior distribution, then ``"alpha"`` is sampled too).
    target_accept_prob, max_tree_depth, dense_mass
        NUTS settings.
    solver : {"iterative", "lu"}
        :func:`differentiable_q`'s solver.

    Returns
    -------
    NUTSRun
        Draws ``samples["reward"]`` (chain, draw, S), sample stats (chain, draw), the adapted
        step sizes and mass matrices, and the sampling and compile times.

    Notes
    -----
    This is numpyro's NUTS (``numpyro.infer.hmc.hmc(algo="NUTS")``, the kernel behind
    ``MCMC(NUTS(model))``) driven by one ``jax.jit`` program: initialisation, warm-up and
    sampling of all chains. ``numpyro.infer.MCMC`` would compile its loop again for every
    chain and every new set of demonstrations (≈4 s per chain at 16 states); here the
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
    traced = _traced_demos(problem, demos)
    model_kwargs = dict(prior=prior, r_max=r_max, sigma=sigma, alpha=alpha, gp=gp)
    settings = (
        int(num_warmup),
        int(num_samples),
        float(target_accept_prob),
        int(max_tree_depth),
        bool(dense_mass),
        solver,
        float(init_radius),
    )
    key = rng_key
    if not jax.dtypes.issubdtype(jnp.asarray(key).dtype, jax.dtypes.prng_key):
        key = jax.random.wrap_key_data(jnp.asarray(key, jnp.uint32))
    keys = jax.random.split(key, int(num_chains))
    chains, compile_time = _compiled_chains(problem, model_kwargs, settings, traced, keys)
    start = time.perf_counter()
    draws, stats, step_size, inv_mass = jax.block_until_ready(chains(keys, traced))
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
    )
