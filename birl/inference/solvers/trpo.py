"""TRPO policy solver for PolicyWalk (PyTorch, through :mod:`~.trpo_optim`).

The TRPO solver is split by concern, all in :mod:`birl.inference.solvers`: the settings
(:mod:`~.trpo_config`), the Gaussian MLP policy ``u ~ N(f_θ(x̂_s), exp(ℓ)²)``, ``a = wrap(c +
w·u)``, its flat parameters, ``T_π`` and ``V^π`` (:mod:`~.trpo_policy`, numpy), the closed-form
``T_π`` of the thesis world (:mod:`~.trpo_transition`), the Monte Carlo rows and the
kernel-side cache — rank-1 updates, the staleness check (:mod:`~.trpo_cache`, numpy/JAX), the
batches (:mod:`~.trpo_rollout`), the TRPO iteration itself — natural gradient, trust region,
line search — in :mod:`~.trpo_optim`, the only module that imports torch, and one solve
(:func:`trpo_solve`) in :mod:`~.trpo_solve`; this module holds the solver object. The simulator
always receives the real action — taken modulo ``2π`` for an angle, clipped for an
acceleration — never a candidate index.

**Cold start.** ``init_policy="lifted"`` (default) first fits the mean (L-BFGS) to the means
of the lifted MDP's optimal candidates for the reward (policy iteration on
``problem.transition``) and sets the std to the candidates' ``σ``; TRPO then refines it
(continuous means between the candidates, a smaller std). ``init_policy="random"`` starts
from fresh parameters (a near-constant mean, std 1.65 in ``u``) and TRPO alone learns the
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
:func:`birl.inference.solvers.trpo_cache.improvement_targets`) — then at most ``warm_iterations``
TRPO iterations, stopping early (``warm_tol``) once an iteration raises the mean of ``V^π``
over states by less than ``warm_tol`` (each iteration's ``V^π`` replays one random stream).
Its ``Q`` depends on the chain's history, so that chain has no defined target; the delayed
acceptance kernel (:mod:`birl.inference.delayed_acceptance`) makes the valid chain cheap.
Solves run on the host through ``jax.pure_callback`` with numpy and torch seeds derived from
the chain's key. ``torch.set_num_threads(1)`` holds during a solve (and torch's LAPACK does
its linear solves).
"""

from __future__ import annotations

import copy
import hashlib
import math
from collections import OrderedDict
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from birl import require_extra
from birl.inference.solvers import trpo_cache as tc
from birl.inference.solvers.protocol import SolveInfo
from birl.inference.solvers.trpo_cache import HostSolve, TRPOPolicyState
from birl.inference.solvers.trpo_config import TRPOConfig, walk_reach
from birl.inference.solvers.trpo_optim import (
    TRPODivergenceError,
    _inverse,
    _solve,
    conjugate_gradient,
    fisher_vector_product,
    gaussian_fisher_product,
    gaussian_kl,
    init_params,
    mlp_jacobian,
    trpo_step,
)
from birl.inference.solvers.trpo_policy import (
    gaussian_policy_transition,
    num_parameters,
    policy_inputs,
    policy_means,
    trpo_policy_value,
)
from birl.inference.solvers.trpo_rollout import gae
from birl.inference.solvers.trpo_solve import IterationRecord, TRPOResult, trpo_solve
from birl.inference.solvers.trpo_transition import closed_form_policy_transition
from birl.models.problem import Problem

require_extra("the TRPO solver (solver='trpo', method birl-trpo)", ("torch",), "trpo")


