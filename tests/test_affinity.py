"""The runner's worker processes pin themselves one per core (birl.experiments.affinity)."""

import os
import subprocess
import sys

import pytest

from birl.experiments.affinity import pin_local_dask_worker, pin_to_core

needs_affinity = pytest.mark.skipif(
    not hasattr(os, "sched_getaffinity"), reason="no sched_getaffinity on this platform"
)

_CHILD = """
import os, sys, threading, time
from birl.experiments.affinity import pin_to_core
stop = threading.Event()
t = threading.Thread(target=stop.wait)  # a thread that exists before the pinning
t.start()
cpu = pin_to_core(int(sys.argv[1]))
again = pin_to_core(0)
threads = {int(x): sorted(os.sched_getaffinity(int(x))) for x in os.listdir("/proc/self/task")}
stop.set()
print(cpu, again, sorted(set(map(tuple, threads.values()))))
"""


def _child(index, **env):
    out = subprocess.run([sys.executable, "-c", _CHILD, str(index)], capture_output=True,
                         text=True, check=True, env={**os.environ, **env})  # fmt: skip
    cpu, again, sets = out.stdout.split(maxsplit=2)
    return cpu, again, sets.strip()


@needs_affinity
def test_pin_to_core_pins_every_thread_of_the_process_once():
    cpus = sorted(os.sched_getaffinity(0))
    cpu, again, sets = _child(3)
    if len(cpus) == 1:  # nothing to choose between: left alone
        assert (cpu, again) == ("None", "None")
        return
    want = cpus[3 % len(cpus)]
    assert cpu == again == str(want)  # the second call keeps the first CPU
    assert sets == f"[({want},)]"  # the thread started before the call is pinned too


@needs_affinity
def test_pinning_can_be_turned_off():
    cpu, _, sets = _child(1, BIRL_PIN_WORKERS="0")
    assert cpu == "None"
    assert sets == str([tuple(sorted(os.sched_getaffinity(0)))])


def test_pin_to_core_rejects_a_bad_index():
    with pytest.raises(ValueError, match="index must be an int >= 0; got 'a'"):
        pin_to_core("a")


def test_outside_a_local_worker_nothing_is_pinned(monkeypatch):
    monkeypatch.delenv("BIRL_LOCAL_WORKER", raising=False)
    assert pin_local_dask_worker() is None


def _pinned_cpu():
    from birl.experiments.affinity import pin_local_dask_worker

    pin_local_dask_worker()
    return sorted(os.sched_getaffinity(0))


@needs_affinity
@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2 if hasattr(os, "sched_getaffinity")
                    else True, reason="one CPU")  # fmt: skip
def test_the_runners_local_cluster_workers_take_one_core_each():
    from distributed import wait

    from birl.experiments.tasks import _dask_client

    cpus = sorted(os.sched_getaffinity(0))
    with _dask_client(None, 2) as client:
        workers = sorted(client.scheduler_info()["workers"])
        futs = [client.submit(_pinned_cpu, workers=[w], pure=False) for w in workers]
        wait(futs)
        got = sorted(tuple(f.result()) for f in futs)
    assert got == [(cpus[0],), (cpus[1],)]
    assert sorted(os.sched_getaffinity(0)) == cpus  # this process is not touched


_BLAS_CHILD = """
import os, sys
os.environ.pop("OPENBLAS_NUM_THREADS", None)
import numpy, scipy.linalg  # BLAS libraries loaded before the pinning
from threadpoolctl import threadpool_info
from birl.experiments.affinity import pin_to_core
cpu = pin_to_core(0)
blas = sorted({d["num_threads"] for d in threadpool_info() if d["user_api"] == "blas"})
print(cpu, blas, os.environ["OPENBLAS_NUM_THREADS"])
"""


@needs_affinity
def test_pin_to_core_leaves_one_blas_thread():
    """Pinned to one CPU, the BLAS libraries already loaded get one thread (more, spinning
    on one core, made a 625-state LAPACK solve 35× slower) and those loaded later will."""
    if len(os.sched_getaffinity(0)) == 1:
        pytest.skip("one CPU: pin_to_core leaves the process alone")
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    out = subprocess.run([sys.executable, "-c", _BLAS_CHILD], capture_output=True, text=True,
                         check=True, env=env)  # fmt: skip
    cpu, rest = out.stdout.split(maxsplit=1)
    assert cpu != "None"
    assert rest.split() == ["[1]", "1"]
