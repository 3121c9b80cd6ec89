"""Step-size adaptation, α under a hyperprior, the shift move, and runs that stop when mixed."""

import math

import arviz as az
import jax
import jax.numpy as jnp
import numpy as np
import numpyro.distributions as dist
import pytest
from _chains import tabular_instance
from numpyro.infer import MCMC

from birl.domains import objectworld
from birl.inference import ExactSolver, PolicyWalk
from birl.inference.converge import NotConvergedWarning, run_until_converged
from birl.inference.convergence import ess_bulk, rank_normalised_rhat, summarise_convergence
from birl.inference.enumerate import enumerate_posterior
from birl.inference.policywalk import dual_averaging
from birl.models import birl_model


def _adapted_chain(problem, demos, *, warmup=3000, draws=20000, chains=2, key=0, **kw):
    mcmc = MCMC(
        PolicyWalk(birl_model, solver=ExactSolver(), step_size=0.5),
        num_warmup=warmup,
        num_samples=draws,
        num_chains=chains,
        chain_method="sequential",
        progress_bar=False,
    )
    mcmc.run(jax.random.key(key), problem, demos, **kw)
    return mcmc


def test_dual_averaging_moves_the_step_towards_the_target():
    init, update, final = dual_averaging(0.3)
    st = init(jnp.array([0.1, 0.1]))
    for _ in range(200):
        st = update(st, 0, 1.0)  # group 0 always accepted: its step grows
        st = update(st, 1, 0.0)  # group 1 never: it shrinks
    out = np.asarray(final(st))
    assert out[0] > 0.1 > out[1]
    assert int(st.count[0]) == int(st.count[1]) == 200


def test_adaptation_reaches_the_target_then_samples_with_a_fixed_lattice_step():
    # A posterior sharp enough that the adapted step stays below the default cap (0.25).
    problem, demos = tabular_instance(num_demos=1000, alpha=10.0)
    fields = ("accept_prob", "step_size", "proposal_move")
    mcmc = _adapted_chain(problem, demos, warmup=3000, draws=6000, alpha=10.0, extra_fields=fields)
    extra = mcmc.get_extra_fields(group_by_chain=True)
    step = np.asarray(extra["step_size"])
    for c in range(2):
        assert np.all(step[c] == step[c, 0])  # frozen after warm-up: a fixed MH kernel
        assert step[c, 0] <= 0.25 + 1e-6  # at most a quarter of the span (the default cap)
        # Only the ±δ moves drive the adaptation (the redraws and shift moves do not), so the
        # target 0.3 is their acceptance: the proposals that moved a state by one step. Over
        # ~3,000 of them per chain it lay in 0.26–0.40 across keys 0–5 (autocorrelated
        # draws, the dual-averaged δ), hence [0.2, 0.45].
        one_step = np.isclose(np.abs(np.asarray(extra["proposal_move"][c])), step[c, 0])
        assert one_step.sum() > 2000
        rate = float(np.mean(np.asarray(extra["accept_prob"][c])[one_step]))
        assert 0.2 <= rate <= 0.45, rate
    r = np.asarray(mcmc.get_samples(group_by_chain=True)["reward"])
    for c in range(2):
        k = r[c] / step[c, 0]
        np.testing.assert_allclose(k, np.round(k), atol=1e-3)  # on the frozen lattice
    assert np.all(np.abs(r) <= 1.0 + 1e-6)


