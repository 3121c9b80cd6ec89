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

import jax
import jax.numpy as jnp
from numpyro.infer.mcmc import MCMCKernel

from birl.inference import _compile_ahead
from birl.inference.policywalk_build import PolicyWalkAlgorithm, build_policywalk, empty_info
from birl.inference.solvers.protocol import PolicySolver
from birl.models.likelihood import _positive

__all__ = [
    "DualAveragingState",
    "GaussianPrior",
    "GaussianPriorState",
    "KernelState",
    "PRIOR_REFRESH",
    "PolicyWalk",
    "PolicyWalkAlgorithm",
    "PolicyWalkInfo",
    "PolicyWalkState",
    "build_policywalk",
    "dual_averaging",
    "gaussian_prior_delta",
    "policywalk_kernel",
    "policywalk_step",
]


from birl.inference.policywalk_core import (  # noqa: F401  (re-exported: __all__)
    PRIOR_REFRESH,
    DualAveragingState,
    GaussianPrior,
    GaussianPriorState,
    KernelState,
    PolicyWalkInfo,
    PolicyWalkState,
    _is_typed_key,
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
        whole box in one step, where ±δ needs ~(span/δ)² moves (its effect on the ESS per
        second is measured by ``benchmarks/ess.py``). Only the ±δ moves drive the
        adaptation.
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
    ``δ`` need not divide the box: its ends may then lie between lattice points; that
    iteration makes no proposal: the solver follows one coordinate at a time, each a forced
    move through the step's own ``propose``/``commit``, and ``lp`` follows). From then on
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
        if not isinstance(solver, PolicySolver):
            missing = [m for m in ("init", "propose", "commit", "q_values")
                       if not callable(getattr(solver, m, None))]  # fmt: skip
            raise TypeError(
                f"solver must implement the PolicySolver protocol init/propose/commit/q_values "
                f"(e.g. ExactSolver()); {type(solver).__name__} has no "
                + ", ".join(f"{m}()" for m in missing)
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

    # ------------------------------------------------------------------ the pure kernel
    @property
    def options(self) -> dict:
        """The keyword arguments of :func:`build_policywalk` this kernel was made with."""
        return dict(
            solver=self.solver,
            step_size=self.step_size,
            adapt_step_size=self.adapt_step_size,
            target_accept_prob=self.target_accept_prob,
            alpha_step_size=self.alpha_step_size,
            max_step_size=self.max_step_size,
            redraw_prob=self.redraw_prob,
            shift_move=self.shift_move,
        )

    def build(self, model_args, model_kwargs=None, *, model=None, gaussian_prior=None):
        """``(init_fn, step_fn)`` of this kernel on the model's arguments
        (:func:`build_policywalk`); ``model`` replaces the kernel's model (the compiled
        programs pass one whose Gaussian reward site takes traced parameters)."""
        return build_policywalk(
            self._model if model is None else model,
            tuple(model_args),
            dict(model_kwargs or {}),
            gaussian_prior=gaussian_prior,
            **self.options,
        )

    def init(self, rng_key, num_warmup, init_params, model_args, model_kwargs):
        """The chain's initial :class:`KernelState`.

        Called eagerly (as ``MCMC.run`` does) with a ``(Problem, Demonstrations)`` pair,
        one key and no ``init_params``, it runs the compiled, cached init program of
        :mod:`birl.inference.policywalk_loop` (one compilation per shape and options, none
        on a second run) instead of executing the solver op by op; the state is the same.
        Called by ``MCMC.run`` without a progress bar, it also starts compiling the chain's
        loop on a second thread (:mod:`birl.inference._compile_ahead`).
        """
        plan = _policywalk_loop.init_plan(rng_key, init_params, model_args, model_kwargs)
        if plan is not None:
            problem, demos, kwargs = plan
            leaves = _policywalk_loop.demo_leaves(problem, demos)
            ahead = _compile_ahead.mcmc_record()  # the chain's loop compiles beside init
            return _policywalk_loop.init(
                self, rng_key, num_warmup, problem, leaves, kwargs, ahead=ahead
            )
        return self.init_with(rng_key, num_warmup, init_params, model_args, model_kwargs)

    def init_with(
        self, rng_key, num_warmup, init_params, model_args, model_kwargs, *, model=None,
        gaussian_prior=None,
    ):  # fmt: skip
        """:meth:`init`, with :meth:`build`'s ``model`` and ``gaussian_prior``."""
        if jnp.ndim(rng_key) > (0 if _is_typed_key(rng_key) else 1):
            # chain_method="vectorized": one state per key, stacked along a leading axis.
            states = [
                self.init_with(
                    k,
                    num_warmup,
                    init_params,
                    model_args,
                    model_kwargs,
                    model=model,
                    gaussian_prior=gaussian_prior,
                )  # fmt: skip
                for k in rng_key
            ]
            return jax.tree.map(lambda *xs: jnp.stack(xs), *states)
        init_fn, _ = self.build(
            model_args, model_kwargs, model=model, gaussian_prior=gaussian_prior
        )
        state = init_fn(rng_key, num_warmup, init_params)
        chain_key = jax.random.split(rng_key, 5)[4]  # init_fn uses the first four
        return KernelState(state, chain_key, empty_info(state.lp.dtype))

    def sample(self, state, model_args, model_kwargs):
        _, step_fn = self.build(model_args, model_kwargs)

        def one(st):
            key, step_key = jax.random.split(st.rng_key)
            new, info = step_fn(step_key, st.state)
            return KernelState(new, key, info)

        if jnp.ndim(state.i) > 0:  # chain_method="vectorized": a leading chain axis
            return jax.vmap(one)(state)
        return one(state)


# ``MCMC(PolicyWalk(...), progress_bar=False)`` runs its chains by the compiled programs of
# :mod:`birl.inference.policywalk_loop` (importing it installs the route; this registers the
# kernel with it).
from birl.inference import policywalk_loop as _policywalk_loop  # noqa: E402

_policywalk_loop.register_kernel(PolicyWalk)
