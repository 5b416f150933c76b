"""The dask cluster a sweep runs on: an embedded LocalCluster (one single-threaded worker process per
core, its dashboard where asked) or an existing scheduler (``tcp://host:8786``, e.g. one dask-jobqueue
started), reached within :data:`CONNECT_TIMEOUT_S` or refused in one line (:class:`ClusterError`).

The local workers ignore SIGINT from their start: a Ctrl-C on the terminal reaches the whole process
group, and the sweep, not each worker (with a traceback each), answers it. They are forked from a
multiprocessing forkserver started with SIGINT ignored, whose children (restarted workers too) inherit
that; the sweep meanwhile notes a Ctrl-C (:func:`held_interrupts`) and stops where it is safe."""

from __future__ import annotations

import logging
import multiprocessing.forkserver
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from importlib.util import find_spec

import dask
from distributed import Client, LocalCluster
from distributed.utils import get_mp_context

CONNECT_TIMEOUT_S = 5.0
_START_METHOD = {"distributed.worker.multiprocessing-method": "forkserver"}
# dask's own port, on loopback only (":8787" would serve every interface); a port in use gets another (dask says which)
DEFAULT_DASHBOARD = "127.0.0.1:8787"


class ClusterError(Exception):
    """No cluster to run on: a scheduler that does not answer, no workers within the wait, no dashboard."""


def dashboard_available() -> bool:
    """The dashboard is served with bokeh (a dependency of mamba-hil; dask itself makes it optional)."""
    return find_spec("bokeh") is not None


def _local(workers: int | None, dashboard: str | None) -> LocalCluster:
    if dashboard is not None and not dashboard_available():
        raise ClusterError("the dask dashboard needs bokeh: pip install bokeh (or --dashboard off)")
    n = workers or os.cpu_count() or 1
    # Without a dashboard the scheduler still serves HTTP (health, metrics): on a free loopback port, not
    # on dask's default 8787 (which it would take, or warn about). The workers log errors only: their
    # warnings at a Ctrl-C are about the tasks cut off.
    http = {} if dashboard is not None else {"scheduler_kwargs": {"dashboard_address": "127.0.0.1:0"}}
    return LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=dashboard,
                        silence_logs=logging.ERROR, **http)


def _connect(scheduler: str) -> Client:
    try:
        return Client(scheduler, timeout=CONNECT_TIMEOUT_S)
    except Exception as exc:  # OSError, TimeoutError, a malformed address (ValueError, TypeError) ...
        reason = " ".join(str(exc).split()) or type(exc).__name__
        raise ClusterError(f"no dask scheduler answers at {scheduler} within {CONNECT_TIMEOUT_S:g} s ({reason[:200]})") from None


@contextmanager
def dask_client(scheduler: str | None = None, workers: int | None = None, *,
                dashboard: str | None = None) -> Iterator[Client]:
    """A client of ``scheduler``, or of a local cluster of ``workers`` processes (``dashboard``: the
    address it serves its dashboard on, None for none). A ClusterError when there is none to be had."""
    if scheduler is not None:
        client = _connect(scheduler)
        try:
            yield client
        finally:
            with quiet():
                client.close()
        return
    with dask.config.set(_START_METHOD):  # for the workers started later too (a killed one's restart)
        _start_forkserver()
        with quiet(logging.ERROR):
            cluster = _local(workers, dashboard)
        try:
            with Client(cluster) as client:
                yield client
        finally:
            with quiet():
                cluster.close()


def _start_forkserver() -> None:
    """The forkserver the workers are forked from, started (if it is not yet) with SIGINT ignored: the
    signal's disposition is all its children inherit from it (multiprocessing restores the server's
    original handlers in each), and an ignored signal stays ignored across the server's exec."""
    get_mp_context()  # dask's preload of the server (distributed and its packages), set once
    if threading.current_thread() is not threading.main_thread():
        multiprocessing.forkserver.ensure_running()
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        multiprocessing.forkserver.ensure_running()
    finally:
        signal.signal(signal.SIGINT, previous)


@contextmanager
def quiet(level: int = logging.CRITICAL) -> Iterator[None]:
    """dask's own log lines below ``level`` held back: the shutdown of a cluster whose tasks were cut off
    logs closed comms and cancelled tasks, none of them news to a user who pressed Ctrl-C."""
    loggers = [logging.getLogger(name) for name in ("distributed", "tornado", "bokeh")]
    before = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(max(level, lg.getEffectiveLevel()))
    try:
        yield
    finally:
        for lg, lv in zip(loggers, before, strict=True):
            lg.setLevel(lv)


class Interrupt:
    """Ctrl-C (SIGINT) noted, not raised, while a block runs (:func:`held_interrupts`): dask's client and
    cluster cut off at a random point log tracebacks from their threads; the block asks ``requested``
    where stopping is safe. A second Ctrl-C raises KeyboardInterrupt at once."""

    def __init__(self) -> None:
        self.requested = False

    def __call__(self, signum: int, frame: object) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True


@contextmanager
def held_interrupts() -> Iterator[Interrupt]:
    interrupt = Interrupt()
    if threading.current_thread() is not threading.main_thread():  # signals reach the main thread alone
        yield interrupt
        return
    previous = signal.signal(signal.SIGINT, interrupt)
    try:
        yield interrupt
    finally:
        signal.signal(signal.SIGINT, previous)


def wait_for_workers(client: Client, timeout_s: float | None, say: Callable[[str], None],
                     interrupt: Interrupt | None = None) -> int:
    """The number of threads of the cluster's workers once there is one; until then ``say`` the count
    (a scheduler whose SLURM jobs are pending has none), and a ClusterError after ``timeout_s``."""
    start = time.monotonic()
    said = None
    while True:
        if interrupt is not None and interrupt.requested:
            raise KeyboardInterrupt
        threads = sum(client.nthreads().values())
        if threads:
            return threads
        waited = time.monotonic() - start
        if timeout_s is not None and waited >= timeout_s:
            raise ClusterError(f"the scheduler at {client.scheduler.address} has had no worker for {waited:.0f} s "
                               f"(--wait-workers {timeout_s:g}): are its jobs still pending?")
        if said is None or waited - said >= 30:
            say(f"waiting for workers: 0 connected to {client.scheduler.address} after {waited:.0f} s "
                f"(jobs pending?{'' if timeout_s is None else f' giving up after {timeout_s:g} s'}; Ctrl-C to stop)")
            said = waited
        time.sleep(0.5)
