#!/usr/bin/env python3
"""Where a lockstep run spends its process's CPU time, part by part of a tick.

    .venv/bin/python tools/bench/lockstep_phases.py [--scenario config/scenarios/fig7.yaml]

Runs ``field_run`` (without figures) with the methods below timed on the thread's CPU clock
(``time.thread_time``, so that a busy machine's waiting does not count), and prints each one's total,
its share of the run's thread time and its time per call. The parts nest (the modules' tick inside
the robot's step, the joint bus inside the daemon's tick): the shares do not add up to 100 %.
For this tree only (the names are this code's).
"""

from __future__ import annotations

import argparse
import asyncio
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

from drivers.joint_bus import JointBus
from mamba_core.config import load_mission
from mamba_hil.control_loop import ControlLoop
from mamba_hil.run_log.log_writer import LogWriter
from mamba_hil.runners import lockstep
from mamba_hil.runners.daemon_core import DaemonCore
from sim_plant.joint_modules import EmulatedModules
from sim_plant.simulated_robot import SimulatedRobot

ROOT = Path(__file__).resolve().parents[2]
PARTS: list[tuple[type, str, str]] = [
    (EmulatedModules, "tick", "the emulated modules' tick (references in, 18 status frames out)"),
    (SimulatedRobot, "step", "the robot's step (the modules' tick, then the plant and the captures)"),
    (SimulatedRobot, "publish", "the captures handed to the QTM emulator"),
    (JointBus, "send_references", "the daemon's references encoded and paced out"),
    (JointBus, "poll", "the daemon's joint bus read (status frames decoded)"),
    (ControlLoop, "tick", "the control loop's tick"),
    (DaemonCore, "tick", "the daemon's tick (the control loop, the references out, its log)"),
    (DaemonCore, "on_pose", "a pose's handling and guidance"),
    (LogWriter, "flush_if_due", "the tick's records handed to the writer's process"),
]

spent: Counter[str] = Counter()
calls: Counter[str] = Counter()


def timed(label: str, f: Callable[..., Any]) -> Callable[..., Any]:
    if asyncio.iscoroutinefunction(f):
        async def coroutine(*args: Any, **kwargs: Any) -> Any:
            start = time.thread_time()
            try:
                return await f(*args, **kwargs)
            finally:
                spent[label] += time.thread_time() - start
                calls[label] += 1
        return coroutine

    def function(*args: Any, **kwargs: Any) -> Any:
        start = time.thread_time()
        try:
            return f(*args, **kwargs)
        finally:
            spent[label] += time.thread_time() - start
            calls[label] += 1
    return function


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenario", type=Path, default=ROOT / "config" / "scenarios" / "fig7.yaml")
    args = parser.parse_args()
    for cls, name, _ in PARTS:
        setattr(cls, name, timed(f"{cls.__name__}.{name}", getattr(cls, name)))
    lockstep._deliver = timed("lockstep._deliver", lockstep._deliver)  # type: ignore[assignment]
    mission = load_mission(args.scenario)
    with tempfile.TemporaryDirectory() as out:
        start, wall = time.thread_time(), time.perf_counter()
        asyncio.run(lockstep.field_run(mission, Path(out), figures=False))
        total, wall = time.thread_time() - start, time.perf_counter() - wall
    print(f"{args.scenario.name}: {total:.2f} s of thread CPU time, {wall:.2f} s wall")
    about = {f"{cls.__name__}.{name}": text for cls, name, text in PARTS}
    about["lockstep._deliver"] = "the poses read from loopback (their handling included)"
    for label, seconds in spent.most_common():
        print(f"  {100 * seconds / total:5.1f} %  {1e6 * seconds / calls[label]:8.1f} us/call  {label}: {about[label]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
