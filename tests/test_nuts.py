"""NUTS through the implicit derivative of ``Q*``: the derivative, and the posterior it samples."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpyro.infer.util import log_density

from birl.inference import differentiable_q, implicit_q, nuts_model, run_nuts
from birl.inference.nuts import expect_transpose
from birl.models import ActionSpace, Demonstrations, Problem, birl_model, optimal_q
from birl.reports.diagnostics import run_diagnostics


@pytest.fixture
def x64():
    with jax.enable_x64(True):
        yield


def _random_problem(rng, num_states, num_actions, *, sparse=False, continuous=False, gamma=0.9):
    t = rng.random((num_states, num_actions, num_states)) ** 4
    if sparse:  # successors s-1, s, s+1, s+2 on a ring: U = 4 of S, a sparse problem
        mask = np.zeros(t.shape, bool)
        for s in range(num_states):
            mask[s, :, [(s + d) % num_states for d in (-1, 0, 1, 2)]] = True
        t = t * mask
    t /= t.sum(-1, keepdims=True)
    if continuous:
        space = ActionSpace(low=-1.0, high=1.0)
        means = space.grid(num_actions)
        return Problem.continuous(t, action_space=space, means=means, sigma=0.3, gamma=gamma)
    return Problem.from_tabular(t, gamma=gamma)


CASES = [
    ("dense", dict(num_states=5, num_actions=3)),
    # S ≤ 32·U: T_π as dense rows, modified policy iteration forward
    ("sparse", dict(num_states=20, num_actions=3, sparse=True)),
    # S > 32·U: T_π through the neighbour table, value iteration forward
    ("sparse-gather", dict(num_states=150, num_actions=3, sparse=True)),
    ("continuous", dict(num_states=6, num_actions=5, continuous=True)),
]


# The LU solver does not read T_π through the neighbour table: "sparse-gather" (150 states,
# slow to finite-difference through 150 LU solves) runs the iterative solver only.
DERIVATIVE_CASES = [
    (name, kw, solver)
    for name, kw in CASES
    for solver in ("iterative", "lu")
    if not (name == "sparse-gather" and solver == "lu")
]


@pytest.mark.parametrize(
    "name,kw,solver", DERIVATIVE_CASES, ids=[f"{c[0]}-{c[2]}" for c in DERIVATIVE_CASES]
)
def test_custom_derivative_matches_autodiff_and_finite_differences(x64, rng, name, kw, solver):
    problem = _random_problem(rng, **kw)
    assert problem._dense == (not name.startswith("sparse"))
    assert implicit_q._dense_policy_rows(problem) == (name == "sparse")
    r = jnp.asarray(rng.uniform(-1, 1, problem.num_states))
    ct = jnp.asarray(rng.normal(size=(problem.num_states, problem.num_actions)))

    def loss(q_fn):
        return lambda r: jnp.sum(ct * q_fn(problem, r))

    fast = jax.jit(loss(lambda p, r: differentiable_q(p, r, solver=solver)))
    np.testing.assert_allclose(
        differentiable_q(problem, r, solver=solver), optimal_q(problem, r), atol=1e-9
    )
    g_fast = np.asarray(jax.grad(fast)(r))
    # jax.grad through policy iteration: the derivative of the final exact policy evaluation
    g_ref = jax.jit(jax.grad(loss(optimal_q)))(r)
    np.testing.assert_allclose(g_fast, g_ref, rtol=1e-8, atol=1e-8)
    eps = 1e-6
    steps = eps * jnp.eye(problem.num_states)
    fd = jax.jit(jax.vmap(lambda e: (fast(r + e) - fast(r - e)) / (2 * eps)))(steps)
    np.testing.assert_allclose(g_fast, np.asarray(fd), rtol=1e-5, atol=1e-6)


def test_expect_transpose_is_the_adjoint_of_expect(x64, rng):
    for problem in (_random_problem(rng, 5, 3), _random_problem(rng, 30, 2, sparse=True)):
        v = jnp.asarray(rng.normal(size=problem.num_states))
        g = jnp.asarray(rng.normal(size=(problem.num_states, problem.num_actions)))
        lhs = jnp.sum(g * problem.expect(v))
        np.testing.assert_allclose(lhs, expect_transpose(problem, g) @ v, rtol=1e-12)


def test_custom_derivative_float32_and_jit(rng):
    problem = _random_problem(rng, 30, 4, sparse=True)
    r = jnp.asarray(rng.uniform(-1, 1, 30), jnp.float32)
    q = jax.jit(differentiable_q, static_argnums=0)(problem, r)
    assert q.dtype == jnp.float32
    np.testing.assert_allclose(q, optimal_q(problem, r), atol=2e-4)
    f = jax.jit(jax.grad(lambda r: jnp.sum(jnp.sin(differentiable_q(problem, r)))))
    g_ref = jax.grad(lambda r: jnp.sum(jnp.sin(optimal_q(problem, r))))(r)
    np.testing.assert_allclose(f(r), g_ref, rtol=1e-3, atol=1e-3)


def test_errors_name_what_was_received(rng):
    problem = _random_problem(rng, 4, 2)
    with pytest.raises(ValueError, match=r"shape \(S,\) = \(4,\); got \(3,\)"):
        differentiable_q(problem, jnp.zeros(3))
    with pytest.raises(ValueError, match="unknown solver 'cg'"):
        differentiable_q(problem, jnp.zeros(4), solver="cg")
    with pytest.raises(TypeError, match="birl Problem"):
        differentiable_q(np.zeros((4, 2, 4)), jnp.zeros(4))
    demos = Demonstrations(states=np.array([0, 1]), actions=np.array([1, 0]))
    with pytest.raises(ValueError, match="num_chains must be an integer >= 1; got 0"):
        run_nuts(problem, demos, rng_key=jax.random.key(0), num_chains=0)
    with pytest.raises(ValueError, match=r"target_accept_prob must lie in \(0, 1\); got 1.5"):
        run_nuts(problem, demos, rng_key=jax.random.key(0), target_accept_prob=1.5)


# --------------------------------------------------------------------------- posterior
def _grid_posterior(problem, demos, axes, **model_kwargs):
    """Posterior mean and sd per state by midpoint quadrature on the product grid ``axes``."""
    grid = np.array(list(itertools.product(*axes)))
    width = np.prod([a[1] - a[0] for a in axes])

    def score_r(r):
        kw = {**model_kwargs, "q_values": optimal_q(problem, r)}
        return log_density(birl_model, (problem, demos), kw, {"reward": r})[0]

    lp = np.asarray(jax.jit(jax.vmap(score_r))(jnp.asarray(grid)))
    w = np.exp(lp - lp.max()) * width
    w /= w.sum()
    mean = w @ grid
    sd = np.sqrt(w @ (grid - mean) ** 2)
    return mean, sd


def _check_against_grid(run, mean, sd):
    draws = run.reward
    post_mean = draws.reshape(-1, draws.shape[-1]).mean(0)
    post_sd = draws.reshape(-1, draws.shape[-1]).std(0)
    diag = run_diagnostics({"reward": draws})
    assert diag["rhat_max"] < 1.02
    ess = diag["ess_bulk_min"]
    assert ess > 400
    assert not run.sample_stats["diverging"].any()
    # Monte Carlo standard errors: of the mean sd/√ESS, of the sd ≈ sd·√((κ − 1)/(4·ESS))
    # with κ ≤ 3 (the kurtosis of these box-bounded or near-Gaussian marginals), i.e.
    # ≤ sd/√(2·ESS). 4 standard errors: a false alarm in < 1e-4 per coordinate; the grid's
    # midpoint rule is accurate to O(h²) ≈ 1e-4 here.
    np.testing.assert_allclose(post_mean, mean, atol=4 * np.max(sd) / np.sqrt(ess) + 1e-3)
    np.testing.assert_allclose(post_sd, sd, atol=4 * np.max(sd) / np.sqrt(2 * ess) + 1e-3)


def _held_out_mdp():
    """3 states on a line, actions stay / right / left (90% success), γ = 0.8."""
    t = np.zeros((3, 3, 3))
    for s in range(3):
        for a, d in enumerate((0, 1, -1)):
            t[s, a, min(max(s + d, 0), 2)] += 0.9
            t[s, a] += 0.1 / 3
    return Problem.from_tabular(t, gamma=0.8)


@pytest.mark.slow
def test_nuts_matches_grid_posterior_uniform_prior():
    problem = _held_out_mdp()
    demos = Demonstrations(states=np.array([0, 1, 2, 2, 1]), actions=np.array([1, 1, 0, 0, 1]))
    kw = dict(prior="uniform", r_max=1.0, alpha=2.0)
    h = 2.0 / 60
    axis = -1.0 + h * (np.arange(60) + 0.5)
    mean, sd = _grid_posterior(problem, demos, [axis] * 3, **kw)
    run = run_nuts(
        problem, demos, rng_key=jax.random.key(0), num_warmup=500, num_samples=1500, **kw
    )
    assert run.reward.shape == (4, 1500, 3)
    _check_against_grid(run, mean, sd)


@pytest.mark.slow
def test_nuts_matches_grid_posterior_gaussian_prior():
    problem = _held_out_mdp()
    demos = Demonstrations(states=np.array([0, 1, 2, 2]), actions=np.array([1, 1, 0, 0]))
    kw = dict(prior="gaussian", sigma=0.5, alpha=3.0)
    h = 5.0 / 60
    axis = -2.5 + h * (np.arange(60) + 0.5)  # ±5 prior sd: the tails hold < 1e-6 of the mass
    mean, sd = _grid_posterior(problem, demos, [axis] * 3, **kw)
    run = run_nuts(
        problem, demos, rng_key=jax.random.key(1), num_warmup=500, num_samples=1500, **kw
    )
    _check_against_grid(run, mean, sd)


@pytest.mark.slow
def test_nuts_matches_grid_posterior_continuous_actions():
    # 2 states, 3 candidates N(μ_k, 0.3²) on [-1, 1]: candidate k moves to state k mod 2
    space = ActionSpace(low=-1.0, high=1.0)
    t = np.zeros((2, 3, 2))
    for k in range(3):
        t[:, k, k % 2] = 0.8
        t[:, k, 1 - k % 2] = 0.2
    problem = Problem.continuous(t, action_space=space, means=space.grid(3), sigma=0.3, gamma=0.9)
    demos = Demonstrations(states=np.array([0, 0, 1, 1]), actions=np.array([0.1, 0.0, -0.9, 0.8]))
    kw = dict(prior="uniform", r_max=1.0, alpha=3.0)
    h = 2.0 / 200
    axis = -1.0 + h * (np.arange(200) + 0.5)
    mean, sd = _grid_posterior(problem, demos, [axis] * 2, **kw)
    run = run_nuts(
        problem, demos, rng_key=jax.random.key(2), num_warmup=500, num_samples=1500, **kw
    )
    _check_against_grid(run, mean, sd)


def test_run_nuts_compiles_once_per_problem_and_shape():
    problem = _held_out_mdp()
    kw = dict(rng_key=jax.random.key(3), num_warmup=20, num_samples=10, num_chains=2, alpha=2.0)
    d1 = Demonstrations(states=np.array([0, 1, 2]), actions=np.array([1, 1, 0]))
    d2 = Demonstrations(states=np.array([2, 1, 0]), actions=np.array([0, 2, 1]))
    first = run_nuts(problem, d1, **kw)
    second = run_nuts(_held_out_mdp(), d2, **kw)  # same content, new demonstrations
    assert first.compile_time > 0 and second.compile_time == 0.0
    assert not np.allclose(first.reward, second.reward)
    assert set(second.sample_stats) >= {"diverging", "num_steps", "accept_prob"}
    assert second.step_size.shape == (2,)


def test_run_nuts_continues_exactly_where_it_stopped():
    """``continue_from``: 30 draws then 20 more are the 50 draws of one run, bit for bit, and
    the continuation adapts nothing (the step size it reports is the first run's)."""
    problem = _held_out_mdp()
    demos = Demonstrations(states=np.array([0, 1, 2, 2]), actions=np.array([1, 1, 0, 0]))
    kw = dict(rng_key=jax.random.key(5), num_warmup=40, num_chains=2, alpha=2.0)
    whole = run_nuts(problem, demos, num_samples=50, **kw)
    first = run_nuts(problem, demos, num_samples=30, **kw)
    rest = run_nuts(problem, demos, num_samples=20, continue_from=first, **kw)
    np.testing.assert_array_equal(first.reward, whole.reward[:, :30])
    np.testing.assert_array_equal(rest.reward, whole.reward[:, 30:])
    for k in ("num_steps", "accept_prob", "energy"):
        np.testing.assert_array_equal(rest.sample_stats[k], whole.sample_stats[k][:, 30:])
    np.testing.assert_array_equal(rest.step_size, first.step_size)
    with pytest.raises(TypeError, match="continue_from must be a NUTSRun"):
        run_nuts(problem, demos, num_samples=5, continue_from=first._replace(last_state=None),
                 **kw)  # fmt: skip


def test_nuts_model_runs_under_numpyro_mcmc():
    from numpyro.infer import MCMC, NUTS

    problem = _held_out_mdp()
    demos = Demonstrations(states=np.array([0, 1]), actions=np.array([1, 1]))
    mcmc = MCMC(NUTS(nuts_model), num_warmup=20, num_samples=10, progress_bar=False)
    mcmc.run(jax.random.key(0), problem, demos, alpha=2.0)
    assert mcmc.get_samples()["reward"].shape == (10, 3)


def test_parallel_chains_are_the_sequential_chains_bit_for_bit(monkeypatch):
    """``chain_method="parallel"`` (one single-chain program per thread) draws exactly what
    ``"sequential"`` (all chains in one ``lax.map`` program) draws, continuation included."""
    import birl.inference.nuts as nuts_mod

    monkeypatch.setattr(nuts_mod, "available_cores", lambda: 2)  # threads even on one core
    problem = _held_out_mdp()
    demos = Demonstrations(states=np.array([0, 1, 2, 2]), actions=np.array([1, 1, 0, 0]))
    kw = dict(rng_key=jax.random.key(11), num_warmup=40, num_samples=25, num_chains=3, alpha=2.0)
    seq = run_nuts(problem, demos, chain_method="sequential", **kw)
    par = run_nuts(problem, demos, chain_method="parallel", **kw)
    np.testing.assert_array_equal(par.reward, seq.reward)
    for k in seq.sample_stats:
        np.testing.assert_array_equal(par.sample_stats[k], seq.sample_stats[k])
    np.testing.assert_array_equal(par.step_size, seq.step_size)
    more_seq = run_nuts(problem, demos, continue_from=seq, chain_method="sequential", **kw)
    more_par = run_nuts(problem, demos, continue_from=par, chain_method="parallel", **kw)
    np.testing.assert_array_equal(more_par.reward, more_seq.reward)
    with pytest.raises(ValueError, match="unknown chain_method 'vectorized'"):
        run_nuts(problem, demos, chain_method="vectorized", **kw)


def test_run_nuts_until_converged_doubles_to_the_cap_and_warns():
    """An unreachable ESS threshold: rounds of 20, 20 and 40 draws (doubling) up to the cap of
    80, a warning, ``stopped_by == "cap"``; the joined draws are one 80-draw run's."""
    from birl.inference import NotConvergedWarning, run_nuts_until_converged

    problem = _held_out_mdp()
    demos = Demonstrations(states=np.array([0, 1, 2, 2]), actions=np.array([1, 1, 0, 0]))
    kw = dict(rng_key=jax.random.key(7), num_warmup=30, num_chains=2, alpha=2.0)
    seen = []
    with pytest.warns(NotConvergedWarning, match="NOT CONVERGED.*80 draws per chain"):
        out = run_nuts_until_converged(problem, demos, num_samples=20, max_samples=80,
                                       ess_min=1e9, callback=lambda n, s: seen.append(n),
                                       **kw)  # fmt: skip
    assert out.stopped_by == "cap" and not out.converged and out.num_samples == 80
    assert [h[0] for h in out.history] == seen == [20, 40, 80]
    whole = run_nuts(problem, demos, num_samples=80, **kw)
    np.testing.assert_array_equal(out.run.reward, whole.reward)
    np.testing.assert_array_equal(
        out.run.sample_stats["num_steps"], whole.sample_stats["num_steps"]
    )
    centred = run_nuts_until_converged(problem, demos, num_samples=20, max_samples=20,
                                       centre=True, warn=False, **kw)  # fmt: skip
    assert centred.raw_summary.rhat_max != centred.summary.rhat_max
    with pytest.raises(ValueError, match=r"max_samples \(10\) must be at least num_samples \(20\)"):
        run_nuts_until_converged(problem, demos, num_samples=20, max_samples=10, **kw)


def test_run_nuts_until_converged_resumes_a_capped_run_exactly():
    """``resume=``: a run stopped at the cap of 40 and extended to 160 gives the draws,
    checks and verdict of one run with the cap of 160 (20, 40, 80, 160), drawing only the
    rest; a converged run or a cap that is not larger is refused."""
    from birl.inference import run_nuts_until_converged

    problem = _held_out_mdp()
    demos = Demonstrations(states=np.array([0, 1, 2, 2]), actions=np.array([1, 1, 0, 0]))
    kw = dict(rng_key=jax.random.key(3), num_warmup=30, num_chains=2, alpha=2.0, num_samples=20,
              ess_min=1e9, warn=False)  # fmt: skip
    short = run_nuts_until_converged(problem, demos, max_samples=40, **kw)
    seen = []
    more = run_nuts_until_converged(problem, demos, max_samples=160, resume=short,
                                    callback=lambda n, s: seen.append(n), **kw)  # fmt: skip
    whole = run_nuts_until_converged(problem, demos, max_samples=160, **kw)
    assert seen == [40, 80, 160]  # the resumed run's own checks
    assert more.history == whole.history and more.num_samples == whole.num_samples == 160
    for a, b in ((more.run.reward, whole.run.reward), (more.run.sample_stats["num_steps"],
                 whole.run.sample_stats["num_steps"])):  # fmt: skip
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(more.run.reward[:, :40], short.run.reward)
    with pytest.raises(ValueError, match="stopped at 160 draws per chain, and max_samples is 160"):
        run_nuts_until_converged(problem, demos, max_samples=160, resume=whole, **kw)
    with pytest.raises(TypeError, match="resume must be a ConvergedNUTSRun"):
        run_nuts_until_converged(problem, demos, max_samples=160, resume=whole.run, **kw)


@pytest.mark.parametrize("name,kw", CASES, ids=[c[0] for c in CASES])
def test_reference_start_gives_the_same_q_and_derivative(x64, rng, name, kw):
    """``reference=`` only moves where the loops start: the optimal policy's evaluation and
    an arbitrary policy's both give ``Q*`` and its implicit derivative to the tolerance."""
    problem = _random_problem(rng, **kw)
    r = jnp.asarray(rng.uniform(-1, 1, problem.num_states))
    ct = jnp.asarray(rng.normal(size=(problem.num_states, problem.num_actions)))
    g_ref = jax.grad(lambda r: jnp.sum(ct * optimal_q(problem, r)))(r)
    optimal = np.asarray(jnp.argmax(optimal_q(problem, r), axis=1))
    arbitrary = rng.integers(0, problem.num_actions, problem.num_states)
    for policy in (optimal, arbitrary):
        m = implicit_q.reference_evaluation(problem, policy)
        q = differentiable_q(problem, r, reference=m)
        np.testing.assert_allclose(q, optimal_q(problem, r), atol=1e-9)
        g = jax.jit(jax.grad(lambda r, m: jnp.sum(ct * differentiable_q(problem, r, reference=m))))
        np.testing.assert_allclose(g(r, m), g_ref, rtol=1e-8, atol=1e-8)


def test_reference_evaluation_is_the_policys_value_and_checks_its_input(x64, rng):
    problem = _random_problem(rng, 20, 3, sparse=True)
    policy = rng.integers(0, 3, 20)
    r = rng.uniform(-1, 1, 20)
    t_pi = np.asarray(problem.transition)[np.arange(20), policy]
    v = np.linalg.solve(np.eye(20) - 0.9 * t_pi, r)  # V^π = R + γ T_π V^π
    np.testing.assert_allclose(implicit_q.reference_evaluation(problem, policy) @ r, v, rtol=1e-10)
    with pytest.raises(ValueError, match=r"\(S,\) = \(20,\) integer action indices; got shape"):
        implicit_q.reference_evaluation(problem, policy[:5])
    with pytest.raises(ValueError, match=r"actions must lie in \[0, 3\); got 0..3"):
        implicit_q.reference_evaluation(problem, np.r_[policy[:-1], 3])
    m = implicit_q.reference_evaluation(problem, policy)
    with pytest.raises(ValueError, match="reference= needs solver='iterative'; got solver='lu'"):
        differentiable_q(problem, jnp.zeros(20), solver="lu", reference=m)
    with pytest.raises(ValueError, match=r"reference must be \(S, S\) = \(20, 20\); got \(5, 5\)"):
        differentiable_q(problem, jnp.zeros(20), reference=m[:5, :5])


def test_run_nuts_with_a_reference_policy_samples_the_same_posterior(rng):
    """The same target with the potential's loops started from a policy's solution: the
    posterior means of two runs agree within their Monte Carlo error (5 standard errors of
    the difference, from the draws' bulk ESS)."""
    import arviz as az

    problem = _random_problem(rng, 20, 3, sparse=True)
    demos = Demonstrations(states=rng.integers(0, 20, 40), actions=rng.integers(0, 3, 40))
    kw = dict(num_warmup=200, num_samples=500, num_chains=2, prior="gaussian", alpha=3.0,
              chain_method="sequential")  # fmt: skip
    policy = np.asarray(jnp.argmax(optimal_q(problem, jnp.zeros(20)), axis=1))
    runs = [run_nuts(problem, demos, rng_key=jax.random.key(s), reference_policy=p, **kw)
            for s, p in ((0, None), (1, policy))]  # fmt: skip
    means, ses = [], []
    for run in runs:
        x = run.reward
        ess = np.asarray(az.ess(az.convert_to_dataset(x))["x"])
        means.append(x.mean((0, 1)))
        ses.append(x.std((0, 1)) / np.sqrt(ess))
    z = np.abs(means[0] - means[1]) / np.hypot(*ses)
    assert z.max() < 5.0, z.max()
    with pytest.raises(ValueError, match="reference_policy needs solver='iterative'; got 'lu'"):
        run_nuts(problem, demos, rng_key=jax.random.key(0), reference_policy=policy,
                 solver="lu", **kw)  # fmt: skip
