"""Running a sweep on dask.distributed (:mod:`mamba_hil.sweep.cluster`); rows written as tasks finish.

A task is a chunk of points (:func:`mamba_hil.sweep.points.run_points`): one point for ``kinematic`` and
``lockstep``, a batch for ``dynamic`` (``--batch``; default: about four tasks per worker, at most
``MAX_BATCH`` points each, so that the workers share the tail and a killed sweep loses little)."""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import yaml
from distributed import as_completed
from tqdm import tqdm

from mamba_hil.sweep.cluster import dask_client
from mamba_hil.sweep.points import run_points
from mamba_hil.sweep.results import ResultsTable
from mamba_hil.sweep.spec import Point, Runner, SweepSpec

FLUSH_EVERY_S = 1.0  # rewrite results.parquet at most this often (and at the end)
MAX_BATCH = 100  # dynamic points per task by default (a robot's control costs the same in any batch size)
TASKS_PER_WORKER = 4
SPEC_FILE = "spec.yaml"


class SweepError(Exception):
    """A sweep that cannot start (its folder holds another sweep, say)."""


@dataclass(frozen=True)
class SweepReport:
    ran: int
    failed: int
    skipped: int  # already in the table (--resume)
    wall_s: float


def prepare_out(spec: SweepSpec, out: Path, resume: bool) -> ResultsTable:
    """The output folder with the resolved spec; an earlier table only with --resume and the same spec."""
    out.mkdir(parents=True, exist_ok=True)
    resolved = spec.resolved()
    table = ResultsTable(out, spec.axes)
    spec_file = out / SPEC_FILE
    if table.path.exists():
        if not resume:
            raise SweepError(f"{table.path} exists: --resume to continue that sweep, or another --out")
        earlier = yaml.safe_load(spec_file.read_text()) if spec_file.exists() else None
        if earlier != resolved:
            raise SweepError(f"{spec_file} is another sweep's spec: --resume needs the same spec")
        table.load_existing()
    spec_file.write_text(yaml.safe_dump(resolved, sort_keys=False))
    return table


def chunks(points: list[Point], runner: Runner, workers: int, batch: int | None = None) -> list[list[Point]]:
    """The points in tasks, in order: one each but for ``dynamic``, ``batch`` each (default: see above)."""
    if runner is not Runner.DYNAMIC:
        size = 1
    elif batch is not None:
        size = batch
    else:
        size = min(MAX_BATCH, max(1, math.ceil(len(points) / (TASKS_PER_WORKER * max(1, workers)))))
    return [points[i:i + size] for i in range(0, len(points), size)]


def run_sweep(spec: SweepSpec, out: Path, *, scheduler: str | None = None, workers: int | None = None,
              resume: bool = False, batch: int | None = None) -> SweepReport:
    start = time.perf_counter()
    table = prepare_out(spec, Path(out), resume)
    done = table.done_keys()
    todo = [p for p in spec.points() if p.key not in done]
    failed = 0
    table.flush()
    with dask_client(scheduler, workers) as client, \
            tqdm(total=len(todo), unit="point", disable=not sys.stderr.isatty()) as bar:
        tasks = chunks(todo, spec.runner, sum(client.nthreads().values()), batch)
        futures = {client.submit(run_points, spec.runner.value, str(spec.base), str(spec.path),
                                 [spec.scenario_data(p) for p in task], key=f"points-{task[0].index}-{task[0].key}",
                                 pure=False): task for task in tasks}
        last_flush = time.monotonic()
        for future in as_completed(futures):
            task = futures.pop(future)
            try:
                results = future.result()
            except Exception as exc:  # the worker died (KilledWorker) or the cluster lost it
                results = [{"status": "failed", "error": f"{type(exc).__name__}: {exc}"}] * len(task)
            for point, result in zip(task, results, strict=True):
                failed += result["status"] != "ok"
                table.add(point, result)
            bar.update(len(task))
            bar.set_postfix(failed=failed, refresh=False)
            if time.monotonic() - last_flush >= FLUSH_EVERY_S:
                table.flush()
                last_flush = time.monotonic()
    table.flush()
    return SweepReport(len(todo), failed, len(done), time.perf_counter() - start)
