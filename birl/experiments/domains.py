"""The domains an experiment runs on: what a trial is in each, its methods and its metrics.

:data:`DOMAINS` maps a name to a frozen :class:`DomainSpec`; the sweep
(:func:`birl.experiments.run_experiment`), :func:`birl.experiments.run_trial` and
``birl experiment DOMAIN`` read it.

================  ==========================================================================
``objectworld``   the thesis Object-World (Table 6.1): a trial is one world placement and
                  its demonstrations (settings 1..5); one method per trial; ILE and EVD
                  (:mod:`birl.experiments.trials`)
``carfollowing``  real I-80 car-following pairs: trial ``k`` is fold ``k`` of a K-fold
                  cross-validation over the pairs (:func:`~birl.experiments.carfollowing.
                  crossvalidate_carfollowing`'s folds and seeds); one fit per fold scores every
                  method on the held-out segments: gap and speed RMSE, collisions
``merge``         the on-ramp A–B–C merge: trial ``k`` is fold ``k`` of the leave-scenarios-out
                  cross-validation of the risk-prone scenarios (:func:`~birl.experiments.
                  highway.crossvalidate_highway`'s folds and seeds); RMSE of A's y (ft)
================  ==========================================================================

In the driving domains (:mod:`birl.experiments.driving_trials`) one trial fits BIRL, IDM and
behaviour cloning once on the fold's training data and drives every method, so the sweep runs
a fold as one task and writes one record per method (``grouped``). Their only setting is 1.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

__all__ = [
    "DOMAINS",
    "DomainSpec",
    "check_domain",
    "domain_settings",
    "get_domain",
]

_DRIVEN = {
    "birl-boltzmann": "BIRL (Boltzmann mean)",
    "birl-optimal": "BIRL (optimal candidate)",
    "birl-predictive": "BIRL (posterior predictive)",
}
CARFOLLOWING_METHODS = {
    **_DRIVEN,
    "idm": "IDM (calibrated on train)",
    "constant-speed": "constant speed",
    "behaviour-cloning": "behaviour cloning",
}
"""Car-following method name → the name :func:`~birl.experiments.carfollowing.evaluate_fit`
gives it."""
MERGE_METHODS = {
    **_DRIVEN,
    "idm": "IDM",
    "constant-speed": "constant speed",
    "behaviour-cloning": "behaviour cloning",
}
"""Merge method name → the name :func:`~birl.experiments.highway.evaluate_scenario` gives it
in the cross-validation."""


@dataclass(frozen=True)
class DomainSpec:
    """One domain of the sweep: its settings, what a trial is, its methods and metrics."""

    name: str
    description: str
    """One line."""
    trial: str
    """What one trial is (a sentence)."""
    settings: tuple[int, ...]
    default_methods: tuple[str, ...]
    methods: Mapping[str, str] | None
    """Method name → label in the domain's own tables; ``None``: the Object-World learners
    of :data:`birl.experiments.METHODS`."""
    metrics: tuple[str, ...]
    """The metric keys of every record."""
    default_trials: int
    grouped: bool
    """One task runs every method of a trial (one fit scores them all) and returns one
    outcome per method; otherwise one task per method."""
    runner: str
    """``"module:function"`` running a trial: ``(setting, trial, methods, root_seed, config)
    -> tuple of outcomes`` (imported on first use)."""
    config: str | None = None
    """``"module:Class"`` of the trial configuration (grouped domains)."""

    def run(self, setting: int, trial: int, methods=None, root_seed: int = 0, config=None):
        """Run one trial alone; one outcome per method (default :attr:`default_methods`)."""
        setting = check_setting(self.name, setting)
        names = self.check_methods(self.default_methods if methods is None else methods)
        return _load(self.runner)(setting, trial, names, root_seed, config)

    def check_methods(self, methods) -> tuple[str, ...]:
        """The method names (a comma-separated string or a sequence), checked; ValueError
        names the available ones."""
        if isinstance(methods, str):
            names = [m.strip() for m in methods.split(",") if m.strip()]
        else:
            names = [str(m) for m in methods]
        if self.methods is None:
            from birl.experiments.methods import METHODS, get_method

            if not names:
                raise ValueError(f"no methods given; available methods: {', '.join(METHODS)}")
            for name in names:
                get_method(name)
            return tuple(dict.fromkeys(names))
        known = ", ".join(self.methods)
        if not names:
            raise ValueError(f"no methods given; available methods of {self.name!r}: {known}")
        for name in names:
            if name not in self.methods:
                raise ValueError(
                    f"unknown method {name!r} for {self.name!r}; available methods: {known}"
                )
        return tuple(dict.fromkeys(names))

    def default_config(self):
        """The trial configuration's default (``None`` for Object-World: per method)."""
        return None if self.config is None else _load(self.config)()


