"""TRPO policy solver for PolicyWalk (PyTorch; the only module of the package importing torch).

The Gaussian MLP policy ``u ~ N(f_θ(x̂_s), exp(ℓ)²)``, ``a = wrap(c + w·u)``, its flat
parameters, the Monte Carlo dynamics and the kernel-side arithmetic (rank-1 updates, the
staleness check) live in :mod:`birl.inference.trpo_kernel` (numpy/JAX, no torch); this module
holds the optimiser and the solver object. The simulator always receives the real action —
taken modulo ``2π`` for an angle, clipped for an acceleration — never a candidate index.

The TRPO iteration itself (natural gradient, trust region, line search) is in
:mod:`birl.inference.trpo_optim`.

**Cold start.** With ``init_policy="lifted"`` (default) the mean is first fitted (L-BFGS) to
the means of the lifted MDP's optimal candidates for the reward (policy iteration on
``problem.transition``) and the std set to the candidates' ``σ``; TRPO then refines it
(continuous means between the candidates, a smaller std). From a constant initial mean a
Gaussian policy stalls on plateaus — against a wall many angles give the same move, so small
changes have no advantage — and on the thesis Object-World 100 iterations from a random
start left 5–30% of the optimal value. ``"random"`` keeps the plain start.

**In PolicyWalk** ``init`` runs a cold solve and ``propose`` a warm one when the cached
policy is stale: first a policy-improvement step — at every state where a cached candidate
beats the policy by more than ``staleness_tol`` under the proposed reward, the mean is moved
to the best candidate's by a minimum-norm Gauss–Newton fit from ``θ``
(``warm_improvement``, :func:`birl.inference.trpo_kernel.improvement_targets`) — then
at most ``warm_iterations`` TRPO iterations. (Trust-region steps alone cannot follow an
optimal action that jumps as the reward moves: in a setting-1 chain the policy's value fell
2–10 below the lifted optimum in every state; with the step it stays within about 0.3.)
A warm re-solve stops early (``warm_tol``): each iteration's ``V^π`` replays one random
stream, and once an iteration raises the mean of ``V^π`` over states by less than
``warm_tol`` the better of the last two iterates is kept. After the improvement step the
trust-region iterations mostly gain nothing — on setting-2 chains every iteration's gain
was within ±0.01, while on setting 5 a sixth of the re-solves gained about 0.13 per
iteration — so most re-solves take one TRPO step and the ones still improving take them
all. Both run on the host through ``jax.pure_callback`` with numpy and torch seeds derived
from the kernel's key; see :mod:`birl.inference.trpo_kernel`.
``torch.set_num_threads(1)`` holds during a solve (and torch's LAPACK does its linear solves).
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from birl import require_extra
from birl.inference import trpo_kernel as tk
from birl.inference.exact import SolveInfo
from birl.inference.trpo_kernel import (
    TRPOConfig,
    TRPOPolicyState,
    gae,
    gaussian_policy_transition,
    trpo_policy_value,
)
from birl.inference.trpo_optim import (
    TRPODivergenceError,
    _activation,
    _Critic,
    _diverged,
    _improve,
    _single_thread,
    _solve,
    conjugate_gradient,
    fisher_vector_product,
    fit_means,
    gaussian_fisher_product,
    gaussian_kl,
    init_params,
    lifted_optimal_means,
    mlp_jacobian,
    torch,
    trpo_step,
)
from birl.models.problem import Problem

require_extra("the TRPO solver (solver='trpo', method birl-trpo)", ("torch",), "trpo")


__all__ = [
    "IterationRecord",
    "TRPOConfig",
    "TRPODivergenceError",
    "TRPOPolicyState",
    "TRPOResult",
    "TRPOSolver",
    "conjugate_gradient",
    "fisher_vector_product",
    "gae",
    "gaussian_kl",
    "gaussian_fisher_product",
    "gaussian_policy_transition",
    "init_params",
    "mlp_jacobian",
    "trpo_policy_value",
    "trpo_solve",
    "trpo_step",
]

_LOG_2PI = math.log(2.0 * math.pi)


class IterationRecord(NamedTuple):
    """Diagnostics of one TRPO iteration."""

    iteration: int
    accepted: bool
    """Whether the line search accepted a step."""
    kl: float
    """Mean KL(π_old ‖ π_new) over the batch's states of the accepted step (0 if none)."""
    improvement: float
    """Surrogate gain ``L(θ_new) − L(θ_old)`` of the accepted step."""
    expected_improvement: float
    """``g·(step)``: the gain the linear model predicted for the tried step."""
    backtracks: int
    """Line-search shrinks before acceptance (``max_backtracks`` if rejected)."""
    action_std: float
    """``w·exp(ℓ)`` after the iteration, in action units."""
    mean_value: float
    """Mean over states of the ``V^π`` (or critic) used for the advantages."""
    params_before: np.ndarray | None = None
    """(P,) — with ``record=True``."""
    params_after: np.ndarray | None = None
    """(P,) — with ``record=True``."""
    state_weights: np.ndarray | None = None
    """(S,) — the batch's state frequencies, which weight KL̄, with ``record=True``."""


