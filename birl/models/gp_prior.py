"""A Gaussian-process prior over the reward, through the states' features.

Plain BIRL puts an independent prior on every ``R(s)``, so a state no demonstration visits
learns nothing; GPIRL (Levine et al. 2011) generalises through the state features. This prior
gives BIRL the same reach while keeping a full posterior (the thesis's future work asks for
informative priors):

    R ~ N(0, K),   K_ij = σ_f² exp(−½ Σ_f (x̃_if − x̃_jf)² / ℓ_f²) + ε δ_ij,

an ARD RBF kernel with variance ``σ_f²`` (``variance``) and length scales ``ℓ_f`` over the
**standardised** features ``x̃ = (x − mean) / sd`` (per column over the states; a constant
column is left at 0 and drops out), plus a diagonal term ``ε`` (``jitter``).

``ε`` is more than numerical jitter for a lattice chain. It is an independent per-state
component of the reward (a "nugget"): the conditional variance of ``R_j`` given the other
states is ``1 / P_jj ≥ ε`` (``P = K⁻¹``), and states with (nearly) equal features have about
``ε`` of it. A PolicyWalk move of ``R_j`` by ``δ`` pays ``−½ δ² P_jj`` in the prior, so with
``ε ≪ δ²`` such states can never move on their own and the chain stops mixing. Keep
``ε ≳ δ²`` for PolicyWalk (:func:`fit_gp_hyperparameters` has ``min_jitter`` for that).

Hyperparameters are given (:class:`GPPrior`) or fitted (:func:`fit_gp_hyperparameters`).
There is no observed reward to fit a GP marginal likelihood to, so the fit offers two
documented choices: a heuristic from the features and the reward scale alone (median
pairwise distances for ``ℓ``, ``σ_f = r_max / 2``), or type-II maximum likelihood on a
reward estimate — an empirical-Bayes step on, e.g., a preliminary PolicyWalk posterior mean.

All matrices are computed in float64 NumPy (Cholesky factor, precision) and cast by the caller.

References
----------
C. E. Rasmussen, C. K. I. Williams. Gaussian processes for machine learning. MIT Press, 2006
(§5.4, type-II maximum likelihood). S. Levine, Z. Popović, V. Koltun. Nonlinear inverse
reinforcement learning with Gaussian processes. NIPS 2011.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field

import numpy as np
import scipy.optimize

from birl._validate import check_int, check_positive

__all__ = [
    "GPPrior",
    "fit_gp_hyperparameters",
    "median_lengthscales",
    "standardise_features",
]


def _as_features(features, name: str = "features") -> np.ndarray:
    x = np.asarray(features, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
    if x.ndim != 2 or x.shape[0] < 1 or x.shape[1] < 1:
        raise ValueError(f"{name} must have shape (S, F); got {np.shape(features)}")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{name} contain NaN or infinite entries")
    return x


def standardise_features(features) -> np.ndarray:
    """Columns of ``features`` (S, F) centred and scaled to unit standard deviation.

    ``x̃_sf = (x_sf − mean_s x_sf) / sd_s x_sf``; a constant column becomes 0 (its ``sd`` is
    taken as 1), so it does not enter the kernel. Returns float64 (S, F).
    """
    x = _as_features(features)
    sd = x.std(axis=0)
    return (x - x.mean(axis=0)) / np.where(sd > 0, sd, 1.0)


def median_lengthscales(features) -> np.ndarray:
    """The median heuristic: ``ℓ_f = √F · median_{i<j} |x̃_if − x̃_jf|`` over distinct pairs.

    The median runs over the pairs of states whose (standardised) values of feature ``f``
    differ, so binary indicators get a finite scale; the ``√F`` makes a pair at the median
    distance in every feature have ``Σ_f (Δ_f / ℓ_f)² = 1``, i.e. correlation ``e^{−1/2}``.
    A constant feature gets ``ℓ_f = inf`` (it is ignored). Returns float64 (F,).
    """
    x = standardise_features(features)
    s, f = x.shape
    iu = np.triu_indices(s, k=1)
    out = np.full(f, np.inf)
    for col in range(f):
        d = np.abs(x[:, None, col] - x[None, :, col])[iu]
        d = d[d > 1e-12]
        if d.size:
            out[col] = math.sqrt(f) * float(np.median(d))
    return out


def _positive(name, value, *, allow_inf=False) -> float:
    return check_positive(f"GPPrior.{name}", value, allow_inf=allow_inf)


def _scaled_sq_dists(x: np.ndarray, lengthscales: np.ndarray) -> np.ndarray:
    """``Σ_f (x_if − x_jf)² / ℓ_f²`` of shape (S, S) (features with ``ℓ_f = inf`` skipped)."""
    keep = np.isfinite(lengthscales)
    z = x[:, keep] / lengthscales[keep]
    sq = np.sum(z**2, axis=1)
    return np.maximum(sq[:, None] + sq[None, :] - 2.0 * z @ z.T, 0.0)


@dataclass(frozen=True, kw_only=True, eq=False)
class GPPrior:
    """ARD RBF Gaussian-process prior ``R ~ N(0, K)`` over the states' features.

    ``K_ij = variance · exp(−½ Σ_f (x̃_if − x̃_jf)² / ℓ_f²) + jitter · δ_ij`` with ``x̃`` the
    standardised features (:func:`standardise_features`).

    Parameters
    ----------
    lengthscales : array (F,), float or None
        ``ℓ_f`` in units of the standardised features (a float: the same for every feature;
        ``inf`` ignores a feature). ``None``: the median heuristic
        (:func:`median_lengthscales`) of the features the prior is used with.
    variance : float
        ``σ_f²``, the variance of the smooth part (prior sd of a reward ≈ ``√variance``).
    jitter : float
        ``ε``, the independent per-state variance added to the diagonal. For PolicyWalk keep
        ``ε ≳ step_size²`` (see the module docstring); the default only keeps ``K``
        numerically positive definite.
    features : array (S, F) or None
        The features the kernel is built on; ``None``: the problem's ``Problem.features``.

    Examples
    --------
    >>> import numpy as np
    >>> gp = GPPrior(lengthscales=[1.0], variance=2.0, jitter=0.5)
    >>> k = gp.covariance(np.array([[0.0], [1.0], [2.0]]))
    >>> k.shape, float(k[0, 0])
    ((3, 3), 2.5)
    """

    lengthscales: np.ndarray | float | None = None
    variance: float = 1.0
    jitter: float = 1e-4
    features: np.ndarray | None = None
    _cache: dict = field(default_factory=dict, init=False, repr=False)

    def __post_init__(self):
        object.__setattr__(self, "variance", _positive("variance", self.variance))
        object.__setattr__(self, "jitter", _positive("jitter", self.jitter))
        if self.lengthscales is not None:
            ell = np.asarray(self.lengthscales, dtype=np.float64)
            if ell.ndim > 1 or ell.size == 0:
                raise ValueError(
                    f"GPPrior.lengthscales must be a positive number or an array of shape "
                    f"(F,); got shape {ell.shape}"
                )
            if not np.all(ell > 0) or np.any(np.isnan(ell)):
                raise ValueError(f"GPPrior.lengthscales must be positive; got {ell}")
            ell = np.atleast_1d(ell).copy()
            ell.setflags(write=False)
            object.__setattr__(self, "lengthscales", ell)
        if self.features is not None:
            x = _as_features(self.features, "GPPrior.features").copy()
            x.setflags(write=False)
            object.__setattr__(self, "features", x)

    # ------------------------------------------------------------------ matrices
    def resolve_features(self, features=None) -> np.ndarray:
        """The features the kernel uses: :attr:`features` if set, else ``features``."""
        if self.features is not None:
            return self.features
        if features is None:
            raise ValueError(
                "the GP prior needs state features: build the problem with "
                "Problem(features=...) (S, F) or pass GPPrior(features=...)"
            )
        return _as_features(features)

    def lengthscales_for(self, features=None) -> np.ndarray:
        """``ℓ`` of shape (F,) for ``features`` (the median heuristic when not given)."""
        x = self.resolve_features(features)
        if self.lengthscales is None:
            return median_lengthscales(x)
        ell = self.lengthscales
        if ell.size == 1:
            return np.full(x.shape[1], float(ell[0]))
        if ell.shape != (x.shape[1],):
            raise ValueError(
                f"GPPrior.lengthscales has {ell.size} entries but the features have "
                f"F = {x.shape[1]} columns; expected shape ({x.shape[1]},) or a single number"
            )
        return ell

    def _matrices(self, features=None) -> dict:
        x = self.resolve_features(features)
        key = (x.shape, hashlib.sha1(np.ascontiguousarray(x).tobytes()).hexdigest())
        hit = self._cache.get(key)
        if hit is None:
            ell = self.lengthscales_for(x)
            d2 = _scaled_sq_dists(standardise_features(x), ell)
            k = self.variance * np.exp(-0.5 * d2) + self.jitter * np.eye(x.shape[0])
            try:
                chol = np.linalg.cholesky(k)
            except np.linalg.LinAlgError:
                raise ValueError(
                    f"the GP covariance is not positive definite in float64; increase "
                    f"GPPrior.jitter (got {self.jitter:g}, variance {self.variance:g})"
                ) from None
            hit = {"covariance": k, "scale_tril": chol, "lengthscales": ell}
            self._cache.clear()  # one feature matrix at a time is what a run needs
            self._cache[key] = hit
        return hit

    def covariance(self, features=None) -> np.ndarray:
        """``K`` (S, S), float64."""
        return self._matrices(features)["covariance"]

    def scale_tril(self, features=None) -> np.ndarray:
        """The lower Cholesky factor ``L`` of ``K = L Lᵀ`` (S, S), float64."""
        return self._matrices(features)["scale_tril"]

    def precision(self, features=None) -> np.ndarray:
        """``P = K⁻¹`` (S, S), float64 (from the Cholesky factor, symmetrised)."""
        m = self._matrices(features)
        if "precision" not in m:
            li = np.linalg.inv(m["scale_tril"])
            p = li.T @ li
            m["precision"] = 0.5 * (p + p.T)
        return m["precision"]

    def conditional_sd(self, features=None) -> np.ndarray:
        """``1 / √P_jj`` (S,): the sd of ``R_j`` given every other state's reward.

        Compare it with a PolicyWalk step: a move of ``δ`` costs ``½ (δ / sd_j)²`` nats.
        """
        return 1.0 / np.sqrt(np.diag(self.precision(features)))

    def distribution(self, features=None, dtype=np.float32):
        """``numpyro.distributions.MultivariateNormal(0, scale_tril=L)`` in ``dtype``."""
        import jax.numpy as jnp
        import numpyro.distributions as dist

        chol = self.scale_tril(features)
        return dist.MultivariateNormal(
            jnp.zeros(chol.shape[0], dtype), scale_tril=jnp.asarray(chol, dtype)
        )

    def __repr__(self) -> str:
        if self.lengthscales is None:
            ell = "median"
        else:
            ell = "[" + ", ".join(f"{v:.4g}" for v in self.lengthscales) + "]"
        own = "" if self.features is None else f", features={self.features.shape}"
        return (
            f"GPPrior(lengthscales={ell}, variance={self.variance:g}, jitter={self.jitter:g}{own})"
        )


# ------------------------------------------------------------------------------ fitting
def _neg_log_marginal(theta, sq, y, floor, fixed_jitter):
    """``−log N(y; 0, K_θ)`` and its gradient in ``θ = (log ℓ, log σ_f², log(ε − floor))``.

    ``sq`` (F', m, m) holds the squared differences of the F' fitted features. The gradient
    is ``½ tr(W ∂K/∂θ)`` with ``W = K⁻¹ − α αᵀ``, ``α = K⁻¹ y``.
    """
    nf, m = sq.shape[0], y.shape[0]
    inv_ell2 = np.exp(-2.0 * theta[:nf])
    var = np.exp(theta[nf])
    extra = 0.0 if fixed_jitter else np.exp(theta[nf + 1])
    scaled = sq * inv_ell2[:, None, None]
    vc = var * np.exp(-0.5 * scaled.sum(axis=0))
    k = vc + (floor + extra) * np.eye(m)
    try:
        chol = np.linalg.cholesky(k)
    except np.linalg.LinAlgError:
        return 1e30, np.zeros_like(theta)
    li = np.linalg.inv(chol)
    k_inv = li.T @ li
    alpha = k_inv @ y
    nll = 0.5 * y @ alpha + np.sum(np.log(np.diag(chol))) + 0.5 * m * math.log(2 * math.pi)
    w = (k_inv - np.outer(alpha, alpha)) * vc
    grad = np.zeros_like(theta)
    grad[:nf] = 0.5 * np.einsum("ij,fij->f", w, scaled)
    grad[nf] = 0.5 * np.sum(w)
    if not fixed_jitter:
        grad[nf + 1] = 0.5 * extra * np.trace(k_inv - np.outer(alpha, alpha))
    return float(nll), grad


def fit_gp_hyperparameters(
    features,
    *,
    reward=None,
    states=None,
    r_max: float | None = None,
    jitter: float | None = None,
    min_jitter: float = 1e-4,
    max_iter: int = 200,
) -> GPPrior:
    """GP-prior hyperparameters from the features, and from a reward estimate when given.

    BIRL observes no reward, so there is no GP marginal likelihood of the data to maximise.
    Two choices, both deterministic:

    * ``reward=None`` — **heuristic**: ``ℓ`` by the median heuristic
      (:func:`median_lengthscales`); ``σ_f = r_max / 2`` (the prior puts ~95% of each
      reward's mass in ``[−r_max, r_max]``, the box a uniform prior would use);
      ``ε = jitter`` (default ``max(min_jitter, 0.05 σ_f²)``).
    * ``reward`` given — **empirical Bayes (type-II maximum likelihood)**: treat the
      estimate ``r̂`` at ``states`` (default all) as a draw of the prior and maximise
      ``log N(r̂_states; 0, K_θ[states, states])`` over ``log ℓ``, ``log σ_f²`` and
      ``log(ε − min_jitter)`` (L-BFGS-B, analytic gradient, started from the heuristic with
      ``σ_f² = mean r̂²``; ``log ℓ`` kept within a factor e³ of the heuristic). ``r̂`` is, e.g.,
      the posterior mean of a preliminary PolicyWalk chain under a plain prior, restricted
      to the demonstrated states where it carries information. With ``jitter`` given, ``ε``
      is held fixed.

    Parameters
    ----------
    features : array (S, F)
        State features (standardised inside, as :class:`GPPrior` does).
    reward : array (S,), optional
        A reward estimate for the empirical-Bayes fit.
    states : array of int, optional
        The states whose ``r̂`` enters the fit (at least 3).
    r_max : float, optional
        The reward scale of the heuristic (required when ``reward`` is None).
    jitter : float, optional
        ``ε`` to use (fixed) instead of the default / fitted one.
    min_jitter : float
        Lower bound of ``ε`` (for PolicyWalk: about ``step_size²``).
    max_iter : int
        L-BFGS-B iteration cap.

    Returns
    -------
    GPPrior
        With explicit ``lengthscales`` (and ``features=None``: use it with the same features).

    Examples
    --------
    >>> import numpy as np
    >>> x = np.linspace(0.0, 1.0, 20)[:, None]
    >>> gp = fit_gp_hyperparameters(x, r_max=2.0)
    >>> gp.variance, gp.jitter
    (1.0, 0.05)
    >>> fit = fit_gp_hyperparameters(x, reward=np.sin(6 * x[:, 0]), min_jitter=1e-3)
    >>> bool(fit.jitter < 0.01)  # a smooth, noise-free estimate: ε goes to its floor
    True
    """
    x = _as_features(features)
    n = x.shape[0]
    check_positive("min_jitter", min_jitter)
    check_int("max_iter", max_iter)
    if jitter is not None:
        jitter = _positive("jitter", jitter)
    ell0 = median_lengthscales(x)
    if reward is None:
        if r_max is None:
            raise ValueError(
                "fit_gp_hyperparameters needs r_max= (the reward scale) when no reward "
                "estimate is given; got neither"
            )
        check_positive("r_max", r_max)
        var = (float(r_max) / 2.0) ** 2
        eps = jitter if jitter is not None else max(min_jitter, 0.05 * var)
        return GPPrior(lengthscales=ell0, variance=var, jitter=eps)

    y = np.asarray(reward, dtype=np.float64)
    if y.shape != (n,) or not np.all(np.isfinite(y)):
        raise ValueError(
            f"reward must be a finite array of shape (S,) = ({n},); got shape {y.shape}"
        )
    idx = np.arange(n) if states is None else np.unique(np.asarray(states, dtype=np.int64))
    if idx.ndim != 1 or idx.size < 3 or idx.min() < 0 or idx.max() >= n:
        raise ValueError(
            f"states must hold at least 3 distinct indices in [0, {n}); got {np.asarray(states)}"
        )
    xs, ys = standardise_features(x)[idx], y[idx]
    free = np.flatnonzero(np.isfinite(ell0))  # constant features stay ignored
    sq = np.zeros((len(free), len(idx), len(idx)))
    for i, f in enumerate(free):
        sq[i] = (xs[:, None, f] - xs[None, :, f]) ** 2
    var0 = max(float(np.mean(ys**2)), min_jitter)
    fixed = jitter is not None
    floor = jitter if fixed else min_jitter
    eps0 = 1.0 if fixed else max(min_jitter, 0.1 * var0)  # ε = floor + exp(θ_last)
    theta0 = np.concatenate([np.log(ell0[free]), [math.log(var0), math.log(eps0)]])
    bounds = [(v - 3.0, v + 3.0) for v in theta0[: len(free)]] + [(None, None)] * 2
    if fixed:
        bounds[-1] = (0.0, 0.0)
    res = scipy.optimize.minimize(
        _neg_log_marginal,
        theta0,
        args=(sq, ys, floor, fixed),
        jac=True,
        method="L-BFGS-B",
        bounds=bounds,
        options={"maxiter": int(max_iter)},
    )
    nf = len(free)
    ell = ell0.copy()
    ell[free] = np.exp(res.x[:nf])
    eps = jitter if fixed else min_jitter + float(np.exp(res.x[nf + 1]))
    return GPPrior(lengthscales=ell, variance=float(np.exp(res.x[nf])), jitter=eps)
