"""``mamba-hil sim``: the plant, the emulated modules and the emulated QTM server on the wall clock.

The robot as the daemon sees it over the configured CAN bus (vcan0 by default) and the QTM protocol on
loopback: run ``mamba-hil sim`` and ``mamba-hil run`` as two processes (or on two machines sharing a
CAN bus) for the hardware-in-the-loop setup. The plant advances in steps of one mocap capture period
against absolute monotonic deadlines; SIGINT/SIGTERM/SIGHUP end it.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

from mamba_core.config import Mission
from mamba_hil.precise_sleep import sleep_until
from mamba_hil.run_log import log_channels as ch
from mamba_hil.stop_signals import STOP_SIGNALS
from sim_plant.simulated_robot import SimulatedRobot

LOG = logging.getLogger("mamba_hil.runners.sim")

FRAME_CLOCK_SPIN_S = 0.0012  # above the event loop's 1 ms timer slack: capture frames within ~0.1 ms of their time
# after a capture, the plant's work waits this long (at most a quarter period): the daemon's tick on the pose comes first
HAND_OVER_S = 0.002


@dataclass
class SimStats:
    sim_time_s: float = 0.0
    frames: int = 0
    late_steps: int = 0  # capture periods that started more than one period late


async def run_sim(mission: Mission, *, bus=None, duration_s: float | None = None,
                  stop: asyncio.Event | None = None, ready: asyncio.Event | None = None,
                  live_view=None, on_truth: Callable[[dict], None] | None = None) -> SimStats:
    """Serve the simulated robot until ``stop`` is set, ``duration_s`` passes or a signal arrives.

    ``ready`` is set once the QTM emulator listens (an OSError is raised if it cannot).
    SIGINT/SIGTERM/SIGHUP are handled only when the sim owns its stop (no ``stop`` given): embedded beside the
    daemon (``mamba-hil run --with-sim``) the signals are the daemon's, whichever task starts first.
    ``live_view`` (:class:`mamba_hil.live_view.LiveView`) gets the mission and the plant's truth;
    ``on_truth`` gets the truth too (the ``/truth`` message, ``t`` on the sim's clock), once a capture period,
    just after the faults due at its time were applied (``run --with-sim`` logs it in the daemon's run).
    ``bus``: the modules' CAN bus (default: the lab's interface). The scenario's ``sim.faults`` are
    applied on the way (:class:`sim_plant.simulated_robot.UnsupportedFault` if the bus cannot produce one).
    """
    s = mission.scenario
    robot = SimulatedRobot.for_mission(mission, bus=bus)
    plant, server = robot.plant, robot.server
    assert server is not None  # for_mission gives the robot its QTM emulator
    try:
        await server.start()
    except BaseException:
        robot.close()
        raise
    if ready is not None:
        ready.set()
    LOG.info("sim: QTM on %s:%d, CAN %s", mission.lab.qtm.host, server.port, robot.bus_description)
    loop = asyncio.get_running_loop()
    installed = []
    if stop is None:
        stop = asyncio.Event()
        for sig in STOP_SIGNALS:
            with contextlib.suppress(RuntimeError, ValueError):  # not the main thread: the caller stops us
                loop.add_signal_handler(sig, stop.set)
                installed.append(sig)
    period = 1.0 / s.sim.mocap.capture_rate_hz
    substeps = max(1, int(round(period / plant.params.step_s)))
    hand_over = min(HAND_OVER_S, 0.25 * period)
    stats = SimStats()
    if live_view is not None:
        live_view.start_run(time.time_ns())
        live_view.write(ch.MISSION, ch.mission_message(mission), 0.0)
    start = time.monotonic()
    k = 0
    robot.capture()  # the first frame, at t = 0
    try:
        while not stop.is_set() and (duration_s is None or plant.t < duration_s):
            # The capture at plant.t leaves at its moment, as QTM's camera clock sends it; the work for the
            # next one waits a moment, so that beside the daemon (run --with-sim) it does not stand between
            # the pose and the daemon's tick.
            deadline = start + k * period
            await sleep_until(deadline, FRAME_CLOCK_SPIN_S)
            if time.monotonic() - deadline > period:
                stats.late_steps += 1
            stats.frames += robot.publish()
            await sleep_until(deadline + hand_over, FRAME_CLOCK_SPIN_S)
            robot.tick_modules(plant.t)  # the references that came in so far act from this capture on
            if live_view is not None or on_truth is not None:
                truth = robot.truth(plant.t)
                if live_view is not None:
                    live_view.write(ch.TRUTH, truth, plant.t)
                if on_truth is not None:
                    on_truth(truth)
            robot.step(substeps)
            k += 1
    finally:
        stats.sim_time_s = plant.t
        for sig in installed:
            loop.remove_signal_handler(sig)
        await server.stop()
        robot.close()
    return stats
