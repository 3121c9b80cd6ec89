"""Trial tasks and where they run: in this process, or on a Dask cluster.

:func:`execute_trial` runs one trial and turns an exception into a failure record;
:func:`check_scheduler` checks a scheduler address before a sweep touches its folder; the
sweep itself (:mod:`birl.experiments.runner`) iterates over :func:`_run_tasks`.
"""

from __future__ import annotations

import contextlib
import os
import socket
import time
import traceback
import uuid
from collections.abc import Sequence
from typing import NamedTuple

from birl.experiments.affinity import LOCAL_WORKER_VARIABLE, pin_local_dask_worker
from birl.experiments.domains import get_domain
from birl.experiments.trials import run_trial

__all__ = [
    "DEFAULT_SCHEDULER_TIMEOUT",
    "WORKER_ENVIRONMENT",
    "SchedulerUnreachable",
    "TrialTask",
    "check_scheduler",
    "execute_trial",
]

WORKER_ENVIRONMENT = {
    "OPENBLAS_NUM_THREADS": "1",
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1",
    "MPLBACKEND": "Agg",
}


DEFAULT_SCHEDULER_TIMEOUT = 5.0
"""Seconds to wait for a Dask scheduler given by address before giving up."""


class SchedulerUnreachable(ConnectionError):
    """The Dask scheduler address cannot be read or does not answer in time.

    The ``birl`` command ends with a one-line error and exit status :attr:`exit_status` on it.
    """

    exit_status = 2


# --------------------------------------------------------------------------- tasks
class TrialTask(NamedTuple):
    """What a worker needs to run one trial."""

    domain: str
    setting: int
    trial: int
    method: str | tuple[str, ...]
    """One method; in a grouped domain (a driving fold) the tuple of the trial's methods,
    all scored by one fit."""
    root_seed: int
    config: object

    @property
    def label(self) -> str:
        """The method, or the methods joined by ``+``."""
        return self.method if isinstance(self.method, str) else "+".join(self.method)


def execute_trial(task: TrialTask) -> dict:
    """Run one trial on a worker; exceptions come back as a failure record, not a raise.

    ``cpu_time`` is the worker's CPU seconds for the whole trial (world, fit, metrics): on a
    shared machine it is what the trial would take alone, where the wall time is not.
    A grouped task (a driving fold) returns ``outcomes``, one per method, sharing the fold's
    ``cpu_time``.
    """
    pin_local_dask_worker()  # one core per local worker, before its first JAX computation
    start = time.process_time()
    try:
        if isinstance(task.method, tuple):  # a grouped domain: every method of the trial
            outcomes = get_domain(task.domain).run(
                task.setting, task.trial, task.method, task.root_seed, task.config
            )
        else:
            outcome = run_trial(
                task.setting,
                task.trial,
                task.method,
                task.root_seed,
                domain=task.domain,
                config=task.config,
            )
    except Exception as err:
        return {
            "status": "failed",
            "error": f"{type(err).__name__}: {err}",
            "traceback": traceback.format_exc(),
        }
    if isinstance(task.method, tuple):
        return {"status": "ok", "outcomes": list(outcomes), "cpu_time": time.process_time() - start}
    return {"status": "ok", "outcome": outcome, "cpu_time": time.process_time() - start}


def check_scheduler(address: str, timeout: float = DEFAULT_SCHEDULER_TIMEOUT) -> None:
    """Check that a Dask scheduler address can be read and accepts a connection.

    A TCP address is tried with a socket connection, then asked for the server's identity,
    each within ``timeout`` seconds; other transports (TLS, ``inproc``, ...) are left to
    :class:`distributed.Client`.

    Raises
    ------
    SchedulerUnreachable
        The address cannot be read, or nothing accepts a connection there in time.
    """
    from distributed.comm.addressing import parse_address, parse_host_port

    if not isinstance(address, str) or not address.strip():
        raise SchedulerUnreachable(
            f"the scheduler address must be a non-empty string like 'tcp://host:8786'; "
            f"got {address!r}"
        )
    try:
        scheme, location = parse_address(address)
        if scheme != "tcp":
            return
        host, port = parse_host_port(location)
    except (ValueError, TypeError) as err:
        raise SchedulerUnreachable(
            f"cannot read the scheduler address {address!r} ({err}); expected e.g. "
            "'tcp://host:8786'"
        ) from None
    try:
        with socket.create_connection((host, int(port)), timeout=timeout):
            pass
    except TimeoutError:
        raise SchedulerUnreachable(
            f"no Dask scheduler answered at {address!r} within {timeout:g} s "
            "(--scheduler-timeout); is it running, and is the address right?"
        ) from None
    except OSError as err:
        reason = err.strerror or type(err).__name__
        raise SchedulerUnreachable(
            f"cannot reach a Dask scheduler at {address!r}: {reason}; is it running, and is "
            "the address right?"
        ) from None
    reply = _scheduler_identity(address, timeout)
    if not isinstance(reply, dict) or reply.get("type") != "Scheduler":
        raise SchedulerUnreachable(
            f"{address!r} answers, but not as a Dask scheduler (its identity: {reply!r:.200})"
        )


