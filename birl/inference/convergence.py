"""Convergence diagnostics of MCMC draws: rank-normalised split R-hat and bulk ESS.

Vehtari, Gelman, Simpson, Carpenter & Bürkner (2021), "Rank-normalization, folding, and
localization: an improved R-hat". For draws ``x`` of shape ``(chain, draw, ...)``:

* every chain is split in two halves (``2C`` chains of ``⌊N/2⌋`` draws);
* the pooled draws are replaced by their normal scores ``z = Φ⁻¹((rank − 3/8) / (n + 1/4))``
  (average ranks for ties);
* ``R-hat = max(R̂(z), R̂(z_fold))`` with ``z_fold`` the normal scores of ``|x − median x|``
  and ``R̂`` the split-chain potential scale reduction ``√(var⁺ / W)``,
  ``var⁺ = (n − 1)/n · W + B/n``;
* bulk ESS is the effective sample size (Geyer's initial monotone sequence, as
  :func:`numpyro.diagnostics.effective_sample_size`) of ``z`` over the split chains.

A coordinate that every chain holds at one and the same value throughout (a posterior that is
a point mass on the lattice, e.g. a reward pinned at the box's end by the demonstrations; the
chains start from over-dispersed points, so they all moved there) gets ``R-hat = 1`` and
``ESS`` = the number of draws: its mean is known exactly. ArviZ returns ``nan`` there. Chains
each stuck at a *different* value have no within-chain variance: R-hat is infinite (or of the
order of 1e16 after rounding). Pure NumPy/SciPy; otherwise the same numbers as ArviZ 0.2x
and 1.x (the tests compare them).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpyro.diagnostics import effective_sample_size
from scipy.special import ndtri
from scipy.stats import rankdata

__all__ = [
    "ConvergenceSummary",
    "ess_bulk",
    "is_converged",
    "rank_normalised_rhat",
    "summarise_convergence",
]


def _split(x: np.ndarray) -> np.ndarray:
    c, n = x.shape[:2]
    half = n // 2
    if half < 2:
        raise ValueError(f"convergence diagnostics need at least 4 draws per chain; got {n}")
    return np.concatenate([x[:, :half], x[:, n - half :]], axis=0)


def _normal_scores(x: np.ndarray) -> np.ndarray:
    flat = x.reshape(-1, *x.shape[2:])
    ranks = rankdata(flat, axis=0, method="average")
    n = flat.shape[0]
    return ndtri((ranks - 0.375) / (n + 0.25)).reshape(x.shape)


def _split_rhat(x: np.ndarray) -> np.ndarray:
    n = x.shape[1]
    w = np.mean(np.var(x, axis=1, ddof=1), axis=0)
    b_over_n = np.var(np.mean(x, axis=1), axis=0, ddof=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.sqrt(((n - 1) / n * w + b_over_n) / w)


def _as_draws(x) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim < 2:
        raise ValueError(f"draws must have shape (chain, draw, ...); got shape {x.shape}")
    if x.shape[0] < 2:
        raise ValueError(f"R-hat needs at least 2 chains; got {x.shape[0]} (shape {x.shape})")
    return x


def _constant(x: np.ndarray) -> np.ndarray:
    flat = x.reshape(-1, *x.shape[2:])
    return np.all(flat == flat[:1], axis=0)


def rank_normalised_rhat(x) -> np.ndarray:
    """Rank-normalised split R-hat of ``x`` (chain, draw, ...) → shape ``x.shape[2:]``.

    >>> rng = np.random.default_rng(0)
    >>> bool(rank_normalised_rhat(rng.normal(size=(4, 1000))) < 1.01)
    True
    """
    x = _as_draws(x)
    split = _split(x)
    bulk = _split_rhat(_normal_scores(split))
    folded = _split_rhat(_normal_scores(np.abs(split - np.median(split, axis=(0, 1)))))
    out = np.maximum(bulk, folded)
    out = np.where(np.isnan(out) & ~_constant(x), np.inf, out)  # stuck at different values
    return np.where(_constant(x), 1.0, out)


def ess_bulk(x) -> np.ndarray:
    """Bulk effective sample size of ``x`` (chain, draw, ...) → shape ``x.shape[2:]``."""
    x = _as_draws(x)
    z = _normal_scores(_split(x))
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.asarray(effective_sample_size(z), dtype=np.float64)
    out = np.where(np.isnan(out) & ~_constant(x), 0.0, out)
    return np.where(_constant(x), float(x.shape[0] * x.shape[1]), out)


class ConvergenceSummary(NamedTuple):
    """The worst coordinates of a set of draws against the thresholds."""

    rhat_max: float
    """Worst (largest) rank-normalised split R-hat over coordinates (nan counts as worst)."""
    ess_bulk_min: float
    """Smallest bulk ESS over coordinates."""
    rhat_threshold: float
    ess_threshold: float
    converged: bool
    """``rhat_max ≤ rhat_threshold`` and ``ess_bulk_min ≥ ess_threshold``, no nan."""

    def record(self, **extra) -> dict:
        """The verdict and the worst coordinates as plain floats, then ``extra``: the
        ``convergence`` dict of a fit (JSON-ready).

        >>> ConvergenceSummary(1.002, 812.0, 1.01, 400.0, True).record(num_chains=4)
        {'converged': True, 'rhat_max': 1.002, 'ess_bulk_min': 812.0, 'rhat_threshold': 1.01, 'ess_threshold': 400.0, 'num_chains': 4}
        """  # noqa: E501
        return dict(converged=bool(self.converged), rhat_max=float(self.rhat_max),
                    ess_bulk_min=float(self.ess_bulk_min),
                    rhat_threshold=float(self.rhat_threshold),
                    ess_threshold=float(self.ess_threshold), **extra)  # fmt: skip

    def message(self) -> str:
        verdict = "converged" if self.converged else "NOT CONVERGED"
        return (
            f"{verdict}: worst R-hat {self.rhat_max:.3f} (threshold {self.rhat_threshold:g}), "
            f"minimum bulk ESS {self.ess_bulk_min:.0f} (threshold {self.ess_threshold:g})"
        )


def summarise_convergence(x, *, rhat_max: float = 1.01, ess_min: float = 400) -> ConvergenceSummary:
    """Worst R-hat and minimum bulk ESS of ``x`` (chain, draw, ...) against thresholds."""
    rhat = rank_normalised_rhat(x)
    ess = ess_bulk(x)
    worst = float(np.inf if np.any(np.isnan(rhat)) else np.max(rhat))
    least = float(0.0 if np.any(np.isnan(ess)) else np.min(ess))
    ok = bool(worst <= rhat_max and least >= ess_min)
    return ConvergenceSummary(worst, least, float(rhat_max), float(ess_min), ok)


def is_converged(x, *, rhat_max: float = 1.01, ess_min: float = 400) -> bool:
    """Whether every coordinate of ``x`` meets both thresholds."""
    return summarise_convergence(x, rhat_max=rhat_max, ess_min=ess_min).converged
