"""The on-ramp merge driven by learned policies: fit per scenario, drive A, compare (DESIGN §6.3).

**Driving** (:func:`evaluate_scenario`): B and C replayed from the data, A started at its real
first frame; at each decision step A's bin is computed from its simulated gaps and speeds, the
action is held for Δt and integrated at 0.1 s. The actions of the policy learned for the
posterior (:mod:`birl.experiments.driving`) are reported: **"BIRL (Boltzmann mean)"**, the
mean ``Σ_k softmax_k(α Q*(s, ·; R̄)) μ_k`` of its candidate distribution at the posterior-mean
reward (the expert model BIRL fits), **"BIRL (optimal candidate)"**, the mean ``μ_{π(s)}`` of
the optimal candidate ``π(s) = argmax_k Q*(s, k; R̄)``, and, where computed, **"BIRL
(posterior predictive)"**, the Boltzmann mean averaged over posterior draws. Baselines:
constant speed, IDM calibrated on the other scenarios (leave-one-out; A's leader is B once B
is in the merge lane ahead of A, else C), behaviour cloning (per-state mean acceleration of
the same scenario's demonstrations).

The problem, its simulator and the scenarios are the domain's
(:mod:`birl.domains.highway`).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from birl.domains.highway import (
    HIGHWAY_BINNING,
    HighwayConfig,
    HighwayModel,
    build_highway_model,
    merge_episode,
    scenario_arrays,
    scenario_demonstrations,
)
from birl.domains.idm import (
    BehaviourCloning,
    Binning,
    IDMFit,
    calibrate_idm,
    constant_speed_controller,
    idm_controller,
    rollout,
)
from birl.experiments.driving import (
    BIRL_METHODS,
    BIRLFit,
    DrivingBIRLConfig,
    fit_birl,
    thinning_for,
)
from birl.models import Demonstrations

__all__ = ["ScenarioResult", "evaluate_scenario", "fit_scenario", "run_highway_demo"]


def fit_scenario(
    model: HighwayModel,
    arr: Mapping[str, np.ndarray],
    rng_key,
    *,
    birl: DrivingBIRLConfig | None = None,
    label: str = "",
) -> tuple[BIRLFit, Demonstrations]:
    """BIRL (PolicyWalk, ExactSolver) on one scenario's demonstrations of A."""
    demos = scenario_demonstrations(arr, hold=model.config.hold, binning=model.binning)
    fit = fit_birl(model.problem, demos, rng_key, config=birl, label=f"merge BIRL {label}".strip())
    return fit, demos


def _binned_controller(action, binning: Binning, arr):
    def control(k, y, v):
        vals = dict(V_AB=v - arr["v_B"][k], D_AB=y - arr["y_B"][k], V_AC=v - arr["v_C"][k],
                    D_AC=y - arr["y_C"][k])  # fmt: skip
        return action[binning.index(vals)]

    return control


@dataclass(frozen=True, eq=False)
class ScenarioResult:
    """A scenario driven by BIRL and the baselines (positions (n,), ft)."""

    scenario_id: int
    arrays: dict
    """The scenario's :func:`scenario_arrays`."""
    y: dict
    """Method → A's simulated y (n,)."""
    metrics: pd.DataFrame
    """One row per method: ``rmse_y_ft``, ``final_error_y_ft`` (signed), ``final_abs_error_ft``,
    ``min_gap_ft`` (smallest net gap to A's leader), ``collision`` (that gap < 0) and
    ``real_min_gap_ft`` (the real A's: B's cut-in can make it negative in the data too)."""
    fit: BIRLFit | None = None
    demos: Demonstrations | None = None
    idm: IDMFit | None = None


