"""The project's vocabulary: every name that more than one part of the stack uses, as an enum.

Why a package of its own, at the bottom of the import graph: the names here are shared by the
daemon's core (``mamba_hil``: the control loop, the lifecycle, the run log), by the drivers (the
command names on the zenoh wire, the fault bits of the CAN status frame) and by the plant simulator
(fault injection, campaigns). The core must not import the drivers and the drivers must not import
the daemon, so neither may own them; this package imports nothing of the project and everyone may
import it. The one plain-data pose sample that the mocap drivers deliver and the core consumes sits beside them,
in :mod:`mamba_vocabulary.samples`, and the one angle convention, the wrap to (-pi, pi] that the core and the
QTM driver share, in :mod:`mamba_vocabulary.angles`, for the same reason. Wire formats stay with their drivers
(the DBC maps its signal names onto :class:`FaultKind`, ``drivers.wire_json`` encodes :class:`Command`); only
the names live here.

The members are ``str`` (or ``int``) enums: they compare equal to, hash like and serialise as the
plain values that the run logs, summaries, zenoh messages and config files have always held.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum, StrEnum


class ExitCode(IntEnum):
    """The process exit status of every ``mamba-hil`` command (the README's table is checked against it)."""

    description: str

    def __new__(cls, value: int, description: str) -> "ExitCode":
        obj = int.__new__(cls, value)
        obj._value_ = value
        obj.description = description
        return obj

    OK = 0, "the run did its job (path end reached), or an operator stopped it in order; other commands: success"
    FAULT = 1, "the run stopped on a fault: a module fault, poses lost, a non-finite plant or estimate"
    USAGE = 2, "configuration or usage error: nothing ran"
    ABORTED = 3, "aborted by the operator (abort command, or a second signal)"
    NOT_STARTED = 4, "the run never started: no valid poses or not every module reporting within the wait timeout"
    INCOMPLETE = 5, "the run ended before the path end (its duration ran out)"
    R_S_VIOLATED = 6, "the CM entered an obstacle's safe radius r_s (whatever else happened)"
    REFUSED = 7, "ctl: the daemon refused the command, or its access control dropped it"
    NO_DAEMON = 8, "ctl: no daemon answers on the lab file's zenoh endpoints"
    INTERRUPTED = 130, "interrupted (Ctrl-C) before a run began"


class State(StrEnum):
    """The daemon's lifecycle states (transitions: :mod:`mamba_hil.lifecycle`)."""

    CONFIGURE = "configure"
    WAIT = "wait"  # for valid poses and every configured module
    ARMED = "armed"
    RUNNING = "running"  # gait and guidance act
    STOPPING = "stopping"  # gait winds down to a straight, still robot
    STOPPED = "stopped"
    ABORTED = "aborted"  # zero references at once


class Command(StrEnum):
    """What an operator (zenoh ``<prefix>/cmd``, ``mamba-hil ctl``, a signal) may tell the daemon."""

    ARM = "arm"
    START = "start"
    STOP = "stop"
    ABORT = "abort"


class Mode(IntEnum):
    """The guidance mode of Kohl et al. (Algorithm 1)."""

    PATH_FOLLOWING = 1
    OBSTACLE_AVOIDANCE = 2


class MovingObstacleMethod(StrEnum):
    """How the guidance treats an obstacle that moves (``guidance.moving_obstacles.method``, docs/guidance.md)."""

    RELATIVE = "relative"  # Algorithm 1 and the circle of (4) in the obstacle's frame (relative velocity)
    FROZEN = "frozen"  # the paper's law around where the obstacle is now, as if it stood there


class LostObstacleResponse(StrEnum):
    """What a run does when an obstacle tracked by motion capture is lost (``lab.qtm.obstacles.on_lost``)."""

    HOLD = "hold"  # the obstacle held where it was last seen, flagged; the run goes on
    STOP = "stop"  # the run stops in order (a mocap fault)


class MissionVerdict(StrEnum):
    """What became of a mission change sent at run time (``mamba-hil ctl mission``, ``/mission`` ``change``)."""

    PENDING = "pending"  # valid: waits for the next safe point (never inside Mode 2 of an obstacle in range)
    APPLIED = "applied"  # in force from the ``/mission`` message's ``t``
    REFUSED = "refused"  # not applied: the reason says why


class FaultKind(StrEnum):
    """The ``kind`` of a ``/faults`` log entry. The module faults each have a ``control.fault_response``."""

    is_module_fault: bool
    status_bit: bool  # reported by the module itself in its CAN status frame

    def __new__(cls, value: str, is_module_fault: bool = False, status_bit: bool = False) -> "FaultKind":
        obj = str.__new__(cls, value)
        obj._value_ = value
        obj.is_module_fault = is_module_fault
        obj.status_bit = status_bit
        return obj

    # reported by the modules (CAN status bits; drivers/mamba_joints.dbc)
    LEAK = "leak", True, True
    OVER_TEMPERATURE = "over_temperature", True, True
    REFERENCE_TIMEOUT = "reference_timeout", True, True
    WATCHDOG_FALLBACK = "watchdog_fallback", True, True
    REFERENCE_REJECTED = "reference_rejected", True, True
    # found by the daemon
    MODULE_SILENT = "module_silent", True  # no status frame within control.module_timeout_s
    JOINT_STUCK = "joint_stuck", True  # the measured angle does not follow the reference (mamba_hil.joint_motion)
    POSE_TIMEOUT = "pose_timeout"  # no valid pose for control.pose_timeout_s: holding straight
    POSE_RECOVERED = "pose_recovered"
    NON_FINITE = "non_finite"  # the plant or the estimate became NaN/inf
    COMMAND_REFUSED = "command_refused"  # a command the state does not allow
    LOG_REJECTED = "log_rejected"  # a message the run log refused (mamba_hil.run_log.recording)
    # loop integrity (issue 23): joint angles and poses judged by what the robot can do
    JOINT_ANGLE_IMPLAUSIBLE = "joint_angle_implausible", True  # measured beyond the joint limit + its margin
    JOINT_TRACKING_ERROR = "joint_tracking_error", True  # mean reference - measurement beyond what the servo allows
    POSE_REFUSED = "pose_refused"  # a pose the daemon found implausible (the first of a run of them)
    POSE_REBASELINED = "pose_rebaselined"  # the mocap clock restarted (a new QTM measurement): judged afresh
    MOCAP_FROZEN = "mocap_frozen"  # the pose does not move while the robot swims
    MOCAP_IMPLAUSIBLE = "mocap_implausible"  # poses keep coming, none of them one the robot can have made
    # found by the daemon's CAN driver (drivers.joint_bus): the references do not reach a module, or any
    REFERENCES_MISSED = "references_missed", True  # the interface refused them for the module's watchdog timeout
    BUS_OFF = "bus_off", True  # the CAN interface went bus-off (an error frame with CAN_ERR_BUSOFF); node 0: the bus
    LOG_LOST = "log_lost"  # the run log cannot be written (a full disk, a file-size limit, its writer gone)
    # obstacles tracked as motion-capture bodies (issue 26)
    OBSTACLE_LOST = "obstacle_lost"  # an obstacle body not tracked for lab.qtm.obstacles.lost_after_s: held where last seen
    OBSTACLE_FOUND = "obstacle_found"  # a lost obstacle body tracked again
    OBSTACLE_REFUSED = "obstacle_refused"  # an obstacle body's fix that moved it faster than it can move (a teleport)
    # the mission changed at run time (issue 26)
    MISSION_REFUSED = "mission_refused"  # a mission change refused on arrival or at its safe point (the reason)
    MISSION_APPLIED = "mission_applied"  # a mission change in force (also a /mission message)
    # obstacles a sensor node publishes on zenoh (lab.sensed_obstacles, issue 26)
    SENSED_OBSTACLE_ADDED = "sensed_obstacle_added"  # a new one held in a free slot
    SENSED_OBSTACLE_DROPPED = "sensed_obstacle_dropped"  # not sensed for stale_after_s: its slot freed
    SENSED_OBSTACLE_REFUSED = "sensed_obstacle_refused"  # a flood, a stale stamp, too uncertain, large or fast, no slot

    @property
    def cleared(self) -> str:
        """The ``kind`` logged when a module fault goes away."""
        return f"{self.value}_cleared"

    @property
    def text(self) -> str:
        return self.value.replace("_", " ")

    @classmethod
    def module_faults(cls) -> tuple["FaultKind", ...]:
        return tuple(k for k in cls if k.is_module_fault)


class StopReason(StrEnum):
    """Why a run ended: whether that is a fault, and the exit status it gives the process.

    The value is the stable name (``summary.json`` ``stop.reason``); ``template`` makes the readable
    text of the run log and the summary's ``stop_reason`` from the stop's detail.
    """

    exit_code: ExitCode
    is_fault: bool
    template: str

    def __new__(cls, value: str, exit_code: ExitCode, is_fault: bool, template: str) -> "StopReason":
        obj = str.__new__(cls, value)
        obj._value_ = value
        obj.exit_code = exit_code
        obj.is_fault = is_fault
        obj.template = template
        return obj

    PATH_END = "path_end", ExitCode.OK, False, "path end reached"
    OPERATOR_STOP = "operator_stop", ExitCode.OK, False, "stop by {detail}"
    OPERATOR_ABORT = "operator_abort", ExitCode.ABORTED, False, "abort by {detail}"
    DURATION_REACHED = "duration_reached", ExitCode.INCOMPLETE, False, "duration reached"
    WAIT_TIMEOUT = "wait_timeout", ExitCode.NOT_STARTED, True, "wait timeout: {detail}"
    MODULE_FAULT = "module_fault", ExitCode.FAULT, True, "{detail}"
    POSE_LOST = "pose_lost", ExitCode.FAULT, True, "pose lost for {detail}"
    ESTIMATE_NON_FINITE = "estimate_non_finite", ExitCode.FAULT, True, "estimate not finite: {detail}"
    PLANT_NON_FINITE = "plant_non_finite", ExitCode.FAULT, True, "plant state not finite: {detail}"
    MOCAP_FAULT = "mocap_fault", ExitCode.FAULT, True, "{detail}"  # frozen or implausible poses (issue 23)
    LOG_LOST = "log_lost", ExitCode.FAULT, True, "run log lost: {detail}"

    @property
    def mission_end(self) -> bool:
        """The mission ran to one of its own ends (not stopped by a person or a fault)."""
        return self in (StopReason.PATH_END, StopReason.DURATION_REACHED)


class SimFaultKind(StrEnum):
    """What a scenario's ``sim.faults`` entry (and a fault campaign's run) does to the simulated robot.

    ``target``: what the fault acts on: ``module`` (it names a ``node``), ``mocap`` (the emulated QTM's
    stream) or ``bus`` (the joint bus). ``unit``: what its ``value`` is (None: it takes none).
    ``horizontal``: the module must have a planar joint. ``reported_as``: the ``/faults`` kind by which
    the daemon names it (None where the daemon's reaction is not one fault of its own). docs/safety.md
    gives each kind's expected reaction.
    """

    target: str
    unit: str | None
    horizontal: bool
    reported_as: FaultKind | None

    def __new__(cls, value: str, target: str, unit: str | None = None, horizontal: bool = False,
                reported_as: FaultKind | None = None) -> "SimFaultKind":
        obj = str.__new__(cls, value)
        obj._value_ = value
        obj.target, obj.unit, obj.horizontal, obj.reported_as = target, unit, horizontal, reported_as
        return obj

    LEAK = "leak", "module", None, False, FaultKind.LEAK  # the module's leak bit set
    OVER_TEMPERATURE = "over_temperature", "module", None, False, FaultKind.OVER_TEMPERATURE  # it reads 80 C
    SILENT = "silent", "module", None, False, FaultKind.MODULE_SILENT  # no status frames (it still listens)
    STUCK = "stuck", "module", None, True, FaultKind.JOINT_STUCK  # the joint locks, no fault bit
    # value added to the module's reported angle
    ANGLE_OFFSET = "angle_offset", "module", "rad", True, FaultKind.JOINT_ANGLE_IMPLAUSIBLE
    MOCAP_FROZEN = "mocap_frozen", "mocap", None, False, FaultKind.MOCAP_FROZEN  # the last pose repeated with new frame numbers
    MOCAP_YAW_FLIP = "mocap_yaw_flip", "mocap", None, False, FaultKind.MOCAP_IMPLAUSIBLE  # the heading reported 180 degrees off
    MOCAP_GLITCH = "mocap_glitch", "mocap", "m"  # one frame: value m added to x, its timestamp +value s
    MOCAP_NEW_MEASUREMENT = "mocap_new_measurement", "mocap"  # numbering and timestamps restart (QTM's New)
    POSE_DROPOUT = "pose_dropout", "mocap", "s"  # the head body lost for value s
    LATENCY_SPIKE = "latency_spike", "mocap", "s"  # the stream stalls for value s, then delivers late
    BUS_OFF = "bus_off", "bus", "s", False, FaultKind.BUS_OFF  # every controller on the bus bus-off for value s
    CAN_BURST = "can_burst", "bus", "s"  # every frame lost, both ways, for value s
    CAN_RANDOM = "can_random", "bus", "s"  # a fifth of the frames lost at random, both ways, for value s


@dataclass(frozen=True)
class Stop:
    """A stop: its reason and the detail that goes with it (``module 3: leak``, ``SIGTERM``, ``3 s``)."""

    reason: StopReason
    detail: str = ""

    @property
    def text(self) -> str:
        return self.reason.template.format(detail=self.detail)

    def __str__(self) -> str:
        return self.text

    def as_dict(self) -> dict[str, object]:
        return {"reason": self.reason.value, "detail": self.detail, "fault": self.reason.is_fault,
                "exit_code": int(self.reason.exit_code)}


__all__ = ["Command", "ExitCode", "FaultKind", "LostObstacleResponse", "MissionVerdict", "Mode", "MovingObstacleMethod",
           "SimFaultKind", "State", "Stop", "StopReason"]
