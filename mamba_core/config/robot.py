"""Schema of a robot file (``config/robot/*.yaml``): geometry, joints, modules, fluid, servos."""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import Field, model_validator

from mamba_core.config.base import Name, StrictModel, Vec2, bounded, bounded_int

Coefficient = Annotated[float, bounded(0.0, 1000.0)]  # an explicit hydrodynamic coefficient (SI)
RateHz = Annotated[float, bounded(1.0, 1000.0)]  # a CAN message rate: 1 Hz .. 1 kHz per module


class CrossSection(StrictModel):
    """Elliptic cross-section of a link (Kelasidi et al.): ``a`` faces the normal flow."""

    semi_axis_a_m: Annotated[float, bounded(1e-3, 1.0)]
    semi_axis_b_m: Annotated[float, bounded(1e-3, 1.0)]


class Links(StrictModel):
    count: int = Field(ge=2, le=64)
    length_m: Annotated[float, bounded(1e-3, 10.0)]  # full length of one link (2l in Kelasidi's notation)
    mass_kg: Annotated[float, bounded(1e-3, 1000.0)]
    cross_section: CrossSection
    inertia_kg_m2: Annotated[float, bounded(1e-9, 1000.0)] | None = None  # default: slender rod, m * length^2 / 12


class Joints(StrictModel):
    limit_deg: Annotated[float, bounded(0.1, 90.0)]
    max_rate_deg_s: Annotated[float, bounded(0.1, 3600.0)] = 180.0  # reference slew limit at the topside
    # A measured angle beyond limit + margin is no angle the joint can have: a module fault, never an estimate.
    measurement_margin_deg: Annotated[float, bounded(0.0, 90.0)] = 10.0

    @property
    def limit_rad(self) -> float:
        return math.radians(self.limit_deg)

    @property
    def plausible_rad(self) -> float:
        """The largest measured angle the daemon believes: the limit plus the measurement margin."""
        return math.radians(self.limit_deg + self.measurement_margin_deg)

    @property
    def max_rate_rad_s(self) -> float:
        return math.radians(self.max_rate_deg_s)


class Module(StrictModel):
    """One joint module on the CAN bus. ``joint`` is the index i of phi_i (1 = next to the tail)."""

    node_id: int = Field(ge=1, le=31)
    axis: Literal["horizontal", "vertical"]
    joint: Annotated[int, bounded_int(1, 63)]


class HeadMarker(StrictModel):
    """Where the mocap body origin sits relative to the head link centre (head-link frame)."""

    offset_m: Vec2[Annotated[float, bounded(-10.0, 10.0)]] = (0.0, 0.0)
    height_m: Annotated[float, bounded(-10.0, 10.0)] = 0.0


class FluidOverrides(StrictModel):
    """Explicit hydrodynamic coefficients, replacing the ones computed from the geometry."""

    c_t: Coefficient | None = None
    c_n: Coefficient | None = None
    mu_n: Coefficient | None = None
    lambda_1: Coefficient | None = None
    lambda_2: Coefficient | None = None
    lambda_3: Coefficient | None = None


class Fluid(StrictModel):
    density_kg_m3: Annotated[float, bounded(1.0, 2000.0)] = 1000.0  # fresh water 1000, sea water 1025
    c_f: Annotated[float, bounded(0.0, 10.0)] = 0.03  # skin friction
    c_d: Annotated[float, bounded(0.0, 10.0)] = 2.0  # normal drag
    c_a: Annotated[float, bounded(0.0, 10.0)] = 1.0  # added mass
    c_m: Annotated[float, bounded(0.0, 10.0)] = 1.0  # added moment of inertia
    overrides: FluidOverrides = FluidOverrides()


