"""The thesis's own pipeline for a trial: the lifted MDP estimated online from the simulator.

``birl-mc`` does not read a world's exact transition tensor. It builds the lifted MDP the way
the thesis does (Alg. 6–8):

1. **Candidates.** The regular grid of ``K`` candidate means (the default candidate set), and
   the action-distribution spaces of random walks (Alg. 6,
   :func:`birl.inference.random_walk_candidates`) started at every demonstrated action: a walk
   of at most ``walk_steps`` steps on the lattice of step ``2π / (walk_refinement · K)``,
   stopped when it has visited the expected range of its length. A walk starts at the lattice
   site nearest the demonstrated action, so walks from nearby actions share sites and the union
   stays at most ``walk_refinement · K`` candidates.
2. **Transitions.** Every candidate's row ``T̂[s, k, ·]`` is counted from
   ``samples_per_candidate`` simulator steps per state
   (:class:`birl.models.MonteCarloTransitionModel`, Alg. 7/8).
3. **Chains** run on that estimated MDP (:func:`birl.experiments.run_until_converged` through
   the ``birl-converged`` kernel settings).

The package's lifted MDP has one candidate list shared by all states, so the walk candidates
found at demonstrated states are offered in every state (a superset of the per-state spaces of
Alg. 6). The learned reward is scored, as for every method, on the world's exact MDP.
"""

from __future__ import annotations

import math

import jax
import numpy as np

from birl._validate import check_int
from birl.inference.random_walk import random_walk_candidates
from birl.models import Demonstrations, MonteCarloTransitionModel, Problem

__all__ = ["monte_carlo_problem", "walk_candidate_means"]


def _generator(rng_key) -> np.random.Generator:
    """A numpy generator seeded by a JAX key (the same key, the same stream)."""
    data = np.asarray(jax.random.key_data(rng_key) if _is_typed(rng_key) else rng_key)
    return np.random.default_rng(data.astype(np.uint32).ravel().tolist())


def _is_typed(key) -> bool:
    return jax.dtypes.issubdtype(getattr(key, "dtype", None), jax.dtypes.prng_key)


def walk_candidate_means(
    rng_key, actions, problem: Problem, *, walk_refinement: int, walk_steps: int
) -> np.ndarray:
    """Sorted distinct lattice means visited by random walks from ``actions`` (Alg. 6).

    Parameters
    ----------
    rng_key
        JAX key of the walks.
    actions : array (M,)
        Demonstrated actions (the walks' starts, snapped to the lattice).
    problem
        A continuous-action problem; its ``K`` grid candidates set the lattice step
        ``h = width / (walk_refinement · K)``.
    walk_refinement, walk_steps
        Lattice refinement of the grid and the walks' largest number of steps.

    Examples
    --------
    >>> from birl.models import ActionSpace
    >>> T = np.full((1, 4, 1), 1.0)
    >>> p = Problem.continuous(T, action_space=ActionSpace.angle(),
    ...                        means=ActionSpace.angle().grid(4), sigma=0.1)
    >>> m = walk_candidate_means(jax.random.key(0), np.array([0.01]), p,
    ...                          walk_refinement=2, walk_steps=4)
    >>> sites = np.round(m / (np.pi / 4)).astype(int)   # on the lattice of step π/4
    >>> bool(np.allclose(m, sites * np.pi / 4)), bool(np.all(np.diff(sites) > 0))
    (True, True)
    """
    space = problem.action_space
    if space is None:
        raise ValueError("walk candidates need a continuous-action problem (Problem.continuous)")
    walk_refinement = check_int("walk_refinement", walk_refinement)
    walk_steps = check_int("walk_steps", walk_steps)
    k = problem.num_actions
    sites = walk_refinement * k
    step = space.width / sites
    actions = np.asarray(actions, dtype=np.float64).ravel()
    start_idx = np.round((actions - space.low) / step).astype(np.int64)
    if space.circular:
        start_idx %= sites
    else:
        start_idx = np.clip(start_idx, 0, sites)
    starts = space.low + step * start_idx
    means, mask = random_walk_candidates(rng_key, starts, space, step=step, n=walk_steps)
    visited = np.asarray(means, dtype=np.float64)[np.asarray(mask)]
    idx = np.round((visited - space.low) / step).astype(np.int64)
    idx = idx % sites if space.circular else np.clip(idx, 0, sites)
    return space.low + step * np.unique(idx)


def monte_carlo_problem(
    world,
    demos: Demonstrations,
    rng_key,
    *,
    samples_per_candidate: int = 200,
    walk_refinement: int = 2,
    walk_steps: int = 8,
) -> tuple[Problem, dict]:
    """The lifted MDP of ``world`` over grid and random-walk candidates, counted online.

    ``world`` needs ``problem`` (for the grid candidates, ``σ`` and ``γ``) and
    ``simulator(states, actions, rng)``. Returns the estimated problem (no features) and
    diagnostics: ``num_candidates``, ``walk_candidates`` (added beyond the grid) and
    ``simulator_steps``.
    """
    base = world.problem
    if base.action_space is None:
        raise ValueError("birl-mc needs a continuous-action world (a thesis Object-World)")
    k_walk, k_mc = jax.random.split(rng_key)
    model = MonteCarloTransitionModel(
        world.simulator,
        base.num_states,
        base.action_space,
        base.sigma,
        samples_per_candidate=samples_per_candidate,
        rng=_generator(k_mc),
    )
    grid = np.asarray(base.means, dtype=np.float64)
    model.add(grid)
    walk = walk_candidate_means(
        k_walk,
        np.asarray(demos.actions),
        base,
        walk_refinement=walk_refinement,
        walk_steps=walk_steps,
    )
    # the grid means may be float32: drop the walk sites that are grid candidates already
    gap = np.abs(walk[:, None] - grid[None, :])
    if base.action_space.circular:
        gap = np.minimum(gap, base.action_space.width - gap)
    walk = walk[~np.any(gap < 1e-5, axis=1)]
    before = model.num_candidates
    if walk.size:
        model.add(walk)
    problem = model.problem(gamma=base.gamma)
    info = {
        "num_candidates": int(model.num_candidates),
        "walk_candidates": int(model.num_candidates - before),
        "simulator_steps": int(model.num_candidates * base.num_states * samples_per_candidate),
        "walk_step": float(base.action_space.width / (walk_refinement * grid.size)),
        "expected_walk_range": float(math.sqrt(8.0 * walk_steps / math.pi)),
    }
    return problem, info
