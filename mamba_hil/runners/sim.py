"""``mamba-hil sim``: the plant, the emulated modules and the emulated QTM server on the wall clock.

The robot as the daemon sees it over the configured CAN bus (vcan0 by default) and the QTM protocol on
loopback: run ``mamba-hil sim`` and ``mamba-hil run`` as two processes (or on two machines sharing a
CAN bus) for the hardware-in-the-loop setup. The simulated robot takes its step once a mocap capture
period, ticked by the run loop on the wall clock (:class:`mamba_hil.runners.run_loop.WallClock`);
SIGINT/SIGTERM/SIGHUP end it.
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
from mamba_hil.runners.run_loop import Tick, WallClock, tick_until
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
    late_steps: int = 0  # steps after which whole capture periods had passed (those were skipped)


async def run_sim(mission: Mission, *, bus=None, duration_s: float | None = None,
                  stop: asyncio.Event | None = None, ready: asyncio.Event | None = None,
                  live_view=None, on_truth: Callable[[dict], None] | None = None) -> SimStats:
    """Serve the simulated robot until ``stop`` is set, ``duration_s`` passes or a signal arrives.

    ``ready`` is set once the QTM emulator listens (an OSError is raised if it cannot).
    SIGINT/SIGTERM/SIGHUP are handled only when the sim owns its stop (no ``stop`` given): embedded beside the
    daemon (``mamba-hil run --with-sim``) the signals are the daemon's, whichever task starts first.
    ``live_view`` (:class:`mamba_hil.live_view.LiveView`) gets the mission and the plant's truth;
    ``on_truth`` gets the truth too (the ``/truth`` message, ``t`` on the sim's clock), once a capture period,
    just before the robot's step at its time (``run --with-sim`` logs it in the daemon's run).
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
    hand_over = min(HAND_OVER_S, 0.25 * period)
    clock = WallClock(period, FRAME_CLOCK_SPIN_S)
    stats = SimStats()
    if live_view is not None:
        live_view.start_run(time.time_ns())
        live_view.write(ch.MISSION, ch.mission_message(mission), 0.0)

    async def moment(tick: Tick) -> None:
        # The captures due by now leave at their moment, as QTM's camera clock sends them; the robot's step
        # waits a moment, so that beside the daemon (run --with-sim) it does not stand between the pose and
        # the daemon's tick: the references that came in so far act from this capture on.
        stats.frames += robot.publish()
        await sleep_until(clock.monotonic_at(tick.t) + hand_over, FRAME_CLOCK_SPIN_S)
        if live_view is not None or on_truth is not None:
            truth = robot.truth(plant.t)
            if live_view is not None:
                live_view.write(ch.TRUTH, truth, plant.t)
            if on_truth is not None:
                on_truth(truth)
        robot.step(tick.t, tick.t + period)

    try:
        await tick_until(clock, moment, lambda: stop.is_set() or (duration_s is not None and plant.t >= duration_s))
    finally:
        stats.sim_time_s, stats.late_steps = plant.t, clock.late_ticks
        for sig in installed:
            loop.remove_signal_handler(sig)
        await server.stop()
        robot.close()
    return stats
