"""The TRPO solver's Gaussian policy in numpy: parameters, inputs, means, ``T_π`` and ``V^π``.

**Policy.** A Gaussian on the *normalised* action ``u``: ``u ~ N(f_θ(x̂_s), exp(ℓ)²)``,
``a = wrap(c + w·u)``, with ``f_θ`` an MLP of the standardised features ``x̂_s`` (one-hot
states when the problem has none) and a learned log-std ``ℓ``. ``c`` is the middle of the
action interval; ``w = (high − low)/2`` on an interval, ``w = width/2π`` on a circle (``u`` in
radians for an angle). The density is the normal on the real line: on a circle the MLP's mean
is unconstrained and the environment takes the angle modulo ``2π``; on an interval it clips.
Ratios and KL divergences use this density of the drawn ``u``. The flat ``θ`` holds, per
layer, ``W`` (out × in, row-major) then ``b``, and finally ``ℓ`` (:func:`mlp_forward`).

The policy's transition ``T_π`` by Monte Carlo (:func:`gaussian_policy_transition`) and its
value ``V^π = (I − γ T_π)⁻¹ R`` (:func:`trpo_policy_value`, by the host MDP kit's
:func:`~birl.models.host_mdp.policy_values`) serve an ILE or a plot without torch; the
optimiser (torch) is :mod:`birl.inference.solvers.trpo_optim`.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from birl.inference.solvers.trpo_cache import TRPOPolicyState, estimate_rows
from birl.inference.solvers.trpo_config import TRPOConfig, _is_int
from birl.models.host_mdp import policy_values
from birl.models.problem import ActionSpace, Problem

__all__ = [
    "action_scale",
    "gaussian_policy_transition",
    "mlp_forward",
    "num_parameters",
    "policy_inputs",
    "policy_means",
    "trpo_policy_value",
]


def num_parameters(num_features: int, hidden_sizes) -> int:
    """Length ``P`` of the flat parameter vector: every layer's ``W`` and ``b``, then ``ℓ``."""
    sizes = [int(num_features), *map(int, hidden_sizes), 1]
    return sum(o * i + o for i, o in zip(sizes[:-1], sizes[1:])) + 1


def mlp_forward(params, x, hidden_sizes, activation: Callable):
    """``f_θ(x)`` of the flat-parameter MLP, shape (N,), for numpy, JAX or torch arrays.

    Parameters
    ----------
    params : array (P,)
        Flat parameters (see :func:`num_parameters`); the last entry, ``ℓ``, is not used.
    x : array (N, F)
    hidden_sizes : sequence of int
    activation : callable
        The backend's non-linearity (``np.tanh``, ``jnp.tanh``, ``torch.tanh``, ...).
    """
    sizes = [x.shape[-1], *hidden_sizes, 1]
    h, off = x, 0
    for layer, (i, o) in enumerate(zip(sizes[:-1], sizes[1:])):
        w = params[off : off + o * i].reshape(o, i)
        off += o * i
        b = params[off : off + o]
        off += o
        h = h @ w.T + b
        if layer < len(sizes) - 2:
            h = activation(h)
    return h[:, 0]


def policy_inputs(problem: Problem, config: TRPOConfig | None = None) -> np.ndarray:
    """Network inputs ``x̂`` of shape (S, F): standardised features, or one-hot states.

    With ``config`` and ``S ≤ config.onehot_max_states`` the one-hot states are appended to
    the features.
    """
    S = problem.num_states
    if problem.features is None:
        return np.eye(S)
    f = np.asarray(problem.features, dtype=float)
    std = f.std(0)
    out = (f - f.mean(0)) / np.where(std > 1e-12, std, 1.0)
    if config is not None and S <= config.onehot_max_states:
        out = np.concatenate([out, np.eye(S)], axis=1)
    return out


def action_scale(space: ActionSpace) -> tuple[float, float]:
    """``(c, w)`` of the map ``a = c + w·u`` from the normalised action ``u``."""
    centre = 0.5 * (space.low + space.high)
    scale = space.width / (2.0 * math.pi) if space.circular else 0.5 * space.width
    return centre, scale


def _numpy_activation(config: TRPOConfig):
    return np.tanh if config.activation == "tanh" else (lambda h: np.maximum(h, 0.0))