def _load(target: str):
    module, name = target.split(":")
    return getattr(importlib.import_module(module), name)


_CF_METRICS = (
    "segments", "mean_rmse_gap_m", "median_rmse_gap_m", "mean_rmse_speed_mps",
    "median_rmse_speed_mps", "collisions", "closer_than_idm", "wilcoxon_p_gap_vs_idm",
)  # fmt: skip
_MERGE_METRICS = (
    "scenarios", "mean_rmse_y_ft", "median_rmse_y_ft", "mean_rmse_y_m", "median_rmse_y_m",
    "mean_min_gap_b_ft", "least_min_gap_b_ft", "mean_min_gap_c_ft", "least_min_gap_c_ft",
    "collisions", "closer_than_idm", "wilcoxon_p_vs_idm",
)  # fmt: skip
_DEFAULT_DRIVING = ("birl-boltzmann", "birl-optimal", "birl-predictive", "idm")

DOMAINS: Mapping[str, DomainSpec] = MappingProxyType(
    {
        "objectworld": DomainSpec(
            name="objectworld",
            description="the thesis Object-World (Table 6.1): ILE and EVD of learned rewards",
            trial="one world placement and its demonstrations, seeded from (root seed, "
            "setting, trial); one method fitted and scored under the true reward",
            settings=(1, 2, 3, 4, 5),
            default_methods=("birl-exact", "gpirl", "maxent", "zero", "prior"),
            methods=None,
            metrics=("ile_p1", "ile_p2", "ile_inf", "evd"),
            default_trials=100,
            grouped=False,
            runner="birl.experiments.trials:objectworld_trials",
        ),
        "carfollowing": DomainSpec(
            name="carfollowing",
            description="car following on the real I-80 pairs: learned followers vs "
            "calibrated IDM, K-fold cross-validation over pairs",
            trial="fold k of a K-fold cross-validation over the pairs (folds and fit seeds "
            "from the root seed); every method driven on the held-out segments",
            settings=(1,),
            default_methods=_DEFAULT_DRIVING,
            methods=MappingProxyType(CARFOLLOWING_METHODS),
            metrics=_CF_METRICS,
            default_trials=5,
            grouped=True,
            runner="birl.experiments.driving_trials:carfollowing_trials",
            config="birl.experiments.driving_trials:CarFollowingTrialConfig",
        ),
        "merge": DomainSpec(
            name="merge",
            description="the on-ramp A–B–C merge: BIRL variants vs IDM, leave-scenarios-out "
            "cross-validation over the risk-prone scenarios",
            trial="fold k of the K-fold leave-scenarios-out cross-validation of the "
            "risk-prone scenarios (folds and seeds from the root seed); A driven by every "
            "method in the held-out scenarios",
            settings=(1,),
            default_methods=_DEFAULT_DRIVING,
            methods=MappingProxyType(MERGE_METHODS),
            metrics=_MERGE_METRICS,
            default_trials=5,
            grouped=True,
            runner="birl.experiments.driving_trials:merge_trials",
            config="birl.experiments.driving_trials:MergeTrialConfig",
        ),
    }
)
"""Domain name → :class:`DomainSpec`."""


def check_domain(domain: str) -> str:
    """``domain`` if it is one of :data:`DOMAINS`, else ``ValueError`` listing them."""
    if not isinstance(domain, str) or domain not in DOMAINS:
        raise ValueError(f"unknown domain {domain!r}; expected one of {tuple(DOMAINS)}")
    return domain


def get_domain(domain: str) -> DomainSpec:
    """The :class:`DomainSpec` of ``domain`` (ValueError listing the domains otherwise)."""
    return DOMAINS[check_domain(domain)]


def domain_settings(domain: str) -> tuple[int, ...]:
    """The settings of a domain's table (Object-World: 1..5; the driving domains: 1)."""
    return get_domain(domain).settings


def check_setting(domain: str, setting) -> int:
    """``setting`` if the domain has it, else ``ValueError`` naming the allowed ones."""
    allowed = domain_settings(domain)
    if isinstance(setting, bool) or setting not in allowed:
        raise ValueError(f"setting must be one of {list(allowed)} for {domain!r}; got {setting!r}")
    return int(setting)
