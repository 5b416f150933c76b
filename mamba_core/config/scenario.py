"""Schema of a scenario file (``config/scenarios/*.yaml``): path, obstacles, gains, gait, run limits."""

from __future__ import annotations

import ipaddress
import math
from collections.abc import Callable
from itertools import pairwise
from typing import TYPE_CHECKING, Annotated, Literal

from pydantic import (
    AfterValidator,
    Field,
    ValidationError,
    ValidationInfo,
    create_model,
    field_validator,
    model_validator,
)
from pydantic_core import InitErrorDetails, PydanticCustomError

from mamba_core.config.base import (
    MAX_ITEMS,
    AngleDeg,
    FilePath,
    Name,
    Point,
    Probability,
    RampS,
    Seed,
    StrictModel,
    TimeoutS,
    Vec2,
    Vec3,
    bounded,
    text,
)
from mamba_core.config.motion import ObstacleTrack
from mamba_vocabulary import FaultKind, MovingObstacleMethod, SimFaultKind

if TYPE_CHECKING:
    from mamba_core.config.robot import RobotConfig


MAX_WAYPOINTS = 50_000  # a GPS track or a planner's polyline sampled every few cm (and a file of <= 1 MiB)
MAX_OBSTACLES = MAX_ITEMS  # each is checked at every guidance update
MAX_RADIUS_M = 1000.0
# The robot's ground speed in still water with the lab gait (fig6-8 on the dynamic plant): what the current
# observer assumes and what the kinematic preview swims at, unless a scenario says otherwise.
STILL_WATER_SPEED_M_S = 0.205
MAX_SPEED_M_S = 5.0  # the robot swims at 0.1-0.3 m/s; currents in the field stay below this
MAX_DURATION_S = 4 * 3600.0  # one run
MAX_KINEMATIC_STEPS = 2_000_000  # duration_s / kinematic.step_s: a preview of a few seconds
MAX_CONTROL_TICKS = 1_000_000  # duration_s * control.rate_hz: 4 h at 50 Hz fits, with its log and timing
Radius = Annotated[float, bounded(0.01, MAX_RADIUS_M)]
Speed = Annotated[float, bounded(1e-3, MAX_SPEED_M_S)]


class PathSpec(StrictModel):
    waypoints: list[Point] = Field(min_length=2, max_length=MAX_WAYPOINTS)

    @model_validator(mode="after")
    def _no_zero_length_segment(self) -> "PathSpec":
        for k, (a, b) in enumerate(pairwise(self.waypoints)):
            if math.hypot(b[0] - a[0], b[1] - a[1]) < 1e-6:
                raise ValueError(f"waypoints {k} and {k + 1} coincide (zero-length segment)")
        return self


MAX_OBSTACLE_WAYPOINTS = MAX_ITEMS  # timed waypoints of one obstacle's track


class ObstacleWaypoint(StrictModel):
    """Where a moving obstacle is at ``at_s`` (s after the simulation's start)."""

    at_s: Annotated[float, bounded(0.0, MAX_DURATION_S, low_open=True)]
    position: Point


