"""Bayesian IRL of a car follower with a reward over continuous features.

The reward ``R(x, a) = wᵀ φ(x, a)`` and its ``H``-second look-ahead are
:mod:`birl.domains.carfollowing_features`'s; the likelihood of a demonstrated acceleration is
Boltzmann over the 35 candidates, ``p(a | x, w) = softmax_a(wᵀ φ̃(x, a))`` with ``φ̃`` the
features standardised on the training demonstrations (the rationality α is the scale of
``w``), and the prior is ``w ~ N(0, σ_w² I)``. The posterior is sampled by NUTS (numpyro:
``num_chains`` chains from over-dispersed starts, extended by rounds of ``num_samples`` draws
until the worst rank-normalised split R-hat ≤ ``rhat_max`` and the least bulk ESS ≥
``ess_min``, or ``max_samples``), in the coordinates that whiten the Laplace approximation
(:func:`laplace`; the same posterior, near-standard-normal, which NUTS crosses in a few steps
where the raw weights' strong correlations make it hit its tree cap).

**What is chosen from the data, and how.** The decision interval (``hold`` frames), the
look-ahead ``H``, the prior scale ``σ_w`` and whether the reward has the three features of
the recent past (``history``: the jerk term and the look-ahead behind an accelerating
leader, :data:`~birl.domains.carfollowing_features.HISTORY_FEATURE_NAMES`) are chosen by
``inner_folds``-fold cross-validation **over the training pairs only**: for each setting, the MAP
weights of the other folds' pairs drive each held-out follower behind its real leader, and
the setting with the lowest mean gap RMSE over the held-out segments wins (ties: the first
in grid order). The posterior is then sampled on all training pairs with that setting.

**Feasible candidates.** A candidate that would put the follower into its leader within
``H`` s behind a leader that keeps its current acceleration is never chosen
(:func:`~birl.domains.carfollowing_features.feasible_candidates`): the Boltzmann likelihood
and the driving policy both run over the feasible candidates only, and a demonstration
whose own action is infeasible (a measured near-collision) is left out of the likelihood
(the count is in ``convergence["infeasible_demonstrations"]``). Fits saved before this rule
(``feasible`` false in ``fit.json``) drive as they were fitted.

**How it drives.** The posterior predictive policy: at each decision, the Boltzmann
action distributions of ``predictive_draws`` posterior draws (evenly spaced over the chains)
are averaged and the follower takes their mean acceleration, held for ``hold`` frames. With
``history`` the controller remembers the speed it had at its previous decision (its own
``a_prev``, as in the demonstrations) and reads the replayed leader's speeds of the last
0.5 s (``a_lead``); nothing after the decision frame is read.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import pandas as pd

from birl._validate import check_int, check_positive
from birl.domains.carfollowing import segment_episodes
from birl.domains.carfollowing_features import (
    CANDIDATES,
    feasible_candidates,
    feature_demonstrations,
    feature_names,
    lead_acceleration,
    lookahead_features,
)
from birl.domains.idm import evaluate_followers

__all__ = [
    "DEFAULT_FEATURES",
    "FEATURE_METHOD",
    "FeatureBIRLConfig",
    "FeatureFollower",
    "fit_feature_follower",
]

FEATURE_METHOD = "BIRL (continuous features)"
"""Method name of the continuous-feature follower in the car-following tables."""


@dataclass(frozen=True, kw_only=True)
class FeatureBIRLConfig:
    """Settings of :func:`fit_feature_follower` (the grids are searched by inner CV)."""

    holds: tuple = (5, 10)
    """Decision intervals searched, in 0.1 s frames."""
    horizons: tuple = (1.0, 2.0)
    """Look-ahead horizons ``H`` searched (s)."""
    prior_sds: tuple = (0.5, 5.0)
    """Prior scales ``σ_w`` searched (on the standardised features)."""
    histories: tuple = (False, True)
    """Whether the reward has the features of the recent past, searched."""
    inner_folds: int = 3
    num_chains: int = 4
    num_warmup: int = 300
    num_samples: int = 500
    """Draws per chain of the first round (and of each further round, up to ``max_samples``)."""
    max_samples: int = 2500
    rhat_max: float = 1.01
    ess_min: float = 400.0
    predictive_draws: int = 100

    def __post_init__(self):
        for name in ("holds", "horizons", "prior_sds", "histories"):
            values = tuple(getattr(self, name))
            if not values:
                raise ValueError(f"{name} must hold at least one value; got {values}")
            object.__setattr__(self, name, values)
        for h in self.holds:
            check_int("holds", h)
        for x in (*self.horizons, *self.prior_sds):
            check_positive("horizons/prior_sds", x)
        for h in self.histories:
            if not isinstance(h, bool | np.bool_):
                raise TypeError(f"histories must hold booleans; got {h!r}")
        check_int("inner_folds", self.inner_folds, 2)
        check_int("num_chains", self.num_chains, 2)
        check_int("num_samples", self.num_samples, 4)
        check_int("max_samples", self.max_samples, self.num_samples)
        check_int("num_warmup", self.num_warmup, 0)
        check_int("predictive_draws", self.predictive_draws, 1)


DEFAULT_FEATURES = FeatureBIRLConfig()
"""The settings ``birl carfollowing fit`` uses (``--features``)."""


@dataclass(frozen=True, eq=False)
class FeatureFollower:
    """A fitted continuous-feature follower: the chosen setting and the posterior of ``w``."""

    hold: int
    horizon: float
    prior_sd: float
    loc: np.ndarray
    """(F,) — feature means on the training demonstrations."""
    scale: np.ndarray
    """(F,) — feature standard deviations there (``w`` acts on ``(φ − loc) / scale``)."""
    draws: np.ndarray
    """(chains, draws, F) — posterior draws of ``w``."""
    convergence: dict
    selection: pd.DataFrame
    """The inner cross-validation: one row per setting (``hold``, ``horizon``, ``prior_sd``,
    ``history``, ``mean_rmse_gap_m``, ``median_rmse_gap_m``, ``segments``, ``chosen``)."""
    demonstrations: int = 0
    predictive_draws: int = 100
    """Posterior draws the driving policy averages (:attr:`FeatureBIRLConfig.predictive_draws`)."""
    history: bool = False
    """Whether the reward has the features of the recent past."""
    feasible: bool = False
    """Whether the choice runs over the feasible candidates only (every fit of this version)."""

    def predictive_weights(self, num: int | None = None) -> np.ndarray:
        """(D, F) weights on the raw features of ``num`` draws evenly spaced over all chains
        (default ``len`` of all draws)."""
        flat = self.draws.reshape(-1, self.draws.shape[-1])
        if num is not None and num < len(flat):
            flat = flat[np.unique(np.linspace(0, len(flat) - 1, int(num)).astype(int))]
        return flat / self.scale

    def controller(self, st):
        """The posterior predictive follower behind the replayed leaders of ``st`` (the
        padded arrays of :func:`~birl.domains.idm.stack_episodes`), averaging
        ``predictive_draws`` draws."""
        weights = self.predictive_weights(self.predictive_draws)
        return _controller(weights, self.horizon, st, history=self.history,
                           feasible=self.feasible)  # fmt: skip

    def meta(self) -> dict:
        """What ``fit.json`` keeps (the arrays go to ``fit.npz``)."""
        return dict(hold=int(self.hold), horizon=float(self.horizon),
                    prior_sd=float(self.prior_sd), convergence=self.convergence,
                    demonstrations=int(self.demonstrations),
                    feature_names=list(feature_names(self.history)), history=bool(self.history),
                    feasible=bool(self.feasible),
                    predictive_draws=int(self.predictive_draws),
                    selection=self.selection.to_dict(orient="records"))  # fmt: skip

    def arrays(self) -> dict:
        return dict(features_loc=self.loc, features_scale=self.scale, features_draws=self.draws)

    @classmethod
    def from_saved(cls, meta: dict, arrays: dict) -> FeatureFollower:
        names, history = meta.get("feature_names"), bool(meta.get("history", False))
        if names != list(feature_names(history)):
            raise ValueError(
                f"the saved continuous-feature follower has features {names}; this version "
                f"computes {list(feature_names(history))}: refit it"
            )
        return cls(hold=int(meta["hold"]), horizon=float(meta["horizon"]),
                   prior_sd=float(meta["prior_sd"]), loc=arrays["features_loc"],
                   scale=arrays["features_scale"], draws=arrays["features_draws"],
                   convergence=meta["convergence"], selection=pd.DataFrame(meta["selection"]),
                   demonstrations=int(meta["demonstrations"]),
                   predictive_draws=int(meta["predictive_draws"]), history=history,
                   feasible=bool(meta.get("feasible", False)))  # fmt: skip


def _controller(weights, horizon, st, *, history: bool = False, feasible: bool = True,
                frame_s: float = 0.1):  # fmt: skip
    """``control(k, y, v)``: the mean of the Boltzmann distributions of ``weights`` (D, F).

    With ``history`` it keeps the speed and frame of its previous call (reset at ``k = 0``)
    for ``a_prev``, and reads the replayed leader's past speeds for ``a_lead``."""
    memory = {}

    def control(k, y, v):
        gap = np.nan_to_num(st["y_lead"][:, k] - st["len_lead"][:, k] - y, nan=100.0)
        dv = np.where(np.isnan(st["v_lead"][:, k]), 0.0, v - st["v_lead"][:, k])
        a_lead, past = lead_acceleration(k, st["v_lead"], frame_s), None
        if history:
            if k == 0 or "k" not in memory:
                a_prev = np.zeros_like(v)
            else:
                a_prev = (v - memory["v"]) / ((k - memory["k"]) * frame_s)
            memory.update(k=k, v=np.array(v, float))
            past = (a_prev, a_lead)
        u = lookahead_features(gap, dv, v, CANDIDATES, horizon, past) @ weights.T  # (E, K, D)
        if feasible:
            ok = feasible_candidates(gap, dv, v, CANDIDATES, horizon, a_lead)
            u = np.where(ok[..., None], u, -np.inf)
        u = u - u.max(axis=1, keepdims=True)
        p = np.exp(u)
        p /= p.sum(axis=1, keepdims=True)
        return np.einsum("ekd,k->e", p, CANDIDATES) / weights.shape[0]

    return control


