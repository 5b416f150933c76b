"""``mamba-hil run --config FILE``: the topside daemon (one run per invocation)."""

from __future__ import annotations

import argparse
import asyncio
import logging
from pathlib import Path
from typing import TYPE_CHECKING

from mamba_core.config import Mission
from mamba_hil import live_view, rt_process
from mamba_hil.arguments import integer
from mamba_hil.commands.common import add_config_arguments, mission_from_args
from mamba_hil.run_log import run_folder, service_log
from mamba_hil.runners.daemon import DaemonResult, RealTimeOptions, run_daemon
from mamba_hil.startup import (
    StartupError,
    can_unavailable,
    check_can_interface,
    check_resolvable,
    check_writable_dir,
    port_unavailable,
)
from mamba_hil.summary import format_outcome

if TYPE_CHECKING:
    from mamba_hil.runners.daemon_core import DaemonCore

LOG = logging.getLogger("mamba_hil.run")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="the topside daemon: drive the robot through one run",
                       description="Exit status: see the README's table (mamba_vocabulary.ExitCode).")
    add_config_arguments(p)
    p.add_argument("--runs-dir", type=Path, default=None, help="where run folders go (default: lab.runs_dir)")
    p.add_argument("--wait-for-start", action="store_true", help="stay armed until a start command arrives")
    p.add_argument("--persist", action="store_true",
                   help="stay up after a run, holding the robot straight; an arm command starts the next run")
    p.add_argument("--with-sim", action="store_true",
                   help="serve the simulated robot in this process (in-process CAN bus, QTM on loopback): the real "
                        "daemon in real time where there is no vcan")
    p.add_argument("--rt-priority", type=integer(1, 99), default=None, metavar="1..99",
                   help="run the control loop under SCHED_FIFO at this priority (needs CAP_SYS_NICE; "
                        "without it the daemon warns and runs at normal priority)")
    p.add_argument("--no-gc-freeze", action="store_true",
                   help="leave Python's garbage collector as it is (default: gc.freeze() when a run starts)")
    p.add_argument("--busy-wait", action="store_true",
                   help="spin between ticks instead of sleeping: lower latency and jitter (the loop's code stays in "
                        "the core's caches) for one core kept busy")
    p.add_argument("--loop-cpu", type=integer(0, 4095), metavar="CPU",
                   help="keep the control loop on this CPU, its log writer and live view on the others")
    run_folder.add_figures_argument(p)
    live_view.add_arguments(p)
    service_log.add_arguments(p)
    p.set_defaults(func=run)


def qtm_emulator_unavailable(mission: Mission, exc: OSError) -> StartupError:
    qtm = mission.lab.qtm
    return port_unavailable("the simulated robot's QTM emulator", f"{qtm.host}:{qtm.port}", exc, "--qtm-port")


async def run_with_sim(mission: Mission, runs_dir: Path | None, persist: bool,
                       options: RealTimeOptions, view=None, figures: bool = True) -> DaemonResult:
    """The daemon and the real-time simulated robot side by side on an in-process CAN bus.

    The daemon starts only once the emulated QTM server listens: if it cannot bind its port, this
    fails at once, rather than letting the daemon read whichever process owns that port.

    Each run's log gets the plant's ``/truth`` as lockstep's does, stamped on the run's clock when the
    simulated robot computed it, with the robot's own time as ``sim_t`` (the clock of ``sim.faults``).
    """
    from mamba_core.driver_specs import inprocess_pair
    from mamba_hil.run_log import log_channels as ch
    from mamba_hil.runners.sim import run_sim

    runs: list[DaemonCore] = []  # the daemon's run in progress, last

    def log_truth(truth: dict) -> None:
        core = runs[-1] if runs else None
        if core is not None and not core.loop.lifecycle.finished:  # its log is closed once it has finished
            now = core.clock()
            core.outputs.write(ch.TRUTH, {**truth, "t": now, "sim_t": truth["t"]}, now)

    sim_bus, daemon_bus = inprocess_pair(mission.lab.can)
    stop, ready = asyncio.Event(), asyncio.Event()
    sim = asyncio.create_task(run_sim(mission, bus=sim_bus, stop=stop, ready=ready, on_truth=log_truth))
    listening = asyncio.create_task(ready.wait())
    try:
        await asyncio.wait({sim, listening}, return_when=asyncio.FIRST_COMPLETED)
        if sim.done():
            try:
                sim.result()
            except OSError as exc:
                raise qtm_emulator_unavailable(mission, exc) from None
            raise StartupError("the simulated robot ended before it served its QTM port")
        return await run_daemon(mission, runs_dir, bus=daemon_bus, persist=persist, options=options, live_view=view,
                                on_run=runs.append, figures=figures)
    finally:
        listening.cancel()
        stop.set()
        (outcome,) = await asyncio.gather(sim, return_exceptions=True)
        if isinstance(outcome, Exception) and not isinstance(outcome, OSError):
            LOG.error("the simulated robot failed: %r", outcome)
        sim_bus.shutdown()
        daemon_bus.shutdown()


def run(args: argparse.Namespace) -> int:
    from drivers.can_endpoint import CanBusError
    from drivers.zenoh_link import ZenohLinkError

    service_log.setup(args.log_level)
    mission = mission_from_args(args)
    lab = mission.lab
    check_writable_dir(args.runs_dir or Path(lab.runs_dir), "run folders",
                       "--runs-dir" if args.runs_dir else "runs_dir in the lab file (or --runs-dir)")
    check_resolvable(lab.qtm.host, "the QTM host", "--qtm-host or qtm.host in the lab file")
    if args.wait_for_start:
        control = mission.scenario.control.model_copy(update={"auto_start": False})
        mission = mission.with_scenario(mission.scenario.model_copy(update={"control": control}))
    if not args.with_sim and lab.can.interface == "socketcan":  # state, bit rate, queue: before anything opens
        for warning in check_can_interface(lab.can.channel, lab.can.bitrate, len(mission.robot.modules)):
            LOG.warning("%s", warning)
    options = RealTimeOptions(gc_freeze=not args.no_gc_freeze, fifo_priority=args.rt_priority,
                              busy_wait=args.busy_wait, loop_cpu=args.loop_cpu)
    if args.loop_cpu is not None:  # before any helper process starts
        try:
            rt_process.reserve_cpu_for_loop(args.loop_cpu)
        except ValueError as exc:
            raise StartupError(f"--loop-cpu: {exc}") from None
    view = live_view.open_from_args(args)
    try:
        figures = not args.no_figures
        result = asyncio.run(run_with_sim(mission, args.runs_dir, args.persist, options, view, figures) if args.with_sim
                             else run_daemon(mission, args.runs_dir, persist=args.persist, options=options,
                                             live_view=view, figures=figures))
    except CanBusError as exc:
        raise can_unavailable(exc) from None
    except ZenohLinkError as exc:
        raise port_unavailable("zenoh", ", ".join(lab.zenoh.listen), exc, "port in zenoh.listen") from None
    finally:
        if view is not None:
            view.close()
    s = result.summary
    print(f"run folder: {result.run_dir}")
    print(f"final state: {s['final_state']} ({s['stop_reason']})")
    print(format_outcome(s["outcome"]))
    return result.exit_code
