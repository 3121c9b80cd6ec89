"""Grid geometry shared by both Object-World variants.

Cells of an ``n × n`` grid are indexed row-major from the bottom-left corner:

    s = y · n + x,    x = s mod n,    y = s div n,    0 ≤ x, y < n.

Objects are stored in a numpy structured array of :data:`OBJECT_DTYPE` with fields ``x``,
``y`` (the cell), ``outer`` and ``inner`` (colours; colours are numbered from 1, and
``inner = 0`` means "no inner colour", as in the thesis variant).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from birl.models.host_mdp import sparse_policy_iteration

__all__ = [
    "METRICS",
    "OBJECT_DTYPE",
    "cell_coords",
    "check_objects",
    "clamp_step",
    "make_objects",
    "nearest_distance",
    "rng_from_key",
    "solve_policy",
]

#: Structured dtype of an object list: cell ``(x, y)``, outer and inner colour.
OBJECT_DTYPE = np.dtype(
    [("x", np.int64), ("y", np.int64), ("outer", np.int64), ("inner", np.int64)]
)

#: Distance metrics between cell centres.
METRICS = ("euclidean", "manhattan", "chebyshev")


def cell_coords(n: int) -> np.ndarray:
    """``(x, y)`` of every cell, shape (n², 2), row ``s`` for state ``s = y·n + x``."""
    s = np.arange(n * n)
    return np.stack([s % n, s // n], axis=1)


def clamp_step(n: int, states, dx, dy) -> np.ndarray:
    """Next cells after displacements ``(dx, dy)``, clamped to the grid coordinate-wise.

    ``x' = clip(x + dx, 0, n−1)``, ``y' = clip(y + dy, 0, n−1)``; broadcasts ``states``
    against ``dx`` and ``dy``.
    """
    states = np.asarray(states)
    # np.minimum/np.maximum rather than np.clip: the same result, without np.clip's per-call
    # overhead (this runs once per simulator step on small batches)
    x = np.minimum(np.maximum(states % n + dx, 0), n - 1)
    y = np.minimum(np.maximum(states // n + dy, 0), n - 1)
    return (y * n + x).astype(np.int64)


def make_objects(rows) -> np.ndarray:
    """An object list from rows ``(x, y, outer)`` or ``(x, y, outer, inner)``.

    Parameters
    ----------
    rows
        A sequence of 3- or 4-tuples of integers, or an array of :data:`OBJECT_DTYPE`
        (returned as a copy).

    Returns
    -------
    numpy.ndarray of OBJECT_DTYPE, shape (M,)

    Examples
    --------
    >>> make_objects([(1, 1, 1), (3, 1, 2)])["outer"].tolist()
    [1, 2]
    """
    if isinstance(rows, np.ndarray) and rows.dtype == OBJECT_DTYPE:
        return rows.reshape(-1).copy()
    if not isinstance(rows, Sequence | np.ndarray):
        raise TypeError(
            f"objects must be a sequence of (x, y, outer[, inner]) rows or an array of "
            f"OBJECT_DTYPE; got {type(rows).__name__}"
        )
    out = np.zeros(len(rows), dtype=OBJECT_DTYPE)
    for i, row in enumerate(rows):
        row = tuple(int(v) for v in row)
        if len(row) not in (3, 4):
            raise ValueError(
                f"object {i} must be (x, y, outer) or (x, y, outer, inner); got {len(row)} values"
            )
        out[i] = row if len(row) == 4 else (*row, 0)
    return out


def check_objects(objects: np.ndarray, n: int, *, max_colour: int | None = None) -> None:
    """Raise ``ValueError`` unless the objects lie on distinct cells of the grid.

    Outer colours must be ``≥ 1`` (and ``≤ max_colour`` if given), inner colours ``≥ 0``
    (and ``≤ max_colour``).
    """
    for field in ("x", "y"):
        bad = (objects[field] < 0) | (objects[field] >= n)
        if np.any(bad):
            i = int(np.argmax(bad))
            raise ValueError(
                f"object {i} has {field} = {objects[field][i]}; expected an integer in [0, {n})"
            )
    cells = objects["y"] * n + objects["x"]
    uniq, counts = np.unique(cells, return_counts=True)
    if np.any(counts > 1):
        c = int(uniq[np.argmax(counts > 1)])
        raise ValueError(
            f"two objects share cell (x, y) = ({c % n}, {c // n}); expected distinct cells"
        )
    if np.any(objects["outer"] < 1):
        i = int(np.argmax(objects["outer"] < 1))
        raise ValueError(f"object {i} has outer colour {objects['outer'][i]}; expected >= 1")
    if np.any(objects["inner"] < 0):
        i = int(np.argmax(objects["inner"] < 0))
        raise ValueError(f"object {i} has inner colour {objects['inner'][i]}; expected >= 0")
    if max_colour is not None:
        for field in ("outer", "inner"):
            bad = objects[field] > max_colour
            if np.any(bad):
                i = int(np.argmax(bad))
                raise ValueError(
                    f"object {i} has {field} colour {objects[field][i]}; expected a colour in "
                    f"1..{max_colour}"
                )


def nearest_distance(
    n: int,
    objects: np.ndarray,
    colours,
    *,
    field: str = "outer",
    metric: str = "euclidean",
    absent: float = math.inf,
) -> np.ndarray:
    """Distance from every cell to the nearest object of each colour.

    ``D[s, j] = min { d(cell s, cell o) : o an object with o[field] = colours[j] }``, or
    ``absent`` when no object has that colour, with ``d`` the ``metric`` between cell
    centres: Euclidean ``√(Δx² + Δy²)``, Manhattan ``|Δx| + |Δy|`` or Chebyshev
    ``max(|Δx|, |Δy|)``.

    Returns
    -------
    numpy.ndarray, shape (n², len(colours))
    """
    if metric not in METRICS:
        raise ValueError(f"metric must be one of {METRICS}; got {metric!r}")
    colours = np.atleast_1d(np.asarray(colours, dtype=np.int64))
    xy = cell_coords(n).astype(float)
    obj = np.stack([objects["x"], objects["y"]], axis=1).astype(float)
    diff = np.abs(xy[:, None, :] - obj[None, :, :])  # (S, M, 2)
    if metric == "euclidean":
        dist = np.sqrt((diff**2).sum(-1))
    elif metric == "manhattan":
        dist = diff.sum(-1)
    else:
        dist = diff.max(-1)
    out = np.full((n * n, colours.size), float(absent))
    for j, c in enumerate(colours):
        mask = objects[field] == c
        if np.any(mask):
            out[:, j] = dist[:, mask].min(axis=1)
    return out


def rng_from_key(rng_key) -> np.random.Generator:
    """A numpy generator seeded from a JAX PRNG key (typed or raw ``uint32[2]``).

    The seed is 128 bits drawn from the key (``jax.random.bits``), so the same key gives
    the same stream and different keys independent ones.
    """
    if isinstance(rng_key, np.random.Generator | int | np.integer):
        raise TypeError(
            f"rng_key must be a JAX PRNG key such as jax.random.key(0); got "
            f"{type(rng_key).__name__}"
        )
    try:
        bits = jax.random.bits(rng_key, (4,), dtype=jnp.uint32)
    except (TypeError, ValueError) as err:
        raise TypeError(
            f"rng_key must be a JAX PRNG key such as jax.random.key(0); got {rng_key!r}"
        ) from err
    return np.random.default_rng(np.asarray(bits).astype(np.uint64).tolist())


def solve_policy(
    transition: np.ndarray,
    reward: np.ndarray,
    gamma: float,
    *,
    tol: float = 1e-10,
    eval_tol: float = 1e-12,
):
    """Policy iteration in float64 numpy: the domain's ground-truth expert.

    :func:`birl.models.host_mdp.sparse_policy_iteration`: evaluation by sweeps over the
    sparse successor lists to within ``eval_tol·(1 + max|R|/(1 − γ))`` of ``V^π`` (no dense
    solve), a state switching only when its advantage exceeds ``tol·(1 + max|V|)``, from the
    greedy policy of value-iteration sweeps: the same fixed point as
    :func:`birl.models.policy_iteration`, without the compilation cost of a JAX loop.

    Parameters
    ----------
    transition : array, shape (S, K, S)
    reward : array, shape (S,)
    gamma : float in [0, 1)

    Returns
    -------
    policy : numpy.ndarray of int64, shape (S,)
    value : numpy.ndarray, shape (S,), ``V^π``
    q : numpy.ndarray, shape (S, K)
    """
    out = sparse_policy_iteration(transition, gamma, reward, tol=tol, eval_tol=eval_tol)
    return out.policy, out.value, out.q
