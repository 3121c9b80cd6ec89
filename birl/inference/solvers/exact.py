"""The exact policy solver: policy iteration on the lifted MDP, incremental inside PolicyWalk.

The solver keeps, with its policy π, the inverse ``M = (I − γ T_π)⁻¹``, ``V = M R`` and
``F[s, k] = γ Σ_s' T[s, k, s'] V(s')`` (so ``Q = R[:, None] + F``). Two updates make
PolicyWalk fast:

* **Rank-1 reward change.** A proposal moves ``R_j`` by ``ρ``, so
  ``V ← V + ρ M e_j`` and ``F ← F + γ T (ρ M e_j)``: O(S·K·B) with B the largest number of
  successors of a row.
* **Single-state policy switch (Sherman–Morrison).** Switching ``π(s)`` to ``k`` changes row
  ``s`` of ``T_π`` by ``d = T[s, k] − T[s, π(s)]``, i.e. ``A = I − γT_π`` by ``−γ e_s dᵀ``:

      M ← M + γ (M e_s)(dᵀ M) / (1 − γ dᵀ M e_s),
      V ← V + γ (M e_s)(dᵀ V) / (1 − γ dᵀ M e_s).

  A stale policy is re-solved, warm-started, by greedy switches — the single
  ``(s, k)`` with the largest advantage each time — until no advantage exceeds the tolerance.
  Each switch strictly improves ``V`` (policy improvement theorem), so the loop ends at an
  optimal policy. The switches of a proposal are carried as a low-rank correction
  ``M + U W`` of up to ``max_switches`` terms; a proposal that needs more folds the
  correction into ``M`` (one (S × r)·(r × S) product) and goes on, and if it is then
  rejected the inverse of the kept policy is recomputed from scratch on commit.

``M`` is refreshed from scratch every ``refresh_every`` updates, which bounds the float32
drift of the incremental updates.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from birl.inference.solvers.protocol import SolveInfo
from birl.models.mdp import (
    improvement_tolerance,
    policy_inverse,
    policy_inverse_by_blocks,
    policy_iteration,
)
from birl.models.problem import Problem

__all__ = ["ExactSolver", "ExactPolicyState", "ExactProposal"]


class ExactPolicyState(NamedTuple):
    """The exact solver's cached policy and its values (arrays only)."""

    policy: jax.Array
    """(S,) int32 — candidate index per state."""
    value: jax.Array
    """(S,) — ``V^π`` for the current reward."""
    inverse: jax.Array
    """(S, S) — ``(I − γ T_π)⁻¹``."""
    future: jax.Array
    """(S, K) — ``γ Σ_s' T[s, k, s'] V^π(s')``; ``Q = R[:, None] + future``."""
    since_refresh: jax.Array
    """() int32 — incremental updates since ``inverse`` was last computed from scratch."""
    scratch_u: jax.Array
    """(S, r) — work space of a proposal's low-rank correction (:class:`ExactProposal`
    ``u``): carried between steps so that no step fills it with zeros. Its contents past the
    proposal's rank are stale and never read."""
    scratch_w: jax.Array
    """(r, S) — the same for ``w``."""


class ExactProposal(NamedTuple):
    """A proposed reward's policy and values, with the pending update of the inverse.

    The inverse is not touched until the proposal is accepted (:meth:`ExactSolver.commit`):
    the greedy switches are carried as a low-rank correction ``M̃ = M + U W`` (column ``i``
    of ``U`` and row ``i`` of ``W`` are switch ``i``'s Sherman–Morrison term), so a
    rejected proposal costs no O(S²) work and an accepted one a rank-``n`` update in place.
    """

    policy: jax.Array
    value: jax.Array
    future: jax.Array
    u: jax.Array
    """(S, r) — left factors of the pending correction (columns ``≥ rank`` are stale: every
    product with ``u`` or ``w`` masks them out)."""
    w: jax.Array
    """(r, S) — right factors of the pending correction, one per row (stored transposed so
    that ``x @ w`` reads contiguous rows: at 625 states this product is 7× faster than
    ``x @ wᵀ`` on an (S, r) array)."""
    rank: jax.Array
    """() int32 — switches in the correction (columns of u, rows of w in use)."""
    switches: jax.Array
    """() int32 — switches made by the proposal (those folded into ``inverse`` included)."""
    folded: jax.Array
    """() bool — the correction overflowed ``r`` and was folded into ``inverse``: a rejected
    proposal then recomputes the kept policy's inverse on commit."""
    inverse: jax.Array
    """(S, S) — the state's inverse (plus the folded corrections), threaded through so XLA
    updates it in place and never copies it."""


