"""Domains: the data and simulators IRL is run on, and nothing that runs an experiment.

* Object-World — :mod:`~birl.domains.objectworld` (the thesis variant with a continuous
  heading, :mod:`~birl.domains.objectworld_thesis`; Levine's discrete one,
  :mod:`~birl.domains.objectworld_levine`; the sparse grid solver they share,
  :mod:`~birl.domains.objectworld_grid`);
* NGSIM I-80 trajectories — the reader :mod:`~birl.domains.ngsim` (with its format names,
  smoothing and writer in ``ngsim_format``, ``ngsim_smooth``, ``ngsim_pairs``) and the
  merge scenarios :mod:`~birl.domains.highway_extract`;
* the SUMO simulation of the I-80 section — :mod:`~birl.domains.i80sim`
  (``i80sim_drivers``, ``i80sim_sumo``);
* driving models — car following (:mod:`~birl.domains.carfollowing`), the on-ramp merge
  (:mod:`~birl.domains.highway`) and IDM (:mod:`~birl.domains.idm`).

A domain imports only :mod:`birl.models` (``tests/test_architecture.py`` checks it): chains,
fits, evaluations and reports live in :mod:`birl.experiments` and :mod:`birl.reports`.
Submodules are imported by name (``from birl.domains import objectworld``); importing this
package loads none of them.
"""
