"""Tests of birl.reports: metrics, ArviZ conversion, diagnostics, tables, figures, HTML."""

from __future__ import annotations

import math
import types
from pathlib import Path

import jax
import numpy as np
import pandas as pd
import pytest
import xarray as xr
from matplotlib.figure import Figure
from numpyro.infer import MCMC
from scipy import stats

import birl
from birl.inference import ExactSolver, PolicyWalk, arviz_io
from birl.models import (
    ActionSpace,
    Demonstrations,
    MonteCarloTransitionModel,
    Problem,
    birl_model,
)
from birl.reports import (
    DIAGNOSTIC_COLUMNS,
    FigureBlock,
    Section,
    column_label,
    convergence_banner,
    diagnostics_table,
    evd,
    format_ile_table,
    get_group,
    ile,
    ile_of_policy,
    ile_summary,
    ile_table,
    learning_metrics,
    load_netcdf,
    object_rows,
    optimal_policy,
    policy_trajectory,
    policy_value,
    posterior_reward,
    reward_map_figure,
    save_netcdf,
    state_summary,
    state_table_blocks,
    to_csv,
    to_inference_data,
    to_latex,
    to_markdown,
    trace_plot,
    uncertainty_map_figure,
    world_reward_map_figure,
    worst_states,
    write_html_report,
)

EXTRA_FIELDS = {
    "acceptance_rate",
    "is_accepted",
    "lp",
    "solver_called",
    "num_switches",
    "num_solver_calls",
    "step_size",
    "alpha_accept_prob",
}


# --------------------------------------------------------------------------- fixtures
def two_state(gamma=0.5):
    """Action 0 goes to state 0, action 1 to state 1, from either state."""
    t = np.zeros((2, 2, 2))
    t[:, 0, 0] = 1.0
    t[:, 1, 1] = 1.0
    return Problem.from_tabular(t, gamma=gamma)


def grid_problem(n=3, gamma=0.9):
    """Deterministic n×n grid, actions right/up/left/down clamped, s = y·n + x."""
    moves = [(1, 0), (0, 1), (-1, 0), (0, -1)]
    t = np.zeros((n * n, 4, n * n))
    for s in range(n * n):
        x, y = s % n, s // n
        for k, (dx, dy) in enumerate(moves):
            x2, y2 = min(max(x + dx, 0), n - 1), min(max(y + dy, 0), n - 1)
            t[s, k, y2 * n + x2] = 1.0
    return Problem.from_tabular(t, gamma=gamma)


def random_problem(rng, s=6, k=3, gamma=0.9):
    t = rng.random((s, k, s)) ** 4
    return Problem.from_tabular(t / t.sum(-1, keepdims=True), gamma=gamma)