class MotionSpec(StrictModel):
    """How an obstacle moves from its ``center`` at t = 0 (the start of the simulated world), one of:
    ``velocity`` [vx, vy] in m/s; ``speed_m_s`` with ``heading_deg`` (the same velocity in the polar form a
    sweep varies, 0 deg = +x, counter-clockwise); ``waypoints`` [{at_s, position}] reached in straight legs
    at constant speed, still after the last (:class:`mamba_core.config.motion.ObstacleTrack`)."""

    velocity: Vec2[Annotated[float, bounded(-MAX_SPEED_M_S, MAX_SPEED_M_S)]] | None = None
    speed_m_s: Annotated[float, bounded(0.0, MAX_SPEED_M_S)] | None = None
    heading_deg: AngleDeg | None = None
    waypoints: list[ObstacleWaypoint] | None = Field(default=None, min_length=1, max_length=MAX_OBSTACLE_WAYPOINTS)

    @model_validator(mode="after")
    def _one_form(self) -> "MotionSpec":
        polar = self.speed_m_s is not None or self.heading_deg is not None
        if (self.velocity is not None) + polar + (self.waypoints is not None) != 1:
            raise ValueError("give exactly one of velocity, speed_m_s with heading_deg, and waypoints")
        if polar and (self.speed_m_s is None or self.heading_deg is None):
            raise ValueError("speed_m_s and heading_deg go together")
        for k, (a, b) in enumerate(zip(self.waypoints or [], (self.waypoints or [])[1:], strict=False)):
            if b.at_s <= a.at_s:
                raise ValueError(f"waypoints[{k + 1}].at_s = {b.at_s:g} s must be later than waypoints[{k}].at_s = {a.at_s:g} s")
        return self

    def velocity_m_s(self) -> tuple[float, float] | None:
        """The constant velocity of the first two forms (None for waypoints)."""
        if self.velocity is not None:
            return self.velocity
        if self.speed_m_s is not None and self.heading_deg is not None:  # (_one_form: they go together)
            heading = math.radians(self.heading_deg)
            return self.speed_m_s * math.cos(heading), self.speed_m_s * math.sin(heading)
        return None


class ObstacleSpec(StrictModel):
    """A circular obstacle. Give r_s directly, or r_o and get r_s = r_o + N*l/2 (Remark 4). Without
    ``motion`` it stands still at ``center`` (the paper's obstacles)."""

    name: Name | None = None
    center: Point
    r_s: Radius | None = None
    r_o: Annotated[float, bounded(0.0, MAX_RADIUS_M)] | None = None
    r_m: Radius | None = None  # default: r_s + guidance.r_m_margin
    motion: MotionSpec | None = None

    @model_validator(mode="after")
    def _one_radius(self) -> "ObstacleSpec":
        if (self.r_s is None) == (self.r_o is None):
            raise ValueError("give exactly one of r_s and r_o")
        track = self.track()
        if track is not None and track.max_speed > MAX_SPEED_M_S:
            raise ValueError(f"motion: its track needs {track.max_speed:.3g} m/s, at most {MAX_SPEED_M_S:g} m/s")
        return self

    def track(self) -> ObstacleTrack | None:
        """The obstacle's track (None: it stands still at ``center``)."""
        m = self.motion
        if m is None:
            return None
        velocity = m.velocity_m_s()
        if velocity is not None:
            return ObstacleTrack.constant(self.center, velocity)
        return ObstacleTrack.through(self.center, [(w.at_s, w.position) for w in m.waypoints or ()])

    def resting_position(self) -> tuple[float, float] | None:
        """Where the obstacle ends up for good: its centre if static, its last waypoint; None if it moves on."""
        m = self.motion
        if m is None:
            return self.center
        velocity = m.velocity_m_s()
        if velocity is None:
            assert m.waypoints  # MotionSpec._one_form: the third form
            return m.waypoints[-1].position
        return self.center if velocity == (0.0, 0.0) else None


class StartSpec(StrictModel):
    position: Point
    heading_deg: AngleDeg = 0.0


class ModeGains(StrictModel):
    k_tran: Annotated[float, bounded(1e-4, 10.0)]  # 1/s: the cross-track error's decay rate
    v: Speed  # along the path or the circle


