"""The Gaussian-process reward prior: kernel, fit, model site, PolicyWalk's O(S) prior term."""

import collections
import re

import _chains
import jax
import jax.numpy as jnp
import numpy as np
import numpyro.distributions as dist
import pytest
import scipy.stats
from _chains import run_chain
from numpyro.infer import MCMC, Predictive
from numpyro.infer.util import log_density

from birl.inference import ExactSolver, PolicyWalk
from birl.inference.enumerate import enumerate_posterior
from birl.inference.policywalk import PRIOR_REFRESH, gaussian_prior_delta
from birl.models import PRIORS, birl_model, log_likelihood, optimal_q
from birl.models.gp_prior import (
    GPPrior,
    fit_gp_hyperparameters,
    median_lengthscales,
    standardise_features,
)

FEATURES = np.array([[0.0], [0.5], [2.0]])
SMALL_GP = GPPrior(lengthscales=1.0, variance=0.3, jitter=0.1)


def tabular_instance(seed=0, num_demos=20, alpha=2.0, features=FEATURES):
    """The PolicyWalk tests' 3-state instance with one state feature."""
    return _chains.tabular_instance(seed, num_demos, alpha, features=features)


# ------------------------------------------------------------------------------ kernel
def test_kernel_matches_hand_computed_values():
    x = np.array([[0.0, 5.0], [1.0, 5.0], [3.0, 5.0]])  # the second feature is constant
    gp = GPPrior(lengthscales=[2.0, 1.0], variance=1.5, jitter=0.25)
    # standardised first column: (x − 4/3) / sd, sd = √(14/9)
    sd = np.sqrt(14 / 9)
    z = (x[:, 0] - 4 / 3) / sd
    np.testing.assert_allclose(standardise_features(x)[:, 0], z)
    np.testing.assert_array_equal(standardise_features(x)[:, 1], 0.0)
    k = gp.covariance(x)
    expected = 1.5 * np.exp(-0.5 * (z[:, None] - z[None, :]) ** 2 / 4.0) + 0.25 * np.eye(3)
    np.testing.assert_allclose(k, expected, rtol=1e-12)
    np.testing.assert_allclose(gp.scale_tril(x) @ gp.scale_tril(x).T, k, rtol=1e-12)
    np.testing.assert_allclose(gp.precision(x) @ k, np.eye(3), atol=1e-10)
    np.testing.assert_allclose(gp.conditional_sd(x), 1 / np.sqrt(np.diag(np.linalg.inv(k))))
    assert np.all(gp.conditional_sd(x) >= np.sqrt(gp.jitter))


def test_median_heuristic_lengthscales():
    x = np.array([[0.0, 1.0, 7.0], [1.0, 0.0, 7.0], [2.0, 0.0, 7.0], [3.0, 0.0, 7.0]])
    ell = median_lengthscales(x)
    z = standardise_features(x)
    d0 = np.abs(z[:, None, 0] - z[None, :, 0])[np.triu_indices(4, 1)]  # 1,2,3,1,2,1 × c
    d1 = np.abs(z[:, None, 1] - z[None, :, 1])[np.triu_indices(4, 1)]
    np.testing.assert_allclose(ell[0], np.sqrt(3) * np.median(d0))
    np.testing.assert_allclose(ell[1], np.sqrt(3) * np.median(d1[d1 > 0]))  # distinct pairs
    assert ell[2] == np.inf  # a constant feature is ignored
    gp = GPPrior(variance=2.0, jitter=0.5)  # lengthscales=None: the heuristic
    np.testing.assert_allclose(gp.lengthscales_for(x), ell)
    assert gp.covariance(x)[0, 0] == pytest.approx(2.5)


def test_heuristic_fit_sets_scale_from_r_max():
    x = np.random.default_rng(0).normal(size=(30, 2))
    gp = fit_gp_hyperparameters(x, r_max=10.0)
    assert gp.variance == pytest.approx(25.0)
    assert gp.jitter == pytest.approx(0.05 * 25.0)
    np.testing.assert_allclose(gp.lengthscales, median_lengthscales(x))
    assert fit_gp_hyperparameters(x, r_max=10.0, jitter=0.3).jitter == 0.3


