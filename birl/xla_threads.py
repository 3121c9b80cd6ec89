"""The size of XLA's CPU runtime thread pool: one thread for one chain stream.

XLA's CPU runtime runs a compiled program's independent kernels on a thread pool of its own,
sized when JAX starts its CPU backend (the first computation of the process): from the
environment variable ``PJRT_NPROC``, else ``NPROC``, else the CPUs the process may run on.
A PolicyWalk step is hundreds of kernels of a few microseconds on arrays that fit one core's
cache, so handing them between threads costs more than it saves. On a 2-core machine, Levine
n = 16 (256 states), one process, the compiled PolicyWalk step ran at 12,400–13,900
proposals/s with one pool thread against 9,500–10,000 with two (a second ``MCMC.run``
8,400–8,900 against 6,800–7,200, the 625-state problem 1,430–1,510 against 1,160–1,340),
with the same compile time: code generation does not use this pool.

One thread is right for a process that runs **one stream of computations at a time**: one
chain at a time (``chain_method="sequential"``, or a single ``MCMC.run``), a worker process of
a sweep. It is wrong for chains run side by side from threads of one process (the default
``chain_method="parallel"`` of :func:`birl.inference.run_until_converged` and
:func:`birl.inference.run_nuts`): their kernels all queue on the one thread. At 256 states two
PolicyWalk chains made 24,700–25,600 proposals/s together with the default pool of two,
against 14,100–17,000 with one thread (one chain alone: 11,100–11,800 against
15,600–17,600), and NUTS went from 49 to 26 iterations/s; so both helpers run their chains
one after the other when the pool has one thread (:func:`xla_cpu_threads`). The package's
own worker processes are pinned to one core each (:mod:`birl.experiments.affinity`), which
sizes their pools at one thread too.

It is process-wide, so the package never calls it on its own: call
:func:`set_xla_cpu_threads` at the top of a notebook or script, before the first JAX
computation, or set ``BIRL_XLA_THREADS`` (or ``PJRT_NPROC``) for the ``birl`` command line.
"""

from __future__ import annotations

import os

__all__ = ["process_cpus", "set_xla_cpu_threads", "xla_cpu_threads"]

#: The environment variables XLA's CPU client reads for its pool size, in its order.
POOL_VARIABLES = ("PJRT_NPROC", "NPROC")


def _from_environment() -> int | None:
    for name in POOL_VARIABLES:
        value = os.environ.get(name)
        if value is not None:
            try:
                return max(int(value.strip()), 0)
            except ValueError:
                continue  # XLA skips a value it cannot parse, and so do we
    return None


def process_cpus() -> int:
    """The CPUs this process may run on: its affinity mask, else ``os.cpu_count()``."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except AttributeError:  # not on Linux
        return max(os.cpu_count() or 1, 1)


def xla_cpu_threads() -> int:
    """The threads of XLA's CPU runtime pool in this process (at least 1).

    ``PJRT_NPROC``, else ``NPROC``, else the CPUs the process may run on (its affinity mask),
    read as XLA reads them; a pool of 0 threads (``PJRT_NPROC=0``, which runs every kernel on
    the calling thread) counts as 1. After the CPU backend has started, a change of the
    environment no longer changes the pool, and this reads what it was started with only if
    the environment was left alone.

    >>> xla_cpu_threads() >= 1
    True
    """
    n = _from_environment()
    return process_cpus() if n is None else max(n, 1)


def _backend_started() -> bool:
    from jax._src import xla_bridge

    return bool(xla_bridge.backends_are_initialized())


def set_xla_cpu_threads(threads: int = 1) -> int:
    """Size XLA's CPU runtime pool at ``threads`` for this process (sets ``PJRT_NPROC``).

    Call it before the process's first JAX computation (importing ``jax`` is fine). Returns
    ``threads``.

    Raises
    ------
    ValueError
        ``threads`` is not an integer ≥ 1.
    RuntimeError
        JAX's backend has already started with another setting: the pool keeps its size
        until the process ends (restart the kernel and call this first).

    >>> import birl
    >>> birl.set_xla_cpu_threads(1)  # doctest: +SKIP
    1

    (Not run by the doctests: it is process-wide; ``tests/test_xla_threads.py`` checks it in
    new processes.)
    """
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise ValueError(f"threads must be an integer >= 1; got {threads!r}")
    if _from_environment() == threads:
        return threads
    if _backend_started():
        raise RuntimeError(
            f"set_xla_cpu_threads({threads}) came after JAX's first computation: XLA's CPU "
            f"pool was sized then (PJRT_NPROC={os.environ.get('PJRT_NPROC')!r}, "
            f"NPROC={os.environ.get('NPROC')!r}) and keeps its size; call it before the first "
            "JAX computation (at the top of the notebook or script)"
        )
    os.environ["PJRT_NPROC"] = str(threads)
    return threads