def _standardised(x, horizon, history: bool = False):
    past = (x[:, 3], x[:, 4]) if history else None
    f = lookahead_features(x[:, 0], x[:, 1], x[:, 2], CANDIDATES, horizon, past)
    flat = f.reshape(-1, f.shape[-1])
    loc, scale = flat.mean(0), flat.std(0)
    scale = np.where(scale > 0, scale, 1.0)
    return (f - loc) / scale, loc, scale


def _feasible_demonstrations(segments, hold: int, horizon: float):
    """The demonstrations whose action is feasible: ``(states (N, 5), actions (N,), mask
    (N, K) of their feasible candidates, number left out)``; the states are
    ``feature_demonstrations(..., history=True)``'s (``a_lead`` is needed for the mask
    whether or not the reward has the history features)."""
    x, a = feature_demonstrations(segments, hold, history=True)
    ok = feasible_candidates(x[:, 0], x[:, 1], x[:, 2], CANDIDATES, horizon, x[:, 4])
    keep = ok[np.arange(len(a)), a]
    return x[keep], a[keep], ok[keep], int((~keep).sum())


def _offset(mask):
    """Logit offsets of ``mask`` (N, K): 0 where feasible, −∞ elsewhere (0 without a mask)."""
    return 0.0 if mask is None else np.where(mask, 0.0, -np.inf)


