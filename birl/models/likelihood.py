"""The BIRL likelihood and its NumPyro model function.

Expert model (Boltzmann over candidate distributions, then the action from the chosen one):

    P(Δ_k | s, R) = softmax_k(α Q*(s, Δ_k; R))
    p(a | s, R)   = Σ_k P(Δ_k | s, R) · φ_σ(a − μ_k)

and for a discrete-action problem ``P(a | s, R) = softmax_a(α Q*(s, a; R))``
(Ramachandran & Amir 2007, eq. 3). The log likelihood of ``D = {(s_i, a_i)}`` is
``Σ_i log p(a_i | s_i, R)``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpyro
import numpyro.distributions as dist
from jax.scipy.special import logsumexp
from numpyro.distributions import constraints

from birl._validate import check_positive
from birl.models.demonstrations import Demonstrations
from birl.models.gp_prior import GPPrior
from birl.models.mdp import optimal_q
from birl.models.problem import Problem

__all__ = ["birl_model", "log_likelihood", "reward_prior", "PRIORS"]

PRIORS = ("uniform", "gaussian", "gp")


def _positive(name, value):
    return check_positive(name, value)


def reward_prior(
    num_states: int,
    *,
    prior: str = "uniform",
    r_max: float = 1.0,
    sigma=1.0,
    gp: GPPrior | None = None,
    features=None,
    dtype=None,
):
    """The prior over ``R ∈ ℝ^S``.

    * ``"uniform"``: uniform on ``[-r_max, r_max]^S``;
    * ``"gaussian"``: ``N(0, sigma² I)``;
    * ``"gp"``: ``N(0, K)`` with ``K`` the ARD RBF kernel of ``gp`` (a
      :class:`~birl.models.gp_prior.GPPrior`; default ``GPPrior()``) over ``features``
      (S, F) — a ``MultivariateNormal`` with the float64 Cholesky factor of ``K`` cast to
      ``dtype`` (default float32, float64 under x64).
    """
    if gp is not None and prior != "gp":
        raise ValueError(
            f"gp= is only used with prior='gp'; got prior={prior!r}. Pass prior='gp' or drop gp="
        )
    if prior == "uniform":
        r = _positive("r_max", r_max)
        return dist.Uniform(-r, r).expand([num_states]).to_event(1)
    if prior == "gaussian":
        s = _positive("sigma", sigma)
        return dist.Normal(0.0, s).expand([num_states]).to_event(1)
    if prior == "gp":
        gp = GPPrior() if gp is None else gp
        if not isinstance(gp, GPPrior):
            raise TypeError(f"gp must be a GPPrior; got {type(gp).__name__}")
        x = gp.resolve_features(features)
        if x.shape[0] != num_states:
            raise ValueError(
                f"the GP prior's features have {x.shape[0]} rows; expected one per state, "
                f"S = {num_states}"
            )
        dtype = jnp.zeros(()).dtype if dtype is None else dtype
        return gp.distribution(x, dtype)
    raise ValueError(f"unknown prior {prior!r}; expected one of {PRIORS}")


def log_likelihood(problem: Problem, demos: Demonstrations, q_values, alpha: float = 1.0):
    """``Σ_i log p(a_i | s_i, R)`` given ``Q*`` of shape (S, K).

    >>> import numpy as np, jax.numpy as jnp
    >>> T = np.zeros((1, 2, 1)); T[0, :, 0] = 1.0
    >>> p = Problem.from_tabular(T, gamma=0.5)
    >>> d = Demonstrations(states=np.array([0]), actions=np.array([1]))
    >>> float(log_likelihood(p, d, jnp.array([[0.0, np.log(3.0)]]), alpha=1.0))  # log 3/4
    -0.28768...
    """
    states, actions = demos.pairs()
    q_values, states = jnp.asarray(q_values), jnp.asarray(states)
    # Rows are normalised independently, so gathering the pairs' rows before or after
    # normalising gives the same numbers: normalise whichever is smaller, the N gathered rows
    # or the S rows of Q (N·K against S·K exponentials; static shapes, so a static choice).
    if states.shape[0] < q_values.shape[0]:
        logp = jax.nn.log_softmax(alpha * q_values[states], axis=-1)
    else:
        logp = jax.nn.log_softmax(alpha * q_values, axis=-1)[states]
    if problem.is_continuous:
        return jnp.sum(logsumexp(logp + demos.log_emission(problem), axis=-1))
    # jnp, not np: inside a compiled chain (``run_policywalk``) the actions are traced
    a = jnp.asarray(actions).astype(jnp.int32)
    return jnp.sum(jnp.take_along_axis(logp, a[:, None], axis=-1))


def birl_model(
    problem: Problem,
    demos: Demonstrations,
    *,
    prior: str = "uniform",
    r_max: float = 1.0,
    sigma: float = 1.0,
    alpha=1.0,
    q_values=None,
    gp: GPPrior | None = None,
    q_fn=None,
):
    """NumPyro model of BIRL: ``R ~ prior``, demonstrations scored by the Boltzmann likelihood.

    Sample site ``"reward"`` (shape ``(S,)``), sample site ``"alpha"`` when ``alpha`` is a
    distribution, and factor ``"demonstrations"``.

    Parameters
    ----------
    problem, demos
        The lifted MDP and the expert's pairs (validated against each other).
    prior : {"uniform", "gaussian", "gp"}
        Uniform on the box ``[-r_max, r_max]^S``, ``N(0, sigma² I)``, or the Gaussian-process
        prior ``N(0, K)`` over the problem's features (``Problem(features=...)``), ``K`` the ARD
        RBF kernel of ``gp`` (:mod:`birl.models.gp_prior`).
    alpha : float or numpyro.distributions.Distribution
        The expert's rationality (inverse temperature), positive. A float fixes it; a
        distribution with positive support (e.g. ``dist.LogNormal(jnp.log(5.0), 1.0)``) is a
        hyperprior, and ``alpha`` becomes a sample site of the model. ``α`` and the reward's
        scale trade off (``α·Q*(R) = Q*(α·R)``): only the reward prior (its box ``r_max`` or
        its scale ``sigma``) and the hyperprior pin the product, so a vague hyperprior with a
        Gaussian reward prior leaves a ridge the chains can drift along.
    q_values : array (S, K), optional
        ``Q*`` for the sampled reward. PolicyWalk passes its cached optimal policy's values;
        when omitted the model solves the MDP itself (``q_fn``), so it can be used on its own
        with ``numpyro.infer.util.log_density``, ``Predictive`` or NUTS.
    gp : GPPrior, optional
        The GP prior's hyperparameters (``prior="gp"`` only; default ``GPPrior()``).
    q_fn : callable, optional
        ``q_fn(problem, reward) -> Q*`` used when ``q_values`` is omitted (default
        :func:`birl.models.optimal_q`, policy iteration; NUTS uses a solver with a cheap
        custom derivative).
    """
    if not isinstance(problem, Problem):
        raise TypeError(f"birl_model's first argument must be a birl Problem; got {type(problem)}")
    if not isinstance(demos, Demonstrations):
        raise TypeError(f"birl_model's second argument must be Demonstrations; got {type(demos)}")
    alpha_prior = alpha if isinstance(alpha, dist.Distribution) else None
    if alpha_prior is None:
        alpha = _positive("alpha", alpha)
    elif alpha_prior.batch_shape != () or alpha_prior.event_shape != ():
        raise ValueError(
            f"an alpha hyperprior must be a scalar distribution; got batch shape "
            f"{alpha_prior.batch_shape} and event shape {alpha_prior.event_shape}"
        )
    elif alpha_prior.support is not constraints.positive:
        raise ValueError(
            f"an alpha hyperprior needs positive support (e.g. dist.LogNormal, dist.Gamma); "
            f"got {type(alpha_prior).__name__} with support {alpha_prior.support}"
        )
    if not isinstance(demos.states, jax.core.Tracer):
        demos.validate(problem)
    if gp is not None and not isinstance(gp, GPPrior):
        raise TypeError(f"gp must be a GPPrior; got {type(gp).__name__}")
    if prior == "gp" and problem.features is None and (gp is None or gp.features is None):
        raise ValueError(
            "prior='gp' needs state features: build the problem with Problem(features=...) "
            "of shape (S, F), e.g. Problem.from_tabular(T, features=X), or pass "
            "gp=GPPrior(features=...)"
        )
    fn = reward_prior(
        problem.num_states,
        prior=prior,
        r_max=r_max,
        sigma=sigma,
        gp=gp,
        features=problem.features,
        dtype=problem.transition.dtype,
    )
    reward = numpyro.sample("reward", fn)
    if alpha_prior is not None:
        alpha = numpyro.sample("alpha", alpha_prior)
    if q_values is None:
        q_values = (optimal_q if q_fn is None else q_fn)(problem, reward)
    numpyro.factor("demonstrations", log_likelihood(problem, demos, q_values, alpha))
