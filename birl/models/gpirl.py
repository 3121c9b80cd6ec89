"""GPIRL's objective (Levine, Popović & Koltun, NIPS 2011) and the angle discretisation it needs.

The reward is the mean of a Gaussian process over state features conditioned on values
``u`` at ``m`` inducing states ``X_u`` (the paper's deterministic-conditional approximation):

    r = K_fu K_uu⁻¹ u,        K_fu (S, m), K_uu (m, m).

Kernel (the paper's ARD kernel with its noise term, as coded in the reference
``gpirlkernel.m``), with ARD inverse widths ``λ_k``, variance ``β`` and noise ``ν``:

    k(x_i, x_j) = β exp(−½ Σ_k λ_k [(x_ik − x_jk)² + ν · 1[i ≠ j]])
                = β exp(−½ Σ_k λ_k (x_ik − x_jk)²) · c^{1[i ≠ j]},   c = exp(−½ ν Σ_k λ_k).

``ν`` is the reference code's ``noise_var`` (its comment: "2σ²", so the off-diagonal factor is
``exp(−σ² Σ_k λ_k)`` in the paper's σ). The indicator is 1 for every pair of distinct GP
variables: off the diagonal of ``K_uu`` and for **every** entry of ``K_fu`` (a state and an
inducing point are different variables even when their features coincide), as in the
reference. The factor shrinks the correlation of distinct points, so states with identical
feature vectors (common with binary features) leave ``K_uu`` invertible.

Log posterior maximised over ``u`` and the log hyperparameters (reference ``gpirlopt.m``):

    log p = Σ_{s,a} μ[s, a] log π(a|s; r)                 (MaxEnt likelihood, soft VI)
            − ½ uᵀ K_uu⁻¹ u − ½ log|K_uu| − (m/2) log 2π   (GP prior of u)
            − ½ tr(K_uu⁻²)                               (hyper-prior: penalises strong
                                                          partial correlations)
            − w_λ Σ_k log(λ_k + 1)                        (ARD sparsity prior, "logsparsity")
            [− ½ w_ν ν²]                                  (only when ν is learned, "g0")

with no prior on ``β`` (reference ``rbf_prior = 'none'``). The hyperparameters are optimised
as logarithms (``exp`` transforms) and the priors are densities of the values themselves, with
no Jacobian term, exactly as the reference does.

References
----------
S. Levine, Z. Popović, V. Koltun. Nonlinear inverse reinforcement learning with Gaussian
processes. NIPS 2011. Reference code: ``gpirlkernel.m``, ``gpirlopt.m``, ``gpirlhpprior.m``,
``gpirlgetinducingpoints.m`` (IRL toolkit, GPIRL folder).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import cho_solve

from birl._validate import check_int
from birl.models.demonstrations import Demonstrations
from birl.models.maxent import maxent_log_likelihood
from birl.models.problem import Problem

__all__ = [
    "AngleDiscretisation",
    "GPIRLParams",
    "GPIRLTerms",
    "ard_kernel",
    "discretise_angle_problem",
    "gpirl_reward",
    "gpirl_terms",
    "select_inducing_states",
]


class GPIRLParams(NamedTuple):
    """GPIRL's free parameters (a pytree of arrays)."""

    u: jax.Array
    """(m,) — reward values at the inducing states."""
    log_inv_widths: jax.Array
    """(F,) — ``log λ_k``, ARD inverse squared length scales."""
    log_rbf_var: jax.Array
    """() — ``log β``, the kernel variance."""
    log_noise_var: jax.Array
    """() — ``log ν``, the noise term."""


class GPIRLTerms(NamedTuple):
    """The terms of GPIRL's log posterior at some parameters."""

    log_posterior: jax.Array
    """() — the sum of the three terms below."""
    log_likelihood: jax.Array
    """() — ``Σ μ log π``, the MaxEnt likelihood of the demonstrations."""
    gp_log_prior: jax.Array
    """() — ``log N(u; 0, K_uu) − ½ tr(K_uu⁻²)``."""
    hyper_log_prior: jax.Array
    """() — the ARD sparsity prior (and the noise prior when ``ν`` is learned)."""
    reward: jax.Array
    """(S,) — ``r = K_fu K_uu⁻¹ u``."""