class CurrentSpec(StrictModel):
    """How the guidance holds the path in a current (docs/guidance.md).

    ``none``: the paper's guidance as printed. ``integral``: integral LOS in Mode 1 (Kelasidi et al.).
    ``integral_observer``: integral LOS plus a ground-frame current observer whose estimate corrects the
    heading reference in both modes (crab angle), so that the circle of Mode 2 is held in the ground frame.
    """

    method: Literal["none", "integral", "integral_observer"] = "integral_observer"
    integral_gain: Annotated[float, bounded(0.0, 10.0)] = 0.03  # sigma of the integral LOS
    integral_band_m: Annotated[float, bounded(0.0, 100.0, low_open=True)] = 0.15  # integrate only this close to the path
    max_crab_deg: Annotated[float, bounded(0.0, 60.0, low_open=True)] = 35.0  # limit of either heading correction
    speed_m_s: Annotated[float, bounded(0.01, 2.0)] = STILL_WATER_SPEED_M_S  # the gait's still-water speed (observer)
    observer_time_s: Annotated[float, bounded(0.5, 600.0)] = 8.0  # observer low-pass time constant
    max_current_m_s: Annotated[float, bounded(0.0, 2.0, low_open=True)] = 0.15  # the estimate saturates here
    observer_max_turn_deg_s: Annotated[float, bounded(0.0, 90.0, low_open=True)] = 2.0  # learn only while swimming straight
    ground_scaled_look_ahead: bool = True  # Mode 1: Delta shrinks with the ground speed in a head current


class MovingObstaclesSpec(StrictModel):
    """How the guidance treats an obstacle that moves (docs/guidance.md, "Moving obstacles"); an obstacle
    that stands still is the paper's, whatever is set here."""

    # relative: Algorithm 1 and the circle of (4) in the obstacle's frame; frozen: the paper's law around
    # where the obstacle is now, as if it stood there (for comparison)
    method: Annotated[MovingObstacleMethod, Field(strict=False)] = MovingObstacleMethod.RELATIVE


class GuidanceSpec(StrictModel):
    mode1: ModeGains
    mode2: ModeGains
    r_m_margin: Annotated[float, bounded(0.01, MAX_RADIUS_M)] = 1.5
    smoothing: bool = True
    # "continuous" rescales (7) so the blend starts at exactly 0; "paper" is (7) as printed (4 % step).
    smoothing_form: Literal["continuous", "paper"] = "continuous"
    current: CurrentSpec = CurrentSpec()
    moving_obstacles: MovingObstaclesSpec = MovingObstaclesSpec()


class HeadingSpec(StrictModel):
    kp: Annotated[float, bounded(0.0, 100.0)]  # rad of phi0 per rad of heading error (phi0 saturates at phi0_max)
    kd: Annotated[float, bounded(0.0, 100.0)]  # s
    phi0_max_deg: Annotated[float, bounded(0.1, 90.0)]
    omega: Annotated[float, bounded(0.01, 10.0)] = math.pi / 2  # reference-model natural frequency, rad/s
    zeta: Annotated[float, bounded(0.01, 10.0)] = 1.0
    derivative_filter_s: RampS = 0.3  # time constant of the measured-heading derivative filter

    @property
    def phi0_max_rad(self) -> float:
        return math.radians(self.phi0_max_deg)


class GaitSpec(StrictModel):
    alpha_deg: Annotated[float, bounded(0.0, 90.0)]
    omega_deg_s: Annotated[float, bounded(1.0, 720.0)]  # a period of 6 min .. 0.5 s: what the joint servos can follow
    delta_deg: AngleDeg

    @property
    def alpha_rad(self) -> float:
        return math.radians(self.alpha_deg)

    @property
    def omega_rad_s(self) -> float:
        return math.radians(self.omega_deg_s)

    @property
    def delta_rad(self) -> float:
        return math.radians(self.delta_deg)


class KinematicSpec(StrictModel):
    """The kinematic vehicle of ``mamba-hil kinematic``: constant speed, first-order heading lag."""

    speed_m_s: Speed = STILL_WATER_SPEED_M_S  # the robot's, so that the preview's times are the robot's
    heading_lag_s: Annotated[float, bounded(0.01, 600.0)] = 1.0
    step_s: Annotated[float, bounded(1e-4, 1.0)] = 0.02

    @model_validator(mode="after")
    def _step_resolves_the_lag(self) -> "KinematicSpec":
        if self.step_s > self.heading_lag_s:  # Euler on the lag overshoots beyond it, diverges beyond 2x
            raise ValueError(f"step_s must be at most heading_lag_s = {self.heading_lag_s:g} s")
        return self


