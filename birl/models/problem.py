"""The lifted MDP: states, candidate action distributions, transition tensor.

A :class:`Problem` is a finite MDP whose "actions" are either the discrete actions of a
tabular problem or, for a continuous scalar action, a set of candidate action
distributions ``Δ_k = N(μ_k, σ²)`` (a wrapped normal on a circle). The transition tensor is

    T[s, k, s'] = P(s' | s, a ~ Δ_k)

and the Bellman equations of the lifted MDP are (thesis eq. 4.1)

    Q^π(s, Δ; R) = R(s) + γ Σ_s' T[s, Δ, s'] V^π(s'),    V^π = (I − γ T_π)⁻¹ R.

Rewards are functions of the state only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import logsumexp
from scipy.special import logsumexp as np_logsumexp

from birl._validate import check_int

__all__ = ["ActionSpace", "Problem"]

_ROW_SUM_TOL = 1e-4
_TWO_PI = 2.0 * math.pi
#: Images ``a + m·width`` summed per unit of ``sigma / width`` in the wrapped normal: with
#: ``M = max(3, ceil(7.5 σ / W))`` images on each side the truncated sum integrates to 1 within
#: ``2 Φ(−(M + ½) W / σ) < 1e-12`` over one turn.
_IMAGES_PER_TURN = 7.5


def _number(name: str, value) -> float:
    """``float(value)``, or an error naming the parameter (strings, None, arrays, bools)."""
    if isinstance(value, bool | np.bool_) or isinstance(value, str | bytes):
        raise TypeError(f"{name} must be a number; got {value!r}")
    try:
        return float(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a number; got {value!r}") from None


def _numeric_array(name: str, value, *, allow_bool: bool = False) -> np.ndarray:
    """``value`` as a float array, or an error naming the parameter (strings, objects...)."""
    a = np.asarray(value)
    if a.dtype.kind == "f":
        return a  # float32 stays float32
    if a.dtype.kind in ("iub" if allow_bool else "iu"):
        return a.astype(float)
    if a.dtype.kind == "O":  # e.g. a ragged list or numbers mixed with None
        try:
            return a.astype(float)
        except (TypeError, ValueError):
            pass
    shown = f" ({value!r})" if a.size <= 4 else ""
    raise TypeError(f"{name} must be an array of numbers; got dtype {a.dtype}{shown}")


@dataclass(frozen=True, kw_only=True)
class ActionSpace:
    """A bounded interval ``[low, high]`` of a scalar action.

    Parameters
    ----------
    low, high
        The bounds, ``low < high``.
    circular
        If true the interval wraps around (an angle on ``[0, 2π)``); actions are taken modulo
        ``high - low`` and candidate densities are wrapped normals. Otherwise actions outside
        the bounds are invalid input and a simulator clips sampled actions to the bounds.

    Raises
    ------
    TypeError
        A bound that is not a number, or ``circular`` not a bool.
    ValueError
        Bounds not finite, ``low >= high``, or a width ``high − low`` that overflows.
    """

    low: float
    high: float
    circular: bool = False

    def __post_init__(self):
        object.__setattr__(self, "low", _number("ActionSpace low", self.low))
        object.__setattr__(self, "high", _number("ActionSpace high", self.high))
        if not isinstance(self.circular, bool | np.bool_):
            raise TypeError(f"ActionSpace circular must be True or False; got {self.circular!r}")
        object.__setattr__(self, "circular", bool(self.circular))
        if not (np.isfinite(self.low) and np.isfinite(self.high)) or not self.low < self.high:
            raise ValueError(
                f"ActionSpace needs finite bounds with low < high; got low={self.low}, "
                f"high={self.high}"
            )
        if not np.isfinite(self.high - self.low):
            raise ValueError(
                f"ActionSpace width high - low overflows; got low={self.low}, high={self.high}"
            )

    @classmethod
    def angle(cls) -> ActionSpace:
        """The circle ``[0, 2π)`` of a heading angle."""
        return cls(low=0.0, high=_TWO_PI, circular=True)

    @property
    def width(self) -> float:
        return float(self.high - self.low)

    def grid(self, num: int) -> np.ndarray:
        """``num`` candidate means on a regular grid.

        On a circle the grid is ``low + width · k / num`` (no duplicate end point); on an
        interval it is ``linspace(low, high, num)`` (both end points included).
        """
        if isinstance(num, float | np.floating) and float(num).is_integer():
            num = int(num)  # an integral float (15.0) is accepted as the integer
        num = check_int("number of candidates", num)
        if self.circular:
            return self.low + self.width * np.arange(num) / num
        return np.linspace(self.low, self.high, int(num))

    def wrap(self, a):
        """Map actions onto the space: modulo the width on a circle, clip on an interval."""
        xp = jnp if isinstance(a, jax.Array) else np
        if self.circular:
            return self.low + xp.mod(a - self.low, self.width)
        return xp.clip(a, self.low, self.high)

    def check_sigma(self, sigma, name: str = "sigma") -> float:
        """``sigma`` as a float if it is a valid candidate standard deviation, else an error.

        It must be a finite number ``> 0``; on a circle also ``≤ width``: wider, the wrapped
        normal is uniform to within ``exp(−2π²) ≈ 3e-9`` and the candidates are
        indistinguishable.
        """
        s = _number(name, sigma)
        if not (np.isfinite(s) and s > 0):
            raise ValueError(f"{name} must be a positive, finite number; got {sigma!r}")
        if self.circular and s > self.width:
            raise ValueError(
                f"{name} = {s:g} exceeds the width {self.width:g} of the circular action space; "
                f"expected 0 < {name} <= {self.width:g} (wider, the wrapped normal is uniform "
                "within 3e-9 and every candidate has the same density)"
            )
        return s

    def log_density(self, a, mean, sigma):
        """Log density of ``a`` under ``N(mean, sigma²)`` (wrapped on a circle).

        On a circle of width ``W`` the wrapped normal ``Σ_m φ_σ(a − mean + m·W)`` is summed
        over ``|m| ≤ M`` images, ``M = max(3, ⌈7.5 σ / W⌉)``: the truncated density integrates
        to 1 within ``2 Φ(−(M + ½) W / σ) < 1e-12`` over a turn for every valid ``σ``
        (``0 < σ ≤ W``, :meth:`check_sigma`); ``M = 3`` for ``σ ≤ 0.4 W``. On an interval it
        is the untruncated normal density (the bounds clip sampled actions, they do not
        renormalise the density). Broadcasts ``a`` against ``mean``; numpy in, numpy out (so
        constant data stays out of compiled code), jax arrays otherwise.

        Examples
        --------
        >>> space = ActionSpace.angle()
        >>> a = np.linspace(0.0, 2 * np.pi, 20001)
        >>> dens = np.exp(space.log_density(a, np.array(1.0), 5.0))
        >>> round(float(np.trapezoid(dens, a)), 6)
        1.0
        """
        sigma = self.check_sigma(sigma)
        on_host = isinstance(a, np.ndarray | float) and isinstance(mean, np.ndarray | float)
        xp, lse = (np, np_logsumexp) if on_host else (jnp, logsumexp)
        diff = xp.asarray(a) - xp.asarray(mean)
        norm = math.log(sigma * math.sqrt(_TWO_PI))
        if not math.isfinite(norm):  # sigma near the float maximum: the product overflows
            norm = math.log(sigma) + 0.5 * math.log(_TWO_PI)
        with np.errstate(over="ignore"):  # z² beyond float range: density 0, log −inf
            if self.circular:
                m = max(3, math.ceil(_IMAGES_PER_TURN * sigma / self.width))
                diff = xp.mod(diff + 0.5 * self.width, self.width) - 0.5 * self.width
                shifts = xp.arange(-m, m + 1) * self.width
                z = (diff[..., None] + shifts) / sigma
                return lse(-0.5 * z**2, axis=-1) - norm
            return -0.5 * (diff / sigma) ** 2 - norm

    def sample(self, rng: np.random.Generator, mean, sigma, size=None) -> np.ndarray:
        """Draw actions from ``N(mean, sigma²)`` mapped onto the space (numpy)."""
        sigma = self.check_sigma(sigma)
        return self.wrap(np.asarray(rng.normal(mean, sigma, size=size), dtype=float))


def _check_transition(transition: np.ndarray) -> np.ndarray:
    t = _numeric_array("transition", transition, allow_bool=True)
    if t.ndim != 3 or t.shape[0] != t.shape[2]:
        raise ValueError(
            f"transition must have shape (S, A, S) with the same number of states on the "
            f"first and last axes; got shape {t.shape}"
        )
    if t.shape[0] < 1 or t.shape[1] < 1:
        raise ValueError(f"transition needs at least one state and one action; got {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError("transition contains NaN or infinite entries; expected probabilities")
    if np.any(t < 0):
        s, a, s2 = np.argwhere(t < 0)[0]
        raise ValueError(
            f"transition has a negative probability T[{s}, {a}, {s2}] = {t[s, a, s2]}; "
            "expected entries in [0, 1]"
        )
    sums = t.sum(-1)
    bad = np.abs(sums - 1.0) > _ROW_SUM_TOL
    if np.any(bad):
        s, a = np.argwhere(bad)[0]
        raise ValueError(
            f"rows of transition must sum to 1: T[{s}, {a}, :] sums to {sums[s, a]:.6g} "
            f"({int(bad.sum())} bad rows in all); expected 1 within {_ROW_SUM_TOL}"
        )
    return t / sums[..., None]


def _check_gamma(gamma) -> float:
    try:
        g = _number("gamma", gamma)
    except TypeError:
        raise TypeError(f"gamma must be a number in [0, 1); got {gamma!r}") from None
    if not 0.0 <= g < 1.0:
        raise ValueError(f"gamma must lie in [0, 1); got {gamma}")
    return g


def _neighbourhoods(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per state, the union of successors over all actions, and ``T`` restricted to it.

    Returns ``nbr`` of shape (S, U) (padded by repeating the state itself) and ``t_u`` of
    shape (S, K, U) with ``t_u[s, k, u] = T[s, k, nbr[s, u]]`` (0 on padding), U the largest
    neighbourhood. In a grid world every candidate's successors lie among the ≤ 9 cells
    around ``s``, so ``T v`` costs a gather of S·U values and a dense (K × U) product per state.
    """
    reach = t.sum(1) > 0
    width = max(int(reach.sum(-1).max()), 1)
    nbr = np.empty((t.shape[0], width), dtype=np.int32)
    for s in range(t.shape[0]):
        succ = np.flatnonzero(reach[s])
        nbr[s, : len(succ)] = succ
        nbr[s, len(succ) :] = s
    t_u = np.take_along_axis(t, np.broadcast_to(nbr[:, None, :], (*t.shape[:2], width)), axis=-1)
    pad = np.arange(width)[None, :] >= reach.sum(-1)[:, None]
    t_u = np.where(pad[:, None, :], 0.0, t_u)
    return nbr, t_u