def map_weights(z, actions, prior_sd: float, mask=None) -> np.ndarray:
    """MAP ``w`` of the Boltzmann likelihood on standardised features ``z`` (N, K, F) under
    the prior ``N(0, prior_sd² I)`` (L-BFGS; the log posterior is concave); ``mask`` (N, K)
    bool, optional: the candidates each choice runs over (default all)."""
    from scipy.optimize import minimize

    n = len(actions)
    rows = np.arange(n)
    off = _offset(mask)

    def neg_log_post(w):
        u = z @ w + off
        m = u.max(axis=1, keepdims=True)
        lse = m[:, 0] + np.log(np.exp(u - m).sum(axis=1))
        p = np.exp(u - lse[:, None])
        grad = z[rows, actions] - np.einsum("nk,nkf->nf", p, z)
        value = -(u[rows, actions] - lse).sum() + 0.5 * w @ w / prior_sd**2
        return value, -grad.sum(0) + w / prior_sd**2

    res = minimize(neg_log_post, np.zeros(z.shape[-1]), jac=True, method="L-BFGS-B")
    return res.x


def laplace(z, actions, prior_sd: float, mask=None):
    """The MAP ``ŵ`` and a Cholesky factor ``L`` of the inverse Hessian of the negative log
    posterior there (``H = Σ_n Cov_{p_n}(z_n) + I/σ_w²``, exact for this likelihood)."""
    w = map_weights(z, actions, prior_sd, mask)
    u = z @ w + _offset(mask)
    p = np.exp(u - u.max(axis=1, keepdims=True))
    p /= p.sum(axis=1, keepdims=True)
    mean = np.einsum("nk,nkf->nf", p, z)
    h = np.einsum("nk,nkf,nkg->fg", p, z, z) - mean.T @ mean + np.eye(z.shape[-1]) / prior_sd**2
    return w, np.linalg.cholesky(np.linalg.inv(h))