def _sq_dist(x1, x2, inv_widths):
    """``Σ_k λ_k (x1_ik − x2_jk)²`` of shape (n1, n2)."""
    d = x1[:, None, :] - x2[None, :, :]
    return jnp.sum(inv_widths * d**2, axis=-1)


def ard_kernel(x1, x2, inv_widths, rbf_var, noise_var, *, same: bool):
    """GPIRL's ARD kernel matrix ``k(x1_i, x2_j)``, shape (n1, n2).

    ``k = β exp(−½ Σ_k λ_k [(x1_ik − x2_jk)² + ν · 1[i ≠ j]])``. With ``same=True`` (``x1`` and
    ``x2`` the same points, ``K_uu``) the indicator is 0 on the diagonal; with ``same=False``
    (``K_fu``) every pair counts as distinct.
    """
    x1, x2 = jnp.asarray(x1), jnp.asarray(x2)
    inv_widths = jnp.asarray(inv_widths)
    if (
        x1.ndim != 2
        or x2.ndim != 2
        or inv_widths.shape != (x1.shape[1],)
        or x2.shape[1] != x1.shape[1]
    ):
        raise ValueError(
            f"ard_kernel needs x1 (n1, F), x2 (n2, F) and inv_widths (F,); got {x1.shape}, "
            f"{x2.shape}, {inv_widths.shape}"
        )
    if same and x1.shape[0] != x2.shape[0]:
        raise ValueError(f"same=True needs x1 and x2 of one shape; got {x1.shape}, {x2.shape}")
    k = rbf_var * jnp.exp(-0.5 * _sq_dist(x1, x2, inv_widths))
    c = jnp.exp(-0.5 * noise_var * jnp.sum(inv_widths))
    if same:
        eye = jnp.eye(x1.shape[0], dtype=bool)
        return jnp.where(eye, k, c * k)
    return c * k


def _unpack(params: GPIRLParams):
    # The reference clips λ at 1e100 to prevent overflow; clipping the logarithm is the same.
    inv_widths = jnp.exp(jnp.minimum(params.log_inv_widths, 230.0))
    return inv_widths, jnp.exp(params.log_rbf_var), jnp.exp(params.log_noise_var)


def _gp_pieces(params: GPIRLParams, features, inducing_features):
    """Cholesky factor of ``K_uu``, ``K_uu⁻¹``, ``α = K_uu⁻¹ u`` and ``r = K_fu α``."""
    inv_widths, rbf_var, noise_var = _unpack(params)
    x_u = inducing_features
    k_uu = ard_kernel(x_u, x_u, inv_widths, rbf_var, noise_var, same=True)
    k_fu = ard_kernel(features, x_u, inv_widths, rbf_var, noise_var, same=False)
    chol = jnp.linalg.cholesky(k_uu)
    k_inv = cho_solve((chol, True), jnp.eye(x_u.shape[0], dtype=chol.dtype))
    alpha = k_inv @ params.u
    return chol, k_inv, alpha, k_fu @ alpha


def gpirl_reward(params: GPIRLParams, features, inducing_features):
    """``r = K_fu K_uu⁻¹ u`` of shape (S,) for state features (S, F), inducing (m, F)."""
    return _gp_pieces(params, jnp.asarray(features), jnp.asarray(inducing_features))[3]