def evaluate_scenario(arr, *, fit: BIRLFit, binning: Binning = HIGHWAY_BINNING, hold: int = 10,
                      idm: IDMFit | None = None, bc: BehaviourCloning | None = None,
                      merge_lane: int = 6, scenario_id: int = 0,
                      frame_s: float = 0.1) -> ScenarioResult:  # fmt: skip
    """Drive A with the learned policy and the baselines; RMSE and final error of A's y.

    Parameters
    ----------
    arr : mapping
        :func:`scenario_arrays` of the scenario.
    fit : BIRLFit
        Its posterior; A is driven twice, by ``fit.actions("boltzmann")`` and by
        ``fit.actions("optimal")`` and, when the fit has it, by its posterior predictive
        policy (:data:`BIRL_METHODS`), each held for ``hold`` frames.
    idm, bc : optional
        Calibrated IDM (evaluated every frame) and behaviour cloning (held like BIRL).

    Returns
    -------
    ScenarioResult
        ``metrics`` per method (the two BIRL ones, ``"constant speed"``,
        ``"IDM (leave-one-out)"``, ``"behaviour cloning"``):
        ``rmse_y_ft = sqrt(mean_t (y_sim − y_real)²)``, the signed and absolute final errors,
        the smallest net gap to A's replayed leader and whether it went below 0 (A drove into
        or through it: the kinematics know no collision).
    """
    n = len(arr["t"])
    ep = merge_episode(arr, merge_lane=merge_lane)
    ctls = {name: _binned_controller(fit.actions(kind), binning, arr)
            for kind, name in BIRL_METHODS.items() if kind in fit.kinds}  # fmt: skip
    ctls["constant speed"] = constant_speed_controller()
    if idm is not None:
        lead = (ep.y_lead[None], ep.v_lead[None], ep.len_lead[None])
        ctls["IDM (leave-one-out)"] = idm_controller(idm.params, *lead)
    if bc is not None:
        ctls["behaviour cloning"] = _binned_controller(bc.means, binning, arr)
    ys, rows, real_gap = {}, [], float(ep.gap.min())
    for name, ctl in ctls.items():
        h = 1 if name.startswith("IDM") else hold
        y, _, _ = rollout(ctl, arr["y_A"][:1], arr["v_A"][:1], n, dt=frame_s, hold=h)
        ys[name] = y[0]
        err, gap = y[0] - arr["y_A"], ep.y_lead - ep.len_lead - y[0]
        rows.append(dict(scenario_id=scenario_id, method=name,
                         rmse_y_ft=float(np.sqrt(np.mean(err**2))),
                         final_error_y_ft=float(err[-1]), final_abs_error_ft=float(abs(err[-1])),
                         min_gap_ft=float(gap.min()), collision=bool(gap.min() < 0),
                         real_min_gap_ft=real_gap,
                         duration_s=float(arr["t"][-1] - arr["t"][0])))  # fmt: skip
    return ScenarioResult(scenario_id, dict(arr), ys, pd.DataFrame(rows), fit=fit, idm=idm)


