"""The Laplace approximation as NUTS's mass matrix and starts (birl.inference.laplace)."""

import jax
import jax.numpy as jnp
import numpy as np
import numpyro.distributions as dist
import pytest
from test_nuts import _check_against_grid, _grid_posterior, _held_out_mdp

from birl.inference import differentiable_q, run_nuts, run_nuts_until_converged
from birl.inference.laplace import laplace_approximation, laplace_start
from birl.models import Demonstrations, log_likelihood, optimal_q


@pytest.fixture
def x64():
    with jax.enable_x64(True):
        yield


DEMOS = Demonstrations(states=np.array([0, 1, 2, 2]), actions=np.array([1, 1, 0, 0]))


def _negative_log_posterior(problem, demos, sigma, alpha):
    """The potential through the implicit derivative of ``Q*`` (what NUTS differentiates)."""

    def f(r):
        q = differentiable_q(problem, r)
        prior = -0.5 * jnp.sum(r**2) / sigma**2
        return -(prior + log_likelihood(problem, demos, q, alpha=alpha))

    return f


def test_laplace_mode_and_hessian_are_the_posteriors(x64):
    """At the mode the gradient vanishes, the policy held is the optimal one there, and
    ``H = covariance⁻¹`` equals central differences of the gradient of the exact potential
    (the step, 1e-5, stays inside the policy's region, where that potential is smooth)."""
    problem = _held_out_mdp()
    lap = laplace_approximation(problem, DEMOS, prior="gaussian", sigma=0.5, alpha=3.0)
    f = _negative_log_posterior(problem, DEMOS, 0.5, 3.0)
    grad = jax.jit(jax.grad(f))
    mode = jnp.asarray(lap.mode)
    assert np.max(np.abs(np.asarray(grad(mode)))) < 1e-4
    assert lap.policy.tolist() == np.argmax(optimal_q(problem, mode), axis=1).tolist()
    h, eye = 1e-5, np.eye(3)
    fd = np.stack([(grad(mode + h * e) - grad(mode - h * e)) / (2 * h) for e in eye])
    np.testing.assert_allclose(np.linalg.inv(lap.covariance), 0.5 * (fd + fd.T), rtol=1e-5,
                               atol=1e-6)  # fmt: skip
    # prior precision 1/σ² = 4 plus a positive semi-definite Boltzmann curvature
    assert lap.floored == 0 and lap.eigenvalues[0] >= 4.0 - 1e-9
    normaliser = -1.5 * np.log(2 * np.pi * 0.5**2)  # of the N(0, 0.5² I) prior
    assert lap.log_posterior == pytest.approx(normaliser - float(f(mode)), rel=1e-9)
    starts = laplace_start(lap, 4, seed=1)
    assert starts.shape == (4, 3)
    np.testing.assert_array_equal(starts, laplace_start(lap, 4, seed=1))


def test_laplace_errors_name_what_was_received():
    problem = _held_out_mdp()
    with pytest.raises(ValueError, match=r"support is all of R\^S.*got prior='uniform'"):
        laplace_approximation(problem, DEMOS, prior="uniform")
    with pytest.raises(ValueError, match="fixed alpha"):
        laplace_approximation(problem, DEMOS, prior="gaussian", alpha=dist.LogNormal(0.0, 1.0))
    with pytest.raises(ValueError, match="max_iter must be a positive integer; got 0"):
        laplace_approximation(problem, DEMOS, prior="gaussian", max_iter=0)


