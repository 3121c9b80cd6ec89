"""Solvers and the PolicyWalk MCMC kernel."""

from birl.inference.exact import ExactPolicyState, ExactSolver, SolveInfo
from birl.inference.nuts import NUTSRun, differentiable_q, nuts_model, run_nuts
from birl.inference.policywalk import PolicyWalk, PolicyWalkState, policywalk_step
from birl.inference.random_walk import expected_range, random_walk_candidates

__all__ = [
    "ExactPolicyState",
    "ExactSolver",
    "NUTSRun",
    "PolicyWalk",
    "PolicyWalkState",
    "SolveInfo",
    "differentiable_q",
    "expected_range",
    "nuts_model",
    "policywalk_step",
    "random_walk_candidates",
    "run_nuts",
]


def __getattr__(name):
    # TRPO lives in its own module, the only one that imports torch.
    if name in ("TRPOSolver", "TRPOConfig"):
        from birl.inference import trpo

        return getattr(trpo, name)
    raise AttributeError(f"module 'birl.inference' has no attribute {name!r}")
