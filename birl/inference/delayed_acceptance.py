"""Delayed-acceptance PolicyWalk: the exact lifted solver screens, TRPO decides.

Christen & Fox (2005). The target is the TRPO posterior on the reward lattice,
``π(R) ∝ p(R) p(D | α Q_TRPO(R))`` (:class:`birl.inference.solvers.trpo.TRPOSolver`); a TRPO solve
per proposal is expensive, while the exact lifted solver's posterior
``π₁(R) ∝ p(R) p(D | α Q*(R))`` is cheap (rank-1 updates, a few policy switches) and close
to it. One step from ``R``:

1. Propose ``R̃``: a state ``j`` uniformly, its lattice coordinate ±1 (probability ½ each),
   ``R̃ = δ·k̃`` — PolicyWalk's symmetric proposal ``q``. A move outside the prior's box is
   rejected.
2. **Stage 1** (exact solver): pass with probability ``α₁ = min(1, π₁(R̃) / π₁(R))``.
   A proposal that fails is rejected without a TRPO solve.
3. **Stage 2** (TRPO): accept with probability

       α₂ = min(1, [π(R̃) π₁(R)] / [π(R) π₁(R̃)]).

The effective proposal of stage 2 is ``q₁(R, R̃) = α₁ q(R, R̃)``, and ``π₁(R) q₁(R, R̃) =
min(π₁(R), π₁(R̃)) q`` is symmetric, so the acceptance ``α₂`` is the Metropolis–Hastings
ratio ``π(R̃) q₁(R̃, R) / (π(R) q₁(R, R̃))``: the chain is reversible with respect to ``π``,
the TRPO posterior, whatever ``π₁`` is (Christen & Fox 2005, Thm. 1; ``π₁ > 0`` wherever
``π > 0``). ``π₁`` only decides how many TRPO solves are spent: where it is close to ``π``,
``α₂ ≈ 1`` and the TRPO likelihood is computed only for the proposals stage 1 lets through
(and, memoised, only once per distinct reward). The exact solver's cache follows the chain
(it commits only when both stages accept), and ``π₁`` of the current reward is kept in the
state, so the only host calls are stage 2's.

The kernel is a pair of pure functions, :func:`delayed_acceptance` → ``(init, step)`` with
``step(rng_key, state) -> (state, info)``, and a thin ``numpyro`` adapter,
:class:`DelayedAcceptance`. The TRPO side needs only ``q_callback(problem, reward, seed)``
and ``seed_from_key(key)`` (:class:`~birl.inference.solvers.trpo.TRPOSolver`); this module does not
import torch.

References
----------
Christen, J. A., & Fox, C. (2005). Markov chain Monte Carlo using an approximation. Journal
of Computational and Graphical Statistics, 14(4), 795–810.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
from jax import lax
from numpyro.distributions import constraints
from numpyro.infer.mcmc import MCMCKernel
from numpyro.infer.util import log_density

from birl.inference.policywalk_core import KernelState
from birl.inference.solvers.exact import ExactSolver
from birl.models.problem import Problem

__all__ = ["DAInfo", "DAState", "DelayedAcceptance", "delayed_acceptance"]


class DAInfo(NamedTuple):
    """What one delayed-acceptance step did (arrays only)."""

    first_accept_prob: jax.Array
    """() — ``α₁ = min(1, π₁(R̃)/π₁(R))`` (0 outside the box)."""
    passed_first: jax.Array
    """() bool — the proposal passed stage 1 and was scored with the TRPO likelihood."""
    accept_prob: jax.Array
    """() — ``α₂`` of stage 2 (0 when stage 1 rejected)."""
    is_accepted: jax.Array
    """() bool — the proposal was accepted (both stages)."""
    trpo_solved: jax.Array
    """() bool — stage 2 ran a TRPO solve (false: the reward's solve was memoised)."""


class DAState(NamedTuple):
    """State of a delayed-acceptance chain (arrays only; the key and the last :class:`DAInfo`
    are kept beside it by :class:`DelayedAcceptance`, in a ``KernelState``)."""

    i: jax.Array
    """() int32 — iteration number."""
    z: dict
    """``{"reward": R}`` — the current sample, ``R = δ·lattice``."""
    lattice: jax.Array
    """(S,) int32 — lattice coordinates."""
    exact_state: Any
    """The exact solver's cached optimal policy for ``R`` (:class:`ExactPolicyState`)."""
    lp_first: jax.Array
    """() — ``log π₁(R)``: the model's log density with the exact ``Q*``."""
    lp: jax.Array
    """() — ``log π(R)``: the model's log density with ``Q_TRPO`` (the target's)."""
    seed: jax.Array
    """() int32 — the chain's seed: every ``Q_TRPO`` of the chain uses its random numbers."""
    num_first_pass: jax.Array
    """() int32 — proposals that reached stage 2 (cumulative)."""
    num_trpo_solves: jax.Array
    """() int32 — TRPO solves, the initial one included (cumulative)."""


def delayed_acceptance(*, problem: Problem, trpo_solver, log_density_fn, step_size: float,
                       lower: float, upper: float, exact_solver=None):  # fmt: skip
    """The delayed-acceptance kernel as pure ``(init, step)`` functions (module docstring).

    Parameters
    ----------
    problem : Problem
    trpo_solver
        Gives ``q_callback(problem, reward, seed) -> (Q (S, K), solved)`` and
        ``seed_from_key(key)`` (:class:`~birl.inference.solvers.trpo.TRPOSolver`).
    log_density_fn : callable ``(reward (S,), q (S, K)) -> ()``
        The model's log density (prior and likelihood) given ``Q``.
    step_size : float
        Lattice step ``δ``; ``R = δ·k``.
    lower, upper : float
        The prior's box (a proposal outside is rejected); ``±inf`` for none.
    exact_solver : ExactSolver, optional
        The stage-1 solver (default ``ExactSolver()``).

    Returns
    -------
    init : ``(rng_key, lattice (S,) int) -> DAState`` — the chain's seed from the first key of
        ``jax.random.split(rng_key)``, a TRPO solve and an exact solve at ``R = δ·lattice``
        (:class:`DelayedAcceptance` keeps the second key as the chain's key).
    step : ``(rng_key, DAState) -> (DAState, DAInfo)``, pure and jit-able (one host call,
        under a ``lax.cond``, for the proposals that pass stage 1).

    Examples
    --------
    >>> import jax, jax.numpy as jnp, numpy as np
    >>> from birl.models import Problem
    >>> T = np.zeros((2, 2, 2)); T[:, 0, 0] = T[:, 1, 1] = 1.0
    >>> problem = Problem.from_tabular(T, gamma=0.9)
    >>> class Exactly:  # a stand-in second stage: the exact Q* on the host
    ...     def seed_from_key(self, key): return jnp.int32(0)
    ...     def q_callback(self, problem, reward, seed):
    ...         from birl.models.mdp import optimal_q
    ...         return optimal_q(problem, reward), jnp.array(True)
    >>> def lp(r, q):  # state 1 prefers action 1
    ...     return jax.nn.log_softmax(2.0 * q[1])[1]
    >>> init, step = delayed_acceptance(problem=problem, trpo_solver=Exactly(),
    ...     log_density_fn=lp, step_size=0.5, lower=-1.0, upper=1.0)
    >>> state = init(jax.random.key(0), jnp.array([0, 0]))
    >>> state, info = jax.jit(step)(jax.random.key(1), state)
    >>> bool(info.passed_first) == bool(info.accept_prob > 0)
    True
    """
    exact = ExactSolver() if exact_solver is None else exact_solver
    n = problem.num_states
    dtype = problem.transition.dtype
    delta = float(step_size)
    slack = 1e-4 * delta

    def init(rng_key, lattice) -> DAState:
        lattice = jnp.asarray(lattice, jnp.int32)
        if lattice.shape != (n,):
            raise ValueError(f"lattice must have shape ({n},); got {lattice.shape}")
        reward = delta * lattice.astype(dtype)
        if np.any(np.asarray(reward) < lower - slack) or np.any(np.asarray(reward) > upper + slack):
            raise ValueError(
                f"the initial reward δ·lattice must lie in the prior's box [{lower:g}, "
                f"{upper:g}]; got {np.asarray(reward)}"
            )
        key_seed, _ = jax.random.split(rng_key)
        seed = jnp.asarray(trpo_solver.seed_from_key(key_seed), jnp.int32)
        ex = exact.init(problem, reward)
        lp_first = jnp.asarray(log_density_fn(reward, exact.q_values(problem, ex, reward)), dtype)
        q2, _ = trpo_solver.q_callback(problem, reward, seed)
        lp = jnp.asarray(log_density_fn(reward, q2), dtype)
        return DAState(
            i=jnp.zeros((), jnp.int32),
            z={"reward": reward},
            lattice=lattice,
            exact_state=ex,
            lp_first=lp_first,
            lp=lp,
            seed=seed,
            num_first_pass=jnp.zeros((), jnp.int32),
            num_trpo_solves=jnp.ones((), jnp.int32),
        )

    def step(rng_key, state: DAState):
        k_state, k_sign, k_first, k_second = jax.random.split(rng_key, 4)
        reward = state.z["reward"]
        j = jax.random.randint(k_state, (), 0, n)
        sign = jnp.where(jax.random.bernoulli(k_sign), 1, -1).astype(jnp.int32)
        candidate = delta * (state.lattice[j] + sign).astype(dtype)
        in_box = (candidate >= lower - slack) & (candidate <= upper + slack)
        sign = jnp.where(in_box, sign, 0)  # out of the box: the null move, rejected
        lattice = state.lattice.at[j].add(sign)
        new_reward = reward.at[j].set(delta * lattice[j].astype(dtype))
        d = new_reward[j] - reward[j]

        # stage 1: the exact lifted solver's posterior
        prop, q1, _ = exact.propose(problem, state.exact_state, new_reward, j, d)
        lp_first = jnp.asarray(log_density_fn(new_reward, q1), dtype)
        a1 = jnp.where(in_box, jnp.minimum(1.0, jnp.exp(lp_first - state.lp_first)), 0.0)
        a1 = jnp.where(jnp.isnan(a1), 0.0, a1).astype(dtype)
        passed = jax.random.uniform(k_first, dtype=dtype) < a1

        # stage 2: the TRPO posterior, only for the proposals that passed
        def second(_):
            q2, solved = trpo_solver.q_callback(problem, new_reward, state.seed)
            return jnp.asarray(log_density_fn(new_reward, q2), dtype), jnp.asarray(solved)

        def skip(_):
            return jnp.asarray(-jnp.inf, dtype), jnp.array(False)

        lp, solved = lax.cond(passed, second, skip, None)
        log_ratio = (lp - state.lp) - (lp_first - state.lp_first)
        a2 = jnp.where(passed, jnp.minimum(1.0, jnp.exp(log_ratio)), 0.0)
        a2 = jnp.where(jnp.isnan(a2), 0.0, a2).astype(dtype)
        accept = passed & (jax.random.uniform(k_second, dtype=dtype) < a2)

        exact_state = exact.commit(problem, state.exact_state, prop, new_reward, accept)
        info = DAInfo(a1, passed, a2, accept, solved & passed)
        new = state._replace(
            i=state.i + 1,
            z={"reward": jnp.where(accept, new_reward, reward)},
            lattice=jnp.where(accept, lattice, state.lattice),
            exact_state=exact_state,
            lp_first=jnp.where(accept, lp_first, state.lp_first),
            lp=jnp.where(accept, lp, state.lp),
            num_first_pass=state.num_first_pass + passed.astype(jnp.int32),
            num_trpo_solves=state.num_trpo_solves + info.trpo_solved.astype(jnp.int32),
        )
        return new, info

    return init, step


def _box(fn) -> tuple[float, float]:
    support = fn.support
    while isinstance(support, constraints.independent):
        support = support.base_constraint
    if support is constraints.real:
        return -math.inf, math.inf
    lower, upper = getattr(support, "lower_bound", None), getattr(support, "upper_bound", None)
    if lower is None or upper is None:
        raise ValueError(f"DelayedAcceptance needs a box or real reward support; got {support}")
    return float(np.min(lower)), float(np.max(upper))


class DelayedAcceptance(MCMCKernel):
    """Delayed-acceptance PolicyWalk (module docstring) as a ``numpyro`` ``MCMCKernel``.

    Parameters
    ----------
    model
        A BIRL model with a ``"reward"`` site that accepts ``q_values=`` (e.g.
        :func:`birl.models.birl_model` with a fixed ``alpha``); its first argument is the
        :class:`~birl.models.Problem`.
    trpo_solver : TRPOSolver
        The second stage (``Q_TRPO``), with ``config.resolve="scratch"`` semantics.
    step_size : float
        The lattice step ``δ``, fixed (it must divide the prior's box).
    exact_solver : ExactSolver, optional
        The first stage.

    .. note::
        Run it with ``MCMC(DelayedAcceptance(...), num_warmup=..., num_samples=...,
        chain_method="sequential", progress_bar=False)``; warm-up iterations are plain steps
        of the same kernel (there is nothing to adapt). Extra fields: ``accept_prob`` (stage
        2), ``is_accepted``, ``passed_first``, ``trpo_solved``, ``lp``.
    """

    sample_field = "z"

    def __init__(self, model, *, trpo_solver, step_size: float, exact_solver=None):
        if not callable(model):
            raise TypeError(f"model must be a NumPyro model function; got {model!r}")
        for name in ("q_callback", "seed_from_key"):
            if not callable(getattr(trpo_solver, name, None)):
                raise TypeError(
                    f"trpo_solver must implement q_callback and seed_from_key (a TRPOSolver); "
                    f"{type(trpo_solver).__name__} has no {name}()"
                )
        if not (isinstance(step_size, int | float) and step_size > 0):
            raise ValueError(f"step_size must be a positive number; got {step_size!r}")
        self._model = model
        self.trpo_solver = trpo_solver
        self.exact_solver = ExactSolver() if exact_solver is None else exact_solver
        self.step_size = float(step_size)

    @property
    def model(self):
        return self._model

    @property
    def default_fields(self):
        return ("z", "accept_prob", "is_accepted", "passed_first", "trpo_solved", "lp")

    def postprocess_fn(self, model_args, model_kwargs):
        return lambda z: z

    def _functions(self, model_args, model_kwargs):
        problem = model_args[0] if model_args else model_kwargs.get("problem")
        if not isinstance(problem, Problem):
            raise TypeError(
                "DelayedAcceptance expects the model's first argument to be a birl Problem; got "
                f"{type(problem).__name__}"
            )
        kwargs = dict(model_kwargs or {})
        tr = numpyro.handlers.trace(numpyro.handlers.seed(self._model, 0)).get_trace(
            *model_args, **kwargs
        )
        lower, upper = _box(tr["reward"]["fn"])
        if math.isfinite(lower):
            for end in (lower, upper):
                if abs(end / self.step_size - round(end / self.step_size)) > 1e-6:
                    raise ValueError(
                        f"step_size {self.step_size} does not divide the prior box "
                        f"[{lower:g}, {upper:g}]"
                    )

        def lp(reward, q):
            return log_density(self._model, model_args, {**kwargs, "q_values": q},
                               {"reward": reward})[0]  # fmt: skip

        init, step = delayed_acceptance(
            problem=problem, trpo_solver=self.trpo_solver, log_density_fn=lp,
            step_size=self.step_size, lower=lower, upper=upper, exact_solver=self.exact_solver,
        )  # fmt: skip
        return problem, lower, upper, init, step

    def init(self, rng_key, num_warmup, init_params, model_args, model_kwargs):
        problem, lower, upper, init, _ = self._functions(model_args, model_kwargs)
        key_init, key = jax.random.split(rng_key)
        if init_params is not None and "reward" in init_params:
            lattice = jnp.round(jnp.asarray(init_params["reward"]) / self.step_size)
        elif math.isfinite(lower):
            lo = math.ceil(lower / self.step_size - 1e-6)
            hi = math.floor(upper / self.step_size + 1e-6)
            lattice = jax.random.randint(key_init, (problem.num_states,), lo, hi + 1)
        else:
            lattice = jnp.zeros((problem.num_states,), jnp.int32)
        state = init(key, jnp.asarray(lattice, jnp.int32))
        zero, false = jnp.zeros((), state.lp.dtype), jnp.array(False)
        chain_key = jax.random.split(key)[1]  # init used the first
        return KernelState(state, chain_key, DAInfo(zero, false, zero, false, false))

    def sample(self, state, model_args, model_kwargs):
        step = self._functions(model_args, model_kwargs)[-1]
        key, step_key = jax.random.split(state.rng_key)
        new, info = step(step_key, state.state)
        return KernelState(new, key, info)
