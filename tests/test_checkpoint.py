"""Atomic files and resumable PolicyWalk chains (bitwise equal after a SIGKILL and resume)."""

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import jax
import numpy as np
import pytest
from numpyro.infer import MCMC

from birl.inference import ExactSolver, PolicyWalk
from birl.inference.checkpoint import CHECKPOINT_FORMAT, run_policywalk
from birl.models import birl_model
from birl.storage import (
    atomic_write,
    atomic_write_json,
    atomic_write_npz,
    clean_temporary,
    is_temporary,
    read_json,
)

ROOT = Path(__file__).resolve().parents[1]

# The chain of the kill/resume test, built the same way in the test and in its subprocess.
WORLD_SOURCE = """
import jax
from birl.domains import objectworld
world = objectworld.thesis(n=3, num_colour1=1, num_colour2=1, num_trajectories=4, seed=3)
demos = world.demonstrations(jax.random.key(1))
problem = world.problem.replace(features=None)
ARGS = dict(rng_key=jax.random.key(7), num_warmup=60, num_samples=600, num_chains=2,
            thinning=3, step_size=0.25, alpha=3.0)
"""
BLOCK = 40  # draws per checkpoint block (one compiled program for every test here)


def _world():
    scope = {}
    exec(WORLD_SOURCE, scope)
    return scope["problem"], scope["demos"], scope["ARGS"]


# --------------------------------------------------------------------------- storage
def test_atomic_write_replaces_content_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "sub" / "a.json"
    atomic_write_json(target, {"x": 1, "nan": float("nan"), "arr": np.arange(2)})
    assert read_json(target) == {"x": 1, "nan": None, "arr": [0, 1]}
    atomic_write_json(target, {"x": 2})
    assert read_json(target) == {"x": 2}
    assert [p.name for p in target.parent.iterdir()] == ["a.json"]