def policy_means(problem: Problem, params, config: TRPOConfig) -> tuple[np.ndarray, float]:
    """Mean action per state, shape (S,), and the action std (numpy), in action units.

    ``mean_s = c + w·f_θ(x̂_s)`` on the real line (the policy draws ``a = wrap(mean_s +
    std·ε)``; ``space.wrap(mean_s)`` is the mean's point on the action space), ``std =
    w·exp(ℓ)``.
    """
    params = np.asarray(params, dtype=float)
    x = policy_inputs(problem, config)
    expected = num_parameters(x.shape[1], config.hidden_sizes)
    if params.shape != (expected,):
        raise ValueError(
            f"params must be a flat vector of shape ({expected},) for hidden sizes "
            f"{config.hidden_sizes} and {x.shape[1]} inputs; got {params.shape}"
        )
    c, w = action_scale(problem.action_space)
    f = mlp_forward(params, x, config.hidden_sizes, _numpy_activation(config))
    return c + w * f, float(w * np.exp(params[-1]))


def gaussian_policy_transition(problem: Problem, params, *, simulator, rng, config=None,
                               num_samples=None) -> np.ndarray:  # fmt: skip
    """Monte Carlo ``T_π[s, s']`` of the Gaussian policy ``θ = params``, shape (S, S).

    ``num_samples`` per state (default ``config.policy_samples``) from ``rng``, a
    ``numpy.random.Generator``.
    """
    config = TRPOConfig() if config is None else config
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy Generator; got {type(rng).__name__}")
    n = config.policy_samples if num_samples is None else num_samples
    if not (_is_int(n) and n >= 1):
        raise ValueError(f"num_samples must be a positive integer; got {n!r}")
    means, std = policy_means(problem, params, config)
    return estimate_rows(simulator, problem.action_space, means, std, n, rng)


def trpo_policy_value(problem: Problem, reward, params, *, simulator=None, rng=None,
                      config=None, transition=None, num_samples=None) -> np.ndarray:  # fmt: skip
    """``V^π = (I − γ T_π)⁻¹ R`` of the Gaussian policy under ``reward``, shape (S,).

    The ILE of a TRPO learner evaluates its policy under the *true* reward this way.

    Parameters
    ----------
    problem : Problem
    reward : array (S,)
    params : array (P,) or TRPOPolicyState
        Flat policy parameters, or a solver state (whose ``policy_transition`` is used
        unless a ``simulator`` is given).
    simulator, rng, config, num_samples
        Estimate ``T_π`` afresh by Monte Carlo (:func:`gaussian_policy_transition`).
    transition : array (S, S), optional
        A given ``T_π``.

    Examples
    --------
    >>> import numpy as np
    >>> from birl.models import ActionSpace, Problem
    >>> T = np.zeros((2, 1, 2)); T[:, 0, 1] = 1.0
    >>> p = Problem.continuous(T, action_space=ActionSpace.angle(), means=[0.0])
    >>> stay = np.array([[0.0, 1.0], [0.0, 1.0]])
    >>> trpo_policy_value(p, [0.0, 1.0], None, transition=stay).round(3).tolist()
    [9.0, 10.0]
    """
    S = problem.num_states
    reward = np.asarray(reward, dtype=float)
    if reward.shape != (S,):
        raise ValueError(f"reward must have shape (S,) = ({S},); got {reward.shape}")
    if isinstance(params, TRPOPolicyState):
        if transition is None and simulator is None:
            transition = params.policy_transition
        params = params.params
    if transition is None:
        if simulator is None or rng is None:
            raise ValueError(
                "trpo_policy_value needs T_π: pass transition=, a TRPOPolicyState, or "
                "simulator= and rng= to estimate it"
            )
        transition = gaussian_policy_transition(
            problem, params, simulator=simulator, rng=rng, config=config, num_samples=num_samples
        )
    t = np.asarray(transition, dtype=float)
    if t.shape != (S, S):
        raise ValueError(f"transition must have shape (S, S) = ({S}, {S}); got {t.shape}")
    # the Gaussian policy as the one candidate of an (S, 1, S) MDP: V = (I − γ T_π)⁻¹ R
    return policy_values(t[:, None, :], problem.gamma, reward, np.zeros(S, np.int64))
