"""Expert demonstrations: state–action pairs, grouped in trajectories."""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from birl.models.problem import Problem

__all__ = ["Demonstrations"]


def _numeric(name: str, value, what: str) -> np.ndarray:
    """``np.asarray(value)`` if it holds numbers (bool, int, float), else a ``TypeError``."""
    a = np.asarray(value)
    if a.dtype.kind == "O":  # a list mixing numbers and None, say
        try:
            a = a.astype(float)
        except (TypeError, ValueError):
            pass
    ok = "iuf" if name == "states" else "biuf"
    if a.dtype.kind not in ok:
        raise TypeError(f"{name} must be an array of {what}; got dtype {a.dtype}")
    return a


@dataclass(frozen=True, eq=False)
class Demonstrations:
    """Demonstrated ``(state, action)`` pairs.

    Parameters
    ----------
    states : array of int, shape (N, L) or (M,)
        ``N`` trajectories of length ``L`` (or ``M`` loose pairs).
    actions : array, same shape as ``states``
        Integer action indices for a discrete problem; real actions (an angle, an
        acceleration) for a continuous one.

    Both must be numeric arrays (``TypeError`` naming the array otherwise, e.g. for strings);
    states integer-valued. The pairs are checked against a :class:`Problem` by
    :meth:`validate` (the model calls it): states in ``[0, S)``, discrete actions in
    ``[0, A)``, continuous actions finite and inside the action space's bounds.

    Examples
    --------
    >>> d = Demonstrations(states=np.array([[0, 1, 1]]), actions=np.array([[1, 0, 0]]))
    >>> d.shape, d.num_pairs
    ((1, 3), 3)
    >>> Demonstrations(states=np.array(["0", "1"]), actions=np.array([0, 1]))
    Traceback (most recent call last):
    ...
    TypeError: states must be an array of integers; got dtype <U1
    """

    states: np.ndarray
    actions: np.ndarray

    def __post_init__(self):
        s = _numeric("states", self.states, "integers")
        a = _numeric("actions", self.actions, "numbers")
        if s.shape != a.shape:
            raise ValueError(
                f"states and actions must have the same shape; got states {s.shape} and "
                f"actions {a.shape}"
            )
        if s.ndim not in (1, 2) or s.size == 0:
            raise ValueError(
                f"demonstrations must be non-empty arrays of shape (N, L) or (M,); got {s.shape}"
            )
        if not np.issubdtype(s.dtype, np.integer):
            if not np.all(np.isfinite(s)) or np.any(s != np.round(s)):
                raise ValueError(f"states must be integers; got dtype {s.dtype}")
            if np.any(np.abs(s) > 2**62):
                raise ValueError(f"states must be integers in the int64 range; got max {s.max()}")
            s = s.astype(np.int64)
        object.__setattr__(self, "states", s)
        object.__setattr__(self, "actions", a)

    @property
    def num_pairs(self) -> int:
        return int(self.states.size)

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self.states.shape)

    def pairs(self) -> tuple[np.ndarray, np.ndarray]:
        """Flattened ``(states, actions)``, each of shape (N·L,)."""
        return self.states.reshape(-1), self.actions.reshape(-1)

    def validate(self, problem: Problem) -> None:
        """Raise ``ValueError`` if a pair does not fit ``problem``."""
        s, a = self.pairs()
        bad = (s < 0) | (s >= problem.num_states)
        if np.any(bad):
            i = int(np.argmax(bad))
            raise ValueError(
                f"demonstration state out of range at pair {i}: got {s[i]}, expected an "
                f"integer in [0, {problem.num_states})"
            )
        if problem.is_continuous:
            a = np.asarray(a, dtype=float)
            if np.any(~np.isfinite(a)):
                i = int(np.argmax(~np.isfinite(a)))
                raise ValueError(f"demonstration action at pair {i} is {a[i]}; expected a number")
            sp = problem.action_space
            out = (a < sp.low) | (a > sp.high if not sp.circular else a >= sp.high)
            if np.any(out):
                i = int(np.argmax(out))
                right = ")" if sp.circular else "]"
                raise ValueError(
                    f"demonstration action outside the action space at pair {i}: got {a[i]}, "
                    f"expected a value in [{sp.low}, {sp.high}{right}"
                )
        else:
            if not np.issubdtype(np.asarray(a).dtype, np.integer):
                af = np.asarray(a, dtype=float)
                if np.any(~np.isfinite(af)) or np.any(af != np.round(af)):
                    raise ValueError(
                        "a discrete problem needs integer action indices; got actions of dtype "
                        f"{np.asarray(a).dtype}"
                    )
            a = np.asarray(a).astype(np.int64)
            bad = (a < 0) | (a >= problem.num_actions)
            if np.any(bad):
                i = int(np.argmax(bad))
                raise ValueError(
                    f"demonstration action out of range at pair {i}: got {a[i]}, expected an "
                    f"integer in [0, {problem.num_actions})"
                )

    def log_emission(self, problem: Problem):
        """``log φ_σ(a_i − μ_k)`` of shape (N·L, K): how each candidate explains each action.

        For a discrete problem it is ``0`` where ``k = a_i`` and ``-inf`` elsewhere, so the
        continuous and discrete likelihoods are the same expression.
        Computed in numpy: inside a compiled chain it is a constant, not recomputed per step.
        """
        _, a = self.pairs()
        if problem.is_continuous:
            a = np.asarray(a, dtype=float)
            means = np.asarray(problem.means, dtype=float)
            out = problem.action_space.log_density(a[:, None], means[None, :], problem.sigma)
            with np.errstate(over="ignore"):  # below float32's range: −inf, caught below
                out = out.astype(np.float32 if problem.transition.dtype == jnp.float32 else float)
            dead = ~np.any(np.isfinite(out), axis=1)
            if np.any(dead):  # every candidate gives it density 0: the likelihood is −inf
                i = int(np.argmax(dead))
                raise ValueError(
                    f"demonstration action {a[i]} at pair {i} has density 0 (log −inf in "
                    f"{out.dtype}) under every candidate N(mean, sigma={problem.sigma:g}²); "
                    "the likelihood would be −inf for every reward. Use a larger sigma or "
                    "candidates nearer the demonstrated actions"
                )
            return out
        onehot = np.arange(problem.num_actions)[None, :] == np.asarray(a, dtype=np.int64)[:, None]
        return np.where(onehot, 0.0, -np.inf)
