"""The pure PolicyWalk kernel: its state, its info, one step, the end of warm-up.

:func:`policywalk_kernel` ``(rng_key, state) -> (state, info)`` is the whole MH step
(proposal, incremental solve, acceptance, the redraw and shift moves, the α move, the step
adaptation and the snap onto the lattice at the end of warm-up), a pure function of its
arguments; :class:`PolicyWalkState` is what a chain carries and :class:`PolicyWalkInfo` what
one step did. The NumPyro kernel :class:`birl.inference.PolicyWalk` wraps it (its docstring
gives the detailed-balance argument) and :mod:`birl.inference.policywalk_loop` compiles it.
This module imports nothing of the package beyond :mod:`birl.models` and the solver
protocol (:mod:`birl.inference.solvers.protocol`).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import numpyro.distributions as dist
from jax import lax
from numpyro.distributions import constraints

from birl.inference._threefry import (
    coin_from,
    key_from,
    key_words,
    normal_from,
    randint_from,
    step_words,
    uniform_from,
)
from birl.inference.solvers.protocol import ShiftSolver

# The words of a step's one hash call (after the solver's key), two per draw.
_WORD_NAMES = ("state", "sign", "accept", "redraw", "pick", "shift", "shift_accept", "alpha",
               "alpha_accept")  # fmt: skip
_STEP_WORDS = 2 * len(_WORD_NAMES)


ALPHA_TARGET_ACCEPT = 0.44
"""Acceptance rate the ``log α`` random walk adapts to during warm-up."""

#: Iterations between recomputations of ``u = P (R − μ)`` from the lattice (full-Gaussian prior).
PRIOR_REFRESH = 1024


class GaussianPriorState(NamedTuple):
    """The incremental prior term of a full-Gaussian reward prior ``N(μ, K)`` (arrays only)."""

    u: jax.Array
    """(S,) — ``P (R − μ)`` with ``P = K⁻¹``, for the chain's current ``R``."""
    log_prior: jax.Array
    """() — ``log N(R; μ, K)``; ``lp`` of the state is this plus the other sites' terms."""


class GaussianPrior(NamedTuple):
    """Constants of a full-Gaussian reward prior, read from the model's ``"reward"`` site."""

    loc: jax.Array
    """(S,) — ``μ``."""
    precision: jax.Array
    """(S, S) — ``P = K⁻¹`` (computed in float64 from the site's Cholesky factor, then cast)."""
    log_norm: jax.Array
    """() — ``−½ log det(2π K)``, so ``log N(R) = log_norm − ½ (R − μ)ᵀ u``."""


def gaussian_prior_delta(u, precision_jj, rho):
    """``log N(R + ρ e_j; μ, K) − log N(R; μ, K) = −ρ u_j − ½ ρ² P_jj``.

    Parameters
    ----------
    u : array ()
        ``(P (R − μ))_j``, the ``j``-th entry of the cached ``u``.
    precision_jj : array ()
        ``P_jj``.
    rho : array ()
        The move ``ρ`` of ``R_j``.

    Examples
    --------
    >>> round(float(gaussian_prior_delta(0.5, 2.0, 0.1)), 6)  # −0.05 − 0.01
    -0.06
    """
    return -rho * u - 0.5 * rho**2 * precision_jj


class DualAveragingState(NamedTuple):
    """Nesterov dual averaging of ``log δ`` (Hoffman & Gelman 2014, Alg. 5), one per group."""

    log_step: jax.Array
    """(G,) — the step used now, ``log δ_t``."""
    log_step_avg: jax.Array
    """(G,) — the weighted average ``log δ̄_t``: the step frozen at the end of warm-up."""
    h_avg: jax.Array
    """(G,) — the running mean of ``target − acceptance``."""
    count: jax.Array
    """(G,) int32 — updates made."""
    mu: jax.Array
    """(G,) — the shrinkage point ``log(10 δ_0)``."""