@dataclass(frozen=True, kw_only=True)
class ExactSolver:
    """Exact policy solver for PolicyWalk (JAX; jit-compiled with the kernel).

    Implements :class:`~birl.inference.solvers.protocol.PolicySolver` and
    :class:`~birl.inference.solvers.protocol.ShiftSolver`.

    Parameters
    ----------
    tol : float, optional
        An advantage above ``tol`` makes the cached policy stale. Default: 1e-5 in float32,
        1e-10 in float64.
    max_switches : int, optional
        Greedy switches of a re-solve carried as a low-rank correction before it is folded
        into the inverse (an O(S²·r) product; a rejected proposal that folded recomputes the
        inverse on commit, O(S³)). Each switch costs O(S·max_switches), so the default grows
        with the number of states: ``max(32, 16·⌈S/128⌉)`` (32 up to 256 states, 80 at 625).
        A re-solve stops after ``4·S + 64`` switches (float32 noise in the advantages of very
        large rewards could otherwise make greedy switching cycle).
    refresh_every : int
        Incremental updates between recomputations of ``(I − γT_π)⁻¹`` from scratch.
    """

    tol: float | None = None
    max_switches: int | None = None
    refresh_every: int = 2000

    def __post_init__(self):
        if self.tol is not None and not self.tol >= 0:
            raise ValueError(f"tol must be >= 0; got {self.tol}")
        if self.max_switches is not None and int(self.max_switches) < 1:
            raise ValueError(f"max_switches must be >= 1; got {self.max_switches}")
        if int(self.refresh_every) < 1:
            raise ValueError(f"refresh_every must be >= 1; got {self.refresh_every}")

    # ------------------------------------------------------------------ protocol
    def init(self, problem: Problem, reward, rng_key=None) -> ExactPolicyState:
        """Solve from scratch (policy iteration) for ``reward``."""
        reward = jnp.asarray(reward, problem.transition.dtype)
        policy, _, _ = policy_iteration(problem, reward)
        return self._fresh(problem, policy, reward, policy_inverse(problem, policy))

    def q_values(self, problem: Problem, state, reward):
        """``Q^π`` of the cached (or proposed) policy, shape (S, K)."""
        return reward[:, None] + state.future

    def propose(self, problem: Problem, state: ExactPolicyState, reward, j, delta, rng_key=None):
        """Values for ``reward`` = old reward + ``delta·e_j``, re-solved if the policy is stale.

        Returns ``(ExactProposal, Q*(·, ·; reward), SolveInfo)``; the state is unchanged
        until :meth:`commit`. ``delta = 0`` is a valid no-op proposal.
        """
        dv = delta * state.inverse[:, j]
        prop = ExactProposal(
            policy=state.policy,
            value=state.value + dv,
            future=state.future + problem.gamma * problem.expect(dv),
            u=state.scratch_u,
            w=state.scratch_w,
            rank=jnp.zeros((), jnp.int32),
            switches=jnp.zeros((), jnp.int32),
            folded=jnp.array(False),
            inverse=state.inverse,
        )
        best = self._best_switch(prop)
        stale = best[0] > self._tol(reward)
        # No conditional around the inverse (XLA would copy it): the switch loop simply runs
        # zero times when the policy is still optimal.
        prop = self._improve(problem, prop, reward, best)
        return prop, self.q_values(problem, prop, reward), SolveInfo(stale, prop.switches)

    def commit(
        self, problem: Problem, state: ExactPolicyState, prop: ExactProposal, reward, accept
    ):
        """The next state: ``prop`` applied if ``accept``, else ``state`` unchanged.

        Written with loops of data-dependent trip count rather than conditionals, so that XLA
        updates the (S, S) inverse in place instead of copying it every step.
        """
        accept = jnp.asarray(accept, bool)
        rank = jnp.where(accept, prop.rank, 0)
        body = lambda i, m: m + jnp.outer(prop.u[:, i], prop.w[i])  # noqa: E731
        inverse = lax.fori_loop(0, rank, body, prop.inverse)
        count = state.since_refresh + 1 + prop.switches
        pick = lambda new, old: jnp.where(accept, new, old)  # noqa: E731
        st = ExactPolicyState(
            pick(prop.policy, state.policy),
            pick(prop.value, state.value),
            inverse,
            pick(prop.future, state.future),
            pick(count, state.since_refresh),
            prop.u,
            prop.w,
        )
        # From scratch: an accepted proposal after ``refresh_every`` updates (the policy and
        # values of ``reward``), or a rejected one that folded its switches into the inverse
        # (the kept policy's inverse; its values are those of the state, unchanged).
        fresh = (accept & (count >= self.refresh_every)) | (~accept & prop.folded)

        def refresh(c):
            st = c[0]
            m = policy_inverse_by_blocks(problem, st.policy)
            v = jnp.where(accept, m @ reward, st.value)
            future = jnp.where(accept, problem.gamma * problem.expect(v), st.future)
            zero = jnp.zeros((), jnp.int32)
            st = st._replace(value=v, inverse=m, future=future, since_refresh=zero)
            return st, jnp.array(False)

        # A while loop of zero or one iteration: the refresh, in place.
        st, _ = lax.while_loop(lambda c: c[1], refresh, (st, fresh))
        return st

    def shift(self, problem: Problem, state: ExactPolicyState, c):
        """The state for the reward ``R + c·1`` (every state's reward moved by ``c``).

        Rows of ``T_π`` sum to 1, so ``(I − γT_π)⁻¹ 1 = 1/(1 − γ)``: ``V`` moves by
        ``c/(1 − γ)``, every ``Q`` by the same, and the policy stays optimal. O(S·K).
        """
        dv = c / (1.0 - problem.gamma)
        return state._replace(value=state.value + dv, future=state.future + problem.gamma * dv)

    # ------------------------------------------------------------------ internals
    def _cap(self, problem: Problem) -> int:
        if self.max_switches is not None:
            return int(self.max_switches)
        return max(32, 16 * -(-problem.num_states // 128))

    def _tol(self, reward):
        return improvement_tolerance(reward.dtype) if self.tol is None else self.tol

    @staticmethod
    def _advantages(st):
        s = jnp.arange(st.policy.shape[0])
        return st.future - st.future[s, st.policy][:, None]

    def _best_switch(self, st):
        """``(max advantage, s, k)``: the first largest advantage in row-major order, found
        row first (the flat argmax over S·K entries is a slow variadic reduction on the CPU,
        4× slower at 625 × 32; the row maxima are a plain one)."""
        adv = self._advantages(st)
        rows = jnp.max(adv, axis=1)
        s = jnp.argmax(rows)
        return rows[s], s, jnp.argmax(adv[s]).astype(jnp.int32)

    def _fresh(self, problem, policy, reward, m) -> ExactPolicyState:
        """The state of ``policy`` with the inverse ``m``, its values computed from scratch
        and a zeroed work space (``init``; inside the compiled step ``commit`` refreshes the
        inverse by :func:`~birl.models.mdp.policy_inverse_by_blocks`: row-major, no LAPACK, so
        that the loop-carried inverse keeps one layout and is never copied to convert it)."""
        v = m @ reward
        n, r = problem.num_states, self._cap(problem)
        return ExactPolicyState(
            policy.astype(jnp.int32),
            v,
            m,
            problem.gamma * problem.expect(v),
            jnp.zeros((), jnp.int32),
            jnp.zeros((n, r), v.dtype),
            jnp.zeros((r, n), v.dtype),
        )

    def _improve(self, problem: Problem, prop: ExactProposal, reward, best):
        """Greedy single-state switches on the corrected inverse ``M + U W``, starting from
        ``best`` (:meth:`_best_switch` of ``prop``); each switch finds the next one, so the
        advantages are computed once per switch. A full correction is folded into ``M``
        before the next switch."""
        gamma, tol = problem.gamma, self._tol(reward)
        cap = self._cap(problem)
        limit = 4 * problem.num_states + 64
        live = jnp.arange(cap)

        def cond(c):
            p, (adv, _, _) = c
            return (adv > tol) & (p.switches < limit)

        def body(c):
            p, (_, s, k) = c
            p = fold(p)
            p = switch(p, s, k)
            return p, self._best_switch(p)

        def fold(p):
            # A while loop of zero or one iteration (not a conditional): ``M`` in place.
            def apply(c):
                q = c[0]
                zero, yes = jnp.zeros((), jnp.int32), jnp.array(True)
                return q._replace(inverse=q.inverse + q.u @ q.w, rank=zero, folded=yes), ~yes

            p, _ = lax.while_loop(lambda c: c[1], apply, (p, p.rank >= cap))
            return p

        def switch(p, s, k):
            old, m0 = p.policy[s], p.inverse
            # The correction's first ``rank`` factors only: the rest of the work space is
            # stale (finite, since only finite factors are written), masked to exact zeros.
            used = live < p.rank
            m_s = m0[:, s] + p.u @ jnp.where(used, p.w[:, s], 0.0)
            d_m = problem.row_difference_dot(s, k, old, m0)
            d_m = d_m + jnp.where(used, problem.row_difference_dot(s, k, old, p.u), 0.0) @ p.w
            d_v = problem.row_difference_dot(s, k, old, p.value)
            denom = 1.0 - gamma * d_m[s]
            value = p.value + (gamma * d_v / denom) * m_s
            u_new, w_new = (gamma / denom) * m_s, d_m
            ok = jnp.all(jnp.isfinite(u_new)) & jnp.all(jnp.isfinite(w_new))
            return p._replace(
                policy=p.policy.at[s].set(k),
                value=value,
                future=gamma * problem.expect(value),
                u=p.u.at[:, p.rank].set(jnp.where(ok, u_new, 0.0)),
                w=p.w.at[p.rank].set(jnp.where(ok, w_new, 0.0)),
                rank=p.rank + 1,
                switches=p.switches + 1,
            )

        p, _ = lax.while_loop(cond, body, (prop, best))
        return p
