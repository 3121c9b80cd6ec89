"""What a method takes and returns: its configuration dataclasses and :class:`TrialResult`.

The learners themselves and their registry are in :mod:`birl.experiments.methods`, which
re-exports every name here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from birl._validate import check_int, check_positive
from birl.inference.gpirl_fit import GPIRLConfig

__all__ = [
    "BIRLConfig",
    "GPIRLMethodConfig",
    "MaxEntMethodConfig",
    "NUTSConfig",
    "ReferenceConfig",
    "TrialResult",
]


# --------------------------------------------------------------------------- result
@dataclass(frozen=True, kw_only=True, eq=False)
class TrialResult:
    """What a method returns for one trial.

    Attributes
    ----------
    method : str
    reward : numpy.ndarray, shape (S,)
        The learned reward (a BIRL method's posterior mean).
    wall_time : float
        Seconds the method took (compilation included).
    posterior : numpy.ndarray, shape (chain, draw, S), optional
        Posterior reward draws (Bayesian methods).
    sample_stats : dict of numpy.ndarray (chain, draw), optional
        The kernel's extra fields for the recorded draws.
    diagnostics : dict of str → scalar
        Method-specific numbers (acceptance rate, solver calls, objective, evaluations, ...).
    """

    method: str
    reward: np.ndarray
    wall_time: float
    posterior: np.ndarray | None = None
    sample_stats: dict | None = None
    diagnostics: dict = field(default_factory=dict)

    def __post_init__(self):
        r = np.asarray(self.reward, dtype=np.float64)
        if r.ndim != 1 or not np.all(np.isfinite(r)):
            raise ValueError(
                f"{self.method}: the learned reward must be a finite array of shape (S,); got "
                f"shape {r.shape}" + ("" if r.ndim != 1 else " with NaN or infinite entries")
            )
        object.__setattr__(self, "reward", r)
        if self.posterior is not None:
            p = np.asarray(self.posterior)
            if p.ndim != 3 or p.shape[-1] != r.shape[0]:
                raise ValueError(
                    f"{self.method}: posterior draws must have shape (chain, draw, S) with "
                    f"S = {r.shape[0]}; got {p.shape}"
                )
            object.__setattr__(self, "posterior", p)
            for name, v in (self.sample_stats or {}).items():
                if np.shape(v) != p.shape[:2]:
                    raise ValueError(
                        f"{self.method}: sample stat {name!r} must have shape (chain, draw) = "
                        f"{p.shape[:2]}; got {np.shape(v)}"
                    )
        elif self.sample_stats:
            raise ValueError(f"{self.method}: sample_stats given without posterior draws")


# --------------------------------------------------------------------------- configs
@dataclass(frozen=True, kw_only=True)
class BIRLConfig:
    """PolicyWalk settings of the BIRL methods (defaults: the thesis worlds, see the module).

    The package's one BIRL configuration: the driving fits use it with their own defaults
    (:class:`birl.experiments.DrivingBIRLConfig`, a subclass)."""

    prior: str = "uniform"
    """Reward prior of :func:`birl.models.birl_model`."""
    r_max: float = 1.0
    """Half-width of the uniform prior's box ``[-r_max, r_max]^S``."""
    step_size: float = 0.1
    """Lattice step ``δ`` (divides ``r_max``)."""
    alpha: float = 5.0
    """Expert rationality ``α`` of the likelihood."""
    num_chains: int = 2
    """Chains, run one after the other."""
    num_warmup: int = 5000
    """Discarded iterations per chain."""
    num_samples: int = 10000
    """Iterations per chain after warm-up."""
    thinning: int = 20
    """Every ``thinning``-th iteration is recorded."""
    solver: str = "exact"
    """``"exact"`` (:class:`~birl.inference.ExactSolver`) or ``"trpo"``."""
    trpo: Any = None
    """A ``TRPOConfig`` for ``solver="trpo"`` (``None``: the solver's defaults)."""
    adapt_step_size: Any = False
    """Adapt the lattice step during warm-up (:class:`birl.inference.PolicyWalk`). ``False``
    for the methods of the committed Table 6.1, which used the fixed step."""
    redraw_prob: float = 0.0
    """Share of coordinate moves that redraw from the box (0: the committed table's kernel)."""
    shift_move: bool = False
    """Follow each coordinate move by the shift move ``R ± δ·1``."""
    converge: bool = False
    """Run :func:`birl.inference.converge.run_until_converged` (``num_chains`` chains,
    first round ``num_samples``, doubling to ``max_samples``) instead of fixed lengths."""
    max_samples: int = 320_000
    """Cap on the iterations per chain of a converging run."""
    rhat_max: float = 1.05
    """R-hat threshold of a converging run."""
    ess_min: float = 400.0
    """Bulk-ESS threshold of a converging run."""
    transition: str = "exact"
    """``"exact"``: the world's lifted MDP; ``"monte_carlo"``: grid and random-walk candidates
    counted online from the simulator (:mod:`birl.experiments.online_model`, ``birl-mc``)."""
    samples_per_candidate: int = 200
    """Simulator steps per ``(state, candidate)`` when ``transition="monte_carlo"``."""

    def __post_init__(self):
        if self.solver not in ("exact", "trpo"):
            raise ValueError(f"BIRLConfig.solver must be 'exact' or 'trpo'; got {self.solver!r}")
        if self.transition not in ("exact", "monte_carlo"):
            raise ValueError(
                f"BIRLConfig.transition must be 'exact' or 'monte_carlo'; got {self.transition!r}"
            )
        for name in ("num_chains", "num_samples", "thinning", "samples_per_candidate"):
            check_int(f"BIRLConfig.{name}", getattr(self, name))
        check_int("BIRLConfig.num_warmup", self.num_warmup, 0)
        if self.num_samples % self.thinning:
            raise ValueError(
                f"BIRLConfig.num_samples ({self.num_samples}) must be a multiple of thinning "
                f"({self.thinning})"
            )
        for name in ("r_max", "step_size", "alpha"):
            check_positive(f"BIRLConfig.{name}", getattr(self, name))


@dataclass(frozen=True, kw_only=True)
class NUTSConfig:
    """NUTS settings of ``birl-nuts`` (:func:`birl.inference.run_nuts`).

    The lengths were chosen on training seeds of thesis settings 1 and 5 (root seed 12345, not
    the table's trial seeds), see :func:`birl.experiments.methods._nuts`.
    """

    prior: str = "uniform"
    """Reward prior of :func:`birl.models.birl_model`."""
    r_max: float = 1.0
    """Half-width of the uniform prior's box ``[-r_max, r_max]^S``."""
    alpha: Any = None
    """Expert rationality ``α`` (a float or a hyperprior); ``None``: that of ``birl-exact``."""
    num_chains: int = 4
    """Chains, from over-dispersed starts, run one after the other."""
    num_warmup: int = 500
    """Adaptation iterations per chain (discarded)."""
    num_samples: int = 500
    """Draws per chain of the first round (the chains are then extended, doubling, from where
    they stopped until converged or ``max_samples``)."""
    max_samples: int = 4000
    """Cap on the draws per chain."""
    rhat_max: float = 1.01
    """Worst rank-normalised split R-hat a converged run reaches (1.01, NUTS's threshold)."""
    ess_min: float = 400.0
    """Least bulk ESS a converged run reaches."""
    target_accept_prob: float = 0.8
    """Dual-averaging target of the step size."""
    max_tree_depth: int = 10
    """Largest NUTS tree (``2^depth − 1`` leapfrog steps)."""

    def __post_init__(self):
        for name in ("num_chains", "num_samples", "max_samples", "max_tree_depth"):
            check_int(f"NUTSConfig.{name}", getattr(self, name))
        check_int("NUTSConfig.num_warmup", self.num_warmup, 0)
        if self.max_samples < self.num_samples:
            raise ValueError(
                f"NUTSConfig.max_samples ({self.max_samples}) must be >= num_samples "
                f"({self.num_samples})"
            )
        if not 0.0 < self.target_accept_prob < 1.0:
            raise ValueError(
                f"NUTSConfig.target_accept_prob must lie in (0, 1); got {self.target_accept_prob}"
            )


@dataclass(frozen=True, kw_only=True)
class GPIRLMethodConfig:
    """GPIRL on the discretised angle (the reference's defaults)."""

    num_directions: int = 8
    """Compass directions of the discretisation."""
    num_inducing: int = 64
    """Inducing states (demonstrated states padded at random)."""
    restarts: int = 5
    """Random starts of ``u``."""
    gpirl: GPIRLConfig = field(default_factory=GPIRLConfig)
    """Kernel initialisation, priors and tolerances."""


@dataclass(frozen=True, kw_only=True)
class MaxEntMethodConfig:
    """MaxEnt IRL on the discretised angle, linear in the world's features."""

    num_directions: int = 8
    """Compass directions of the discretisation."""
    l2: float = 0.0
    """Weight of the Gaussian penalty on the weights (0: maximum likelihood)."""
    restarts: int = 1
    """Random starts (the objective is concave)."""


@dataclass(frozen=True, kw_only=True)
class ReferenceConfig:
    """The reference rows: the zero reward and a draw from the uniform prior."""

    r_max: float = 1.0
    """Half-width of the uniform prior the ``prior`` row draws from."""
