"""TRPO policy solver for PolicyWalk (PyTorch, with :mod:`~birl.inference.trpo_optim`).

The Gaussian MLP policy ``u ~ N(f_θ(x̂_s), exp(ℓ)²)``, ``a = wrap(c + w·u)``, its flat
parameters, the Monte Carlo dynamics and the kernel-side arithmetic (rank-1 updates, the
staleness check) live in :mod:`birl.inference.trpo_kernel` (numpy/JAX, no torch), the
settings in :mod:`birl.inference.trpo_config`, the closed-form ``T_π`` in
:mod:`birl.inference.trpo_transition` and the TRPO iteration itself (natural gradient, trust
region, line search) in :mod:`birl.inference.trpo_optim`; this module holds the solve and the
solver object. The simulator always receives the real action — taken modulo ``2π`` for an
angle, clipped for an acceleration — never a candidate index.

**Cold start.** ``init_policy="lifted"`` (default) first fits the mean (L-BFGS) to the means
of the lifted MDP's optimal candidates for the reward (policy iteration on
``problem.transition``) and sets the std to the candidates' ``σ``; TRPO then refines it
(continuous means between the candidates, a smaller std). ``init_policy="random"`` starts
from fresh parameters (a near-constant mean, std 1 in ``u``) and TRPO alone learns the
policy: on thesis settings 1–3 a cold solve with the default settings ends within 5% (relative
L1 of ``V``) of the lifted optimum (``tests/test_trpo_learning.py``). Both starts are
functions of the reward alone.

**In PolicyWalk** (see :class:`TRPOSolver` for the target the chain samples) ``propose``
scores every proposal ``R̃`` with ``Q_TRPO(R̃)``: a solve from scratch with the chain's fixed
random numbers, memoised per reward (``resolve="scratch"``, default). The legacy
``resolve="warm"`` keeps the cached policy unless it is stale and otherwise warm re-solves
from it: first a policy-improvement step — at every stale state (a cached candidate beats
the policy by more than ``staleness_tol`` under the proposed reward) the mean is moved to
the best candidate's by a minimum-norm Gauss–Newton fit from ``θ`` that holds the other
states' means (``warm_improvement``,
:func:`birl.inference.trpo_kernel.improvement_targets`) — then at most ``warm_iterations``
TRPO iterations, stopping early (``warm_tol``) once an iteration raises the mean of ``V^π``
over states by less than ``warm_tol`` (each iteration's ``V^π`` replays one random stream).
Its ``Q`` depends on the chain's history, so that chain has no defined target; the delayed
acceptance kernel (:mod:`birl.inference.delayed_acceptance`) makes the valid chain cheap.
Solves run on the host through ``jax.pure_callback`` with numpy and torch seeds derived from
the chain's key. ``torch.set_num_threads(1)`` holds during a solve (and torch's LAPACK does
its linear solves).
"""

from __future__ import annotations