def dual_averaging(target: float, *, gamma: float = 0.05, t0: float = 10.0, kappa: float = 0.75):
    """Dual-averaging step-size adaptation as pure ``(init, update, final)`` functions.

    ``update(state, group, accept_prob)`` moves ``log δ`` of one group so that its mean
    acceptance approaches ``target``; ``final(state)`` is the averaged ``δ̄`` used once
    warm-up is over. The same shape as BlackJAX's ``dual_averaging_adaptation``.

    >>> init, update, final = dual_averaging(0.3)
    >>> st = init(jnp.array([0.1]))
    >>> st = update(st, 0, 1.0)  # accepted: the step grows
    >>> bool(st.log_step[0] > jnp.log(0.1))
    True
    """

    def init(step):
        log_step = jnp.log(jnp.asarray(step))
        zeros = jnp.zeros_like(log_step)
        return DualAveragingState(
            log_step=log_step,
            log_step_avg=log_step,
            h_avg=zeros,
            count=jnp.zeros(log_step.shape, jnp.int32),
            mu=jnp.log(10.0) + log_step,
        )

    def update(state, group, accept_prob):
        t = (state.count[group] + 1).astype(state.h_avg.dtype)
        eta = 1.0 / (t + t0)
        h = (1.0 - eta) * state.h_avg[group] + eta * (target - accept_prob)
        log_step = state.mu[group] - jnp.sqrt(t) / gamma * h
        w = t ** (-kappa)
        avg = w * log_step + (1.0 - w) * state.log_step_avg[group]
        return DualAveragingState(
            log_step=state.log_step.at[group].set(log_step),
            log_step_avg=state.log_step_avg.at[group].set(avg),
            h_avg=state.h_avg.at[group].set(h),
            count=state.count.at[group].add(1),
            mu=state.mu,
        )

    def final(state):
        return jnp.exp(state.log_step_avg)

    return init, update, final


class PolicyWalkInfo(NamedTuple):
    """What one PolicyWalk iteration did (ArviZ-style names; arrays only)."""

    accept_prob: jax.Array
    """() — MH acceptance probability of the reward proposal (0 outside the box)."""
    is_accepted: jax.Array
    """() bool — whether the reward proposal was accepted."""
    solver_called: jax.Array
    """() bool — the proposal made the cached policy stale (a re-solve)."""
    num_switches: jax.Array
    """() int32 — policy switches made by this iteration's re-solve."""
    alpha_accept_prob: jax.Array
    """() — acceptance probability of the ``log α`` move (0 when ``α`` is fixed)."""
    proposal_state: jax.Array
    """() int32 — the state ``j`` whose reward the coordinate proposal moved."""
    proposal_move: jax.Array
    """() — the proposed change ``ρ`` of ``R_j`` (0 for a move out of the box)."""


class PolicyWalkState(NamedTuple):
    """State of a PolicyWalk chain (arrays only; the run's constants travel with it).

    The chain's key and the last step's :class:`PolicyWalkInfo` are not part of it: a NumPyro
    wrapper keeps them beside it in a :class:`KernelState`."""

    i: jax.Array
    """() int32 — iteration number."""
    z: dict
    """``{"reward": R}`` (and ``"alpha"`` when ``α`` has a hyperprior) — the current sample."""
    lattice: jax.Array
    """(S,) int32 — lattice coordinates, ``R = steps ⊙ lattice`` once warm-up is over."""
    steps: jax.Array
    """(S,) — the lattice step ``δ_s`` of every state (all equal unless adapted per state)."""
    solver_state: Any
    """The solver's cached policy and values (see the solver's ``*PolicyState``)."""
    lp: jax.Array
    """() — log density ``log p(R, α) + log p(D | R, α)`` of the current sample."""
    num_solver_calls: jax.Array
    """() int32 — re-solves since the chain started (cumulative)."""
    num_warmup: jax.Array
    """() int32 — warm-up iterations: the steps adapt while ``i < num_warmup``."""
    lower: jax.Array
    """() — lower end of the prior's box (``-inf`` for a real support)."""
    upper: jax.Array
    """() — upper end of the prior's box."""
    max_step: jax.Array
    """() — the largest step the adaptation may choose."""
    adaptation: DualAveragingState | None
    """The step-size adaptation (``None`` when the step is fixed)."""
    alpha_step: jax.Array
    """() — sd of the Gaussian random walk on ``log α``."""
    alpha_adaptation: DualAveragingState | None
    """Adaptation of ``alpha_step`` (``None`` when ``α`` is fixed or not adapted)."""
    prior: GaussianPriorState | None = None
    """The incremental prior term for a full-Gaussian prior; ``None`` for a factorised one."""
    gaussian: GaussianPrior | None = None
    """The full-Gaussian prior's constants (data of the chain, not of the compiled step)."""

    @property
    def step_size(self):
        """() — the mean lattice step over states (the step itself when it is global)."""
        return jnp.mean(self.steps, axis=-1)