def test_failed_write_keeps_the_old_file(tmp_path):
    target = tmp_path / "a.txt"
    target.write_text("old")

    def broken(tmp):
        Path(tmp).write_text("half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        atomic_write(target, broken)
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["a.txt"]


def test_temporary_files_are_recognised_and_cleaned(tmp_path):
    (tmp_path / "d").mkdir()
    stray = tmp_path / "d" / ".t0001.json.tmp-abc123"
    stray.write_text("{")
    keep = tmp_path / "d" / "t0001.json"
    keep.write_text("{}")
    assert is_temporary(stray) and not is_temporary(keep)
    assert clean_temporary(tmp_path) == 1
    assert not stray.exists() and keep.exists()


def test_npz_round_trip(tmp_path):
    path = atomic_write_npz(tmp_path / "c.npz", {"a": np.arange(3), "s": np.array("x")})
    with np.load(path) as f:
        np.testing.assert_array_equal(f["a"], np.arange(3))
        assert str(f["s"]) == "x"


# --------------------------------------------------------------------------- chains
def _mcmc_and_run_policywalk(problem, demos, args):
    run = run_policywalk(birl_model, problem, demos, **args)
    mcmc = MCMC(
        PolicyWalk(birl_model, solver=ExactSolver(), step_size=args["step_size"]),
        num_warmup=args["num_warmup"],
        num_samples=args["num_samples"],
        num_chains=args["num_chains"],
        thinning=args["thinning"],
        chain_method="sequential",
        progress_bar=False,
    )
    mcmc.run(args["rng_key"], problem, demos, alpha=args["alpha"])
    return run, mcmc


@pytest.mark.slow
def test_run_policywalk_equals_numpyro_mcmc_in_float64():
    """The same chain as ``MCMC(PolicyWalk, chain_method="sequential")`` with the same key.

    The two are *different compiled programs* (numpyro closes over the demonstrations as
    constants, ``run_policywalk`` takes them as arguments; XLA may fuse and round each its own
    way), so bit equality is demanded in float64 only: there every decision of the chain (an
    MH test ``u < exp(Δlp)``, a staleness test ``advantage > 1e-10``) would have to fall
    within ~1e-15 relative of its threshold to flip, which no draw here comes near. The same
    holds for one chain run in one block or in blocks of 40 draws (two programs again).
    """
    with jax.enable_x64(True):
        problem, demos, args = _world()
        assert problem.transition.dtype == np.float64
        run, mcmc = _mcmc_and_run_policywalk(problem, demos, args)
        np.testing.assert_array_equal(run.reward, mcmc.get_samples(group_by_chain=True)["reward"])
        extra = mcmc.get_extra_fields(group_by_chain=True)
        for name in ("solver_called", "num_solver_calls", "is_accepted"):
            np.testing.assert_array_equal(run.sample_stats[name], extra[name])
        for name in ("accept_prob", "lp"):
            np.testing.assert_allclose(run.sample_stats[name], extra[name], rtol=1e-10, atol=1e-10)
        assert run.reward.shape == (2, 200, problem.num_states)
        blocks = run_policywalk(birl_model, problem, demos, checkpoint_every=BLOCK, **args)
        np.testing.assert_array_equal(run.reward, blocks.reward)
        for name, value in run.sample_stats.items():
            np.testing.assert_array_equal(blocks.sample_stats[name], value)
        np.testing.assert_array_equal(run.num_solver_calls, extra["num_solver_calls"][:, -1])
        assert np.all((run.acceptance_rate > 0) & (run.acceptance_rate <= 1))


@pytest.mark.slow
def test_run_policywalk_agrees_with_numpyro_mcmc_in_float32():
    """In float32 the two programs agree on log densities to rounding only (~1e-6 relative).

    What that guarantees: the recorded rewards agree unless an MH decision ``u < exp(Δlp)``
    falls within rounding of its threshold — probability ~1e-6 per decision, ~1e-3 for these
    1,320 — so the rewards are compared exactly; ``lp`` and ``accept_prob`` to 1e-4. A
    staleness decision compares an advantage with ``tol = 1e-5`` and ties between equally good
    candidates are common in Object-World, so a re-solve flag may flip without changing the
    reward: at most 1% of the recorded flags may differ.
    """
    problem, demos, args = _world()
    run, mcmc = _mcmc_and_run_policywalk(problem, demos, args)
    np.testing.assert_array_equal(run.reward, mcmc.get_samples(group_by_chain=True)["reward"])
    extra = mcmc.get_extra_fields(group_by_chain=True)
    np.testing.assert_array_equal(run.sample_stats["is_accepted"], extra["is_accepted"])
    for name in ("accept_prob", "lp"):
        np.testing.assert_allclose(run.sample_stats[name], extra[name], rtol=1e-4, atol=1e-4)
    flips = np.mean(run.sample_stats["solver_called"] != extra["solver_called"])
    assert flips <= 0.01, flips
    calls = np.abs(run.num_solver_calls - extra["num_solver_calls"][:, -1])
    assert np.all(calls <= 0.01 * run.num_iterations), calls


def test_checkpointed_run_equals_plain_run_and_finished_checkpoint_is_reused(tmp_path):
    problem, demos, args = _world()
    plain = run_policywalk(birl_model, problem, demos, checkpoint_every=BLOCK, **args)
    seen = []
    path = tmp_path / "chain.npz"
    blocks = run_policywalk(
        birl_model,
        problem,
        demos,
        checkpoint=path,
        checkpoint_every=BLOCK,
        callback=lambda done, total: seen.append((done, total)),
        **args,
    )
    np.testing.assert_array_equal(plain.reward, blocks.reward)
    for name, value in plain.sample_stats.items():
        np.testing.assert_array_equal(value, blocks.sample_stats[name])
    total = 2 * (60 + 600)
    assert seen[-1] == (total, total) and len(seen) == 2 * (1 + 5)  # 1 warm-up + 5 draw blocks
    assert blocks.resumed_iterations == 0
    with np.load(path) as f:
        assert str(f["format"]) == CHECKPOINT_FORMAT
    again = run_policywalk(
        birl_model, problem, demos, checkpoint=path, checkpoint_every=BLOCK, **args
    )
    assert again.resumed_iterations == total
    np.testing.assert_array_equal(again.reward, plain.reward)


def test_checkpoint_of_another_run_is_refused(tmp_path):
    problem, demos, args = _world()
    path = tmp_path / "chain.npz"
    small = {**args, "num_samples": 3 * BLOCK, "num_warmup": 0, "checkpoint_every": BLOCK}
    run_policywalk(birl_model, problem, demos, checkpoint=path, **small)
    with pytest.raises(ValueError, match=r"different run \(num_samples: checkpoint 120, now 240"):
        run_policywalk(
            birl_model, problem, demos, checkpoint=path, **{**small, "num_samples": 6 * BLOCK}
        )
    # a checkpoint of an older layout of the chain's state is refused, saying what to do
    with np.load(path) as f:
        old = {k: f[k] for k in f.files}
    old["format"] = np.array("birl.policywalk-checkpoint/2")
    np.savez(path, **old)
    with pytest.raises(ValueError, match=r"another version of birl \(format "
                       r"'birl.policywalk-checkpoint/2'.*delete it to start afresh"):  # fmt: skip
        run_policywalk(birl_model, problem, demos, checkpoint=path, **small)
    path.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="cannot read the checkpoint"):
        run_policywalk(birl_model, problem, demos, checkpoint=path, **small)


