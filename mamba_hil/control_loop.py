"""The daemon's control logic, free of I/O: poses and module health in, joint references out.

The same object runs in the real-time daemon, in the lockstep demo and in tests; the caller supplies
the time (``now``, on the daemon's monotonic clock or the simulated clock) and moves data to and from
the wires. Every decision is logged through the sink (the run recorder, telemetry, or both).

Safety properties held here, whatever the input:
* every reference leaves clamped to the joint limits and slew-limited (an abort goes to zero at once):
  at most one period's worth of the slew limit a tick, and after a gap in the loop (the process
  stopped) from the reference the modules' watchdog has put in force meanwhile;
* a pose that is invalid, non-finite, or one the robot cannot have made (:mod:`mamba_hil.pose_judge`:
  on the daemon's clock and the mocap's, speed, yaw rate, innovation) never reaches the guidance;
* no valid pose for ``pose_timeout_s`` holds phi0 = 0 (straight), for ``pose_lost_timeout_s`` stops;
  poses that keep coming but are all implausible for ``pose_timeout_s``, or that stand still while the
  robot swims, are a mocap fault (``control.mocap_fault_response``);
* a silent, leaking, hot or faulted module, a joint that does not follow its reference (stuck), a
  measured angle beyond the joint limit plus its margin, or a mean gap to the reference beyond what the
  servo can hold, stops or aborts the run, per ``control.fault_response``; such angles never reach the
  CM estimate (the reference in force stands in for them);
* a non-finite estimate (or plant, reported by a simulator through :meth:`ControlLoop.fail`) aborts at once.

Every stop carries a :class:`mamba_vocabulary.Stop`: its reason (whether that is a fault, the exit
status) and a detail; the run log's ``/state`` reason is the stop's readable text.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from mamba_core.body_geometry import estimate_links
from mamba_core.config import ConfigError, Mission, ScenarioConfig
from mamba_hil.gait import clamp_references, lateral_undulation
from mamba_hil.guidance_controller import ControlStep, GuidanceController
from mamba_hil.joint_motion import JointMotionMonitor
from mamba_hil.lifecycle import Lifecycle
from mamba_hil.mission_change import MIN_INTERVAL_S, MissionChange, changed_mission, unsafe_now
from mamba_hil.obstacle_tracker import ObstacleTracker
from mamba_hil.obstacles import ObstacleState, any_moving, known_states
from mamba_hil.path import PolylinePath
from mamba_hil.pose_judge import FROZEN_WINDOW_S, FrozenWatch, PoseJudge
from mamba_hil.run_log import log_channels as ch
from mamba_hil.sensed_obstacles import SensedStore
from mamba_hil.summary import Outcome, RunSummary, judge
from mamba_vocabulary import Command, FaultKind, LostObstacleResponse, MissionVerdict, Mode, State, Stop, StopReason
from mamba_vocabulary.samples import ObstacleFrame, PoseSample, SensedObstacles

MAX_LOGGED_CHANGES = 100  # mission changes kept for summary.json (each one is on /faults too)
RECENT_VERDICTS = 4  # the latest mission changes' verdicts in the daemon's status (ctl mission waits for its own)
RUN_ALLOWANCE_S = 60.0  # on top of duration_s, for a simulated run's time limit: waiting, start and stop ramps


def run_time_limit_s(scenario: ScenarioConfig) -> float:
    """The longest a simulated run of ``scenario`` may take (a backstop: its lifecycle ends it first)."""
    return scenario.duration_s + RUN_ALLOWANCE_S


class Sink(Protocol):
    def write(self, channel: str, message: dict[str, Any], t: float) -> object: ...


class NullSink:
    def write(self, channel: str, message: dict[str, Any], t: float) -> None:
        return None


@dataclass(frozen=True)
class ModuleHealth:
    """What the joint bus knows about the modules at one moment."""

    joint_angles: np.ndarray  # measured phi_1..phi_{N-1}, NaN where never heard
    silent: tuple[int, ...] = ()  # configured node IDs not heard within the module timeout
    faults: Mapping[int, frozenset[str]] = field(default_factory=dict)  # node ID (0: the bus) -> active FaultKind values
    fresh: np.ndarray | None = None  # per joint: measured just now (None: all are); stale ones are not judged stuck


@dataclass(frozen=True)
class JointCommand:
    horizontal: np.ndarray  # phi references, rad, clamped
    enable: bool


@dataclass
class LoopStats:
    poses: int = 0
    poses_rejected: int = 0
    guidance_updates: int = 0
    commands_refused: int = 0
    ticks: int = 0


def _fault_detail(node: int, kind: FaultKind) -> str:
    """``module 3: leak``; node 0 is the bus itself (drivers.joint_bus.BUS_NODE): ``CAN bus: bus off``."""
    return f"module {node}: {kind.text}" if node else f"CAN bus: {kind.text}"


class ControlLoop:
    def __init__(self, mission: Mission, sink: Sink | None = None) -> None:
        self.mission = mission
        self.sink: Sink = sink or NullSink()
        s, r = mission.scenario, mission.robot
        self.control = s.control
        self.gait = s.gait
        self.n_joints = r.n_joints
        self.limit = r.joints.limit_rad
        self.plausible_angle = r.joints.plausible_rad
        self.max_tracking_error = r.servo.max_tracking_error_rad
        self.max_rate = r.joints.max_rate_rad_s
        self.watchdog = r.module_watchdog
        self.lifecycle = Lifecycle()
        self.guidance = GuidanceController.from_mission(mission)
        self.summary = RunSummary.for_mission(mission, self.guidance.path)
        # Where the obstacles are at control time ``now``: None while they all stand still (the paper's case,
        # computed as ever); the scenario's tracks on this loop's clock when some move (the simulated runs move
        # them on the same clock); the tracker of motion-capture bodies where the lab names obstacle bodies.
        # Obstacles a sensor node publishes (lab.sensed_obstacles): after the mission's, one slot each.
        self.obstacle_tracker: ObstacleTracker | None = None
        self.obstacle_source: Callable[[float], Sequence[ObstacleState | None]] | None = None
        if any(ob.body is not None for ob in mission.obstacles):
            self.obstacle_tracker = ObstacleTracker(mission.obstacles, mission.lab.qtm.obstacles)
        sensed = mission.lab.sensed_obstacles
        self.sensed: SensedStore | None = (
            SensedStore(sensed, s.guidance.r_m_margin, s.guidance.current.speed_m_s) if sensed.slots else None)
        self._set_obstacle_source()
        # Mission changes at run time (mamba_hil.mission_change): the one waiting for a safe point, what became of
        # each (summary.json mission_changes), who follows them (a simulator's truth), the robot's last CM.
        self._pending: tuple[Mission, MissionChange, float] | None = None
        self._last_request = -math.inf
        self.mission_changes: list[dict[str, Any]] = []
        self.recent_verdicts: deque[dict[str, Any]] = deque(maxlen=RECENT_VERDICTS)
        self.mission_listeners: list[Callable[[Mission, float], None]] = []
        self._last_cm: tuple[float, float] | None = None
        self.stats = LoopStats()
        self.stop: Stop | None = None
        self.last_step: ControlStep | None = None
        self._joint_angles = np.zeros(self.n_joints)
        self._judge = PoseJudge(r.motion)
        self._frozen = FrozenWatch()
        self._refusals = 0  # implausible poses since the last accepted one
        self._refusal = ""  # why the last one was refused
        self._last_pose_arrival: float | None = None
        self._pose_warned = False
        self._phi0 = 0.0
        self._refs = np.zeros(self.n_joints)
        self._last_tick: float | None = None
        self._t_run = 0.0
        self._t_stop = 0.0
        self._scale_at_stop = 1.0
        self._active_faults: set[tuple[int, FaultKind]] = set()
        self._t_wait = 0.0
        stuck = s.control.stuck_joint
        self._motion = JointMotionMonitor(self.n_joints, max(2, round(stuck.window_s * s.control.rate_hz)),
                                          stuck.min_reference_range_rad, stuck.min_motion_ratio)
        self._joint_nodes = [m.node_id for m in r.horizontal_modules()]

    # ----- lifecycle -------------------------------------------------------------------------
    @property
    def state(self) -> State:
        return self.lifecycle.state

    @property
    def started(self) -> bool:
        """Whether this run ever reached the running state."""
        return any(tr.state == State.RUNNING for tr in self.lifecycle.history)

    @property
    def stop_reason(self) -> str | None:
        """The readable text of the stop (``summary.json`` ``stop_reason``), None while not stopping."""
        return None if self.stop is None else self.stop.text

    def ending(self) -> dict[str, Any]:
        """How the run ended, as every runner's ``summary.json`` gives it."""
        return {"final_state": self.state.value, "stop_reason": self.stop_reason,
                "stop": None if self.stop is None else self.stop.as_dict()}

    def judge(self, summary: dict[str, Any]) -> Outcome:
        """The verdict on this run from its ``summary`` (:func:`mamba_hil.summary.judge`)."""
        return judge(summary, self.stop, self.started)

    def _go(self, new: State, now: float, reason: str | Stop) -> bool:
        """Move to ``new``; a move into stopping, stopped or aborted gives its :class:`Stop` as ``reason``."""
        text = str(reason)
        tr = self.lifecycle.go(new, now, text)
        if tr is None:
            return False
        if new == State.RUNNING:
            self._t_run = now
            self._motion.reset()
        elif new == State.ABORTED or (new in (State.STOPPING, State.STOPPED) and self.stop is None):
            assert isinstance(reason, Stop), f"a stop without a Stop: {text}"
            self.stop = reason  # an abort is the last word, also on a stop under way
        if new == State.STOPPING:
            self._t_stop = now
            self._scale_at_stop = self._amplitude(now, State.RUNNING)
        elif new == State.WAIT:
            self._t_wait = now
            self.stop = None
        message = {"t": now, "state": new.value, "previous": tr.previous.value, "reason": text}
        if isinstance(reason, Stop):
            message["stop"] = reason.reason.value
        self.sink.write(ch.STATE, message, now)
        return True

    def start_waiting(self, now: float) -> None:
        """Configuration is done (the caller opened its links): wait for poses and modules."""
        self._go(State.WAIT, now, "configured")

    def command(self, name: Command | str, now: float, origin: str = "operator") -> bool:
        """arm / start / stop / abort; refused (and logged) when the state does not allow it."""
        state = self.state
        ok = False
        if name == Command.ABORT:
            ok = self._go(State.ABORTED, now, Stop(StopReason.OPERATOR_ABORT, origin))
        elif name == Command.STOP:
            target = State.STOPPING if state == State.RUNNING else State.STOPPED
            ok = (state not in (State.STOPPING, State.STOPPED, State.ABORTED)
                  and self._go(target, now, Stop(StopReason.OPERATOR_STOP, origin)))
        elif name == Command.START:
            ok = state == State.ARMED and self._go(State.RUNNING, now, f"start by {origin}")
        elif name == Command.ARM:
            ok = state in (State.STOPPED, State.ABORTED, State.CONFIGURE) and self._go(State.WAIT, now, f"arm by {origin}")
        if not ok:
            self.stats.commands_refused += 1
            self._fault(now, FaultKind.COMMAND_REFUSED, "info", None,
                        f"{str(name)!r} from {origin} refused in state {state.value}")
        return ok

    def fail(self, now: float, stop: Stop) -> None:
        """Abort at once on a state that cannot be trusted (a non-finite estimate or plant); once per run."""
        if self.lifecycle.finished:
            return
        self._fault(now, FaultKind.NON_FINITE, "abort", None, stop.text)
        self._go(State.ABORTED, now, stop)

    def lose_log(self, now: float, detail: str) -> None:
        """The run log can no longer be written: ``control.fault_response.log_lost`` (stop or abort); a run
        not yet moving just ends. Once per run; a stop under way keeps its reason."""
        if self.lifecycle.finished:
            return
        stop, response = Stop(StopReason.LOG_LOST, detail), self.control.fault_response.log_lost
        self._fault(now, FaultKind.LOG_LOST, response, None, stop.text)
        if response == Command.ABORT.value:
            self._go(State.ABORTED, now, stop)
        elif self.state != State.STOPPING:
            self._go(State.STOPPING if self.state == State.RUNNING else State.STOPPED, now, stop)

    def _fault(self, now: float, kind: str, severity: str, node: int | None, message: str) -> None:
        self.sink.write(ch.FAULTS, {"t": now, "kind": kind, "severity": severity, "node_id": node, "message": message}, now)

    # ----- poses -----------------------------------------------------------------------------
    def on_obstacles(self, frame: ObstacleFrame, now: float) -> None:
        """A mocap frame's obstacle bodies arrived at ``now`` (before that frame's pose)."""
        if self.obstacle_tracker is not None:
            self.obstacle_tracker.on_frame(frame, now)

    def _check_obstacles(self, now: float) -> None:
        """Obstacle bodies lost, found or teleporting: logged; a loss stops the run if ``on_lost`` is ``stop``."""
        tracker = self.obstacle_tracker
        if tracker is None:
            return
        tracker.check(now)
        changes, refused = tracker.take_changes()
        for t, name, speed in refused:
            self._fault(t, FaultKind.OBSTACLE_REFUSED, "warning", None,
                        f"obstacle {name}: a fix {speed:.3g} m/s away from the last refused (at most "
                        f"{tracker.spec.max_speed_m_s:g} m/s): held where it was")
        spec = tracker.spec
        for change in changes:
            where = f"({change.position[0]:.3f}, {change.position[1]:.3f})"
            if change.lost:
                severity = "warning" if spec.on_lost == LostObstacleResponse.HOLD else "stop"
                self._fault(change.t, FaultKind.OBSTACLE_LOST, severity, None,
                            f"obstacle {change.name} not tracked for {spec.lost_after_s:g} s: held at {where}")
                if spec.on_lost == LostObstacleResponse.STOP and self.state == State.RUNNING:
                    self._go(State.STOPPING, now, Stop(StopReason.MOCAP_FAULT,
                                                       f"obstacle {change.name} lost for {spec.lost_after_s:g} s"))
            else:
                self._fault(change.t, FaultKind.OBSTACLE_FOUND, "info", None, f"obstacle {change.name} tracked again at {where}")

    def _obstacles_missing(self) -> str | None:
        """Why the run may not arm for its obstacle bodies: one not seen yet, or (on_lost stop) one lost."""
        tracker = self.obstacle_tracker
        if tracker is None:
            return None
        unseen = tracker.unseen()
        if unseen:
            return f"obstacle bodies not seen: {', '.join(unseen)}"
        lost = tracker.lost() if tracker.spec.on_lost == LostObstacleResponse.STOP else []
        return f"obstacle bodies lost: {', '.join(lost)}" if lost else None

    def _set_obstacle_source(self) -> None:
        obstacles = self.mission.obstacles
        base: Callable[[float], Sequence[ObstacleState | None]] | None = None
        if self.obstacle_tracker is not None:
            base = self.obstacle_tracker.states
        elif any_moving(obstacles) or self.sensed is not None:
            base = lambda now: known_states(obstacles, now)  # noqa: E731
        sensed = self.sensed
        if sensed is not None and base is not None:
            mission_states = base
            base = lambda now: (*mission_states(now), *sensed.states(now))  # noqa: E731
        self.obstacle_source = base

    def on_sensed(self, message: SensedObstacles, now: float, wall_now: float) -> None:
        """A sensor node's obstacles (zenoh ``P/obstacles/sensed``) arrived at ``now`` (wall clock ``wall_now``)."""
        if self.sensed is not None:
            self.sensed.on_message(message, now, wall_now)

    def _check_sensed(self, now: float) -> None:
        if self.sensed is None:
            return
        self.sensed.expire(now)
        for t, kind, message in self.sensed.take_events():
            self._fault(t, kind, "warning" if kind == FaultKind.SENSED_OBSTACLE_REFUSED else "info", None, message)

    # ----- the mission changed at run time ---------------------------------------------------------
    def request_mission(self, change: MissionChange, now: float) -> str | None:
        """A mission change (``ctl mission``): validated as a config file against where the robot is now, then
        pending until a safe point (:meth:`_apply_pending_mission`). None: accepted; else why it is refused
        (logged on /faults; the run goes on as it was)."""
        reason = None
        if self.lifecycle.finished:
            reason = "the run has ended"
        elif now - self._last_request < MIN_INTERVAL_S:
            reason = f"too many mission changes: at most one every {MIN_INTERVAL_S:g} s"
        elif self._pending is not None:
            reason = f"a mission change (sent at t = {self._pending[2]:.2f} s) waits for a safe point already"
        self._last_request = now
        if reason is None:
            try:
                self._pending = (changed_mission(self.mission, change, self._last_cm), change, now)
            except ConfigError as exc:
                reason = str(exc)
        if reason is not None:
            self._mission_verdict(now, change, now, MissionVerdict.REFUSED, reason)
        return reason

    def _apply_pending_mission(self, now: float) -> None:
        """The pending change at a safe point: never while Mode 2 avoids an obstacle (the avoidance ends first);
        refused there if the robot is inside an r_s of the new obstacles where they are now."""
        if self._pending is None:
            return
        step = self.last_step
        if self.state in (State.RUNNING, State.STOPPING) and step is not None and step.mode == Mode.OBSTACLE_AVOIDANCE:
            return
        new, change, requested = self._pending
        self._pending = None
        tracker = self.obstacle_tracker
        seen: dict[str, tuple[float, float]] = {}  # a body where the tracker has it, the others on their tracks
        if tracker is not None:
            for ob, st in zip(self.mission.obstacles, tracker.states(now), strict=False):
                if ob.body is not None:
                    seen[ob.body] = st.position
        states = [ObstacleState(ob.name, seen[ob.body] if ob.body in seen else ob.position(now), None, ob.r_s, ob.r_m)
                  for ob in new.obstacles]
        why = unsafe_now(states, self._last_cm)
        if why is not None:
            self._mission_verdict(now, change, requested, MissionVerdict.REFUSED, f"at its safe point: {why}")
            return
        path_changed = new.scenario.path != self.mission.scenario.path
        self.mission = new
        path = PolylinePath(new.scenario.path.waypoints) if path_changed else None
        self.guidance.change(path, new.obstacles)
        self.summary.change(path, new.obstacles)
        if tracker is not None:
            tracker.rebind(new.obstacles)
        self._set_obstacle_source()
        change_info = self._mission_verdict(now, change, requested, MissionVerdict.APPLIED,
                                            f"{'path and ' if path_changed else ''}{len(new.obstacles)} obstacles")
        self.sink.write(ch.MISSION, {**ch.mission_message(new), "t": now, "change": change_info}, now)
        for listener in self.mission_listeners:
            listener(new, now)

    def _mission_verdict(self, now: float, change: MissionChange, requested: float, verdict: MissionVerdict,
                         detail: str) -> dict[str, Any]:
        info = {"id": change.id, "source": change.source, "requested_t": requested, "t": now, "verdict": verdict.value,
                "detail": detail}
        if len(self.mission_changes) < MAX_LOGGED_CHANGES:
            self.mission_changes.append(info)
        self.recent_verdicts.append(info)
        kind = FaultKind.MISSION_APPLIED if verdict == MissionVerdict.APPLIED else FaultKind.MISSION_REFUSED
        name = f"mission change {change.id}" if change.id else "mission change"
        self._fault(now, kind, "info", None, f"{name} from {change.source} {verdict.value}: {detail}")
        return info

    def on_pose(self, sample: PoseSample, now: float, source: str = "qtm") -> ControlStep | None:
        """A new mocap sample arrived at ``now``; runs the guidance when the robot is driven."""
        self.stats.poses += 1
        self.sink.write(ch.POSE, ch.pose_message(sample, now, source), now)
        if self.state not in (State.RUNNING, State.STOPPING) and self.pose_age(now) > self.control.pose_timeout_s:
            self._judge.reset()  # not driven and no pose lately: whatever comes next is the new baseline
        verdict = self._judge.judge(sample, now)
        if not verdict.accepted:
            self.stats.poses_rejected += 1
            if verdict.implausible:
                if self._refusals == 0:
                    self._fault(now, FaultKind.POSE_REFUSED, "warning", None, f"pose refused: {verdict.reason}")
                self._refusals += 1
                self._refusal = verdict.reason or ""
            return None
        if verdict.rebaselined:
            self._fault(now, FaultKind.POSE_REBASELINED, "info", None,
                        f"the mocap clock restarted (a new measurement): frame {sample.frame} at {sample.t:.3f} s")
        self._refusals = 0
        self._last_pose_arrival = now
        if self._pose_warned:
            self._pose_warned = False
            self._fault(now, FaultKind.POSE_RECOVERED, "info", None, "valid poses again")
        if self.state == State.RUNNING and self._amplitude(now, State.RUNNING) >= 1.0:
            if self._frozen.add(sample, now):
                self._mocap_fault(now, FaultKind.MOCAP_FROZEN,
                                  f"mocap frozen: the pose has not moved for {FROZEN_WINDOW_S:g} s while the robot swims")
                return None
        else:
            self._frozen.reset()
        r = self.mission.robot
        links = estimate_links(np.array([sample.x, sample.y]), sample.heading, self._joint_angles,
                               r.links.length_m, r.head_marker.offset_m)
        cm = links.cm
        if not np.all(np.isfinite(cm)):  # e.g. a finite pose so far out that the offsets overflow
            self.fail(now, Stop(StopReason.ESTIMATE_NON_FINITE, "CM"))
            return None
        self._last_cm = (float(cm[0]), float(cm[1]))
        self.sink.write(ch.CM, {"t": now, "x": float(cm[0]), "y": float(cm[1]), "heading": sample.heading,
                                "joint_angles": self._joint_angles.tolist()}, now)
        if self.state != State.RUNNING:
            return None
        obstacles = self.obstacle_source(now) if self.obstacle_source is not None else None
        step = self.guidance.update(sample.t, cm, sample.heading, obstacles)
        if not (math.isfinite(step.phi0) and math.isfinite(step.cross_track)):
            self.fail(now, Stop(StopReason.ESTIMATE_NON_FINITE, "guidance output"))
            return None
        self.stats.guidance_updates += 1
        self.last_step = step
        self._phi0 = step.phi0
        self.summary.add(now, cm, step, obstacles=obstacles)
        if obstacles is not None:
            self.sink.write(ch.OBSTACLES, ch.obstacles_message(now, obstacles), now)
        avoided = obstacles[step.obstacle] if obstacles is not None and step.obstacle is not None else None
        obstacle = (avoided.name if avoided is not None
                    else self.mission.obstacles[step.obstacle].name if step.obstacle is not None else None)
        self.sink.write(
            ch.GUIDANCE,
            {"t": now, "mode": step.mode, "obstacle": obstacle, "segment": step.segment, "cross_track": step.cross_track,
             "theta_ref_raw": step.theta_ref_raw, "theta_ref_smoothed": step.theta_ref_smoothed,
             "theta_ref_filtered": step.theta_ref_filtered, "theta_ref_rate": step.theta_ref_rate,
             "switched": step.switched, "current_estimate": list(step.current_estimate), "ilos_offset": step.ilos_offset,
             "crab": step.crab},
            now,
        )
        self.sink.write(
            ch.CONTROL,
            {"t": now, "phi0": step.phi0, "heading": step.heading, "heading_rate": step.heading_rate,
             "heading_error": step.heading_error},
            now,
        )
        if step.finished:
            self._go(State.STOPPING, now, Stop(StopReason.PATH_END))
        return step

    def pose_age(self, now: float) -> float:
        return math.inf if self._last_pose_arrival is None else now - self._last_pose_arrival

    def _mocap_fault(self, now: float, kind: FaultKind, detail: str) -> None:
        """A pose stream that cannot be trusted: the configured response (an orderly stop by default)."""
        response = self.control.mocap_fault_response
        self._fault(now, kind, response, None, detail)
        stop = Stop(StopReason.MOCAP_FAULT, detail)
        if response == "abort":
            self._go(State.ABORTED, now, stop)
        elif self.state == State.RUNNING:
            self._go(State.STOPPING, now, stop)

    # ----- modules ---------------------------------------------------------------------------
    def _check_modules(self, now: float, health: ModuleHealth) -> None:
        angles = np.asarray(health.joint_angles, dtype=float)
        known = np.isfinite(angles)
        with np.errstate(invalid="ignore"):
            implausible = known & ~(np.abs(angles) <= self.plausible_angle)
        believed = known & ~implausible
        responses = self.control.fault_response
        worst: tuple[str, str] | None = None
        # Before arming, silence is what the wait is for, not a fault.
        watching = self.state in (State.ARMED, State.RUNNING, State.STOPPING)
        current: set[tuple[int, FaultKind]] = {(n, FaultKind.MODULE_SILENT) for n in health.silent} if watching else set()
        current |= {(n, FaultKind(f)) for n, faults in health.faults.items() for f in faults}
        current |= {(self._joint_nodes[j], FaultKind.JOINT_ANGLE_IMPLAUSIBLE) for j in implausible.nonzero()[0]}
        if self.state in (State.RUNNING, State.STOPPING):
            fresh = np.ones(self.n_joints, bool) if health.fresh is None else np.asarray(health.fresh, bool)
            self._motion.add(self._refs, np.where(fresh & believed, angles, np.nan))
            current |= {(self._joint_nodes[j], FaultKind.JOINT_STUCK) for j in self._motion.stuck()}
            off_track = self._motion.off_track(self.max_tracking_error)
            current |= {(self._joint_nodes[j], FaultKind.JOINT_TRACKING_ERROR) for j in off_track}
            believed[off_track] = False
        # The estimate takes the angles the daemon believes; for the others the reference in force stands in
        # (the servo follows it), and a joint never heard keeps what it had.
        self._joint_angles = np.where(believed, angles, np.where(known, self._refs, self._joint_angles))
        for node, kind in sorted(current - self._active_faults):
            response = getattr(responses, kind, responses.other)
            self._fault(now, kind, response, node or None, _fault_detail(node, kind))
            if worst is None or response == "abort":
                worst = (response, _fault_detail(node, kind))
        for node, kind in sorted(self._active_faults - current):
            self._fault(now, kind.cleared, "info", node or None, f"{_fault_detail(node, kind)} cleared")
        self._active_faults = current
        if worst is not None and not self.lifecycle.finished:
            response, detail = worst
            stop = Stop(StopReason.MODULE_FAULT, detail)
            if response == "abort":
                self._go(State.ABORTED, now, stop)
            elif self.state == State.RUNNING:
                self._go(State.STOPPING, now, stop)
            elif self.state == State.ARMED:  # not moving yet: back to waiting until the fault clears
                self._go(State.WAIT, now, detail)

    # ----- the periodic tick -----------------------------------------------------------------
    def _amplitude(self, now: float, state: State) -> float:
        if state == State.RUNNING:
            ramp = self.control.start_ramp_s
            return 1.0 if ramp <= 0 else min(1.0, (now - self._t_run) / ramp)
        if state == State.STOPPING:
            return self._scale_at_stop * max(0.0, 1.0 - (now - self._t_stop) / self.control.stop_ramp_s)
        return 0.0

    def _advance_lifecycle(self, now: float, health: ModuleHealth) -> None:
        c = self.control
        state = self.state
        age = self.pose_age(now)
        if state == State.CONFIGURE:
            self.start_waiting(now)
        elif state == State.WAIT:
            all_heard = not health.silent and bool(np.all(np.isfinite(health.joint_angles)))
            missing = self._obstacles_missing()
            if age <= c.pose_timeout_s and all_heard and not self._active_faults and missing is None:
                self._go(State.ARMED, now, "poses valid and every module reporting")
            elif now - self._t_wait > c.wait_timeout_s:
                if age > c.pose_timeout_s:
                    why = "no valid pose"
                elif all_heard and not self._active_faults and missing is not None:
                    why = missing
                else:
                    why = "modules not all reporting"
                self._go(State.STOPPED, now, Stop(StopReason.WAIT_TIMEOUT, why))
        elif state == State.ARMED:
            if age > c.pose_timeout_s or health.silent or self._obstacles_missing() is not None:
                self._go(State.WAIT, now, "lost poses, modules or obstacle bodies while armed")
            elif c.auto_start:
                self._go(State.RUNNING, now, "auto start")
        elif state == State.RUNNING:
            if age > c.pose_timeout_s and self._refusals:
                self._mocap_fault(now, FaultKind.MOCAP_IMPLAUSIBLE, f"mocap implausible: {self._refusals} poses refused "
                                  f"in {c.pose_timeout_s:g} s, the last: {self._refusal}")
            elif age > c.pose_lost_timeout_s:
                self._go(State.STOPPING, now, Stop(StopReason.POSE_LOST, f"{c.pose_lost_timeout_s:g} s"))
            elif age > c.pose_timeout_s and not self._pose_warned:
                self._pose_warned = True
                self._fault(now, FaultKind.POSE_TIMEOUT, "warning", None,
                            f"no valid pose for {c.pose_timeout_s:g} s: holding straight")
            elif now - self._t_run >= self.mission.scenario.duration_s:
                self._go(State.STOPPING, now, Stop(StopReason.DURATION_REACHED))
        elif state == State.STOPPING and self._amplitude(now, State.STOPPING) <= 0.0:
            assert self.stop is not None  # set on the way into stopping
            self._go(State.STOPPED, now, self.stop)

    def _held_references(self, gap: float) -> np.ndarray:
        """The references in force at the modules ``gap`` s after the last ones were sent: those, while their
        watchdog holds them (``robot.module_watchdog``), then zero, or (limp) wherever the joints are."""
        w = self.watchdog
        if gap <= w.reference_timeout_s + w.hold_s:
            return self._refs
        return np.zeros(self.n_joints) if w.then == "zero" else clamp_references(self._joint_angles, self.limit)

    def tick(self, now: float, health: ModuleHealth) -> JointCommand:
        """One control period: watchdogs, lifecycle, the gait; returns the references to send."""
        self.stats.ticks += 1
        self._check_modules(now, health)
        self._check_obstacles(now)
        self._check_sensed(now)
        self._apply_pending_mission(now)
        self._advance_lifecycle(now, health)
        state = self.state
        scale = self._amplitude(now, state)
        if state in (State.RUNNING, State.STOPPING) and scale > 0.0:
            phi0 = 0.0 if self.pose_age(now) > self.control.pose_timeout_s else self._phi0
            g = self.gait
            target = lateral_undulation(now - self._t_run, g.alpha_rad, g.omega_rad_s, g.delta_rad, scale * phi0,
                                        self.n_joints, amplitude_scale=scale)
        else:
            target = np.zeros(self.n_joints)
        target = clamp_references(target, self.limit)
        if state == State.ABORTED:
            refs = target
        else:
            gap = 0.0 if self._last_tick is None else max(now - self._last_tick, 0.0)
            # A reference step a tick is what the servo follows within that tick: never more than one period's
            # worth, whatever time has passed; after a gap the slew starts from what the modules hold by now.
            step = self.max_rate * min(gap, 1.0 / self.control.rate_hz)
            held = self._held_references(gap)
            refs = clamp_references(held + np.clip(target - held, -step, step), self.limit)
        self._refs = refs
        self._last_tick = now
        return JointCommand(refs, enable=True)
