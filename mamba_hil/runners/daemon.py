"""``mamba-hil run``: the real-time topside daemon.

Configure (open the joint bus, the mocap link and zenoh), then the run of :mod:`mamba_hil.runners.run_loop`
over the :class:`RealTimeClock` (50 Hz deadlines on the monotonic clock), until the robot is stopped
or aborted; then a run folder with the log, the summary and the plots. One run per
process, or, with ``persist``, one run per ``arm`` command while the process holds the robot straight.

Signals: SIGINT/SIGTERM/SIGHUP ask for an orderly stop, a second one aborts to zero references at once.
The tick schedule is phase-locked to the mocap stream (aligned on the first poses, then a slow,
bounded slew of the deadlines), so the tick after a pose follows it closely: low pose-to-reference
latency without breaking the period. The joint bus is read while the loop waits for a deadline, so a
burst of status frames does not stand between a pose and its references.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import signal
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from mamba_core.config import Mission
from mamba_hil.precise_sleep import sleep_until
from mamba_hil.rt_process import freeze_heap, use_fifo_scheduler, use_normal_scheduler
from mamba_hil.run_log import log_channels as ch
from mamba_hil.runners.daemon_core import DaemonCore
from mamba_hil.runners.run_loop import Tick, drive, tick_until
from mamba_hil.service_notify import ServiceNotifier
from mamba_hil.stop_signals import STOP_SIGNALS
from mamba_hil.telemetry import TelemetryFeed
from mamba_hil.timebase import TimeBase
from mamba_vocabulary import Command
from mamba_vocabulary.samples import PoseSample

if TYPE_CHECKING:
    from drivers.qtm_mocap import QtmMocap

LOG = logging.getLogger("mamba_hil.runners.daemon")

SPIN_S = 0.0015  # the last part of each wait is spent yielding to the event loop, not on its timer
PHASE_TARGET_S = 0.0001  # wanted delay from the end of a pose's expected handling to the next deadline
HANDLING_POSES = 8  # a pose's handling (the guidance) is expected to take the least of the last this many
POSE_WAIT_FRACTION = 0.05  # a tick due with its pose not in yet waits up to this part of a period for it
PHASE_SLEW_S = 0.0002  # largest shift of the schedule per pose: bounds the period jitter it adds
PHASE_REACQUIRE_S = 1.0  # after a gap this long without poses, the next ones re-align the schedule at once
PHASE_ACQUIRE_POSES = 3  # poses that align the schedule at once (each may make one period uneven)
PHASE_GAIN = 0.3  # share of a pose's phase error corrected at once: averages the arrival jitter over a few poses
OVERRUN_FRACTION = 0.1  # a tick starting later than this part of a period after its deadline overran it


@dataclass(frozen=True)
class RealTimeOptions:
    """How the process runs (mamba_hil.rt_process): the benchmark toggles each."""

    gc_freeze: bool = True  # gc.freeze() when a run starts
    fifo_priority: int | None = None  # SCHED_FIFO priority of the event loop's thread (None: SCHED_OTHER)
    busy_wait: bool = False  # spin through the whole wait for a deadline (one core kept busy) instead of sleeping
    loop_cpu: int | None = None  # the CPU reserved for the loop's process (rt_process.reserve_cpu_for_loop), if any


@dataclass
class DaemonResult:
    run_dir: Path
    summary: dict
    exit_code: int


class PhaseLock:
    """Shifts the tick schedule towards 'shortly after each pose': at once on the first poses after
    the schedule (re)started or after a gap of ``PHASE_REACQUIRE_S`` (the very first pose of a stream
    is often late), then slowly, so the period stays steady. It also knows when the next pose is due
    (one stream interval after the last), so that a tick can wait a moment for a late one. The target
    is the end of the pose's handling: its arrival plus the least handling time of the last few poses
    (a slow one, such as the run's first, does not move the schedule)."""

    def __init__(self, period: float) -> None:
        self.period = period
        self.shift = 0.0
        self._last_arrival = -math.inf
        self._interval = math.inf  # between the last two poses, s
        self._handling: deque[float] = deque(maxlen=HANDLING_POSES)
        self._acquired = 0  # poses aligned at once since the last reset

    def on_pose(self, arrival: float, next_deadline: float, handled: float | None = None) -> None:
        """A pose that arrived at ``arrival`` and whose handling ended at ``handled`` (default: at once)."""
        self._handling.append(0.0 if handled is None else max(0.0, handled - arrival))
        error = (next_deadline - arrival - min(self._handling) - PHASE_TARGET_S) % self.period
        if error > self.period / 2:
            error -= self.period
        gap = arrival - self._last_arrival
        if gap > PHASE_REACQUIRE_S:
            self._acquired = 0
            self._interval = math.inf
        else:
            self._interval = gap
        self._last_arrival = arrival
        if self._acquired < PHASE_ACQUIRE_POSES:
            self._acquired += 1
            self.shift = -error
        else:
            self.shift = max(-PHASE_SLEW_S, min(PHASE_SLEW_S, -PHASE_GAIN * error))

    def take(self) -> float:
        shift, self.shift = self.shift, 0.0
        return shift

    def pose_due(self, deadline: float) -> bool:
        """Whether the stream's next pose belongs to the tick of ``deadline``: due within half a period
        of it (a stream that stopped, or one slower than the ticks, is not waited for at other ticks)."""
        return abs(self._last_arrival + self._interval - deadline) < self.period / 2

    def reset(self) -> None:
        """The schedule started anew (or skipped periods): align it at the next poses."""
        self.shift = 0.0
        self._acquired = 0


class RealTimeClock:
    """Ticks on the monotonic clock: sleeps to each deadline, running ``meanwhile`` (the joint bus's
    reading: work off the tick's path) while it waits; the schedule is phase-locked to the poses."""

    def __init__(self, period: float, meanwhile: Callable[[], object], busy_wait: bool = False) -> None:
        self.period = period
        self.spin_s = period if busy_wait else SPIN_S  # spinning all the way keeps the core's caches on the loop
        self.phase = PhaseLock(period)
        self.pose_wait_s = POSE_WAIT_FRACTION * period
        self._meanwhile = meanwhile
        self._poses = 0  # poses since the last tick
        self.pose_waits = 0  # ticks that waited for a late pose
        self.late_poses = 0  # poses that came during such a wait (the others: lost, or later still)
        self.origin = time.monotonic()  # control time 0 (the start of the current run)
        self.restart()

    def now(self) -> float:
        """The control time: s since the run's start."""
        return time.monotonic() - self.origin

    def start_run(self) -> TimeBase:
        """A run starts now: its control time counts from here, its log times from the wall clock now."""
        start_epoch_ns, self.origin = time.time_ns(), time.monotonic()
        return TimeBase(start_epoch_ns, self.now)

    def restart(self) -> None:
        """A new schedule: the first deadline one period from now."""
        self.next_deadline = time.monotonic() + self.period
        self._last_start: float | None = None
        self.phase.reset()

    def on_pose(self, arrival: float) -> None:
        """A pose arrived at ``arrival`` (monotonic) and has just been handled."""
        self.phase.on_pose(arrival, self.next_deadline, time.monotonic())
        self._poses += 1

    async def next_tick(self) -> Tick:
        await sleep_until(self.next_deadline, self.spin_s, self._meanwhile)
        if not self._poses and self.phase.pose_due(self.next_deadline):
            # Its pose is late: a moment's wait (that tick's period longer by as much) instead of the
            # pose's waiting a whole period for the next tick.
            self.pose_waits += 1
            await sleep_until(self.next_deadline + self.pose_wait_s, self.pose_wait_s, self._meanwhile,
                              until=lambda: self._poses > 0)
            self.late_poses += self._poses > 0
        # One more turn: a pose written to the socket during the last one (the in-process sim) is read in
        # this turn's I/O callbacks, which run after this task resumes: without it, it would wait a period.
        await asyncio.sleep(0)
        self._poses = 0
        start = time.monotonic()
        tick = Tick(start - self.origin, None if self._last_start is None else start - self._last_start,
                    start - self.next_deadline)
        self._last_start = start
        return tick

    def ticked(self, tick: Tick) -> None:
        self.next_deadline += self.period + self.phase.take()
        if self.next_deadline < time.monotonic():  # missed whole periods: do not try to catch up
            self.next_deadline = time.monotonic() + self.period
            self.phase.reset()

    def overran(self, tick: Tick, compute: float) -> bool:
        return tick.late > OVERRUN_FRACTION * self.period or compute > self.period


class _Daemon:
    """The open links and the run in progress; callbacks route to the current run's core."""

    def __init__(self, mission: Mission, runs_dir: Path, joint_bus, link, options: RealTimeOptions,
                 live_view=None, notifier=None, on_run: Callable[[DaemonCore], None] | None = None,
                 figures: bool = True) -> None:
        self.mission = mission
        self.figures = figures  # whether each run's figures are drawn at its end
        self.on_run = on_run  # told of each run's core as it begins (run --with-sim logs the plant's truth in it)
        self.options = options
        self.live_view = live_view  # mamba_hil.live_view.LiveView, or None
        self.notifier = notifier  # mamba_hil.service_notify.ServiceNotifier (under systemd), or None
        self.runs_dir = runs_dir
        self.joint_bus = joint_bus
        self.link = link
        self.mocap: QtmMocap | None = None
        self.core: DaemonCore | None = None
        self.clock = RealTimeClock(1.0 / mission.scenario.control.rate_hz, joint_bus.poll, options.busy_wait)
        self.signals = 0
        self.exit_requested = False
        self.arm_requested = asyncio.Event()

    def _running_core(self) -> DaemonCore | None:
        """The core of the run in progress (None between runs)."""
        core = self.core
        return core if core is not None and not core.loop.lifecycle.finished else None

    def on_pose(self, sample: PoseSample, source: str) -> None:
        if self.core is not None:
            arrival = time.monotonic()
            self.core.on_pose(sample, source)
            self.clock.on_pose(arrival)

    def on_obstacles(self, frame) -> None:
        if self.core is not None:
            self.core.on_obstacles(frame)

    def state(self) -> str:
        """The lifecycle state of the run in progress, or ``idle`` between runs."""
        core = self._running_core()
        return core.loop.state.value if core is not None else "idle"

    def on_command(self, command) -> bool:
        """Route a command; whether it was accepted."""
        core = self._running_core()
        if core is not None:
            return core.on_command(command)
        if command.name == Command.ARM:
            self.arm_requested.set()
            return True
        LOG.info("between runs: %r ignored (only arm starts a new run)", command.name)
        return False

    def on_sensed(self, message) -> None:
        core = self._running_core()
        if core is not None:
            core.on_sensed(message)

    def on_mission(self, request):
        """Route a mission change (``ctl mission``); the reply says whether it was accepted and, if not, why.
        During a run it applies at the next safe point; between the runs of a ``--persist`` daemon, to the next."""
        from drivers.wire_json import CommandReply
        from mamba_core.config import ConfigError
        from mamba_hil.mission_change import MissionChange, changed_mission

        core = self._running_core()
        if core is not None:
            accepted, reason = core.on_mission(request)
        else:
            try:
                self.mission = changed_mission(self.mission, MissionChange(request.path, request.obstacles, request.id,
                                                                           request.source or "mission"), None)
                accepted, reason = True, None
                LOG.info("mission change %s accepted: it applies to the next run", request.id or "")
            except ConfigError as exc:
                accepted, reason = False, str(exc)
        return CommandReply("mission", accepted, self.state(), request.id, None if reason is None else _reply_text(reason))

    def on_signal(self, signum: int) -> None:
        name = signal.Signals(signum).name
        core = self._running_core()
        if core is not None:
            self.signals += 1
            core.loop.command(Command.STOP if self.signals == 1 else Command.ABORT, core.clock(), origin=name)
        else:
            self.exit_requested = True
            self.arm_requested.set()

    async def _hold_straight_until(self, done: Callable[[], bool]) -> None:
        """Zero references at the loop rate until ``done()``."""
        self.clock.restart()
        await tick_until(self.clock, self._hold_straight, done)

    async def run_once(self, in_thread_finish: bool) -> DaemonResult:
        self.arm_requested.clear()  # an arm sent during the previous run's finish does not count twice
        base = self.clock.start_run()
        observers = tuple(o for o in (self.notifier, TelemetryFeed(self.link)) if o is not None)
        core = self.core = DaemonCore.in_new_run_folder(self.mission, self.runs_dir, self.joint_bus, base,
                                                        telemetry=self.link, observers=observers,
                                                        live_view=self.live_view, figures=self.figures)
        if self.on_run is not None:
            self.on_run(core)
        self.signals = 0
        wall0, cpu0 = time.monotonic(), time.process_time()
        if self.options.gc_freeze:
            freeze_heap()  # what exists now lives for the whole run: keep it out of the collector's scans
        capture = self._qtm_capture(core)
        try:
            self.clock.restart()
            await drive(core, self.clock)
        finally:
            wall, cpu = time.monotonic() - wall0, time.process_time() - cpu0
            extra = {}
            if capture is not None:  # saved while zero references keep going out
                saving = asyncio.ensure_future(capture.finish(f"{core.run_dir.name}.qtm"))
                await self._hold_straight_until(saving.done)
                extra["qtm_capture"] = saving.result()
            extra |= {
                "mocap": vars(self.mocap.stats) if self.mocap else None,
                "late_poses": {"waits": self.clock.pose_waits, "caught": self.clock.late_poses},
                "process": {"wall_s": round(wall, 3), "cpu_s": round(cpu, 3), "cpu_fraction": round(cpu / wall, 4),
                            "gc_freeze": self.options.gc_freeze, "busy_wait": self.options.busy_wait,
                            "loop_cpu": self.options.loop_cpu,
                            "scheduler": "fifo" if os.sched_getscheduler(0) == os.SCHED_FIFO else "other"},
            }

            def finish() -> dict:
                use_normal_scheduler()  # the plots are no real-time work
                return core.finish(extra)

            if in_thread_finish:  # keep zero references going out while the plots are drawn
                finishing = asyncio.get_running_loop().run_in_executor(None, finish)
                await self._hold_straight_until(finishing.done)
                summary = await finishing
            else:
                with contextlib.suppress(Exception):
                    self.joint_bus.send_references([0.0] * self.mission.robot.n_joints)
                summary = finish()
        # the state the run ended in (the answer to P/status queries until the next run's telemetry), then
        # the summary (also the answer to P/summary queries)
        self.mission = core.loop.mission  # a change applied during the run holds for the next
        self.link.publish_telemetry("status", core.status())
        self.link.publish_telemetry("summary", summary)
        return DaemonResult(core.run_dir, summary, summary["outcome"]["exit_code"])

    def _qtm_capture(self, core: DaemonCore):
        """``lab.qtm.capture``: a QTM measurement starting beside the run (drivers/qtm_capture.py)."""
        qtm = self.mission.lab.qtm
        if not qtm.capture:
            return None
        from drivers.qtm_capture import QtmCapture, RunCapture
        from mamba_core.driver_specs import qtm_driver_spec

        capture = RunCapture(QtmCapture(qtm_driver_spec(qtm), qtm.password),
                             lambda m: core.outputs.write(ch.QTM_CAPTURE, {"t": core.clock(), **m}, core.clock()))
        capture.start()
        return capture

    def _hold_straight(self, tick: Tick) -> None:
        if self.notifier is not None:
            self.notifier.watchdog()
        self.joint_bus.poll()
        self.joint_bus.send_references([0.0] * self.mission.robot.n_joints)

    async def wait_for_arm(self) -> bool:
        """Between runs: zero references at the loop rate until ``arm`` (True) or a signal (False)."""
        self.core = None
        LOG.info("run ended: holding straight; 'mamba-hil ctl arm' starts the next run, SIGTERM exits")
        await self._hold_straight_until(lambda: self.arm_requested.is_set() or self.exit_requested)
        self.arm_requested.clear()
        return not self.exit_requested


def _reply_text(reason: str) -> str:
    """A refusal's reason as a reply carries it: one line of at most 256 characters."""
    text = " ".join(reason.split())
    return text if len(text) <= 256 else text[:253] + "..."


async def run_daemon(mission: Mission, runs_dir: Path | None = None, *, bus=None, persist: bool = False,
                     options: RealTimeOptions = RealTimeOptions(), live_view=None,
                     on_run: Callable[[DaemonCore], None] | None = None, figures: bool = True) -> DaemonResult:
    """Run the mission against the configured (or the given python-can) bus until it ends.

    With ``persist`` the daemon stays up after a run, holding the robot straight, and an ``arm``
    command starts the next run (a new run folder); a signal between runs ends it. ``live_view``
    (:class:`mamba_hil.live_view.LiveView`) streams every run. ``on_run(core)`` is called as each run
    begins, with its :class:`DaemonCore` (on the event loop's thread). Without ``figures`` no run draws
    its figures (``mamba-hil plot RUN_DIR`` draws them from the log).
    """
    from drivers.joint_bus import JointBus
    from drivers.qtm_mocap import QtmMocap
    from drivers.zenoh_link import ZenohLink
    from mamba_core.driver_specs import can_channel, joint_bus_spec, qtm_driver_spec
    from mamba_hil.zenoh_session import command_answer, session_spec

    lab = mission.lab
    loop = asyncio.get_running_loop()
    joint_bus = JointBus(joint_bus_spec(mission.robot), can_channel(lab.can), bus=bus)
    try:  # a taken port is the end: commands would reach whichever process owns it
        link = ZenohLink(session_spec(lab.zenoh), dispatch=loop.call_soon_threadsafe)
    except BaseException:
        joint_bus.close()
        raise
    daemon = _Daemon(mission, runs_dir or Path(lab.runs_dir), joint_bus, link, options, live_view,
                     ServiceNotifier.from_environment(), on_run, figures)
    for sig in STOP_SIGNALS:
        loop.add_signal_handler(sig, daemon.on_signal, sig)
    try:
        link.subscribe_commands(daemon.on_command)
        link.declare_daemon()
        link.serve_commands(lambda command: command_answer(command, daemon.state, daemon.on_command))
        link.serve_missions(daemon.on_mission)
        if lab.sensed_obstacles.slots:  # a sonar or camera node's obstacles (zenoh.access_control.obstacle_sources)
            link.subscribe_sensed_obstacles(daemon.on_sensed)
        if lab.pose_source == "zenoh":
            link.subscribe_poses(lambda s: daemon.on_pose(s, "zenoh"))
        else:
            daemon.mocap = QtmMocap(qtm_driver_spec(lab.qtm),
                                    on_pose=lambda p: daemon.on_pose(p, "qtm"), on_obstacles=daemon.on_obstacles)
            await daemon.mocap.start()
        if options.fifo_priority is not None:  # after the links started their own threads: those stay normal
            problem = use_fifo_scheduler(options.fifo_priority)
            if problem is not None:
                LOG.warning("%s; running without real-time priority", problem)
        result = await daemon.run_once(in_thread_finish=persist)
        while persist and await daemon.wait_for_arm():
            result = await daemon.run_once(in_thread_finish=True)
    finally:
        if daemon.notifier is not None:
            daemon.notifier.stopping()
        for sig in STOP_SIGNALS:
            loop.remove_signal_handler(sig)
        if daemon.mocap is not None:
            await daemon.mocap.stop()
        link.close()
        joint_bus.close()
        use_normal_scheduler()
    return result
