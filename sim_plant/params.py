"""Plant parameters: the robot config turned into the numbers of the Kelasidi et al. (ICRA 2014) model.

The config gives the full link length (``length_m = 2l``); the hydrodynamic formulas use the
half-length ``l``. Each coefficient is computed from the elliptic cross-section and the fluid
constants unless the config's ``fluid.overrides`` gives it explicitly.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import numpy as np

from mamba_core.config import RobotConfig


@dataclass(frozen=True)
class Hydrodynamics:
    """Per-link fluid coefficients: drag (t, n), normal added mass, fluid-torque coefficients."""

    c_t: float
    c_n: float
    mu_n: float
    lambda_1: float
    lambda_2: float
    lambda_3: float


def hydrodynamics_from_geometry(
    half_length: float, a: float, b: float, rho: float, c_f: float, c_d: float, c_a: float, c_m: float
) -> Hydrodynamics:
    """Kelasidi's coefficients for an elliptic section with semi-axes a (normal) and b."""
    l = half_length
    return Hydrodynamics(
        c_t=0.5 * rho * math.pi * c_f * (a + b) / 2.0 * 2.0 * l,
        c_n=0.5 * rho * c_d * 2.0 * a * 2.0 * l,
        mu_n=rho * math.pi * c_a * a * a * 2.0 * l,
        lambda_1=rho * math.pi * c_m * (a * a - b * b) ** 2 * l**3 / 12.0,
        lambda_2=rho * math.pi * c_f * (a + b) * l**3 / 6.0,
        lambda_3=rho * math.pi * c_f * (a + b) * l**4 / 8.0,
    )


@dataclass(frozen=True)
class ServoParams:
    """The position loop inside each joint module: u = sat(kp*(ref - phi) - kd*dphi)."""

    kp: float  # N·m/rad
    kd: float  # N·m·s/rad
    torque_limit: float  # N·m
    delay_s: float  # reference-to-motion delay


@dataclass(frozen=True)
class PlantParams:
    n_links: int
    link_length: float  # full length 2l, m
    link_mass: float  # kg
    link_inertia: float  # kg·m², about the link centre
    fluid: Hydrodynamics
    servo: ServoParams
    step_s: float
    current: tuple[float, float] = (0.0, 0.0)  # constant ocean current in the world frame, m/s
    joint_limit: float = math.pi / 2  # rad; references are clamped to it
    head_marker_offset: tuple[float, float] = (0.0, 0.0)
    head_marker_height: float = 0.0

    def __post_init__(self) -> None:
        if self.n_links < 2:
            raise ValueError("n_links must be at least 2")
        if not (self.step_s > 0 and math.isfinite(self.step_s)):
            raise ValueError("step_s must be a positive finite number")
        if not all(math.isfinite(v) for v in self.current):
            raise ValueError("current must be finite")

    @property
    def half_length(self) -> float:
        return 0.5 * self.link_length

    @property
    def n_joints(self) -> int:
        return self.n_links - 1

    @property
    def current_vector(self) -> np.ndarray:
        return np.asarray(self.current, dtype=float)

    @classmethod
    def from_robot(
        cls, robot: RobotConfig, step_s: float = 0.002, current: tuple[float, float] = (0.0, 0.0)
    ) -> "PlantParams":
        links, fluid = robot.links, robot.fluid
        half = 0.5 * links.length_m
        computed = hydrodynamics_from_geometry(
            half,
            links.cross_section.semi_axis_a_m,
            links.cross_section.semi_axis_b_m,
            fluid.density_kg_m3,
            fluid.c_f,
            fluid.c_d,
            fluid.c_a,
            fluid.c_m,
        )
        given = {k: v for k, v in fluid.overrides.model_dump().items() if v is not None}
        inertia = links.inertia_kg_m2 if links.inertia_kg_m2 is not None else links.mass_kg * links.length_m**2 / 12.0
        return cls(
            n_links=links.count,
            link_length=links.length_m,
            link_mass=links.mass_kg,
            link_inertia=inertia,
            fluid=replace(computed, **given),
            servo=ServoParams(
                kp=robot.servo.kp_nm_per_rad,
                kd=robot.servo.kd_nm_s_per_rad,
                torque_limit=robot.servo.torque_limit_nm,
                delay_s=robot.servo.delay_s,
            ),
            step_s=float(step_s),
            current=(float(current[0]), float(current[1])),
            joint_limit=robot.joints.limit_rad,
            head_marker_offset=robot.head_marker.offset_m,  # a validated (x, y) tuple
            head_marker_height=robot.head_marker.height_m,
        )

    def without_fluid(self) -> "PlantParams":
        """The same robot in a vacuum: every fluid coefficient zero (used to check conservation laws)."""
        return replace(self, fluid=Hydrodynamics(0.0, 0.0, 0.0, 0.0, 0.0, 0.0), current=(0.0, 0.0))

    def summary(self) -> dict[str, float | int]:
        """The model parameters actually used, under the names the ``gait --json`` output promises."""
        return {
            "n_links": self.n_links,
            "link_length_m": self.link_length,
            "link_mass_kg": self.link_mass,
            "link_inertia_kg_m2": self.link_inertia,
            **asdict(self.fluid),
            "step_s": self.step_s,
        }