import functools
import math
import time
from collections import OrderedDict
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
from birl.inference.trpo_transition import closed_form_policy_transition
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
               params=None, iterations=None, record=False, targets=None,
               policy_transition=None) -> TRPOResult:  # fmt: skip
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
    policy_transition : callable ``(means (S,), std) -> T_π (S, S)``, optional
        The Gaussian policy's transition in closed form (action units, e.g.
        :func:`birl.inference.trpo_transition.thesis_policy_transition`): the advantages'
        ``V^π`` is then exact; else ``T_π`` is estimated by ``config.policy_samples``
        simulator draws per state.

    The solve is a deterministic function of ``(problem, reward, config, seed, params,
    targets)``: every random number comes from generators seeded with ``config.seed`` and
    ``seed``, whatever the reward.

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
    x = torch.as_tensor(tk.policy_inputs(problem, config), dtype=torch.float64)
    rng, torch_seed = _seeds(config, seed, 0)
    gen = torch.Generator().manual_seed(torch_seed)
    (c, w), space = tk.action_scale(problem.action_space), problem.action_space
    if params is None:
        n_iter = config.cold_iterations if iterations is None else int(iterations)
        log_std = config.init_log_std
        if log_std is None and config.init_policy == "lifted":
            log_std = math.log(problem.sigma / w)
        theta = init_params(x.shape[1], config, gen, log_std)
        log_std0 = float(theta[-1])
        explore = config.explore_fraction * n_iter
        if config.init_policy == "lifted":
            theta = fit_means(theta, x, problem, lifted_optimal_means(problem, r), config)
    else:
        p = np.asarray(params, dtype=float)
        n_params = tk.num_parameters(x.shape[1], config.hidden_sizes)
        if p.shape != (n_params,):
            raise ValueError(f"params must have shape ({n_params},); got {p.shape}")
        if not np.all(np.isfinite(p)):
            raise _diverged("the warm-start parameters are not finite", 0)
        theta = torch.as_tensor(p, dtype=torch.float64).clone()
        n_iter = config.warm_iterations if iterations is None else int(iterations)
        explore = 0.0
        if targets is not None:
            theta = _improve(theta, x, problem, np.asarray(targets, dtype=float), config)
    act, n_mc = _activation(config), config.policy_samples
    critic = _Critic(x, config, gen) if config.advantage == "critic" else None
    # a warm re-solve replays one stream for every iteration's T_π (common random numbers)
    # and stops once an iteration gains less than warm_tol in mean V^π
    early = params is not None and critic is None and config.warm_tol is not None
    crn = np.random.SeedSequence([int(config.seed), int(seed) & 0xFFFFFFFF, 2])
    history, last = [], None

    def policy_value(mean_u, std_u, gen, it):  # exact V^π of the (Monte Carlo) T_π
        if policy_transition is not None:
            t_pi = policy_transition(c + w * mean_u, w * std_u)
        else:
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
            if config.sampling == "vine" and critic is None:
                if not early:
                    v = policy_value(mean_u, std_u, rng, it)
                states, u, adv = tk.vine_batch(
                    problem, simulator, r, v, mean_u, std_u, config, rng, gamma=gamma,
                    action_rows=getattr(policy_transition, "action_rows", None),
                )  # fmt: skip
            else:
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
            if explore and it + 1 < explore:  # the cold solve's std floor (TRPOConfig)
                floor = log_std0 + math.log(1.0 - (it + 1) / explore)
                if float(theta[-1]) < floor:
                    theta = theta.clone()
                    theta[-1] = floor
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

    **The target.** With ``config.resolve="scratch"`` (default) a reward ``R`` is scored with

        Q_TRPO(s, k; R) = R(s) + γ Σ_s' T[s, k, s'] V^{π_R}(s'),   V^{π_R} = (I − γ T_{π_R})⁻¹ R,

    where ``π_R`` is the Gaussian policy of a TRPO solve for ``R`` from the start
    ``config.init_policy`` (``"random"``: fixed initial parameters; ``"lifted"``: fitted to
    the lifted optimum of ``R``) with every random number — initialisation, rollouts, the
    Monte Carlo ``T_π`` — drawn from generators seeded with the chain's seed (fixed when the
    chain starts, :attr:`TRPOPolicyState.seed`), and ``T_{π_R}`` in closed form where the
    domain gives one (:mod:`birl.inference.trpo_transition`). ``Q_TRPO`` is a deterministic
    function of ``R`` (bit for bit: :meth:`q_function`), so PolicyWalk with this solver is a
    Metropolis–Hastings chain whose stationary distribution is the lattice posterior
    ``p(R) Π_i p(a_i | s_i; α Q_TRPO(R))`` — the BIRL posterior with the TRPO policy's ``Q``
    in place of ``Q*``. Chains with different seeds target slightly different posteriors
    (their ``Q_TRPO`` differ by the solver's randomness); compare them as such. Each distinct
    reward costs one solve, memoised on the host (``config.memo_size``).

    With ``config.resolve="warm"`` the cached policy is kept while no candidate beats it and
    is otherwise re-solved warm-started from it with the step's random numbers: faster, but
    then ``Q`` depends on the chain's history and the chain has no defined target.

    Parameters
    ----------
    simulator : callable ``(states int (M,), actions float (M,), rng) -> next_states int (M,)``
        The domain's simulator (actions already wrapped or clipped onto the action space).
    config : TRPOConfig
    policy_transition : ``"auto"``, None or callable ``(means (S,), std) -> T_π (S, S)``
        The Gaussian policy's ``T_π`` in closed form. ``"auto"`` (default): the domain's, when
        :func:`~birl.inference.trpo_transition.closed_form_policy_transition` recognises the
        simulator (the thesis Object-World), else Monte Carlo; ``None``: always Monte Carlo.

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
    >>> solver = TRPOSolver(sim, config=cfg)
    >>> state = solver.init(problem, np.array([0., 0., 1.]), jax.random.key(0))
    >>> state.value.shape, state.params.shape  # inputs: 3 features + 3 one-hot states
    ((3,), (66,))
    >>> q1 = solver.q_function(problem, np.array([0., 0., 1.]), seed=7)
    >>> _ = solver.q_function(problem, np.array([1., 0., 0.]), seed=7)
    >>> bool(np.array_equal(q1, solver.q_function(problem, np.array([0., 0., 1.]), seed=7)))
    True
    """

    simulator: object
    config: TRPOConfig = field(default_factory=TRPOConfig)
    policy_transition: object = "auto"
    _memo: OrderedDict = field(default_factory=OrderedDict, init=False, repr=False)

    def __post_init__(self):
        if not callable(self.simulator):
            raise TypeError(
                "simulator must be a callable (states, actions, rng) -> next_states; got "
                f"{type(self.simulator).__name__}"
            )
        if not isinstance(self.config, TRPOConfig):
            raise TypeError(f"config must be a TRPOConfig; got {type(self.config).__name__}")
        pt = self.policy_transition
        if isinstance(pt, str) and pt == "auto":
            pt = closed_form_policy_transition(self.simulator)
        elif not (pt is None or callable(pt)):
            raise TypeError(
                "policy_transition must be 'auto', None or a callable (means, std) -> T_π; got "
                f"{pt!r}"
            )
        object.__setattr__(self, "_transition", pt)

    @property
    def closed_form(self) -> bool:
        """Whether the policy's ``T_π`` is computed in closed form (else Monte Carlo)."""
        return self._transition is not None

    # ------------------------------------------------------------------ host side
    def solve(self, problem: Problem, reward, *, seed: int, params=None, iterations=None,
              record=False, targets=None) -> TRPOResult:  # fmt: skip
        """:func:`trpo_solve` with this solver's simulator, configuration and ``T_π`` (eager)."""
        return trpo_solve(problem, self.simulator, reward, config=self.config, seed=seed,
                          params=params, iterations=iterations, record=record,
                          targets=targets, policy_transition=self._transition)  # fmt: skip

    def policy_value(self, problem: Problem, reward, state: TRPOPolicyState) -> np.ndarray:
        """``V`` of the cached Gaussian policy under ``reward`` (its stored ``T_π``)."""
        return trpo_policy_value(problem, reward, state)

    def _policy_rows(self, problem, params, seed):
        """``T_π`` of ``params``: closed form, or Monte Carlo with the seed's fixed stream."""
        means, std = tk.policy_means(problem, params, self.config)
        if self._transition is not None:
            return np.asarray(self._transition(means, std), float), means
        crn = np.random.SeedSequence([self.config.seed, int(seed) & 0xFFFFFFFF, 1])
        space, n_mc = problem.action_space, self.config.cache_samples
        return tk.coupled_rows(self.simulator, space, means[:, None], [std], n_mc, crn)[:, 0], means

    def solve_from_scratch(self, problem: Problem, reward, seed: int):
        """``(params, T_π, solved)`` of ``π_R``: the policy behind ``Q_TRPO(R)`` (host side).

        A cold solve for ``reward`` with the chain's ``seed`` (see the class docstring), and
        its ``T_π``; memoised per ``(problem, reward, seed)`` — ``solved`` is false when the
        memo answered. A deterministic function of its arguments.
        """
        r = np.asarray(reward)
        key = (id(problem), int(seed), r.dtype.str, r.tobytes())
        memo, size = self._memo, self.config.memo_size
        hit = memo.get(key)
        if hit is not None and hit[0] is problem:
            memo.move_to_end(key)
            return hit[1], hit[2], False
        result = self.solve(problem, np.asarray(r, float), seed=int(seed))
        t_pi, _ = self._policy_rows(problem, result.params, seed)
        if size:
            memo[key] = (problem, result.params, t_pi)  # the problem held: its id stays unique
            while len(memo) > size:
                memo.popitem(last=False)
        return result.params, t_pi, True

    def q_function(self, problem: Problem, reward, *, seed: int) -> np.ndarray:
        """``Q_TRPO(R)`` of the class docstring, shape (S, K), float64 (host side, eager)."""
        return self._q_and_solved(problem, reward, seed)[0]

    def _q_and_solved(self, problem, reward, seed):
        r = np.asarray(reward, float)
        _, t_pi, solved = self.solve_from_scratch(problem, reward, seed)
        v = _solve(np.eye(problem.num_states) - problem.gamma * t_pi, r)
        future = np.einsum("skt,t->sk", np.asarray(problem.transition, float), v)
        return r[:, None] + problem.gamma * future, solved

    def q_callback(self, problem: Problem, reward, seed):
        """``(Q_TRPO(R) (S, K), solved)`` from inside a jitted function (``pure_callback``).

        ``solved`` (() bool) says whether the host ran a TRPO solve (false: the memo had
        ``R``). ``seed`` is the chain's seed, an int32 scalar.
        """
        S, K = problem.num_states, problem.num_actions
        dtype = jnp.asarray(reward).dtype

        def host(r, sd):
            q, solved = self._q_and_solved(problem, r, int(sd))
            return np.asarray(q, dtype), np.asarray(solved)

        shapes = (jax.ShapeDtypeStruct((S, K), dtype), jax.ShapeDtypeStruct((), jnp.bool_))
        return jax.pure_callback(host, shapes, reward, seed, vmap_method="sequential")

    def seed_from_key(self, rng_key):
        """The chain's seed (() int32) drawn from a JAX key."""
        return jax.random.randint(rng_key, (), 0, np.iinfo(np.int32).max)

    def resolve_on_host(self, problem: Problem, warm: bool, params, reward, seed: int,
                        targets=None):  # fmt: skip
        """What the kernel's host callback runs (numpy in, numpy out; deterministic in ``seed``).

        ``warm`` false: the policy ``π_R`` of :meth:`solve_from_scratch`. ``warm`` true
        (``resolve="warm"``): a TRPO solve warm-started from ``params``, after the
        improvement step towards ``targets`` if given. Then the policy's ``T_π``, ``(I −
        γT_π)⁻¹`` and — for ``resolve="warm"`` — the random-walk candidates' rows, drawn with
        common random numbers (with ``resolve="scratch"`` the walk is not used and its rows
        are placeholders). Returns ``(params, T_π, inverse, walk_start, walk_index,
        walk_prob, truncated_mass, num_accepted, solved)`` in the problem's dtype (indices
        int32).
        """
        cfg, S, sim = self.config, problem.num_states, self.simulator
        dtype = np.dtype(problem.transition.dtype)
        C, B = cfg.walk_width, tk.walk_width(problem)
        if warm:
            targets = None if targets is None else np.asarray(targets, float)
            result = self.solve(problem, np.asarray(reward, float), seed=int(seed),
                                params=np.asarray(params, float), targets=targets)  # fmt: skip
            new_params, accepted, solved = result.params, result.num_accepted, True
            t_pi, means = self._policy_rows(problem, new_params, seed)
        else:
            new_params, t_pi, solved = self.solve_from_scratch(problem, reward, int(seed))
            means, _ = tk.policy_means(problem, new_params, cfg)
            accepted = 0
        start = problem.action_space.wrap(means)  # the walks start from the mean's point
        if cfg.resolve == "warm":
            crn = np.random.SeedSequence([cfg.seed, int(seed) & 0xFFFFFFFF, 1])
            r = tk.walk_reach(cfg.walk_steps)
            sites = start[:, None] + cfg.walk_step_size * np.arange(-r, r + 1)[None, :]
            sigmas = np.full(2 * r + 1, problem.sigma)
            index, prob, cut = tk.coupled_rows(
                sim, problem.action_space, sites, sigmas, cfg.cache_samples, crn, B
            )
        else:
            index, prob, cut = np.zeros((S, C, B)), np.zeros((S, C, B)), 0.0
            prob[..., 0] = 1.0
        with _single_thread():
            inverse = torch.linalg.inv(torch.tensor(np.eye(S) - problem.gamma * t_pi)).numpy()
        arrays = (new_params, t_pi, inverse, start, index, prob, cut, accepted, solved)
        kinds = (dtype,) * 4 + (np.int32,) + (dtype,) * 2 + (np.int32, np.bool_)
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
            ((), jnp.bool_),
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
            problem, reward, out[:7], baseline=self.config.staleness_baseline, seed=seed
        )
        return state, out[7], out[8]

    # ------------------------------------------------------------------ protocol
    def _check_problem(self, problem):
        if not isinstance(problem, Problem) or not problem.is_continuous:
            raise ValueError(
                "TRPOSolver needs a continuous-action Problem (with an action_space, means and "
                f"sigma); got {problem!r}. Use ExactSolver for a discrete problem"
            )
        tk.check_walk(problem, self.config)

    def init(self, problem: Problem, reward, rng_key) -> TRPOPolicyState:
        """Solve for ``reward`` from scratch; the chain's seed is drawn from ``rng_key``."""
        self._check_problem(problem)
        if rng_key is None:
            raise TypeError("TRPOSolver.init needs a JAX PRNG key (rng_key=jax.random.key(0))")
        reward = jnp.asarray(reward, problem.transition.dtype)
        n_inputs = tk.policy_inputs(problem, self.config).shape[1]
        n_params = tk.num_parameters(n_inputs, self.config.hidden_sizes)
        seed = self.seed_from_key(rng_key)
        params = jnp.zeros((n_params,), reward.dtype)
        return self._resolve(problem, params, reward, seed, warm=False)[0]

    def q_values(self, problem: Problem, state: TRPOPolicyState, reward):
        """``Q(s, k) = R(s) + γ Σ_s' T[s, k, s'] V^π(s')`` over the lifted MDP, shape (S, K)."""
        return reward[:, None] + state.future

    def propose(self, problem: Problem, state: TRPOPolicyState, reward, j, delta, rng_key):
        """The state and ``Q`` for ``reward`` = old + ``delta·e_j``.

        ``resolve="scratch"``: ``π_R̃`` from scratch with the chain's seed (memoised), so ``Q
        = Q_TRPO(R̃)``; ``SolveInfo.solver_called`` says whether the host ran a solve.
        ``resolve="warm"``: rank-1 update, and a warm re-solve if the policy is stale.
        Returns ``(new_state, Q (S, K), SolveInfo)``; ``SolveInfo.num_switches`` counts the
        TRPO updates a warm re-solve accepted.
        """
        self._check_problem(problem)
        cfg = self.config
        if cfg.resolve == "scratch":
            st, n, solved = self._resolve(problem, state.params, reward, state.seed, warm=False)
            return st, self.q_values(problem, st, reward), SolveInfo(solved, n)
        k_walk, k_seed = jax.random.split(rng_key)
        st = tk.rank_one_update(problem, state, j, delta)
        stale = tk.staleness_gap(problem, st, reward, k_walk, cfg) > cfg.staleness_tol
        seed = self.seed_from_key(k_seed)

        def resolve(s):
            targets = None
            if cfg.warm_improvement:
                targets = tk.improvement_targets(problem, s, reward, cfg)
            out = self._resolve(problem, s.params, reward, seed, warm=True, targets=targets)
            return out[0]._replace(seed=s.seed), out[1]

        st, n = lax.cond(stale, resolve, lambda s: (s, jnp.zeros((), jnp.int32)), st)
        st = lax.cond(
            st.since_refresh >= cfg.refresh_every,
            lambda s: tk.refresh_values(problem, s, reward),
            lambda s: s,
            st,
        )
        return st, self.q_values(problem, st, reward), SolveInfo(stale, n)