def _model(z, chosen, prior_sd, centre, tril, mask=None):
    """The posterior of ``w`` in the whitened coordinates ``u`` of ``w = ŵ + L u``
    (:func:`laplace`): an affine map with a constant Jacobian, so the target is the same
    posterior; near-Gaussian in ``u``, which NUTS crosses in a few steps. ``w ~ N(0,
    prior_sd² I)``; the Boltzmann log-likelihood ``Σ_n [w·z_{n,a_n} − log Σ_k exp(w·z_{n,k})]``
    with ``chosen = Σ_n z_{n,a_n}`` precomputed and ``z`` flattened to (N·K, F), which XLA
    computes as one matrix-vector product."""
    import jax
    import numpyro
    import numpyro.distributions as dist
    from numpyro.distributions import constraints

    n, k, f = z.shape
    u = numpyro.sample("u", dist.ImproperUniform(constraints.real_vector, (), (f,)))
    w = numpyro.deterministic("w", centre + tril @ u)
    logits = (z.reshape(n * k, f) @ w).reshape(n, k)
    if mask is not None:  # the infeasible candidates: probability 0, gradient 0
        logits = jax.numpy.where(mask, logits, -jax.numpy.inf)
    log_prior = -0.5 * (w @ w) / prior_sd**2
    numpyro.factor("posterior", log_prior + chosen @ w - jax.nn.logsumexp(logits, axis=-1).sum())


def _sample(z, actions, prior_sd, seed, config: FeatureBIRLConfig, mask=None):
    """NUTS rounds until converged or the cap: draws (C, D, F) and the convergence dict."""
    import jax
    import jax.numpy as jnp
    from numpyro.infer import MCMC, NUTS, init_to_uniform

    from birl.inference.convergence import summarise_convergence

    centre, tril = laplace(z, actions, prior_sd, mask)
    chosen = jnp.asarray(z[np.arange(len(actions)), actions].sum(0), jnp.float32)
    z = jnp.asarray(z, jnp.float32)
    mask = None if mask is None else jnp.asarray(mask)
    args = (z, chosen, float(prior_sd), jnp.asarray(centre, jnp.float32),
            jnp.asarray(tril, jnp.float32), mask)  # fmt: skip
    # Chains start over-dispersed: u uniform in (−2, 2)^F, two Laplace sd's either side.
    kernel = NUTS(_model, init_strategy=init_to_uniform(radius=2.0))
    mcmc = MCMC(kernel, num_warmup=config.num_warmup, num_samples=config.num_samples,
                num_chains=config.num_chains, chain_method="vectorized",
                progress_bar=False)  # fmt: skip
    key = jax.random.key(int(seed))
    mcmc.run(key, *args)
    parts = [np.asarray(mcmc.get_samples(group_by_chain=True)["w"], np.float64)]
    diverging = [np.asarray(mcmc.get_extra_fields(group_by_chain=True)["diverging"])]
    done, rounds = config.num_samples, 1
    while True:
        draws = np.concatenate(parts, axis=1)
        s = summarise_convergence(draws, rhat_max=config.rhat_max, ess_min=config.ess_min)
        more = min(config.num_samples, config.max_samples - done)
        if s.converged or more <= 0:
            break
        mcmc.num_samples = more
        mcmc.post_warmup_state = mcmc.last_state
        mcmc.run(mcmc.post_warmup_state.rng_key, *args)
        parts.append(np.asarray(mcmc.get_samples(group_by_chain=True)["w"], np.float64))
        diverging.append(np.asarray(mcmc.get_extra_fields(group_by_chain=True)["diverging"]))
        done, rounds = done + more, rounds + 1
    divergences = int(sum(int(d.sum()) for d in diverging))
    detail = (
        f"NUTS: {config.num_chains} chains × {done} draws after {config.num_warmup} warm-up "
        f"({rounds} round(s); stopped by "
        f"{'convergence' if s.converged else f'the cap max_samples={config.max_samples}'}), "
        f"{divergences} divergences"
    )
    conv = s.record(num_samples=int(done), num_chains=int(config.num_chains),
                    divergences=divergences, detail=detail, sampler="nuts")  # fmt: skip
    return draws, conv