def test_empirical_bayes_fit_recovers_a_known_kernel(rng):
    # 200 states, one draw of a known GP: type-II ML finds its length scales, variance, noise.
    x = rng.uniform(-2, 2, size=(200, 2))
    truth = GPPrior(lengthscales=[0.6, 3.0], variance=4.0, jitter=0.2)
    y = truth.scale_tril(x) @ rng.normal(size=200)
    fit = fit_gp_hyperparameters(x, reward=y, min_jitter=0.01)
    np.testing.assert_allclose(fit.lengthscales, truth.lengthscales, rtol=0.35)
    assert 1.5 < fit.variance < 10.0
    assert 0.1 < fit.jitter < 0.4
    # On a subset of states, and with ε held fixed.
    sub = fit_gp_hyperparameters(x, reward=y, states=np.arange(120), jitter=0.2)
    assert sub.jitter == 0.2
    np.testing.assert_allclose(sub.lengthscales[0], 0.6, rtol=0.5)
    again = fit_gp_hyperparameters(x, reward=y, min_jitter=0.01)  # deterministic
    np.testing.assert_array_equal(again.lengthscales, fit.lengthscales)


# ------------------------------------------------------------------------------ model
def test_model_site_is_the_gp_multivariate_normal():
    assert PRIORS == ("uniform", "gaussian", "gp")
    problem, demos = tabular_instance()
    reward = jnp.array([0.5, -0.5, 1.0])
    q = optimal_q(problem, reward)
    kw = dict(prior="gp", gp=SMALL_GP, alpha=2.0, q_values=q)
    lp = float(log_density(birl_model, (problem, demos), kw, {"reward": reward})[0])
    prior = scipy.stats.multivariate_normal(np.zeros(3), SMALL_GP.covariance(FEATURES))
    ll = float(log_likelihood(problem, demos, q, 2.0))
    assert lp == pytest.approx(prior.logpdf(np.asarray(reward)) + ll, rel=1e-5)
    # Predictive draws the reward from the prior (the model solves the MDP itself).
    draws = Predictive(birl_model, num_samples=400)(
        jax.random.key(0), problem, demos, prior="gp", gp=SMALL_GP
    )["reward"]
    assert draws.shape == (400, 3)
    np.testing.assert_allclose(np.cov(np.asarray(draws).T), SMALL_GP.covariance(FEATURES), atol=0.1)
    # GPPrior(features=...) overrides the problem's features.
    bare = problem.replace(features=None)
    own = GPPrior(lengthscales=1.0, variance=0.3, jitter=0.1, features=FEATURES)
    lp2 = log_density(birl_model, (bare, demos), {**kw, "gp": own}, {"reward": reward})[0]
    assert float(lp2) == pytest.approx(lp, rel=1e-6)


