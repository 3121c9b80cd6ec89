"""MAP fitting by L-BFGS with random restarts: MaxEnt IRL and GPIRL.

The objectives live in :mod:`birl.models.maxent` and :mod:`birl.models.gpirl`; this module
minimises their negatives with SciPy's L-BFGS-B, the value and gradient coming from one
jit-compiled ``jax.value_and_grad``, compiled once per process and problem shape (the
problem's arrays are arguments), so every restart and every fit of a sweep reuses it. Fits run
in float64 by default (``x64=True``: inside ``jax.enable_x64(True)``, the problem's tensor cast
to float64), as the reference MATLAB code does; results are NumPy arrays.

GPIRL's fit (:func:`birl.inference.gpirl_fit.fit_gpirl`) lives in its own module, built on
this one's helpers; it follows the reference ``gpirlrun.m``: ``restarts`` runs from random
``u`` (uniform on ``[0, 1]`` at the inducing states, the first one centred on its mean over
all states, as in the reference) with the initial hyperparameters, to a loose tolerance; one
more run from the best ``u`` with the hyperparameters reset to their initial values; a final
run from the best point to the tight tolerance.

Both fits limit BLAS/LAPACK to one thread while they run (with ``threadpoolctl`` when it is
installed): their matrices are small (``K_uu`` is m × m, m ≈ 64–100), and a multi-threaded
OpenBLAS spinning against XLA's own threads made GPIRL several times slower on 2 cores.
"""

from __future__ import annotations

import contextlib
import functools
import time
import warnings
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize
from jax.flatten_util import ravel_pytree

from birl.models.demonstrations import Demonstrations
from birl.models.gpirl import gpirl_terms
from birl.models.maxent import maxent_objective, state_action_counts
from birl.models.problem import Problem

__all__ = [
    "LBFGSResult",
    "MaxEntResult",
    "fit_maxent",
    "minimize_lbfgs",
]


class LBFGSResult(NamedTuple):
    """The outcome of one L-BFGS-B run."""

    params: Any
    """The minimiser found, a pytree shaped like the initial parameters (NumPy leaves)."""
    value: float
    """The objective there."""
    num_iter: int
    """L-BFGS iterations."""
    num_fun: int
    """Objective evaluations (value and gradient)."""
    converged: bool
    """SciPy's ``success``: a tolerance was met (not the iteration or evaluation cap)."""
    message: str
    """SciPy's termination message."""