@pytest.mark.parametrize("prior", ["uniform", "gaussian-gp"])
def test_end_of_warmup_snap_leaves_a_state_solved_from_scratch(prior):
    """The last warm-up iteration moves every coordinate onto the frozen lattice through the
    step's own propose/commit: after it the solver's policy, values and ``lp`` are those of
    the snapped reward computed from scratch (a wrong incremental update would show here)."""
    from numpyro.infer.util import log_density

    w = objectworld.levine(n=6, determinism=0.7, seed=2)
    demos = w.demonstrations(jax.random.key(3), num_trajectories=6, length=6)
    problem = w.problem
    kw = dict(alpha=5.0, r_max=1.0)
    if prior != "uniform":
        kw = dict(alpha=5.0, prior="gp")
    kernel = PolicyWalk(birl_model, solver=ExactSolver(), step_size=0.3)
    mcmc = MCMC(kernel, num_warmup=400, num_samples=1, progress_bar=False)
    mcmc.run(jax.random.key(0), problem, demos, **kw)
    st = mcmc.last_state.state
    reward = np.asarray(st.z["reward"])
    steps = np.asarray(st.steps)
    np.testing.assert_allclose(reward, steps * np.asarray(st.lattice), atol=1e-5)
    fresh = ExactSolver().init(problem, jnp.asarray(reward))
    np.testing.assert_array_equal(np.asarray(st.solver_state.policy), np.asarray(fresh.policy))
    np.testing.assert_allclose(st.solver_state.value, fresh.value, atol=2e-4)
    np.testing.assert_allclose(st.solver_state.inverse, fresh.inverse, atol=2e-4)
    lp, _ = log_density(birl_model, (problem, demos), kw, {"reward": jnp.asarray(reward)})
    np.testing.assert_allclose(float(st.lp), float(lp), rtol=1e-4, atol=1e-3)


@pytest.mark.slow
def test_adapted_chain_samples_the_enumerated_posterior_of_its_lattice():
    """After warm-up the kernel is MH on the lattice δ·ℤ³: its marginals are the exact ones.

    Tolerance: 2 chains × 60,000 draws, ~0.6 of a state's moves accepted; the marginals'
    Monte Carlo total variation is then below ~0.02 (checked on repeated runs), so 0.04.
    """
    problem, demos = tabular_instance(num_demos=20, alpha=2.0)
    mcmc = _adapted_chain(problem, demos, warmup=3000, draws=60000, alpha=2.0, key=4)
    step = float(np.asarray(mcmc.get_extra_fields()["step_size"])[-1])
    assert step >= 0.1  # enumerable: at most 21³ lattice points
    post = enumerate_posterior(birl_model, problem, demos, step_size=step, r_max=1.0, alpha=2.0)
    r = np.asarray(mcmc.get_samples()["reward"])
    exact = post.marginals()
    emp = np.stack(
        [[np.mean(np.isclose(r[:, s], v, atol=1e-4)) for v in post.values] for s in range(3)]
    )
    tv = 0.5 * np.abs(emp - exact).sum(1)
    assert np.all(tv <= 0.04), tv


@pytest.mark.slow
def test_alpha_hyperprior_recovers_the_simulated_rationality():
    """Boltzmann demonstrations with α = 2 (true R inside the box): α's 90% interval holds 2."""
    problem, demos = tabular_instance(num_demos=400, alpha=2.0, seed=1)
    hyper = dist.LogNormal(math.log(3.0), 1.0)
    mcmc = _adapted_chain(problem, demos, warmup=3000, draws=30000, chains=2, alpha=hyper)
    a = np.asarray(mcmc.get_samples(group_by_chain=True)["alpha"])
    lo, hi = np.quantile(a, [0.05, 0.95])
    assert lo <= 2.0 <= hi, (lo, hi)
    rate = float(np.mean(mcmc.get_extra_fields()["alpha_accept_prob"]))
    assert 0.25 <= rate <= 0.65, rate
    # No drift along the α·R ridge: the chains agree on α and on α·max|R|.
    r = np.asarray(mcmc.get_samples(group_by_chain=True)["reward"])
    scale = a * np.max(np.abs(r), axis=-1)
    assert rank_normalised_rhat(a) < 1.05 and rank_normalised_rhat(scale) < 1.05


def test_alpha_hyperprior_must_be_positive_and_scalar():
    problem, demos = tabular_instance(num_demos=5)
    kernel = PolicyWalk(birl_model, solver=ExactSolver(), step_size=0.5)
    mcmc = MCMC(kernel, num_warmup=1, num_samples=1, progress_bar=False)
    with pytest.raises(ValueError, match="alpha hyperprior needs positive support"):
        mcmc.run(jax.random.key(0), problem, demos, alpha=dist.Normal(0.0, 1.0))
    with pytest.raises(ValueError, match="alpha hyperprior must be a scalar"):
        mcmc.run(jax.random.key(0), problem, demos, alpha=dist.LogNormal(jnp.zeros(2), 1.0))