__all__ = [
    "HostSolve",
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

# ---------------------------------------------------------------------------- host problems
_ARRAY_FIELDS = ("transition", "means", "neighbours", "local_transition")
_HOST_PROBLEMS: OrderedDict = OrderedDict()


def _problem_arrays(problem: Problem) -> tuple:
    """The problem's arrays, which travel to a host callback as operands: inside a compiled
    chain they may be tracers (the problem an argument of the program)."""
    return tuple(getattr(problem, name) for name in _ARRAY_FIELDS)


def _fingerprint(problem: Problem) -> bytes:
    """A digest of everything a solve reads from the problem (the memo's key): transition
    tensor, means, features, discount, ``σ`` and action space."""
    h = hashlib.blake2b(digest_size=16)
    for name in ("transition", "means", "features"):
        value = getattr(problem, name)
        a = np.ascontiguousarray(np.asarray(0.0 if value is None else value))
        h.update(a.dtype.str.encode() + str(a.shape).encode() + a.tobytes())
    h.update(repr((float(problem.gamma), problem.sigma, problem.action_space)).encode())
    return h.digest()


def _host_problem(template: Problem, arrays) -> Problem:
    """``template`` with its arrays replaced by the callback's numpy operands (cached)."""
    arrays = [np.asarray(a) for a in arrays]
    p = copy.copy(template)
    for name, a in zip(_ARRAY_FIELDS, arrays):
        object.__setattr__(p, name, a)
    key = _fingerprint(p)
    cached = _HOST_PROBLEMS.get(key)
    if cached is not None:
        _HOST_PROBLEMS.move_to_end(key)
        return cached
    _HOST_PROBLEMS[key] = p
    while len(_HOST_PROBLEMS) > 8:
        _HOST_PROBLEMS.popitem(last=False)
    return p


# ---------------------------------------------------------------------------- the solver
@dataclass(frozen=True, eq=False)
class TRPOSolver:
    """TRPO solver for PolicyWalk (see the module docstring).

    Implements :class:`~birl.inference.solvers.protocol.PolicySolver`.

    **The target.** With ``config.resolve="scratch"`` (default) a reward ``R`` is scored with

        Q_TRPO(s, k; R) = R(s) + γ Σ_s' T[s, k, s'] V^{π_R}(s'),   V^{π_R} = (I − γ T_{π_R})⁻¹ R,

    where ``π_R`` is the Gaussian policy of a TRPO solve for ``R`` from the start
    ``config.init_policy`` (``"random"``: fixed initial parameters; ``"lifted"``: fitted to
    the lifted optimum of ``R``) with every random number — initialisation, rollouts, the
    Monte Carlo ``T_π`` — drawn from generators seeded with the chain's seed (fixed when the
    chain starts, :attr:`TRPOPolicyState.seed`), and ``T_{π_R}`` in closed form where the
    domain gives one (:mod:`birl.inference.solvers.trpo_transition`). ``Q_TRPO`` is a deterministic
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
        :func:`~birl.inference.solvers.trpo_transition.closed_form_policy_transition` recognises the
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
        means, std = policy_means(problem, params, self.config)
        if self._transition is not None:
            return np.asarray(self._transition(means, std), float), means
        crn = np.random.SeedSequence([self.config.seed, int(seed) & 0xFFFFFFFF, 1])
        space, n_mc = problem.action_space, self.config.cache_samples
        return tc.coupled_rows(self.simulator, space, means[:, None], [std], n_mc, crn)[:, 0], means

    def solve_from_scratch(self, problem: Problem, reward, seed: int):
        """``(params, T_π, solved)`` of ``π_R``: the policy behind ``Q_TRPO(R)`` (host side).

        A cold solve for ``reward`` with the chain's ``seed`` (see the class docstring), and
        its ``T_π``; memoised per ``(problem, reward, seed)`` — ``solved`` is false when the
        memo answered. A deterministic function of its arguments.
        """
        r = np.asarray(reward)
        key = (_fingerprint(problem), int(seed), r.dtype.str, r.tobytes())
        memo, size = self._memo, self.config.memo_size
        hit = memo.get(key)
        if hit is not None:
            memo.move_to_end(key)
            return hit[0], hit[1], False
        result = self.solve(problem, np.asarray(r, float), seed=int(seed))
        t_pi, _ = self._policy_rows(problem, result.params, seed)
        if size:
            memo[key] = (result.params, t_pi)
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

        def host(r, sd, *arrays):
            q, solved = self._q_and_solved(_host_problem(problem, arrays), r, int(sd))
            return np.asarray(q, dtype), np.asarray(solved)

        shapes = (jax.ShapeDtypeStruct((S, K), dtype), jax.ShapeDtypeStruct((), jnp.bool_))
        return jax.pure_callback(
            host, shapes, reward, seed, *_problem_arrays(problem), vmap_method="sequential"
        )

    def seed_from_key(self, rng_key):
        """The chain's seed (() int32) drawn from a JAX key."""
        return jax.random.randint(rng_key, (), 0, np.iinfo(np.int32).max)

    def resolve_on_host(self, problem: Problem, warm: bool, params, reward, seed: int,
                        targets=None, *, width=None) -> HostSolve:  # fmt: skip
        """What the kernel's host callback runs (numpy in, numpy out; deterministic in ``seed``).

        ``warm`` false: the policy ``π_R`` of :meth:`solve_from_scratch`. ``warm`` true
        (``resolve="warm"``): a TRPO solve warm-started from ``params``, after the
        improvement step towards ``targets`` if given. Then the policy's ``T_π``, ``(I −
        γT_π)⁻¹`` and — for ``resolve="warm"`` — the random-walk candidates' rows, drawn with
        common random numbers from one pool (``config.cache_pooling``; with
        ``resolve="scratch"`` the walk is not used and its rows are placeholders). Returns
        a :class:`~birl.inference.solvers.trpo_cache.HostSolve` in the problem's dtype
        (indices int32); ``width``: the successors ``B`` kept per walk row (default
        :func:`~birl.inference.solvers.trpo_cache.walk_successors`).
        """
        cfg, S, sim = self.config, problem.num_states, self.simulator
        dtype = np.dtype(problem.transition.dtype)
        C = cfg.walk_sites
        B = tc.walk_successors(problem) if width is None else int(width)
        if warm:
            targets = None if targets is None else np.asarray(targets, float)
            result = self.solve(problem, np.asarray(reward, float), seed=int(seed),
                                params=np.asarray(params, float), targets=targets)  # fmt: skip
            new_params, accepted, solved = result.params, result.num_accepted, True
            t_pi, means = self._policy_rows(problem, new_params, seed)
        else:
            new_params, t_pi, solved = self.solve_from_scratch(problem, reward, int(seed))
            means, _ = policy_means(problem, new_params, cfg)
            accepted = 0
        start = problem.action_space.wrap(means)  # the walks start from the mean's point
        if cfg.resolve == "warm":
            crn = np.random.SeedSequence([cfg.seed, int(seed) & 0xFFFFFFFF, 1])
            r = walk_reach(cfg.walk_steps)
            sites = start[:, None] + cfg.walk_step_size * np.arange(-r, r + 1)[None, :]
            sigmas = np.full(2 * r + 1, problem.sigma)
            if cfg.cache_pooling > 1.0:
                n_walk = math.ceil(cfg.cache_samples / cfg.cache_pooling)
                rows = tc.pooled_rows
            else:
                n_walk, rows = cfg.cache_samples, tc.coupled_rows
            index, prob, cut = rows(sim, problem.action_space, sites, sigmas, n_walk, crn, B)
        else:
            index, prob, cut = np.zeros((S, C, B)), np.zeros((S, C, B)), 0.0
            prob[..., 0] = 1.0
        inverse = _inverse(np.eye(S) - problem.gamma * t_pi)
        arrays = (new_params, t_pi, inverse, start, index, prob, cut, accepted, solved)
        kinds = (dtype,) * 4 + (np.int32,) + (dtype,) * 2 + (np.int32, np.bool_)
        return HostSolve(*(np.asarray(a, k) for a, k in zip(arrays, kinds)))

    def _resolve(self, problem, params, reward, seed, *, warm: bool, targets=None):
        """``(state, num_accepted, solved)``: :meth:`resolve_on_host` through a host callback,
        and the kernel state built from its :class:`HostSolve`."""
        S, C = problem.num_states, self.config.walk_sites
        if self.config.resolve == "scratch":
            B = 1  # the walk is not used
        elif isinstance(problem.transition, jax.core.Tracer):
            B = S  # the problem is an argument of the compiled chain: keep every successor
        else:
            B = tc.walk_successors(problem)
        dtype = problem.transition.dtype
        kinds = HostSolve(
            params=(params.shape, dtype),
            policy_transition=((S, S), dtype),
            inverse=((S, S), dtype),
            walk_start=((S,), dtype),
            walk_index=((S, C, B), jnp.int32),
            walk_prob=((S, C, B), dtype),
            truncated_mass=((), dtype),
            num_accepted=((), jnp.int32),
            solved=((), jnp.bool_),
        )
        shapes = HostSolve(*(jax.ShapeDtypeStruct(shape, kind) for shape, kind in kinds))
        arrays = _problem_arrays(problem)

        def host(params, reward, seed, targets, *arrays):
            return self.resolve_on_host(_host_problem(problem, arrays), warm, params, reward,
                                        seed, None if targets.ndim == 0 else targets,
                                        width=B)  # fmt: skip

        no_targets = jnp.zeros((), reward.dtype) if targets is None else targets
        out = jax.pure_callback(
            host, shapes, params, reward, seed, no_targets, *arrays, vmap_method="sequential"
        )
        state = tc.assemble_state(
            problem, reward, out, baseline=self.config.staleness_baseline, seed=seed
        )
        return state, out.num_accepted, out.solved

    # ------------------------------------------------------------------ protocol
    def _check_problem(self, problem):
        if not isinstance(problem, Problem) or not problem.is_continuous:
            raise ValueError(
                "TRPOSolver needs a continuous-action Problem (with an action_space, means and "
                f"sigma); got {problem!r}. Use ExactSolver for a discrete problem"
            )
        tc.check_walk(problem, self.config)

    def init(self, problem: Problem, reward, rng_key) -> TRPOPolicyState:
        """Solve for ``reward`` from scratch; the chain's seed is drawn from ``rng_key``."""
        self._check_problem(problem)
        if rng_key is None:
            raise TypeError("TRPOSolver.init needs a JAX PRNG key (rng_key=jax.random.key(0))")
        reward = jnp.asarray(reward, problem.transition.dtype)
        n_inputs = policy_inputs(problem, self.config).shape[1]
        n_params = num_parameters(n_inputs, self.config.hidden_sizes)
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
        st = tc.rank_one_update(problem, state, j, delta)
        stale = tc.staleness_gap(problem, st, reward, k_walk, cfg) > cfg.staleness_tol
        seed = self.seed_from_key(k_seed)

        def resolve(s):
            targets = None
            if cfg.warm_improvement:
                targets = tc.improvement_targets(problem, s, reward, cfg)
            out = self._resolve(problem, s.params, reward, seed, warm=True, targets=targets)
            return out[0]._replace(seed=s.seed), out[1]

        st, n = lax.cond(stale, resolve, lambda s: (s, jnp.zeros((), jnp.int32)), st)
        st = lax.cond(
            st.since_refresh >= cfg.refresh_every,
            lambda s: tc.refresh_values(problem, s, reward),
            lambda s: s,
            st,
        )
        return st, self.q_values(problem, st, reward), SolveInfo(stale, n)

    def commit(self, problem: Problem, state: TRPOPolicyState, proposal: TRPOPolicyState,
               reward, accept) -> TRPOPolicyState:  # fmt: skip
        """The next state: ``proposal`` (a complete state, see :meth:`propose`) if ``accept``,
        else ``state``, selected array by array."""
        return jax.tree.map(lambda new, old: jnp.where(accept, new, old), proposal, state)
