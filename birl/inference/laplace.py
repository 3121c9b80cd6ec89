"""The Laplace approximation of the BIRL posterior, as NUTS's mass matrix and starts.

Under a Gaussian or GP prior the BIRL log posterior
``log p(R) + Σ_i log p(a_i | s_i, R)`` is smooth on each region of reward space where one
deterministic policy ``π`` is optimal: there ``Q*(R) = Q_π(R) = R 1ᵀ + γ T (I − γ T_π)⁻¹ R``
is linear in ``R`` (:mod:`birl.inference.implicit_q`). :func:`laplace_approximation` finds
a mode ``R̂`` (L-BFGS on the compiled potential of :func:`birl.inference.nuts_model`) and
the Hessian there of the negative log posterior with ``π`` held at ``R̂``'s optimal policy
(exact on that region; ``jax.hessian`` through the linear solve), and returns ``N(R̂, H⁻¹)``.

Its use is as NUTS's kinetic energy (``run_nuts(inverse_mass_matrix=H⁻¹)``) and for
over-dispersed starts (:func:`laplace_start`): neither changes the target, which stays the
exact BIRL posterior, but where the likelihood's curvature spans orders of magnitude (the
on-ramp merge: eigenvalues from 0.03 to 10⁴ at 625 states) an adapted diagonal mass leaves
NUTS at its tree-depth cap, while the whitened posterior is crossed in a few dozen leapfrog
steps. Eigenvalues of ``H`` below the prior precision's least eigenvalue (negative curvature
of a continuous-action likelihood's emission mixture) are raised to it, so ``H⁻¹`` is
positive definite and never wider than the prior.
"""

from __future__ import annotations

import time
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import numpyro.distributions as dist
import scipy.optimize
from numpyro.infer.util import initialize_model

from birl.models.demonstrations import Demonstrations
from birl.models.likelihood import log_likelihood, reward_prior
from birl.models.mdp import optimal_q, policy_evaluation
from birl.models.problem import Problem

__all__ = ["LaplaceApproximation", "laplace_approximation", "laplace_start"]

LAPLACE_PRIORS = ("gaussian", "gp")
"""The priors whose unconstrained space is the reward itself."""


class LaplaceApproximation(NamedTuple):
    """``N(mode, covariance)``: the outcome of :func:`laplace_approximation`."""

    mode: np.ndarray
    """(S,) the MAP reward ``R̂`` (a local maximum of the posterior)."""
    covariance: np.ndarray
    """(S, S) ``H⁻¹``, with ``H``'s eigenvalues floored at the prior precision's least."""
    policy: np.ndarray
    """(S,) int — the optimal policy at ``R̂``, held fixed for the Hessian."""
    log_posterior: float
    """``log p(R̂) + log p(D | R̂)`` (the prior density normalised, the posterior not)."""
    eigenvalues: tuple
    """(least, largest) eigenvalue of ``H`` before the floor."""
    floored: int
    """How many eigenvalues were raised to the floor."""
    iterations: int
    """L-BFGS iterations."""
    wall_s: float


def laplace_approximation(
    problem: Problem,
    demos: Demonstrations,
    *,
    prior: str = "gp",
    sigma: float = 1.0,
    gp=None,
    alpha: float = 1.0,
    max_iter: int = 2000,
    init=None,
) -> LaplaceApproximation:
    """The Laplace approximation of the BIRL posterior under a Gaussian or GP prior.

    Parameters
    ----------
    problem, demos
        The lifted MDP and the expert's pairs.
    prior : {"gp", "gaussian"}
        The reward prior (:func:`birl.models.reward_prior`); ``sigma`` or ``gp`` its scale.
    alpha : float
        The expert's rationality (fixed).
    max_iter : int
        L-BFGS iterations at most.
    init : array (S,), optional
        The optimiser's start (default zero, the prior's mean).

    Returns
    -------
    LaplaceApproximation

    Examples
    --------
    >>> import numpy as np
    >>> from birl.models import Demonstrations, Problem
    >>> T = np.zeros((2, 2, 2)); T[:, 0, 0] = 1.0; T[:, 1, 1] = 1.0
    >>> p = Problem.from_tabular(T, gamma=0.9)
    >>> d = Demonstrations(states=np.array([0, 1, 1]), actions=np.array([1, 1, 1]))
    >>> lap = laplace_approximation(p, d, prior="gaussian", alpha=2.0)
    >>> bool(lap.mode[1] > lap.mode[0]), lap.covariance.shape, lap.policy.tolist()
    (True, (2, 2), [1, 1])
    """
    from birl.inference.nuts import _traced_demos, nuts_model

    if prior not in LAPLACE_PRIORS:
        raise ValueError(
            f"laplace_approximation needs a prior whose support is all of R^S, one of "
            f"{LAPLACE_PRIORS}; got prior={prior!r}"
        )
    if isinstance(alpha, dist.Distribution):
        raise ValueError("laplace_approximation needs a fixed alpha (a float); got a hyperprior")
    if isinstance(max_iter, bool) or not isinstance(max_iter, int) or max_iter < 1:
        raise ValueError(f"max_iter must be a positive integer; got {max_iter!r}")
    start = time.perf_counter()
    n, dtype = problem.num_states, problem.transition.dtype
    traced = _traced_demos(problem, demos)
    kwargs = dict(prior=prior, sigma=sigma, gp=gp, alpha=float(alpha))
    model = partial(nuts_model, problem, **kwargs)
    _, potential_gen, _, _ = initialize_model(
        jax.random.key(0), model, model_args=(traced,), dynamic_args=True
    )
    potential = potential_gen(traced)
    value_and_grad = jax.jit(jax.value_and_grad(lambda r: potential({"reward": r})))

    def objective(x):
        v, g = value_and_grad(jnp.asarray(x, dtype))
        return float(v), np.asarray(g, np.float64)

    x0 = np.zeros(n) if init is None else np.asarray(init, np.float64).reshape(n)
    res = scipy.optimize.minimize(objective, x0, jac=True, method="L-BFGS-B",
                                  options=dict(maxiter=max_iter))  # fmt: skip
    mode = jnp.asarray(res.x, dtype)
    policy = jnp.argmax(optimal_q(problem, mode), axis=1)
    log_prior = reward_prior(n, prior=prior, sigma=sigma, gp=gp, features=problem.features,
                             dtype=dtype).log_prob  # fmt: skip

    def negative_log_posterior(r):  # Q* with the policy held at the mode's: linear in r
        q = problem.q_values(r, policy_evaluation(problem, policy, r))
        return -(log_prior(r) + log_likelihood(problem, demos, q, alpha=float(alpha)))

    h = np.asarray(jax.jit(jax.hessian(negative_log_posterior))(mode), np.float64)
    hp = np.asarray(jax.jit(jax.hessian(lambda r: -log_prior(r)))(mode), np.float64)
    eig, vec = np.linalg.eigh(0.5 * (h + h.T))
    floor = float(np.linalg.eigvalsh(0.5 * (hp + hp.T)).min())
    floored = int(np.sum(eig < floor * (1 - 1e-6)))
    cov = (vec / np.maximum(eig, floor)) @ vec.T
    return LaplaceApproximation(
        mode=np.asarray(mode, np.float64),
        covariance=0.5 * (cov + cov.T),
        policy=np.asarray(policy),
        log_posterior=-float(res.fun),
        eigenvalues=(float(eig.min()), float(eig.max())),
        floored=floored,
        iterations=int(res.nit),
        wall_s=time.perf_counter() - start,
    )


