"""Experiments: sweeps of settings × trials × methods, resumable chains, the Table 6.1 report.

Run Table 6.1 (2 worker processes) and write its report under ``runs/table61/report``::

    from birl.experiments import build_report, run_experiment

    result = run_experiment(settings="1-5", trials=100, out="runs/table61", workers=2)
    build_report("runs/table61")

* :mod:`~birl.experiments.methods` — the learners behind one signature
  ``method(world, demos, rng_key, config) -> TrialResult`` and their registry
  :data:`METHODS` (configurations in :mod:`~birl.experiments.method_configs`; the online
  Monte Carlo MDP of ``birl-mc`` in :mod:`~birl.experiments.online_model`; the
  delayed-acceptance TRPO chains of ``birl-trpo`` in :mod:`~birl.experiments.trpo_method`);
* :mod:`~birl.experiments.domains` — the domains a sweep runs in, :data:`DOMAINS`:
  ``objectworld`` (a trial is a world and its demonstrations), ``carfollowing`` and
  ``merge`` (a trial is a cross-validation fold; :mod:`~birl.experiments.driving_trials`);
* :mod:`~birl.experiments.trials` — one trial: seeds derived from a root seed, world,
  demonstrations, fit and ILE/EVD (:func:`run_trial`);
* :mod:`~birl.experiments.runner` — the sweep on Dask, written trial by trial and atomically,
  resumable (:func:`run_experiment`, :func:`experiment_command`; tasks and the scheduler in
  :mod:`~birl.experiments.tasks`);
* the run helpers :func:`run_policywalk` (checkpointed, resumable chains) and
  :func:`run_until_converged` (chains extended until they have mixed) live in the sampling
  layer, :mod:`birl.inference.checkpoint` and :mod:`birl.inference.converge`, and are
  re-exported here;
* :mod:`~birl.experiments.table61` — tables, figures, diagnostics and an HTML index of a run
  (:func:`build_report`; its tables and convergence shares in
  :mod:`~birl.experiments.table61_tables`);
* driving: :mod:`~birl.experiments.driving` (BIRL fits of the driving domains,
  :class:`DrivingBIRLConfig`, :func:`fit_birl`), :mod:`~birl.experiments.carfollowing` (fit on
  training pairs, save, evaluate on any pairs file, cross-validate) and
  :mod:`~birl.experiments.highway` (the on-ramp merge, evaluated by leave-scenarios-out
  cross-validation; its report in :mod:`~birl.experiments.highway_report`) — loaded on first
  use.

The domains (:mod:`birl.domains`) hold data and simulators; everything here runs them.
Importing this package loads neither torch nor dask.
"""

from birl.experiments.folder import RunFolder, TrialFailure
from birl.experiments.methods import (
    METHODS,
    UNAVAILABLE,
    BIRLConfig,
    GPIRLMethodConfig,
    MaxEntMethodConfig,
    Method,
    ReferenceConfig,
    TrialResult,
    available_methods,
    get_method,
)
from birl.experiments.runner import (
    DEFAULT_METHODS,
    ExperimentResult,
    experiment_command,
    parse_methods,
    parse_settings,
    run_experiment,
)
from birl.experiments.trials import TrialOutcome, TrialSeeds, build_trial, run_trial, trial_seeds
from birl.inference.checkpoint import PolicyWalkRun, run_policywalk
from birl.inference.converge import ConvergedRun, NotConvergedWarning, run_until_converged

__all__ = [
    "BIRLFit",
    "DOMAINS",
    "DomainSpec",
    "CarFollowingFit",
    "CarFollowingResult",
    "DrivingBIRLConfig",
    "ConvergedRun",
    "NotConvergedWarning",
    "DEFAULT_METHODS",
    "METHODS",
    "UNAVAILABLE",
    "BIRLConfig",
    "ExperimentResult",
    "GPIRLMethodConfig",
    "MaxEntMethodConfig",
    "Method",
    "PolicyWalkRun",
    "ReferenceConfig",
    "RunFolder",
    "TrialFailure",
    "TrialOutcome",
    "TrialResult",
    "TrialSeeds",
    "available_methods",
    "build_report",
    "crossvalidate_carfollowing",
    "crossvalidate_highway",
    "evaluate_carfollowing",
    "evaluate_scenario",
    "fit_birl",
    "fit_carfollowing",
    "fit_scenario",
    "build_trial",
    "experiment_command",
    "get_method",
    "parse_methods",
    "parse_settings",
    "run_carfollowing",
    "run_experiment",
    "run_highway_demo",
    "run_policywalk",
    "run_until_converged",
    "run_trial",
    "trial_seeds",
]


#: Names loaded on first use, by module: the report imports matplotlib, which workers that
#: only run trials never need; the driving experiments load pandas-heavy domain code.
_LAZY = {
    "build_report": "table61",
    "DrivingBIRLConfig": "driving",
    "BIRLFit": "driving",
    "fit_birl": "driving",
    "CarFollowingFit": "carfollowing",
    "CarFollowingResult": "carfollowing",
    "fit_carfollowing": "carfollowing",
    "run_carfollowing": "carfollowing",
    "evaluate_carfollowing": "carfollowing",
    "crossvalidate_carfollowing": "carfollowing",
    "run_highway_demo": "highway",
    "fit_scenario": "highway",
    "evaluate_scenario": "highway",
    "crossvalidate_highway": "highway",
    "DOMAINS": "domains",
    "DomainSpec": "domains",
}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f"birl.experiments.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'birl.experiments' has no attribute {name!r}")
