"""Solvers and the PolicyWalk MCMC kernel."""

from birl.inference.convergence import ess_bulk, rank_normalised_rhat, summarise_convergence
from birl.inference.nuts import NUTSRun, differentiable_q, nuts_model, run_nuts
from birl.inference.policywalk import (
    PolicyWalk,
    PolicyWalkInfo,
    PolicyWalkState,
    dual_averaging,
    policywalk_kernel,
    policywalk_step,
)
from birl.inference.random_walk import expected_range, random_walk_candidates
from birl.inference.solvers import (
    ExactPolicyState,
    ExactSolver,
    PolicySolver,
    ShiftSolver,
    SolveInfo,
)

__all__ = [
    "ExactPolicyState",
    "ExactSolver",
    "NUTSRun",
    "PolicySolver",
    "PolicyWalk",
    "PolicyWalkInfo",
    "PolicyWalkState",
    "ShiftSolver",
    "SolveInfo",
    "differentiable_q",
    "dual_averaging",
    "ess_bulk",
    "expected_range",
    "nuts_model",
    "policywalk_kernel",
    "policywalk_step",
    "rank_normalised_rhat",
    "random_walk_candidates",
    "run_nuts",
    "summarise_convergence",
]


def __getattr__(name):
    # The TRPO solver needs torch (its optimiser imports it): loaded on first access only.
    if name in ("TRPOSolver", "TRPOConfig"):
        from birl.inference.solvers import trpo

        return getattr(trpo, name)
    raise AttributeError(f"module 'birl.inference' has no attribute {name!r}")


# Delayed-acceptance PolicyWalk (torch-free: the TRPO stage is reached through its solver).
from birl.inference.delayed_acceptance import (  # noqa: E402
    DAInfo,
    DAState,
    DelayedAcceptance,
    delayed_acceptance,
)

__all__ += ["DAInfo", "DAState", "DelayedAcceptance", "delayed_acceptance"]
