"""The daemon's wiring for one run: control loop, joint bus, run log and telemetry, ticked from outside.

The real-time runner (:mod:`mamba_hil.runners.daemon`) ticks it on the monotonic clock; the lockstep demo
ticks it on the simulated clock. Either way the same code talks to the same drivers.

A run whose log is lost (a full disk, its writer gone: :attr:`mamba_hil.run_log.log_writer.LogWriter.failure`) is not
driven on blind: the loss is a fault with ``control.fault_response.log_lost`` (stop by default). What
cannot be written at the end (the summary, the figures, the CAN capture) is one line in the service log
each; the summary keeps room on the disk from the run's start (:func:`mamba_hil.run_log.run_folder.reserve_summary`).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Protocol

import numpy as np

from drivers.can_capture import FrameLog
from mamba_core.config import Mission
from mamba_hil.control_loop import ControlLoop, JointCommand, ModuleHealth
from mamba_hil.processes import log_process
from mamba_hil.run_log import log_channels as ch
from mamba_hil.run_log import run_folder
from mamba_hil.run_log.log_writer import BatchSink, LogWriter
from mamba_hil.run_log.run_outputs import HeldOutputs, Observer, RunOutputs
from mamba_hil.startup import StartupError
from mamba_hil.timebase import TimeBase
from mamba_vocabulary import FaultKind
from mamba_vocabulary.samples import PoseSample

LOG = logging.getLogger(__name__)
TELEMETRY_EVERY = 5  # ticks between status telemetry messages (10 Hz at 50 Hz)
FRESH_STATUS_PERIODS = 2.5  # a measured angle older than this many status periods is not judged (stuck joints)


class Telemetry(Protocol):
    """Where telemetry goes besides the log (drivers.zenoh_link.ZenohLink)."""

    def publish_telemetry(self, topic: str, payload: dict) -> bool: ...


class TimingStats:
    """Loop timing: periods, compute times and deadline overruns (all seconds)."""

    def __init__(self, period: float) -> None:
        self.period = period
        self.periods: list[float] = []
        self.computes: list[float] = []
        self.latencies: list[float] = []
        self.overruns = 0

    def add(self, period: float | None, compute: float, overrun: bool) -> None:
        if period is not None:
            self.periods.append(period)
        self.computes.append(compute)
        self.overruns += int(overrun)

    def summary(self) -> dict:
        def pct(values: list[float], q: float) -> float | None:
            return round(float(np.percentile(values, q)) * 1e3, 4) if values else None

        jitter = [abs(p - self.period) for p in self.periods]
        return {
            "ticks": len(self.computes),
            "overruns": self.overruns,
            "period_ms_p50": pct(self.periods, 50),
            "jitter_ms_p99": pct(jitter, 99),
            "jitter_ms_max": pct(jitter, 100),
            "compute_ms_p50": pct(self.computes, 50),
            "compute_ms_p99": pct(self.computes, 99),
            "pose_to_refs_ms_p50": pct(self.latencies, 50),
            "pose_to_refs_ms_p99": pct(self.latencies, 99),
        }


class DaemonCore:
    def __init__(
        self,
        mission: Mission,
        run_dir: Path,
        bus,  # drivers.joint_bus.JointBus (duck-typed so the core does not import python-can)
        time_base: TimeBase,
        telemetry: Telemetry | None = None,
        observers: Sequence[Observer] = (),
        live_view: BatchSink | None = None,
        figures: bool = True,
    ) -> None:
        self.mission = mission
        self.run_dir = Path(run_dir)
        self.bus = bus
        self.time_base = time_base
        self.clock = time_base.clock  # the run's control time, s from its start
        self.telemetry = telemetry
        self.figures = figures  # whether the run's figures are drawn at its end (mamba-hil plot draws them later)
        self.recorder = LogWriter(self.run_dir / "run.mcap", start_epoch_ns=time_base.start_epoch_ns,
                                  frame_log=FrameLog,  # (this and draw_figures: on one core)
                                  draw_figures=log_process.draw_figures if figures else None,
                                  mirror=live_view)  # the live view gets the log's records as the writer does
        self.outputs = RunOutputs(self.recorder, observers)  # the recorder, the service log, the observers
        self.outputs.write(ch.MISSION, ch.mission_message(mission), self.clock())
        # can.log on the MCAP's clock (Unix time, the run's start + t): an in-process bus hands its frames to
        # the log writer's process, any other bus is read by a capture thread of this process
        can_log = self.run_dir / run_folder.CAN_LOG_NAME
        log_clock = lambda: time_base.epoch_ns(self.clock()) * 1e-9  # noqa: E731 - the Unix time of the MCAP
        handed_over = bus.hand_over_capture(log_clock)
        if handed_over is not None:
            self.recorder.open_can_log(can_log, handed_over)
        else:
            bus.start_capture(can_log, log_clock)
        self._held = HeldOutputs(self.outputs)  # the loop's messages, written once its references are out
        self.loop = ControlLoop(mission, sink=self._held)
        self.timing = TimingStats(1.0 / mission.scenario.control.rate_hz)
        bus.take_received()  # statuses from before this run (a persistent daemon between runs) are not its own
        # When the first pose since the last tick arrived, on the wall clock: pose -> references is the
        # daemon's own work and waiting, which a simulated clock (lockstep) cannot see.
        self._pending_pose_arrival: float | None = None
        self._vertical_refs = [0.0] * sum(1 for m in mission.robot.modules if m.axis == "vertical")
        self._ticks = 0
        self._log_lost = False
        self.last_command: JointCommand | None = None

    @classmethod
    def in_new_run_folder(cls, mission: Mission, runs_dir: Path, bus, time_base: TimeBase,
                          telemetry: Telemetry | None = None, observers: Sequence[Observer] = (),
                          live_view: BatchSink | None = None, figures: bool = True) -> "DaemonCore":
        """A run folder under ``runs_dir`` with the run's configuration, and the core that logs into it; a
        StartupError (one line) if the folder cannot be written."""
        try:
            run_dir = run_folder.create(runs_dir, mission.name)
            run_folder.reserve_summary(run_dir)
            run_folder.write_config(run_dir, mission)
        except OSError as exc:
            raise StartupError(f"cannot write a run folder in {runs_dir}: {exc.strerror or exc}: "
                               "free some space there or choose another runs directory") from None
        return cls(mission, run_dir, bus, time_base, telemetry, observers, live_view, figures)

    # ----- inputs ----------------------------------------------------------------------------
    def on_pose(self, sample: PoseSample, source: str = "qtm") -> None:
        now = self.clock()
        self.loop.on_pose(sample, now, source)
        if self._pending_pose_arrival is None:
            self._pending_pose_arrival = time.perf_counter()

    def on_obstacles(self, frame) -> None:
        """A mocap frame's obstacle bodies (drivers.qtm_mocap, ``on_obstacles``)."""
        self.loop.on_obstacles(frame, self.clock())

    def on_sensed(self, message) -> None:
        """A sensor node's obstacles from zenoh (mamba_vocabulary.samples.SensedObstacles)."""
        self.loop.on_sensed(message, self.clock(), time.time())

    def on_mission(self, request) -> tuple[bool, str | None]:
        """A mission change from zenoh (drivers.wire_json.MissionRequest): whether it was accepted (it applies at
        the next safe point), else why not."""
        from mamba_hil.mission_change import MissionChange

        reason = self.loop.request_mission(MissionChange(request.path, request.obstacles, request.id,
                                                         request.source or "mission"), self.clock())
        return reason is None, reason

    def on_command(self, command) -> bool:
        """A command from zenoh (drivers.wire_json.CommandRequest) or the command line; whether it was accepted."""
        return self.loop.command(command.name, self.clock(), origin="zenoh")

    # ----- the tick --------------------------------------------------------------------------
    def _log_module_status(self, now: float) -> None:
        """One /module_status message with every status frame received since the last one (columns:
        half the size and the encoding time of one object per frame)."""
        received = self.bus.take_received()
        if received:
            bus_to_run = self.clock() - self.bus.clock()  # the bus stamps on its own (process) clock
            c = dict(zip(received[0]._fields, zip(*received, strict=True), strict=True))  # field -> its column (named tuples)
            self.outputs.write(ch.MODULE_STATUS, {
                "t": now,
                "node_id": list(c["node_id"]),
                "rx_t": [seen + bus_to_run for seen in c["last_seen"]],
                "sequence": list(c["sequence"]),
                "angle": [ch.finite_or_none(angle) for angle in c["angle"]],
                "temperature_c": [ch.finite_or_none(temperature) for temperature in c["temperature_c"]],
                "enabled": list(c["enabled"]),
                "mode": list(c["mode"]),
                "leak": [FaultKind.LEAK in faults for faults in c["faults"]],
                "faults": [sorted(faults) for faults in c["faults"]],
                "applied_counter": list(c["applied_counter"]),
            }, now)

    def health(self) -> ModuleHealth:
        timeout = self.mission.scenario.control.module_timeout_s
        fresh = self.bus.joint_angle_ages() <= FRESH_STATUS_PERIODS / self.mission.robot.can.status_rate_hz
        return ModuleHealth(self.bus.joint_angles(), tuple(self.bus.silent_modules(timeout)), self.bus.faulty_modules(),
                            fresh)

    def tick(self, now: float) -> JointCommand:
        """One control period on the module status read so far: the runner reads the bus while it waits
        for the deadline (``bus.poll``), and what came in the last moment is read here, after the
        references are out, so that a burst of status frames never delays them."""
        if self.recorder.failure is not None and not self._log_lost:
            self._log_lost = True
            self.loop.lose_log(now, self.recorder.failure)
        command = self.loop.tick(now, self.health())
        sent = self.bus.send_references(command.horizontal, command.enable)
        if self._pending_pose_arrival is not None:
            self.timing.latencies.append(time.perf_counter() - self._pending_pose_arrival)
            self._pending_pose_arrival = None
        # Bookkeeping after the references are out: off the latency path.
        self._held.release()
        self.bus.poll()
        self.outputs.write(ch.JOINT_REFS, {"t": now, "enable": command.enable, "horizontal": sent,
                                            "vertical": self._vertical_refs}, now)
        self._log_module_status(now)
        self.recorder.add_can_frames(self.bus.take_captured())
        self.last_command = command
        self._ticks += 1
        if self.telemetry is not None and self._ticks % TELEMETRY_EVERY == 0:
            self.telemetry.publish_telemetry("status", self.status())
        return command

    def record_timing(self, now: float, period: float | None, compute: float, overrun: bool) -> None:
        self.timing.add(period, compute, overrun)
        self.outputs.write(ch.LOOP_TIMING, {"t": now, "period": period if period is not None else 0.0,
                                             "compute": compute, "overruns": self.timing.overruns}, now)

    def status(self) -> dict:
        step = self.loop.last_step
        return {
            "state": self.loop.state.value,
            "stop_reason": self.loop.stop_reason,
            "mode": step.mode if step else None,
            "phi0": step.phi0 if step else 0.0,
            "cross_track": step.cross_track if step else None,
            "pose_age_s": _finite(self.loop.pose_age(self.clock())),
            "overruns": self.timing.overruns,
            "references": self.last_command.horizontal.tolist() if self.last_command else [],
            "mission_changes": list(self.loop.recent_verdicts),
        }

    # ----- the end of a run ------------------------------------------------------------------
    def finish(self, extra: dict | None = None) -> dict:
        """Close the log, write summary.json; the plots are drawn from the log alone (by the log writer)."""
        self._held.release()
        self.recorder.add_can_frames(self.bus.take_captured())
        self.outputs.close(figures_dir=self.run_dir if self.figures else None)  # the writer draws them next
        try:
            captured = self.bus.stop_capture()
        except OSError as exc:  # a capture of this process (not an in-process bus) on a full disk
            LOG.error("the CAN capture %s is incomplete: %s", self.run_dir / run_folder.CAN_LOG_NAME, exc.strerror or exc)
            captured = None
        summary = {
            "scenario": self.mission.name,
            **self.loop.summary.result(),
            **self.loop.ending(),
            "loop_timing": self.timing.summary(),
            "poses": self.loop.stats.poses,
            "poses_rejected": self.loop.stats.poses_rejected,
            "guidance_updates": self.loop.stats.guidance_updates,
            "bus": dict(vars(self.bus.stats)),
            "can_log_frames": captured if self.recorder.can_frames is None else self.recorder.can_frames,
            "log_counts": dict(self.recorder.counts),
            "log_view_errors": self.outputs.errors + self.recorder.view_errors,
            "log_lost": self.recorder.failure,
            **({"mission_changes": self.loop.mission_changes} if self.loop.mission_changes else {}),
            **(extra or {}),
        }
        summary["outcome"] = self.loop.judge(summary).as_dict()
        try:
            run_folder.write_summary(self.run_dir, summary)
        except OSError as exc:
            LOG.error("%s could not be written: %s", self.run_dir / run_folder.SUMMARY_NAME, exc.strerror or exc)
        if self.figures and self.recorder.wait_for_figures() is None and self.recorder.failed:  # no writer: here
            try:
                log_process.draw_figures(str(self.run_dir))
            except (OSError, ValueError) as exc:  # the disk that lost the log, or a log too short to draw
                LOG.error("the run's figures could not be drawn: %s", getattr(exc, "strerror", None) or exc)
        return summary


def _finite(value: float) -> float | None:
    return value if math.isfinite(value) else None
