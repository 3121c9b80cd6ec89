"""One trial: its seeds, its world and demonstrations, a method's fit and the metrics.

Object-World's trials are built here; :func:`run_trial` runs a trial of any domain of
:data:`~birl.experiments.domains.DOMAINS` (a driving domain's trial is a cross-validation
fold, :mod:`birl.experiments.driving_trials`).

**Seeds.** Every number a trial draws comes from the sweep's one ``root_seed`` through
:class:`numpy.random.SeedSequence` with a ``spawn_key`` naming what it is for:

===================  ====================================================  ==================
stream               ``SeedSequence(root_seed, spawn_key=...)``            used as
===================  ====================================================  ==================
world placement      ``(setting, trial, 0)``                                ``thesis(seed=)``
demonstrations       ``(setting, trial, 1)``                                JAX key
method               ``(setting, trial, 2, crc32(method name))``            JAX key
===================  ====================================================  ==================

(two 32-bit words of ``generate_state`` make a ``threefry2x32`` key; the placement seed is one
word). The world and the demonstrations depend on ``(root_seed, setting, trial)`` only, so all
methods of a trial learn from the same world and the same demonstrations; a method's own
randomness also depends on its name (not on its position in a list), so adding a method to a
sweep changes no other method's numbers. :func:`run_trial` re-runs any trial alone.

**Metrics.** :func:`birl.reports.learning_metrics` of the learned reward — ILE for p = 1, 2, ∞
and EVD — with both policies evaluated under the world's true reward on its lifted MDP (the
expert's MDP): ``π_L`` is the optimal lifted policy (all K candidates) of the learned reward,
for the baselines too (they are fitted on the 8-direction discretisation).
"""

from __future__ import annotations

import zlib
from typing import Any, NamedTuple

import jax
import numpy as np

from birl._validate import check_int
from birl.domains import objectworld
from birl.experiments.domains import DOMAINS, check_domain, domain_settings, get_domain
from birl.experiments.methods import TrialResult, get_method
from birl.inference.checkpoint import problem_fingerprint
from birl.models import Demonstrations, Problem
from birl.reports import learning_metrics

__all__ = [
    "DOMAINS",
    "TrialOutcome",
    "TrialSeeds",
    "build_trial",
    "check_domain",
    "domain_settings",
    "metrics_problem",
    "objectworld_trials",
    "run_trial",
    "trial_seeds",
]

_METRIC_PROBLEMS: dict[str, Problem] = {}


class TrialSeeds(NamedTuple):
    """The seeds of one trial (see the module docstring)."""

    world_seed: int
    """Seed of the object placement (``objectworld.thesis(seed=)``)."""
    demo_key: jax.Array
    """JAX key of the demonstrations."""
    method_key: jax.Array
    """JAX key handed to the method."""


def _key(seq: np.random.SeedSequence) -> jax.Array:
    words = seq.generate_state(2, np.uint32)
    return jax.random.wrap_key_data(np.asarray(words, np.uint32), impl="threefry2x32")


def _check_int(name: str, value, low: int) -> int:
    return check_int(name, value, low)


def trial_seeds(root_seed: int, setting: int, trial: int, method: str) -> TrialSeeds:
    """Seeds of trial ``trial`` of ``setting`` for ``method``, derived from ``root_seed``.

    Examples
    --------
    >>> a = trial_seeds(0, 1, 3, "birl-exact")
    >>> b = trial_seeds(0, 1, 3, "gpirl")
    >>> a.world_seed == b.world_seed, bool((jax.random.key_data(a.demo_key)
    ...                                     == jax.random.key_data(b.demo_key)).all())
    (True, True)
    """
    root_seed = _check_int("root_seed", root_seed, 0)
    setting = _check_int("setting", setting, 0)
    trial = _check_int("trial", trial, 0)
    if not isinstance(method, str) or not method:
        raise TypeError(f"method must be a method name (str); got {method!r}")
    tag = zlib.crc32(method.encode("utf-8"))
    world = np.random.SeedSequence(root_seed, spawn_key=(setting, trial, 0))
    demos = np.random.SeedSequence(root_seed, spawn_key=(setting, trial, 1))
    own = np.random.SeedSequence(root_seed, spawn_key=(setting, trial, 2, tag))
    return TrialSeeds(int(world.generate_state(1, np.uint32)[0]), _key(demos), _key(own))