def test_convergence_diagnostics_match_arviz():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(4, 500, 3))
    x[:, :, 1] = np.cumsum(x[:, :, 1], axis=1) * 0.1  # a slowly mixing coordinate
    x[0, :, 2] += 0.5  # one chain offset
    ds = az.convert_to_dataset(x)
    np.testing.assert_allclose(rank_normalised_rhat(x), az.rhat(ds)["x"].values, rtol=1e-8)
    np.testing.assert_allclose(ess_bulk(x), az.ess(ds, method="bulk")["x"].values, rtol=0.03)
    s = summarise_convergence(x, rhat_max=1.05, ess_min=100)
    assert not s.converged and s.rhat_max > 2 and "NOT CONVERGED" in s.message()
    point = np.zeros((4, 100, 1))  # every chain at one value: a point mass, known exactly
    assert rank_normalised_rhat(point)[0] == 1.0 and ess_bulk(point)[0] == 400
    stuck = np.broadcast_to(np.arange(4.0)[:, None, None], (4, 100, 1))  # each its own value
    assert rank_normalised_rhat(stuck)[0] > 1e6 and not summarise_convergence(stuck).converged
    with pytest.raises(ValueError, match="at least 2 chains"):
        rank_normalised_rhat(np.zeros((1, 100)))


