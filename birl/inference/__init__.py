"""Solvers and the PolicyWalk MCMC kernel."""

from birl.inference.convergence import ess_bulk, rank_normalised_rhat, summarise_convergence
from birl.inference.exact import ExactPolicyState, ExactSolver, SolveInfo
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

__all__ = [
    "ExactPolicyState",
    "ExactSolver",
    "NUTSRun",
    "PolicyWalk",
    "PolicyWalkInfo",
    "PolicyWalkState",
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
    # TRPO lives in its own module, the only one that imports torch.
    if name in ("TRPOSolver", "TRPOConfig"):
        from birl.inference import trpo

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