def gpirl_terms(
    problem: Problem,
    counts,
    features,
    inducing_states,
    params: GPIRLParams,
    *,
    ard_prior_weight: float = 1.0,
    noise_prior_weight: float | None = None,
    **svi,
) -> GPIRLTerms:
    """GPIRL's log posterior and its terms (see the module docstring for the formula).

    Parameters
    ----------
    problem : Problem
        Discrete-action problem, ``S`` states, ``A`` actions.
    counts : array, shape (S, A)
        Demonstrated pair counts ``μ`` (:func:`birl.models.maxent.state_action_counts`).
    features : array, shape (S, F)
        State features ``X``.
    inducing_states : int array, shape (m,)
        States whose features are the inducing points ``X_u = X[inducing_states]``.
    params : GPIRLParams
        ``u`` (m,), ``log λ`` (F,), ``log β``, ``log ν``.
    ard_prior_weight : float
        ``w_λ`` of the sparsity prior ``−w_λ Σ_k log(λ_k + 1)`` (reference ``ard_prior_wt``).
    noise_prior_weight : float, optional
        When given, adds ``−½ w_ν ν²`` (used when ``ν`` is learned; reference ``g0`` prior).
    **svi
        Options of :func:`birl.models.maxent.soft_value_iteration`.
    """
    features = jnp.asarray(features)
    idx = jnp.asarray(inducing_states)
    if features.shape[0] != problem.num_states or features.ndim != 2:
        raise ValueError(
            f"features must have shape (S, F) with S = {problem.num_states}; got {features.shape}"
        )
    if params.u.shape != idx.shape or params.log_inv_widths.shape != features.shape[1:]:
        raise ValueError(
            f"params do not fit: u {params.u.shape} for {idx.shape[0]} inducing states, "
            f"log_inv_widths {params.log_inv_widths.shape} for {features.shape[1]} features"
        )
    chol, k_inv, alpha, reward = _gp_pieces(params, features, features[idx])
    inv_widths, _, noise_var = _unpack(params)
    m = idx.shape[0]
    half_log_det = jnp.sum(jnp.log(jnp.diag(chol)))
    gp = (
        -0.5 * params.u @ alpha
        - half_log_det
        - 0.5 * m * math.log(2 * math.pi)
        - 0.5 * jnp.sum(k_inv**2)
    )
    hyper = -ard_prior_weight * jnp.sum(jnp.log1p(inv_widths))
    if noise_prior_weight is not None:
        hyper = hyper - 0.5 * noise_prior_weight * noise_var**2
    ll = maxent_log_likelihood(problem, counts, reward, **svi)
    return GPIRLTerms(ll + gp + hyper, ll, gp, hyper, reward)


def select_inducing_states(rng_key, demos: Demonstrations, num_states: int, num_inducing: int):
    """Inducing states: every demonstrated state, padded at random to ``num_inducing``.

    The reference's ``'examplesplus'`` rule: the distinct states of the demonstrations, plus
    states drawn uniformly without replacement from the others until there are
    ``num_inducing`` (none are added when the demonstrations already visit that many; none
    are dropped). Returned sorted, int array of shape (m,), ``m = max(#distinct, num_inducing)``
    capped at ``num_states``.
    """
    check_int("num_inducing", num_inducing)
    s, _ = demos.pairs()
    seen = np.unique(np.asarray(s, np.int64))
    if seen.size and (seen[0] < 0 or seen[-1] >= num_states):
        raise ValueError(
            f"demonstration states must lie in [0, {num_states}); got range [{seen[0]}, {seen[-1]}]"
        )
    others = np.setdiff1d(np.arange(num_states), seen)
    extra = max(0, min(int(num_inducing), num_states) - seen.size)
    if extra:
        perm = np.asarray(jax.random.permutation(rng_key, others.size))
        seen = np.concatenate([seen, others[perm[:extra]]])
    return np.sort(seen)