def _inner_cv(segments: pd.DataFrame, config: FeatureBIRLConfig, seed: int) -> pd.DataFrame:
    """Mean and median held-out gap RMSE of every setting, by MAP fits on the other folds."""
    ids = sorted(segments["pair_id"].unique().tolist())
    folds = min(int(config.inner_folds), len(ids))
    if folds < 2:
        raise ValueError(f"the inner cross-validation needs >= 2 training pairs; got {len(ids)}")
    groups = np.array_split(np.random.default_rng(seed).permutation(len(ids)), folds)
    splits = []
    for g in groups:
        held = {ids[i] for i in g}
        inside = segments["pair_id"].isin(held)
        splits.append((segments.loc[~inside], segment_episodes(segments.loc[inside])))
    rows = []
    grid = itertools.product(config.holds, config.horizons, config.prior_sds, config.histories)
    for hold, horizon, sd, past in grid:
        scores = []
        for train, episodes in splits:
            x, a, mask, _ = _feasible_demonstrations(train, hold, horizon)
            z, _, scale = _standardised(x, horizon, past)
            w = map_weights(z, a, sd, mask)[None] / scale
            make = {"f": lambda st, w=w, h=horizon, p=past: _controller(w, h, st, history=p)}
            m, _ = evaluate_followers(episodes, make, hold=hold)
            scores.append(m["rmse_gap_m"].to_numpy())
        r = np.concatenate(scores)
        rows.append(dict(hold=int(hold), horizon=float(horizon), prior_sd=float(sd),
                         history=bool(past),
                         mean_rmse_gap_m=float(r.mean()), median_rmse_gap_m=float(np.median(r)),
                         segments=len(r)))  # fmt: skip
    table = pd.DataFrame(rows)
    table["chosen"] = False
    table.loc[int(table["mean_rmse_gap_m"].to_numpy().argmin()), "chosen"] = True
    return table


def fit_feature_follower(segments: pd.DataFrame, *, seed: int = 0,
                         config: FeatureBIRLConfig | None = None) -> FeatureFollower:  # fmt: skip
    """Choose the setting by inner CV over ``segments``' pairs, then sample the posterior.

    Parameters
    ----------
    segments : DataFrame
        Training segments (:func:`~birl.domains.carfollowing.load_segments`); nothing else is
        read.
    seed : int
        Seeds the inner folds and the chains (``jax.random.key(seed)``).
    config : FeatureBIRLConfig, optional
    """
    config = FeatureBIRLConfig() if config is None else config
    if not isinstance(config, FeatureBIRLConfig):
        raise TypeError(f"config must be a FeatureBIRLConfig; got {type(config).__name__}")
    table = _inner_cv(segments, config, seed)
    best = table.loc[table["chosen"]].iloc[0]
    hold, horizon, sd = int(best["hold"]), float(best["horizon"]), float(best["prior_sd"])
    past = bool(best["history"])
    x, a, mask, dropped = _feasible_demonstrations(segments, hold, horizon)
    z, loc, scale = _standardised(x, horizon, past)
    draws, conv = _sample(z, a, sd, seed, config, mask)
    conv = dict(conv, infeasible_demonstrations=dropped)
    return FeatureFollower(hold=hold, horizon=horizon, prior_sd=sd, loc=loc, scale=scale,
                           draws=draws, convergence=conv, selection=table,
                           demonstrations=len(a), predictive_draws=config.predictive_draws,
                           history=past, feasible=True)  # fmt: skip