def _host_address(value: str) -> str:
    try:
        ipaddress.IPv4Address(value)
    except ValueError:
        raise ValueError(f"{value!r} is not an IPv4 address") from None
    return value


HostAddress = Annotated[str, AfterValidator(_host_address)]


class QtmServerSim(StrictModel):
    """The emulated QTM server's own settings: control, files, limits, discovery."""

    password: Annotated[str, text(256)] | None = None  # TakeControl password; None: any password is accepted, as in QTM
    # Save writes inside this directory only (a relative one: under the directory the sim runs in, beside its
    # runs/, where a user looks first); null: Save is refused
    save_dir: FilePath | None = "qtm-measurements"
    start_on_trigger: bool = False  # Start waits for Trig (General/Start_On_Trigger_Software)
    udp_allowed_hosts: list[HostAddress] = Field(default=[], max_length=64)  # UDP targets besides loopback
    max_connections: int = Field(default=32, ge=1, le=1024)
    idle_timeout_s: Annotated[float, bounded(0.01, 86_400.0)] = 120.0  # no command and no stream: closed
    partial_packet_timeout_s: Annotated[float, bounded(0.01, 600.0)] = 5.0  # rest of a started packet
    discovery_port: int | None = Field(default=22226, ge=0, le=65535)  # UDP discovery; None: off, 0: any
    cameras: int = Field(default=8, ge=0, le=64)  # listed in GetParameters General


class MocapSim(StrictModel):
    """How the emulated QTM sees the plant: rate, noise, latency, dropouts, the head body's markers."""

    capture_rate_hz: Annotated[float, bounded(1.0, 1000.0)] = 100.0
    position_noise_m: Annotated[float, bounded(0.0, 1.0)] = 0.0
    heading_noise_deg: Annotated[float, bounded(0.0, 180.0)] = 0.0
    latency_s: Annotated[float, bounded(0.0, 10.0)] = 0.0
    dropout_probability: Probability = 0.0
    # Marker positions in the head body's frame (m): the 3D component and the 6D body's points.
    markers_m: list[Vec3[Annotated[float, bounded(-1.0, 1.0)]]] = Field(
        default=[(0.04, 0.0, 0.03), (-0.04, 0.025, 0.03), (-0.04, -0.025, 0.03)], min_length=1, max_length=64)
    server: QtmServerSim = QtmServerSim()


MAX_SIM_FAULTS = MAX_ITEMS
# The largest |value| per unit of SimFaultKind.unit: an angle offset within a turn, a glitch of up to
# 1 km (and as many seconds), a fault lasting up to 10 min.
FAULT_VALUE_LIMITS = {"rad": 2 * math.pi, "m": 1000.0, "s": 600.0}


class SimFault(StrictModel):
    """One fault the plant simulator applies at simulated time ``at_s``: ``node`` for the module kinds,
    ``value`` in the kind's unit where it takes one (:class:`mamba_vocabulary.SimFaultKind`)."""

    at_s: Annotated[float, bounded(0.0, MAX_DURATION_S)]
    kind: Annotated[SimFaultKind, Field(strict=False)]  # its value, as the file spells it
    node: int | None = Field(default=None, ge=1, le=31, validate_default=True)  # a module's node_id
    value: Annotated[float, bounded(-max(FAULT_VALUE_LIMITS.values()), max(FAULT_VALUE_LIMITS.values()))] | None = Field(
        default=None, validate_default=True)

    @field_validator("node")
    @classmethod
    def _node_for_module_kinds(cls, node: int | None, info: ValidationInfo) -> int | None:
        kind = info.data.get("kind")
        if kind is None:  # the kind itself is wrong: that is the error
            return node
        if kind.target == "module" and node is None:
            raise ValueError(f"{kind} needs the node (node_id) of the module it acts on")
        if kind.target != "module" and node is not None:
            raise ValueError(f"{kind} acts on the {kind.target}, not on a module: no node")
        return node

    @field_validator("value")
    @classmethod
    def _value_of_the_kind(cls, value: float | None, info: ValidationInfo) -> float | None:
        kind = info.data.get("kind")
        if kind is None:
            return value
        if kind.unit is None:
            if value is not None:
                raise ValueError(f"{kind} takes no value")
            return value
        if value is None:
            raise ValueError(f"{kind} needs a value ({kind.unit})")
        limit = FAULT_VALUE_LIMITS[kind.unit]
        if kind.unit == "s" and not 0.0 < value <= limit:
            raise ValueError(f"{kind}: value is a length in s, in (0, {limit:g}]")
        if kind.unit != "s" and not (value != 0.0 and abs(value) <= limit):
            raise ValueError(f"{kind}: value ({kind.unit}) must be non-zero and at most {limit:g} in magnitude")
        return value


