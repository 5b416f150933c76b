"""Running a sweep on dask.distributed (:mod:`mamba_hil.sweep.cluster`); rows written as tasks finish.

A task is a chunk of points (:func:`mamba_hil.sweep.points.run_points`): one point for ``kinematic`` and
``lockstep``, a batch for ``dynamic`` (``--batch``; default: about four tasks per worker, at most
``MAX_BATCH`` points each, so that the workers share the tail and a killed sweep loses little).

The points are made one at a time from the spec and submitted in a bounded window of tasks ahead of the
oldest unfinished one; finished rows are written in point order (:mod:`mamba_hil.sweep.results`). So a
sweep of millions of points starts at once and holds the memory of a window, whatever its size.

One sweep at a time in a folder: ``DIR/.sweep.lock`` (flock), held from before the folder is looked at
until the table is merged, and released by the kernel however the process ends."""

from __future__ import annotations

import fcntl
import math
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from itertools import islice
from pathlib import Path

import yaml
from distributed import as_completed
from tqdm import tqdm

from mamba_hil.sweep.cluster import ClusterError, Interrupt, dask_client, held_interrupts, quiet, wait_for_workers
from mamba_hil.sweep.points import run_points
from mamba_hil.sweep.results import ResultsFileError, ResultsStore
from mamba_hil.sweep.spec import Point, Runner, SweepSpec

MAX_BATCH = 100  # dynamic points per task by default (a robot's control costs the same in any batch size)
TASKS_PER_WORKER = 4
WINDOW_PER_WORKER = 4  # tasks in flight or finished-but-unwritten per worker thread, at most
SPEC_FILE = "spec.yaml"
LOCK_FILE = ".sweep.lock"


class SweepError(Exception):
    """A sweep that cannot start (its folder holds another sweep, its scheduler does not answer ...)."""


class SweepInterrupted(Exception):
    """Ctrl-C: the finished rows are kept. ``kept``: the rows of the table, ``path``: the table."""

    def __init__(self, kept: int, path: Path) -> None:
        super().__init__(f"{kept} points kept in {path}; `--resume` continues" if kept
                         else "no point had finished: nothing written")
        self.kept, self.path = kept, path


@dataclass(frozen=True)
class SweepReport:
    ran: int
    failed: int
    skipped: int  # already in the table (--resume)
    wall_s: float


@contextmanager
def sweep_lock(out: Path) -> Iterator[None]:
    """The folder's lock, or a SweepError naming the process that holds it."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / LOCK_FILE
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip()
            raise SweepError(f"{out} is in use by another sweep (pid {holder or '?'}): wait for it to end, "
                             f"or choose another --out") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        os.close(fd)  # releases the lock


def task_size(points: int, runner: Runner, workers: int, batch: int | None = None) -> int:
    """Points per task: one but for ``dynamic``, ``batch`` (default: see above)."""
    if runner is not Runner.DYNAMIC:
        return 1
    if batch is not None:
        return batch
    return min(MAX_BATCH, max(1, math.ceil(points / (TASKS_PER_WORKER * max(1, workers)))))


def chunks(points: Iterator[Point], size: int) -> Iterator[list[Point]]:
    """The points in tasks of ``size``, in order, made as they are asked for."""
    points = iter(points)
    while task := list(islice(points, size)):
        yield task


def prepare_out(spec: SweepSpec, out: Path, resume: bool) -> tuple[ResultsStore, bytearray, int]:
    """The folder's table: the points it holds ok (a flag each) and their count; an earlier table only
    with --resume and the same spec (a SweepError otherwise)."""
    store = ResultsStore(out, spec.axes)
    if not store.exists():
        return store, bytearray(spec.size()), 0
    if not resume:
        raise SweepError(f"{store.path} exists: --resume to continue that sweep, or another --out")
    spec_file = out / SPEC_FILE
    try:
        earlier = yaml.safe_load(spec_file.read_text()) if spec_file.is_file() else None
    except (OSError, ValueError, yaml.YAMLError):
        earlier = None
    if earlier != spec.resolved():
        raise SweepError(f"{spec_file} is another sweep's spec (or none): --resume needs the same spec")
    try:
        store.recover()
        done, _ = store.done(spec)
    except ResultsFileError as exc:
        raise SweepError(str(exc)) from None
    return store, done, sum(done)


def run_sweep(spec: SweepSpec, out: Path, *, scheduler: str | None = None, workers: int | None = None,
              resume: bool = False, batch: int | None = None, dashboard: str | None = None,
              wait_workers_s: float | None = None, say: Callable[[str], None] | None = None) -> SweepReport:
    """Run every point of ``spec`` not yet in DIR's table; ``say`` hears the dashboard link and waits."""
    say = say or (lambda text: print(text, file=sys.stderr, flush=True))
    start = time.perf_counter()
    out = Path(out)
    with sweep_lock(out), held_interrupts() as interrupt:
        store, done, skipped = prepare_out(spec, out, resume)
        try:
            with dask_client(scheduler, workers, dashboard=dashboard) as client:
                if scheduler is None and dashboard is not None:
                    say(f"dask dashboard: {client.dashboard_link}")
                threads = wait_for_workers(client, wait_workers_s, say, interrupt)
                if scheduler is not None:
                    say(f"dask scheduler {scheduler}: {threads} worker threads"
                        + (f", dashboard {client.dashboard_link}" if client.dashboard_link else ""))
                (out / SPEC_FILE).write_text(yaml.safe_dump(spec.resolved(), sort_keys=False))
                scratch = tempfile.mkdtemp(prefix="mamba-hil-sweep-") if scheduler is None else None
                try:
                    ran, failed = _run(client, spec, store, done, skipped, threads, batch, scratch, interrupt)
                finally:
                    if scratch is not None:  # the run folders of points whose worker was killed
                        shutil.rmtree(scratch, ignore_errors=True)
        except ClusterError as exc:
            raise SweepError(str(exc)) from None
        except KeyboardInterrupt:  # before the first task went out, or a second Ctrl-C: the table as it is
            raise SweepInterrupted(store.rows(), store.path) from None
    return SweepReport(ran, failed, skipped, time.perf_counter() - start)