@dataclass(frozen=True)
class TRPOResult:
    """Outcome of :func:`trpo_solve`."""

    params: np.ndarray
    """(P,) float64 — the final flat parameters."""
    history: tuple[IterationRecord, ...]
    """One record per iteration."""
    seconds: float
    """Wall-clock time of the solve."""

    @property
    def num_accepted(self) -> int:
        return sum(r.accepted for r in self.history)


def _seeds(config: TRPOConfig, seed: int, stream: int):
    ss = np.random.SeedSequence([int(config.seed), int(seed) & 0xFFFFFFFF, stream])
    return np.random.default_rng(ss), int(ss.generate_state(1, np.uint64)[0] >> 1)


def trpo_solve(problem: Problem, simulator, reward, *, config: TRPOConfig, seed: int,
               params=None, iterations=None, record=False, targets=None) -> TRPOResult:  # fmt: skip
    """Optimise the Gaussian policy for ``reward`` by TRPO on rollouts of ``simulator``.

    Parameters
    ----------
    problem : Problem (continuous)
        Gives the features, action space and discount (``config.discount`` overrides it).
    simulator : callable ``(states, actions, rng) -> next_states``
    reward : array (S,)
    config : TRPOConfig
    seed : int
        Seeds the numpy generator of the rollouts and the torch generator of the
        initialisation (mixed with ``config.seed``).
    params : array (P,), optional
        Warm start; fresh parameters (``config.cold_iterations``) when omitted.
    iterations : int, optional
        Default ``config.warm_iterations`` with ``params``, else ``config.cold_iterations``.
    record : bool
        Keep each iteration's parameters and state weights in the history.
    targets : array (S,), optional
        With ``params``: a policy-improvement step first — the mean is moved, by at most
        ``config.improve_fit_iterations`` minimum-norm Gauss–Newton steps from ``params``, to
        ``targets`` where they are finite and held at its current value elsewhere (NaN
        entries), then the TRPO iterations run (see :func:`_improve` and
        :func:`birl.inference.trpo_kernel.improvement_targets`). A warm solve stops early
        once an iteration gains less than ``config.warm_tol`` in mean ``V^π``.

    References
    ----------
    Schulman, Levine, Abbeel, Jordan, Moritz (2015), Trust Region Policy Optimization, ICML.
    Schulman, Moritz, Levine, Jordan, Abbeel (2016), High-Dimensional Continuous Control
    Using Generalized Advantage Estimation, ICLR.
    """
    if not isinstance(problem, Problem) or not problem.is_continuous:
        raise ValueError(f"TRPO needs a continuous-action Problem; got {problem!r}")
    start = time.perf_counter()
    r = np.asarray(reward, dtype=float)
    S = problem.num_states
    if r.shape != (S,) or not np.all(np.isfinite(r)):
        bad = int(np.sum(~np.isfinite(r)))
        raise ValueError(
            f"reward must be a finite array of shape ({S},); got shape {r.shape} with {bad} "
            "NaN or infinite entries"
        )
    gamma = problem.gamma if config.discount is None else config.discount
    x = torch.as_tensor(tk.policy_inputs(problem), dtype=torch.float64)
    rng, torch_seed = _seeds(config, seed, 0)
    gen = torch.Generator().manual_seed(torch_seed)
    (c, w), space = tk.action_scale(problem.action_space), problem.action_space
    if params is None:
        log_std = config.init_log_std
        if log_std is None and config.init_policy == "lifted":
            log_std = math.log(problem.sigma / w)
        theta = init_params(x.shape[1], config, gen, log_std)
        if config.init_policy == "lifted":
            theta = fit_means(theta, x, problem, lifted_optimal_means(problem, r), config)
        n_iter = config.cold_iterations if iterations is None else int(iterations)
    else:
        p = np.asarray(params, dtype=float)
        n_params = tk.num_parameters(x.shape[1], config.hidden_sizes)
        if p.shape != (n_params,):
            raise ValueError(f"params must have shape ({n_params},); got {p.shape}")
        if not np.all(np.isfinite(p)):
            raise _diverged("the warm-start parameters are not finite", 0)
        theta = torch.as_tensor(p, dtype=torch.float64).clone()
        n_iter = config.warm_iterations if iterations is None else int(iterations)
        if targets is not None:
            theta = _improve(theta, x, problem, np.asarray(targets, dtype=float), config)
    act, n_mc = _activation(config), config.policy_samples
    critic = _Critic(x, config, gen) if config.advantage == "critic" else None
    # a warm re-solve replays one stream for every iteration's T_π (common random numbers)
    # and stops once an iteration gains less than warm_tol in mean V^π
    early = params is not None and critic is None and config.warm_tol is not None
    crn = np.random.SeedSequence([int(config.seed), int(seed) & 0xFFFFFFFF, 2])
    history, last = [], None

    def policy_value(mean_u, std_u, gen, it):  # exact V^π of the Monte Carlo T_π
        t_pi = tk.estimate_rows(simulator, space, c + w * mean_u, w * std_u, n_mc, gen)
        v = _solve(np.eye(S) - gamma * t_pi, r)
        if not np.all(np.isfinite(v)):
            raise _diverged("the policy's value V^π is not finite", it)
        return v

    with _single_thread():
        for it in range(n_iter):
            with torch.no_grad():
                mean_u = tk.mlp_forward(theta, x, config.hidden_sizes, act).numpy()
            std_u = float(torch.exp(theta[-1]))
            if early:  # V^π before the rollouts: the stop needs no batch
                v = policy_value(mean_u, std_u, np.random.default_rng(crn), it)
                if last is not None and v.mean() - last[1] < config.warm_tol:
                    theta = theta if v.mean() >= last[1] else last[0]
                    break
                last = (theta, float(v.mean()))
            states, u, nxt = tk.rollouts(problem, simulator, mean_u, std_u, config, rng)
            if critic is not None:
                if it == 0:  # pre-fit to the first batch's truncated Monte Carlo returns
                    critic.fit(states, tk.gae(r[states], gamma, 1.0))
                v = critic.values()
                if not np.all(np.isfinite(v)):
                    raise _diverged("the critic's value is not finite", it)
            elif not early:
                v = policy_value(mean_u, std_u, rng, it)
            adv = tk.gae(r[states] + gamma * v[nxt] - v[states], gamma, config.gae_lambda)
            if critic is not None:
                critic.fit(states, adv + v[states])
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)
            before, flat = theta, states.reshape(-1)
            theta, *step = trpo_step(
                theta, x, flat, torch.as_tensor(u.reshape(-1)), torch.as_tensor(adv.reshape(-1)),
                config, iteration=it,
            )  # fmt: skip
            extra = {}
            if record:
                extra = dict(
                    params_before=before.numpy().copy(),
                    params_after=theta.numpy().copy(),
                    state_weights=np.bincount(flat, minlength=S) / flat.size,
                )
            std_a = float(w * torch.exp(theta[-1]))
            history.append(IterationRecord(it, *step, std_a, float(v.mean()), **extra))
    return TRPOResult(theta.numpy().copy(), tuple(history), time.perf_counter() - start)


