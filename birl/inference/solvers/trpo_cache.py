"""The TRPO solver's kernel cache (JAX) and its Monte Carlo rows (numpy), torch-free.

**Kernel state** (:class:`TRPOPolicyState`): ``θ``, the policy's ``T_π``,
``M = (I − γT_π)⁻¹``, ``V^π = M R``, ``γ T V`` over the lifted MDP's ``K`` candidates and the
rows of the random-walk candidates ``N(mean_s + h·o, σ²)``, ``|o| ≤ r``
(:func:`~birl.inference.solvers.trpo_config.walk_reach`), around the policy's mean — all
estimated once per solved policy (thesis Alg. 7/8: sample, simulate, count) and cached as
padded successor lists (``B`` per row, :func:`walk_successors`). The host callback returns a
solved policy as a :class:`HostSolve`, from which :func:`assemble_state` builds the state.
The policy's row and the candidates' rows are drawn with common random numbers
(:func:`coupled_rows`), so their differences carry little Monte Carlo noise. With
``resolve="scratch"`` (default) every proposal is scored by a solve from scratch on the host
(:class:`birl.inference.solvers.trpo.TRPOSolver`) and the walk's rows are not drawn. With
``resolve="warm"`` a proposal ``R̃ = R + δ e_j`` costs O(S·(K + C)·B):

1. ``V ← V + δ M e_j`` and the futures ``+ γ T (δ M e_j)`` (:func:`rank_one_update`);
2. one random walk per state from the policy's mean (``random_walk_candidates``); every
   candidate's ``Q^π(s, Δ; R̃) = R̃(s) + γ T[s, Δ]·V`` is compared with
   ``Q^π(s, π(s); R̃) = R̃(s) + γ T_π[s]·V = V(s)`` (:func:`staleness_gap`); a gain beyond
   ``staleness_tol`` makes it stale (``staleness_baseline=True`` counts the gain from the
   candidate's lead when the policy was solved instead);
3. if stale, a warm re-solve from ``θ`` on the host (``jax.pure_callback``: all it needs
   travels in the state): the greedy policy-improvement step over the cached candidates
   (:func:`improvement_targets`: the stale states' means only, a Gauss–Newton fit on the
   host), then TRPO iterations; the state is rebuilt (:func:`assemble_state`).

The likelihood gets ``Q(s, k) = R(s) + γ T[s, k]·V^π`` over the lifted MDP's candidates.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from birl.inference.random_walk import random_walk_candidates
from birl.inference.solvers.trpo_config import TRPOConfig, walk_reach
from birl.models.problem import ActionSpace, Problem

__all__ = [
    "HostSolve",
    "TRPOPolicyState",
    "assemble_state",
    "check_walk",
    "coupled_rows",
    "estimate_rows",
    "improvement_targets",
    "pooled_rows",
    "rank_one_update",
    "refresh_values",
    "sparse_expect",
    "sparse_rows",
    "staleness_gap",
    "walk_columns",
    "walk_successors",
]

_MAX_CHUNK = 1 << 20  # simulator samples per vectorised call


class TRPOPolicyState(NamedTuple):
    """The TRPO solver's cached Gaussian policy and its values (arrays only).

    ``C = 2r + 1`` random-walk sites per state (``TRPOConfig.walk_sites``: offsets ``−r..r``
    lattice steps from the policy's mean, ``r =`` :func:`~.trpo_config.walk_reach`), ``B``
    successors kept per candidate row (:func:`walk_successors`).
    """

    params: jax.Array
    """(P,) — flat policy parameters ``θ`` (MLP weights, then ``ℓ``)."""
    value: jax.Array
    """(S,) — ``V^π`` of the Gaussian policy for the current reward."""
    inverse: jax.Array
    """(S, S) — ``(I − γ T_π)⁻¹``."""
    policy_transition: jax.Array
    """(S, S) — Monte Carlo ``T_π[s, s']`` of the Gaussian policy."""
    future: jax.Array
    """(S, K) — ``γ Σ_s' T[s, k, s'] V^π(s')`` over the lifted MDP's candidates."""
    walk_start: jax.Array
    """(S,) — the policy's mean action per state (on the action space): the walks' start."""
    walk_index: jax.Array
    """(S, C, B) int32 — successors of the candidate ``N(start_s + h·(c − r), σ²)``."""
    walk_prob: jax.Array
    """(S, C, B) — their Monte Carlo probabilities (rows sum to 1)."""
    walk_future: jax.Array
    """(S, C) — ``γ Σ_b walk_prob · V^π[walk_index]``."""
    lead: jax.Array
    """(S, K) — each lifted candidate's lead ``max(Q^π(s, k) − V^π(s), 0)`` when the policy
    was solved (zeros with ``staleness_baseline=False``)."""
    walk_lead: jax.Array
    """(S, C) — the same for the random-walk sites."""
    truncated_mass: jax.Array
    """() — largest probability mass dropped from a candidate row to fit ``B`` successors."""
    since_refresh: jax.Array
    """() int32 — rank-1 updates since ``value`` was last computed from scratch."""
    seed: jax.Array
    """() int32 — the chain's seed, drawn once from the key given to ``init``: with
    ``resolve="scratch"`` every solve of the chain uses its random numbers."""


class HostSolve(NamedTuple):
    """A solved policy as the host callback returns it (numpy there, arrays in the kernel).

    :meth:`TRPOSolver.resolve_on_host <birl.inference.solvers.trpo.TRPOSolver.resolve_on_host>`
    returns it in the problem's dtype (indices int32); :func:`assemble_state` builds the
    kernel state from it. ``C = TRPOConfig.walk_sites`` random-walk sites per state, ``B``
    successors kept per walk row (:func:`walk_successors`).
    """

    params: jax.Array
    """(P,) — flat policy parameters ``θ``."""
    policy_transition: jax.Array
    """(S, S) — the policy's ``T_π`` (closed form or Monte Carlo)."""
    inverse: jax.Array
    """(S, S) — ``(I − γ T_π)⁻¹``."""
    walk_start: jax.Array
    """(S,) — the policy's mean action per state, on the action space."""
    walk_index: jax.Array
    """(S, C, B) int32 — successors of the random-walk candidates' rows (placeholders with
    ``resolve="scratch"``)."""
    walk_prob: jax.Array
    """(S, C, B) — their Monte Carlo probabilities."""
    truncated_mass: jax.Array
    """() — largest probability mass dropped from a walk row to fit ``B`` successors."""
    num_accepted: jax.Array
    """() int32 — TRPO updates a warm re-solve accepted (0 for a solve from scratch)."""
    solved: jax.Array
    """() bool — a TRPO solve ran (false: the memo answered)."""


# ---------------------------------------------------------------------------- Monte Carlo
def _next_states(simulator, states, actions, rng, num_states: int) -> np.ndarray:
    """``simulator(states, actions, rng)``, checked: one next state in ``[0, S)`` per sample."""
    nxt = np.asarray(simulator(states, actions, rng))
    if nxt.shape != states.shape or (nxt.size and (nxt.min() < 0 or nxt.max() >= num_states)):
        raise ValueError(
            f"simulator must return one next state in [0, {num_states}) per sample, shape "
            f"{states.shape}; got shape {nxt.shape}, range [{nxt.min()}, {nxt.max()}]"
        )
    return nxt


def estimate_rows(simulator, space: ActionSpace, means, std, num_samples, rng) -> np.ndarray:
    """Monte Carlo transition rows of every state under a Gaussian action distribution.

    Row ``s`` is ``P̂(s' | s, a ~ N(means[s], std²))`` for ``s = 0..S−1``, ``S = len(means)``:
    ``num_samples`` actions ``wrap(means[s] + std·ε)`` (``means`` in action units, anywhere
    on the real line) are stepped through ``simulator(states, actions, rng)`` and counted.

    Returns
    -------
    rows : (S, S) float64, rows summing to 1 (standard error ``sqrt(T(1 − T)/num_samples)``)
    """
    means = np.asarray(means, dtype=float)
    S, n = means.shape[0], int(num_samples)
    rows = np.empty((S, S))
    step = max(1, _MAX_CHUNK // n)
    for lo in range(0, S, step):
        m = min(S, lo + step) - lo
        st = np.repeat(np.arange(lo, lo + m), n)
        actions = space.wrap(np.repeat(means[lo : lo + m], n) + std * rng.standard_normal(m * n))
        nxt = _next_states(simulator, st, actions, rng, S)
        flat = np.repeat(np.arange(m), n) * S + nxt.astype(np.int64)
        rows[lo : lo + m] = np.bincount(flat, minlength=m * S).reshape(m, S) / n
    return rows


def sparse_rows(rows: np.ndarray, width: int):
    """Padded successor lists of dense rows (..., S): ``(index int32, prob, truncated)``.

    Keeps the ``width`` most likely successors of each row, renormalised; ``truncated`` is
    the largest mass dropped from a row.
    """
    S = rows.shape[-1]
    k = min(int(width), S)
    if k < S:
        index = np.argpartition(-rows, k - 1, axis=-1)[..., :k]
    else:
        index = np.broadcast_to(np.arange(S), rows.shape).copy()
    prob = np.take_along_axis(rows, index, axis=-1)
    kept = prob.sum(-1, keepdims=True)
    return index.astype(np.int32), prob / kept, max(float(1.0 - kept.min()), 0.0)


def coupled_rows(simulator, space: ActionSpace, means, stds, num_samples, seed, width=None):
    """Rows ``P̂(s' | s, a ~ N(means[s, c], stds[c]²))`` drawn with common random numbers.

    Every column ``c`` replays the same random stream (a generator seeded with ``seed``, an
    int or ``SeedSequence``): sample ``i`` of state ``s`` uses the same ``ε_i`` and the same
    simulator draws in every column. Each column is an unbiased estimate; differences
    between columns — which the staleness check compares — carry far less Monte Carlo noise
    than independent rows (none where two distributions lead to the same outcomes).

    Returns
    -------
    (S, C, S) float64 for ``means`` of shape (S, C); with ``width``, the padded successor
    lists ``(index (S, C, B) int32, prob (S, C, B), truncated)`` of :func:`sparse_rows`.
    """
    means = np.asarray(means, dtype=float)
    S, C = means.shape
    cols = []
    for c in range(C):
        rng = np.random.default_rng(seed)
        rows = estimate_rows(simulator, space, means[:, c], float(stds[c]), num_samples, rng)
        cols.append(rows if width is None else sparse_rows(rows, width))
    if width is None:
        return np.stack(cols, axis=1)
    index, prob, cut = zip(*cols)
    return np.stack(index, axis=1), np.stack(prob, axis=1), max(cut)


def pooled_rows(simulator, space: ActionSpace, means, stds, num_samples, seed, width=None,
                *, return_ess=False):  # fmt: skip
    """Rows ``P̂(s' | s, a ~ N(means[s, c], stds[c]²))`` of ``C`` columns from one shared pool.

    Multiple importance sampling with the balance heuristic (Veach & Guibas 1995): column
    ``c`` draws ``num_samples`` actions ``x = means[s, c] + stds[c]·ε`` (on the real line;
    the simulator gets ``wrap(x)``), every one of the ``C·num_samples`` samples of state ``s``
    is stepped once, and every column's row reweights the whole pool,

        T̂_c[s, s'] = Σ_i w_c(x_i) 1[s'_i = s'] / Σ_i w_c(x_i),
        w_c(x) = p_c(x) / ((1/C) Σ_c' p_c'(x)),

    ``p_c`` the normal density of column ``c`` (self-normalised, so rows sum to 1; the bias
    is O(1/n) and the estimate is consistent). Where neighbouring columns overlap — the
    random walk's sites are ``h`` apart with ``σ ≥ h`` — a row's effective sample size
    ``(Σw)²/Σw²`` is several times ``num_samples``: the same precision as
    :func:`coupled_rows` for a fraction of the simulator calls. The columns share every
    sample, so their differences carry little Monte Carlo noise, and the result is a
    deterministic function of ``seed`` (an int or ``SeedSequence``).

    Returns
    -------
    (S, C, S) float64 for ``means`` of shape (S, C); with ``width``, the padded successor
    lists ``(index, prob, truncated)`` of :func:`sparse_rows`; with ``return_ess``, also the
    (S, C) effective sample sizes of the rows, as a second element.
    """
    means = np.asarray(means, dtype=float)
    stds = np.broadcast_to(np.asarray(stds, dtype=float), means.shape[1:])
    S, C = means.shape
    n = int(num_samples)
    rng = np.random.default_rng(seed)
    rows, ess = np.empty((S, C, S)), np.empty((S, C))
    step = max(1, (_MAX_CHUNK // 8) // (n * C * C))  # states per chunk: (m, C, C·n) weights
    for lo in range(0, S, step):
        m = min(S, lo + step) - lo
        x = means[lo : lo + m, :, None] + stds[None, :, None] * rng.standard_normal((m, C, n))
        x = x.reshape(m, 1, C * n)  # the pool of each state
        st = np.repeat(np.arange(lo, lo + m), C * n)
        nxt = _next_states(simulator, st, space.wrap(x.reshape(-1)), rng, S)
        w = x - means[lo : lo + m, :, None]  # (m, C, C·n), then the log densities, in place
        w /= stds[None, :, None]
        np.square(w, out=w)
        w *= -0.5
        if np.ptp(stds) > 0:
            w -= np.log(stds)[None, :, None]
        w -= w.max(axis=1, keepdims=True)
        np.exp(w, out=w)
        w /= w.mean(axis=1, keepdims=True)  # balance heuristic
        if return_ess:
            ess[lo : lo + m] = w.sum(-1) ** 2 / np.einsum("lci,lci->lc", w, w)
        base = (np.arange(m)[:, None] * C + np.arange(C)[None, :]) * S  # row (ℓ, c)
        flat = (base[:, :, None] + nxt.reshape(m, 1, C * n)).reshape(-1)
        counts = np.bincount(flat, weights=w.reshape(-1), minlength=m * C * S).reshape(m, C, S)
        rows[lo : lo + m] = counts / counts.sum(-1, keepdims=True)
    out = rows if width is None else sparse_rows(rows, width)
    return (out, ess) if return_ess else out


def sparse_expect(index, prob, v):
    """``Σ_b prob[..., b] · v[index[..., b]]`` (JAX), shape ``index.shape[:-1]``."""
    return jnp.sum(prob * v[index], axis=-1)


def walk_columns(means, start, space: ActionSpace, step: float, reach: int):
    """Cache column ``o + r`` of each random-walk mean ``start + h·o``, ``r = reach`` (JAX).

    On a circle the offset is read from the wrapped difference, exact when ``r·h < width/2``.
    """
    diff = means - start[:, None]
    if space.circular:
        diff = jnp.mod(diff + 0.5 * space.width, space.width) - 0.5 * space.width
    return jnp.clip(jnp.round(diff / step).astype(jnp.int32) + reach, 0, 2 * reach)


def walk_successors(problem: Problem) -> int:
    """Successors ``B`` kept per random-walk candidate row: twice the lifted MDP's widest row.

    The candidates are Gaussians like the lifted MDP's own, so their rows have about as many
    successors; a Monte Carlo row that still has more keeps its ``B`` most likely ones,
    renormalised (the dropped mass is :attr:`TRPOPolicyState.truncated_mass`).
    """
    nnz = int(np.max(np.sum(np.asarray(problem.transition) > 0, axis=-1)))
    return min(problem.num_states, max(4, 2 * nnz))


def check_walk(problem: Problem, config: TRPOConfig) -> None:
    """Raise ``ValueError`` if the random walk's reach ``r·h`` cannot be read back on a circle."""
    space, r = problem.action_space, walk_reach(config.walk_steps)
    if space.circular and not r * config.walk_step_size < 0.5 * space.width:
        raise ValueError(
            f"the random walk of {config.walk_steps} steps reaches {r} sites of "
            f"{config.walk_step_size} = {r * config.walk_step_size:.4g} from the policy's mean; "
            f"on a circle of width {space.width:.4g} it must stay below half the width: lower "
            "walk_steps or walk_step_size"
        )


def _values(problem: Problem, reward, inverse, walk_index, walk_prob):
    value = inverse @ reward
    gamma = problem.gamma
    future = gamma * problem.expect(value)
    return value, future, gamma * sparse_expect(walk_index, walk_prob, value)


def assemble_state(problem: Problem, reward, host: HostSolve, *, baseline: bool,
                   seed) -> TRPOPolicyState:  # fmt: skip
    """The kernel state of a freshly solved policy (JAX).

    ``host`` is the host callback's :class:`HostSolve`; ``V = M R``, the futures, and the
    leads ``max(Q^π − V^π, 0)`` (zeros when ``baseline`` is false) follow; ``seed`` is the
    chain's seed (kept in the state).
    """
    value, future, walk_future = _values(
        problem, reward, host.inverse, host.walk_index, host.walk_prob
    )
    base = (reward - value)[:, None]
    lead, walk_lead = jnp.maximum(future + base, 0.0), jnp.maximum(walk_future + base, 0.0)
    if not baseline:
        lead, walk_lead = jnp.zeros_like(lead), jnp.zeros_like(walk_lead)
    return TRPOPolicyState(
        host.params, value, host.inverse, host.policy_transition, future, host.walk_start,
        host.walk_index, host.walk_prob, walk_future, lead, walk_lead, host.truncated_mass,
        jnp.zeros((), jnp.int32), jnp.asarray(seed, jnp.int32),
    )  # fmt: skip


def rank_one_update(problem: Problem, state: TRPOPolicyState, j, delta) -> TRPOPolicyState:
    """Values after ``R_j += δ``: ``V ← V + δ·M e_j``, the futures ``+ γ T (δ M e_j)``.

    O(S·(K + C)·B); the policy, and so ``M = (I − γT_π)⁻¹``, does not change.
    """
    dv = delta * state.inverse[:, j]
    g = problem.gamma
    return state._replace(
        value=state.value + dv,
        future=state.future + g * problem.expect(dv),
        walk_future=state.walk_future + g * sparse_expect(state.walk_index, state.walk_prob, dv),
        since_refresh=state.since_refresh + 1,
    )


def refresh_values(problem: Problem, state: TRPOPolicyState, reward) -> TRPOPolicyState:
    """Recompute ``V``, ``future`` and ``walk_future`` from ``M`` and ``reward`` (no drift)."""
    value, future, walk_future = _values(
        problem, reward, state.inverse, state.walk_index, state.walk_prob
    )
    zero = jnp.zeros_like(state.since_refresh)
    return state._replace(value=value, future=future, walk_future=walk_future, since_refresh=zero)


def improvement_targets(problem: Problem, state: TRPOPolicyState, reward, config: TRPOConfig):
    """Greedy policy improvement over the cached candidates: target mean per state (JAX).

    For each state the candidate — lifted (``problem.means``) or random-walk site
    (``walk_start + h·o``, ``|o| ≤ r``) — of largest gap ``Q^π(s, Δ; R̃) − V^π(s) − lead(s, Δ)``,
    the quantity of :func:`staleness_gap`; where it exceeds ``config.staleness_tol`` (a stale
    state) its mean is the target, elsewhere NaN: only the stale states' means move. Shape
    (S,), on the action space.
    """
    r, h, space = walk_reach(config.walk_steps), config.walk_step_size, problem.action_space
    base = (reward - state.value)[:, None]
    adv = jnp.concatenate(
        [state.future - state.lead + base, state.walk_future - state.walk_lead + base], axis=1
    )
    offsets = h * jnp.arange(-r, r + 1, dtype=state.walk_start.dtype)
    walk_means = space.wrap(state.walk_start[:, None] + offsets[None, :])
    lifted = jnp.asarray(problem.means, walk_means.dtype)
    lifted_means = jnp.broadcast_to(lifted, state.future.shape)
    means = jnp.concatenate([lifted_means, walk_means], axis=1)
    best = jnp.argmax(adv, axis=1)[:, None]
    gain = jnp.take_along_axis(adv, best, axis=1)[:, 0]
    target = jnp.take_along_axis(means, best, axis=1)[:, 0]
    return jnp.where(gain > config.staleness_tol, target, jnp.nan)


def staleness_gap(problem: Problem, state: TRPOPolicyState, reward, rng_key, config: TRPOConfig):
    """``max_{s, Δ} [Q^π(s, Δ; R̃) − Q^π(s, π(s); R̃) − lead(s, Δ)]`` over the candidates.

    ``Q^π(s, π(s); R̃) = R̃(s) + γ Σ_s' T_π[s, s'] V^π(s') = V^π(s)`` (the Bellman equation of
    the Gaussian policy), ``Q^π(s, Δ; R̃) = R̃(s) + future[s, Δ]``, over the lifted MDP's
    candidates and the random-walk candidates (one walk per state from the policy's mean,
    key ``rng_key``, looked up in the cached rows by their lattice offset); ``lead`` is the
    candidate's lead when the policy was solved (see :class:`TRPOConfig`). Scalar (JAX).
    """
    h, n, space = config.walk_step_size, config.walk_steps, problem.action_space
    means, mask = random_walk_candidates(rng_key, state.walk_start, space, step=h, n=n)
    cols = walk_columns(means, state.walk_start, space, h, walk_reach(n))
    base = (reward - state.value)[:, None]
    walk_adv = jnp.take_along_axis(state.walk_future - state.walk_lead, cols, axis=1) + base
    lifted_adv = state.future - state.lead + base
    return jnp.maximum(jnp.max(lifted_adv), jnp.max(jnp.where(mask, walk_adv, -jnp.inf)))