def _run(client, spec: SweepSpec, store: ResultsStore, done: bytearray, skipped: int, threads: int,
         batch: int | None, scratch: str | None, interrupt: Interrupt) -> tuple[int, int]:
    """Submit the points not done in a bounded window, write their rows in point order; on Ctrl-C keep
    what finished (SweepInterrupted)."""
    todo_count = spec.size() - skipped
    size = task_size(todo_count, spec.runner, threads, batch)
    tasks = enumerate(chunks((p for p in spec.points() if not done[p.index]), size))
    window = WINDOW_PER_WORKER * max(1, threads) + 2
    writer = store.writer()
    ran = failed = 0
    finished: dict[int, tuple[list[Point], list[dict]]] = {}  # tasks done, waiting for an earlier one
    next_write = submitted = 0
    ac = as_completed()
    futures: dict = {}
    runner, base, spec_path = spec.runner.value, str(spec.base), str(spec.path)

    def submit() -> None:
        nonlocal submitted
        while submitted - next_write < window and not interrupt.requested:
            task = next(tasks, None)
            if task is None:
                return
            seq, points = task
            future = client.submit(run_points, runner, base, spec_path, [spec.scenario_data(p) for p in points],
                                   scratch, key=f"points-{points[0].index}-{points[0].key}", pure=False)
            futures[future] = (seq, points)
            ac.add(future)
            submitted += 1

    try:
        with tqdm(total=todo_count, unit="point", disable=not sys.stderr.isatty()) as bar:
            submit()
            while futures and not interrupt.requested:
                if not ac.has_ready():  # a poll, so that a Ctrl-C is answered here and nowhere else
                    time.sleep(0.05)
                    continue
                for future in ac.next_batch(block=False):
                    seq, points = futures.pop(future)
                    try:
                        results = future.result()
                    except Exception as exc:  # the worker died (KilledWorker) or the cluster lost it
                        results = [{"status": "failed", "error": f"{type(exc).__name__}: {exc}"}] * len(points)
                    future.release()
                    finished[seq] = (points, results)
                while next_write in finished:
                    points_done, rows = finished.pop(next_write)
                    for point, row in zip(points_done, rows, strict=True):
                        failed += row["status"] != "ok"
                        writer.add(point, row)
                    ran += len(points_done)
                    next_write += 1
                    bar.update(len(points_done))
                    bar.set_postfix(failed=failed, refresh=False)
                submit()
    finally:
        if futures:  # cut off: the tasks still out are not waited for
            with quiet():
                client.cancel(list(futures))
        kept = writer.close()
    if interrupt.requested:
        raise SweepInterrupted(kept, store.path)
    return ran, failed
