"""The simulated field run in one process: plant, emulated modules, emulated QTM and the daemon.

Everything talks through the real drivers and codecs: the joint bus over python-can's API on the
project's synchronous in-process interface (``drivers.inprocess_bus``; frames from the DBC), the
poses over the QTM real-time protocol on loopback TCP (the emulator's packets read by qtm-rt).
In lockstep (the default) the simulated clock advances only once
the daemon has processed each tick, so a run is as fast as the machine allows and deterministic; with
``realtime`` the loop also waits for the wall clock.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import can

from mamba_core.config import Mission
from mamba_core.config.lab import QtmSpec
from mamba_hil.control_loop import run_time_limit_s
from mamba_hil.run_log import log_channels as ch
from mamba_hil.runners.daemon_core import DaemonCore
from mamba_hil.runners.run_loop import Tick, drive
from mamba_hil.runners.true_course import TrueCourse
from mamba_hil.timebase import LOCKSTEP_START_EPOCH_NS, TimeBase
from sim_plant.simulated_robot import SimulatedRobot

SETTLE_YIELDS = 3  # event-loop turns without a new packet before a tick's poses count as delivered


@dataclass
class FieldRunResult:
    run_dir: Path
    summary: dict


async def _deliver(packets_read: Callable[[], int], streamed: int) -> None:
    """Let the event loop run until the driver has read the ``streamed`` data packets the emulator sent so
    far (one turn or two: TCP on loopback keeps their order), or, where some never count (a packet
    the driver's framing refused), until no new one came in ``SETTLE_YIELDS`` turns."""
    quiet, seen = 0, packets_read()
    for _ in range(200):
        if seen >= streamed:
            return
        await asyncio.sleep(0)
        now = packets_read()
        quiet = quiet + 1 if now == seen else 0
        seen = now
        if quiet >= SETTLE_YIELDS:
            return


class LockstepClock:
    """The simulated time: each tick first hands the simulated robot's captures to the emulated QTM and
    lets the poses be read from loopback, then runs ``before_tick``, so the daemon's tick at ``t`` sees the
    world as it is at that moment; after the tick ``after_tick`` runs and the robot takes its step at ``t``
    (the modules answer the tick's references, the plant moves on by one period). The first tick is at 0.
    With ``realtime`` each tick also waits for the wall clock."""

    def __init__(self, mission: Mission, robot: SimulatedRobot, packets_read: Callable[[], int], *,
                 realtime: bool = False) -> None:
        s = mission.scenario
        self.period = 1.0 / s.control.rate_hz
        self.t = 0.0
        self.ticks = 0
        self.before_tick: Callable[[float], None] | None = None
        self.after_tick: Callable[[float], None] | None = None
        self._robot = robot
        self._packets_read = packets_read  # the data packets the daemon's QTM driver has read
        self._streamed = 0  # the server's packets_streamed at the last delivery
        self._realtime = realtime
        self._wall0: float | None = None
        self._last_wall: float | None = None  # in realtime: when the previous tick began, on the wall clock

    def __call__(self) -> float:
        """The clock callable of the daemon's components."""
        return self.t

    def now(self) -> float:
        return self.t

    async def next_tick(self) -> Tick:
        period: float | None = self.period
        if self._realtime:  # the period the loop really had, so the summary's jitter is the wall clock's
            if self._wall0 is None:
                self._wall0 = time.perf_counter()
            await asyncio.sleep(max(0.0, self._wall0 + self.t - time.perf_counter()))
            wall, last = time.perf_counter(), self._last_wall
            period, self._last_wall = (None if last is None else wall - last), wall
        self.t = self.ticks * self.period
        self._robot.publish()
        server = self._robot.server
        assert server is not None  # for_mission gives the robot its QTM emulator
        if server.packets_streamed != self._streamed:  # poses on their way: let them arrive
            self._streamed = server.packets_streamed
            await server.drain()
            await _deliver(self._packets_read, server.packets_streamed)
        else:  # nothing sent since the last delivery: one turn for whatever else the event loop has
            await asyncio.sleep(0)
        if self.before_tick is not None:
            self.before_tick(self.t)
        return Tick(self.t, period)

    def ticked(self, tick: Tick) -> None:
        if self.after_tick is not None:
            self.after_tick(tick.t)
        self._robot.step(tick.t, tick.t + self.period)
        self.ticks += 1

    def overran(self, tick: Tick, compute: float) -> bool:
        return False  # the simulated time waits for the daemon


def _loopback_robot(mission: Mission, bus: can.BusABC) -> tuple[SimulatedRobot, QtmSpec]:
    """The mission's simulated robot on ``bus``, its QTM emulator on a free loopback port, and that
    emulator's spec (the daemon's driver connects to it). Nobody is to discover this run's own emulator:
    runs side by side (sweeps, fault campaigns, the test suite's workers) would each try to bind the
    discovery port."""
    mocap = mission.scenario.sim.mocap
    qtm_spec = mission.lab.qtm.model_copy(update={"host": "127.0.0.1", "port": 0})
    private = mocap.model_copy(update={"server": mocap.server.model_copy(update={"discovery_port": None})})
    return SimulatedRobot.for_mission(mission, bus=bus, qtm_spec=qtm_spec, mocap_sim=private), qtm_spec


async def field_run(
    mission: Mission,
    runs_dir: Path,
    *,
    realtime: bool = False,
    progress: Callable[[float], None] | None = None,
    on_tick: Callable[[float, DaemonCore, SimulatedRobot], None] | None = None,
    live_view=None,
    figures: bool = True,
) -> FieldRunResult:
    """Run the mission to its end.

    The scenario's ``sim.faults`` are applied by the simulated robot (:mod:`sim_plant.simulated_robot`).
    ``on_tick(t, core, robot)`` runs before each daemon tick (an operator's command, say).
    ``live_view`` (:class:`mamba_hil.live_view.LiveView`) streams the run. Log times start at the
    fixed lockstep epoch, in ``realtime`` at the wall clock. Without ``figures`` the run folder has no
    figures (a sweep's or a campaign's runs, which keep only the summary or the log).
    """
    from drivers.inprocess_bus import InProcessBus
    from drivers.joint_bus import JointBus
    from drivers.qtm_mocap import QtmMocap
    from mamba_core.driver_specs import can_channel, inprocess_pair, joint_bus_spec, qtm_driver_spec

    sim_bus, daemon_bus = inprocess_pair(mission.lab.can)
    robot, qtm_spec = _loopback_robot(mission, sim_bus)
    plant, server = robot.plant, robot.server
    assert server is not None  # for_mission gives the robot its QTM emulator
    clock = LockstepClock(mission, robot, lambda: mocap.stats.received, realtime=realtime)  # mocap: below
    joint_bus = JointBus(joint_bus_spec(mission.robot), can_channel(mission.lab.can), bus=daemon_bus, clock=clock)
    base = TimeBase(time.time_ns() if realtime else LOCKSTEP_START_EPOCH_NS, clock)
    start_s = base.start_epoch_ns * 1e-9
    # Frames stamped with the log's Unix time of the simulated moment: the capture writes them unchanged.
    assert isinstance(sim_bus, InProcessBus) and isinstance(daemon_bus, InProcessBus)  # interface="inprocess"
    sim_bus.clock = daemon_bus.clock = lambda: start_s + clock.t
    core = DaemonCore.in_new_run_folder(mission, runs_dir, joint_bus, base, live_view=live_view, figures=figures)
    truth = TrueCourse(core.loop)
    progress_every = int(1.0 / clock.period)

    def before_tick(t: float) -> None:
        truth.check_finite(t, plant.is_finite(), plant.t)
        if on_tick is not None:
            on_tick(t, core, robot)
        joint_bus.poll()  # what the real-time clock does while it waits for the deadline

    def after_tick(t: float) -> None:
        truth.add(t, plant.cm, core.loop.last_step)
        core.outputs.write(ch.TRUTH, robot.truth(t), t)
        if progress is not None and clock.ticks % progress_every == 0:
            progress(t)

    clock.before_tick, clock.after_tick = before_tick, after_tick

    def on_pose(sample) -> None:
        core.on_pose(sample, "qtm")

    await server.start()
    mocap = QtmMocap(qtm_driver_spec(qtm_spec, port=server.port),
                     on_pose=on_pose, on_obstacles=core.on_obstacles)
    await mocap.start()
    wall0 = time.perf_counter()
    try:
        await drive(core, clock, until=run_time_limit_s(mission.scenario))
    finally:
        await mocap.stop()
        await server.stop()
        wall = time.perf_counter() - wall0
        summary = core.finish({
            **truth.result(),  # the plant's true CM decides; the daemon's own estimate is kept beside it
            "estimated": core.loop.summary.result(),
            "sim_time_s": round(clock.t, 3),
            "wall_time_s": round(wall, 3),
            "sim_wall_ratio": round(clock.t / wall, 2) if wall > 0 else None,
            "mocap": vars(mocap.stats),
            **robot.stats(),
        })
        robot.close()
        joint_bus.close()
        sim_bus.shutdown()
        daemon_bus.shutdown()
    return FieldRunResult(core.run_dir, summary)
