"""The lifted MDP, demonstrations, priors, the BIRL likelihood and its NumPyro model.

The mathematics of the package: it imports no other birl package (``tests/test_architecture.py``
checks it), and neither torch nor dask.
"""

from birl.models.demonstrations import Demonstrations
from birl.models.host_mdp import (
    HostPolicyIteration,
    host_policy_iteration,
    policy_transition,
    policy_values,
)
from birl.models.likelihood import PRIORS, birl_model, log_likelihood, reward_prior
from birl.models.mdp import (
    PolicyIterationResult,
    optimal_q,
    policy_evaluation,
    policy_inverse,
    policy_iteration,
    policy_matrix,
    value_iteration,
)
from birl.models.problem import ActionSpace, Problem
from birl.models.transition import MonteCarloTransitionModel, Simulator

__all__ = [
    "PRIORS",
    "ActionSpace",
    "Demonstrations",
    "HostPolicyIteration",
    "MonteCarloTransitionModel",
    "PolicyIterationResult",
    "Problem",
    "Simulator",
    "birl_model",
    "host_policy_iteration",
    "log_likelihood",
    "optimal_q",
    "policy_evaluation",
    "policy_inverse",
    "policy_iteration",
    "policy_matrix",
    "policy_transition",
    "policy_values",
    "reward_prior",
    "value_iteration",
]
