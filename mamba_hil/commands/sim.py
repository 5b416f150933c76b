"""``mamba-hil sim --config FILE``: the simulated robot (plant, joint modules, QTM) in real time."""

from __future__ import annotations

import argparse
import asyncio

from mamba_core.config import Mission
from mamba_hil import live_view
from mamba_hil.arguments import RUN_SECONDS
from mamba_hil.commands.common import add_config_arguments, mission_from_args
from mamba_hil.run_log import service_log
from mamba_hil.startup import StartupError, can_unavailable, check_resolvable, port_unavailable


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="the simulated robot: plant, emulated CAN modules and QTM server, real time",
                       description="The simulated robot in real time, for a daemon in another process or on another "
                                   "machine (mamba-hil run with the same files): the plant, the emulated joint modules "
                                   "on the lab's CAN bus (vcan0 by default) and the emulated QTM server (port 22223 "
                                   "by default). SIGINT, SIGTERM or SIGHUP stop it.")
    add_config_arguments(p)
    p.add_argument("--duration-s", type=RUN_SECONDS, default=None, help="stop after this much simulated time (s)")
    live_view.add_arguments(p)
    service_log.add_arguments(p)
    p.set_defaults(func=run)


async def _serve(mission: Mission, duration_s: float | None, view=None):
    from mamba_hil.runners.sim import run_sim

    ready = asyncio.Event()
    try:
        return await run_sim(mission, duration_s=duration_s, ready=ready, live_view=view)
    except OSError as exc:
        if ready.is_set():
            raise
        qtm = mission.lab.qtm
        raise port_unavailable("the QTM emulator", f"{qtm.host}:{qtm.port}", exc, "--qtm-port") from None


def run(args: argparse.Namespace) -> int:
    from drivers.can_endpoint import CanBusError
    from sim_plant.simulated_robot import UnsupportedFault

    service_log.setup(args.log_level)
    mission = mission_from_args(args)
    lab = mission.lab
    check_resolvable(lab.qtm.host, "the QTM emulator's host", "--qtm-host or qtm.host in the lab file")
    view = live_view.open_from_args(args)
    try:
        stats = asyncio.run(_serve(mission, args.duration_s, view))
    except CanBusError as exc:
        raise can_unavailable(exc) from None
    except UnsupportedFault as exc:
        raise StartupError(f"{mission.scenario_path}: {exc}") from None
    finally:
        if view is not None:
            view.close()
    print(f"sim: {stats.sim_time_s:.1f} s simulated, {stats.frames} capture frames, {stats.late_steps} late")
    return 0
