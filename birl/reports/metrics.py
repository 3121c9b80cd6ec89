"""Inverse learning error (ILE) and expected value difference (EVD) (thesis §6.1).

Both metrics compare two policies on the **expert's** MDP, each evaluated under the **true**
reward ``R_E``:

    ILE_p = ‖V^{π*_E} − V^{π_L}‖_p,           EVD = mean_s (V^{π*_E}(s) − V^{π_L}(s)),

where ``π*_E`` is optimal for ``R_E``, ``π_L`` is the learner's policy (optimal for the
learned reward ``R_L``, or given directly), and every value is ``V^π = (I − γ T_π)⁻¹ R_E``.
Evaluating ``V^{π_L}`` under the learned reward instead (as one public implementation does)
measures nothing about the learner's behaviour: it is not done here.

A policy is either deterministic, a candidate index per state of shape (S,), or stochastic,
probabilities over the candidates of shape (S, K) (a TRPO policy projected on the lifted
MDP's candidates), for which ``T_π[s, s'] = Σ_k π(k | s) T[s, k, s']``.

Optimal policies come from :func:`birl.models.policy_iteration` (jit-compiled once per
problem); values are evaluated in float64 with numpy
(:func:`birl.models.host_mdp.policy_values`) so that metrics do not inherit the float32
rounding of the solver.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import numpy as np

from birl._validate import check_int
from birl.models import Problem, policy_iteration
from birl.models.host_mdp import policy_values

__all__ = [
    "Trajectory",
    "evd",
    "ile",
    "ile_of_policy",
    "learning_metrics",
    "optimal_policy",
    "policy_trajectory",
    "policy_value",
]

_ROW_TOL = 1e-4


# --------------------------------------------------------------------------- validation
def _check_problem(problem) -> Problem:
    if not isinstance(problem, Problem):
        raise TypeError(f"problem must be a birl Problem; got {type(problem).__name__}")
    return problem


def _check_reward(problem: Problem, reward, name: str) -> np.ndarray:
    r = np.asarray(reward, dtype=np.float64)
    if r.shape != (problem.num_states,):
        raise ValueError(f"{name} must have shape (S,) = ({problem.num_states},); got {r.shape}")
    if not np.all(np.isfinite(r)):
        raise ValueError(f"{name} contains NaN or infinite entries; expected finite rewards")
    return r


def _checked_policy(problem: Problem, policy) -> np.ndarray:
    """A deterministic policy as (S,) int64, a stochastic one as (S, K) float64 rows scaled
    to sum to 1 (:func:`~birl.models.host_mdp.policy_transition` takes either)."""
    n, k = problem.num_states, problem.num_actions
    pol = np.asarray(policy)
    if pol.shape == (n,):
        if not np.issubdtype(pol.dtype, np.integer):
            if not np.all(np.isfinite(pol)) or np.any(pol != np.round(pol)):
                raise ValueError(
                    f"a deterministic policy must hold integer candidate indices; got dtype "
                    f"{pol.dtype}. Pass probabilities of shape (S, K) = ({n}, {k}) for a "
                    "stochastic policy"
                )
            pol = pol.astype(np.int64)
        else:
            pol = pol.astype(np.int64, copy=False)
        if np.any((pol < 0) | (pol >= k)):
            bad = int(np.argmax((pol < 0) | (pol >= k)))
            raise ValueError(
                f"policy[{bad}] = {pol[bad]} is not a candidate index; expected integers in "
                f"[0, {k})"
            )
        return pol
    if pol.shape == (n, k):
        probs = pol.astype(np.float64)
        if not np.all(np.isfinite(probs)) or np.any(probs < 0):
            raise ValueError("policy probabilities must be finite and non-negative")
        sums = probs.sum(axis=1)
        if np.any(np.abs(sums - 1.0) > _ROW_TOL):
            bad = int(np.argmax(np.abs(sums - 1.0)))
            raise ValueError(
                f"policy probabilities must sum to 1 in every state: row {bad} sums to "
                f"{sums[bad]:.6g}; expected 1 within {_ROW_TOL}"
            )
        return probs / sums[:, None]
    raise ValueError(
        f"policy must have shape (S,) = ({n},) (candidate indices) or (S, K) = ({n}, {k}) "
        f"(probabilities); got {pol.shape}"
    )


# --------------------------------------------------------------------------- policies
@functools.lru_cache(maxsize=8)
def _jitted_policy_iteration(problem: Problem):
    """``policy_iteration`` compiled for one problem (the last few problems are kept)."""
    return jax.jit(functools.partial(policy_iteration, problem))


def optimal_policy(problem: Problem, reward) -> np.ndarray:
    """Greedy optimal policy for ``reward`` by policy iteration, shape (S,) int.

    The policy-iteration program is jit-compiled once per ``problem``; the programs of the
    last 8 problems are cached.
    """
    problem = _check_problem(problem)
    r = _check_reward(problem, reward, "reward")
    solve = _jitted_policy_iteration(problem)
    pol, _, _ = solve(r.astype(problem.transition.dtype))
    return np.asarray(pol, dtype=np.int64)


def policy_value(problem: Problem, reward, policy) -> np.ndarray:
    """Value of ``policy`` under ``reward``: ``V^π = (I − γ T_π)⁻¹ R``, shape (S,), float64.

    Parameters
    ----------
    problem : Problem
        The MDP whose transition tensor ``T`` (S, K, S) and discount ``γ`` are used.
    reward : array_like, shape (S,)
        The reward ``R`` the policy is evaluated under.
    policy : array_like, shape (S,) int or (S, K) float
        Candidate indices (deterministic) or probabilities over the candidates
        (stochastic, ``T_π[s, s'] = Σ_k π(k | s) T[s, k, s']``).

    Examples
    --------
    >>> import numpy as np
    >>> from birl.models import Problem
    >>> T = np.zeros((2, 2, 2)); T[:, 0, 0] = 1.0; T[:, 1, 1] = 1.0
    >>> problem = Problem.from_tabular(T, gamma=0.5)
    >>> policy_value(problem, [0.0, 1.0], [1, 1]).round(6).tolist()
    [1.0, 2.0]
    """
    problem = _check_problem(problem)
    r = _check_reward(problem, reward, "reward")
    return policy_values(problem.transition, problem.gamma, r, _checked_policy(problem, policy))


def _learner_values(problem, true_reward, learned_reward, learned_policy, learned_policy_probs):
    given = [
        name
        for name, v in (
            ("learned_reward", learned_reward),
            ("learned_policy", learned_policy),
            ("learned_policy_probs", learned_policy_probs),
        )
        if v is not None
    ]
    if len(given) != 1:
        raise ValueError(
            "give exactly one of learned_reward, learned_policy, learned_policy_probs; got "
            + (", ".join(given) if given else "none")
        )
    if learned_reward is not None:
        policy = optimal_policy(problem, learned_reward)
    elif learned_policy is not None:
        policy = np.asarray(learned_policy)
        if policy.shape != (problem.num_states,):
            raise ValueError(
                f"learned_policy must have shape (S,) = ({problem.num_states},); got "
                f"{policy.shape}. Pass probabilities as learned_policy_probs="
            )
    else:
        policy = np.asarray(learned_policy_probs, dtype=np.float64)
        if policy.ndim != 2:
            raise ValueError(
                f"learned_policy_probs must have shape (S, K) = ({problem.num_states}, "
                f"{problem.num_actions}); got {policy.shape}"
            )
    v_expert = policy_value(problem, true_reward, optimal_policy(problem, true_reward))
    v_learner = policy_value(problem, true_reward, policy)
    return v_expert, v_learner


def _check_p(p) -> float:
    try:
        q = float(p)
    except (TypeError, ValueError):
        raise TypeError(f"p must be a number >= 1 or numpy.inf; got {p!r}") from None
    if not q >= 1:
        raise ValueError(f"p must be >= 1 (a norm) or numpy.inf; got {p}")
    return q


# --------------------------------------------------------------------------- metrics
def ile(
    problem: Problem,
    true_reward,
    learned_reward=None,
    *,
    p: float = 1,
    learned_policy=None,
    learned_policy_probs=None,
) -> float:
    """Inverse learning error ``ILE_p = ‖V^{π*_E} − V^{π_L}‖_p`` (thesis eq. 6.1).

    Both values are computed under ``true_reward`` on ``problem`` (the expert's MDP):
    ``π*_E`` is optimal for ``true_reward``; ``π_L`` is optimal for ``learned_reward``, or is
    given as ``learned_policy`` (candidate indices) or ``learned_policy_probs``
    (probabilities over candidates, e.g. a TRPO policy). Give exactly one of the three.

    Parameters
    ----------
    problem : Problem
    true_reward, learned_reward : array_like, shape (S,)
    p : float, default 1
        Norm order: 1, 2, ``numpy.inf`` or any real ``p >= 1``.
    learned_policy : array_like, shape (S,) int, optional
    learned_policy_probs : array_like, shape (S, K), optional

    Returns
    -------
    float
        ``ILE_p >= 0``; 0 when the learner's policy is optimal for the true reward.

    References
    ----------
    S. Arora and P. Doshi, "A survey of inverse reinforcement learning", 2021 (ILE).

    Examples
    --------
    >>> import numpy as np
    >>> from birl.models import Problem
    >>> T = np.zeros((2, 2, 2)); T[:, 0, 0] = 1.0; T[:, 1, 1] = 1.0
    >>> problem = Problem.from_tabular(T, gamma=0.5)
    >>> round(ile(problem, [0.0, 1.0], [1.0, 0.0]), 6)   # V* = (1, 2), V_L = (0, 1)
    2.0
    """
    problem = _check_problem(problem)
    q = _check_p(p)
    v_e, v_l = _learner_values(
        problem, true_reward, learned_reward, learned_policy, learned_policy_probs
    )
    return float(np.linalg.norm(v_e - v_l, ord=q))


def ile_of_policy(problem: Problem, true_reward, policy, *, p: float = 1) -> float:
    """ILE of a given policy, deterministic (S,) or stochastic (S, K); see :func:`ile`."""
    pol = np.asarray(policy)
    if pol.ndim == 2:
        return ile(problem, true_reward, p=p, learned_policy_probs=pol)
    return ile(problem, true_reward, p=p, learned_policy=pol)


def evd(
    problem: Problem,
    true_reward,
    learned_reward=None,
    *,
    learned_policy=None,
    learned_policy_probs=None,
) -> float:
    """Expected value difference ``mean_s (V^{π*_E}(s) − V^{π_L}(s))`` under the true reward.

    The start distribution is uniform over the states: Levine's ``valuescore.m`` definition
    (GPIRL, NIPS 2011). The learner is given as in :func:`ile`.

    Examples
    --------
    >>> import numpy as np
    >>> from birl.models import Problem
    >>> T = np.zeros((2, 2, 2)); T[:, 0, 0] = 1.0; T[:, 1, 1] = 1.0
    >>> problem = Problem.from_tabular(T, gamma=0.5)
    >>> round(evd(problem, [0.0, 1.0], [1.0, 0.0]), 6)
    1.0
    """
    problem = _check_problem(problem)
    v_e, v_l = _learner_values(
        problem, true_reward, learned_reward, learned_policy, learned_policy_probs
    )
    return float(np.mean(v_e - v_l))


def learning_metrics(
    problem: Problem,
    true_reward,
    learned_reward=None,
    *,
    learned_policy=None,
    learned_policy_probs=None,
) -> dict[str, float]:
    """``{"ile_p1", "ile_p2", "ile_inf", "evd"}`` of one learner, solving each MDP once.

    The keys match the columns :func:`birl.reports.ile_table` reads.
    """
    problem = _check_problem(problem)
    v_e, v_l = _learner_values(
        problem, true_reward, learned_reward, learned_policy, learned_policy_probs
    )
    d = v_e - v_l
    return {
        "ile_p1": float(np.linalg.norm(d, ord=1)),
        "ile_p2": float(np.linalg.norm(d, ord=2)),
        "ile_inf": float(np.linalg.norm(d, ord=np.inf)),
        "evd": float(np.mean(d)),
    }


# --------------------------------------------------------------------------- trajectories
class Trajectory(NamedTuple):
    """A rollout of a policy."""

    states: np.ndarray
    """(L + 1,) int — visited states, the start first."""
    actions: np.ndarray
    """(L,) — candidate indices, or real actions when a simulator drove the rollout."""


def policy_trajectory(
    problem: Problem,
    reward,
    start: int,
    length: int,
    rng: np.random.Generator,
    simulator=None,
    *,
    policy=None,
) -> Trajectory:
    """Roll out the greedy optimal policy of ``reward`` from ``start`` for ``length`` steps.

    Without ``simulator`` the next state is drawn from ``T[s, π(s), :]``. With a
    ``simulator(states, actions, rng) -> next_states`` (a continuous problem's domain
    simulator) the action is drawn from the chosen candidate ``N(μ_π(s), σ²)`` and the
    simulator steps it.

    Parameters
    ----------
    problem : Problem
    reward : array_like, shape (S,)
        The reward whose optimal policy is followed (e.g. the posterior mean).
    start : int
        The first state.
    length : int
        Number of steps ``L >= 0``.
    rng : numpy.random.Generator
    simulator : callable, optional
    policy : array_like, shape (S,) int, optional
        Follow this policy instead of the optimal one for ``reward``.
    """
    problem = _check_problem(problem)
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator; got {type(rng).__name__}")
    n = problem.num_states
    if not (isinstance(start, int | np.integer) and 0 <= int(start) < n):
        raise ValueError(f"start must be a state index in [0, {n}); got {start!r}")
    check_int("length", length, 0)
    if simulator is not None and not problem.is_continuous:
        raise ValueError(
            "a simulator steps real actions drawn from candidate distributions, but this "
            "problem is discrete; leave simulator=None to sample from the transition tensor"
        )
    pol = optimal_policy(problem, reward) if policy is None else np.asarray(policy, np.int64)
    if pol.shape != (n,):
        raise ValueError(f"policy must have shape (S,) = ({n},); got {pol.shape}")
    t = np.asarray(problem.transition, dtype=np.float64)
    means = None if problem.means is None else np.asarray(problem.means, dtype=np.float64)
    states = np.empty(int(length) + 1, dtype=np.int64)
    actions = np.empty(int(length), dtype=np.float64 if simulator is not None else np.int64)
    states[0] = s = int(start)
    for i in range(int(length)):
        k = int(pol[s])
        if simulator is None:
            row = t[s, k]
            s_next = int(rng.choice(n, p=row / row.sum()))
            actions[i] = k
        else:
            a = problem.action_space.sample(rng, means[k], problem.sigma, size=1)
            s_next = int(np.asarray(simulator(np.array([s]), a, rng)).reshape(-1)[0])
            if not 0 <= s_next < n:
                raise ValueError(
                    f"simulator returned state {s_next}; expected an index in [0, {n})"
                )
            actions[i] = float(a[0])
        states[i + 1] = s = s_next
    return Trajectory(states=states, actions=actions)