def laplace_start(laplace: LaplaceApproximation, num_chains: int, seed: int = 0,
                  scale: float = 2.0) -> np.ndarray:  # fmt: skip
    """(num_chains, S) over-dispersed starts ``R̂ + scale · L ε``, ``L Lᵀ = H⁻¹``, ``ε ~ N(0, I)``.

    ``scale = 2`` starts the chains twice as spread as the approximation, as R-hat's
    over-dispersed starts should be.

    >>> lap = LaplaceApproximation(np.zeros(2), np.eye(2), np.zeros(2, int), 0.0, (1, 1), 0, 1, 0)
    >>> laplace_start(lap, 3).shape
    (3, 2)
    """
    if isinstance(num_chains, bool) or not isinstance(num_chains, int) or num_chains < 1:
        raise ValueError(f"num_chains must be a positive integer; got {num_chains!r}")
    if not float(scale) > 0:
        raise ValueError(f"scale must be positive; got {scale!r}")
    chol = np.linalg.cholesky(laplace.covariance)
    eps = np.random.default_rng(seed).standard_normal((num_chains, len(laplace.mode)))
    return laplace.mode + float(scale) * eps @ chol.T


def given_start_and_mass(problem, init_params, inverse_mass_matrix, num_chains, alpha,
                         continue_from):  # fmt: skip
    """``init_params`` and ``inverse_mass_matrix`` of :func:`birl.inference.run_nuts` checked and
    cast to the problem's dtype (``None`` where not given)."""
    if init_params is None and inverse_mass_matrix is None:
        return None, None
    if isinstance(alpha, dist.Distribution):
        raise ValueError(
            "init_params and inverse_mass_matrix cover the reward only; they cannot be used "
            f"with a hyperprior on alpha (got alpha={type(alpha).__name__}(...))"
        )
    n, dtype = problem.num_states, problem.transition.dtype
    start = mass = None
    if init_params is not None:
        start = np.asarray(init_params, dtype=np.float64)
        if continue_from is None and start.shape != (num_chains, n):
            raise ValueError(
                f"init_params must have shape (num_chains, S) = ({num_chains}, {n}); got "
                f"{start.shape}"
            )
        if not np.all(np.isfinite(start)):
            raise ValueError("init_params must be finite")
        start = jnp.asarray(start, dtype)
    if inverse_mass_matrix is not None:
        m = np.asarray(inverse_mass_matrix, dtype=np.float64)
        if m.shape not in ((n,), (n, n)):
            raise ValueError(
                f"inverse_mass_matrix must have shape (S,) or (S, S) with S = {n}; got {m.shape}"
            )
        if not np.all(np.isfinite(m)) or (m.ndim == 1 and np.any(m <= 0)):
            raise ValueError("inverse_mass_matrix must be finite and positive (definite)")
        if m.ndim == 2:
            if not np.allclose(m, m.T, rtol=1e-6, atol=1e-12):
                raise ValueError("inverse_mass_matrix must be symmetric")
            try:
                np.linalg.cholesky(m)
            except np.linalg.LinAlgError:
                raise ValueError("inverse_mass_matrix must be positive definite") from None
        mass = jnp.asarray(m, dtype)
    return start, mass
