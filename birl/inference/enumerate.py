"""The exact lattice posterior by enumeration — the oracle for PolicyWalk on small problems.

PolicyWalk's stationary distribution (exact solver) is the BIRL posterior restricted to the
lattice ``δ·ℤ^S`` inside the prior's box. For a handful of states the lattice can be listed
and every point scored with the model's own log density, which gives the posterior exactly:

    P(R = δk | D) ∝ exp(log p(δk) + log p(D | δk)),   k ∈ {−m, …, m}^S,  m = r_max / δ.
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from numpyro.infer.util import log_density

from birl.models.mdp import optimal_q

__all__ = ["LatticePosterior", "enumerate_posterior"]


class LatticePosterior(NamedTuple):
    """Every lattice point with its posterior probability."""

    rewards: np.ndarray
    """(P, S) lattice points ``δ·k``."""
    probs: np.ndarray
    """(P,) posterior probabilities (sum to 1)."""
    values: np.ndarray
    """(m,) the per-state lattice values ``δ·(−m..m)``."""

    def marginals(self) -> np.ndarray:
        """(S, m) per-state marginal probabilities over :attr:`values`."""
        idx = np.abs(self.rewards[..., None] - self.values).argmin(-1)
        out = np.zeros((self.rewards.shape[1], len(self.values)))
        for s in range(self.rewards.shape[1]):
            np.add.at(out[s], idx[:, s], self.probs)
        return out

    def mean(self) -> np.ndarray:
        return self.probs @ self.rewards


def enumerate_posterior(
    model, problem, demos, *, step_size: float, r_max: float, max_points: int = 200_000, **kwargs
) -> LatticePosterior:
    """Score every lattice point of ``[-r_max, r_max]^S`` with ``model``'s log density.

    ``kwargs`` are the model's keyword arguments (``prior``, ``alpha``, …); ``Q*`` of every
    point comes from policy iteration from scratch. A ``step_size`` that does not divide
    ``r_max`` (an adapted PolicyWalk step) gives the lattice ``δ·{−m..m}``, ``m = ⌊r_max/δ⌋``.
    """
    m = int(np.floor(r_max / step_size + 1e-6))
    values = step_size * np.arange(-m, m + 1)
    n_points = len(values) ** problem.num_states
    if n_points > max_points:
        raise ValueError(
            f"{n_points} lattice points for S = {problem.num_states}: too many to enumerate "
            f"(max_points = {max_points})"
        )
    grid = np.array(list(itertools.product(values, repeat=problem.num_states)))
    kwargs = {"r_max": r_max, **kwargs}

    def score(r):
        q = optimal_q(problem, r)
        return log_density(model, (problem, demos), {**kwargs, "q_values": q}, {"reward": r})[0]

    lp = np.asarray(jax.jit(jax.vmap(score))(jnp.asarray(grid, problem.transition.dtype)))
    lp = lp - lp.max()
    probs = np.exp(lp)
    return LatticePosterior(grid, probs / probs.sum(), values)
