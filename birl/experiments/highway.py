"""The on-ramp merge driven by learned policies: fit per scenario, drive A, compare.

**Driving** (:func:`evaluate_scenario`): B and C replayed from the data, A started at its real
first frame; at each decision step A's bin is computed from its simulated gaps and speeds, the
action is held for Δt and integrated at 0.1 s. The actions of the policy learned for the
posterior (:mod:`birl.experiments.driving`) are reported: **"BIRL (Boltzmann mean)"**, the
mean ``Σ_k softmax_k(α Q*(s, ·; R̄)) μ_k`` of its candidate distribution at the posterior-mean
reward (the expert model BIRL fits), **"BIRL (optimal candidate)"**, the mean ``μ_{π(s)}`` of
the optimal candidate ``π(s) = argmax_k Q*(s, k; R̄)``, and, where computed, **"BIRL
(posterior predictive)"**, the Boltzmann mean averaged over posterior draws. Baselines:
constant speed, IDM (A's leader is B once B is in the merge lane ahead of A, else C) and
behaviour cloning (per-state mean acceleration of demonstrations).

**Out of sample** (:func:`crossvalidate_highway`, ``birl highway fit``): the risk-prone
scenarios of one or several files are pooled and cut into ``K`` folds by scenario (a seeded
permutation, :func:`scenario_folds`); for each fold the transition model's bins, A's reward
(one BIRL posterior from the pooled demonstrations of the training scenarios), IDM's
parameters and behaviour cloning are fitted on the training scenarios only, and every method
drives A in each held-out scenario. Each scenario is thus scored once, by a fit that never saw
it. Metrics per scenario × method: A's position RMSE (ft and m), the smallest net gap to B
(while B is in the merge lane) and to C, and a collision flag (either below 0); the summary
gives mean and median per method and a paired Wilcoxon signed-rank test of each method's
RMSE against IDM's.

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
    checkpointed_fit,
    fit_birl,
    thinning_for,
)
from birl.models import Demonstrations

__all__ = [
    "FT_M",
    "HighwayCVResult",
    "ScenarioResult",
    "crossvalidate_highway",
    "evaluate_scenario",
    "fit_scenario",
    "pooled_demonstrations",
    "run_highway_demo",
    "scenario_folds",
    "summarise_merge_metrics",
]

FT_M = 0.3048
"""Metres per foot."""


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
    ``rmse_y_m``, ``min_gap_ft`` (smallest net gap to A's leader), ``min_gap_b_ft`` and
    ``min_gap_c_ft`` (smallest net gap ``y_X − len_X − y_A`` to B and to C over the frames
    they are in A's real lane; ``inf`` if never), ``collision`` (either below 0) and the real
    A's ``real_min_gap_*`` and ``real_collision`` (B's cut-in can make a real gap negative
    too)."""
    fit: BIRLFit | None = None
    demos: Demonstrations | None = None
    idm: IDMFit | None = None


