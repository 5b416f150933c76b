"""Running sweep points: each point's scenario through the config loader, then the same function the
single ``kinematic`` / ``dynamic`` command calls (or the lockstep field run), into one result row each.

``dynamic`` points of one task run as batches (:class:`mamba_hil.runners.dynamic.DynamicBatch`): the
points whose plants differ at most in the current share one BatchPlant, each with its own control loop,
and get the summary of their single run; a point that fails (its loader error, its control raising) is
its own failed row. A batched point's ``wall_time_s`` is its share of its batch's wall time."""

from __future__ import annotations

import asyncio
import functools
import json
import tempfile
import time
import traceback
from pathlib import Path
from typing import Any

from mamba_core.config import Mission, ScenarioConfig, load_mission
from mamba_core.config.loader import validate
from mamba_hil.sweep.spec import Runner


def _lockstep(mission: Mission, scratch: str | None = None) -> dict:
    """The field run in a temporary run folder; inside ``scratch`` when given (the local sweep's own, which
    it removes at its end: a worker killed mid-point cannot remove its folder itself)."""
    from mamba_hil.runners.lockstep import field_run

    with tempfile.TemporaryDirectory(prefix="mamba-hil-sweep-", dir=scratch) as runs:
        return asyncio.run(field_run(mission, Path(runs), figures=False)).summary


def runner_function(runner: Runner, scratch: str | None = None):
    """The summary function of ``runner``: the single commands' own for kinematic and dynamic."""
    from mamba_hil.commands.preview import PREVIEWS

    if runner is Runner.LOCKSTEP:
        return functools.partial(_lockstep, scratch=scratch)
    return PREVIEWS[runner.value][1]


@functools.lru_cache(maxsize=8)
def _base_mission(base: str) -> Mission:
    return load_mission(base)


def point_mission(base: Path, spec_path: Path, data: dict) -> Mission:
    """The mission of a point: the base's robot and lab with the point's scenario, validated by the config
    loader (an error names the spec and the field)."""
    scenario = validate(ScenarioConfig, data, spec_path)
    return _base_mission(str(base)).with_scenario(scenario)


def summary_row(summary: dict) -> dict[str, Any]:
    """The columns of results.parquet taken from a run's summary (every runner's has these keys)."""
    s = summary
    outcome = summary["outcome"]
    return {
        "r_s_violated": s["r_s_violated"],
        "min_clearance_m": s["min_clearance_m"],
        "min_clearance_min_m": min(s["min_clearance_m"], default=None),
        "mode_switches": len(s["mode_switches"]),
        "final_cross_track_m": s["final_cross_track_m"],
        "final_cross_track_mean_m": s["final_cross_track_mean_m"],
        "returned_to_path": s["returned_to_path"],
        "stop_reason": summary["stop_reason"],
        "outcome": outcome["exit_name"],
        "exit_code": outcome["exit_code"],
        "sim_time_s": summary.get("sim_time_s", s["duration_s"]),
        "summary_json": json.dumps(summary, sort_keys=True),
    }


def failed_row(exc: BaseException) -> dict[str, Any]:
    """The columns of a point that did not run: the error and where it was raised."""
    last = traceback.extract_tb(exc.__traceback__)[-1:]
    where = f" ({Path(last[0].filename).name}:{last[0].lineno})" if last else ""
    return {"status": "failed", "error": f"{type(exc).__name__}: {exc}{where}"}


def run_point(runner: str, base: str, spec_path: str, data: dict, scratch: str | None = None) -> dict[str, Any]:
    """One point, never raising: status ok with the summary columns, or failed with the error text."""
    start = time.perf_counter()
    try:
        mission = point_mission(Path(base), Path(spec_path), data)
        row = {"status": "ok", "error": None, **summary_row(runner_function(Runner(runner), scratch)(mission))}
    except Exception as exc:  # a failed point is a row, never the end of the sweep
        row = failed_row(exc)
    return {**row, "wall_time_s": time.perf_counter() - start, "batch_size": 1}


def run_points(runner: str, base: str, spec_path: str, points: list[dict],
               scratch: str | None = None) -> list[dict[str, Any]]:
    """The rows of several points (one dask task) in their order, never raising; ``dynamic`` in batches.
    ``scratch``: the folder for lockstep run folders (None: the worker's temporary directory)."""
    if Runner(runner) is not Runner.DYNAMIC:
        return [run_point(runner, base, spec_path, data, scratch) for data in points]
    from mamba_hil.runners.dynamic import batch_key

    rows: list[dict[str, Any]] = [{}] * len(points)
    batches: dict[Any, list[tuple[int, Mission]]] = {}
    for i, data in enumerate(points):
        start = time.perf_counter()
        try:
            mission = point_mission(Path(base), Path(spec_path), data)
            batches.setdefault(batch_key(mission), []).append((i, mission))
        except Exception as exc:  # the loader's refusal, or a plant step RK4 is not stable at
            rows[i] = {**failed_row(exc), "wall_time_s": time.perf_counter() - start, "batch_size": 1}
    for members in batches.values():
        for (i, _), row in zip(members, run_batch([m for _, m in members]), strict=True):
            rows[i] = row
    return rows


def run_batch(missions: list[Mission]) -> list[dict[str, Any]]:
    """The rows of missions of one batch key, run together on one plant."""
    from mamba_hil.runners.dynamic import DynamicBatch

    start = time.perf_counter()
    try:
        runs = DynamicBatch(missions).run()
    except Exception as exc:  # setting the batch up failed (no single mission's doing we could tell)
        rows = [failed_row(exc)] * len(missions)
    else:
        rows = []
        for r in runs:
            if r.error is not None:
                rows.append(failed_row(r.error))
            else:
                assert r.summary is not None  # DynamicBatch.run finishes every run that did not raise
                rows.append({"status": "ok", "error": None, **summary_row(r.summary)})
    share = (time.perf_counter() - start) / len(missions)
    return [{**row, "wall_time_s": share, "batch_size": len(missions)} for row in rows]
