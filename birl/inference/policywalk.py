"""PolicyWalk: Metropolis–Hastings on a reward lattice with a cached optimal policy.

Ramachandran & Amir (2007), Alg. PolicyWalk; thesis Alg. 9; DESIGN §3. One step:

1. Propose ``R̃``: pick a state ``j`` uniformly, move its lattice coordinate by ±1 (each with
   probability ½), ``R̃ = δ·k̃``. A move outside the prior's box is rejected (the chain repeats
   its sample).
2. Update the cached policy's values for ``R̃`` (rank-1) and, if some ``(s, Δ)`` has
   ``Q^π(s, Δ; R̃) > Q^π(s, π(s); R̃) + tol``, re-solve warm-started from ``π``.
3. Accept ``(R̃, π̃)`` with probability ``min(1, exp(log p(R̃, D) − log p(R, D)))``.

The proposal is symmetric, so this MH chain's stationary distribution is the posterior
restricted to the lattice ``δ·ℤ^S`` (∩ the prior's box).

A factorised prior (uniform, normal) is scored with the whole model every step (O(S)). A full
Gaussian prior ``N(μ, K)`` (a ``MultivariateNormal`` reward site, e.g. the GP prior) would
cost O(S²) per step that way; instead the kernel keeps ``u = P (R − μ)``, ``P = K⁻¹``, and
uses the rank-1 identity for ``R̃ = R + ρ e_j``

    log N(R̃) − log N(R) = −ρ u_j − ½ ρ² P_jj,        u ← u + ρ P[:, j] on acceptance,

so a step scores only the model's other sites (the reward site's O(S²) log-density is left
unused and XLA drops it) and updates ``u`` in O(S). ``u`` and the prior's log density are
recomputed from the exact lattice coordinates every :data:`PRIOR_REFRESH` iterations.
"""

from __future__ import annotations

import math
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
from jax import lax
from numpyro.distributions import constraints
from numpyro.infer.mcmc import MCMCKernel
from numpyro.infer.util import compute_log_probs, log_density

from birl.models.likelihood import _positive
from birl.models.problem import Problem

__all__ = [
    "DualAveragingState",
    "GaussianPrior",
    "GaussianPriorState",
    "PRIOR_REFRESH",
    "PolicyWalk",
    "PolicyWalkInfo",
    "PolicyWalkState",
    "dual_averaging",
    "gaussian_prior_delta",
    "policywalk_kernel",
    "policywalk_step",
]

#: Iterations between recomputations of ``u = P (R − μ)`` from the lattice (full-Gaussian prior).
PRIOR_REFRESH = 1024


class GaussianPriorState(NamedTuple):
    """The incremental prior term of a full-Gaussian reward prior ``N(μ, K)`` (arrays only)."""

    u: jax.Array
    """(S,) — ``P (R − μ)`` with ``P = K⁻¹``, for the chain's current ``R``."""
    log_prior: jax.Array
    """() — ``log N(R; μ, K)``; ``lp`` of the state is this plus the other sites' terms."""


class GaussianPrior(NamedTuple):
    """Constants of a full-Gaussian reward prior, read from the model's ``"reward"`` site."""

    loc: jax.Array
    """(S,) — ``μ``."""
    precision: jax.Array
    """(S, S) — ``P = K⁻¹`` (computed in float64 from the site's Cholesky factor, then cast)."""
    log_norm: jax.Array
    """() — ``−½ log det(2π K)``, so ``log N(R) = log_norm − ½ (R − μ)ᵀ u``."""


def gaussian_prior_delta(u, precision_jj, rho):
    """``log N(R + ρ e_j; μ, K) − log N(R; μ, K) = −ρ u_j − ½ ρ² P_jj``.

    Parameters
    ----------
    u : array ()
        ``(P (R − μ))_j``, the ``j``-th entry of the cached ``u``.
    precision_jj : array ()
        ``P_jj``.
    rho : array ()
        The move ``ρ`` of ``R_j``.

    Examples
    --------
    >>> round(float(gaussian_prior_delta(0.5, 2.0, 0.1)), 6)  # −0.05 − 0.01
    -0.06
    """
    return -rho * u - 0.5 * rho**2 * precision_jj


class DualAveragingState(NamedTuple):
    """Nesterov dual averaging of ``log δ`` (Hoffman & Gelman 2014, Alg. 5), one per group."""

    log_step: jax.Array
    """(G,) — the step used now, ``log δ_t``."""
    log_step_avg: jax.Array
    """(G,) — the weighted average ``log δ̄_t``: the step frozen at the end of warm-up."""
    h_avg: jax.Array
    """(G,) — the running mean of ``target − acceptance``."""
    count: jax.Array
    """(G,) int32 — updates made."""
    mu: jax.Array
    """(G,) — the shrinkage point ``log(10 δ_0)``."""