def _scheduler_identity(address: str, timeout: float):
    """The ``identity`` reply of the Dask server at ``address``, within ``timeout`` seconds.

    :class:`distributed.Client` can wait forever on a peer that accepts the connection and
    never answers; this asks in a thread of its own and gives up after ``timeout``.
    """
    import asyncio
    import threading

    from distributed.comm import connect

    outcome: dict = {}

    async def ask():
        comm = await connect(address, timeout=timeout)
        try:
            await comm.write({"op": "identity"})
            return await comm.read()
        finally:
            comm.abort()

    def run():
        try:
            outcome["reply"] = asyncio.run(asyncio.wait_for(ask(), timeout))
        except BaseException as err:  # kept for the caller
            outcome["error"] = err

    thread = threading.Thread(target=run, name="birl-scheduler-probe", daemon=True)
    thread.start()
    thread.join(timeout + 2.0)
    err = outcome.get("error")
    if thread.is_alive() or isinstance(err, TimeoutError | asyncio.TimeoutError):
        raise SchedulerUnreachable(
            f"no Dask scheduler answered at {address!r} within {timeout:g} s "
            "(--scheduler-timeout); is it running, and is the address right?"
        )
    if "reply" not in outcome:
        raise SchedulerUnreachable(
            f"the server at {address!r} does not answer as a Dask scheduler "
            f"({type(err).__name__}: {err}); is the address right?"
        )
    return outcome["reply"]


def _check_timeout(timeout) -> float:
    try:
        value = float(timeout)
    except (TypeError, ValueError):
        value = float("nan")
    if isinstance(timeout, bool) or not (0 < value < float("inf")):
        raise ValueError(f"scheduler_timeout must be a number of seconds > 0; got {timeout!r}")
    return value


@contextlib.contextmanager
def _dask_client(scheduler, workers: int, timeout: float = DEFAULT_SCHEDULER_TIMEOUT):
    import logging

    import dask
    from distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            client = Client(scheduler, timeout=timeout)
        except Exception as err:  # refused, timed out, or not a scheduler at all
            raise SchedulerUnreachable(
                f"cannot connect to the Dask scheduler at {scheduler!r} within {timeout:g} s "
                f"({type(err).__name__}: {err})"
            ) from err
        with client:
            yield client
        return
    env = dict(dask.config.get("distributed.nanny.pre-spawn-environ", {}) or {})
    env.update(WORKER_ENVIRONMENT)
    env[LOCAL_WORKER_VARIABLE] = "1"  # these workers pin themselves, one core each
    if "XLA_FLAGS" in os.environ:
        env["XLA_FLAGS"] = f"{os.environ['XLA_FLAGS']} {WORKER_ENVIRONMENT['XLA_FLAGS']}"
    if "JAX_PLATFORMS" in os.environ:
        env["JAX_PLATFORMS"] = os.environ["JAX_PLATFORMS"]
    saved = {k: os.environ.get(k) for k in env}
    try:
        with dask.config.set({"distributed.nanny.pre-spawn-environ": env}):
            cluster = LocalCluster(
                n_workers=workers,
                threads_per_worker=1,
                processes=True,
                dashboard_address=None,
                silence_logs=logging.ERROR,
            )
    finally:  # the nanny sets the workers' variables in this process too: undo that
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    with cluster, Client(cluster) as client:
        yield client


def _run_tasks(
    tasks: Sequence[TrialTask], scheduler, workers: int, timeout: float = DEFAULT_SCHEDULER_TIMEOUT
):
    """Yield ``(task, payload)`` as trials finish (in-process when ``workers == 0``)."""
    if not tasks:
        return
    if scheduler is None and workers == 0:
        for task in tasks:
            yield task, execute_trial(task)
        return
    from distributed import as_completed

    token = uuid.uuid4().hex[:8]
    with _dask_client(scheduler, workers, timeout) as client:
        futures = {}
        for task in tasks:
            key = f"birl-trial-{task.label}-s{task.setting}-t{task.trial}-{token}"
            futures[client.submit(execute_trial, task, key=key, pure=False)] = task
        try:
            for fut in as_completed(futures):
                task = futures[fut]
                try:
                    payload = fut.result()
                except Exception as err:  # the worker died, or the result did not arrive
                    payload = {
                        "status": "failed",
                        "error": f"{type(err).__name__}: {err}",
                        "traceback": "".join(traceback.format_exception(err)),
                    }
                fut.release()
                yield task, payload
        finally:
            client.cancel(list(futures))
