"""PolicyWalk in BlackJAX's shape: ``build_policywalk(...) -> (init_fn, step_fn)``.

:func:`build_policywalk` binds a NumPyro model, its arguments, the solver and the kernel's
options, and returns two pure functions:

* ``init_fn(rng_key, num_warmup=0, init_params=None) -> PolicyWalkState``;
* ``step_fn(rng_key, state) -> (PolicyWalkState, PolicyWalkInfo)``, jit-able.

:class:`PolicyWalkState` is what the chain carries (its sample, lattice, steps, the solver's
cache, the adaptation); the key and the per-step :class:`PolicyWalkInfo` are not part of it.
The NumPyro kernel :class:`birl.inference.PolicyWalk` is a thin wrapper with no mutable
attributes: its state is a :class:`~birl.inference.policywalk_core.KernelState` (the
chain's state, its key and the last info), and ``sample`` splits the key and calls
``step_fn``. ``KernelState`` serves every pure kernel of the package the same way
(:class:`birl.inference.DelayedAcceptance` too).

This module imports nothing of the package beyond :mod:`birl.models` and the kernel's core.
"""

from __future__ import annotations

import math
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
from numpyro.infer.util import compute_log_probs, log_density

from birl.inference.policywalk_core import (
    ALPHA_TARGET_ACCEPT,
    GaussianPrior,
    GaussianPriorState,
    KernelState,
    PolicyWalkInfo,
    PolicyWalkState,
    _bounds_from_site,
    _box_span,
    _check_divides,
    _gaussian_from_site,
    _refresh_gaussian,
    dual_averaging,
    policywalk_kernel,
)
from birl.models.problem import Problem

__all__ = ["KernelState", "PolicyWalkAlgorithm", "build_policywalk", "empty_info"]


class PolicyWalkAlgorithm(NamedTuple):
    """The pure PolicyWalk kernel bound to a model: ``init`` and ``step`` (see the module)."""

    init: Any
    """``(rng_key, num_warmup=0, init_params=None) -> PolicyWalkState``."""
    step: Any
    """``(rng_key, state) -> (state, PolicyWalkInfo)``."""


def empty_info(dtype) -> PolicyWalkInfo:
    """The info of a chain that has not stepped yet (zeros)."""
    z, zero = jnp.zeros((), jnp.int32), jnp.zeros((), dtype)
    return PolicyWalkInfo(zero, jnp.array(False), jnp.array(False), z, zero, z, zero)


def _problem(model_args, model_kwargs) -> Problem:
    problem = model_args[0] if model_args else (model_kwargs or {}).get("problem")
    if not isinstance(problem, Problem):
        hint = (
            "; pass `model.problem()`, not the model"
            if type(problem).__name__ == "MonteCarloTransitionModel"
            else ""
        )
        raise TypeError(
            "PolicyWalk expects the model's first argument to be a birl Problem; got "
            f"{type(problem).__name__}{hint}"
        )
    return problem


def _log_density_fn(model, model_args, model_kwargs, *, without_reward: bool):
    """``(reward, q, alpha) -> log density`` of the model (``without_reward``: its other
    sites only; the reward site's log-prob is computed by numpyro, left unused, and dropped
    by XLA)."""

    def fn(reward, q, alpha=None):
        kwargs = dict(model_kwargs or {})
        kwargs["q_values"] = q
        values = {"reward": reward} if alpha is None else {"reward": reward, "alpha": alpha}
        if not without_reward:
            return log_density(model, model_args, kwargs, values)[0]
        terms, _ = compute_log_probs(model, model_args, kwargs, values)
        return sum((v for name, v in terms.items() if name != "reward"), start=0.0)

    return fn


def _snap(reward, n, lo, hi, step):
    r = np.asarray(reward, dtype=float)
    if r.shape != (n,):
        raise ValueError(f"init_params['reward'] must have shape ({n},); got {r.shape}")
    k = np.round(r / step)
    if np.any(np.abs(k * step - r) > 1e-6) or np.any((k < lo) | (k > hi)):
        raise ValueError(
            "init_params['reward'] must lie on the lattice step_size·k inside the prior's "
            f"box [{lo * step:g}, {hi * step:g}]; got {r}"
        )
    return k