def dual_averaging(target: float, *, gamma: float = 0.05, t0: float = 10.0, kappa: float = 0.75):
    """Dual-averaging step-size adaptation as pure ``(init, update, final)`` functions.

    ``update(state, group, accept_prob)`` moves ``log δ`` of one group so that its mean
    acceptance approaches ``target``; ``final(state)`` is the averaged ``δ̄`` used once
    warm-up is over. The same shape as BlackJAX's ``dual_averaging_adaptation``.

    >>> init, update, final = dual_averaging(0.3)
    >>> st = init(jnp.array([0.1]))
    >>> st = update(st, 0, 1.0)  # accepted: the step grows
    >>> bool(st.log_step[0] > jnp.log(0.1))
    True
    """

    def init(step):
        log_step = jnp.log(jnp.asarray(step))
        zeros = jnp.zeros_like(log_step)
        return DualAveragingState(
            log_step=log_step,
            log_step_avg=log_step,
            h_avg=zeros,
            count=jnp.zeros(log_step.shape, jnp.int32),
            mu=jnp.log(10.0) + log_step,
        )

    def update(state, group, accept_prob):
        t = (state.count[group] + 1).astype(state.h_avg.dtype)
        eta = 1.0 / (t + t0)
        h = (1.0 - eta) * state.h_avg[group] + eta * (target - accept_prob)
        log_step = state.mu[group] - jnp.sqrt(t) / gamma * h
        w = t ** (-kappa)
        avg = w * log_step + (1.0 - w) * state.log_step_avg[group]
        return DualAveragingState(
            log_step=state.log_step.at[group].set(log_step),
            log_step_avg=state.log_step_avg.at[group].set(avg),
            h_avg=state.h_avg.at[group].set(h),
            count=state.count.at[group].add(1),
            mu=state.mu,
        )

    def final(state):
        return jnp.exp(state.log_step_avg)

    return init, update, final


class PolicyWalkInfo(NamedTuple):
    """What one PolicyWalk iteration did (ArviZ-style names; arrays only)."""

    accept_prob: jax.Array
    """() — MH acceptance probability of the reward proposal (0 outside the box)."""
    is_accepted: jax.Array
    """() bool — whether the reward proposal was accepted."""
    solver_called: jax.Array
    """() bool — the proposal made the cached policy stale (a re-solve)."""
    num_switches: jax.Array
    """() int32 — policy switches made by this iteration's re-solve."""
    alpha_accept_prob: jax.Array
    """() — acceptance probability of the ``log α`` move (0 when ``α`` is fixed)."""


class PolicyWalkState(NamedTuple):
    """State of a PolicyWalk chain (arrays only; the run's constants travel with it)."""

    i: jax.Array
    """() int32 — iteration number."""
    z: dict
    """``{"reward": R}`` (and ``"alpha"`` when ``α`` has a hyperprior) — the current sample."""
    lattice: jax.Array
    """(S,) int32 — lattice coordinates, ``R = steps ⊙ lattice`` once warm-up is over."""
    steps: jax.Array
    """(S,) — the lattice step ``δ_s`` of every state (all equal unless adapted per state)."""
    solver_state: Any
    """The solver's cached policy and values (see the solver's ``*PolicyState``)."""
    lp: jax.Array
    """() — log density ``log p(R, α) + log p(D | R, α)`` of the current sample."""
    num_solver_calls: jax.Array
    """() int32 — re-solves since the chain started (cumulative)."""
    rng_key: jax.Array
    """The chain's PRNG key."""
    info: PolicyWalkInfo
    """What the last iteration did."""
    num_warmup: jax.Array
    """() int32 — warm-up iterations: the steps adapt while ``i < num_warmup``."""
    lower: jax.Array
    """() — lower end of the prior's box (``-inf`` for a real support)."""
    upper: jax.Array
    """() — upper end of the prior's box."""
    max_step: jax.Array
    """() — the largest step the adaptation may choose."""
    adaptation: DualAveragingState | None
    """The step-size adaptation (``None`` when the step is fixed)."""
    alpha_step: jax.Array
    """() — sd of the Gaussian random walk on ``log α``."""
    alpha_adaptation: DualAveragingState | None
    """Adaptation of ``alpha_step`` (``None`` when ``α`` is fixed or not adapted)."""
    prior: GaussianPriorState | None = None
    """The incremental prior term for a full-Gaussian prior; ``None`` for a factorised one."""
    gaussian: GaussianPrior | None = None
    """The full-Gaussian prior's constants (data of the chain, not of the compiled step)."""

    # numpyro reads extra fields as attributes of the state.
    @property
    def accept_prob(self):
        return self.info.accept_prob

    @property
    def is_accepted(self):
        return self.info.is_accepted

    @property
    def solver_called(self):
        return self.info.solver_called

    @property
    def num_switches(self):
        return self.info.num_switches

    @property
    def alpha_accept_prob(self):
        return self.info.alpha_accept_prob

    @property
    def step_size(self):
        """() — the mean lattice step over states (the step itself when it is global)."""
        return jnp.mean(self.steps, axis=-1)


def _is_typed_key(key) -> bool:
    return jnp.issubdtype(jnp.asarray(key).dtype, jax.dtypes.prng_key)


def _bounds_from_site(fn):
    """``(lower, upper)`` of the reward site's support as floats (``±inf`` for ``real``)."""
    support = fn.support
    while isinstance(support, constraints.independent):
        support = support.base_constraint
    if support is constraints.real:
        return -math.inf, math.inf
    lower = getattr(support, "lower_bound", None)
    upper = getattr(support, "upper_bound", None)
    if lower is None or upper is None:
        raise ValueError(
            f"PolicyWalk needs a reward prior with a box or real support; got {support}"
        )
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    if lower.size > 1 and (np.ptp(lower) > 0 or np.ptp(upper) > 0):
        raise ValueError("PolicyWalk needs the same bounds in every state")
    return float(lower.ravel()[0]), float(upper.ravel()[0])


def _check_divides(step: float, lower: float, upper: float):
    if not math.isfinite(lower):
        return
    lo, hi = lower / step, upper / step
    if abs(lo - round(lo)) > 1e-6 or abs(hi - round(hi)) > 1e-6:
        raise ValueError(
            f"step_size {step} does not divide the prior box [{lower:g}, {upper:g}]: the bounds "
            f"are {lo:.4g} and {hi:.4g} steps from 0; expected whole numbers (e.g. step_size "
            f"{upper / max(1, math.ceil(hi)):g})"
        )