def evaluate_scenario(arr, *, fit: BIRLFit, binning: Binning = HIGHWAY_BINNING, hold: int = 10,
                      idm: IDMFit | None = None, bc: BehaviourCloning | None = None,
                      merge_lane: int = 6, scenario_id: int = 0, frame_s: float = 0.1,
                      idm_label: str = "IDM (leave-one-out)") -> ScenarioResult:  # fmt: skip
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
        ``idm_label``, ``"behaviour cloning"``):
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
        ctls[idm_label] = idm_controller(idm.params, *lead)
    if bc is not None:
        ctls["behaviour cloning"] = _binned_controller(bc.means, binning, arr)
    lane_a = arr.get("lane_A", np.full(n, merge_lane))
    b_in, c_in = arr["lane_B"] == lane_a, arr.get("lane_C", lane_a) == lane_a

    def gaps(y):  # net gaps to B and C on the frames they share A's (real) lane
        to_b, to_c = arr["y_B"] - arr["len_B"] - y, arr["y_C"] - arr["len_C"] - y
        return float(np.min(to_b[b_in], initial=np.inf)), float(np.min(to_c[c_in], initial=np.inf))

    ys, rows, real_gap, (real_b, real_c) = {}, [], float(ep.gap.min()), gaps(arr["y_A"])
    for name, ctl in ctls.items():
        h = 1 if name.startswith("IDM") else hold
        y, _, _ = rollout(ctl, arr["y_A"][:1], arr["v_A"][:1], n, dt=frame_s, hold=h)
        ys[name] = y[0]
        err, gap = y[0] - arr["y_A"], ep.y_lead - ep.len_lead - y[0]
        to_b, to_c = gaps(y[0])
        rmse = float(np.sqrt(np.mean(err**2)))
        rows.append(dict(scenario_id=scenario_id, method=name, rmse_y_ft=rmse,
                         rmse_y_m=rmse * FT_M, final_error_y_ft=float(err[-1]),
                         final_abs_error_ft=float(abs(err[-1])), min_gap_ft=float(gap.min()),
                         min_gap_b_ft=to_b, min_gap_c_ft=to_c, collision=bool(min(to_b, to_c) < 0),
                         real_min_gap_ft=real_gap, real_min_gap_b_ft=real_b,
                         real_min_gap_c_ft=real_c, real_collision=bool(min(real_b, real_c) < 0),
                         duration_s=float(arr["t"][-1] - arr["t"][0])))  # fmt: skip
    return ScenarioResult(scenario_id, dict(arr), ys, pd.DataFrame(rows), fit=fit, idm=idm)


def run_highway_demo(out_dir, *, data=None, max_scenarios: int = 3, seed: int = 0,
                     num_samples: int = 1000, num_warmup: int = 200,
                     max_samples: int | None = None, num_chains: int = 4,
                     config: HighwayConfig | None = None, alpha: float = 10.0,
                     window_s: tuple[float, float] | None = (-15.0, 15.0),
                     max_calibration: int = 12, action: str = "boltzmann",
                     smooth: bool | None = None, progress: bool = True) -> dict:  # fmt: skip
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
    smooth : bool, optional
        Smooth the file's kinematics; default the package's rule
        (:func:`~birl.domains.highway_extract.smoothing_default`: not a simulated file, yes
        measured NGSIM).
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
    from birl.domains.highway_extract import ABCScenarios, extract_abc, read_scenarios
    from birl.reports import highway_figures as hf

    if action not in BIRL_METHODS:
        raise ValueError(f"action must be one of {tuple(BIRL_METHODS)}; got {action!r}")
    t_start = time.perf_counter()
    config = HighwayConfig() if config is None else config
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if data is None:
        data = shipped_simulation()
        if data is None:
            raise FileNotFoundError(
                "no simulated I-80 file under birl/data/i80_sim/; pass data= (an NGSIM file, "
                "its DataFrame or extracted ABCScenarios)"
            )
    source = Path(data).name if isinstance(data, str | Path) else type(data).__name__
    if isinstance(data, str | Path):
        data = read_scenarios(data, smooth=smooth)  # the smoothing rule of highway_extract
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
        rest = [arrays[o] for o in by_length if o != sid]
        bc_demos = (
            pooled_demonstrations(rest, hold=config.hold, binning=model.binning) if rest else demos
        )
        bc = BehaviourCloning.fit(
            bc_demos.states, bc_demos.actions, num_states=model.binning.num_states
        )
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
        f"BIRL is fitted on the scenario itself (in sample; `birl highway fit` evaluates out "
        f"of sample), IDM and behaviour cloning leave the scenario out. Total {wall:.1f} s."
    )
    return dict(summary=summary, figures=figures, tables=[mean.reset_index(), rmse, fits],
                rmse=rmse, fits=fits, results=results, data_source=source, wall_s=wall)  # fmt: skip


# ----------------------------------------------------------------------------- out of sample


