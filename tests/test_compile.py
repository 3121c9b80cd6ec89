"""A second PolicyWalk run on a problem of the same shapes compiles nothing."""

import contextlib
import threading

import _chains
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpyro.infer import MCMC

from birl.inference import ExactSolver, PolicyWalk, _compile_ahead
from birl.inference.checkpoint import clear_compiled_cache, run_policywalk
from birl.inference.converge import run_until_converged
from birl.inference.policywalk_core import _is_typed_key
from birl.models import birl_model
from birl.models.gp_prior import GPPrior

BACKEND_COMPILE = "/jax/core/compile/backend_compile_duration"


@contextlib.contextmanager
def compilations(threads: bool = False):
    """The names of the XLA programs compiled inside the block (a list, filled on exit);
    ``threads``: ``(name, compiling thread's name)`` pairs."""
    names = []

    def listen(event, duration, **kwargs):
        if event == BACKEND_COMPILE:
            name = kwargs.get("fun_name", "?")
            names.append((name, threading.current_thread().name) if threads else name)

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        yield names
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)


def _policywalk_mcmc(num_warmup, num_samples, **kw):
    kernel = PolicyWalk(birl_model, solver=ExactSolver(), step_size=0.5)
    return MCMC(kernel, num_warmup=num_warmup, num_samples=num_samples, progress_bar=False, **kw)


def _mcmc(problem, demos, key, **kw):
    mcmc = _policywalk_mcmc(30, 40, num_chains=2, chain_method="sequential")
    mcmc.run(jax.random.key(key), problem, demos, **kw)
    return np.asarray(mcmc.get_samples()["reward"])


def test_second_mcmc_run_compiles_nothing():
    problem, demos = _chains.tabular_instance(seed=0)
    first = _mcmc(problem, demos, 0, alpha=2.0)
    other, other_demos = _chains.tabular_instance(seed=1)  # same shapes, other numbers
    with compilations() as names:
        second = _mcmc(other, other_demos, 1, alpha=2.0)
        again = _mcmc(problem, demos, 0, alpha=2.0)
    assert names == []
    assert not np.array_equal(first, second)
    np.testing.assert_array_equal(first, again)