class SimSpec(StrictModel):
    """The plant simulator's settings for this scenario."""

    # RK4 step of the plant: < 0.02 mm CM error after 20 s of the lab gait. Its upper bound comes from
    # the robot's stiffest mode (sim_plant.stability, checked where the plant is built).
    step_s: Annotated[float, bounded(1e-4, 0.1)] = 0.01
    current_m_s: Vec2[Annotated[float, bounded(-MAX_SPEED_M_S, MAX_SPEED_M_S)]] = (0.0, 0.0)
    mocap: MocapSim = MocapSim()
    faults: list[SimFault] = Field(default=[], max_length=MAX_SIM_FAULTS)  # rehearsed faults (sim_plant.faults)

    @model_validator(mode="after")
    def _glitch_needs_no_latency(self) -> "SimSpec":
        # The emulator stamps a frame with the time it is published at, and releases it latency_s later:
        # a glitched stamp would hold the frames behind it.
        if self.mocap.latency_s > 0 and any(f.kind is SimFaultKind.MOCAP_GLITCH for f in self.faults):
            raise ValueError("a mocap_glitch fault needs sim.mocap.latency_s = 0 (the emulator stamps each frame "
                             "with its capture time, released latency_s later)")
        return self


def sim_fault_errors(scenario: "ScenarioConfig", robot: "RobotConfig") -> list[tuple[str, str]]:
    """(field, problem) for each ``sim.faults`` entry the run cannot apply: a time beyond the run, a
    node the robot does not have, a planar fault on a vertical module."""
    modules = {m.node_id: m for m in robot.modules}
    errors = []
    for k, fault in enumerate(scenario.sim.faults):
        if fault.at_s > scenario.duration_s:
            errors.append((f"sim.faults[{k}].at_s", f"{fault.at_s:g} s is beyond duration_s = {scenario.duration_s:g} s"))
        if fault.node is None:
            continue
        module = modules.get(fault.node)
        if module is None:
            errors.append((f"sim.faults[{k}].node", f"the robot has no module with node_id {fault.node} "
                                                    f"(it has {sorted(modules)})"))
        elif fault.kind.horizontal and module.axis != "horizontal":
            errors.append((f"sim.faults[{k}].node", f"{fault.kind} needs a horizontal module (a planar joint); "
                                                    f"node {fault.node} is {module.axis}"))
    return errors


Response = Literal["stop", "abort"]  # Command.STOP and Command.ABORT (tests/test_vocabulary.py)
ABORTING_FAULTS = frozenset({FaultKind.LEAK})  # by default water in a module aborts; every other fault stops

# What a module fault leads to: an orderly stop (gait winds down) or an abort (zero at once). One key
# per module fault of the vocabulary, ``other`` for a fault bit a newer firmware may add, and ``log_lost``
# for the run log that can no longer be written (mamba_hil.run_log.log_writer: a full disk, its writer gone).
if TYPE_CHECKING:  # the fields are made from the vocabulary below: to a type checker, every one a Response
    class FaultResponse(StrictModel):
        def __getattr__(self, name: str) -> Response: ...
