"""Policy solvers for PolicyWalk: the contract and its two implementations.

* :mod:`~.protocol` — :class:`PolicySolver` (``init``/``propose``/``commit``/``q_values``,
  pure and jit-able), the optional :class:`ShiftSolver` capability and :class:`SolveInfo`;
* :mod:`~.exact` — :class:`ExactSolver`, policy iteration on the lifted MDP with rank-1 and
  Sherman–Morrison updates (JAX);
* the TRPO solver of a Gaussian MLP policy, split by concern: :mod:`~.trpo_config` (settings),
  :mod:`~.trpo_policy` (the policy's maths, ``T_π`` and ``V^π``, numpy), :mod:`~.trpo_cache`
  (Monte Carlo rows and the kernel's JAX cache), :mod:`~.trpo_rollout` (batches, GAE),
  :mod:`~.trpo_transition` (closed-form ``T_π`` of the thesis world), :mod:`~.trpo_optim`
  (the TRPO step — the only module that imports torch, on first use), :mod:`~.trpo_solve`
  (one solve) and :mod:`~.trpo` (:class:`TRPOSolver`, needs the ``trpo`` extra).

This package imports only :mod:`birl.models` and :mod:`birl.inference`'s own modules, nothing
of ``domains``, ``reports`` or ``experiments``. Importing it does not import torch:
``TRPOSolver`` and ``TRPOConfig`` are loaded from :mod:`~.trpo` on first access.
"""

from birl.inference.solvers.exact import ExactPolicyState, ExactProposal, ExactSolver
from birl.inference.solvers.protocol import PolicySolver, ShiftSolver, SolveInfo

__all__ = [
    "ExactPolicyState",
    "ExactProposal",
    "ExactSolver",
    "PolicySolver",
    "ShiftSolver",
    "SolveInfo",
]


def __getattr__(name):
    # The TRPO solver needs torch (the `trpo` extra): loaded on first access only.
    if name in ("TRPOSolver", "TRPOConfig"):
        from birl.inference.solvers import trpo

        return getattr(trpo, name)
    raise AttributeError(f"module 'birl.inference.solvers' has no attribute {name!r}")