def test_bad_chain_arguments_are_rejected():
    problem, demos, args = _world()
    with pytest.raises(ValueError, match=r"num_samples \(10\) must be a multiple of thinning"):
        run_policywalk(birl_model, problem, demos, **{**args, "num_samples": 10})
    with pytest.raises(ValueError, match="num_chains must be an integer >= 1; got 0"):
        run_policywalk(birl_model, problem, demos, **{**args, "num_chains": 0})
    with pytest.raises(TypeError, match="problem must be a birl Problem"):
        run_policywalk(birl_model, "x", demos, **args)
    with pytest.raises(ValueError, match="checkpoint_every must be an integer >= 1"):
        run_policywalk(birl_model, problem, demos, checkpoint_every=0, **args)


def _progress(path):
    """``(chain, warm_done, draws_done)`` of a checkpoint, or None if there is none yet."""
    try:
        with np.load(path) as f:
            return int(f["chain"]), int(f["warm_done"]), int(f["draws_done"])
    except (OSError, ValueError, KeyError):
        return None


def test_sigkilled_chain_resumes_to_the_uninterrupted_draws(tmp_path):
    path = tmp_path / "chain.npz"
    script = WORLD_SOURCE + textwrap.dedent(
        f"""
        import time
        from birl.inference.checkpoint import run_policywalk
        from birl.models import birl_model
        run_policywalk(birl_model, problem, demos, checkpoint={str(path)!r},
                       checkpoint_every={BLOCK}, callback=lambda done, total: time.sleep(0.5),
                       **ARGS)
        """
    )
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=ROOT, env=env)
    try:
        deadline = time.monotonic() + 120
        at_kill = None
        while time.monotonic() < deadline and proc.poll() is None:
            at_kill = _progress(path)
            if at_kill is not None and at_kill[2] >= BLOCK:  # at least one block of draws
                proc.send_signal(signal.SIGKILL)
                break
            time.sleep(0.05)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL, f"the chain was not killed mid-run: {at_kill}"
    chain, _, draws = _progress(path)
    assert (chain, draws) < (1, 200)  # interrupted before the end

    problem, demos, args = _world()
    resumed = run_policywalk(
        birl_model, problem, demos, checkpoint=path, checkpoint_every=BLOCK, **args
    )
    assert 0 < resumed.resumed_iterations < 2 * 660
    plain = run_policywalk(birl_model, problem, demos, checkpoint_every=BLOCK, **args)
    np.testing.assert_array_equal(resumed.reward, plain.reward)
    for name, value in plain.sample_stats.items():
        np.testing.assert_array_equal(resumed.sample_stats[name], value)
    np.testing.assert_array_equal(resumed.num_solver_calls, plain.num_solver_calls)
    assert [p.name for p in tmp_path.iterdir()] == ["chain.npz"]