def build_trial(domain: str, setting: int, trial: int, root_seed: int):
    """The world and the expert's demonstrations of a trial: ``(world, demos, world_seed)``.

    Object-World only: a driving domain's trial is a cross-validation fold
    (:mod:`birl.experiments.driving_trials`), which has no world to build.
    """
    check_domain(domain)
    if domain != "objectworld":
        raise ValueError(
            f"build_trial builds Object-World trials; a {domain!r} trial is a cross-validation "
            f"fold: run it with run_trial(setting, trial, method, domain={domain!r})"
        )
    if setting not in objectworld.SETTINGS:
        raise ValueError(
            f"setting must be one of {sorted(objectworld.SETTINGS)} for {domain!r}; got {setting!r}"
        )
    seeds = trial_seeds(root_seed, setting, trial, "-")
    world = objectworld.thesis(setting=setting, seed=seeds.world_seed)
    return world, world.demonstrations(seeds.demo_key), seeds.world_seed


def metrics_problem(problem: Problem) -> Problem:
    """One :class:`Problem` object per lifted MDP content (features and info dropped).

    :func:`birl.reports.learning_metrics` compiles policy iteration once per ``Problem``
    object; the thesis world's MDP is the same for every placement of a setting, so sharing
    the object makes the metrics of a sweep compile once per setting and process.
    """
    key = problem_fingerprint(problem.replace(features=None))
    shared = _METRIC_PROBLEMS.get(key)
    if shared is None:
        if len(_METRIC_PROBLEMS) >= 16:
            _METRIC_PROBLEMS.clear()
        shared = _METRIC_PROBLEMS[key] = problem.replace(features=None, info={})
    return shared


class TrialOutcome(NamedTuple):
    """A finished trial: its identity, its metrics and the method's result."""

    domain: str
    setting: int
    trial: int
    method: str
    root_seed: int
    world_seed: int
    metrics: dict
    """``ile_p1``, ``ile_p2``, ``ile_inf``, ``evd`` (:func:`birl.reports.learning_metrics`)."""
    result: TrialResult
    true_reward: np.ndarray
    """(S,) — the world's true reward."""
    demos: Demonstrations
    """The demonstrations the method learned from."""

    def row(self) -> dict[str, Any]:
        """The trial's record (JSON-able): identity, metrics, wall time, diagnostics, reward."""
        return {
            "domain": self.domain,
            "setting": self.setting,
            "trial": self.trial,
            "method": self.method,
            "root_seed": self.root_seed,
            "world_seed": self.world_seed,
            **{k: float(v) for k, v in self.metrics.items()},
            "wall_time": float(self.result.wall_time),
            "diagnostics": dict(self.result.diagnostics),
            "learned_reward": np.asarray(self.result.reward).tolist(),
        }


def run_trial(
    setting: int,
    trial: int,
    method: str,
    root_seed: int = 0,
    *,
    domain: str = "objectworld",
    config=None,
) -> TrialOutcome:
    """Run one trial alone: build its world and demonstrations, fit ``method``, score it.

    In a driving domain (``domain="carfollowing"`` or ``"merge"``) the trial is fold ``trial``
    of the cross-validation: the fold's fit is run and ``method``'s outcome returned (a
    :class:`~birl.experiments.driving_trials.DrivingOutcome`; ``config`` is the domain's
    trial configuration). To score several methods of one fold with one fit, use
    ``DOMAINS[domain].run(setting, trial, methods, root_seed, config)``.

    Parameters
    ----------
    setting : int
        Row of the table (Object-World: 1..5).
    trial : int
        Trial number ``>= 0``.
    method : str
        A name in :data:`birl.experiments.METHODS`.
    root_seed : int
        The sweep's root seed (see the module docstring for the derivation).
    domain : str
        One of :data:`DOMAINS`.
    config : optional
        The method's configuration (default: the registered one).

    Returns
    -------
    TrialOutcome
        The same numbers as the sweep's record of this trial (same seeds, same code).

    Examples
    --------
    >>> out = run_trial(1, 0, "zero")
    >>> sorted(out.metrics)
    ['evd', 'ile_inf', 'ile_p1', 'ile_p2']
    """
    if get_domain(domain).grouped:
        (outcome,) = get_domain(domain).run(setting, trial, (method,), root_seed, config)
        return outcome
    spec = get_method(method)
    world, demos, world_seed = build_trial(domain, setting, trial, root_seed)
    seeds = trial_seeds(root_seed, setting, trial, method)
    result = spec(world, demos, seeds.method_key, config)
    metrics = learning_metrics(metrics_problem(world.problem), world.true_reward, result.reward)
    return TrialOutcome(
        domain=domain,
        setting=int(setting),
        trial=int(trial),
        method=method,
        root_seed=int(root_seed),
        world_seed=world_seed,
        metrics=metrics,
        result=result,
        true_reward=np.asarray(world.true_reward),
        demos=demos,
    )


def objectworld_trials(setting, trial, methods, root_seed=0, config=None) -> tuple:
    """:func:`run_trial` of each of ``methods`` (the Object-World entry of :data:`DOMAINS`)."""
    return tuple(
        run_trial(setting, trial, m, root_seed, domain="objectworld", config=config)
        for m in methods
    )