def _box_span(lower: float, upper: float) -> float:
    """The length whose divisors are the valid steps of an adapted lattice on the box."""
    if not math.isfinite(lower):
        return math.inf
    if lower == -upper or lower == 0.0 or upper == 0.0:
        return max(abs(lower), abs(upper))
    raise ValueError(
        f"step-size adaptation needs a prior box symmetric about 0 or with one end at 0, so "
        f"that every adapted step divides it; got [{lower:g}, {upper:g}]. Pass "
        f"adapt_step_size=False with a step_size that divides the box"
    )


def _gaussian_from_site(fn, num_states: int, dtype) -> GaussianPrior | None:
    """The constants of a ``MultivariateNormal`` reward site; ``None`` for any other prior."""
    if not isinstance(fn, dist.MultivariateNormal) or fn.batch_shape != ():
        return None
    chol = np.asarray(fn.scale_tril, dtype=np.float64)
    loc = np.broadcast_to(np.asarray(fn.loc, dtype=np.float64), (num_states,))
    li = np.linalg.inv(chol)
    precision = li.T @ li
    precision = 0.5 * (precision + precision.T)
    log_norm = -np.sum(np.log(np.abs(np.diag(chol)))) - 0.5 * num_states * math.log(2 * math.pi)
    return GaussianPrior(
        loc=jnp.asarray(loc, dtype),
        precision=jnp.asarray(precision, dtype),
        log_norm=jnp.asarray(log_norm, dtype),
    )


def _refresh_gaussian(gauss: GaussianPrior, reward) -> GaussianPriorState:
    """``u = P (R − μ)`` and ``log N(R)`` from scratch (O(S²))."""
    x = reward - gauss.loc
    u = gauss.precision @ x
    return GaussianPriorState(u=u, log_prior=gauss.log_norm - 0.5 * jnp.dot(x, u))


#: Target acceptance rate of the ``log α`` random walk (one dimension: Roberts et al. 1997).
ALPHA_TARGET_ACCEPT = 0.44
ADAPT_MODES = (True, False, "global", "per_state")


