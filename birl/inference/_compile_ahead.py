"""Compile a chain's sampling program on a second thread while its init program runs.

The first run of a PolicyWalk chain compiles two programs of
:mod:`birl.inference.policywalk_loop`, the init program and then the chain's loop. XLA
compiles with Python's lock released, so the loop's compilation can run on a worker thread
beside the init program's compilation and execution: the loop is traced and lowered on the
calling thread (NumPyro's effect handlers keep one stack per process, so a model must not
be traced on two threads at once), :func:`submit` hands its XLA compilation to the worker,
and the loop's first call :func:`wait`\\ s for it, then finds it compiled. The programs, and
so the draws, are the ones the calls compile themselves; a compilation that fails on the
worker is dropped (the call then compiles, and raises, as it would have).

``ENABLED = False`` turns it off (``benchmarks/policywalk.py`` measures both ways).
"""

from __future__ import annotations

import sys
import threading
from concurrent.futures import Future, ThreadPoolExecutor

import numpyro.infer.mcmc as _numpyro_mcmc

#: Compile a chain's loop ahead of its first call (beside its init program).
ENABLED = True

_LOCK = threading.Lock()
_PENDING: list[Future] = []
_POOL: list[ThreadPoolExecutor] = []


def submit(job) -> None:
    """Run ``job()`` (a compilation) on the worker thread."""
    with _LOCK:
        if not _POOL:
            _POOL.append(ThreadPoolExecutor(max_workers=1, thread_name_prefix="birl-compile"))
        _PENDING.append(_POOL[0].submit(job))


def wait() -> None:
    """Wait for every submitted compilation to end (an error of one is dropped); a thread
    that calls this while another waits waits too."""
    with _LOCK:
        pending = list(_PENDING)
    for future in pending:
        future.exception()
    with _LOCK:
        _PENDING[:] = [f for f in _PENDING if f not in pending]


def mcmc_record(depth: int = 4):
    """``(collect_fields, remove_sites)`` of the ``numpyro.infer.MCMC`` run whose
    ``_single_chain_mcmc`` called the kernel's ``init`` (within ``depth`` frames) and whose
    chain :func:`birl.inference.policywalk_loop.collect` will run (no progress bar), else
    ``None`` (also when a numpyro release names that method otherwise: nothing is then
    compiled ahead)."""
    frame = sys._getframe(1)
    for _ in range(depth):
        frame = frame.f_back
        if frame is None:
            return None
        code = frame.f_code
        if code.co_name == "_single_chain_mcmc" and code.co_filename == _numpyro_mcmc.__file__:
            names = frame.f_locals
            if getattr(names.get("self"), "progress_bar", True):
                return None
            return tuple(names["collect_fields"]), tuple(names["remove_sites"])
    return None