else:
    FaultResponse = create_model(
        "FaultResponse",
        __base__=StrictModel,
        __doc__="What each module fault leads to: stop (the gait winds down) or abort (zero references at once).",
        **{kind.value: (Response, "abort" if kind in ABORTING_FAULTS else "stop") for kind in FaultKind.module_faults()},
        other=(Response, "stop"),
        log_lost=(Response, "stop"),
    )


class StuckJointSpec(StrictModel):
    """When a joint counts as stuck: its reference swept ``min_reference_range_deg`` within ``window_s``
    while its measured angle moved less than ``min_motion_ratio`` of that (mamba_hil.joint_motion)."""

    # half the lab gait's period: the reference sweeps >= alpha in any such window
    window_s: Annotated[float, bounded(0.1, 60.0)] = 2.0
    min_reference_range_deg: Annotated[float, bounded(0.1, 180.0)] = 10.0
    min_motion_ratio: Annotated[float, bounded(0.0, 1.0, low_open=True, high_open=True)] = 0.25

    @property
    def min_reference_range_rad(self) -> float:
        return math.radians(self.min_reference_range_deg)


class ControlSpec(StrictModel):
    """The daemon's loop, lifecycle and watchdog timing."""

    rate_hz: Annotated[float, bounded(1.0, 200.0)] = 50.0  # beyond 200 Hz the references of 9 joints alone fill a 1 Mbit/s bus
    auto_start: bool = True  # armed -> running without a start command
    wait_timeout_s: TimeoutS = 30.0  # give up waiting for poses and modules after this
    start_ramp_s: RampS = 2.0  # gait amplitude ramps up from a straight robot
    stop_ramp_s: Annotated[float, bounded(0.01, 600.0)] = 4.0  # orderly stop: references ramp to zero
    pose_timeout_s: Annotated[float, bounded(0.01, 60.0)] = 0.5  # no valid pose: hold phi0 = 0 (straight) and warn
    pose_lost_timeout_s: Annotated[float, bounded(0.01, 600.0)] = 3.0  # no valid pose: orderly stop
    module_timeout_s: Annotated[float, bounded(0.01, 60.0)] = 0.3  # a module not heard from this long is silent
    stuck_joint: StuckJointSpec = StuckJointSpec()
    fault_response: FaultResponse = FaultResponse()
    mocap_fault_response: Response = "stop"  # a frozen or implausible pose stream (mocap_frozen, mocap_implausible)

    @model_validator(mode="after")
    def _timeouts_ordered(self) -> "ControlSpec":
        if self.pose_lost_timeout_s <= self.pose_timeout_s:
            raise ValueError("pose_lost_timeout_s must be greater than pose_timeout_s")
        return self