def build_policywalk(
    model,
    model_args: tuple = (),
    model_kwargs: dict | None = None,
    *,
    solver,
    step_size: float,
    adapt_step_size=True,
    target_accept_prob: float = 0.3,
    alpha_step_size: float = 0.3,
    max_step_size: float | None = None,
    redraw_prob: float = 0.5,
    shift_move: bool = True,
    gaussian_prior: GaussianPrior | None = None,
) -> PolicyWalkAlgorithm:
    """PolicyWalk on ``model(*model_args, **model_kwargs)`` as pure ``(init, step)`` functions.

    Parameters
    ----------
    model, model_args, model_kwargs
        A NumPyro model with a ``"reward"`` sample site whose first argument is a
        :class:`~birl.models.Problem` and that accepts ``q_values=`` (e.g.
        :func:`birl.models.birl_model`), and its arguments.
    solver
        A policy solver (:class:`birl.inference.solvers.PolicySolver`).
    step_size, adapt_step_size, target_accept_prob, alpha_step_size, max_step_size, \
redraw_prob, shift_move
        As :class:`birl.inference.PolicyWalk` (its docstring gives the moves, the
        adaptation and the detailed-balance argument). The options are not checked here:
        :class:`~birl.inference.PolicyWalk` validates them.
    gaussian_prior : GaussianPrior, optional
        The constants of a full-Gaussian reward site when the caller has read them (the
        compiled programs pass them as data); by default they are read from the site.

    Returns
    -------
    PolicyWalkAlgorithm
        ``init(rng_key, num_warmup=0, init_params=None) -> PolicyWalkState``: the start
        (``init_params={"reward": ...}`` on the lattice, else a uniform lattice point of the
        box or a prior draw; ``α``, with a hyperprior, a hyperprior draw). It traces the model
        once. Its keys are the first four of ``jax.random.split(rng_key, 5)``; the
        NumPyro wrapper keeps the fifth as the chain's key.
        ``step(rng_key, state) -> (state, PolicyWalkInfo)``: one iteration
        (:func:`birl.inference.policywalk_kernel`).

    Examples
    --------
    >>> import jax, numpy as np
    >>> from birl.models import Problem, Demonstrations, birl_model
    >>> from birl.inference import ExactSolver
    >>> T = np.zeros((2, 2, 2)); T[:, 0, 0] = 1.0; T[:, 1, 1] = 1.0
    >>> problem = Problem.from_tabular(T, gamma=0.9)
    >>> demos = Demonstrations(states=np.array([0, 1, 1]), actions=np.array([1, 1, 1]))
    >>> init_fn, step_fn = build_policywalk(birl_model, (problem, demos), {"alpha": 2.0},
    ...                                     solver=ExactSolver(), step_size=0.5)
    >>> state = init_fn(jax.random.key(0), num_warmup=10)
    >>> state, info = jax.jit(step_fn)(jax.random.key(1), state)
    >>> int(state.i), info.accept_prob.shape
    (1, ())
    """
    model_kwargs = dict(model_kwargs or {})
    problem = _problem(model_args, model_kwargs)
    per_state = adapt_step_size == "per_state"

    def init_fn(rng_key, num_warmup=0, init_params=None) -> PolicyWalkState:
        key_trace, key_init, key_solver, key_alpha, _ = jax.random.split(rng_key, 5)
        tr = numpyro.handlers.trace(numpyro.handlers.seed(model, key_trace)).get_trace(
            *model_args, **model_kwargs
        )
        if "reward" not in tr or tr["reward"]["type"] != "sample":
            raise ValueError("PolicyWalk needs a model with a sample site named 'reward'")
        fn = tr["reward"]["fn"]
        n = problem.num_states
        if tuple(fn.shape()) != (n,):
            raise ValueError(
                f"the 'reward' site must have shape (S,) = ({n},); got {tuple(fn.shape())}"
            )
        dtype = problem.transition.dtype
        lower, upper = _bounds_from_site(fn)
        step = step_size
        max_step = math.inf
        if adapt_step_size:
            span = _box_span(lower, upper)
            max_step = span / 4 if max_step_size is None else max_step_size
            step = min(step, max_step)
        else:
            _check_divides(step, lower, upper)
        lo, hi = (
            (math.ceil(lower / step - 1e-6), math.floor(upper / step + 1e-6))
            if math.isfinite(lower)
            else (-(np.iinfo(np.int32).max // 4), np.iinfo(np.int32).max // 4)
        )
        gaussian = gaussian_prior
        if gaussian is None:
            gaussian = _gaussian_from_site(fn, n, dtype)
        if init_params is not None and "reward" in init_params:
            lattice = _snap(init_params["reward"], n, lo, hi, step)
        elif hi - lo < 10**6:
            lattice = jax.random.randint(key_init, (n,), lo, hi + 1)
        else:
            lattice = jnp.round(fn.sample(key_init) / step)
        lattice = jnp.asarray(lattice, jnp.int32)
        steps = jnp.full((n,), step, dtype)
        reward = steps * lattice.astype(dtype)
        alpha = None
        if "alpha" in tr and tr["alpha"]["type"] == "sample":
            if init_params is not None and "alpha" in init_params:
                alpha = jnp.asarray(init_params["alpha"], dtype)
            else:  # over-dispersed start: a draw from the hyperprior
                alpha = jnp.asarray(tr["alpha"]["fn"].sample(key_alpha), dtype)
        sstate = solver.init(problem, reward, key_solver)
        q = solver.q_values(problem, sstate, reward)
        full = _log_density_fn(model, model_args, model_kwargs, without_reward=False)
        lp = jnp.asarray(full(reward, q, alpha), dtype)
        prior = None
        if gaussian is not None:
            # log N(R) := lp − (other sites), so that lp − log_prior is exactly their sum.
            rest = _log_density_fn(model, model_args, model_kwargs, without_reward=True)
            u = _refresh_gaussian(gaussian, reward).u
            prior = GaussianPriorState(
                u=u, log_prior=lp - jnp.asarray(rest(reward, q, alpha), dtype)
            )
        da_init, _, _ = dual_averaging(target_accept_prob)
        adaptation = None
        if adapt_step_size:
            adaptation = da_init(jnp.full((n if per_state else 1,), step, dtype))
        alpha_adaptation = None
        if alpha is not None:
            alpha_adaptation = dual_averaging(ALPHA_TARGET_ACCEPT)[0](
                jnp.full((1,), alpha_step_size, dtype)
            )
        z = jnp.zeros((), jnp.int32)
        values = {"reward": reward} if alpha is None else {"reward": reward, "alpha": alpha}
        return PolicyWalkState(
            i=z,
            z=values,
            lattice=lattice,
            steps=steps,
            solver_state=sstate,
            lp=lp,
            num_solver_calls=z,
            num_warmup=jnp.asarray(num_warmup, jnp.int32),
            lower=jnp.asarray(lower, dtype),
            upper=jnp.asarray(upper, dtype),
            max_step=jnp.asarray(max_step, dtype),
            adaptation=adaptation,
            alpha_step=jnp.asarray(alpha_step_size, dtype),
            alpha_adaptation=alpha_adaptation,
            prior=prior,
            gaussian=gaussian,
        )

    kernel = partial(
        policywalk_kernel,
        problem=problem,
        solver=solver,
        per_state=per_state,
        target_accept_prob=target_accept_prob,
        redraw_prob=redraw_prob,
        shift_move=shift_move,
    )

    def step_fn(rng_key, state: PolicyWalkState):
        # With a full-Gaussian prior the kernel scores the reward site from its state.
        without = state.gaussian is not None
        density = _log_density_fn(model, model_args, model_kwargs, without_reward=without)
        return kernel(rng_key, state, log_density_fn=density)

    return PolicyWalkAlgorithm(init_fn, step_fn)
