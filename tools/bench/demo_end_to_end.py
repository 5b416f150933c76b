#!/usr/bin/env python3
"""``mamba-hil demo`` end to end, code trees alternated round by round.

    python3 tools/bench/demo_end_to_end.py TREE [TREE ...] [--rounds N] [--scenario FILE] [--phases]

Each TREE is a checkout with its own venv (``TREE/.venv``, made with ``pip install -e TREE``). A round
measures the machine (``daemon.calibration``), then runs ``TREE/.venv/bin/mamba-hil demo --quiet`` in
every tree, one after the other: the wall time of the whole command, imports, the numba cache, the run,
the figures and the process's end included, as a user sees it, and how much of it was not the run
(the run's own wall time from its summary). ``--phases`` adds, per tree that has
them (``LogWriter.wait_for_figures``), the parts of one more run in the same process: imports, the run,
and the wait for the figures after it.

Prints one JSON object per run, then a summary line per tree.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import daemon

PHASES = r"""
import asyncio, json, sys, time
t0 = time.perf_counter()
try:
    from mamba_core.config import load_mission
    from mamba_hil.run_log.log_writer import LogWriter
except ImportError:  # a tree from before the core and the run log's packages (issue 25)
    from mamba_hil.config import load_mission
    from mamba_hil.log_writer import LogWriter
from mamba_hil.runners import lockstep
imported = time.perf_counter()
marks = {}
close, wait = LogWriter.close, LogWriter.wait_for_figures

def timed_close(self, figures_dir=None):
    marks.setdefault("closing", time.perf_counter())
    close(self, figures_dir)

def timed_wait(self):
    marks["waiting"] = time.perf_counter()
    figures = wait(self)
    marks["drawn"] = time.perf_counter()
    return figures

LogWriter.close, LogWriter.wait_for_figures = timed_close, timed_wait
mission = load_mission(sys.argv[1])
started = time.perf_counter()
asyncio.run(lockstep.field_run(mission, sys.argv[2]))
print(json.dumps({"imports_s": imported - t0, "run_s": marks["closing"] - started,
                  "figures_wait_s": marks["drawn"] - marks["waiting"]}))
"""


def demo_wall(tree: Path, scenario: Path) -> tuple[float, float]:
    """The command's wall time and its run's (``wall_time_s`` of the run's summary), s."""
    with tempfile.TemporaryDirectory() as out:
        start = time.perf_counter()
        subprocess.run([str(tree / ".venv" / "bin" / "mamba-hil"), "demo", "--quiet", "--scenario", str(scenario),
                        "--out", out], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        wall = time.perf_counter() - start
        summary = json.loads(next(Path(out).glob("*/summary.json")).read_text())
        return wall, summary["wall_time_s"]


def phases(tree: Path, scenario: Path) -> dict | None:
    with tempfile.TemporaryDirectory() as out:
        proc = subprocess.run([str(tree / ".venv" / "bin" / "python"), "-c", PHASES, str(scenario), out],
                              cwd=tree, capture_output=True, text=True)
    if proc.returncode != 0:
        return None  # a tree without LogWriter.wait_for_figures
    return {k: round(v, 3) for k, v in json.loads(proc.stdout.splitlines()[-1]).items()}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("trees", type=Path, nargs="+")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--scenario", type=Path, default=daemon.ROOT / "config" / "scenarios" / "fig7.yaml")
    p.add_argument("--phases", action="store_true")
    a = p.parse_args()
    walls: dict[Path, list[float]] = {tree: [] for tree in a.trees}
    for k in range(a.rounds):
        calibration = daemon.calibration()
        for tree in a.trees:
            wall, run_wall = demo_wall(tree, a.scenario.resolve())
            walls[tree].append(wall)
            run = {"round": k + 1, "tree": str(tree), "calibration_s": calibration, "wall_s": round(wall, 2),
                   "run_s": run_wall, "besides_the_run_s": round(wall - run_wall, 2)}
            if a.phases:
                run["phases"] = phases(tree, a.scenario.resolve())
            print(json.dumps(run), flush=True)
    for tree, values in walls.items():
        print(f"{tree}: {', '.join(f'{v:.2f}' for v in values)} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
