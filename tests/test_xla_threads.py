"""XLA's CPU pool size: read as XLA reads it, set before the backend starts, refused after."""

import os
import subprocess
import sys
import textwrap

import pytest

from birl import xla_threads
from birl.inference import nuts as nuts_mod


@pytest.fixture
def clean_env(monkeypatch):
    for name in (*xla_threads.POOL_VARIABLES, "BIRL_XLA_THREADS"):
        monkeypatch.delenv(name, raising=False)
    return monkeypatch


def test_pool_size_is_read_in_xla_order(clean_env):
    cpus = len(os.sched_getaffinity(0))
    assert xla_threads.xla_cpu_threads() == cpus
    clean_env.setenv("NPROC", "3")
    assert xla_threads.xla_cpu_threads() == 3
    clean_env.setenv("PJRT_NPROC", "2")  # PJRT_NPROC before NPROC
    assert xla_threads.xla_cpu_threads() == 2
    clean_env.setenv("PJRT_NPROC", "two")  # unparseable: skipped, as XLA skips it
    assert xla_threads.xla_cpu_threads() == 3
    clean_env.setenv("PJRT_NPROC", "0")  # runs kernels on the calling thread: one thread
    assert xla_threads.xla_cpu_threads() == 1


def test_parallel_nuts_chains_never_outnumber_the_pool_threads(clean_env):
    clean_env.setenv("PJRT_NPROC", "1")
    assert nuts_mod.available_cores() == 1
    clean_env.setenv("PJRT_NPROC", "64")
    assert nuts_mod.available_cores() == len(os.sched_getaffinity(0))


@pytest.mark.parametrize("bad", [0, -1, 1.5, True, "1"])
def test_bad_thread_counts_are_refused(bad):
    with pytest.raises(ValueError, match="integer >= 1"):
        xla_threads.set_xla_cpu_threads(bad)


def test_too_late_after_the_first_computation(clean_env):
    import jax.numpy as jnp

    jnp.ones(2).block_until_ready()  # this process's backend has started
    with pytest.raises(RuntimeError, match="before the first JAX computation"):
        xla_threads.set_xla_cpu_threads(5)
    assert "PJRT_NPROC" not in os.environ
    clean_env.setenv("PJRT_NPROC", "5")
    assert xla_threads.set_xla_cpu_threads(5) == 5  # what it already is: fine


def _threads_after_a_computation(call: str) -> int:
    code = textwrap.dedent(f"""
        import os
        import birl
        {call}
        import jax, jax.numpy as jnp
        jax.jit(lambda x: x + 1)(jnp.ones(3)).block_until_ready()
        print(len(os.listdir("/proc/self/task")))
    """)
    env = {k: v for k, v in os.environ.items() if k not in xla_threads.POOL_VARIABLES}
    env["JAX_PLATFORMS"] = "cpu"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                         text=True, timeout=120, check=True)  # fmt: skip
    return int(out.stdout.split()[-1])


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="counts threads in /proc")
def test_the_pool_really_has_the_threads_asked_for():
    # XLA's CPU client starts its pools with the size it read: two pools of n threads.
    one = _threads_after_a_computation("birl.set_xla_cpu_threads(1)")
    four = _threads_after_a_computation("birl.set_xla_cpu_threads(4)")
    assert four - one == 2 * 3


def test_cli_refuses_a_bad_thread_variable(tmp_path):
    env = dict(os.environ, BIRL_XLA_THREADS="two", JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-m", "birl", "report", str(tmp_path / "none")],
                         env=env, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert out.returncode == 2
    assert "BIRL_XLA_THREADS must be an integer >= 1" in out.stderr
    assert "'two'" in out.stderr