def test_validation_errors():
    problem, demos = tabular_instance()
    bare = problem.replace(features=None)
    with pytest.raises(ValueError, match=r"prior='gp' needs state features: .*Problem\(features="):
        log_density(birl_model, (bare, demos), {"prior": "gp"}, {"reward": jnp.zeros(3)})
    with pytest.raises(ValueError, match="gp= is only used with prior='gp'; got prior='gaussian'"):
        log_density(
            birl_model, (problem, demos), {"prior": "gaussian", "gp": SMALL_GP}, {"reward": 0}
        )
    for prob in (problem, bare):
        with pytest.raises(TypeError, match="gp must be a GPPrior; got dict"):
            log_density(birl_model, (prob, demos), {"prior": "gp", "gp": {}}, {"reward": 0})
    with pytest.raises(ValueError, match=r"unknown prior 'laplace'; expected one of \("):
        log_density(birl_model, (problem, demos), {"prior": "laplace"}, {"reward": 0})
    wide = GPPrior(lengthscales=[1.0, 2.0])
    with pytest.raises(ValueError, match=r"has 2 entries but the features have F = 1 .*\(1,\)"):
        log_density(birl_model, (problem, demos), {"prior": "gp", "gp": wide}, {"reward": 0})
    other = GPPrior(features=np.zeros((4, 1)))
    with pytest.raises(ValueError, match="features have 4 rows; expected one per state, S = 3"):
        log_density(birl_model, (problem, demos), {"prior": "gp", "gp": other}, {"reward": 0})
    with pytest.raises(ValueError, match="GPPrior.variance must be a positive number; got -1"):
        GPPrior(variance=-1.0)
    with pytest.raises(ValueError, match="GPPrior.jitter must be a positive number; got 0"):
        GPPrior(jitter=0.0)
    with pytest.raises(TypeError, match="GPPrior.variance must be a positive number; got 'a'"):
        GPPrior(variance="a")
    with pytest.raises(ValueError, match=r"GPPrior.lengthscales must be positive; got \[ 1. -1.\]"):
        GPPrior(lengthscales=[1.0, -1.0])
    with pytest.raises(ValueError, match=r"an array of shape \(F,\); got shape \(2, 2\)"):
        GPPrior(lengthscales=np.ones((2, 2)))
    with pytest.raises(ValueError, match="GPPrior.features must have shape"):
        GPPrior(features=np.zeros((2, 2, 2)))
    with pytest.raises(ValueError, match="needs r_max= .* when no reward estimate is given"):
        fit_gp_hyperparameters(FEATURES)
    with pytest.raises(ValueError, match="r_max must be a positive number; got -2"):
        fit_gp_hyperparameters(FEATURES, r_max=-2)
    with pytest.raises(ValueError, match=r"reward must be a finite array of shape \(S,\) = \(3,\)"):
        fit_gp_hyperparameters(FEATURES, reward=np.zeros(4))
    with pytest.raises(ValueError, match="states must hold at least 3 distinct indices"):
        fit_gp_hyperparameters(FEATURES, reward=np.zeros(3), states=[0, 1, 1])
    with pytest.raises(ValueError, match="min_jitter must be a positive number; got 0"):
        fit_gp_hyperparameters(FEATURES, r_max=1.0, min_jitter=0)
    with pytest.raises(ValueError, match="features contain NaN or infinite entries"):
        fit_gp_hyperparameters(np.array([[0.0], [np.nan]]), r_max=1.0)


# ------------------------------------------------------------------------------ PolicyWalk
def test_incremental_prior_term_equals_mvn_difference(rng):
    # Golden: −ρ u_j − ½ ρ² P_jj against two MultivariateNormal log densities (float64).
    with jax.enable_x64(True):
        x = rng.normal(size=(12, 3))
        gp = GPPrior(lengthscales=[0.7, 1.5, 3.0], variance=2.0, jitter=0.3)
        mvn = gp.distribution(x, jnp.float64)
        p = gp.precision(x)
        for _ in range(20):
            r = rng.normal(scale=2.0, size=12)
            j, rho = int(rng.integers(12)), float(rng.choice([-1, 1]) * rng.uniform(0.05, 2.0))
            new = r.copy()
            new[j] += rho
            expected = float(mvn.log_prob(jnp.asarray(new)) - mvn.log_prob(jnp.asarray(r)))
            u = p @ r
            got = float(gaussian_prior_delta(u[j], p[j, j], rho))
            assert got == pytest.approx(expected, rel=1e-9, abs=1e-9)
            np.testing.assert_allclose(u + rho * p[j], p @ new, atol=1e-9)  # the u update


def test_chain_state_stays_consistent_with_the_model():
    # u = P R, log_prior = log N(R) and lp = the full log density, after > PRIOR_REFRESH steps.
    problem, demos = tabular_instance()
    kw = dict(prior="gp", gp=SMALL_GP, alpha=2.0)
    mcmc = run_chain(problem, demos, warmup=0, draws=PRIOR_REFRESH + 700, chains=1, **kw)
    st = mcmc.last_state
    r = np.asarray(st.z["reward"])
    np.testing.assert_allclose(st.prior.u, SMALL_GP.precision(FEATURES) @ r, atol=1e-5)
    prior = scipy.stats.multivariate_normal(np.zeros(3), SMALL_GP.covariance(FEATURES))
    assert float(st.prior.log_prior) == pytest.approx(prior.logpdf(r), abs=1e-4)
    q = ExactSolver().q_values(problem, st.solver_state, st.z["reward"])
    full = log_density(birl_model, (problem, demos), {**kw, "q_values": q}, st.z)[0]
    assert float(st.lp) == pytest.approx(float(full), abs=1e-4)
    extra = mcmc.get_extra_fields()
    assert 0.3 < float(np.mean(extra["is_accepted"])) < 0.95
    # A factorised prior keeps no incremental state.
    kernel = PolicyWalk(birl_model, solver=ExactSolver(), step_size=0.5)
    init = kernel.init(jax.random.key(0), 0, None, (problem, demos), {"prior": "gaussian"})
    assert init.prior is None