@dataclass(frozen=True, eq=False)
class Problem:
    """A finite lifted MDP.

    Build one with :meth:`from_tabular` (discrete actions) or :meth:`continuous`
    (candidate Gaussian action distributions over an :class:`ActionSpace`); the online
    Monte Carlo estimate of a continuous problem's tensor comes from
    :class:`birl.models.MonteCarloTransitionModel`.

    Attributes
    ----------
    transition : jax.Array, shape (S, K, S)
        ``T[s, k, s']``; rows sum to 1.
    neighbours, local_transition : jax.Array, shapes (S, U) and (S, K, U)
        The states reachable from each state and ``T`` restricted to them (derived; used by
        :meth:`expect` when ``T`` is sparse).
    gamma : float
        Discount in ``[0, 1)``.
    action_space : ActionSpace or None
        ``None`` for a discrete-action problem.
    means : jax.Array, shape (K,), or None
        Candidate means ``μ_k`` (continuous problems).
    sigma : float or None
        Candidate standard deviation ``σ`` (continuous problems).
    features : numpy.ndarray, shape (S, F), or None
        State features (used by TRPO's policy network and the GP prior).
    info : dict
        Free-form metadata (the domain that built it, its settings).

    Examples
    --------
    >>> import numpy as np
    >>> T = np.zeros((2, 2, 2)); T[:, 0, 0] = 1.0; T[:, 1, 1] = 1.0
    >>> problem = Problem.from_tabular(T, gamma=0.9)
    >>> problem.num_states, problem.num_actions, problem.is_continuous
    (2, 2, False)
    """

    transition: Any
    gamma: float
    action_space: ActionSpace | None = None
    means: Any = None
    sigma: float | None = None
    features: np.ndarray | None = None
    info: dict = field(default_factory=dict)

    def __post_init__(self):
        t = _check_transition(self.transition)
        object.__setattr__(self, "gamma", _check_gamma(self.gamma))
        object.__setattr__(self, "transition", jnp.asarray(t))
        nbr, t_u = _neighbourhoods(t)
        object.__setattr__(self, "neighbours", jnp.asarray(nbr))
        object.__setattr__(self, "local_transition", jnp.asarray(t_u))
        object.__setattr__(self, "_dense", nbr.shape[-1] * 4 > t.shape[0])
        if self.action_space is not None:
            sp = self.action_space
            if not isinstance(sp, ActionSpace):
                raise TypeError(f"action_space must be an ActionSpace; got {type(sp).__name__}")
            if self.means is None or self.sigma is None:
                raise ValueError("a continuous problem needs candidate means and sigma")
            means = _numeric_array("means", self.means).astype(float)
            if means.shape != (t.shape[1],):
                raise ValueError(
                    f"means must have shape (K,) = ({t.shape[1]},) to match transition; "
                    f"got {means.shape}"
                )
            if not np.all(np.isfinite(means)):
                k = int(np.argmax(~np.isfinite(means)))
                raise ValueError(f"candidate means must be finite; got means[{k}] = {means[k]}")
            if np.any((means < sp.low) | (means > sp.high)):
                hint = " (map them onto the circle with action_space.wrap)" if sp.circular else ""
                raise ValueError(
                    f"candidate means must lie in [{sp.low}, {sp.high}]; got "
                    f"min {means.min()}, max {means.max()}{hint}"
                )
            object.__setattr__(self, "means", jnp.asarray(means))
            object.__setattr__(self, "sigma", sp.check_sigma(self.sigma))
        elif self.means is not None or self.sigma is not None:
            raise ValueError("means/sigma given without an action_space; pass action_space=")
        if self.features is not None:
            f = _numeric_array("features", self.features, allow_bool=True).astype(float)
            if f.ndim == 1:
                f = f[:, None]
            if f.ndim != 2 or f.shape[0] != t.shape[0]:
                raise ValueError(
                    f"features must have shape (S, F) with S = {t.shape[0]}; got {f.shape}"
                )
            if not np.all(np.isfinite(f)):
                s, j = np.argwhere(~np.isfinite(f))[0]
                raise ValueError(f"features must be finite; got features[{s}, {j}] = {f[s, j]}")
            object.__setattr__(self, "features", f)
        if not isinstance(self.info, dict):
            raise TypeError(f"info must be a dict; got {type(self.info).__name__}")

    # ----------------------------------------------------------------- constructors
    @classmethod
    def from_tabular(cls, transition, gamma: float = 0.9, *, features=None, info=None):
        """A discrete-action problem from ``transition`` of shape ``(S, A, S)``."""
        return cls(transition, gamma, features=features, info=dict(info or {}))

    @classmethod
    def continuous(
        cls,
        transition,
        *,
        action_space: ActionSpace,
        means,
        sigma: float = 0.1,
        gamma: float = 0.9,
        features=None,
        info=None,
    ):
        """A continuous-action problem with candidates ``N(means[k], sigma²)``.

        ``transition[s, k, s']`` is the (exact or estimated) probability of ``s'`` after an
        action drawn from candidate ``k`` in ``s``.

        ``means`` must be finite numbers inside ``[low, high]`` of ``action_space`` (on a
        circle too: map them with ``action_space.wrap``); ``sigma`` a finite number ``> 0``,
        at most the circle's width on a circle (:meth:`ActionSpace.check_sigma`); ``gamma``
        a number in ``[0, 1)``. Otherwise ``ValueError`` (``TypeError`` for a value that is
        not a number, e.g. a string), naming the parameter.

        Examples
        --------
        >>> T = np.full((1, 2, 1), 1.0)
        >>> Problem.continuous(T, action_space=ActionSpace.angle(), means=[0.0, np.pi])
        Problem(continuous, S=1, K=2, gamma=0.9, sigma=0.1)
        >>> Problem.continuous(T, action_space=ActionSpace.angle(), means=[0.0, np.nan])
        Traceback (most recent call last):
        ...
        ValueError: candidate means must be finite; got means[1] = nan
        """
        return cls(
            transition,
            gamma,
            action_space=action_space,
            means=means,
            sigma=sigma,
            features=features,
            info=dict(info or {}),
        )

    @classmethod
    def _from_arrays(cls, transition, neighbours, local_transition, *, gamma, dense):
        """A discrete problem around (possibly traced) arrays, without validation.

        For functions compiled once and reused across problems of one shape (the L-BFGS
        fits): the arrays travel as ``jax.jit`` arguments and the problem is rebuilt inside,
        where the checks of ``__post_init__`` (NumPy on concrete values) cannot run. The
        arrays must come from a validated problem (:meth:`_arrays`).
        """
        p = object.__new__(cls)
        fields = {
            "transition": transition,
            "gamma": gamma,
            "action_space": None,
            "means": None,
            "sigma": None,
            "features": None,
            "info": {},
            "neighbours": neighbours,
            "local_transition": local_transition,
            "_dense": bool(dense),
        }
        for name, value in fields.items():
            object.__setattr__(p, name, value)
        return p

    def _arrays(self):
        """``((transition, neighbours, local_transition), static)`` for :meth:`_from_arrays`."""
        if self.is_continuous:
            raise ValueError("_arrays is for discrete-action problems")
        arrays = (self.transition, self.neighbours, self.local_transition)
        return arrays, {"gamma": float(self.gamma), "dense": bool(self._dense)}

    # ----------------------------------------------------------------- properties
    @property
    def num_states(self) -> int:
        return int(self.transition.shape[0])

    @property
    def num_actions(self) -> int:
        """Number of discrete actions, or of candidate distributions ``K``."""
        return int(self.transition.shape[1])

    @property
    def is_continuous(self) -> bool:
        return self.action_space is not None

    def replace(self, **changes) -> Problem:
        """A copy with some fields changed (validated again)."""
        kw = dict(
            transition=self.transition,
            gamma=self.gamma,
            action_space=self.action_space,
            means=self.means,
            sigma=self.sigma,
            features=self.features,
            info=self.info,
        )
        kw.update(changes)
        return Problem(**kw)

    # ----------------------------------------------------------------- maths
    def expect(self, v):
        """``(T v)[s, k] = Σ_s' T[s, k, s'] v[s']`` for ``v`` of shape (S,) → (S, K).

        Uses the per-state neighbourhoods when the tensor is sparse (O(S·K·U) with U the
        largest number of states reachable from a state), a dense contraction otherwise.
        """
        if self._dense:
            return jnp.einsum("skt,t->sk", self.transition, v)
        return jnp.einsum("sku,su->sk", self.local_transition, v[self.neighbours])

    def row_difference_dot(self, s, k_new, k_old, x):
        """``(T[s, k_new] − T[s, k_old]) @ x`` for ``x`` of shape (S,) or (S, n), sparse-aware.

        ``k_old=None`` gives ``T[s, k_new] @ x``.
        """
        if self._dense:
            row = self.transition[s, k_new]
            if k_old is not None:
                row = row - self.transition[s, k_old]
            return row @ x
        d = self.local_transition[s, k_new]
        if k_old is not None:
            d = d - self.local_transition[s, k_old]
        return d @ x[self.neighbours[s]]

    def q_values(self, reward, value):
        """``Q[s, k] = R(s) + γ Σ_s' T[s, k, s'] V(s')``."""
        return reward[:, None] + self.gamma * self.expect(value)

    def __repr__(self) -> str:
        kind = "continuous" if self.is_continuous else "discrete"
        return (
            f"Problem({kind}, S={self.num_states}, K={self.num_actions}, gamma={self.gamma}"
            + (f", sigma={self.sigma}" if self.is_continuous else "")
            + ")"
        )