def minimize_lbfgs(
    value_and_grad,
    init_params,
    *,
    tol: float = 1e-5,
    ftol: float = 1e-11,
    max_iter: int = 2000,
    max_fun: int = 4000,
    history: int = 100,
    has_aux: bool = False,
    bounds=None,
) -> LBFGSResult:
    """Minimise a function of a pytree with SciPy's L-BFGS-B (no bounds).

    Stops when the L1 norm of the gradient ``Σ_j |g_j| ≤ tol`` (the ``TolFun`` test of the
    minFunc version the reference code calls), when an iteration decreases the objective by
    less than ``ftol`` relative to ``max(|f|, 1)`` (SciPy's ``ftol``), or at a cap.

    Parameters
    ----------
    value_and_grad : callable
        ``params -> (value, grad)`` (e.g. ``jax.jit(jax.value_and_grad(f))``), ``grad`` a
        pytree like ``params``; with ``has_aux``, ``params -> ((value, aux), grad)`` and the
        ``aux`` of the returned point is discarded (call it again to get it).
    init_params : pytree of arrays
        Starting point.
    tol : float
        Gradient L1-norm tolerance.
    ftol : float
        Relative-decrease tolerance.
    max_iter, max_fun : int
        Caps on iterations and evaluations (the reference's ``MaxIter`` 2000, ``MaxFunEvals``
        4000).
    history : int
        Stored correction pairs (minFunc's default is 100).
    bounds : sequence of (low, high), optional
        Box constraints on the flattened parameters (``None`` for an open side), passed to
        L-BFGS-B; the gradient test then uses the projected gradient (zero where a bound
        is active and the gradient points out of the box).

    A non-finite value (e.g. a failed Cholesky factorisation) is returned to the optimiser as
    ``+inf`` with a zero gradient, which makes its line search step back.
    """
    flat0, unravel = ravel_pytree(init_params)
    dtype = flat0.dtype
    last = {}
    if bounds is not None:
        lo = np.array([-np.inf if b[0] is None else b[0] for b in bounds], dtype=np.float64)
        hi = np.array([np.inf if b[1] is None else b[1] for b in bounds], dtype=np.float64)
        if lo.shape != flat0.shape:
            raise ValueError(f"bounds has {len(lo)} pairs; expected {flat0.size}")

    def projected(x, grad):
        if bounds is None:
            return grad
        return np.where(((x <= lo) & (grad > 0)) | ((x >= hi) & (grad < 0)), 0.0, grad)

    def fun(x):
        out, grad = value_and_grad(unravel(jnp.asarray(x, dtype)))
        value = float(out[0] if has_aux else out)
        grad = np.asarray(ravel_pytree(grad)[0], dtype=np.float64)
        if not (np.isfinite(value) and np.all(np.isfinite(grad))):
            return np.inf, np.zeros_like(grad)
        last["x"], last["g1"] = np.array(x), float(np.abs(projected(x, grad)).sum())
        return value, grad

    def callback(intermediate_result):
        if np.array_equal(intermediate_result.x, last.get("x")) and last["g1"] <= tol:
            raise StopIteration

    x0 = np.asarray(flat0, dtype=np.float64)
    value0, _ = fun(x0)
    if np.isfinite(value0) and last["g1"] <= tol:
        params = jax.tree_util.tree_map(np.asarray, init_params)
        return LBFGSResult(params, value0, 0, 1, True, "gradient below tol at the start")
    res = scipy.optimize.minimize(
        fun,
        x0,
        jac=True,
        method="L-BFGS-B",
        callback=callback,
        bounds=bounds,
        options=dict(
            maxiter=int(max_iter),
            maxfun=int(max_fun),
            gtol=0.0,
            ftol=float(ftol),
            maxcor=int(history),
        ),
    )
    stopped = res.status == 99  # the callback: gradient L1 norm below tol
    converged = stopped or bool(res.success)
    message = f"gradient L1 norm below {tol}" if stopped else str(res.message)
    params = jax.tree_util.tree_map(np.asarray, unravel(jnp.asarray(res.x, dtype)))
    return LBFGSResult(params, float(res.fun), int(res.nit), int(res.nfev) + 1, converged, message)


# ------------------------------------------------------------------------------ helpers
@contextlib.contextmanager
def _context(x64: bool):
    """float64 (optionally) and single-threaded BLAS for the duration of a fit."""
    with contextlib.ExitStack() as stack:
        if x64:
            stack.enter_context(jax.enable_x64(True))
        try:
            from threadpoolctl import threadpool_limits
        except ImportError:  # optional: without it BLAS keeps its own thread count
            pass
        else:
            stack.enter_context(threadpool_limits(limits=1, user_api="blas"))
        yield


def _prepare(problem, demos, features, what: str):
    if not isinstance(problem, Problem):
        raise TypeError(f"{what} needs a birl Problem; got {type(problem).__name__}")
    if not isinstance(demos, Demonstrations):
        raise TypeError(f"{what} needs birl Demonstrations; got {type(demos).__name__}")
    if features is None:
        features = problem.features
    if features is None:
        raise ValueError(
            f"{what} needs state features: pass features= (S, F) or build the problem with features"
        )
    features = np.asarray(features, dtype=np.float64)
    if features.ndim == 1:
        features = features[:, None]
    if features.ndim != 2 or features.shape[0] != problem.num_states:
        raise ValueError(
            f"features must have shape (S, F) with S = {problem.num_states}; got {features.shape}"
        )
    if not np.all(np.isfinite(features)):
        raise ValueError("features contain NaN or infinite entries")
    counts = state_action_counts(problem, demos)
    return features, counts