class KernelState(NamedTuple):
    """What a NumPyro ``MCMCKernel`` over a pure kernel carries between ``sample`` calls.

    NumPyro gives ``sample`` no key, so the wrapper keeps the chain's key beside the pure
    kernel's state, and the last step's info for NumPyro's extra fields. Attributes that are
    not one of the three fields are read from ``state``, then from ``info`` (``z``, ``lp``,
    ``accept_prob``, ``num_solver_calls``...): that is how NumPyro reads ``sample_field``
    and the extra fields.
    """

    state: Any
    """The pure kernel's state (e.g. :class:`PolicyWalkState`)."""
    rng_key: jax.Array
    """The chain's PRNG key: each step splits it into the next key and the step's key."""
    info: Any
    """What the last step did (e.g. :class:`PolicyWalkInfo`; zeros before the first step)."""

    def __getattr__(self, name):
        if name.startswith("__"):
            raise AttributeError(name)
        for part in (tuple.__getitem__(self, 0), tuple.__getitem__(self, 2)):
            try:
                return getattr(part, name)
            except AttributeError:
                continue
        inner = type(tuple.__getitem__(self, 0)).__name__
        raise AttributeError(f"{type(self).__name__} (of {inner}) has no attribute {name!r}")


def _is_typed_key(key) -> bool:
    return jnp.issubdtype(jnp.asarray(key).dtype, jax.dtypes.prng_key)


def _bounds_from_site(fn):
    """``(lower, upper)`` of the reward site's support as floats (``±inf`` for ``real``)."""
    support = fn.support
    while isinstance(support, constraints.independent):
        support = support.base_constraint
    if support is constraints.real:
        return -math.inf, math.inf
    lower = getattr(support, "lower_bound", None)
    upper = getattr(support, "upper_bound", None)
    if lower is None or upper is None:
        raise ValueError(
            f"PolicyWalk needs a reward prior with a box or real support; got {support}"
        )
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    if lower.size > 1 and (np.ptp(lower) > 0 or np.ptp(upper) > 0):
        raise ValueError("PolicyWalk needs the same bounds in every state")
    return float(lower.ravel()[0]), float(upper.ravel()[0])


def _check_divides(step: float, lower: float, upper: float):
    if not math.isfinite(lower):
        return
    lo, hi = lower / step, upper / step
    if abs(lo - round(lo)) > 1e-6 or abs(hi - round(hi)) > 1e-6:
        raise ValueError(
            f"step_size {step} does not divide the prior box [{lower:g}, {upper:g}]: the bounds "
            f"are {lo:.4g} and {hi:.4g} steps from 0; expected whole numbers (e.g. step_size "
            f"{upper / max(1, math.ceil(hi)):g})"
        )