def run_highway_demo(out_dir, *, data=None, max_scenarios: int = 3, seed: int = 0,
                     num_samples: int = 1000, num_warmup: int = 200,
                     max_samples: int | None = None, num_chains: int = 4,
                     config: HighwayConfig | None = None, alpha: float = 10.0,
                     window_s: tuple[float, float] | None = (-15.0, 15.0),
                     max_calibration: int = 12, action: str = "boltzmann",
                     progress: bool = True) -> dict:  # fmt: skip
    """Fit, drive and plot up to ``max_scenarios`` risk-prone merges; write figures to ``out_dir``.

    Parameters
    ----------
    out_dir : path
        Figures (PNG) and ``highway_rmse.csv`` go here.
    data : path, DataFrame or ABCScenarios, optional
        An NGSIM file (read by :func:`~birl.domains.ngsim.read_ngsim`), its frame, or extracted
        scenarios; default the shipped simulated I-80 file (:func:`shipped_simulation`).
    max_scenarios : int
        The longest risk-prone scenarios are fitted (all scenarios if none is risk-prone).
    seed : int
        Seeds the transition estimate (numpy) and the chains (``jax.random.key(seed)``).
    num_samples, num_warmup, max_samples, num_chains, alpha
        PolicyWalk settings (:class:`~birl.experiments.driving.DrivingBIRLConfig`: chains
        extended until R-hat ≤ 1.05 and bulk ESS ≥ 400 or ``max_samples`` iterations, default
        ``4 · num_samples``; initial δ = 0.05, uniform prior on [−1, 1]).
    window_s : (lo, hi), optional
        Demonstrations, calibration and driving use the frames with ``lo ≤ t ≤ hi`` s around
        B's merge (default ±15 s: the merge, not the whole ride through the section; ``None``
        = every common frame). The bins are conditioned on every frame of every scenario.
    max_calibration : int
        IDM of a scenario is calibrated on at most this many other scenarios (the longest).
    action : {"boltzmann", "optimal", "predictive"}
        Which of the BIRL drivings the A–B–C figure shows (all are in the tables).
    progress : bool
        A progress bar on stderr per scenario's chains.

    Returns
    -------
    dict
        ``summary`` (str), ``figures`` (list of Path), ``tables`` (list of DataFrame: mean
        errors per method, per-scenario errors, fit statistics), ``rmse`` (per-scenario
        DataFrame), ``fits`` (DataFrame), ``results`` (list of :class:`ScenarioResult`),
        ``data_source`` (str), ``wall_s`` (float).
    """
    import jax

    from birl.domains.highway import shipped_simulation
    from birl.domains.highway_extract import ABCScenarios, extract_abc
    from birl.domains.ngsim import read_ngsim
    from birl.reports import highway_figures as hf

    if action not in BIRL_METHODS:
        raise ValueError(f"action must be one of {tuple(BIRL_METHODS)}; got {action!r}")
    t_start = time.perf_counter()
    config = HighwayConfig() if config is None else config
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    simulated = data is None
    if data is None:
        data = shipped_simulation()
        if data is None:
            raise FileNotFoundError(
                "no simulated I-80 file under birl/data/i80_sim/; pass data= (an NGSIM file, "
                "its DataFrame or extracted ABCScenarios)"
            )
    source = Path(data).name if isinstance(data, str | Path) else type(data).__name__
    if isinstance(data, str | Path):
        # SUMO's kinematics are exact: the shipped simulation is read without smoothing
        # (smoothing is for measured NGSIM positions).
        data = read_ngsim(data, smooth=not simulated)
    abc = data if isinstance(data, ABCScenarios) else extract_abc(data)
    pool = abc.risk_prone if abc.scenarios["risk_prone"].any() else abc
    lane = int(abc.scenarios.attrs.get("merge_lane", 6))
    traj = pool.trajectories
    if window_s is not None:
        traj = traj.loc[traj["t"].between(*window_s)]
    arrays = {int(s): scenario_arrays(traj, s) for s in traj["scenario_id"].unique()}
    arrays = {s: a for s, a in arrays.items() if len(a["t"]) > 2 * config.hold}
    if not arrays:
        raise ValueError(f"{source}: no A–B–C scenario longer than two decision steps")
    by_length = sorted(arrays, key=lambda s: (-len(arrays[s]["t"]), s))
    chosen = by_length[: int(max_scenarios)]
    model = build_highway_model(abc.trajectories, config=config, rng=np.random.default_rng(seed))
    birl = DrivingBIRLConfig(num_warmup=num_warmup, num_samples=num_samples, alpha=alpha,
                             max_samples=4 * num_samples if max_samples is None else max_samples,
                             num_chains=num_chains, thinning=thinning_for(num_samples),
                             predictive_draws=20,
                             progress=bool(progress))  # fmt: skip
    keys = jax.random.split(jax.random.key(seed), len(chosen))
    results, figures, fit_rows = [], [], []
    for key, sid in zip(keys, chosen):
        arr = arrays[sid]
        fit, demos = fit_scenario(model, arr, key, birl=birl, label=f"scenario {sid}")
        others = [merge_episode(arrays[o], merge_lane=lane, id=o) for o in by_length if o != sid]
        idm = calibrate_idm(others[:max_calibration], units="ft") if others else None
        bc = BehaviourCloning.fit(demos.states, demos.actions, num_states=model.binning.num_states)
        res = evaluate_scenario(arr, fit=fit, binning=model.binning, hold=config.hold, idm=idm,
                                bc=bc, merge_lane=lane, scenario_id=sid)  # fmt: skip
        results.append(dataclasses.replace(res, demos=demos))
        fit_rows.append(dict(scenario_id=sid, demonstrations=demos.num_pairs, wall_s=fit.wall_s,
                             acceptance_rate=fit.acceptance_rate, solver_calls=fit.solver_calls,
                             converged=fit.convergence["converged"],
                             rhat_max=fit.convergence["rhat_max"],
                             ess_bulk_min=fit.convergence["ess_bulk_min"],
                             iterations_per_chain=fit.convergence["num_samples"],
                             idm_calibrated_on=len(others[:max_calibration])))  # fmt: skip
        paths = [out / f"{kind}_{sid}.png" for kind in ("reward", "abc", "a_position")]
        hf.highway_reward_map(fit.reward_mean, std=fit.reward_std, demo_states=demos.states.ravel(),
                              title=f"scenario {sid}: learned reward", path=paths[0])  # fmt: skip
        hf.abc_trajectory_figure(arr["t"], y_a=arr["y_A"], y_b=arr["y_B"], y_c=arr["y_C"],
                                 y_a_learned=res.y[BIRL_METHODS[action]], lane_b=arr["lane_B"],
                                 merge_lane=lane,
                                 title=f"scenario {sid}: A, B and C", path=paths[1])  # fmt: skip
        hf.a_position_figure(arr["t"], arr["y_A"], res.y, path=paths[2],
                             title=f"scenario {sid}: A's y, real vs methods")  # fmt: skip
        figures += paths
    rmse = pd.concat([r.metrics for r in results], ignore_index=True)
    rmse.to_csv(out / "highway_rmse.csv", index=False)
    g = rmse.groupby("method", sort=False)
    mean = g[["rmse_y_ft", "final_abs_error_ft"]].mean().join(g["collision"].sum())
    fits = pd.DataFrame(fit_rows)
    wall = time.perf_counter() - t_start
    summary = (
        f"Highway on-ramp merge ({source}): {len(abc.scenarios)} A–B–C scenarios, "
        f"{int(abc.scenarios['risk_prone'].sum())} risk-prone; {len(chosen)} fitted with BIRL "
        f"(625 states, K = {config.num_candidates} candidates, σ = {config.sigma} ft/s², Δt = "
        f"{config.decision_s} s, {num_chains} PolicyWalk chains of {num_warmup} warm-up + "
        f"{num_samples} iterations, extended to at most {birl.max_samples} until R-hat ≤ "
        f"{birl.rhat_max} and bulk ESS ≥ {birl.ess_min:g}, α = {alpha}; converged on "
        f"{int(fits['converged'].sum())} of {len(fits)} scenarios, worst R-hat "
        f"{fits['rhat_max'].max():.3f}, least bulk ESS {fits['ess_bulk_min'].min():.0f}). "
        f"A is driven by the learned policy at the posterior-mean reward: the mean of its "
        f"Boltzmann candidate distribution, or its optimal candidate; errors of A's y are in ft; "
        f"IDM is calibrated leave-one-out, behaviour cloning on the scenario's own "
        f"demonstrations. Total {wall:.1f} s."
    )
    return dict(summary=summary, figures=figures, tables=[mean.reset_index(), rmse, fits],
                rmse=rmse, fits=fits, results=results, data_source=source, wall_s=wall)  # fmt: skip