def _float64_problem(problem: Problem, x64: bool) -> Problem:
    if not x64 or problem.transition.dtype == jnp.float64:
        return problem
    return problem.replace(transition=np.asarray(problem.transition, dtype=np.float64))


def _penalty(name, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a number >= 0; got {value!r}") from None
    if not (np.isfinite(v) and v >= 0):
        raise ValueError(f"{name} must be a number >= 0; got {value}")
    return v


def _check_count(name, value, low):
    if int(value) != value or int(value) < low:
        raise ValueError(f"{name} must be an integer >= {low}; got {value}")
    return int(value)


# Compiled once per process and shape, not once per fit: the problem's arrays are arguments
# (rebuilt into a Problem inside), so the trials of a sweep share one compilation.
@functools.partial(jax.jit, static_argnames=("gamma", "dense", "l2"))
def _maxent_value_and_grad(w, arrays, mu, phi, *, gamma, dense, l2):
    prob = Problem._from_arrays(*arrays, gamma=gamma, dense=dense)
    return jax.value_and_grad(lambda w: -maxent_objective(prob, mu, phi, w, l2=l2))(w)


@functools.partial(
    jax.jit, static_argnames=("gamma", "dense", "ard_prior_weight", "noise_prior_weight")
)
def _gpirl_value_and_grad(
    free, init, arrays, mu, x, inducing, *, gamma, dense, ard_prior_weight, noise_prior_weight
):
    prob = Problem._from_arrays(*arrays, gamma=gamma, dense=dense)

    def loss(free):
        t = gpirl_terms(
            prob,
            mu,
            x,
            inducing,
            init._replace(**free),
            ard_prior_weight=ard_prior_weight,
            noise_prior_weight=noise_prior_weight,
        )
        return -t.log_posterior, t

    return jax.value_and_grad(loss, has_aux=True)(free)


# ------------------------------------------------------------------------------ MaxEnt
class MaxEntResult(NamedTuple):
    """A MaxEnt IRL fit."""

    reward: np.ndarray
    """(S,) — the learned reward ``Φ w``."""
    weights: np.ndarray
    """(F,) — ``w``."""
    log_likelihood: float
    """``Σ μ log π`` at ``w``."""
    objective: float
    """The maximised ``log likelihood − ½ l2 ‖w‖² − l1 ‖w‖₁``."""
    restart_objectives: np.ndarray
    """(restarts,) — the objective each restart reached."""
    num_evaluations: int
    """Objective evaluations over all restarts."""
    converged: bool
    """Whether the best run met its tolerance."""
    wall_time: float
    """Seconds for the whole fit (compilation included)."""


def fit_maxent(
    problem: Problem,
    demos: Demonstrations,
    features=None,
    *,
    rng_key,
    l2: float = 0.0,
    l1: float = 0.0,
    restarts: int = 1,
    max_iter: int = 2000,
    tol: float = 1e-5,
    x64: bool = True,
) -> MaxEntResult:
    """MaxEnt IRL (Ziebart et al. 2008): maximise ``L(Φ w) − ½ l2 ‖w‖² − l1 ‖w‖₁`` over ``w``.

    The likelihood is the discounted soft-value-iteration model of
    :mod:`birl.models.maxent`; ``w`` starts uniform on ``[0, 1]^F`` (as in the reference
    ``maxentrun.m``). The objective is concave in ``w``, so one start is enough; ``restarts``
    draws more. The reference's constant "dummy" feature is left out: a constant reward
    leaves a discounted soft policy unchanged.

    Parameters
    ----------
    problem : Problem
        Discrete-action problem.
    demos : Demonstrations
        Integer actions.
    features : array (S, F), optional
        ``Φ``; default ``problem.features``.
    rng_key : jax.Array
        Key for the starting points.
    l2 : float
        Weight of the Gaussian penalty (0: maximum likelihood).
    l1 : float
        Weight of the L1 (Laplace) penalty, which sets weak features' weights to exactly 0.
        Optimised without a kink: ``w = u − v`` with ``u, v ≥ 0`` under L-BFGS-B's bounds,
        the penalty ``l1 Σ (u + v)`` then being linear.

    Without a penalty the maximum likelihood need not exist: when the demonstrations are
    explained ever better by ever larger weights (a deterministic-looking expert, many
    features on a large grid) the weights grow until a cap. A fit that stops at a cap
    (``converged=False``) emits a :class:`RuntimeWarning` naming the cap and the size of
    the weights; ``l2`` or ``l1`` > 0 makes the objective strongly concave or bounded and
    the fit converge.
    restarts : int
        Random starts.
    max_iter, tol : int, float
        L-BFGS iteration cap and gradient L1-norm tolerance (:func:`minimize_lbfgs`).
    x64 : bool
        Fit in float64.

    Examples
    --------
    >>> import jax, numpy as np
    >>> from birl.models import Demonstrations, Problem
    >>> T = np.zeros((2, 2, 2)); T[:, 0, 0] = 1.0; T[:, 1, 1] = 1.0
    >>> p = Problem.from_tabular(T, gamma=0.9, features=np.eye(2))
    >>> d = Demonstrations(states=np.array([0, 1, 1]), actions=np.array([1, 1, 1]))
    >>> fit = fit_maxent(p, d, rng_key=jax.random.key(0), l2=1.0)
    >>> bool(fit.reward[1] > fit.reward[0])
    True
    """
    start = time.perf_counter()
    features, counts = _prepare(problem, demos, features, "fit_maxent")
    restarts = _check_count("restarts", restarts, 1)
    l2 = _penalty("l2", l2)
    l1 = _penalty("l1", l1)
    with _context(x64):
        prob = _float64_problem(problem, x64)
        dtype = prob.transition.dtype
        phi = jnp.asarray(features, dtype)
        mu = jnp.asarray(counts, dtype)

        arrays, static = prob._arrays()

        num_features = phi.shape[1]

        def vg(w):
            return _maxent_value_and_grad(w, arrays, mu, phi, l2=l2, **static)

        def vg_split(uv):  # w = u − v, u, v ≥ 0: the L1 penalty l1 Σ(u + v) is linear
            value, grad = vg(uv[:num_features] - uv[num_features:])
            return value + l1 * jnp.sum(uv), jnp.concatenate([grad, -grad]) + l1

        keys = jax.random.split(rng_key, restarts)
        runs = []
        for k in keys:
            w0 = jax.random.uniform(k, (num_features,), dtype)
            if l1:
                run = minimize_lbfgs(
                    vg_split,
                    jnp.concatenate([w0, jnp.zeros_like(w0)]),
                    max_iter=max_iter,
                    tol=tol,
                    bounds=[(0.0, None)] * (2 * num_features),
                )
                uv = np.asarray(run.params, dtype=np.float64)
                run = run._replace(params=uv[:num_features] - uv[num_features:])
            else:
                run = minimize_lbfgs(vg, w0, max_iter=max_iter, tol=tol)
            runs.append(run)
        best = min(runs, key=lambda r: r.value)
        w = np.asarray(best.params, dtype=np.float64)
        ll = -best.value + 0.5 * l2 * float(np.sum(w**2)) + l1 * float(np.sum(np.abs(w)))
    if not best.converged:
        warnings.warn(
            f"fit_maxent did not converge: L-BFGS stopped with {best.message!r} after "
            f"{best.num_iter} iterations (max_iter={max_iter}, tol={tol:g}); the weights reach "
            f"max |w| = {np.max(np.abs(w)):.3g}. Without a penalty the maximum-likelihood "
            "weights may not exist (they grow without bound); pass l2= or l1= > 0, or raise "
            "max_iter",
            RuntimeWarning,
            stacklevel=2,
        )
    return MaxEntResult(
        reward=features @ w,
        weights=w,
        log_likelihood=ll,
        objective=-best.value,
        restart_objectives=np.array([-r.value for r in runs]),
        num_evaluations=sum(r.num_fun for r in runs),
        converged=best.converged,
        wall_time=time.perf_counter() - start,
    )