def scenario_folds(scenario_ids, folds: int, seed: int) -> dict[int, int]:
    """Scenario → fold ``0..K−1``: a permutation by ``default_rng(seed)``, dealt round-robin
    (fold sizes differ by at most one).

    >>> f = scenario_folds(range(10), 3, seed=0)
    >>> sorted(f) == list(range(10)), sorted(np.bincount(list(f.values())).tolist())
    (True, [3, 3, 4])
    """
    ids = sorted(int(i) for i in scenario_ids)
    if not 2 <= int(folds) <= len(ids):
        raise ValueError(f"folds must be in [2, {len(ids)}] (the scenarios); got {folds}")
    perm = np.random.default_rng(seed).permutation(len(ids))
    return {ids[j]: k % int(folds) for k, j in enumerate(perm)}


def pooled_demonstrations(
    arrays, *, hold: int, binning: Binning = HIGHWAY_BINNING
) -> Demonstrations:
    """A's demonstrations of several scenarios as one row (1, M): the likelihood is a sum
    over the pairs, so the scenarios' order and lengths do not matter."""
    parts = [scenario_demonstrations(a, hold=hold, binning=binning) for a in arrays]
    cat = lambda f: np.concatenate([getattr(d, f).ravel() for d in parts])[None]  # noqa: E731
    return Demonstrations(states=cat("states"), actions=cat("actions"))


def summarise_merge_metrics(metrics: pd.DataFrame, *, reference: str = "IDM") -> pd.DataFrame:
    """Per method: scenarios, mean and median of A's position RMSE (ft, m), mean and least
    minimum gaps to B and C (ft), collisions (and the real A's), scenarios closer than
    ``reference`` and the
    paired Wilcoxon signed-rank p of the RMSE against it (two-sided; NaN for itself)."""
    from scipy.stats import wilcoxon

    g = metrics.groupby("method", sort=False)
    out = pd.DataFrame({
        "scenarios": g["scenario"].nunique(),
        "mean_rmse_y_ft": g["rmse_y_ft"].mean(), "median_rmse_y_ft": g["rmse_y_ft"].median(),
        "mean_rmse_y_m": g["rmse_y_m"].mean(), "median_rmse_y_m": g["rmse_y_m"].median(),
        "mean_min_gap_b_ft": g["min_gap_b_ft"].mean(),
        "least_min_gap_b_ft": g["min_gap_b_ft"].min(),
        "mean_min_gap_c_ft": g["min_gap_c_ft"].mean(),
        "least_min_gap_c_ft": g["min_gap_c_ft"].min(),
        "collisions": g["collision"].sum().astype(int),
    })  # fmt: skip
    if "real_collision" in metrics:
        out["real_collisions"] = g["real_collision"].sum().astype(int)
    wide = metrics.pivot(index="scenario", columns="method", values="rmse_y_ft")
    closer, pvals = {}, {}
    for m in out.index:
        if reference not in wide or m == reference:
            closer[m], pvals[m] = np.nan, np.nan
            continue
        d = (wide[m] - wide[reference]).dropna()
        closer[m] = int((d < 0).sum())
        pvals[m] = float(wilcoxon(d).pvalue) if len(d) and np.any(d != 0) else np.nan
    out["closer_than_idm"], out["wilcoxon_p_vs_idm"] = pd.Series(closer), pd.Series(pvals)
    return out.reset_index()


@dataclass(frozen=True, eq=False)
class HighwayCVResult:
    """The leave-scenarios-out evaluation (:func:`crossvalidate_highway`)."""

    metrics: pd.DataFrame
    """One row per scenario × method (:class:`ScenarioResult` ``metrics`` + ``scenario``,
    ``fold``, ``source``)."""
    summary: pd.DataFrame
    """:func:`summarise_merge_metrics` of ``metrics``."""
    folds: pd.DataFrame
    """One row per fold: scenarios trained on and tested, demonstrations, the chains'
    convergence, IDM's parameters."""
    fits: list
    """The folds' :class:`~birl.experiments.driving.BIRLFit`."""
    results: list
    """Every held-out :class:`ScenarioResult`."""
    convergence: dict
    """All folds together: converged only if every fold did; worst R-hat, least ESS."""
    scenarios: pd.DataFrame
    """The pooled scenarios evaluated, with their fold."""
    visits: list
    """Per fold, (S,) int: the training demonstrations in each state."""
    binning: Binning = HIGHWAY_BINNING
    notes: str = ""

    @property
    def visited(self) -> list:
        """Per fold, (S,) bool: the states its training demonstrations visit."""
        return [v > 0 for v in self.visits]


