"""The online Monte Carlo transition model of a continuous-action problem (thesis Alg. 7/8).

For each state ``s`` and candidate ``Δ_k = N(μ_k, σ²)`` it samples actions from ``Δ_k``, steps
the domain's simulator and counts next states:

    T̂[s, k, s'] = #{samples landing in s'} / n.

The estimate is unbiased with standard error ``sqrt(T(1 − T) / n)`` per entry, so its error
shrinks like ``1/√n``. Candidates are added as they are proposed (a random walk, TRPO's
policy means) and cached by their mean, so a candidate seen twice is sampled once; more
samples can be added to every cached candidate later (:meth:`refine`).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from birl._validate import check_int
from birl.models.problem import ActionSpace, Problem

__all__ = ["MonteCarloTransitionModel", "Simulator"]

#: ``simulator(states, actions, rng) -> next_states``: vectorised over ``M`` samples; states
#: and next states are int arrays of shape (M,), actions a float array of shape (M,) already
#: mapped onto the action space (wrapped or clipped).
Simulator = Callable[[np.ndarray, np.ndarray, np.random.Generator], np.ndarray]


def _count(name: str, value) -> int:
    return check_int(name, value, 1)


class MonteCarloTransitionModel:
    """Counts of simulated transitions for a growing set of candidate distributions.

    Parameters
    ----------
    simulator
        See :data:`Simulator`.
    num_states
        ``S``.
    action_space
        The scalar action's interval.
    sigma
        Standard deviation of every candidate.
    samples_per_candidate
        Samples per ``(s, k)`` drawn when a candidate is added.
    rng
        The numpy generator all sampling draws from.

    Examples
    --------
    >>> sim = lambda s, a, rng: (s + (np.cos(a) > 0)) % 3
    >>> model = MonteCarloTransitionModel(sim, 3, ActionSpace.angle(), 0.1,
    ...                                   rng=np.random.default_rng(0))
    >>> model.add([0.0, np.pi]).tolist()
    [0, 1]
    >>> model.transition()[0, 0].round(2).tolist()
    [0.0, 1.0, 0.0]
    """

    def __init__(
        self,
        simulator: Simulator,
        num_states: int,
        action_space: ActionSpace,
        sigma: float,
        *,
        samples_per_candidate: int = 200,
        rng: np.random.Generator,
    ):
        if not isinstance(action_space, ActionSpace):
            raise TypeError(f"action_space must be an ActionSpace; got {type(action_space)}")
        num_states = _count("num_states", num_states)
        sigma = action_space.check_sigma(sigma)
        samples_per_candidate = _count("samples_per_candidate", samples_per_candidate)
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy Generator; got {type(rng)}")
        self.simulator = simulator
        self.num_states = int(num_states)
        self.action_space = action_space
        self.sigma = float(sigma)
        self.samples_per_candidate = int(samples_per_candidate)
        self.rng = rng
        self._means: list[float] = []
        self._index: dict[float, int] = {}
        self._counts = np.zeros((self.num_states, 0, self.num_states))

    def __array__(self, dtype=None, copy=None):
        # np.asarray(model): the model was passed where a transition array is expected, as in
        # Problem.continuous(model, ...); name the mistake instead of a dtype or shape error
        raise TypeError(
            "a MonteCarloTransitionModel is not a transition array: pass `model.problem()`, "
            "not the model, where a Problem is expected (the lifted MDP over its candidates), "
            "or `model.transition()` for the (S, K, S) array T"
        )

    @property
    def means(self) -> np.ndarray:
        return np.asarray(self._means, dtype=float)

    @property
    def num_candidates(self) -> int:
        return len(self._means)

    @property
    def counts(self) -> np.ndarray:
        """Raw counts, shape (S, K, S)."""
        return self._counts

    def _key(self, mean: float) -> float:
        return round(float(self.action_space.wrap(np.float64(mean))), 9)

    def _simulate(self, cols: np.ndarray, n: int) -> np.ndarray:
        """``n`` fresh samples for every state and the candidates ``cols``: counts (S, c, S)."""
        S, c = self.num_states, len(cols)
        states = np.repeat(np.arange(S), c * n)
        mu = np.tile(np.repeat(self.means[cols], n), S)
        actions = self.action_space.sample(self.rng, mu, self.sigma)
        nxt = np.asarray(self.simulator(states, actions, self.rng))
        if nxt.shape != states.shape:
            raise ValueError(
                f"simulator returned shape {nxt.shape}; expected one next state per sample "
                f"{states.shape}"
            )
        if np.any((nxt < 0) | (nxt >= S)):
            raise ValueError(
                f"simulator returned next states outside [0, {S}): min {nxt.min()}, max {nxt.max()}"
            )
        flat = (states * c + np.tile(np.repeat(np.arange(c), n), S)) * S + nxt
        return np.bincount(flat, minlength=S * c * S).reshape(S, c, S).astype(float)

    def add(self, means) -> np.ndarray:
        """Add candidates (cached by mean) and return their indices, shape like ``means``."""
        means = np.atleast_1d(np.asarray(means, dtype=float))
        if np.any(~np.isfinite(means)):
            raise ValueError(f"candidate means must be finite; got {means}")
        out = np.empty(means.shape, dtype=np.int64)
        new = []
        for i, m in enumerate(means.ravel()):
            key = self._key(m)
            if key not in self._index:
                self._index[key] = len(self._means)
                self._means.append(key)
                new.append(self._index[key])
            out.flat[i] = self._index[key]
        if new:
            cols = np.asarray(new)
            fresh = self._simulate(cols, self.samples_per_candidate)
            self._counts = np.concatenate([self._counts, fresh], axis=1)
        return out

    def refine(self, num_samples: int) -> None:
        """Draw ``num_samples`` more samples for every cached ``(s, k)``."""
        if self.num_candidates and num_samples > 0:
            self._counts += self._simulate(np.arange(self.num_candidates), int(num_samples))

    def transition(self, indices=None) -> np.ndarray:
        """The estimate ``T̂`` of shape (S, K, S) (or of the candidates ``indices``)."""
        c = self._counts if indices is None else self._counts[:, np.asarray(indices)]
        return c / c.sum(-1, keepdims=True)

    def problem(self, gamma: float = 0.9, *, features=None, info=None) -> Problem:
        """The lifted MDP over every cached candidate."""
        if not self.num_candidates:
            raise ValueError("no candidates yet; call add(means) first")
        return Problem.continuous(
            self.transition(),
            action_space=self.action_space,
            means=self.means,
            sigma=self.sigma,
            gamma=gamma,
            features=features,
            info=info,
        )