def _op_profile(kernel, args, kwargs):
    """LAPACK calls and ENTRY-level dot shapes of one compiled PolicyWalk step."""
    state = kernel.init(jax.random.key(0), 0, None, args, kwargs)
    text = jax.jit(lambda s: kernel.sample(s, args, kwargs)).lower(state).compile().as_text()
    lapack = collections.Counter(re.findall(r'custom_call_target="(\w+)"', text))
    entry = text[text.index("ENTRY") :]
    entry_dots = sorted(re.findall(r"= (\S+) dot\(", entry))
    return lapack, entry_dots, text


def test_compiled_step_has_no_dense_prior_operation():
    # The MVN's O(S²) log-density (triangular solve) must be dead code in the step: the
    # compiled GP-prior step calls exactly the LAPACK routines of the factorised-prior step
    # (the solver's own inverse refresh) and adds no dot at its top level; its one extra
    # matrix-vector product is the u refresh inside a while loop.
    from birl.domains import objectworld

    world = objectworld.levine(n=6, determinism=0.7, seed=0)
    demos = world.demonstrations(jax.random.key(1), num_trajectories=4, length=6)
    gp = fit_gp_hyperparameters(world.features, r_max=10.0, jitter=1.0)
    kernel = PolicyWalk(birl_model, solver=ExactSolver(), step_size=0.5)
    args = (world.problem, demos)
    lap_gp, dots_gp, text = _op_profile(kernel, args, dict(prior="gp", gp=gp))
    lap_n, dots_n, _ = _op_profile(kernel, args, dict(prior="gaussian", sigma=5.0))
    assert lap_gp == lap_n
    assert not any("potrf" in name for name in lap_gp)  # no Cholesky
    assert dots_gp == dots_n
    assert "f32[36,36]" in text  # the precision is there (the refresh)


@pytest.mark.slow
def test_chain_matches_enumerated_posterior_with_gp_prior():
    # 3 states, GP prior (sd ≈ 0.63 per state, correlation 0.63 between states 0 and 1),
    # step 0.5. The prior is unbounded: enumerate the box [-2.5, 2.5]³ (11³ = 1331 points),
    # which holds all but ~1e-4 of the mass (checked below on its edge cells).
    problem, demos = tabular_instance()
    kw = dict(prior="gp", gp=SMALL_GP, alpha=2.0)
    post = enumerate_posterior(birl_model, problem, demos, step_size=0.5, r_max=2.5, **kw)
    assert post.rewards.shape == (1331, 3)
    exact = post.marginals()
    assert np.all(exact[:, [0, -1]].sum(1) < 1e-3)
    # 2 chains × 40,000 draws; measured ESS ≈ 1,700–2,700 per state, so a marginal's TV error
    # is ~0.4·√(cells/ESS) ≈ 0.01: 0.03 is a 3σ bound.
    mcmc = run_chain(problem, demos, key=1, warmup=1000, draws=40000, chains=2, **kw)
    r = np.asarray(mcmc.get_samples()["reward"])
    emp = np.stack([[np.mean(np.isclose(r[:, s], v)) for v in post.values] for s in range(3)])
    tv = 0.5 * np.abs(emp - exact).sum(1)
    assert np.all(tv <= 0.03), tv
    np.testing.assert_allclose(r.mean(0), post.mean(), atol=0.05)


def test_same_key_gives_identical_draws():
    problem, demos = tabular_instance(num_demos=10)
    kw = dict(prior="gp", gp=SMALL_GP, alpha=2.0)
    a = run_chain(problem, demos, key=5, warmup=50, draws=300, chains=2, **kw)
    ra = np.asarray(a.get_samples(group_by_chain=True)["reward"])
    a.run(jax.random.key(5), problem, demos, **kw)  # same key: a fresh init, the same chain
    np.testing.assert_array_equal(ra, a.get_samples(group_by_chain=True)["reward"])
    a.run(jax.random.key(6), problem, demos, **kw)
    assert not np.array_equal(ra, a.get_samples(group_by_chain=True)["reward"])