def angle_simulator(n):
    """One unit along θ from the cell centre, into the nearest cell, clamped to the grid."""

    def step(states, actions, rng):
        states = np.asarray(states)
        x = np.clip(np.rint(states % n + np.cos(actions)), 0, n - 1).astype(int)
        y = np.clip(np.rint(states // n + np.sin(actions)), 0, n - 1).astype(int)
        return y * n + x

    return step


@pytest.fixture(scope="module")
def mcmc():
    problem = two_state(gamma=0.9)
    demos = Demonstrations(states=np.array([0, 1, 1]), actions=np.array([1, 1, 1]))
    run = MCMC(
        PolicyWalk(birl_model, solver=ExactSolver(), step_size=0.5),
        num_warmup=10,
        num_samples=200,
        num_chains=2,
        chain_method="sequential",
        progress_bar=False,
    )
    run.run(jax.random.key(0), problem, demos, alpha=2.0)
    return run


@pytest.fixture
def rng():
    return np.random.default_rng(20240601)


# --------------------------------------------------------------------------- metrics
def test_ile_hand_computed_two_state():
    # γ = 0.5, R_E = (0, 1): π*_E goes to state 1, V* = (1, 2).
    # Learned R = (3, 0): π_L goes to state 0; under the TRUE reward V_L = (0, 1).
    problem = two_state()
    assert ile(problem, [0.0, 1.0], [3.0, 0.0], p=1) == pytest.approx(2.0, abs=1e-9)
    assert ile(problem, [0.0, 1.0], [3.0, 0.0], p=2) == pytest.approx(math.sqrt(2), abs=1e-9)
    assert ile(problem, [0.0, 1.0], [3.0, 0.0], p=np.inf) == pytest.approx(1.0, abs=1e-9)
    assert evd(problem, [0.0, 1.0], [3.0, 0.0]) == pytest.approx(1.0, abs=1e-9)
    np.testing.assert_allclose(policy_value(problem, [0.0, 1.0], [1, 1]), [1.0, 2.0])


def test_ile_evaluates_learner_under_true_reward():
    # Under the learned reward (3, 0) the learner's values would be (6, 3) and the "ILE"
    # |1 − 6| + |2 − 3| = 6; scaling the learned reward would change it. The true ILE is 2
    # for every positive scale, because π_L does not change.
    problem = two_state()
    for scale in (1.0, 10.0, 0.01):
        assert ile(problem, [0.0, 1.0], [3.0 * scale, 0.0]) == pytest.approx(2.0, abs=1e-6)


def test_ile_of_true_reward_is_zero(rng):
    problem = random_problem(rng)
    r = rng.normal(size=problem.num_states)
    assert ile(problem, r, r) == 0.0
    assert ile(problem, r, 3.0 * r + 1.0) == pytest.approx(0.0, abs=1e-9)
    assert evd(problem, r, r) == 0.0


def test_ile_nonnegative_and_ordered(rng):
    problem = random_problem(rng, s=8, k=3)
    for _ in range(5):
        r_true, r_learned = rng.normal(size=(2, problem.num_states))
        m = learning_metrics(problem, r_true, r_learned)
        assert m["ile_p1"] >= m["ile_p2"] >= m["ile_inf"] >= 0.0
        assert -1e-9 <= m["evd"] <= m["ile_inf"] + 1e-9
        assert m["ile_p1"] == pytest.approx(ile(problem, r_true, r_learned, p=1))
        assert m["ile_p2"] == pytest.approx(ile(problem, r_true, r_learned, p=2))
        assert m["evd"] == pytest.approx(evd(problem, r_true, r_learned))


def test_stochastic_policy_value_hand_computed():
    # π(·|s) = (½, ½): T_π rows (½, ½); V0 = ¼ m, V1 = 1 + ¼ m, m = V0 + V1 = 2.
    problem = two_state()
    probs = np.full((2, 2), 0.5)
    np.testing.assert_allclose(policy_value(problem, [0.0, 1.0], probs), [0.5, 1.5])
    assert ile(problem, [0.0, 1.0], learned_policy_probs=probs) == pytest.approx(1.0)
    assert ile_of_policy(problem, [0.0, 1.0], probs, p=2) == pytest.approx(math.sqrt(0.5))


def test_one_hot_probabilities_match_deterministic_policy(rng):
    problem = random_problem(rng)
    r = rng.normal(size=problem.num_states)
    pol = rng.integers(0, problem.num_actions, size=problem.num_states)
    one_hot = np.eye(problem.num_actions)[pol]
    np.testing.assert_allclose(policy_value(problem, r, pol), policy_value(problem, r, one_hot))
    assert ile_of_policy(problem, r, pol) == pytest.approx(ile_of_policy(problem, r, one_hot))
    assert ile(problem, r, learned_policy=optimal_policy(problem, r)) == 0.0


def test_metric_errors():
    problem = two_state()
    with pytest.raises(ValueError, match="exactly one of learned_reward"):
        ile(problem, [0.0, 1.0], [1.0, 0.0], learned_policy=[0, 0])
    with pytest.raises(ValueError, match="exactly one of learned_reward.*none"):
        ile(problem, [0.0, 1.0])
    with pytest.raises(ValueError, match=r"true_reward|reward must have shape \(S,\) = \(2,\)"):
        ile(problem, [0.0, 1.0, 2.0], [1.0, 0.0])
    with pytest.raises(ValueError, match="p must be >= 1"):
        ile(problem, [0.0, 1.0], [1.0, 0.0], p=0.5)
    with pytest.raises(ValueError, match="row 0 sums to 0.8"):
        policy_value(problem, [0.0, 1.0], [[0.4, 0.4], [0.5, 0.5]])
    with pytest.raises(ValueError, match=r"policy\[1\] = 2 is not a candidate index"):
        policy_value(problem, [0.0, 1.0], [0, 2])
    with pytest.raises(TypeError, match="birl Problem"):
        ile(np.zeros((2, 2, 2)), [0.0, 1.0], [1.0, 0.0])


def test_policy_trajectory_follows_greedy_policy():
    problem = grid_problem(n=3)
    reward = np.zeros(9)
    reward[8] = 1.0  # top-right corner
    traj = policy_trajectory(problem, reward, 0, 6, np.random.default_rng(0))
    assert traj.states[0] == 0 and traj.states.shape == (7,) and traj.actions.shape == (6,)
    assert traj.states[4] == 8 and np.all(traj.states[4:] == 8)
    x, y = traj.states % 3, traj.states // 3
    assert np.all(np.abs(np.diff(x)) + np.abs(np.diff(y)) <= 1)


def test_policy_trajectory_with_simulator_is_reproducible():
    n = 3
    space = ActionSpace.angle()
    model = MonteCarloTransitionModel(
        angle_simulator(n),
        n * n,
        space,
        0.1,
        samples_per_candidate=50,
        rng=np.random.default_rng(1),
    )
    model.add(space.grid(8))
    problem = model.problem(gamma=0.9)
    reward = np.zeros(n * n)
    reward[8] = 1.0
    a = policy_trajectory(
        problem, reward, 0, 5, np.random.default_rng(3), simulator=angle_simulator(n)
    )
    b = policy_trajectory(
        problem, reward, 0, 5, np.random.default_rng(3), simulator=angle_simulator(n)
    )
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_array_equal(a.actions, b.actions)
    assert a.actions.dtype == np.float64 and a.states[-1] == 8
    with pytest.raises(ValueError, match="start must be a state index in \\[0, 9\\)"):
        policy_trajectory(problem, reward, 9, 5, np.random.default_rng(0))
    with pytest.raises(TypeError, match="numpy.random.Generator"):
        policy_trajectory(problem, reward, 0, 5, 0)
    with pytest.raises(ValueError, match="problem is discrete"):
        policy_trajectory(
            grid_problem(), reward, 0, 2, np.random.default_rng(0), simulator=angle_simulator(n)
        )


# --------------------------------------------------------------------------- ArviZ
def test_to_inference_data_from_mcmc(mcmc):
    idata = to_inference_data(mcmc)
    post = get_group(idata, "posterior")
    assert post["reward"].dims == ("chain", "draw", "state")
    assert post["reward"].shape == (2, 200, 2)
    np.testing.assert_array_equal(
        post["reward"].values, np.asarray(mcmc.get_samples(group_by_chain=True)["reward"])
    )
    ss = get_group(idata, "sample_stats")
    assert set(ss.data_vars) == EXTRA_FIELDS
    fields = mcmc.get_extra_fields(group_by_chain=True)
    np.testing.assert_array_equal(ss["acceptance_rate"].values, np.asarray(fields["accept_prob"]))
    np.testing.assert_array_equal(ss["lp"].values, np.asarray(fields["lp"]))
    assert get_group(idata, "observed_data") is None  # the factor's empty obs is dropped
    # from_numpyro's log_likelihood: the "demonstrations" factor of every draw, which for a
    # uniform prior is lp less the prior's constant log density.
    ll = get_group(idata, "log_likelihood")["demonstrations"]
    assert ll.shape == (2, 200)
    log_prior = np.asarray(fields["lp"]) - ll.values
    np.testing.assert_allclose(log_prior, log_prior.flat[0], atol=1e-4)
    assert get_group(to_inference_data(mcmc, log_likelihood=False), "log_likelihood") is None


def test_to_inference_data_optional_groups(mcmc):
    demos = Demonstrations(states=np.array([[0, 1, 1]]), actions=np.array([[1, 1, 1]]))
    idata = to_inference_data(mcmc, demos=demos, constant_data={"true_reward": [0.0, 1.0]})
    obs = get_group(idata, "observed_data")
    np.testing.assert_array_equal(obs["demo_states"].values, [0, 1, 1])
    assert obs["demo_states"].dims == ("pair",)
    const = get_group(idata, "constant_data")
    assert const["true_reward"].dims == ("state",)


def test_to_inference_data_from_dict_and_array(rng):
    draws = rng.normal(size=(3, 40, 5))
    idata = to_inference_data({"reward": draws}, sample_stats={"accept_prob": rng.random((3, 40))})
    assert set(get_group(idata, "sample_stats").data_vars) == {"acceptance_rate"}
    np.testing.assert_array_equal(posterior_reward(idata), draws)
    np.testing.assert_array_equal(posterior_reward(to_inference_data(draws)), draws)
    np.testing.assert_array_equal(posterior_reward(draws[0]), draws[:1])


def test_to_inference_data_errors(rng):
    with pytest.raises(ValueError, match=r"share \(chain, draw\)"):
        to_inference_data(
            {"reward": rng.normal(size=(2, 10, 3))}, sample_stats={"lp": rng.normal(size=(2, 9))}
        )
    with pytest.raises(ValueError, match=r"shape \(chain, draw, S\); got \(10, 3\)"):
        to_inference_data(rng.normal(size=(10, 3)))
    with pytest.raises(ValueError, match="leading \\(chain, draw\\) dimensions"):
        to_inference_data({"reward": np.zeros(3)})
    with pytest.raises(TypeError, match="numpyro MCMC run"):
        to_inference_data("draws.npz")
    with pytest.raises(ValueError, match="major version"):
        arviz_io._major("dev")


def test_netcdf_roundtrip(mcmc, tmp_path):
    idata = to_inference_data(mcmc, constant_data={"true_reward": [0.0, 1.0]})
    path = save_netcdf(idata, tmp_path / "run" / "posterior.nc")
    back = load_netcdf(path)
    np.testing.assert_array_equal(posterior_reward(back), posterior_reward(idata))
    ss = get_group(back, "sample_stats")
    assert ss["is_accepted"].dtype == bool
    np.testing.assert_array_equal(
        ss["num_solver_calls"].values, get_group(idata, "sample_stats")["num_solver_calls"].values
    )
    with pytest.raises(FileNotFoundError, match="no NetCDF file"):
        load_netcdf(tmp_path / "missing.nc")


def test_arviz_1x_branch_with_arviz_base(monkeypatch, rng, tmp_path):
    """The ArviZ ≥ 1 code path, run on arviz_base / arviz_stats (ArviZ 1.x's own parts)."""
    arviz_base = pytest.importorskip("arviz_base")
    arviz_stats = pytest.importorskip("arviz_stats")
    az1 = types.SimpleNamespace(
        __version__="1.0.0",
        from_dict=arviz_base.from_dict,
        rhat=arviz_stats.rhat,
        ess=arviz_stats.ess,
    )
    monkeypatch.setattr(arviz_io, "_import_arviz", lambda: az1)
    assert arviz_io.arviz_major_version() == 1
    draws = rng.normal(size=(2, 100, 3))
    dt = to_inference_data(
        {"reward": draws},
        sample_stats={
            "accept_prob": rng.random((2, 100)),
            "solver_called": np.zeros((2, 100), bool),
        },
        constant_data={"true_reward": np.zeros(3)},
    )
    assert isinstance(dt, xr.DataTree)
    assert get_group(dt, "posterior")["reward"].dims == ("chain", "draw", "state")
    assert get_group(dt, "constant_data")["true_reward"].dims == ("state",)
    table = diagnostics_table(dt)
    assert table.loc["run", "chains"] == 2 and table.loc["run", "rhat_max"] < 1.1
    back = load_netcdf(save_netcdf(dt, tmp_path / "dt.nc"))
    assert isinstance(back, xr.DataTree)
    np.testing.assert_array_equal(posterior_reward(back), draws)


def test_arviz_1x_from_numpyro(monkeypatch, mcmc):
    """An MCMC run on the ArviZ ≥ 1 path goes through arviz_base.from_numpyro, completed."""
    arviz_base = pytest.importorskip("arviz_base")
    az1 = types.SimpleNamespace(
        __version__="1.0.0", from_dict=arviz_base.from_dict, from_numpyro=arviz_base.from_numpyro
    )
    monkeypatch.setattr(arviz_io, "_import_arviz", lambda: az1)
    demos = Demonstrations(states=np.array([0, 1, 1]), actions=np.array([1, 1, 1]))
    dt = to_inference_data(mcmc, demos=demos, constant_data={"true_reward": [0.0, 1.0]})
    assert isinstance(dt, xr.DataTree)
    assert get_group(dt, "posterior")["reward"].dims == ("chain", "draw", "state")
    assert set(get_group(dt, "sample_stats").data_vars) >= {"acceptance_rate", "lp"}
    assert get_group(dt, "log_likelihood")["demonstrations"].shape == (2, 200)
    obs = get_group(dt, "observed_data")
    assert set(obs.data_vars) == {"demo_states", "demo_actions"}
    assert get_group(dt, "constant_data")["true_reward"].dims == ("state",)


# --------------------------------------------------------------------------- diagnostics
def test_diagnostics_table_of_mcmc(mcmc):
    table = diagnostics_table(mcmc)
    assert list(table.columns) == list(DIAGNOSTIC_COLUMNS)
    row = table.loc["run"]
    assert (row["chains"], row["draws"], row["states"]) == (2, 200, 2)
    fields = mcmc.get_extra_fields(group_by_chain=True)
    calls = int(np.sum(fields["solver_called"]))
    assert row["solver_calls"] == calls
    assert row["solver_calls_per_1000"] == pytest.approx(1000 * calls / 400)
    assert row["acceptance_rate"] == pytest.approx(float(np.mean(fields["accept_prob"])))
    assert row["accepted_fraction"] == pytest.approx(float(np.mean(fields["is_accepted"])))
    assert row["rhat_max"] >= row["rhat_median"] > 0.9
    assert row["ess_bulk_min"] <= row["ess_bulk_median"]


def test_diagnostics_detect_unmixed_chains(rng):
    good = rng.normal(size=(4, 500, 3))
    bad = good + np.arange(4)[:, None, None] * 3.0  # chains centred at 0, 3, 6, 9
    table = diagnostics_table({"good": {"reward": good}, "bad": {"reward": bad}})
    assert list(table.index) == ["good", "bad"]
    assert table.loc["good", "rhat_max"] < 1.02
    assert table.loc["bad", "rhat_median"] > 1.5
    assert 1000 < table.loc["good", "ess_bulk_min"] < 3000
    assert table.loc["bad", "ess_bulk_min"] < 50
    assert np.isnan(table.loc["good", "acceptance_rate"])


# --------------------------------------------------------------------------- tables
def _results():
    rows = []
    for setting in (1, 2):
        for method, values in (("birl", [1.0, 2.0, 3.0]), ("gpirl", [2.0, 2.0, 2.0])):
            for trial, v in enumerate(values):
                rows.append(
                    dict(
                        setting=setting,
                        method=method,
                        trial=trial,
                        ile_p1=v * setting,
                        ile_p2=v,
                        evd=v / 2,
                    )
                )
    return pd.DataFrame(rows)


def test_ile_table_t_interval():
    table = ile_table(_results(), metric="ile_p1")
    half = stats.t.ppf(0.975, 2) * 1.0 / math.sqrt(3)  # s = 1 for (1, 2, 3)
    assert table.loc[1, ("birl", "mean")] == pytest.approx(2.0)
    assert table.loc[1, ("birl", "half_width")] == pytest.approx(half)
    assert table.loc[2, ("birl", "half_width")] == pytest.approx(2 * half)
    assert table.loc[1, ("gpirl", "half_width")] == pytest.approx(0.0)
    assert table.loc[1, ("gpirl", "n")] == 3
    summary = ile_summary(_results(), metric="evd", confidence=0.9)
    row = summary[(summary.setting == 1) & (summary.method == "birl")].iloc[0]
    assert row["mean"] == pytest.approx(1.0)
    assert row["half_width"] == pytest.approx(stats.t.ppf(0.95, 2) * 0.5 / math.sqrt(3))


def test_ile_table_writers(tmp_path):
    table = ile_table(_results(), methods=["gpirl", "birl"])
    md = to_markdown(table)
    half = stats.t.ppf(0.975, 2) / math.sqrt(3)
    assert md.splitlines()[0] == "| setting | gpirl | birl |"
    assert md.splitlines()[2] == f"| 1 | 2.000 ± 0.000 | 2.000 ± {half:.3f} |"
    assert "ILE, p = 1: mean ± 95% Student-t interval half-width over 3 trials." in md
    tex = to_latex(table, label="tab:ile")
    assert r"\toprule" in tex and r"\label{tab:ile}" in tex
    assert rf"2.000 $\pm$ {half:.3f}" in tex
    assert r"\caption{ILE, p = 1: mean $\pm$ 95\% Student-t" in tex
    path = to_csv(table, tmp_path / "ile.csv")
    back = pd.read_csv(path)
    assert list(back.columns[:4]) == ["setting", "method", "metric", "confidence"]
    assert len(back) == 4 and set(back.metric) == {"ile_p1"}
    assert format_ile_table(table).loc[2, "gpirl"] == "4.000 ± 0.000"


def test_generic_markdown_and_table_errors():
    frame = pd.DataFrame({"a|b": [1.23456, float("nan")], "n": [3, 4]}, index=["x", "y"])
    md = to_markdown(frame, digits=2).splitlines()
    assert md[0] == "|  | a\\|b | n |"
    assert md[2:] == ["| x | 1.23 | 3 |", "| y | – | 4 |"]
    with pytest.raises(ValueError, match=r"missing column\(s\) \['ile_p2'\]"):
        ile_table(_results().drop(columns="ile_p2"), metric="ile_p2")
    with pytest.raises(ValueError, match=r"methods \['maxent'\] not in the results"):
        ile_table(_results(), methods=["maxent"])
    with pytest.raises(TypeError, match="pandas DataFrame"):
        to_latex([[1, 2]])


# --------------------------------------------------------------------------- figures
def test_trace_plot(mcmc, tmp_path):
    fig = trace_plot(to_inference_data(mcmc), path=tmp_path / "trace.png")
    assert isinstance(fig, Figure)
    assert len(fig.axes) == 4  # 2 states × (trace, histogram)
    assert len(fig.axes[0].lines) == 2  # one line per chain
    assert (tmp_path / "trace.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match=r"indices in \[0, 2\)"):
        trace_plot(mcmc, states=[5])


def test_object_rows_adapter():
    expected = [[1, 2, 1, -1], [0, 0, 2, 3]]
    np.testing.assert_array_equal(
        object_rows(np.array([[1, 2, 1], [0, 0, 2]]))[:, :3], [[1, 2, 1], [0, 0, 2]]
    )
    as_attrs = [
        types.SimpleNamespace(x=1, y=2, outer=1),
        types.SimpleNamespace(x=0, y=0, outer=2, inner=3),
    ]
    np.testing.assert_array_equal(object_rows(as_attrs), expected)
    as_dicts = [dict(x=1, y=2, outer_colour=1), dict(x=0, y=0, outer_colour=2, inner_colour=3)]
    np.testing.assert_array_equal(object_rows(as_dicts), expected)
    np.testing.assert_array_equal(object_rows([(1, 2, 1), (0, 0, 2, 3)]), expected)
    assert object_rows(None).shape == (0, 4)
    with pytest.raises(ValueError, match="none of the fields"):
        object_rows([types.SimpleNamespace(a=1)])


def test_reward_map_figure_panels_and_orientation(rng, tmp_path):
    n = 3
    problem = grid_problem(n)
    true = np.zeros(n * n)
    true[8] = 1.0
    samples = rng.normal(size=(2, 50, n * n)) * 0.1 + true
    demos = Demonstrations(
        states=np.array([[0, 1, 2, 5], [3, 4, 5, 8]]),
        actions=np.array([[0, 0, 1, 1], [0, 0, 1, 1]]),
    )
    fig = reward_map_figure(
        n,
        true,
        samples,
        demos=demos,
        objects=[(2, 2, 1), (1, 2, 2, 1)],
        problem=problem,
        rng=np.random.default_rng(0),
        path=tmp_path / "map.png",
    )
    titles = [ax.get_title() for ax in fig.axes if ax.get_title()]
    assert titles == [
        "(a) demonstrations",
        "(b) true reward",
        "(c) learned reward (mean)",
        "(d) posterior std",
        "(e) learned policy",
    ]
    mean_ax = next(ax for ax in fig.axes if ax.get_title().startswith("(c)"))
    image = np.asarray(mean_ax.images[0].get_array())
    mean = samples.reshape(-1, n * n).mean(0)
    assert image[2, 2] == pytest.approx(mean[8])  # s = y·n + x → image[y, x]
    assert image[0, 1] == pytest.approx(mean[1])
    assert (tmp_path / "map.png").stat().st_size > 1000
    fig2 = reward_map_figure(n, true, samples[0])
    assert [ax.get_title() for ax in fig2.axes if ax.get_title()][0] == "(a) true reward"
    with pytest.raises(ValueError, match=r"true_reward must have shape \(n²,\) = \(9,\)"):
        reward_map_figure(n, np.zeros(4), samples)
    with pytest.raises(ValueError, match=r"draws of shape \(..., n²\)"):
        reward_map_figure(n, true, rng.normal(size=(10, 4)))


def test_world_wrapper_continuous_world(rng):
    n = 3
    space = ActionSpace.angle()
    model = MonteCarloTransitionModel(
        angle_simulator(n),
        n * n,
        space,
        0.1,
        samples_per_candidate=30,
        rng=np.random.default_rng(2),
    )
    model.add(space.grid(8))
    true = np.zeros(n * n)
    true[8] = 1.0
    world = types.SimpleNamespace(
        n=n,
        true_reward=true,
        problem=model.problem(gamma=0.9),
        objects=np.array([[2, 2, 1, 0]]),
        simulator=angle_simulator(n),
    )
    demos = Demonstrations(
        states=np.array([[0, 1, 2, 5]]), actions=np.array([[0.0, 0.0, np.pi / 2, np.pi / 2]])
    )
    fig = world_reward_map_figure(
        world, rng.normal(size=(30, n * n)), demos=demos, rng=np.random.default_rng(0), length=4
    )
    demo_ax = fig.axes[0]
    quivers = [c for c in demo_ax.collections if type(c).__name__ == "Quiver"]
    assert len(quivers) == 2  # the path and the angle arrows
    with pytest.raises(TypeError, match="has no 'problem'"):
        world_reward_map_figure(types.SimpleNamespace(n=3, true_reward=true), np.zeros((2, 9)))


# --------------------------------------------------------------------------- HTML
def test_write_html_report(mcmc, tmp_path):
    fig = trace_plot(mcmc)
    png = tmp_path / "elsewhere.png"
    fig.savefig(png)
    page = write_html_report(
        tmp_path / "report",
        title="Run <1>",
        intro="PolicyWalk on a 2-state MDP.",
        sections=[
            ("Diagnostics", [diagnostics_table(mcmc), "R-hat & ESS from ArviZ."]),
            Section("Figures", (FigureBlock(fig, caption="traces", name="trace"), png)),
            ("ILE", ile_table(_results())),
        ],
    )
    text = open(page, encoding="utf-8").read()
    out = tmp_path / "report"
    assert "<title>Run &lt;1&gt;</title>" in text and "R-hat &amp; ESS" in text
    assert 'src="trace.png"' in text and (out / "trace.png").exists()
    assert 'src="elsewhere.png"' in text and (out / "elsewhere.png").exists()
    assert 'href="table-1.csv"' in text and (out / "table-1.csv").exists()
    assert "2.000 ± 2.484" in text and "95% Student-t interval" in text
    assert "http://" not in text and "https://" not in text
    with pytest.raises(TypeError, match="a report block must be"):
        write_html_report(tmp_path / "bad", title="x", sections={"s": [object()]})


def test_html_report_banner_links_headers_and_alt(mcmc, tmp_path):
    out = tmp_path / "page"
    out.mkdir()
    (out / "posterior.nc").write_bytes(b"x")
    fig = trace_plot(mcmc)
    bad = {"converged": False, "rhat_max": 1.31, "ess_bulk_min": 42.0}
    bad |= {"rhat_threshold": 1.05, "ess_threshold": 400.0, "detail": "4 chains × 40"}
    page = write_html_report(
        out,
        title="Run",
        sections={
            "Diagnostics": [diagnostics_table(mcmc)],
            "ILE": [pd.DataFrame({"ile_p1": [1.0], "rhat_max (worst)": [1.2]})],
            "Traces": [FigureBlock(fig, caption="Draws of two states, one colour per chain.")],
        },
        convergence=bad,
        links=[("Posterior draws (NetCDF)", "posterior.nc"), ("Diagnostics", "table-1.csv")],
    )
    text = open(page, encoding="utf-8").read()
    assert 'class="banner bad"' in text and "NOT CONVERGED:" in text
    assert (
        "worst R-hat 1.310 (threshold ≤ 1.05)" in text and "bulk ESS 42 (threshold ≥ 400)" in text
    )
    assert "4 chains × 40" in text
    assert 'alt="Draws of two states, one colour per chain."' in text
    assert '<a href="posterior.nc">Posterior draws (NetCDF)</a>' in text and 'href="#files"' in text
    assert "<th>ILE (p = 1)</th>" in text and "<th>worst R-hat (worst)</th>" in text
    assert "<th>min bulk ESS</th>" in text and "ile_p1" not in text
    assert "<th>run</th>" not in text and ">run<" not in text  # no placeholder index
    assert "DESIGN" not in text
    good = dict(bad, converged=True, rhat_max=1.01, ess_bulk_min=812.0)
    page = write_html_report(tmp_path / "ok", title="Run", sections={}, convergence=good)
    text = open(page, encoding="utf-8").read()
    assert 'class="banner ok"' in text and "Converged:" in text and "NOT CONVERGED" not in text
    page = write_html_report(tmp_path / "none", title="Run", sections={})
    assert 'id="convergence"' not in open(page, encoding="utf-8").read()


def test_html_report_input_errors(tmp_path):
    keys = {"converged": True, "rhat_max": 1.0, "ess_bulk_min": 500.0, "rhat_threshold": 1.05}
    with pytest.raises(ValueError, match="missing the key\\(s\\) ess_threshold; got keys"):
        write_html_report(tmp_path, title="x", sections={}, convergence=keys)
    with pytest.raises(ValueError, match="unknown key\\(s\\) rhat"):
        write_html_report(
            tmp_path, title="x", sections={}, convergence=dict(keys, ess_threshold=4, rhat=1)
        )
    with pytest.raises(TypeError, match="convergence\\['converged'\\] must be a bool; got str"):
        write_html_report(
            tmp_path,
            title="x",
            sections={},
            convergence=dict(keys, converged="yes", ess_threshold=4),
        )
    with pytest.raises(TypeError, match="ConvergenceSummary or a ConvergedRun; got int"):
        write_html_report(tmp_path, title="x", sections={}, convergence=3)
    with pytest.raises(ValueError, match="'nc' points to 'gone.nc', which does not exist"):
        write_html_report(tmp_path, title="x", sections={}, links=[("nc", "gone.nc")])
    with pytest.raises(ValueError, match="inside the report folder by a relative path"):
        write_html_report(tmp_path, title="x", sections={}, links=[("up", "../x.csv")])
    with pytest.raises(TypeError, match="a sequence of \\(label, relative_path\\) pairs; got str"):
        write_html_report(tmp_path, title="x", sections={}, links="a.csv")


def test_convergence_banner_of_a_summary_and_nan():
    from birl.inference.convergence import summarise_convergence

    draws = np.random.default_rng(0).normal(size=(4, 500, 3))
    summary = summarise_convergence(draws, rhat_max=1.05, ess_min=400)
    banner = convergence_banner(summary)
    assert banner["state"] == "ok" and f"{summary.rhat_max:.3f}" in banner["text"]
    run = types.SimpleNamespace(summary=summary)  # what a ConvergedRun offers
    assert convergence_banner(run) == banner
    assert convergence_banner(dict(summary._asdict(), converged=np.True_))["state"] == "ok"
    nan = dict(summary._asdict(), rhat_max=float("nan"))
    assert convergence_banner(nan)["state"] == "bad"  # a missing R-hat is not a pass


def test_template_ships_with_the_package():
    from importlib.resources import files

    folder = files("birl.reports").joinpath("templates")
    assert folder.joinpath("report.html.j2").is_file() and folder.joinpath("report.css").is_file()
    assert column_label("hdi_5%") == "HDI 5%" and column_label("ile_p2 mean") == "ILE (p = 2) mean"
    assert column_label("rmse_y_ft") == "RMSE y (ft)" and column_label("pair_id") == "pair"
    assert column_label("mean_rmse_speed_mps") == "mean RMSE speed (m/s)"
    assert column_label("CamelCase_x") == "CamelCase_x" and column_label(3) == 3


def test_reports_cite_no_file_the_package_does_not_ship():
    root = Path(birl.__file__).parent
    writers = [*(root / "reports").rglob("*"), root / "demo.py", root / "experiments/table61.py"]
    cited = [
        str(p.relative_to(root))
        for p in writers
        if p.suffix in (".py", ".j2", ".css") and "DESIGN" in p.read_text(encoding="utf-8")
    ]
    assert cited == []


def test_diagnostics_table_prints_every_column(rng):
    table = diagnostics_table({"reward": rng.normal(size=(2, 50, 3))})
    text = str(table)
    assert all(col in text for col in DIAGNOSTIC_COLUMNS) and "columns]" not in text
    assert repr(table) == table.to_string()
    assert type(table[["chains"]]) is pd.DataFrame  # derived frames are plain


# --------------------------------------------------------------------------- posterior
def _reference_hdi(x, prob):
    """The narrowest window holding ceil(prob·N) of the sorted draws (hand-rolled)."""
    x = np.sort(x)
    k = int(np.floor(prob * len(x)))
    widths = x[k:] - x[: len(x) - k]
    i = int(np.argmin(widths))
    return x[i], x[i + k]


def test_state_summary_matches_arviz_and_hand_computed(rng):
    draws = np.stack([rng.normal(size=(3, 400)), rng.exponential(size=(3, 400))], axis=-1)
    table = state_summary({"reward": draws}, hdi_prob=0.9)
    assert list(table.columns) == ["state", "mean", "sd", "hdi_5%", "hdi_95%", "r_hat", "ess_bulk"]
    flat = draws.reshape(-1, 2)
    np.testing.assert_allclose(table["mean"], flat.mean(0))
    np.testing.assert_allclose(table["sd"], flat.std(0, ddof=1))
    for s in range(2):
        lo, hi = _reference_hdi(flat[:, s], 0.9)
        assert table.loc[s, "hdi_5%"] == pytest.approx(lo, abs=1e-12)
        assert table.loc[s, "hdi_95%"] == pytest.approx(hi, abs=1e-12)
    assert table.loc[1, "hdi_5%"] < 0.05  # an exponential's HDI starts at its mode, 0
    az = arviz_io._import_arviz()
    if arviz_io.arviz_major_version() == 0:
        ref = az.summary(to_inference_data({"reward": draws}), hdi_prob=0.9)
        np.testing.assert_allclose(table["r_hat"], ref["r_hat"], atol=0.006)  # az rounds
        np.testing.assert_allclose(table["ess_bulk"], ref["ess_bulk"], atol=0.6)
        np.testing.assert_allclose(table["hdi_95%"], ref["hdi_95%"], atol=6e-4)
    with pytest.raises(ValueError, match="hdi_prob must be a probability in \\(0, 1\\); got 90"):
        state_summary({"reward": draws}, hdi_prob=90)
    with pytest.raises(ValueError, match="no posterior variable 'theta'; it has \\['reward'\\]"):
        state_summary({"reward": draws}, var_name="theta")


def test_state_summary_on_the_arviz_1x_path(monkeypatch, rng):
    arviz_base = pytest.importorskip("arviz_base")
    arviz_stats = pytest.importorskip("arviz_stats")
    az1 = types.SimpleNamespace(
        __version__="1.0.0",
        from_dict=arviz_base.from_dict,
        rhat=arviz_stats.rhat,
        ess=arviz_stats.ess,
        hdi=arviz_stats.hdi,
    )
    draws = rng.normal(size=(2, 300, 3))
    ref = state_summary({"reward": draws})
    monkeypatch.setattr(arviz_io, "_import_arviz", lambda: az1)
    table = state_summary({"reward": draws})
    np.testing.assert_allclose(table[["hdi_5%", "hdi_95%"]], ref[["hdi_5%", "hdi_95%"]], atol=1e-9)
    np.testing.assert_allclose(table["r_hat"], ref["r_hat"], rtol=1e-6)


def test_worst_states_and_table_blocks(rng):
    table = pd.DataFrame(
        {
            "state": range(5),
            "mean": 0.0,
            "sd": 1.0,
            "hdi_5%": -1.0,
            "hdi_95%": 1.0,
            "r_hat": [1.0, 1.3, np.nan, 1.3, 1.1],
            "ess_bulk": [900.0, 50.0, 0.0, 20.0, 400.0],
        }
    )
    assert list(worst_states(table, 3)["state"]) == [3, 1, 4]
    assert worst_states(table, 9)["state"].iloc[-1] == 2  # NaN R-hat last
    (block,) = state_table_blocks(table, full_csv="all.csv", max_rows=2)
    assert list(block.frame["state"]) == [3, 1] and "2 of 5 states" in block.caption
    assert "every state is in all.csv" in block.caption and "90% highest-density" in block.caption
    (block,) = state_table_blocks(table)
    assert len(block.frame) == 5
    with pytest.raises(ValueError, match="missing columns \\['r_hat', 'ess_bulk'\\]"):
        worst_states(table[["state", "mean"]])


def test_uncertainty_map_figure(rng, tmp_path):
    n = 3
    draws = rng.normal(size=(2, 200, n * n)) * np.arange(1, n * n + 1)
    fig = uncertainty_map_figure(n, {"reward": draws}, objects=[(2, 2, 1)], path=tmp_path / "u.png")
    titles = [ax.get_title() for ax in fig.axes if ax.get_title()]
    assert titles == [
        "(a) posterior sd",
        "(b) 90% HDI lower bound",
        "(c) 90% HDI upper bound",
        "(d) 90% HDI width",
    ]
    summary = state_summary({"reward": draws})
    sd = np.asarray(fig.axes[0].images[0].get_array())
    assert sd[2, 1] == pytest.approx(summary.loc[7, "sd"])  # s = y·n + x
    width = np.asarray(fig.axes[3].images[0].get_array())
    np.testing.assert_allclose(width.ravel(), summary["hdi_95%"] - summary["hdi_5%"])
    labels = {ax.get_ylabel() for ax in fig.axes}
    assert {"sd of the reward", "reward", "width (reward units)"} <= labels  # colour bars
    assert (tmp_path / "u.png").stat().st_size > 1000
    with pytest.raises(ValueError, match="has 9 states but an 4×4 grid has 16"):
        uncertainty_map_figure(4, {"reward": draws})


def test_reward_map_layout_fits_a_page(rng):
    n = 3
    fig = reward_map_figure(
        n, np.zeros(n * n), rng.normal(size=(2, 20, n * n)), trajectory=[0, 1, 2, 5]
    )
    width, height = fig.get_size_inches()
    assert width <= 12 and height > 6  # four panels: two rows of at most three
    labels = [ax.get_ylabel() for ax in fig.axes]
    assert "sd of the reward" in labels and "learned reward" in labels