def test_run_until_converged_stops_when_mixed_or_warns_at_the_cap():
    problem, demos = tabular_instance(num_demos=10)
    out = run_until_converged(
        birl_model,
        problem,
        demos,
        rng_key=jax.random.key(0),
        num_warmup=500,
        num_samples=4000,
        max_samples=64000,
        thinning=4,
        step_size=0.5,
        alpha=2.0,
    )
    assert out.converged and out.stopped_by == "converged"
    assert out.summary.rhat_max <= 1.05 and out.summary.ess_bulk_min >= 400
    assert out.run.reward.shape == (4, out.num_samples // 4, 3)
    assert out.history[-1][0] == out.num_samples
    with pytest.warns(NotConvergedWarning, match="NOT CONVERGED: worst R-hat"):
        capped = run_until_converged(
            birl_model,
            problem,
            demos,
            rng_key=jax.random.key(0),
            num_warmup=10,
            num_samples=40,
            max_samples=80,
            thinning=4,
            step_size=0.5,
            alpha=2.0,
        )
    assert capped.stopped_by == "cap" and not capped.converged
    assert [h[0] for h in capped.history] == [40, 80]
    with pytest.raises(ValueError, match="num_chains must be an integer >= 2"):
        run_until_converged(birl_model, problem, demos, rng_key=jax.random.key(0), num_chains=1)


@pytest.mark.parametrize("warmup", [0, 200])
def test_parallel_chains_are_the_sequential_chains_bit_for_bit(monkeypatch, warmup):
    from birl.inference import nuts as nuts_mod

    monkeypatch.setattr(nuts_mod, "available_cores", lambda: 2)  # threads even on one core
    problem, demos = tabular_instance(num_demos=10)
    kw = dict(rng_key=jax.random.key(3), num_warmup=warmup, num_samples=400, max_samples=1200,
              thinning=4, step_size=0.5, rhat_max=1.0001, warn=False,
              alpha=dist.LogNormal(0.5, 0.5))  # fmt: skip
    seq = run_until_converged(birl_model, problem, demos, chain_method="sequential", **kw)
    par = run_until_converged(birl_model, problem, demos, chain_method="parallel", **kw)
    assert seq.history == par.history and len(seq.history) == 3  # the extensions ran too
    np.testing.assert_array_equal(seq.run.reward, par.run.reward)
    np.testing.assert_array_equal(seq.run.alpha, par.run.alpha)
    np.testing.assert_array_equal(seq.run.acceptance_rate, par.run.acceptance_rate)
    np.testing.assert_array_equal(seq.step_size, par.step_size)
    for f, x in seq.run.sample_stats.items():
        np.testing.assert_array_equal(x, par.run.sample_stats[f])
    assert len(np.unique(par.run.reward[:, -1, 0])) > 1  # four chains, not one repeated
    with pytest.raises(ValueError, match="unknown chain_method 'vectorized'"):
        run_until_converged(birl_model, problem, demos, chain_method="vectorized", **kw)


def test_unconverged_cells_are_marked_and_named():
    import pandas as pd

    from birl.experiments.table61 import converged_shares, convergence_warning
    from birl.reports import ile_table, mark_unconverged, to_markdown

    rows = []
    for t in range(4):
        rows.append(
            dict(
                setting=1,
                method="birl-exact",
                trial=t,
                ile_p1=1.0 + t,
                mcmc_rhat_max=1.02 if t else 1.3,
                mcmc_ess_bulk_min=500.0,
            )
        )
        rows.append(
            dict(
                setting=1,
                method="birl-nuts",
                trial=t,
                ile_p1=2.0,
                mcmc_rhat_max=1.005,
                mcmc_ess_bulk_min=800.0,
            )
        )
        rows.append(
            dict(
                setting=1,
                method="gpirl",
                trial=t,
                ile_p1=3.0,
                mcmc_rhat_max=np.nan,
                mcmc_ess_bulk_min=np.nan,
            )
        )
    results = pd.DataFrame(rows)
    shares = converged_shares(results)
    assert shares[("birl-exact", 1)] == 0.75 and shares[("birl-nuts", 1)] == 1.0
    warning = convergence_warning(results)
    assert "birl-exact setting 1: 75% converged, worst R-hat 1.3 (threshold 1.05)" in warning
    assert "birl-nuts" not in warning and "gpirl" not in warning
    table = mark_unconverged(ile_table(results), {(s, m): v for (m, s), v in shares.items()})
    md = to_markdown(table)
    assert "2.500 ± 2.054 †" in md and "2.000 ± 0.000 |" in md and "† marks a cell" in md


def test_paired_comparison_against_gpirl():
    import pandas as pd

    from birl.experiments.table61 import paired_comparison

    rng = np.random.default_rng(0)
    rows = []
    for t in range(12):
        g = 5.0 + rng.random()
        rows.append(dict(setting=1, method="gpirl", trial=t, ile_p1=g))
        rows.append(dict(setting=1, method="birl", trial=t, ile_p1=g - 1.0 - 0.1 * t))
    table = paired_comparison(pd.DataFrame(rows))
    row = table.loc[("birl", 1)]
    assert row["pairs"] == 12 and row["wins"] == 1.0
    assert row["median difference"] == pytest.approx(-1.55)
    assert row["wilcoxon p"] == pytest.approx(2 * 0.5**12, rel=1e-6)  # every pair favours birl


def test_reference_trials_join_on_the_same_worlds_only(tmp_path):
    import pandas as pd

    from birl.experiments.table61 import _with_reference

    ours = pd.DataFrame(
        dict(
            setting=[1, 1],
            trial=[0, 1],
            method="birl-converged",
            root_seed=0,
            world_seed=[11, 12],
            ile_p1=[1.0, 2.0],
        )
    )
    ref = pd.DataFrame(
        dict(
            setting=[1, 1, 1, 1],
            trial=[0, 1, 2, 0],
            method=["gpirl"] * 3 + ["maxent"],
            root_seed=0,
            world_seed=[11, 12, 13, 11],
            ile_p1=[3.0, 4.0, 5.0, 6.0],
        )
    )
    ref.to_csv(tmp_path / "trials.csv", index=False)
    merged, methods = _with_reference(
        ours, ["birl-converged"], {"root_seed": 0}, tmp_path / "trials.csv", ("gpirl",)
    )
    assert methods == ["birl-converged", "gpirl"]
    assert sorted(merged[merged["method"] == "gpirl"]["trial"]) == [0, 1]  # trial 2: not ours
    with pytest.raises(ValueError, match="root seed"):
        _with_reference(ours, [], {"root_seed": 1}, tmp_path / "trials.csv", ("gpirl",))
    ref.assign(world_seed=99).to_csv(tmp_path / "other.csv", index=False)
    with pytest.raises(ValueError, match="other worlds"):
        _with_reference(ours, [], {"root_seed": 0}, tmp_path / "other.csv", ("gpirl",))
