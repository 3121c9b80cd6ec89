"""The solver contract of PolicyWalk: :class:`PolicySolver`, :class:`ShiftSolver`, SolveInfo.

A policy solver keeps, in a state of arrays (a pytree the chain carries), a policy for the
chain's current reward and what the likelihood needs of it — ``Q(s, k)`` over the problem's
``K`` candidate actions. PolicyWalk moves one reward coordinate at a time, so the solver is
asked for the values of a *proposed* reward ``R̃ = R + δ·e_j`` (:meth:`PolicySolver.propose`),
and the kernel then keeps the proposal or the old state (:meth:`PolicySolver.commit`) by its
Metropolis–Hastings decision. Shapes below: ``S = problem.num_states``, ``K =
problem.num_actions``.

**The contract.** Every method is a pure function of its arguments (the solver object holds
settings only), traceable by JAX: it runs inside ``jax.jit``, ``lax.fori_loop`` and
``lax.while_loop`` of the compiled chain, with ``reward``, ``j``, ``delta``, ``accept`` and
the state as tracers, so no Python control flow on their values. A solver that needs the host
(the TRPO solver) reaches it through ``jax.pure_callback``. The state's structure, shapes and
dtypes never change from step to step (it is a loop carry). ``propose`` must not need the
state to be updated in place: the kernel passes the old state to ``commit`` beside the
proposal, and a rejected proposal leaves the old state as it was.

:class:`ExactSolver <birl.inference.solvers.exact.ExactSolver>` and
:class:`TRPOSolver <birl.inference.solvers.trpo.TRPOSolver>` implement :class:`PolicySolver`;
the exact solver also :class:`ShiftSolver` (the move ``R → R + c·1``, for which the policy
stays optimal). Both protocols are ``runtime_checkable``: ``isinstance(solver, PolicySolver)``
checks that the methods exist (not their signatures).
"""

from __future__ import annotations

from typing import Any, NamedTuple, Protocol, runtime_checkable

import jax

__all__ = ["PolicySolver", "ShiftSolver", "SolveInfo"]


class SolveInfo(NamedTuple):
    """What one proposal cost the solver (arrays, so that a chain records them per step)."""

    solver_called: jax.Array
    """() bool — the solver did work beyond the cheap update: the exact solver's cached policy
    was not optimal for the proposed reward (it re-solved); the TRPO solver ran a TRPO solve
    on the host (``resolve="scratch"``: the memo did not have the reward; ``"warm"``: the
    cached policy was stale)."""
    num_switches: jax.Array
    """() int32 — the size of that work: the exact solver's single-state policy switches, the
    TRPO updates a warm re-solve accepted (0 for a solve from scratch)."""


@runtime_checkable
class PolicySolver(Protocol):
    """A policy solver PolicyWalk can drive (see the module docstring for the contract).

    ``problem`` is a :class:`birl.models.Problem`; ``reward`` an (S,) array of the problem's
    dtype; ``state`` and ``proposal`` are the solver's own pytrees of arrays (a proposal may be
    a state, or carry a pending update that :meth:`commit` applies).
    """

    def init(self, problem, reward, rng_key) -> Any:
        """The state of a policy solved from scratch for ``reward`` (S,).

        ``rng_key`` is a JAX PRNG key for solvers with randomness (the TRPO solver draws the
        chain's seed from it); a deterministic solver ignores it.
        """
        ...

    def propose(
        self, problem, state, reward, j, delta, rng_key
    ) -> tuple[Any, jax.Array, SolveInfo]:
        """``(proposal, Q (S, K), SolveInfo)`` for ``reward``, which is ``state``'s reward with
        coordinate ``j`` moved by ``delta``.

        ``j`` is an () int32 state index and ``delta`` an () float of ``reward``'s dtype
        (``reward[j] − old_reward[j]``; 0 is a valid no-op proposal); ``rng_key`` a fresh key
        for this step. The solver may assume that ``state`` was solved (or committed) for the
        old reward ``reward − delta·e_j`` — it is how rank-1 updates are exact — and nothing
        else: ``state`` is not modified, the proposal is a new pytree. ``Q`` is the proposal's
        ``Q(s, k; reward)``, the matrix the likelihood scores.
        """
        ...

    def commit(self, problem, state, proposal, reward, accept) -> Any:
        """The next state: ``proposal`` applied if ``accept`` (() bool), else ``state``.

        ``reward`` is the proposed reward (the one ``proposal`` was made for). The result has
        ``state``'s structure, shapes and dtypes; with ``accept`` false its values equal
        ``state``'s.
        """
        ...

    def q_values(self, problem, state, reward) -> jax.Array:
        """``Q(s, k; reward)`` (S, K) of the state's policy: ``R(s) + γ Σ_s' T[s, k, s'] V(s')``.

        ``reward`` is the reward the state was solved or committed for.
        """
        ...


@runtime_checkable
class ShiftSolver(Protocol):
    """An optional capability: the state for ``R + c·1`` without a solve.

    The Boltzmann likelihood is invariant to ``R → R + c·1`` (every ``Q`` moves by
    ``c/(1 − γ)``), so PolicyWalk composes a symmetric "shift" move with its coordinate move
    when the solver offers it (``getattr(solver, "shift")``).
    """

    def shift(self, problem, state, c) -> Any:
        """The state for the reward ``R + c·1``, ``c`` an () float (0: ``state``'s values)."""
        ...