class PolicyWalk(MCMCKernel):
    """PolicyWalk MCMC kernel for a BIRL model (a ``numpyro.infer.mcmc.MCMCKernel``).

    Parameters
    ----------
    model
        A NumPyro model with a sample site ``"reward"`` whose first argument is a
        :class:`~birl.models.Problem` and that accepts ``q_values=`` (the values of the
        cached optimal policy), e.g. :func:`birl.models.birl_model`. An optional scalar
        sample site ``"alpha"`` (``birl_model(alpha=dist.LogNormal(...))``) is sampled too.
    solver
        The policy solver: :class:`~birl.inference.ExactSolver` or ``TRPOSolver``.
    step_size
        Lattice step ``δ`` of the reward: the initial value when adapted, else fixed, and
        then it must divide the prior's box.
    adapt_step_size : bool or {"global", "per_state"}
        ``True``/``"global"`` (default): during warm-up one ``δ`` is adapted by dual averaging
        towards ``target_accept_prob``; ``"per_state"``: one ``δ_s`` per state, each adapted
        on the proposals that move its state; ``False``: ``δ`` stays fixed.
    target_accept_prob : float
        Acceptance rate the adaptation aims at (default 0.3).
    alpha_step_size : float
        Initial sd of the random walk on ``log α`` (adapted towards 0.44 during warm-up).
    redraw_prob : float
        Share of the coordinate moves that redraw the state's reward uniformly from the box
        (its lattice points after warm-up) instead of moving it by ±δ (default 0.5; bounded
        priors only). The redraw is independent of the current value, so the mixture of the
        two proposals is still symmetric; it moves a state the data leave flat across the
        whole box in one step, where ±δ needs ~(span/δ)² moves. On thesis setting 3 it
        doubled the minimum bulk ESS per second. Only the ±δ moves drive the adaptation.
    shift_move : bool
        Follow every coordinate move by the shift move ``R ± δ·1`` (default ``True``; only
        with a solver that has ``shift``, a factorised prior and a global step).
    max_step_size : float, optional
        The largest adapted step (default: a quarter of the box's span, so that
        ``[-r_max, r_max]`` keeps at least 9 lattice points per state; unbounded for a prior
        on the real line). Single-coordinate moves on a state the data leave flat are
        accepted unless they leave the box, so without a cap the adaptation would coarsen
        the lattice to 3 points to reach its target; the cap bounds the discretisation of
        the posterior instead.

    **Adaptation and detailed balance.** During warm-up the reward moves on the real line
    (``R_j ± δ_t``, a move out of the box rejected) while ``δ_t`` adapts; these iterations are
    discarded and carry no guarantee. On the last warm-up iteration ``δ`` is frozen at its
    dual-averaged value and the reward is snapped to the lattice ``δ·ℤ^S`` ∩ box (an adapted
    ``δ`` need not divide the box: its ends may then lie between lattice points; the solver
    follows, one coordinate at a time, and ``lp`` is recomputed). From then on
    the kernel is a fixed Metropolis–Hastings kernel on the lattice: the proposal (a uniform
    state, ±δ with probability ½ each) is symmetric, so accepting with
    ``min(1, p(R̃ | D) / p(R | D))`` satisfies detailed balance with respect to the posterior
    restricted to the lattice (∩ the box). Per-state steps change nothing in the argument:
    the lattice is ``⊗_s δ_s ℤ`` and each coordinate's move is still symmetric.

    **α.** With an ``"alpha"`` site every iteration is a reward move followed by a
    Metropolis move ``log α̃ = log α + ε·N(0, 1)`` accepted with
    ``min(1, p(R, α̃, D) α̃ / (p(R, α, D) α))`` (the ``α̃/α`` is the Jacobian of the log
    scale). ``Q*`` does not depend on ``α``, so the move costs one likelihood evaluation,
    no solve. ``α`` and the reward's scale trade off (``α·Q*(R) = Q*(α·R)``); the prior's box
    (or variance) and the hyperprior pin the product.

    .. note::
        Run it with ``numpyro.infer.MCMC(PolicyWalk(...), num_warmup=..., num_samples=...,
        num_chains=..., chain_method="sequential")``. Every iteration is recorded, accepted
        or repeated. ``progress_bar=False`` runs the whole chain in one compiled loop and is
        much faster; that loop is compiled once per shape and static options
        (:mod:`birl.inference.policywalk_loop`), so a second ``run`` on a problem of the
        same shapes compiles nothing. Extra fields recorded by default: ``accept_prob``,
        ``is_accepted``, ``lp``, ``solver_called``, ``num_switches``, ``num_solver_calls``,
        ``step_size`` (the mean lattice step), ``alpha_accept_prob``.

    .. note::
        A ``MultivariateNormal`` reward site (``birl_model(prior="gp")``) is scored
        incrementally in O(S) per step (module docstring); ``lp`` stays the full log density
        (its value at the start comes from the whole model). ``μ`` and ``K`` are read from the
        site once, in ``init``, and travel in the chain's state. Its single-coordinate moves
        mix only if ``step_size`` is not large against the conditional sd ``1/√P_jj`` of a
        state (``GPPrior.conditional_sd``): each move costs ``½ (δ √P_jj)²`` nats of prior.

    Examples
    --------
    >>> import jax, numpy as np
    >>> from numpyro.infer import MCMC
    >>> from birl.models import Problem, Demonstrations, birl_model
    >>> from birl.inference import ExactSolver, PolicyWalk
    >>> T = np.zeros((2, 2, 2)); T[:, 0, 0] = 1.0; T[:, 1, 1] = 1.0
    >>> problem = Problem.from_tabular(T, gamma=0.9)
    >>> demos = Demonstrations(states=np.array([0, 1, 1]), actions=np.array([1, 1, 1]))
    >>> mcmc = MCMC(PolicyWalk(birl_model, solver=ExactSolver(), step_size=0.5),
    ...             num_warmup=10, num_samples=20, progress_bar=False)
    >>> mcmc.run(jax.random.key(0), problem, demos, alpha=2.0)
    >>> mcmc.get_samples()["reward"].shape
    (20, 2)
    """

    sample_field = "z"

    def __init__(
        self,
        model,
        *,
        solver,
        step_size: float,
        adapt_step_size=True,
        target_accept_prob: float = 0.3,
        alpha_step_size: float = 0.3,
        max_step_size: float | None = None,
        redraw_prob: float = 0.5,
        shift_move: bool = True,
    ):
        if not callable(model):
            raise TypeError(f"model must be a NumPyro model function; got {model!r}")
        step = _positive("step_size", step_size)
        if not (isinstance(adapt_step_size, bool) or adapt_step_size in ADAPT_MODES[2:]):
            raise ValueError(
                f"adapt_step_size must be True, False, 'global' or 'per_state'; got "
                f"{adapt_step_size!r}"
            )
        target = _positive("target_accept_prob", target_accept_prob)
        if not target < 1:
            raise ValueError(f"target_accept_prob must lie in (0, 1); got {target_accept_prob}")
        for name in ("init", "propose", "q_values"):
            if not callable(getattr(solver, name, None)):
                raise TypeError(
                    f"solver must implement init/propose/q_values (e.g. ExactSolver()); "
                    f"{type(solver).__name__} has no {name}()"
                )
        self._model = model
        self.solver = solver
        self.step_size = step
        self.adapt_step_size = adapt_step_size
        self.per_state = adapt_step_size == "per_state"
        self.target_accept_prob = target
        self.alpha_step_size = _positive("alpha_step_size", alpha_step_size)
        if not (isinstance(redraw_prob, int | float) and 0.0 <= redraw_prob < 1.0):
            raise ValueError(f"redraw_prob must lie in [0, 1); got {redraw_prob!r}")
        self.redraw_prob = float(redraw_prob)
        self.shift_move = bool(shift_move)
        self.max_step_size = (
            None if max_step_size is None else _positive("max_step_size", max_step_size)
        )

    @property
    def model(self):
        return self._model

    @property
    def default_fields(self):
        return (
            "z",
            "accept_prob",
            "is_accepted",
            "lp",
            "solver_called",
            "num_switches",
            "num_solver_calls",
            "step_size",
            "alpha_accept_prob",
        )

    def get_diagnostics_str(self, state):
        return (
            f"acc. prob={float(state.accept_prob):.2f} step={float(state.step_size):.3g} "
            f"solver calls={int(state.num_solver_calls)}"
        )

    def postprocess_fn(self, model_args, model_kwargs):
        return lambda z: z

    # ------------------------------------------------------------------ compiled programs
    def _sample_key(self):
        """What :meth:`sample` depends on besides its arguments (a compiled step's key)."""
        solver = self.solver
        try:
            hash(solver)
        except TypeError:
            solver = ("id", id(solver))
        return (
            type(self),
            self._model,
            solver,
            self.per_state,
            self.target_accept_prob,
            self.redraw_prob,
            self.shift_move,
        )

    def _init_key(self):
        """What :meth:`init` depends on besides its arguments."""
        return (
            *self._sample_key(),
            self.step_size,
            self.adapt_step_size,
            self.alpha_step_size,
            self.max_step_size,
        )

    # ------------------------------------------------------------------ helpers
    @staticmethod
    def _problem(model_args, model_kwargs) -> Problem:
        problem = model_args[0] if model_args else model_kwargs.get("problem")
        if not isinstance(problem, Problem):
            hint = (
                "; pass `model.problem()`, not the model"
                if type(problem).__name__ == "MonteCarloTransitionModel"
                else ""
            )
            raise TypeError(
                "PolicyWalk expects the model's first argument to be a birl Problem; got "
                f"{type(problem).__name__}{hint}"
            )
        return problem

    def _log_density(
        self, model_args, model_kwargs, reward, q, alpha=None, *, without_reward=False
    ):
        """The model's log density at ``reward`` (and ``alpha``); ``without_reward``: the
        other sites only."""
        kwargs = dict(model_kwargs or {})
        kwargs["q_values"] = q
        values = {"reward": reward} if alpha is None else {"reward": reward, "alpha": alpha}
        if not without_reward:
            return log_density(self._model, model_args, kwargs, values)[0]
        # The reward site's log-prob is computed by numpyro but left unused: XLA drops it.
        terms, _ = compute_log_probs(self._model, model_args, kwargs, values)
        return sum((v for name, v in terms.items() if name != "reward"), start=0.0)

    def init(self, rng_key, num_warmup, init_params, model_args, model_kwargs):
        model_kwargs = dict(model_kwargs or {})
        if jnp.ndim(rng_key) > (0 if _is_typed_key(rng_key) else 1):
            # chain_method="vectorized": one state per key, stacked along a leading axis.
            states = [
                self.init(k, num_warmup, init_params, model_args, model_kwargs) for k in rng_key
            ]
            return jax.tree.map(lambda *xs: jnp.stack(xs), *states)
        problem = self._problem(model_args, model_kwargs)
        key_trace, key_init, key_solver, key_alpha, rng_key = jax.random.split(rng_key, 5)
        tr = numpyro.handlers.trace(numpyro.handlers.seed(self._model, key_trace)).get_trace(
            *model_args, **model_kwargs
        )
        if "reward" not in tr or tr["reward"]["type"] != "sample":
            raise ValueError("PolicyWalk needs a model with a sample site named 'reward'")
        fn = tr["reward"]["fn"]
        n = problem.num_states
        if tuple(fn.shape()) != (n,):
            raise ValueError(
                f"the 'reward' site must have shape (S,) = ({n},); got {tuple(fn.shape())}"
            )
        dtype = problem.transition.dtype
        lower, upper = _bounds_from_site(fn)
        step = self.step_size
        max_step = math.inf
        if self.adapt_step_size:
            span = _box_span(lower, upper)
            max_step = span / 4 if self.max_step_size is None else self.max_step_size
            step = min(step, max_step)
        else:
            _check_divides(step, lower, upper)
        lo, hi = (
            (math.ceil(lower / step - 1e-6), math.floor(upper / step + 1e-6))
            if math.isfinite(lower)
            else (-(np.iinfo(np.int32).max // 4), np.iinfo(np.int32).max // 4)
        )
        gaussian = getattr(self, "_gaussian_constants", None)
        if gaussian is None:
            gaussian = _gaussian_from_site(fn, n, dtype)
        if init_params is not None and "reward" in init_params:
            lattice = self._snap(init_params["reward"], n, lo, hi, step)
        elif hi - lo < 10**6:
            lattice = jax.random.randint(key_init, (n,), lo, hi + 1)
        else:
            draw = fn.sample(key_init)
            lattice = jnp.round(draw / step)
        lattice = jnp.asarray(lattice, jnp.int32)
        steps = jnp.full((n,), step, dtype)
        reward = steps * lattice.astype(dtype)
        alpha = None
        if "alpha" in tr and tr["alpha"]["type"] == "sample":
            if init_params is not None and "alpha" in init_params:
                alpha = jnp.asarray(init_params["alpha"], dtype)
            else:  # over-dispersed start: a draw from the hyperprior
                alpha = jnp.asarray(tr["alpha"]["fn"].sample(key_alpha), dtype)
        sstate = self.solver.init(problem, reward, key_solver)
        q = self.solver.q_values(problem, sstate, reward)
        lp = jnp.asarray(self._log_density(model_args, model_kwargs, reward, q, alpha), dtype)
        prior = None
        if gaussian is not None:
            # log N(R) := lp − (other sites), so that lp − log_prior is exactly their sum.
            rest = self._log_density(
                model_args, model_kwargs, reward, q, alpha, without_reward=True
            )
            u = _refresh_gaussian(gaussian, reward).u
            prior = GaussianPriorState(u=u, log_prior=lp - jnp.asarray(rest, dtype))
        da_init, _, _ = dual_averaging(self.target_accept_prob)
        adaptation = None
        if self.adapt_step_size:
            adaptation = da_init(jnp.full((n if self.per_state else 1,), step, dtype))
        alpha_adaptation = None
        if alpha is not None:
            alpha_adaptation = dual_averaging(ALPHA_TARGET_ACCEPT)[0](
                jnp.full((1,), self.alpha_step_size, dtype)
            )
        z = jnp.zeros((), jnp.int32)
        zero = jnp.zeros((), dtype)
        values = {"reward": reward} if alpha is None else {"reward": reward, "alpha": alpha}
        return PolicyWalkState(
            i=z,
            z=values,
            lattice=lattice,
            steps=steps,
            solver_state=sstate,
            lp=lp,
            num_solver_calls=z,
            rng_key=rng_key,
            info=PolicyWalkInfo(zero, jnp.array(False), jnp.array(False), z, zero),
            num_warmup=jnp.asarray(num_warmup, jnp.int32),
            lower=jnp.asarray(lower, dtype),
            upper=jnp.asarray(upper, dtype),
            max_step=jnp.asarray(max_step, dtype),
            adaptation=adaptation,
            alpha_step=jnp.asarray(self.alpha_step_size, dtype),
            alpha_adaptation=alpha_adaptation,
            prior=prior,
            gaussian=gaussian,
        )

    def _snap(self, reward, n, lo, hi, step):
        r = np.asarray(reward, dtype=float)
        if r.shape != (n,):
            raise ValueError(f"init_params['reward'] must have shape ({n},); got {r.shape}")
        k = np.round(r / step)
        if np.any(np.abs(k * step - r) > 1e-6) or np.any((k < lo) | (k > hi)):
            raise ValueError(
                "init_params['reward'] must lie on the lattice step_size·k inside the prior's "
                f"box [{lo * step:g}, {hi * step:g}]; got {r}"
            )
        return k

    def sample(self, state, model_args, model_kwargs):
        problem = self._problem(model_args, model_kwargs)
        gauss = state.gaussian
        step = partial(
            policywalk_step,
            problem=problem,
            solver=self.solver,
            log_density_fn=lambda r, q, a: self._log_density(
                model_args, model_kwargs, r, q, a, without_reward=gauss is not None
            ),
            per_state=self.per_state,
            target_accept_prob=self.target_accept_prob,
            redraw_prob=self.redraw_prob,
            shift_move=self.shift_move,
        )
        if jnp.ndim(state.i) > 0:  # chain_method="vectorized": a leading chain axis
            return jax.vmap(step)(state)
        return step(state)


def policywalk_step(state: PolicyWalkState, **kwargs) -> PolicyWalkState:
    """One PolicyWalk iteration on a state that carries its key (what numpyro drives).

    Splits ``state.rng_key``, runs :func:`policywalk_kernel` and stores its info in the
    state. Keyword arguments as :func:`policywalk_kernel`.
    """
    key, step_key = jax.random.split(state.rng_key)
    new, info = policywalk_kernel(step_key, state, **kwargs)
    return new._replace(rng_key=key, info=info)


def policywalk_kernel(
    rng_key,
    state: PolicyWalkState,
    *,
    problem,
    solver,
    log_density_fn,
    per_state: bool = False,
    target_accept_prob: float = 0.3,
    redraw_prob: float = 0.0,
    shift_move: bool = True,
) -> tuple[PolicyWalkState, PolicyWalkInfo]:
    """One PolicyWalk iteration, ``(rng_key, state) -> (state, info)``, pure and jit-able.

    A move outside the prior's box becomes the null move (``δ = 0``) with acceptance
    probability 0, so the step has no data-dependent branch around the solver's cache (XLA
    then updates it in place).

    ``log_density_fn(reward, q, alpha)`` is the model's log density (``alpha`` is ``None``
    when it is fixed); with a full-Gaussian prior (``state.gaussian``) it must leave the
    reward site out, and the prior term comes from ``state.prior`` by
    :func:`gaussian_prior_delta` in O(S).
    """
    keys = jax.random.split(rng_key, 8)
    k_state, k_sign, k_acc, k_solver, k_alpha, k_alpha_acc, k_redraw, k_pick = keys
    n = problem.num_states
    reward = state.z["reward"]
    alpha = state.z.get("alpha")
    gaussian = state.gaussian
    dtype = reward.dtype
    warm = state.i < state.num_warmup
    # A fixed step moves on its lattice from the start (never ±δ on floats: they drift).
    adapting = warm if state.adaptation is not None else jnp.array(False)

    j = jax.random.randint(k_state, (), 0, n)
    sign = jnp.where(jax.random.bernoulli(k_sign), 1, -1).astype(jnp.int32)
    d_j = state.steps[j]
    candidate = reward[j] + sign.astype(dtype) * d_j
    slack = jnp.where(adapting, jnp.zeros((), dtype), 1e-4 * d_j)  # float rounding of δ·k
    in_box = (candidate >= state.lower - slack) & (candidate <= state.upper + slack)
    sign = jnp.where(in_box, sign, 0)
    lattice = state.lattice.at[j].add(sign)
    continuous_j = reward[j] + sign.astype(dtype) * d_j
    if redraw_prob > 0:
        # The redraw: R_j uniform over the box (its lattice points after warm-up), a
        # proposal independent of R_j and so symmetric; mixed with the ±δ move.
        bounded = jnp.isfinite(state.lower)
        redraw = bounded & (jax.random.uniform(k_redraw, dtype=dtype) < redraw_prob)
        u = jax.random.uniform(k_pick, dtype=dtype)
        lo_j = jnp.ceil(jnp.where(bounded, state.lower, 0.0) / d_j - 1e-4)
        hi_j = jnp.floor(jnp.where(bounded, state.upper, 0.0) / d_j + 1e-4)
        k_new = jnp.clip(jnp.floor(lo_j + u * (hi_j - lo_j + 1.0)), lo_j, hi_j)
        c_new = jnp.where(bounded, state.lower + u * (state.upper - state.lower), 0.0)
        in_box = in_box | redraw
        lattice = jnp.where(redraw, state.lattice.at[j].set(k_new.astype(jnp.int32)), lattice)
        continuous_j = jnp.where(redraw, c_new, continuous_j)
    else:
        redraw = jnp.array(False)
    on_lattice = reward.at[j].set(state.steps[j] * lattice[j].astype(dtype))
    continuous = reward.at[j].set(continuous_j)
    new_reward = jnp.where(adapting, continuous, on_lattice)
    delta = new_reward[j] - reward[j]

    prop, q, sinfo = solver.propose(problem, state.solver_state, new_reward, j, delta, k_solver)
    if gaussian is None:
        lp = jnp.asarray(log_density_fn(new_reward, q, alpha), dtype)
    else:
        d_prior = gaussian_prior_delta(state.prior.u[j], gaussian.precision[j, j], delta)
        new_log_prior = state.prior.log_prior + d_prior
        lp = new_log_prior + jnp.asarray(log_density_fn(new_reward, q, alpha), dtype)
    accept_prob = jnp.where(in_box, jnp.minimum(1.0, jnp.exp(lp - state.lp)), 0.0)
    accept_prob = jnp.where(jnp.isnan(accept_prob), 0.0, accept_prob).astype(dtype)
    accept = jax.random.uniform(k_acc, dtype=dtype) < accept_prob
    commit = getattr(solver, "commit", None)
    if commit is not None:
        sstate = commit(problem, state.solver_state, prop, new_reward, accept)
    else:  # a solver without ``commit`` returns its new state as the proposal
        sstate = jax.tree.map(lambda a, b: jnp.where(accept, a, b), prop, state.solver_state)
    called = jnp.asarray(sinfo.solver_called) & in_box
    lattice = jnp.where(accept, lattice, state.lattice)
    reward = jnp.where(accept, new_reward, reward)
    lp = jnp.where(accept, lp, state.lp)
    prior = state.prior
    if gaussian is not None:
        # P is symmetric: its row j (contiguous) is the column P[:, j]. O(S).
        rho = jnp.where(accept, delta, jnp.zeros((), dtype))
        prior = GaussianPriorState(
            u=prior.u + rho * gaussian.precision[j],
            log_prior=jnp.where(accept, new_log_prior, prior.log_prior),
        )
        prior, lp = _maybe_refresh(gaussian, prior, lp, reward, (state.i + 1) % PRIOR_REFRESH == 0)

    # ------------------------------------------------ shift: R + δ·1 (a solver's ``shift``)
    # The Boltzmann likelihood is invariant to R → R + c·1 (every Q moves by c/(1 − γ)), so
    # the single-coordinate walk crawls along that direction; this symmetric move (all
    # states ±δ, on the lattice after warm-up) crosses it in O(box/δ) steps. A separate MH
    # kernel composed with the coordinate move: the target is unchanged.
    shift = getattr(solver, "shift", None) if shift_move else None
    if shift is not None and gaussian is None and not per_state:
        k_shift, k_shift_acc = jax.random.split(k_alpha)
        k_alpha = jax.random.fold_in(k_alpha, 1)
        s_sign = jnp.where(jax.random.bernoulli(k_shift), 1, -1).astype(jnp.int32)
        d = state.steps[0]
        s_lat = lattice + s_sign
        s_reward = jnp.where(
            adapting, reward + s_sign.astype(dtype) * d, state.steps * s_lat.astype(dtype)
        )
        s_slack = jnp.where(adapting, jnp.zeros((), dtype), 1e-4 * d)
        s_in = jnp.all(s_reward >= state.lower - s_slack) & jnp.all(
            s_reward <= state.upper + s_slack
        )
        s_c = jnp.where(s_in, s_reward[0] - reward[0], jnp.zeros((), dtype))
        s_state = shift(problem, sstate, s_c)
        s_q = solver.q_values(problem, s_state, s_reward)
        s_lp = jnp.asarray(log_density_fn(s_reward, s_q, alpha), dtype)
        s_prob = jnp.where(s_in, jnp.minimum(1.0, jnp.exp(s_lp - lp)), 0.0)
        s_take = jax.random.uniform(k_shift_acc, dtype=dtype) < s_prob
        # Applied again with c = 0 when rejected: no select over the solver's (S, S) cache.
        sstate = shift(problem, sstate, jnp.where(s_take, s_c, jnp.zeros((), dtype)))
        lattice = jnp.where(s_take, s_lat, lattice)
        reward = jnp.where(s_take, s_reward, reward)
        lp = jnp.where(s_take, s_lp, lp)

    # ------------------------------------------------ α: a Metropolis move on log α
    alpha_accept_prob = jnp.zeros((), dtype)
    alpha_step, alpha_adaptation = state.alpha_step, state.alpha_adaptation
    if alpha is not None:
        q_now = solver.q_values(problem, sstate, reward)
        log_a = jnp.log(alpha)
        log_a_new = log_a + alpha_step * jax.random.normal(k_alpha, dtype=dtype)
        a_new = jnp.exp(log_a_new)
        rest = jnp.asarray(log_density_fn(reward, q_now, a_new), dtype)
        lp_a = rest if gaussian is None else prior.log_prior + rest
        alpha_accept_prob = jnp.minimum(1.0, jnp.exp(lp_a - lp + log_a_new - log_a))
        alpha_accept_prob = jnp.where(jnp.isnan(alpha_accept_prob), 0.0, alpha_accept_prob)
        alpha_accept_prob = alpha_accept_prob.astype(dtype)
        take = jax.random.uniform(k_alpha_acc, dtype=dtype) < alpha_accept_prob
        alpha = jnp.where(take, a_new, alpha)
        lp = jnp.where(take, lp_a, lp)
        _, a_update, _ = dual_averaging(ALPHA_TARGET_ACCEPT)
        adapted = a_update(alpha_adaptation, 0, alpha_accept_prob)
        alpha_adaptation = _select(warm, adapted, alpha_adaptation)
        alpha_step = jnp.where(warm, jnp.exp(alpha_adaptation.log_step[0]), alpha_step)
        frozen = jnp.exp(alpha_adaptation.log_step_avg[0])
        alpha_step = jnp.where(state.i + 1 == state.num_warmup, frozen, alpha_step)

    # ------------------------------------------------ step-size adaptation (warm-up only)
    steps, adaptation = state.steps, state.adaptation
    if adaptation is not None:
        _, update, _ = dual_averaging(target_accept_prob)
        adapted = update(adaptation, j if per_state else 0, accept_prob)
        adaptation = _select(adapting & ~redraw, adapted, adaptation)  # ±δ moves only
        now = jnp.minimum(jnp.broadcast_to(jnp.exp(adaptation.log_step), (n,)), state.max_step)
        steps = jnp.where(adapting, now, steps)

    values = {"reward": reward} if alpha is None else {"reward": reward, "alpha": alpha}
    new = state._replace(
        i=state.i + 1,
        z=values,
        lattice=lattice,
        steps=steps,
        solver_state=sstate,
        lp=lp,
        num_solver_calls=state.num_solver_calls + called.astype(jnp.int32),
        alpha_step=alpha_step,
        alpha_adaptation=alpha_adaptation,
        adaptation=adaptation,
        prior=prior,
    )
    if adaptation is not None:
        finishing = state.i + 1 == state.num_warmup
        new = _finish_warmup(new, finishing, problem, solver, log_density_fn, k_solver)
    info = PolicyWalkInfo(
        accept_prob=accept_prob,
        is_accepted=accept,
        solver_called=called,
        num_switches=jnp.asarray(sinfo.num_switches, jnp.int32),
        alpha_accept_prob=alpha_accept_prob,
    )
    return new, info


def _select(pred, a, b):
    return jax.tree.map(lambda x, y: jnp.where(pred, x, y), a, b)


def _finish_warmup(state, due, problem, solver, log_density_fn, rng_key):
    """Freeze the adapted steps and snap the chain onto their lattice, when ``due``.

    The frozen step of each group is its dual-averaged value (at most ``max_step``); the
    reward is rounded onto the lattice ``δ·ℤ`` inside the box; the solver is
    moved there by one single-coordinate proposal per state (each committed), and ``lp`` (and
    a Gaussian prior's cached term) is recomputed from scratch. A while loop of zero or one
    iteration, so that no conditional copies the solver's cache.
    """
    n = problem.num_states
    dtype = state.steps.dtype
    bounded = jnp.isfinite(state.lower)

    def body(carry):
        st, _ = carry
        frozen = jnp.broadcast_to(jnp.exp(st.adaptation.log_step_avg), (n,)).astype(dtype)
        steps = jnp.minimum(frozen, st.max_step)
        big = jnp.asarray(2**30, dtype)
        lo = jnp.where(bounded, jnp.ceil(st.lower / steps - 1e-4), -big)
        hi = jnp.where(bounded, jnp.floor(st.upper / steps + 1e-4), big)
        reward = st.z["reward"]
        lattice = jnp.clip(jnp.round(reward / steps), lo, hi).astype(jnp.int32)
        target = steps * lattice.astype(dtype)

        def move(s, c):
            sst, cur = c
            new = cur.at[s].set(target[s])
            prop, _, _ = solver.propose(problem, sst, new, s, new[s] - cur[s], rng_key)
            commit = getattr(solver, "commit", None)
            if commit is None:
                return prop, new
            return commit(problem, sst, prop, new, jnp.array(True)), new

        sstate, reward = lax.fori_loop(0, n, move, (st.solver_state, reward))
        q = solver.q_values(problem, sstate, reward)
        alpha = st.z.get("alpha")
        rest = jnp.asarray(log_density_fn(reward, q, alpha), dtype)
        prior = st.prior
        if st.gaussian is not None:
            prior = _refresh_gaussian(st.gaussian, reward)
            lp = prior.log_prior + rest
        else:
            lp = rest
        values = dict(st.z, reward=reward)
        st = st._replace(
            z=values, lattice=lattice, steps=steps, solver_state=sstate, lp=lp, prior=prior
        )
        return st, jnp.array(False)

    state, _ = lax.while_loop(lambda c: c[1], body, (state, due))
    return state


def _maybe_refresh(gaussian: GaussianPrior, prior: GaussianPriorState, lp, reward, due):
    """Recompute ``u`` and ``log N(R)`` from scratch when ``due``, shifting ``lp`` to match.

    A while loop of zero or one iteration (not a conditional): under ``vmap`` it stays one
    O(S²) product per :data:`PRIOR_REFRESH` iterations instead of one per step.
    """

    def body(c):
        pr, lp_, _ = c
        fresh = _refresh_gaussian(gaussian, reward)
        return fresh, lp_ + (fresh.log_prior - pr.log_prior), jnp.array(False)

    prior, lp, _ = lax.while_loop(lambda c: c[2], body, (prior, lp, due))
    return prior, lp


# ``MCMC(PolicyWalk(...), progress_bar=False)`` runs its chains by the compiled programs of
# :mod:`birl.inference.policywalk_loop` (imported for that effect).
from birl.inference import policywalk_loop as _policywalk_loop  # noqa: E402, F401
