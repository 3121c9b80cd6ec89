"""Solvers, the PolicyWalk MCMC kernels and the sampling layer (resumable, convergence-driven
runs and their ArviZ conversion).

Imports only :mod:`birl.models` (never domains, reports or experiments); torch only through the
TRPO optimiser, loaded on first use of a TRPO name.
"""

from birl.inference.convergence import ess_bulk, rank_normalised_rhat, summarise_convergence
from birl.inference.laplace import LaplaceApproximation, laplace_approximation, laplace_start
from birl.inference.nuts import (
    NUTSAlgorithm,
    NUTSInfo,
    NUTSRun,
    build_nuts,
    differentiable_q,
    nuts_model,
    run_nuts,
)
from birl.inference.nuts_converge import ConvergedNUTSRun, run_nuts_until_converged
from birl.inference.policywalk import (
    KernelState,
    PolicyWalk,
    PolicyWalkAlgorithm,
    PolicyWalkInfo,
    PolicyWalkState,
    build_policywalk,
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
    "KernelState",
    "NUTSAlgorithm",
    "NUTSInfo",
    "NUTSRun",
    "PolicySolver",
    "PolicyWalk",
    "PolicyWalkAlgorithm",
    "PolicyWalkInfo",
    "PolicyWalkState",
    "ShiftSolver",
    "SolveInfo",
    "build_nuts",
    "ConvergedNUTSRun",
    "build_policywalk",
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
    "run_nuts_until_converged",
    "LaplaceApproximation",
    "laplace_approximation",
    "laplace_start",
    "summarise_convergence",
]


def __getattr__(name):
    # The TRPO solver needs torch (its optimiser imports it): loaded on first access only.
    if name in ("TRPOSolver", "TRPOConfig"):
        from birl.inference.solvers import trpo

        return getattr(trpo, name)
    # The ArviZ conversion needs xarray: loaded on first access only.
    if name == "to_inference_data":
        from birl.inference.arviz_io import to_inference_data

        return to_inference_data
    raise AttributeError(f"module 'birl.inference' has no attribute {name!r}")


# Delayed-acceptance PolicyWalk (torch-free: the TRPO stage is reached through its solver).
from birl.inference.delayed_acceptance import (  # noqa: E402
    DAInfo,
    DAState,
    DelayedAcceptance,
    delayed_acceptance,
)

__all__ += ["DAInfo", "DAState", "DelayedAcceptance", "delayed_acceptance"]

# The sampling layer: resumable, checkpointed chains and the convergence-driven run helper.
from birl.inference.checkpoint import PolicyWalkRun, run_policywalk  # noqa: E402
from birl.inference.converge import (  # noqa: E402
    ConvergedRun,
    NotConvergedWarning,
    run_mcmc_until_converged,
    run_until_converged,
)

__all__ += [
    "ConvergedRun",
    "NotConvergedWarning",
    "PolicyWalkRun",
    "run_mcmc_until_converged",
    "run_policywalk",
    "run_until_converged",
]
