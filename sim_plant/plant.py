"""The stateful plant of one robot: what the emulated modules and the emulated QTM read and drive.

A thin single-robot view of :class:`sim_plant.batch.BatchPlant`: of its own batch of one, or of robot
``index`` of a shared batch (:meth:`Plant.view`; the batch's owner sets its inputs and steps it). Time
only moves in :meth:`step` (``plant.t`` is the simulated time), so the same object serves lockstep runs
and real-time loops.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from mamba_core.body_geometry import LinkPoses, marker_from_head_center
from mamba_core.config import ConfigError, Mission
from sim_plant import dynamics
from sim_plant.batch import BatchPlant
from sim_plant.params import PlantParams
from sim_plant.stability import StepTooLong, check_step


def mission_params(mission: Mission) -> PlantParams:
    """The plant parameters of a mission: its robot in its scenario's current, stepping at ``sim.step_s``;
    a ConfigError on ``sim.step_s`` if RK4 would not be stable at that step (sim_plant.stability)."""
    s = mission.scenario
    params = PlantParams.from_robot(mission.robot, step_s=s.sim.step_s, current=s.sim.current_m_s)
    try:
        check_step(params)
    except StepTooLong as exc:
        raise ConfigError(mission.scenario_path, "sim.step_s", str(exc)) from None
    return params


class Plant:
    def __init__(self, params: PlantParams) -> None:
        self.params = params
        self._batch = BatchPlant(params, 1)
        self._i = 0

    @classmethod
    def view(cls, batch: BatchPlant, index: int) -> "Plant":
        """Robot ``index`` of ``batch``, read through the single-robot API (its outputs only: the
        inputs and the stepping are the batch's)."""
        plant = cls.__new__(cls)
        x, y = batch.currents[index]  # (count, 2)
        plant.params = replace(batch.params, current=(float(x), float(y)))
        plant._batch, plant._i = batch, index
        return plant

    @classmethod
    def for_mission(cls, mission: Mission) -> "Plant":
        """The mission's robot at its start pose, in its scenario's current, stepping at ``sim.step_s``;
        a ConfigError on ``sim.step_s`` if RK4 would not be stable at that step (sim_plant.stability)."""
        s = mission.scenario
        plant = cls(mission_params(mission))
        plant.reset(cm=s.start.position, heading=math.radians(s.start.heading_deg))
        return plant

    def reset(self, cm: tuple[float, float] = (0.0, 0.0), heading: float = 0.0) -> None:
        """A straight robot at rest, CM at ``cm``, every link at ``heading``; servos on, references 0."""
        self._batch.reset(np.asarray(cm, dtype=float), float(heading))

    # -- inputs ------------------------------------------------------------------------------
    def _joint_index(self, joint: int) -> int:
        if not isinstance(joint, (int, np.integer)) or not 1 <= joint <= self.params.n_joints:
            raise ValueError(f"joint must be an integer in 1..{self.params.n_joints}, got {joint!r}")
        return int(joint) - 1

    def set_reference(self, joint: int, angle_rad: float) -> None:
        """The angle reference phi_i received by joint i's module (clamped to the joint limit; a value
        that is not finite is ignored, the module keeps its last reference)."""
        self._batch.set_reference(self._i, self._joint_index(joint), angle_rad)

    def set_mode(self, joint: int, mode: str) -> None:
        """"servo", "limp" (no torque) or "stuck" (locked at its present angle)."""
        self._batch.set_modes(mode, self._i, self._joint_index(joint))

    def step(self, count: int = 1) -> None:
        """Advance by ``count`` steps of ``params.step_s``."""
        self._batch.step(count)

    # -- outputs -----------------------------------------------------------------------------
    def is_finite(self) -> bool:
        """Whether the whole state is finite (a step too long for the stiffest mode makes it blow up)."""
        return bool(np.isfinite(self._batch.y[self._i]).all())

    @property
    def t(self) -> float:
        return self._batch.t

    @property
    def cm(self) -> np.ndarray:
        return self._batch.cm[self._i].copy()

    @property
    def cm_velocity(self) -> np.ndarray:
        return self._batch.cm_velocity[self._i].copy()

    @property
    def heading(self) -> float:
        return float(self._batch.theta[self._i, -1])

    @property
    def heading_rate(self) -> float:
        return float(self._batch.theta_rates[self._i, -1])

    def joint_angles(self) -> np.ndarray:
        return self._batch.joint_angles()[self._i]

    def joint_rates(self) -> np.ndarray:
        return self._batch.joint_rates()[self._i]

    def joint_references(self) -> np.ndarray:
        """The references the servos are acting on now (after the delay)."""
        return self._batch.references.active[self._i].copy()

    def joint_modes(self) -> list[str]:
        on, locked = self._batch.servo_on[self._i], self._batch.locked[self._i]
        return ["stuck" if lk else "servo" if o else "limp" for o, lk in zip(on, locked, strict=True)]

    def link_poses(self) -> LinkPoses:
        return LinkPoses(centers=self._batch.link_centers()[self._i], angles=self._batch.theta[self._i].copy())

    def head_marker_pose(self) -> tuple[float, float, float, float]:
        """(x, y, z, heading) of the mocap body on the head link, as QTM would report it (SI, rad)."""
        theta, cm = (part.tolist() for part in dynamics.split_state(self.params, self._batch.y[self._i])[:2])
        heading = theta[-1]
        head_center = dynamics.head_center(self.params, theta, cm)
        x, y = marker_from_head_center(head_center, heading, self.params.head_marker_offset)
        return x, y, self.params.head_marker_height, heading

    def joint_torques(self) -> np.ndarray:
        return self._batch.joint_torques()[self._i]

    def joint_power(self) -> float:
        return float(self._batch.joint_power()[self._i])

    def kinetic_energy(self) -> float:
        return float(self._batch.kinetic_energy()[self._i])