# ---------------------------------------------------------------------------- the solver
@dataclass(frozen=True, eq=False)
class TRPOSolver:
    """TRPO solver for PolicyWalk (see the module docstring); implements the solver protocol.

    Parameters
    ----------
    simulator : callable ``(states int (M,), actions float (M,), rng) -> next_states int (M,)``
        The domain's simulator (actions already wrapped or clipped onto the action space).
    config : TRPOConfig

    Examples
    --------
    >>> import numpy as np, jax
    >>> from birl.models import ActionSpace, Problem
    >>> def sim(s, a, rng):  # 3 cells on a ring: east (cos a > 0) moves right, else left
    ...     return (s + np.where(np.cos(a) > 0, 1, -1)) % 3
    >>> T = np.zeros((3, 2, 3))
    >>> for s in range(3):
    ...     T[s, 0, (s + 1) % 3] = T[s, 1, (s - 1) % 3] = 1.0
    >>> problem = Problem.continuous(T, action_space=ActionSpace.angle(),
    ...                              means=[0.0, np.pi], features=np.eye(3))
    >>> cfg = TRPOConfig(hidden_sizes=(8,), batch_size=200, cold_iterations=5)
    >>> state = TRPOSolver(sim, config=cfg).init(problem, np.array([0., 0., 1.]),
    ...                                          jax.random.key(0))
    >>> state.value.shape, state.params.shape
    ((3,), (42,))
    """

    simulator: object
    config: TRPOConfig = field(default_factory=TRPOConfig)

    def __post_init__(self):
        if not callable(self.simulator):
            raise TypeError(
                "simulator must be a callable (states, actions, rng) -> next_states; got "
                f"{type(self.simulator).__name__}"
            )
        if not isinstance(self.config, TRPOConfig):
            raise TypeError(f"config must be a TRPOConfig; got {type(self.config).__name__}")

    # ------------------------------------------------------------------ host side
    def solve(self, problem: Problem, reward, *, seed: int, params=None, iterations=None,
              record=False, targets=None) -> TRPOResult:  # fmt: skip
        """:func:`trpo_solve` with this solver's simulator and configuration (eager)."""
        return trpo_solve(problem, self.simulator, reward, config=self.config, seed=seed,
                          params=params, iterations=iterations, record=record,
                          targets=targets)  # fmt: skip

    def policy_value(self, problem: Problem, reward, state: TRPOPolicyState) -> np.ndarray:
        """``V`` of the cached Gaussian policy under ``reward`` (its stored ``T_π``)."""
        return trpo_policy_value(problem, reward, state)

    def resolve_on_host(self, problem: Problem, warm: bool, params, reward, seed: int,
                        targets=None):  # fmt: skip
        """What the kernel's host callback runs (numpy in, numpy out; deterministic in ``seed``).

        A TRPO solve (warm-started from ``params`` if ``warm``, after the improvement step
        towards ``targets`` if given), then the new policy's Monte Carlo ``T_π``,
        ``(I − γT_π)⁻¹`` and the random-walk candidates' rows, drawn with common random
        numbers. Returns ``(params, T_π, inverse, walk_start, walk_index, walk_prob,
        truncated_mass, num_accepted)`` in the problem's dtype (indices int32).
        """
        cfg, S, sim = self.config, problem.num_states, self.simulator
        dtype = np.dtype(problem.transition.dtype)
        warm_params = np.asarray(params, float) if warm else None
        targets = np.asarray(targets, float) if warm and targets is not None else None
        result = self.solve(
            problem, np.asarray(reward, float), seed=int(seed), params=warm_params, targets=targets
        )
        crn = np.random.SeedSequence([cfg.seed, int(seed) & 0xFFFFFFFF, 1])
        means, std = tk.policy_means(problem, result.params, cfg)
        space, n_mc, r = problem.action_space, cfg.cache_samples, tk.walk_reach(cfg.walk_steps)
        t_pi = tk.coupled_rows(sim, space, means[:, None], [std], n_mc, crn)[:, 0]
        start = space.wrap(means)  # the walks start from the mean's point on the space
        sites = start[:, None] + cfg.walk_step_size * np.arange(-r, r + 1)[None, :]
        sigmas = np.full(2 * r + 1, problem.sigma)
        index, prob, cut = tk.coupled_rows(
            sim, space, sites, sigmas, n_mc, crn, tk.walk_width(problem)
        )
        with _single_thread():
            inverse = torch.linalg.inv(torch.tensor(np.eye(S) - problem.gamma * t_pi)).numpy()
        arrays = (result.params, t_pi, inverse, start, index, prob, cut, result.num_accepted)
        kinds = (dtype,) * 4 + (np.int32,) + (dtype,) * 2 + (np.int32,)
        return tuple(np.asarray(a, k) for a, k in zip(arrays, kinds))

    def _resolve(self, problem, params, reward, seed, *, warm: bool, targets=None):
        S, C, B = problem.num_states, self.config.walk_width, tk.walk_width(problem)
        dtype = problem.transition.dtype
        kinds = [
            (params.shape, dtype),
            ((S, S), dtype),
            ((S, S), dtype),
            ((S,), dtype),
            ((S, C, B), jnp.int32),
            ((S, C, B), dtype),
            ((), dtype),
            ((), jnp.int32),
        ]
        shapes = tuple(jax.ShapeDtypeStruct(shape, kind) for shape, kind in kinds)  # fmt: skip
        host = functools.partial(self.resolve_on_host, problem, warm)
        if targets is None:
            out = jax.pure_callback(host, shapes, params, reward, seed, vmap_method="sequential")
        else:
            out = jax.pure_callback(
                host, shapes, params, reward, seed, targets, vmap_method="sequential"
            )
        state = tk.assemble_state(
            problem, reward, out[:-1], baseline=self.config.staleness_baseline
        )
        return state, out[-1]

    # ------------------------------------------------------------------ protocol
    def _check_problem(self, problem):
        if not isinstance(problem, Problem) or not problem.is_continuous:
            raise ValueError(
                "TRPOSolver needs a continuous-action Problem (with an action_space, means and "
                f"sigma); got {problem!r}. Use ExactSolver for a discrete problem"
            )
        tk.check_walk(problem, self.config)

    def init(self, problem: Problem, reward, rng_key) -> TRPOPolicyState:
        """Cold TRPO solve for ``reward`` (``config.cold_iterations``), seeded from ``rng_key``."""
        self._check_problem(problem)
        if rng_key is None:
            raise TypeError("TRPOSolver.init needs a JAX PRNG key (rng_key=jax.random.key(0))")
        reward = jnp.asarray(reward, problem.transition.dtype)
        n_params = tk.num_parameters(tk.policy_inputs(problem).shape[1], self.config.hidden_sizes)
        seed = jax.random.randint(rng_key, (), 0, np.iinfo(np.int32).max)
        params = jnp.zeros((n_params,), reward.dtype)
        return self._resolve(problem, params, reward, seed, warm=False)[0]

    def q_values(self, problem: Problem, state: TRPOPolicyState, reward):
        """``Q(s, k) = R(s) + γ Σ_s' T[s, k, s'] V^π(s')`` over the lifted MDP, shape (S, K)."""
        return reward[:, None] + state.future

    def propose(self, problem: Problem, state: TRPOPolicyState, reward, j, delta, rng_key):
        """Update the cache for ``reward`` = old + ``delta·e_j``; warm re-solve if stale.

        Returns ``(new_state, Q (S, K), SolveInfo)``; ``SolveInfo.num_switches`` counts the
        TRPO updates the re-solve accepted.
        """
        self._check_problem(problem)
        k_walk, k_seed = jax.random.split(rng_key)
        st = tk.rank_one_update(problem, state, j, delta)
        stale = (
            tk.staleness_gap(problem, st, reward, k_walk, self.config) > self.config.staleness_tol
        )
        seed = jax.random.randint(k_seed, (), 0, np.iinfo(np.int32).max)
        cfg = self.config

        def resolve(s):
            targets = None
            if cfg.warm_improvement:
                targets = tk.improvement_targets(problem, s, reward, cfg)
            return self._resolve(problem, s.params, reward, seed, warm=True, targets=targets)

        st, n = lax.cond(
            stale,
            resolve,
            lambda s: (s, jnp.zeros((), jnp.int32)),
            st,
        )
        st = lax.cond(
            st.since_refresh >= self.config.refresh_every,
            lambda s: tk.refresh_values(problem, s, reward),
            lambda s: s,
            st,
        )
        return st, self.q_values(problem, st, reward), SolveInfo(stale, n)