def test_run_nuts_with_a_fixed_mass_and_given_starts():
    """The given mass stays fixed through warm-up and continuation, the chains are the same
    run in parallel or in sequence, continuing is one longer run, and bad input is refused."""
    import birl.inference.nuts as nuts_mod

    problem = _held_out_mdp()
    mass = np.array([[0.5, 0.1, 0.0], [0.1, 0.4, 0.0], [0.0, 0.0, 0.3]])
    starts = np.array([[0.5, -0.5, 0.2], [-0.5, 0.5, -0.2]])
    kw = dict(rng_key=jax.random.key(4), num_warmup=40, num_chains=2, prior="gaussian",
              sigma=0.5, alpha=3.0, init_params=starts, inverse_mass_matrix=mass)  # fmt: skip
    whole = run_nuts(problem, DEMOS, num_samples=30, chain_method="sequential", **kw)
    np.testing.assert_allclose(whole.inverse_mass_matrix, np.stack([mass, mass]), rtol=1e-6)
    first = run_nuts(problem, DEMOS, num_samples=20, chain_method="sequential", **kw)
    rest = run_nuts(problem, DEMOS, num_samples=10, chain_method="sequential",
                    continue_from=first, **kw)  # fmt: skip
    np.testing.assert_array_equal(np.concatenate([first.reward, rest.reward], 1), whole.reward)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(nuts_mod, "available_cores", lambda: 2)
        par = run_nuts(problem, DEMOS, num_samples=30, chain_method="parallel", **kw)
    np.testing.assert_array_equal(par.reward, whole.reward)
    other = run_nuts(problem, DEMOS, num_samples=30, chain_method="sequential",
                     **dict(kw, init_params=-starts))  # fmt: skip
    assert not np.array_equal(other.reward, whole.reward)
    bad = dict(kw, init_params=starts[:1])
    with pytest.raises(ValueError, match=r"init_params must have shape \(num_chains, S\) = "
                                         r"\(2, 3\); got \(1, 3\)"):  # fmt: skip
        run_nuts(problem, DEMOS, num_samples=5, **bad)
    with pytest.raises(ValueError, match="positive definite"):
        run_nuts(problem, DEMOS, num_samples=5, **dict(kw, inverse_mass_matrix=-mass))
    with pytest.raises(ValueError, match=r"shape \(S,\) or \(S, S\) with S = 3; got \(2, 2\)"):
        run_nuts(problem, DEMOS, num_samples=5, **dict(kw, inverse_mass_matrix=np.eye(2)))
    with pytest.raises(ValueError, match="hyperprior on alpha"):
        run_nuts(problem, DEMOS, num_samples=5, **dict(kw, alpha=dist.LogNormal(0.0, 1.0)))


@pytest.mark.slow
def test_laplace_whitened_nuts_matches_grid_posterior():
    """The Laplace mass and starts leave the target alone: NUTS with them matches the
    grid-integrated posterior (Gaussian prior, the held-out 3-state MDP), within the Monte
    Carlo tolerances of the unwhitened test."""
    problem = _held_out_mdp()
    kw = dict(prior="gaussian", sigma=0.5, alpha=3.0)
    h = 5.0 / 60
    axis = -2.5 + h * (np.arange(60) + 0.5)
    mean, sd = _grid_posterior(problem, DEMOS, [axis] * 3, **kw)
    lap = laplace_approximation(problem, DEMOS, **kw)
    out = run_nuts_until_converged(
        problem, DEMOS, rng_key=jax.random.key(1), num_warmup=300, num_samples=1500,
        max_samples=1500, rhat_max=1.02, warn=False, init_params=laplace_start(lap, 4),
        inverse_mass_matrix=lap.covariance, **kw,
    )  # fmt: skip
    _check_against_grid(out.run, mean, sd)


def test_driving_config_needs_the_gp_prior_for_the_laplace_mass():
    from birl.experiments.driving import DrivingBIRLConfig

    with pytest.raises(ValueError, match="nuts_mass='laplace' needs prior='gp'.*'uniform'"):
        DrivingBIRLConfig(sampler="nuts", nuts_mass="laplace", prior="uniform")
    with pytest.raises(ValueError, match="nuts_mass must be 'adapted' or 'laplace'; got 'x'"):
        DrivingBIRLConfig(nuts_mass="x")
    assert DrivingBIRLConfig(sampler="nuts", prior="gp", nuts_mass="laplace").nuts_mass == "laplace"
