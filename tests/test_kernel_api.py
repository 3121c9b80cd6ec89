"""The BlackJAX-shaped kernel API: ``build_policywalk -> (init_fn, step_fn)``, the stateless
NumPyro wrapper over it, ``KernelState``, and the generic convergence-driven MCMC helper."""

import copy

import jax
import numpy as np
import pytest
from numpyro.infer import MCMC

from birl.inference import (
    ExactSolver,
    KernelState,
    PolicyWalk,
    PolicyWalkInfo,
    PolicyWalkState,
    build_policywalk,
)
from birl.inference.converge import run_mcmc_until_converged
from birl.models import Demonstrations, Problem, birl_model


def _problem():
    T = np.zeros((3, 2, 3))
    T[:, 0, 0] = 1.0
    T[:, 1, 2] = 1.0
    T[1, :, :] = 0.0
    T[1, 0, 0] = T[1, 1, 2] = 1.0
    return Problem.from_tabular(T, gamma=0.9)


DEMOS = Demonstrations(states=np.array([0, 1, 2, 1]), actions=np.array([1, 1, 1, 0]))


def test_init_and_step_are_pure_and_separate_the_key_and_info():
    problem = _problem()
    init_fn, step_fn = build_policywalk(
        birl_model, (problem, DEMOS), {"alpha": 2.0}, solver=ExactSolver(), step_size=0.25
    )
    a = init_fn(jax.random.key(3), num_warmup=5)
    b = init_fn(jax.random.key(3), num_warmup=5)
    assert isinstance(a, PolicyWalkState)
    assert "rng_key" not in a._fields and "info" not in a._fields
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)
    step = jax.jit(step_fn)
    s1, i1 = step(jax.random.key(4), a)
    s2, i2 = step(jax.random.key(4), a)
    assert isinstance(i1, PolicyWalkInfo) and int(s1.i) == 1
    for x, y in zip(jax.tree.leaves((s1, i1)), jax.tree.leaves((s2, i2))):
        np.testing.assert_array_equal(x, y)
    # the state it was given is unchanged (a new state is returned)
    assert int(a.i) == 0
    # the info names the proposal: which state moved, by how much
    fixed = build_policywalk(
        birl_model, (problem, DEMOS), {"alpha": 2.0}, solver=ExactSolver(), step_size=0.25,
        adapt_step_size=False, redraw_prob=0.0, shift_move=False,
    )  # fmt: skip
    st = fixed.init(jax.random.key(3))
    for k in range(20):
        new, info = jax.jit(fixed.step)(jax.random.key(k), st)
        j, rho = int(info.proposal_state), float(info.proposal_move)
        assert 0 <= j < 3 and rho in (-0.25, 0.0, 0.25)
        moved = np.asarray(new.z["reward"]) - np.asarray(st.z["reward"])
        expected = np.zeros(3)
        expected[j] = rho if bool(info.is_accepted) else 0.0
        np.testing.assert_allclose(moved, expected, atol=1e-6)
        st = new


def test_the_numpyro_wrapper_is_a_loop_of_step_fn():
    """MCMC(PolicyWalk) draws are step_fn's, with the key split as documented."""
    problem = _problem()
    kernel = PolicyWalk(birl_model, solver=ExactSolver(), step_size=0.25)
    before = copy.copy(vars(kernel))
    mcmc = MCMC(kernel, num_warmup=20, num_samples=30, progress_bar=True)
    mcmc.run(jax.random.key(9), problem, DEMOS, alpha=2.0)
    assert vars(kernel) == before  # init and sample mutate nothing
    init_fn, step_fn = kernel.build((problem, DEMOS), {"alpha": 2.0})
    state = init_fn(jax.random.key(9), num_warmup=20)
    key = jax.random.split(jax.random.key(9), 5)[4]
    draws = []
    step = jax.jit(step_fn)
    for _ in range(50):
        key, k = jax.random.split(key)
        state, _ = step(k, state)
        draws.append(np.asarray(state.z["reward"]))
    np.testing.assert_array_equal(np.stack(draws[20:]), np.asarray(mcmc.get_samples()["reward"]))
    last = mcmc.last_state
    assert isinstance(last, KernelState) and isinstance(last.state, PolicyWalkState)
    # numpyro reads the sample and the extra fields through the envelope
    assert last.z is last.state.z and last.accept_prob is last.info.accept_prob
    with pytest.raises(AttributeError, match="KernelState \\(of PolicyWalkState\\) has no"):
        _ = last.no_such_field


def test_run_mcmc_until_converged_one_round_is_one_mcmc_run():
    problem = _problem()
    kernel = PolicyWalk(birl_model, solver=ExactSolver(), step_size=0.25)
    out = run_mcmc_until_converged(
        kernel, problem, DEMOS, rng_key=jax.random.key(1), num_warmup=50, num_samples=200,
        max_samples=200, num_chains=2, warn=False, alpha=2.0,
    )  # fmt: skip
    mcmc = MCMC(kernel, num_warmup=50, num_samples=200, num_chains=2, chain_method="sequential",
                progress_bar=False)  # fmt: skip
    mcmc.run(jax.random.key(1), problem, DEMOS, alpha=2.0)
    np.testing.assert_array_equal(
        out.run.reward, np.asarray(mcmc.get_samples(group_by_chain=True)["reward"])
    )
    assert out.num_samples == 200 and len(out.history) == 1


def test_run_mcmc_until_converged_extends_until_mixed():
    problem = _problem()
    kernel = PolicyWalk(birl_model, solver=ExactSolver(), step_size=0.25)
    out = run_mcmc_until_converged(
        kernel, problem, DEMOS, rng_key=jax.random.key(2), num_warmup=200, num_samples=250,
        max_samples=16_000, num_chains=4, ess_min=300, alpha=2.0,
    )  # fmt: skip
    assert out.converged, out.history
    assert out.summary.rhat_max <= 1.05 and out.summary.ess_bulk_min >= 300
    assert out.run.reward.shape[:2] == (4, out.num_samples)
    sizes = [h[0] for h in out.history]
    assert sizes[0] == 250 and all(b == 2 * a for a, b in zip(sizes, sizes[1:]))
    with pytest.warns(UserWarning, match="not a converged posterior"):
        capped = run_mcmc_until_converged(
            kernel, problem, DEMOS, rng_key=jax.random.key(2), num_warmup=10, num_samples=20,
            max_samples=40, num_chains=2, ess_min=10_000, alpha=2.0,
        )  # fmt: skip
    assert capped.stopped_by == "cap" and capped.num_samples == 40


def test_build_nuts_is_the_kernel_of_run_nuts():
    from birl.inference import NUTSInfo, build_nuts, run_nuts

    problem = _problem()
    run = run_nuts(problem, DEMOS, rng_key=jax.random.key(5), num_warmup=30, num_samples=10,
                   num_chains=1, alpha=2.0)  # fmt: skip
    init, step, constrain = build_nuts(problem, DEMOS, num_warmup=30, alpha=2.0)
    state = init(jax.random.split(jax.random.key(5), 1)[0])
    step = jax.jit(step)
    draws = []
    for i in range(40):
        state, info = step(state.rng_key, state)  # each step with the state's own key
        if i >= 30:
            draws.append(np.asarray(constrain(state)["reward"]))
    assert isinstance(info, NUTSInfo)
    np.testing.assert_allclose(np.stack(draws), run.reward[0], rtol=1e-4, atol=1e-5)
    # a pure step: the same key and state give the same transition
    a, _ = step(jax.random.key(1), state)
    b, _ = step(jax.random.key(1), state)
    np.testing.assert_array_equal(a.z["reward"], b.z["reward"])
