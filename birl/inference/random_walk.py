"""Random-walk action-distribution spaces (thesis Alg. 6).

Per state, a simple random walk over candidate means on a lattice of step ``h`` over the
action interval, started at the mean of ``π(s)``, collects the distinct means it visits. It
stops after ``n`` steps or as soon as the number of distinct sites reaches the expected
range of an ``n``-step walk. For a 1-D simple random walk the expected number of distinct
sites visited is ``⟨R_n⟩ ≈ sqrt(8 n / π)`` (Feller); on a 2-D lattice it is ``π n / log n``
(Dvoretzky–Erdős). The thesis prints the 2-D criterion as ``π / log n``; we use the standard
expected-range formulas. Actions here are scalar, so the 1-D formula applies.

A 1-D walk visits a contiguous run of lattice sites, so the visited set is the interval
``[min, max]`` of the partial sums; on a circle the sites wrap around.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from birl.models.problem import ActionSpace

__all__ = ["expected_range", "random_walk_candidates"]


def expected_range(n: int, dim: int = 1) -> float:
    """Expected number of distinct sites visited by an ``n``-step simple random walk."""
    if n < 1:
        raise ValueError(f"n must be >= 1; got {n}")
    if dim == 1:
        return math.sqrt(8.0 * n / math.pi)
    if dim == 2:
        return math.pi * n / math.log(n) if n > 1 else 1.0
    raise ValueError(f"dim must be 1 or 2; got {dim}")


def random_walk_candidates(rng_key, start, action_space: ActionSpace, *, step: float, n: int):
    """Candidate means visited by a random walk from ``start`` (one walk per entry).

    Parameters
    ----------
    rng_key
        JAX PRNG key.
    start : array (M,)
        Start means (e.g. ``π(s)`` for every state).
    step
        Lattice step ``h`` of the walk.
    n
        Maximum number of steps.

    Returns
    -------
    means : (M, n + 1) array
        Distinct visited means, padded by repeating the start mean.
    mask : (M, n + 1) bool
        Which entries of ``means`` are real (distinct) sites.
    """
    if not step > 0:
        raise ValueError(f"step must be positive; got {step}")
    if int(n) < 1:
        raise ValueError(f"n must be >= 1; got {n}")
    n = int(n)
    start = jnp.atleast_1d(jnp.asarray(start))
    m = start.shape[0]
    target = math.ceil(expected_range(n))
    steps = jnp.where(jax.random.bernoulli(rng_key, 0.5, (m, n)), 1, -1)
    pos = jnp.concatenate([jnp.zeros((m, 1), jnp.int32), jnp.cumsum(steps, axis=1)], axis=1)
    lo = jax.lax.cummin(pos, axis=1)
    hi = jax.lax.cummax(pos, axis=1)
    distinct = hi - lo + 1
    if not action_space.circular:
        # Sites must stay inside the interval: clip the walk's reach.
        max_up = jnp.floor((action_space.high - start) / step).astype(jnp.int32)
        max_down = jnp.floor((start - action_space.low) / step).astype(jnp.int32)
        lo = jnp.maximum(lo, -max_down[:, None])
        hi = jnp.minimum(hi, max_up[:, None])
        distinct = hi - lo + 1
    else:
        sites = max(1, int(round(action_space.width / step)))
        distinct = jnp.minimum(distinct, sites)
    # First time the range reaches the target, else the last step.
    reached = distinct >= target
    stop = jnp.where(reached.any(axis=1), jnp.argmax(reached, axis=1), n)
    lo_s = jnp.take_along_axis(lo, stop[:, None], axis=1)
    hi_s = jnp.take_along_axis(hi, stop[:, None], axis=1)
    offsets = lo_s + jnp.arange(n + 1)[None, :]
    mask = offsets <= hi_s
    if action_space.circular:
        sites = max(1, int(round(action_space.width / step)))
        mask &= jnp.arange(n + 1)[None, :] < sites
    means = start[:, None] + step * jnp.where(mask, offsets, 0)
    means = action_space.wrap(means) if action_space.circular else means
    return means, mask
