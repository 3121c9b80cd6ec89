"""Experiments: sweeps of settings × trials × methods, resumable chains, the Table 6.1 report.

Run Table 6.1 (2 worker processes) and write its report under ``runs/table61/report``::

    from birl.experiments import build_report, run_experiment

    result = run_experiment(settings="1-5", trials=100, out="runs/table61", workers=2)
    build_report("runs/table61")

* :mod:`~birl.experiments.methods` — the learners behind one signature
  ``method(world, demos, rng_key, config) -> TrialResult`` and their registry
  :data:`METHODS`;
* :mod:`~birl.experiments.trials` — one trial: seeds derived from a root seed, world,
  demonstrations, fit and ILE/EVD (:func:`run_trial`);
* :mod:`~birl.experiments.runner` — the sweep on Dask, written trial by trial and atomically,
  resumable (:func:`run_experiment`, :func:`experiment_command`);
* :mod:`~birl.experiments.checkpoint` — PolicyWalk chains in checkpointed blocks
  (:func:`run_policywalk`);
* :mod:`~birl.experiments.converge` — chains extended until they have mixed
  (:func:`run_until_converged`);
* :mod:`~birl.experiments.table61` — tables, figures, diagnostics and an HTML index of a run
  (:func:`build_report`).
"""

from birl.experiments.checkpoint import PolicyWalkRun, run_policywalk
from birl.experiments.converge import ConvergedRun, NotConvergedWarning, run_until_converged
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

__all__ = [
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
    "build_trial",
    "experiment_command",
    "get_method",
    "parse_methods",
    "parse_settings",
    "run_experiment",
    "run_policywalk",
    "run_until_converged",
    "run_trial",
    "trial_seeds",
]


def __getattr__(name):
    # The report imports matplotlib; workers that only run trials never need it.
    if name == "build_report":
        from birl.experiments.table61 import build_report

        return build_report
    raise AttributeError(f"module 'birl.experiments' has no attribute {name!r}")