def _box_span(lower: float, upper: float) -> float:
    """The length whose divisors are the valid steps of an adapted lattice on the box."""
    if not math.isfinite(lower):
        return math.inf
    if lower == -upper or lower == 0.0 or upper == 0.0:
        return max(abs(lower), abs(upper))
    raise ValueError(
        f"step-size adaptation needs a prior box symmetric about 0 or with one end at 0, so "
        f"that every adapted step divides it; got [{lower:g}, {upper:g}]. Pass "
        f"adapt_step_size=False with a step_size that divides the box"
    )


def _gaussian_from_site(fn, num_states: int, dtype) -> GaussianPrior | None:
    """The constants of a ``MultivariateNormal`` reward site; ``None`` for any other prior."""
    if not isinstance(fn, dist.MultivariateNormal) or fn.batch_shape != ():
        return None
    chol = np.asarray(fn.scale_tril, dtype=np.float64)
    loc = np.broadcast_to(np.asarray(fn.loc, dtype=np.float64), (num_states,))
    li = np.linalg.inv(chol)
    precision = li.T @ li
    precision = 0.5 * (precision + precision.T)
    log_norm = -np.sum(np.log(np.abs(np.diag(chol)))) - 0.5 * num_states * math.log(2 * math.pi)
    return GaussianPrior(
        loc=jnp.asarray(loc, dtype),
        precision=jnp.asarray(precision, dtype),
        log_norm=jnp.asarray(log_norm, dtype),
    )


def _refresh_gaussian(gauss: GaussianPrior, reward) -> GaussianPriorState:
    """``u = P (R − μ)`` and ``log N(R)`` from scratch (O(S²))."""
    x = reward - gauss.loc
    u = gauss.precision @ x
    return GaussianPriorState(u=u, log_prior=gauss.log_norm - 0.5 * jnp.dot(x, u))


def policywalk_step(state: KernelState, **kwargs) -> KernelState:
    """One PolicyWalk iteration on a :class:`KernelState` (what the NumPyro wrapper drives).

    Splits ``state.rng_key`` into the next key and the step's key, runs
    :func:`policywalk_kernel` on ``state.state`` and keeps its info. Keyword arguments as
    :func:`policywalk_kernel`.
    """
    key, step_key = jax.random.split(state.rng_key)
    new, info = policywalk_kernel(step_key, state.state, **kwargs)
    return KernelState(new, key, info)