class Servo(StrictModel):
    """The position controller inside each joint module: u = kp*(ref - phi) - kd*dphi, |u| <= limit."""

    kp_nm_per_rad: Annotated[float, bounded(1e-3, 10_000.0)]  # the plant's step must suit them: sim_plant.stability
    kd_nm_s_per_rad: Annotated[float, bounded(0.0, 1000.0)]
    torque_limit_nm: Annotated[float, bounded(1e-3, 1000.0)]
    delay_s: Annotated[float, bounded(0.0, 1.0)] = 0.0  # reference-to-motion delay
    # The largest mean gap between reference and measured angle (over control.stuck_joint.window_s) that
    # the servo can hold; None: torque_limit / kp, where it pushes with all its torque.
    max_tracking_error_deg: Annotated[float, bounded(0.1, 180.0)] | None = None

    @property
    def max_tracking_error_rad(self) -> float:
        if self.max_tracking_error_deg is not None:
            return math.radians(self.max_tracking_error_deg)
        return self.torque_limit_nm / self.kp_nm_per_rad


class Motion(StrictModel):
    """What the head body can do, swimming and undulating: poses beyond it are mocap faults, not the robot.
    The defaults are about three to five times what the Mamba's lab gait shows (0.30 m/s, 37 deg/s,
    0.4 m/s^2 at the head marker in the fig7 run)."""

    max_speed_m_s: Annotated[float, bounded(0.01, 10.0)] = 1.0
    max_yaw_rate_deg_s: Annotated[float, bounded(1.0, 3600.0)] = 180.0
    max_acceleration_m_s2: Annotated[float, bounded(0.01, 100.0)] = 2.0

    @property
    def max_yaw_rate_rad_s(self) -> float:
        return math.radians(self.max_yaw_rate_deg_s)


class CanRates(StrictModel):
    """The modules' own rate; the daemon sends references once per control period (scenario control.rate_hz)."""

    status_rate_hz: RateHz = 50.0


class ModuleWatchdog(StrictModel):
    """What a module does when no valid reference arrives: hold, then go limp or to zero."""

    reference_timeout_s: Annotated[float, bounded(0.01, 60.0)] = 0.2
    hold_s: Annotated[float, bounded(0.0, 60.0)] = 0.5
    then: Literal["limp", "zero"] = "zero"


class RobotConfig(StrictModel):
    name: Name
    links: Links
    joints: Joints
    modules: list[Module] = Field(max_length=31)  # node IDs 1..31
    head_marker: HeadMarker = HeadMarker()
    fluid: Fluid = Fluid()
    servo: Servo
    motion: Motion = Motion()
    can: CanRates = CanRates()
    module_watchdog: ModuleWatchdog = ModuleWatchdog()

    @model_validator(mode="after")
    def _modules_cover_the_joints(self) -> "RobotConfig":
        n_joints = self.links.count - 1
        ids = [m.node_id for m in self.modules]
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise ValueError(f"modules: node_id {dup[0]} is used more than once")
        for axis in ("horizontal", "vertical"):
            joints = [m.joint for m in self.modules if m.axis == axis]
            if any(j > n_joints for j in joints):
                raise ValueError(f"modules: a {axis} module names a joint > {n_joints} (links.count - 1)")
            if len(set(joints)) != len(joints):
                raise ValueError(f"modules: two {axis} modules drive the same joint")
        horizontal = {m.joint for m in self.modules if m.axis == "horizontal"}
        missing = sorted(set(range(1, n_joints + 1)) - horizontal)
        if missing:
            raise ValueError(f"modules: joint {missing[0]} has no horizontal module (planar motion needs all)")
        return self

    @property
    def n_links(self) -> int:
        return self.links.count

    @property
    def n_joints(self) -> int:
        return self.links.count - 1

    @property
    def length_m(self) -> float:
        """Length of the whole robot, N * link length."""
        return self.links.count * self.links.length_m

    def horizontal_modules(self) -> list[Module]:
        """Horizontal modules sorted by joint index (index k drives phi_{k+1})."""
        return sorted((m for m in self.modules if m.axis == "horizontal"), key=lambda m: m.joint)