_IDM_COLUMNS = (("v0", "v0"), ("T", "headway_s"), ("s0", "jam_gap_ft"), ("a", "accel"),
                ("b", "decel"))  # fmt: skip
IDM_TRAIN = "IDM"
"""Method name of the IDM calibrated on the training scenarios."""


def crossvalidate_highway(data, *, folds: int = 5, seed: int = 0,
                          birl: DrivingBIRLConfig | None = None,
                          config: HighwayConfig | None = None,
                          window_s: tuple[float, float] | None = (-15.0, 15.0),
                          max_scenarios: int | None = None, smooth: bool | None = None,
                          idm_starts: int = 1, checkpoint=None,
                          resume: bool = True) -> HighwayCVResult:  # fmt: skip
    """K-fold leave-scenarios-out evaluation of BIRL and the baselines on the merge.

    Parameters
    ----------
    data : path, sequence of paths, folder or ABCScenarios
        NGSIM files pooled by :func:`~birl.domains.highway_extract.read_scenarios` (read by
        the smoothing rule unless ``smooth`` says), or scenarios already extracted.
    folds : int
        ``K``; the risk-prone scenarios are dealt by :func:`scenario_folds` (``seed``).
    seed : int
        Folds, transition estimates (``default_rng(seed + k)`` for fold ``k``), chains
        (``jax.random.split(jax.random.key(seed), K)[k]``) and IDM starts.
    birl : DrivingBIRLConfig, optional
        The chains of every fold (run until converged or the cap).
    config : HighwayConfig, optional
    window_s : (lo, hi), optional
        Frames kept around B's merge for demonstrations, calibration and driving.
    max_scenarios : int, optional
        Use only the longest risk-prone scenarios (tests and quick runs).
    idm_starts : int
        Starts of IDM's trajectory least squares.
    checkpoint : path, optional
        A folder for each fold's posterior (``fold{k}-{key}.pkl``, written atomically when
        the fold's chains finish, by :func:`~birl.experiments.driving.checkpointed_fit`,
        whose docstring gives the key and the rule for the caps): a rerun with the same
        data, folds, seed and configs loads the folds it finds and samples only the others,
        so a killed run (about 20 minutes a fold with NUTS) resumes where it stopped.
    resume : bool
        Load the folds found in ``checkpoint`` (default); ``False`` samples every fold again
        and replaces their files.

    Returns
    -------
    HighwayCVResult
        Each scenario scored once, by the fold that held it out; nothing of a held-out
        scenario enters that fold's bins, transition model, reward, IDM or behaviour cloning.
    """
    import jax

    from birl.domains.highway_extract import ABCScenarios, read_scenarios

    config = HighwayConfig() if config is None else config
    birl = DrivingBIRLConfig() if birl is None else birl
    abc = data if isinstance(data, ABCScenarios) else read_scenarios(data, smooth=smooth)
    lane = int(abc.scenarios.attrs.get("merge_lane", 6))
    pool = abc.risk_prone
    traj = pool.trajectories
    shown = traj if window_s is None else traj.loc[traj["t"].between(*window_s)]
    arrays = {int(s): scenario_arrays(shown, s) for s in shown["scenario_id"].unique()}
    arrays = {s: a for s, a in arrays.items() if len(a["t"]) > 2 * config.hold}
    ids = sorted(arrays, key=lambda s: (-len(arrays[s]["t"]), s))[:max_scenarios]
    fold_of = scenario_folds(ids, folds, seed)
    scen = pool.scenarios.set_index("scenario_id").loc[sorted(ids)].reset_index()
    scen["fold"] = scen["scenario_id"].map(fold_of)
    source = dict(zip(scen["scenario_id"], scen.get("source", pd.Series("", index=scen.index))))
    keys = jax.random.split(jax.random.key(seed), int(folds))
    fits, results, rows, frames, visits = [], [], [], [], []
    for k in range(int(folds)):
        train = sorted(s for s in ids if fold_of[s] != k)
        test = sorted(s for s in ids if fold_of[s] == k)
        model = build_highway_model(traj.loc[traj["scenario_id"].isin(train)], config=config,
                                    rng=np.random.default_rng(seed + k))  # fmt: skip
        demos = pooled_demonstrations([arrays[s] for s in train], hold=config.hold,
                                      binning=model.binning)  # fmt: skip
        label = f"merge BIRL fold {k + 1}/{folds}"
        fit = checkpointed_fit(checkpoint, f"fold{k}", model.problem, demos, keys[k],
                               config=birl, label=label, resume=resume)  # fmt: skip
        idm = calibrate_idm([merge_episode(arrays[s], merge_lane=lane, id=s) for s in train],
                            units="ft", num_starts=idm_starts, seed=seed + k)  # fmt: skip
        bc = BehaviourCloning.fit(demos.states, demos.actions, num_states=model.binning.num_states)
        for sid in test:
            res = evaluate_scenario(arrays[sid], fit=fit, binning=model.binning, hold=config.hold,
                                    idm=idm, bc=bc, merge_lane=lane, scenario_id=sid,
                                    idm_label=IDM_TRAIN)  # fmt: skip
            results.append(dataclasses.replace(res, demos=None))
            frames.append(res.metrics.assign(fold=k, source=source.get(sid, "")))
        c = fit.convergence
        rows.append(dict(fold=k, train_scenarios=len(train), test_scenarios=len(test),
                         demonstrations=demos.num_pairs, converged=c["converged"],
                         rhat_max=c["rhat_max"], ess_bulk_min=c["ess_bulk_min"],
                         iterations_per_chain=c["num_samples"], chains=c["num_chains"],
                         acceptance_rate=fit.acceptance_rate, solver_calls=fit.solver_calls,
                         wall_s=fit.wall_s,
                         **{f"idm_{n}": float(getattr(idm.params, f)) for f, n in _IDM_COLUMNS},
                         idm_rmse_gap_ft=idm.rmse_gap,
                         test_ids=" ".join(map(str, test))))  # fmt: skip
        fits.append(fit)
        visits.append(np.bincount(demos.states.ravel(), minlength=model.binning.num_states))
    metrics = pd.concat(frames, ignore_index=True).rename(columns={"scenario_id": "scenario"})
    metrics = metrics[
        ["scenario", "method", *[c for c in metrics if c not in ("scenario", "method")]]
    ]
    fold_table = pd.DataFrame(rows)
    conv = dict(
        converged=bool(fold_table["converged"].all()),
        rhat_max=float(fold_table["rhat_max"].max()),
        ess_bulk_min=float(fold_table["ess_bulk_min"].min()),
        rhat_threshold=float(birl.rhat_max),
        ess_threshold=float(birl.ess_min),
        detail=f"{int(fold_table['converged'].sum())} of {folds} folds converged; "
        f"{birl.num_chains} chains per fold, " + (
            f"NUTS ({birl.nuts_mass} mass), {birl.nuts_warmup} warm-up, {birl.nuts_samples} "
            f"to at most {birl.nuts_max_samples} draws per chain"
            if birl.sampler == "nuts" else f"PolicyWalk, {birl.num_warmup} warm-up, "
            f"{birl.num_samples} to at most {birl.max_samples} iterations per chain"),
    )  # fmt: skip
    notes = (
        f"{len(abc.scenarios)} A–B–C scenarios, {len(pool.scenarios)} risk-prone, {len(ids)} "
        f"long enough and evaluated in {folds} folds (seed {seed}); smoothed: "
        f"{abc.scenarios.attrs.get('smoothed', {})}"
    )
    return HighwayCVResult(metrics, summarise_merge_metrics(metrics, reference=IDM_TRAIN),
                           fold_table, fits, results, conv, scen, visits,
                           config.binning, notes)  # fmt: skip