def test_mcmc_run_of_another_length_compiles_nothing():
    # The record is filled RECORD_ROWS rows per call of one compiled loop, and the init is
    # that of run_policywalk: no run length, warm-up or thinning is a static argument.
    problem, demos = _chains.tabular_instance(seed=0)
    _mcmc(problem, demos, 0, alpha=2.0)
    with compilations() as names:
        for warmup, samples, thinning in [(5, 7, 1), (0, 1500, 1), (11, 90, 3)]:
            mcmc = _policywalk_mcmc(warmup, samples, thinning=thinning)
            mcmc.run(jax.random.key(samples), problem, demos, alpha=2.0)
            assert mcmc.get_samples()["reward"].shape == (samples // thinning, 3)
    # What is left is numpyro's own reshaping of the samples (mcmc.py), one tiny
    # program per new output shape; the chain's programs are not among them.
    assert set(names) <= {"jit(broadcast_in_dim)", "jit(reshape)"}, names


def test_a_record_longer_than_one_call_is_the_same_chain(monkeypatch):
    from birl.inference import policywalk_loop

    problem, demos = _chains.tabular_instance(seed=0)

    def run():
        mcmc = _policywalk_mcmc(13, 50, thinning=2)
        mcmc.run(jax.random.key(7), problem, demos, alpha=2.0, extra_fields=("lp",))
        return mcmc.get_samples()["reward"], mcmc.get_extra_fields()["lp"], mcmc.last_state

    whole = run()
    monkeypatch.setattr(policywalk_loop, "RECORD_ROWS", 4)  # 25 rows: 7 calls
    pieces = run()
    for a, b in zip(jax.tree.leaves(whole), jax.tree.leaves(pieces), strict=True):
        np.testing.assert_array_equal(
            np.asarray(jax.random.key_data(a) if _is_typed_key(a) else a),
            np.asarray(jax.random.key_data(b) if _is_typed_key(b) else b),
        )


def test_mcmc_run_of_another_shape_or_option_compiles_anew():
    problem, demos = _chains.tabular_instance(seed=0)
    _mcmc(problem, demos, 0, alpha=2.0)
    with compilations() as names:
        _mcmc(problem, demos, 0, alpha=3.0)  # a model constant: another program
    assert any("collect" in n for n in names)


def _run(problem, demos, key, **kw):
    kw = {"alpha": 2.0, **kw}
    return run_policywalk(
        birl_model,
        problem,
        demos,
        rng_key=jax.random.key(key),
        num_warmup=30,
        num_samples=40,
        num_chains=2,
        step_size=0.5,
        **kw,
    )


def test_second_run_policywalk_compiles_nothing():
    problem, demos = _chains.tabular_instance(seed=0)
    _run(problem, demos, 0)
    other, other_demos = _chains.tabular_instance(seed=2)
    with compilations() as names:
        run = _run(other, other_demos, 3)
    assert names == []
    assert run.reward.shape == (2, 40, 3)


def test_gp_prior_chains_share_one_compilation():
    # Each trial of a GP sweep has its own features and hyperparameters: data of the chain.
    features = np.array([[0.0], [0.5], [2.0]])
    problem, demos = _chains.tabular_instance(seed=0, features=features)
    gp = GPPrior(lengthscales=1.0, variance=0.3, jitter=0.1)
    _run(problem, demos, 0, prior="gp", gp=gp)
    other, other_demos = _chains.tabular_instance(seed=1, features=features[::-1] * 2.0)
    gp2 = GPPrior(lengthscales=0.7, variance=0.5, jitter=0.2)
    with compilations() as names:
        run = _run(other, other_demos, 1, prior="gp", gp=gp2)
    assert names == []
    # The shared programs run the second prior, not the first: the draws equal those of
    # programs compiled for it alone.
    clear_compiled_cache()
    fresh = _run(other, other_demos, 1, prior="gp", gp=gp2)
    np.testing.assert_array_equal(run.reward, fresh.reward)
    np.testing.assert_array_equal(run.sample_stats["lp"], fresh.sample_stats["lp"])


def test_second_run_until_converged_compiles_nothing():
    problem, demos = _chains.tabular_instance(seed=0)
    kw = dict(num_warmup=50, num_samples=100, max_samples=400, thinning=2, step_size=0.5)
    kw.update(alpha=2.0, warn=False)
    run_until_converged(birl_model, problem, demos, rng_key=jax.random.key(0), **kw)
    with compilations() as names:
        out = run_until_converged(birl_model, problem, demos, rng_key=jax.random.key(1), **kw)
    assert names == []
    assert out.run.reward.shape[0] == 4


def test_policy_iteration_compiles_once_per_shape():
    from birl.models import Problem, policy_iteration

    rng = np.random.default_rng(0)
    problems = [Problem.from_tabular(rng.dirichlet(np.ones(5), (5, 3)), 0.9) for _ in range(2)]
    policy_iteration(problems[0], jnp.arange(5.0))
    with compilations() as names:
        policy_iteration(problems[1], -jnp.arange(5.0))
    assert not any("loop" in n or "while" in n for n in names)


_CACHED_RUN = """
import sys, jax
from birl.compilation_cache import enable_compilation_cache
enable_compilation_cache(sys.argv[1], min_compile_seconds=0)
seen = {"hits": 0, "misses": 0}
def listen(event, **kw):
    for name in seen:
        seen[name] += event == "/jax/compilation_cache/cache_" + name
jax.monitoring.register_event_listener(listen)
sys.path.insert(0, sys.argv[2])
import _chains
from numpyro.infer import MCMC
from birl.inference import ExactSolver, PolicyWalk
from birl.models import birl_model
problem, demos = _chains.tabular_instance(seed=0)
mcmc = MCMC(PolicyWalk(birl_model, solver=ExactSolver(), step_size=0.5), num_warmup=5,
            num_samples=10, progress_bar=False)
mcmc.run(jax.random.key(0), problem, demos, alpha=2.0)
print(seen["hits"], seen["misses"])
"""


def test_compilation_cache_serves_a_new_process(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    cache = tmp_path / "cache"
    here = str(Path(__file__).parent)
    env = {**__import__("os").environ, "JAX_PLATFORMS": "cpu"}

    def run():
        cmd = [sys.executable, "-c", _CACHED_RUN, str(cache), here]
        out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
        assert out.returncode == 0, out.stderr[-2000:]
        return out.stdout

    hits, misses = map(int, run().split())
    assert hits == 0 and misses > 0
    assert any(cache.iterdir())
    hits, misses = map(int, run().split())  # every program read back from the cache
    assert hits > 0 and misses == 0


def test_unrolled_threefry_draws_the_same_bits_without_a_loop():
    from birl.inference._threefry import unrolled_threefry

    def draw(key):
        a, b = jax.random.split(key)
        return jax.random.uniform(a, (3,)), jax.random.randint(b, (), 0, 7)

    key = jax.random.key(11)
    rolled = jax.jit(draw).lower(key).compile()
    with unrolled_threefry() as installed:
        unrolled = jax.jit(lambda k: draw(k)).lower(key).compile()
    assert installed  # this JAX has the lowering registry the module patches
    assert "while(" in rolled.as_text() and "while(" not in unrolled.as_text()
    for x, y in zip(rolled(key), unrolled(key), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # outside the scope, JAX's default (rolled) lowering is back
    assert "while(" in jax.jit(lambda k: draw(k)).lower(key).compile().as_text()


@pytest.mark.parametrize("prior", ["uniform", "gp"])
def test_the_chain_loop_compiles_beside_init_and_draws_the_same(monkeypatch, prior):
    # A first run compiles the chain's loop on the worker thread while the init program
    # compiles on the caller's; the loop's call then compiles nothing, and the draws are
    # those of the two programs compiled one after the other.
    features = np.array([[0.0], [0.5], [2.0]])
    problem, demos = _chains.tabular_instance(seed=4, features=features)
    kw = {"alpha": 2.0}
    if prior == "gp":
        kw.update(prior="gp", gp=GPPrior(lengthscales=1.0, variance=0.3, jitter=0.1))
    runs = {}
    for ahead in (True, False):
        monkeypatch.setattr(_compile_ahead, "ENABLED", ahead)
        for via in ("mcmc", "run_policywalk"):
            clear_compiled_cache()
            with compilations(threads=True) as seen:
                if via == "mcmc":
                    mcmc = _policywalk_mcmc(30, 40)
                    mcmc.run(jax.random.key(7), problem, demos, **kw)
                    runs[ahead, via] = np.asarray(mcmc.get_samples()["reward"])
                else:
                    runs[ahead, via] = _run(problem, demos, 7, **kw).reward
            loops = [thread for name, thread in seen if "_collect_program" in name]
            inits = [thread for name, thread in seen if "_init_program" in name]
            assert len(loops) == 1 and len(inits) == 1, seen
            assert inits[0] == threading.current_thread().name
            assert loops[0].startswith("birl-compile") == ahead, seen
    for via in ("mcmc", "run_policywalk"):
        np.testing.assert_array_equal(runs[True, via], runs[False, via])


def test_a_progress_bar_run_compiles_nothing_ahead():
    problem, demos = _chains.tabular_instance(seed=4)
    clear_compiled_cache()
    kernel = PolicyWalk(birl_model, solver=ExactSolver(), step_size=0.5)
    mcmc = MCMC(kernel, num_warmup=5, num_samples=5, progress_bar=True)
    mcmc.progress_bar = True  # numpyro turns it off when CI or PYTEST_XDIST_WORKER is set
    with compilations(threads=True) as seen:
        mcmc.run(jax.random.key(0), problem, demos, alpha=2.0)
    assert not any(thread.startswith("birl-compile") for _, thread in seen), seen