class ScenarioConfig(StrictModel):
    name: Name | None = None
    description: Annotated[str, text(10_000)] = ""
    robot: FilePath
    lab: FilePath | None = None
    path: PathSpec
    obstacles: list[ObstacleSpec] = Field(default=[], max_length=MAX_OBSTACLES)
    start: StartSpec
    duration_s: Annotated[float, bounded(1.0, MAX_DURATION_S)]
    seed: Seed
    guidance: GuidanceSpec
    heading: HeadingSpec
    gait: GaitSpec
    kinematic: KinematicSpec = KinematicSpec()
    sim: SimSpec = SimSpec()
    control: ControlSpec = ControlSpec()

    @model_validator(mode="after")
    def _work_is_bounded(self) -> "ScenarioConfig":
        ticks = self.duration_s * self.control.rate_hz
        if ticks > MAX_CONTROL_TICKS:
            raise ValueError(f"duration_s * control.rate_hz = {ticks:.3g} control ticks: at most {MAX_CONTROL_TICKS:.0e} "
                             "per run (a shorter run or a lower rate)")
        steps = self.duration_s / self.kinematic.step_s
        if steps > MAX_KINEMATIC_STEPS:
            raise ValueError(f"duration_s / kinematic.step_s = {steps:.3g} preview steps: at most {MAX_KINEMATIC_STEPS:.0e}")
        substeps = 1.0 / (self.control.rate_hz * self.sim.step_s)
        if substeps < 1.0 - 1e-9 or abs(substeps - round(substeps)) > 1e-6 * substeps:
            raise ValueError(f"sim.step_s = {self.sim.step_s:g} s must divide the control period "
                             f"1/control.rate_hz = {1.0 / self.control.rate_hz:g} s into whole plant steps")
        return self

    @model_validator(mode="after")
    def _obstacles_slower_than_the_robot(self) -> "ScenarioConfig":
        # The guidance's guarantee needs an obstacle the robot can outrun in every direction (docs/guidance.md).
        speed = self.guidance.current.speed_m_s
        for k, ob in enumerate(self.obstacles):
            track = ob.track()
            if track is not None and track.max_speed >= speed:
                raise ValidationError.from_exception_data(type(self).__name__, [InitErrorDetails(
                    type=PydanticCustomError("obstacle_too_fast", "{message}", {"message": (
                        f"the obstacle moves at up to {track.max_speed:.3g} m/s, not below the robot's speed "
                        f"guidance.current.speed_m_s = {speed:g} m/s: the guidance cannot keep r_s from an obstacle "
                        "the robot cannot outrun (docs/guidance.md, moving obstacles)")}),
                    loc=("obstacles", k, "motion"), input=None)])
        return self

    @model_validator(mode="after")
    def _ends_outside_the_obstacles(self) -> "ScenarioConfig":
        # r_s as given, or at least r_o (the loader checks r_o + N*l/2 once it knows the robot)
        unsafe = unsafe_end(self, given_r_s)
        if unsafe is not None:
            loc, message = unsafe
            raise ValidationError.from_exception_data(type(self).__name__, [InitErrorDetails(
                type=PydanticCustomError("unsafe_end", message), loc=loc, input=None)])
        return self


def given_r_s(ob: ObstacleSpec) -> float:
    """r_s as the file gives it, else r_o (an ObstacleSpec holds exactly one of them)."""
    if ob.r_s is not None:
        return ob.r_s
    assert ob.r_o is not None  # ObstacleSpec._one_radius
    return ob.r_o


def unsafe_end(scenario: ScenarioConfig,
               r_s: Callable[[ObstacleSpec], float]) -> tuple[tuple[str | int, ...], str] | None:
    """The first end of the run (its start position, its path's end) inside an obstacle's safe radius
    ``r_s(obstacle)``, as (the field's location, a message naming the obstacle): such a run cannot be run
    safely (the guidance keeps the CM out of r_s, it never gets it out). None if there is none. A moving
    obstacle is judged where it is at the start (its centre) and where it comes to rest (its last
    waypoint; one that moves on at a constant velocity never rests on the path's end)."""
    last = len(scenario.path.waypoints) - 1
    ends = ((("start", "position"), "the start", scenario.start.position, False),
            (("path", "waypoints", last), "the path's end", scenario.path.waypoints[last], True))
    for loc, what, (x, y), at_rest in ends:
        for k, ob in enumerate(scenario.obstacles):
            where = ob.resting_position() if at_rest else ob.center
            if where is None:
                continue
            radius, (cx, cy) = r_s(ob), where
            distance = math.hypot(x - cx, y - cy)
            if distance < radius:
                name = ob.name or f"obstacle{k}"
                return loc, (f"{what} ({x:g}, {y:g}) lies inside obstacle {name!r} (obstacles[{k}]: r_s = {radius:g} m "
                             f"around ({cx:g}, {cy:g}), {distance:.3g} m from its centre): the scenario cannot be run safely")
    return None