def test_vectorized_chains_equal_sequential_chains_in_float64():
    # Two compiled programs: bit equality is a fair demand in float64 only (test_policywalk).
    with jax.enable_x64(True):
        problem, demos = tabular_instance(num_demos=10)
        assert problem.transition.dtype == np.float64
        kw = dict(prior="gp", gp=SMALL_GP, alpha=2.0)
        seq = run_chain(problem, demos, key=5, warmup=50, draws=300, chains=2, **kw)
        ra = np.asarray(seq.get_samples(group_by_chain=True)["reward"])
        vec = MCMC(
            PolicyWalk(birl_model, solver=ExactSolver(), step_size=0.5, adapt_step_size=False),
            num_warmup=50,
            num_samples=300,
            num_chains=2,
            chain_method="vectorized",
            progress_bar=False,
        )
        vec.run(jax.random.key(5), problem, demos, **kw)
        np.testing.assert_array_equal(ra, vec.get_samples(group_by_chain=True)["reward"])


def test_mvn_site_is_detected_for_any_multivariate_normal():
    # The kernel reads μ and K from the site: a hand-written model with a non-zero mean.
    import numpyro

    problem, demos = tabular_instance(num_demos=10)
    cov = SMALL_GP.covariance(FEATURES)
    loc = jnp.array([0.5, 0.0, -0.5])

    def model(problem, demos, *, q_values=None):
        r = numpyro.sample("reward", dist.MultivariateNormal(loc, covariance_matrix=cov))
        q = optimal_q(problem, r) if q_values is None else q_values
        numpyro.factor("demonstrations", log_likelihood(problem, demos, q, 2.0))

    mcmc = MCMC(
        PolicyWalk(model, solver=ExactSolver(), step_size=0.5),
        num_warmup=0,
        num_samples=PRIOR_REFRESH + 10,
        progress_bar=False,
    )
    mcmc.run(jax.random.key(0), problem, demos)
    st = mcmc.last_state
    r = np.asarray(st.z["reward"])
    np.testing.assert_allclose(st.prior.u, np.linalg.solve(cov, r - loc), atol=1e-5)
    prior = scipy.stats.multivariate_normal(np.asarray(loc), cov)
    assert float(st.prior.log_prior) == pytest.approx(prior.logpdf(r), abs=1e-4)


@pytest.mark.slow
def test_gp_prior_beats_plain_birl_on_levine_objectworld():
    # Levine's Object-World n = 10 (100 states), 16 × 8 demonstrations from the optimal
    # expert, rewards +5 / −10 / 0. Posterior means of 20,000-proposal chains from R = 0:
    # the GP prior (median length scales over the 4 distance features, σ_f = 5, nugget 1)
    # reaches the states the demonstrations miss, the plain N(0, 25 I) prior does not.
    # Measured EVD (seeds 0, 1): plain 2.95 / 0.91, GP 2.43 / 0.08; seeds 2, 3 and n = 12, 16
    # (benchmarks/gp_prior_vs_gpirl.py) show the same order. Only the mean gap is asserted.
    from birl.domains import objectworld
    from birl.reports import evd

    gaps, accept = [], []
    for seed in (0, 1):
        world = objectworld.levine(n=10, determinism=0.7, seed=seed)
        demos = world.demonstrations(jax.random.key(1000 + seed), 16, 8)
        gp = fit_gp_hyperparameters(world.features, r_max=10.0, jitter=1.0)
        scores = {}
        priors = {"plain": dict(prior="gaussian", sigma=5.0), "gp": dict(prior="gp", gp=gp)}
        for name, prior in priors.items():
            mcmc = run_chain(
                world.problem,
                demos,
                key=seed,
                warmup=4000,
                draws=16000,
                chains=1,
                alpha=5.0,
                init_params={"reward": np.zeros(world.num_states)},
                **prior,
            )
            mean = np.asarray(mcmc.get_samples()["reward"]).mean(0)
            scores[name] = evd(world.problem, world.true_reward, mean)
            if name == "gp":
                accept.append(float(np.mean(mcmc.get_extra_fields()["is_accepted"])))
        gaps.append((scores["plain"], scores["gp"]))
    assert np.mean([p - g for p, g in gaps]) > 0, gaps
    assert all(0.5 < a < 0.95 for a in accept), accept