# --------------------------------------------------------------------- angle discretisation
@dataclass(frozen=True, eq=False)
class AngleDiscretisation:
    """A circular continuous problem restricted to ``D`` compass directions.

    Attributes
    ----------
    problem : Problem
        Discrete problem with ``D`` actions; action ``d`` is the lifted candidate
        ``candidates[d]``, i.e. ``T_D[s, d, s'] = T[s, candidates[d], s']``.
    candidates : numpy.ndarray, shape (D,)
        Index in the lifted problem of the candidate used for each direction.
    directions : numpy.ndarray, shape (D,)
        Direction angles ``low + width · d / D``.
    """

    problem: Problem
    candidates: np.ndarray
    directions: np.ndarray
    low: float
    width: float

    def action_index(self, actions) -> np.ndarray:
        """The nearest direction of each angle: ``round(D (a − low) / width) mod D``."""
        a = np.asarray(actions, dtype=float)
        n = self.directions.shape[0]
        return np.mod(np.rint((a - self.low) * n / self.width), n).astype(np.int64)

    def demonstrations(self, demos: Demonstrations) -> Demonstrations:
        """Angle demonstrations mapped to direction indices (same shape)."""
        return Demonstrations(demos.states, self.action_index(demos.actions))


def discretise_angle_problem(
    problem: Problem, *, num_directions: int = 8, max_offset: float | None = None
) -> AngleDiscretisation:
    """The ``num_directions``-neighbour discretisation of a circular continuous problem.

    For each direction ``θ_d = low + width · d / D`` the lifted candidate whose mean is nearest
    on the circle is taken as action ``d`` (its transition row is the lifted MDP's, i.e. an
    action ``~ N(μ_k, σ²)``); with the default 16-candidate grid on ``[0, 2π)`` these are the
    candidates at multiples of π/4 exactly. Demonstrated angles map to the nearest direction
    (:meth:`AngleDiscretisation.demonstrations`).

    Parameters
    ----------
    problem : Problem
        Continuous problem over a circular action space.
    num_directions : int
        ``D`` (8: the 8-neighbour compass directions).
    max_offset : float, optional
        Largest allowed distance between a direction and its candidate's mean; default
        ``width / (4 D)`` (π/16 for 8 directions on the circle).

    Returns
    -------
    AngleDiscretisation

    Examples
    --------
    >>> import numpy as np
    >>> from birl.models import ActionSpace
    >>> T = np.full((2, 16, 2), 0.5)
    >>> space = ActionSpace.angle()
    >>> p = Problem.continuous(T, action_space=space, means=space.grid(16))
    >>> disc = discretise_angle_problem(p)
    >>> disc.candidates.tolist(), disc.problem.num_actions
    ([0, 2, 4, 6, 8, 10, 12, 14], 8)
    >>> disc.action_index([0.1, 3.0, 6.2]).tolist()
    [0, 4, 0]
    """
    if not isinstance(problem, Problem) or not problem.is_continuous:
        raise ValueError(
            f"discretise_angle_problem needs a continuous birl Problem; got {problem!r}"
        )
    space = problem.action_space
    if not space.circular:
        raise ValueError(
            f"discretise_angle_problem needs a circular action space; got [{space.low}, "
            f"{space.high}] (not circular)"
        )
    n = check_int("num_directions", num_directions, 2)
    width = space.width
    max_offset = width / (4 * n) if max_offset is None else float(max_offset)
    directions = space.low + width * np.arange(n) / n
    means = np.asarray(problem.means, dtype=float)
    gap = np.mod(means[None, :] - directions[:, None] + 0.5 * width, width) - 0.5 * width
    candidates = np.argmin(np.abs(gap), axis=1)
    offset = np.abs(gap[np.arange(n), candidates])
    if np.any(offset > max_offset):
        d = int(np.argmax(offset))
        raise ValueError(
            f"no candidate mean near direction {directions[d]:.4f}: the nearest is "
            f"{means[candidates[d]]:.4f} ({offset[d]:.4f} away); expected one within "
            f"{max_offset:.4f}. Use a candidate grid containing the {n} directions (e.g. "
            f"K = {2 * n})"
        )
    transition = np.asarray(problem.transition, dtype=np.float64)[:, candidates, :]
    info = dict(problem.info)
    info["angle_discretisation"] = {
        "directions": directions.tolist(),
        "candidates": candidates.tolist(),
    }
    discrete = Problem.from_tabular(
        transition, gamma=problem.gamma, features=problem.features, info=info
    )
    return AngleDiscretisation(discrete, candidates.astype(np.int64), directions, space.low, width)
