"""The modules-only HIL rig: the emulated joint modules on a plant in real time, on a CAN bus.

``python -m mamba_hil.runners.modules_rig --robot FILE [--lab FILE] [--channel vcan0]``: the modules
(:class:`sim_plant.joint_modules.EmulatedModules`) on a fresh plant, without cameras, for HIL tests of the
daemon's driver.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import resource
import signal
import sys

from drivers.can_endpoint import CanBusError
from mamba_core.config import ConfigError, load_lab, load_robot
from mamba_core.config.lab import CanBusSpec
from mamba_core.config.robot import RobotConfig
from mamba_hil.arguments import RUN_SECONDS, number
from mamba_hil.runners.run_loop import WallClock, tick_until
from sim_plant.joint_modules import EmulatedModules, ModuleStats
from sim_plant.params import PlantParams
from sim_plant.plant import Plant
from sim_plant.simulated_robot import SimulatedRobot


def run_realtime(
    robot: RobotConfig,
    can_spec: CanBusSpec,
    duration_s: float,
    step_s: float = 0.002,
    tick_s: float = 0.005,
    plant_share: float = 0.5,
) -> tuple[ModuleStats, float]:
    """The modules on a fresh plant (straight, at rest) in real time for ``duration_s`` (inf: until SIGTERM).

    The simulated robot (no cameras) takes its step every ``tick_s`` on the wall clock, and its modules keep
    their status schedule whatever the plant costs: the plant steps for at most ``plant_share`` of a tick and
    catches up later. Returns the stats and how far (s) the plant was behind real time at the end (0 when
    the machine kept up).
    """
    plant = Plant(PlantParams.from_robot(robot, step_s=step_s))
    plant.reset(cm=(0.0, 0.0), heading=0.0)
    sim = SimulatedRobot(plant, EmulatedModules(robot, plant, can_spec=can_spec))
    clock = WallClock(tick_s, spin_s=0.0)  # no spinning: beside the daemon on one CPU (the vcan guest) it would take its time

    async def serve() -> None:
        stop = asyncio.Event()
        asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, stop.set)
        print("joint modules running", flush=True)
        await tick_until(clock, lambda tick: sim.step(tick.t, tick.t + tick_s, plant_share * tick_s),
                         lambda: stop.is_set() or clock.now() >= duration_s)

    try:
        asyncio.run(serve())
    finally:
        sim.close()
    return sim.modules.stats, max(0.0, clock.now() - plant.t)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m mamba_hil.runners.modules_rig", description=__doc__.split("\n")[0])
    parser.add_argument("--robot", required=True, help="robot YAML (modules, rates, watchdog)")
    parser.add_argument("--lab", help="lab YAML (CAN interface and channel); default: socketcan vcan0")
    parser.add_argument("--channel", help="override the lab file's CAN channel")
    parser.add_argument("--duration", type=RUN_SECONDS, default=math.inf, help="seconds to run (default: until SIGTERM)")
    parser.add_argument("--plant-share", type=number(0.0, 1.0, low_open=True), default=0.5,
                        help="at most this share of each 5 ms tick steps the plant (default %(default)s)")
    args = parser.parse_args(argv)
    try:
        robot = load_robot(args.robot)
        spec = load_lab(args.lab).can if args.lab else CanBusSpec()
    except ConfigError as exc:
        print(f"joint_modules: config error: {exc}", file=sys.stderr)
        return 2
    if args.channel:
        spec = spec.model_copy(update={"channel": args.channel})
    try:
        stats, plant_lag = run_realtime(robot, spec, args.duration, plant_share=args.plant_share)
    except CanBusError as exc:
        print(f"joint_modules: {exc}", file=sys.stderr)
        return 1
    cpu = resource.getrusage(resource.RUSAGE_SELF)
    print(f"joint modules stopped: {stats}; plant behind real time by {plant_lag:.3f} s; "
          f"CPU {cpu.ru_utime + cpu.ru_stime:.2f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
