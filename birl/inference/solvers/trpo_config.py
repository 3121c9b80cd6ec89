"""Settings of the TRPO solver: :class:`TRPOConfig` (numpy only, no torch).

The policy maths are in :mod:`birl.inference.solvers.trpo_policy`, the kernel cache in
:mod:`birl.inference.solvers.trpo_cache`, the optimiser in
:mod:`birl.inference.solvers.trpo_optim`, the solver in :mod:`birl.inference.solvers.trpo`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from birl.inference.random_walk import expected_range

__all__ = [
    "ACTIVATIONS",
    "ADVANTAGES",
    "INIT_POLICIES",
    "RESOLVES",
    "SAMPLINGS",
    "TRPOConfig",
    "walk_reach",
]

ACTIVATIONS = ("tanh", "relu")
ADVANTAGES = ("model", "critic")
INIT_POLICIES = ("lifted", "random")
RESOLVES = ("scratch", "warm")
SAMPLINGS = ("vine", "paths")


def _is_int(v) -> bool:
    return isinstance(v, int | np.integer) and not isinstance(v, bool)


_CHOICES = {
    "activation": ACTIVATIONS,
    "init_policy": INIT_POLICIES,
    "advantage": ADVANTAGES,
    "resolve": RESOLVES,
    "sampling": SAMPLINGS,
}
_INTEGERS = dict.fromkeys(
    ("init_fit_iterations", "improve_fit_iterations", "cg_iters", "max_backtracks",
     "batch_size", "horizon",
     "critic_iterations", "walk_steps", "policy_samples", "cache_samples", "refresh_every",
     "vine_actions", "vine_samples"),
    1,
) | {"cold_iterations": 0, "warm_iterations": 0, "seed": 0, "memo_size": 0,
       "onehot_max_states": 0}  # fmt: skip
_NUMBERS = {  # name: (low, high, brackets)
    "init_log_std": (-10.0, 5.0, "[]"),
    "max_kl": (0.0, math.inf, "()"),
    "cg_damping": (0.0, math.inf, "[)"),
    "backtrack_ratio": (0.0, 1.0, "()"),
    "explore_fraction": (0.0, 1.0, "[]"),
    "gae_lambda": (0.0, 1.0, "[]"),
    "discount": (0.0, 1.0, "[)"),
    "staleness_tol": (0.0, math.inf, "[)"),
    "warm_tol": (0.0, math.inf, "[)"),
    "walk_step_size": (0.0, math.inf, "()"),
    "cache_pooling": (1.0, math.inf, "[)"),
}


@dataclass(frozen=True, kw_only=True)
class TRPOConfig:
    """Settings of :class:`birl.inference.solvers.trpo.TRPOSolver` (defaults as in rllab/garage).

    Examples
    --------
    >>> TRPOConfig(max_kl=0.02).cg_iters
    10
    >>> TRPOConfig(advantage="bootstrap")
    Traceback (most recent call last):
    ...
    ValueError: advantage must be one of ('model', 'critic'); got 'bootstrap'
    """

    hidden_sizes: tuple[int, ...] = (32, 32)
    """Widths of the policy MLP's hidden layers."""
    activation: str = "tanh"
    """Hidden-layer non-linearity: ``"tanh"`` or ``"relu"``."""
    init_policy: str = "lifted"
    """Cold start: ``"lifted"`` fits the mean to the lifted MDP's optimal candidate means
    (behaviour cloning) before the TRPO iterations; ``"random"`` starts from the middle of the
    action interval."""
    init_log_std: float | None = None
    """Initial log standard deviation ``ℓ`` of the normalised action ``u``; ``None``: the
    lifted candidates' ``σ`` with ``init_policy="lifted"``, ``0.5`` with ``"random"`` (std
    1.65 rad on a circle: the first iterations see most of the circle from every state; at
    garage's 0, states whose best angle lies opposite the initial mean stall)."""
    explore_fraction: float = 0.8
    """A cold solve holds the policy's std above a floor that falls linearly from its initial
    value to 0 over the first ``explore_fraction`` of ``cold_iterations``, and below its
    initial value throughout: the Gaussian smooths the piecewise-constant ``Q(s, a)`` of an
    angle over a wide arc first and narrows it gradually, so a state's mean is not caught on
    a plateau of a sector before it has seen the better ones, while a std grown past the
    circle (a uniform policy, whose mean has no gradient) cannot trap it. A step that leaves
    the band is cut back to its edge. ``0``: no band."""
    onehot_max_states: int = 256
    """Append one-hot state indicators to the standardised features as network inputs when
    the problem has at most this many states, so that each state's mean can move on its own
    (with features alone, states far from a second goal copied the first goal's heading);
    ``0``: features only."""
    init_fit_iterations: int = 200
    """L-BFGS iterations of the ``"lifted"`` behaviour-cloning fit."""
    max_kl: float = 0.01
    """Trust region: bound on the mean KL(π_old ‖ π_new) over the batch's states."""
    cg_iters: int = 10
    """Conjugate-gradient iterations for the natural-gradient direction."""
    cg_damping: float = 0.1
    """Damping ``λ`` of the Fisher-vector product ``(F + λI) v``."""
    backtrack_ratio: float = 0.8
    """Shrink factor of the backtracking line search."""
    max_backtracks: int = 15
    """Line-search steps before an update is rejected (the policy then stays)."""
    gae_lambda: float = 0.97
    """GAE(λ) parameter of the advantage estimate."""
    discount: float | None = None
    """Discount of the rollouts' returns; ``None`` uses ``problem.gamma``."""
    sampling: str = "vine"
    """TRPO's batch (Schulman et al. 2015, §5). ``"vine"`` (default): every state, with
    ``vine_actions`` actions drawn from the policy at each, scored by the model's one-step
    ``Q^π(s, a) = R(s) + γ E[V^π(s') | s, a]`` (in closed form where the domain gives it,
    else ``vine_samples`` simulator draws) less the state's mean over its actions; the
    trust region and the surrogate weight the states uniformly. ``"paths"``: the single-path
    batch of ``batch_size // horizon`` rollouts from uniform starts with GAE advantages."""
    vine_actions: int = 32
    """Actions per state of the ``"vine"`` batch."""
    vine_samples: int = 16
    """Simulator draws per action for ``E[V^π(s') | s, a]`` of the ``"vine"`` batch when no
    closed form is known."""
    state_advantages: bool = True
    """``"vine"``: divide each state's advantages by their sd (plus a tenth of the mean sd
    over states), so every state's mean gets an equal share of the step — states far from
    the reward, whose advantages are ``γ^distance`` smaller, move as surely as the near ones;
    ``False``: one scale for the whole batch."""
    batch_size: int = 5000
    """Simulator steps per TRPO iteration of the ``"paths"`` batch (``batch_size // horizon``
    parallel rollouts)."""
    horizon: int = 20
    """Steps per rollout, from a uniformly drawn start state."""
    cold_iterations: int = 100
    """TRPO iterations of a solve from freshly initialised parameters."""
    warm_iterations: int = 10
    """TRPO iterations (at most, see ``warm_tol``) of a re-solve warm-started from the cached
    policy."""
    warm_tol: float | None = 0.01
    """Early stop of a warm re-solve: once an iteration raises the mean over states of
    ``V^π`` (the objective from TRPO's uniform start states) by less than ``warm_tol``, the
    re-solve stops and keeps the better of the last two iterates. In a warm re-solve every
    iteration's ``T_π`` replays one random stream (common random numbers), so the gain is
    measured without the independent Monte Carlo noise of two estimates (±0.1 at 400 samples
    per state on the thesis Object-World, ten times the gains). ``None``: always
    ``warm_iterations``; only with ``advantage="model"``."""
    warm_improvement: bool = True
    """Begin a warm re-solve with a policy-improvement step: at every state where a
    candidate (lifted or random-walk) beats the cached policy by more than ``staleness_tol``
    under the proposed reward — ``Q^π`` from the kernel's cache — the policy's mean is moved
    to the best candidate's mean by a minimum-norm Gauss–Newton fit from ``θ`` that holds the
    other states' means; the TRPO iterations then refine it. ``False``: TRPO iterations only
    (a policy drifts far from optimal when the optimal action of a state jumps, which local
    trust-region steps are slow to follow)."""
    improve_fit_iterations: int = 5
    """Gauss–Newton iterations (at most) of the improvement step's fit of the mean."""
    advantage: str = "model"
    """``"model"``: TD errors of the exact tabular ``V^π`` of the lifted MDP; ``"critic"``: a
    learned value MLP fitted by regression."""
    critic_iterations: int = 20
    """L-BFGS iterations of each critic fit (``advantage="critic"``)."""
    staleness_tol: float = 0.05
    """A candidate beating the policy by more than this makes it stale."""
    staleness_baseline: bool = False
    """``resolve="warm"`` only. ``True``: count a candidate's lead over the policy from its lead
    when the policy was solved, so the solver's residual suboptimality does not make every
    proposal stale — which also excuses those gaps for the whole life of the policy, so the
    likelihood then uses ``Q`` of a policy known to be suboptimal; ``False`` (default): the
    plain rule ``Q^π(s, Δ) − V^π(s) > tol``."""
    walk_steps: int = 10
    """``n``: steps of the per-state random walk of candidate means."""
    walk_step_size: float = 0.1
    """``h``: lattice step of the random walk, in action units (radians for an angle)."""
    policy_samples: int = 400
    """Monte Carlo samples per state for the Gaussian policy's ``T_π``."""
    cache_samples: int = 200
    """Monte Carlo samples per (state, distribution) of the kernel's cached rows: the
    policy's ``T_π`` and the random-walk candidates', drawn with common random numbers."""
    cache_pooling: float = 3.0
    """``resolve="warm"`` only: the random-walk candidates' rows share one Monte Carlo pool
    (:func:`~birl.inference.solvers.trpo_cache.pooled_rows`, multiple importance sampling),
    each candidate drawing ``⌈cache_samples / cache_pooling⌉`` actions, so a re-solve makes
    ``cache_pooling`` times fewer simulator calls for its walk. Neighbouring candidates
    overlap, so each row still has an effective sample size of about ``cache_samples``
    (``benchmarks/trpo.py`` measures it). ``1``: every candidate draws ``cache_samples`` on
    its own (:func:`~birl.inference.solvers.trpo_cache.coupled_rows`)."""
    refresh_every: int = 1000
    """Rank-1 value updates between recomputations ``V = (I − γT_π)⁻¹ R`` from scratch."""
    seed: int = 0
    """Mixed into every seed the solver derives from a JAX key (independent solvers)."""
    resolve: str = "scratch"
    """How a PolicyWalk proposal ``R̃`` gets its ``Q``. ``"scratch"`` (default): ``Q_TRPO(R̃)``,
    a solve from the ``R̃``-dependent start (``init_policy``) with the chain's fixed random
    numbers, so ``Q`` is a function of ``R̃`` and the chain samples a defined posterior (see
    :class:`birl.inference.solvers.trpo.TRPOSolver`); solves are memoised per reward. ``"warm"``:
    the cached policy is kept unless stale, else re-solved warm-started from it with fresh
    random numbers — faster, but the ``Q`` then depends on the chain's history and the chain
    has no defined target."""
    memo_size: int = 2048
    """Rewards whose ``Q_TRPO`` (policy parameters and ``T_π``) the solver keeps on the host
    (least recently used dropped first); ``0``: no memo."""

    def __post_init__(self):
        hs = self.hidden_sizes
        if not (isinstance(hs, tuple) and all(_is_int(h) and h >= 1 for h in hs)):
            raise ValueError(
                f"hidden_sizes must be a tuple of positive integers, e.g. (32, 32); got {hs!r}"
            )
        for name, choices in _CHOICES.items():
            if getattr(self, name) not in choices:
                raise ValueError(f"{name} must be one of {choices}; got {getattr(self, name)!r}")
        for name, low in _INTEGERS.items():
            v = getattr(self, name)
            if not (_is_int(v) and v >= low):
                raise ValueError(f"{name} must be an integer >= {low}; got {v!r}")
        for name, (lo, hi, brackets) in _NUMBERS.items():
            v = getattr(self, name)
            if v is None and name in ("init_log_std", "discount", "warm_tol"):
                continue
            ok = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
            ok = ok and (v >= lo if brackets[0] == "[" else v > lo)
            if not (ok and (v <= hi if brackets[1] == "]" else v < hi)):
                raise ValueError(
                    f"{name} must be a number in {brackets[0]}{lo}, {hi}{brackets[1]}; got {v!r}"
                )
        for name in ("staleness_baseline", "warm_improvement", "state_advantages"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be a bool; got {getattr(self, name)!r}")
        if self.batch_size < self.horizon:
            raise ValueError(
                f"batch_size must be at least one rollout of horizon {self.horizon} steps; "
                f"got batch_size={self.batch_size}"
            )

    @property
    def walk_sites(self) -> int:
        """``C = 2·walk_reach(n) + 1``: the lattice sites a walk can visit around its start
        (the kernel caches a transition row for each; ``B``, the successors kept per row, is
        :func:`~birl.inference.solvers.trpo_cache.walk_successors`)."""
        return 2 * walk_reach(self.walk_steps) + 1


def walk_reach(n: int) -> int:
    """Largest lattice offset ``r`` a walk of :func:`random_walk_candidates` can return.

    The walk stops when its range first reaches ``⌈sqrt(8n/π)⌉`` sites (or after ``n``
    steps), and the range grows by at most one site per step, so every visited offset ``o``
    has ``|o| ≤ ⌈sqrt(8n/π)⌉ − 1``.
    """
    return min(int(n), math.ceil(expected_range(int(n))) - 1)