def policywalk_kernel(
    rng_key,
    state: PolicyWalkState,
    *,
    problem,
    solver,
    log_density_fn,
    per_state: bool = False,
    target_accept_prob: float = 0.3,
    redraw_prob: float = 0.0,
    shift_move: bool = True,
) -> tuple[PolicyWalkState, PolicyWalkInfo]:
    """One PolicyWalk iteration, ``(rng_key, state) -> (state, info)``, pure and jit-able.

    A move outside the prior's box becomes the null move (``δ = 0``) with acceptance
    probability 0, so the step has no data-dependent branch around the solver's cache (XLA
    then updates it in place).

    ``log_density_fn(reward, q, alpha)`` is the model's log density (``alpha`` is ``None``
    when it is fixed); with a full-Gaussian prior (``state.gaussian``) it must leave the
    reward site out, and the prior term comes from ``state.prior`` by
    :func:`gaussian_prior_delta` in O(S).
    """
    # All the step's numbers from one hash call (see birl.inference._threefry): the solver's
    # key, then two words per uniform/integer/normal draw and one per coin.
    kw = key_words(rng_key)
    words = step_words(rng_key, kw + _STEP_WORDS)
    k_solver = key_from(words[:kw], rng_key)
    w = {name: words[kw + 2 * i : kw + 2 * i + 2] for i, name in enumerate(_WORD_NAMES)}
    n = problem.num_states
    reward = state.z["reward"]
    alpha = state.z.get("alpha")
    gaussian = state.gaussian
    dtype = reward.dtype
    warm = state.i < state.num_warmup
    steps, adaptation = state.steps, state.adaptation
    if adaptation is not None:
        # The last warm-up iteration snaps the chain onto the frozen lattice (no proposal).
        snapping = state.i + 1 == state.num_warmup
        adapting = warm & ~snapping
        frozen = jnp.broadcast_to(jnp.exp(adaptation.log_step_avg), (n,)).astype(dtype)
        steps = jnp.where(snapping, jnp.minimum(frozen, state.max_step), steps)
    else:
        # A fixed step moves on its lattice from the start (never ±δ on floats: they drift).
        snapping = adapting = jnp.array(False)

    j = randint_from(w["state"], n)
    sign = jnp.where(coin_from(w["sign"][0]), 1, -1).astype(jnp.int32)
    d_j = state.steps[j]
    candidate = reward[j] + sign.astype(dtype) * d_j
    slack = jnp.where(adapting, jnp.zeros((), dtype), 1e-4 * d_j)  # float rounding of δ·k
    in_box = (candidate >= state.lower - slack) & (candidate <= state.upper + slack)
    sign = jnp.where(in_box, sign, 0)
    lattice = state.lattice.at[j].add(sign)
    continuous_j = reward[j] + sign.astype(dtype) * d_j
    if redraw_prob > 0:
        # The redraw: R_j uniform over the box (its lattice points after warm-up), a
        # proposal independent of R_j and so symmetric; mixed with the ±δ move.
        bounded = jnp.isfinite(state.lower)
        redraw = bounded & (uniform_from(w["redraw"], dtype) < redraw_prob)
        u = uniform_from(w["pick"], dtype)
        lo_j = jnp.ceil(jnp.where(bounded, state.lower, 0.0) / d_j - 1e-4)
        hi_j = jnp.floor(jnp.where(bounded, state.upper, 0.0) / d_j + 1e-4)
        k_new = jnp.clip(jnp.floor(lo_j + u * (hi_j - lo_j + 1.0)), lo_j, hi_j)
        c_new = jnp.where(bounded, state.lower + u * (state.upper - state.lower), 0.0)
        in_box = in_box | redraw
        lattice = jnp.where(redraw, state.lattice.at[j].set(k_new.astype(jnp.int32)), lattice)
        continuous_j = jnp.where(redraw, c_new, continuous_j)
    else:
        redraw = jnp.array(False)
    on_lattice = reward.at[j].set(state.steps[j] * lattice[j].astype(dtype))
    continuous = reward.at[j].set(continuous_j)
    proposed = jnp.where(adapting, continuous, on_lattice)
    u_accept = uniform_from(w["accept"], dtype)

    def move(m, carry):
        """One Metropolis–Hastings move through the solver: the coordinate proposal, or,
        when snapping, the forced move of ``R_m`` onto the frozen lattice."""
        sst, cur, lp0, prior, _, _, called, switches = carry
        if adaptation is None:
            jm, new = j, proposed
        else:
            jm = jnp.where(snapping, m, j)
            new = jnp.where(snapping, cur.at[m].set(snap_target[m]), proposed)
        d = new[jm] - cur[jm]
        prop, q, sinfo = solver.propose(problem, sst, new, jm, d, k_solver)
        lp_new = jnp.asarray(log_density_fn(new, q, alpha), dtype)
        if gaussian is not None:
            new_log_prior = prior.log_prior + gaussian_prior_delta(
                prior.u[jm], gaussian.precision[jm, jm], d
            )
            lp_new = new_log_prior + lp_new
        a_prob = jnp.where(in_box, jnp.minimum(1.0, jnp.exp(lp_new - lp0)), 0.0)
        a_prob = jnp.where(jnp.isnan(a_prob), 0.0, a_prob).astype(dtype)
        acc = snapping | (u_accept < a_prob)
        sst = solver.commit(problem, sst, prop, new, acc)
        if gaussian is not None:
            # P is symmetric: its row j (contiguous) is the column P[:, j]. O(S).
            rho = jnp.where(acc, d, jnp.zeros((), dtype))
            prior = GaussianPriorState(
                u=prior.u + rho * gaussian.precision[jm],
                log_prior=jnp.where(acc, new_log_prior, prior.log_prior),
            )
        called = called | (jnp.asarray(sinfo.solver_called) & (in_box | snapping))
        switches = switches + jnp.asarray(sinfo.num_switches, jnp.int32)
        cur, lp0 = jnp.where(acc, new, cur), jnp.where(acc, lp_new, lp0)
        return sst, cur, lp0, prior, a_prob, acc, called, switches

    carry = (state.solver_state, reward, state.lp, state.prior, jnp.zeros((), dtype),
             jnp.array(False), jnp.array(False), jnp.zeros((), jnp.int32))  # fmt: skip
    if adaptation is None:
        carry = move(0, carry)
    else:
        # The snap's targets: the reward rounded onto the frozen lattice inside the box.
        bounded = jnp.isfinite(state.lower)
        big = jnp.asarray(2**30, dtype)
        lo = jnp.where(bounded, jnp.ceil(state.lower / steps - 1e-4), -big)
        hi = jnp.where(bounded, jnp.floor(state.upper / steps + 1e-4), big)
        snap_lattice = jnp.clip(jnp.round(reward / steps), lo, hi).astype(jnp.int32)
        snap_target = steps * snap_lattice.astype(dtype)
        # One move, or n when snapping: the solver's propose/commit compiled once.
        carry = lax.fori_loop(0, jnp.where(snapping, n, 1), move, carry)
    sstate, reward, lp, prior, accept_prob, accept, called, switches = carry
    delta = jnp.where(snapping, jnp.zeros((), dtype), proposed[j] - state.z["reward"][j])
    lattice = jnp.where(accept, lattice, state.lattice)
    if adaptation is not None:
        lattice = jnp.where(snapping, snap_lattice, lattice)
    if gaussian is not None:
        prior, lp = _maybe_refresh(gaussian, prior, lp, reward, (state.i + 1) % PRIOR_REFRESH == 0)

    # ------------------------------------------------ shift: R + δ·1 (a solver's ``shift``)
    # The Boltzmann likelihood is invariant to R → R + c·1 (every Q moves by c/(1 − γ)), so
    # the single-coordinate walk crawls along that direction; this symmetric move (all
    # states ±δ, on the lattice after warm-up) crosses it in O(box/δ) steps. A separate MH
    # kernel composed with the coordinate move: the target is unchanged.
    if shift_move and isinstance(solver, ShiftSolver) and gaussian is None and not per_state:
        shift = solver.shift
        s_sign = jnp.where(coin_from(w["shift"][0]), 1, -1).astype(jnp.int32)
        d = steps[0]
        s_lat = lattice + s_sign
        s_reward = jnp.where(
            adapting, reward + s_sign.astype(dtype) * d, steps * s_lat.astype(dtype)
        )
        s_slack = jnp.where(adapting, jnp.zeros((), dtype), 1e-4 * d)
        s_in = jnp.all(s_reward >= state.lower - s_slack) & jnp.all(
            s_reward <= state.upper + s_slack
        )
        s_c = jnp.where(s_in, s_reward[0] - reward[0], jnp.zeros((), dtype))
        s_state = shift(problem, sstate, s_c)
        s_q = solver.q_values(problem, s_state, s_reward)
        s_lp = jnp.asarray(log_density_fn(s_reward, s_q, alpha), dtype)
        s_prob = jnp.where(s_in, jnp.minimum(1.0, jnp.exp(s_lp - lp)), 0.0)
        s_take = uniform_from(w["shift_accept"], dtype) < s_prob
        # Applied again with c = 0 when rejected: no select over the solver's (S, S) cache.
        sstate = shift(problem, sstate, jnp.where(s_take, s_c, jnp.zeros((), dtype)))
        lattice = jnp.where(s_take, s_lat, lattice)
        reward = jnp.where(s_take, s_reward, reward)
        lp = jnp.where(s_take, s_lp, lp)

    # ------------------------------------------------ α: a Metropolis move on log α
    alpha_accept_prob = jnp.zeros((), dtype)
    alpha_step, alpha_adaptation = state.alpha_step, state.alpha_adaptation
    if alpha is not None:
        q_now = solver.q_values(problem, sstate, reward)
        log_a = jnp.log(alpha)
        log_a_new = log_a + alpha_step * normal_from(w["alpha"], dtype)
        a_new = jnp.exp(log_a_new)
        rest = jnp.asarray(log_density_fn(reward, q_now, a_new), dtype)
        lp_a = rest if gaussian is None else prior.log_prior + rest
        alpha_accept_prob = jnp.minimum(1.0, jnp.exp(lp_a - lp + log_a_new - log_a))
        alpha_accept_prob = jnp.where(jnp.isnan(alpha_accept_prob), 0.0, alpha_accept_prob)
        alpha_accept_prob = alpha_accept_prob.astype(dtype)
        take = uniform_from(w["alpha_accept"], dtype) < alpha_accept_prob
        alpha = jnp.where(take, a_new, alpha)
        lp = jnp.where(take, lp_a, lp)
        _, a_update, _ = dual_averaging(ALPHA_TARGET_ACCEPT)
        adapted = a_update(alpha_adaptation, 0, alpha_accept_prob)
        alpha_adaptation = _select(warm, adapted, alpha_adaptation)
        alpha_step = jnp.where(warm, jnp.exp(alpha_adaptation.log_step[0]), alpha_step)
        frozen = jnp.exp(alpha_adaptation.log_step_avg[0])
        alpha_step = jnp.where(state.i + 1 == state.num_warmup, frozen, alpha_step)

    # ------------------------------------------------ step-size adaptation (warm-up only)
    if adaptation is not None:
        _, update, _ = dual_averaging(target_accept_prob)
        adapted = update(adaptation, j if per_state else 0, accept_prob)
        adaptation = _select(adapting & ~redraw, adapted, adaptation)  # ±δ moves only
        now = jnp.minimum(jnp.broadcast_to(jnp.exp(adaptation.log_step), (n,)), state.max_step)
        steps = jnp.where(adapting, now, steps)

    values = {"reward": reward} if alpha is None else {"reward": reward, "alpha": alpha}
    new = state._replace(
        i=state.i + 1,
        z=values,
        lattice=lattice,
        steps=steps,
        solver_state=sstate,
        lp=lp,
        num_solver_calls=state.num_solver_calls + called.astype(jnp.int32),
        alpha_step=alpha_step,
        alpha_adaptation=alpha_adaptation,
        adaptation=adaptation,
        prior=prior,
    )
    info = PolicyWalkInfo(
        accept_prob=accept_prob,
        is_accepted=accept,
        solver_called=called,
        num_switches=switches,
        alpha_accept_prob=alpha_accept_prob,
        proposal_state=jnp.asarray(j, jnp.int32),
        proposal_move=jnp.asarray(delta, dtype),
    )
    return new, info


def _select(pred, a, b):
    return jax.tree.map(lambda x, y: jnp.where(pred, x, y), a, b)


def _maybe_refresh(gaussian: GaussianPrior, prior: GaussianPriorState, lp, reward, due):
    """Recompute ``u`` and ``log N(R)`` from scratch when ``due``, shifting ``lp`` to match.

    A while loop of zero or one iteration (not a conditional): under ``vmap`` it stays one
    O(S²) product per :data:`PRIOR_REFRESH` iterations instead of one per step.
    """

    def body(c):
        pr, lp_, _ = c
        fresh = _refresh_gaussian(gaussian, reward)
        return fresh, lp_ + (fresh.log_prior - pr.log_prior), jnp.array(False)

    prior, lp, _ = lax.while_loop(lambda c: c[2], body, (prior, lp, due))
    return prior, lp
