"""One core per worker process: the experiment runner's workers pinned to distinct CPUs.

XLA's CPU runtime runs a compiled program as a graph of small kernels ("thunks") and hands
the independent ones to a thread pool sized from the CPUs the process may use when JAX
starts. A PolicyWalk step is hundreds of such kernels of a few microseconds each on arrays
that fit in one core's cache, so the hand-offs cost more than they save: on this 2-core
machine (Levine n = 16, 256 states, the compiled step) one process pinned to one core made
12,800–15,100 proposals/s against 9,700–10,800 unpinned, and two worker processes side by
side (as ``--workers 2`` runs them) 15,800–16,500 each pinned against 7,800–8,000 unpinned;
compilation, which uses the same pool, took 5.2–5.6 s pinned against 6.7 s unpinned when two
processes compete (alone, unpinned compiles faster: 4.1–4.6 s against 6.0–7.3 s).

So the worker processes the package starts itself — the Dask ``LocalCluster`` of
``birl experiment`` (:mod:`birl.experiments.tasks`) and the car-following cross-validation's
process pool — each pin themselves to one CPU before their first trial. A user's own process
and a Dask cluster given by address are never touched. ``BIRL_PIN_WORKERS=0`` turns it off.
"""

from __future__ import annotations

import os

__all__ = [
    "BLAS_VARIABLES",
    "LOCAL_WORKER_VARIABLE",
    "PIN_VARIABLE",
    "pin_local_dask_worker",
    "pin_next_core",
    "pin_to_core",
    "pinning_enabled",
]

BLAS_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
"""Thread counts :func:`pin_to_core` sets to 1 (BLAS libraries read them when they load)."""

PIN_VARIABLE = "BIRL_PIN_WORKERS"
"""Environment variable: ``0`` (or ``false``/``no``/``off``) keeps the workers unpinned."""

LOCAL_WORKER_VARIABLE = "BIRL_LOCAL_WORKER"
"""Set (to 1) in the workers of a ``LocalCluster`` the package starts; read by
:func:`pin_local_dask_worker`."""

_pinned: int | None = None


def pinning_enabled() -> bool:
    """Whether :data:`PIN_VARIABLE` allows pinning (it does unless set to 0/false/no/off)."""
    return os.environ.get(PIN_VARIABLE, "1").strip().lower() not in ("0", "false", "no", "off")


def pin_to_core(index: int) -> int | None:
    """Pin every thread of this process to one CPU: the ``index``-th (modulo their number)
    of the CPUs it may run on. Returns the CPU, or ``None`` when nothing was done (pinning
    turned off, one CPU only, or no ``sched_setaffinity`` on this platform).

    Call it before the process's first JAX computation, so that XLA sizes its thread pool
    for one CPU; threads started later inherit the affinity. BLAS and LAPACK get one thread
    too (:data:`BLAS_VARIABLES` and ``threadpoolctl``): more threads than CPUs make OpenBLAS
    35× slower on a 625-state solve. A second call does nothing and returns the CPU of the
    first.

    >>> pin_to_core(-1)
    Traceback (most recent call last):
    ...
    ValueError: index must be an int >= 0; got -1
    """
    global _pinned
    if isinstance(index, bool) or not isinstance(index, int) or index < 0:
        raise ValueError(f"index must be an int >= 0; got {index!r}")
    if _pinned is not None:
        return _pinned
    if not pinning_enabled() or not hasattr(os, "sched_setaffinity"):
        return None
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) <= 1:
        return None
    cpu = cpus[index % len(cpus)]
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        tids = [0]
    for tid in tids:
        try:
            os.sched_setaffinity(tid, {cpu})
        except OSError:  # a thread that ended meanwhile
            continue
    _one_blas_thread()
    _pinned = cpu
    return cpu


def _one_blas_thread():
    """One BLAS/LAPACK thread, for the libraries loaded now and those loaded later.

    OpenBLAS sizes its pool from the machine's CPUs when it loads, not from the affinity,
    and its threads spin while they wait: pinned to one core with two of them, a 625 × 625
    ``jnp.linalg.solve`` (LAPACK, as in policy iteration) took 177 ms against 5.1 ms with
    one thread, on this 2-core machine. The environment variables cover libraries not yet
    loaded; ``threadpoolctl`` those already loaded (numpy's and scipy's OpenBLAS)."""
    for var in BLAS_VARIABLES:
        os.environ[var] = "1"
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # an optional speed-up only
        return
    threadpool_limits(limits=1, user_api="blas")


def pin_local_dask_worker() -> int | None:
    """In a worker of a ``LocalCluster`` the package started (:data:`LOCAL_WORKER_VARIABLE`
    set), :func:`pin_to_core` by the worker's number; elsewhere nothing. Returns the CPU."""
    if os.environ.get(LOCAL_WORKER_VARIABLE) != "1":
        return None
    try:
        from distributed import get_worker

        name = get_worker().name
    except Exception:  # not running on a Dask worker
        return None
    index = name if isinstance(name, int) and name >= 0 else os.getpid()
    return pin_to_core(index)


def pin_next_core(counter) -> int | None:
    """A pool worker's initializer: :func:`pin_to_core` by the next value of ``counter`` (a
    ``multiprocessing`` ``Value("i")`` shared by the pool's workers). Returns the CPU."""
    with counter.get_lock():
        index = counter.value
        counter.value += 1
    return pin_to_core(index)
