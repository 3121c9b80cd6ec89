"""PolicyWalk: Metropolis–Hastings on a reward lattice with a cached optimal policy.

Ramachandran & Amir (2007), Alg. PolicyWalk; thesis Alg. 9. One step:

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

The pure kernel (:func:`policywalk_kernel`, :class:`PolicyWalkState`,
:class:`PolicyWalkInfo`, dual averaging, the Gaussian prior's incremental terms) lives in
:mod:`birl.inference.policywalk_core`; this module holds the NumPyro ``MCMCKernel`` over it
and re-exports those names.
"""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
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


from birl.inference.policywalk_core import (  # noqa: F401  (re-exported)
    ALPHA_TARGET_ACCEPT,
    PRIOR_REFRESH,
    DualAveragingState,
    GaussianPrior,
    GaussianPriorState,
    PolicyWalkInfo,
    PolicyWalkState,
    _bounds_from_site,
    _box_span,
    _check_divides,
    _finish_warmup,
    _gaussian_from_site,
    _is_typed_key,
    _maybe_refresh,
    _refresh_gaussian,
    _select,
    dual_averaging,
    gaussian_prior_delta,
    policywalk_kernel,
    policywalk_step,
)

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


# ``MCMC(PolicyWalk(...), progress_bar=False)`` runs its chains by the compiled programs of
# :mod:`birl.inference.policywalk_loop` (imported for that effect).
from birl.inference import policywalk_loop as _policywalk_loop  # noqa: E402, F401
