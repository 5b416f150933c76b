"""Kinematic preview: the guidance and heading reference on a constant-speed vehicle.

The level at which the paper proves Theorem 1: the vehicle moves at ``speed_m_s`` along its heading, plus
the scenario's current (``sim.current_m_s``), and its heading follows the reference-model output through a
first-order lag. Poses reach the guidance at the lab's mocap stream rate. Users tune r_m and the gains with
it in seconds before a wet run; the current observer uses the vehicle's own speed. Moving obstacles move on
their tracks (``obstacles[].motion``), the guidance seeing each where it is at the moment of the pose.
"""

from __future__ import annotations

import asyncio
import math
from dataclasses import dataclass, field

import numpy as np

from mamba_core.config import Mission
from mamba_hil.angles import unwrap_near
from mamba_hil.guidance_controller import ControlStep, GuidanceController
from mamba_hil.obstacles import any_moving, known_states
from mamba_hil.runners.run_loop import SimulatedClock, Tick, tick_until
from mamba_hil.summary import RunSummary


@dataclass
class KinematicTrace:
    t: list[float] = field(default_factory=list)
    cm: list[np.ndarray] = field(default_factory=list)
    steps: list[ControlStep] = field(default_factory=list)


class KinematicVehicle:
    """The preview's vehicle under the guidance: at each tick a pose to the guidance when one is due, then
    the vehicle moves on by one step."""

    def __init__(self, mission: Mission) -> None:
        s = mission.scenario
        self.mission, self.k = mission, s.kinematic
        self.controller = GuidanceController.from_mission(mission, speed_m_s=self.k.speed_m_s)
        self.summary = RunSummary.for_mission(mission, self.controller.path)
        self.trace = KinematicTrace()
        self.finished = False
        self._current = np.asarray(s.sim.current_m_s, dtype=float)
        self._p = np.array(s.start.position, dtype=float)
        self._psi = self._theta_cmd = math.radians(s.start.heading_deg)
        self._pose_period = 1.0 / mission.lab.qtm.stream_rate_hz
        self._next_pose = 0.0
        self._moving = any_moving(mission.obstacles)

    def tick(self, tick: Tick) -> None:
        t, k, p, psi = tick.t, self.k, self._p, self._psi
        if t + 1e-9 >= self._next_pose:
            self._next_pose += self._pose_period
            obstacles = self.mission.obstacles
            step = self.controller.update(t, p, psi, known_states(obstacles, t) if self._moving else None)
            self._theta_cmd = step.theta_ref_filtered
            self.summary.add(t, p, step)
            self.trace.t.append(t)
            self.trace.cm.append(p.copy())
            self.trace.steps.append(step)
            if step.finished:
                self.finished = True
                return
        self._psi = psi = psi + k.step_s / k.heading_lag_s * (unwrap_near(self._theta_cmd, psi) - psi)
        self._p = p + k.step_s * (k.speed_m_s * np.array([math.cos(psi), math.sin(psi)]) + self._current)


def run_kinematic(mission: Mission) -> tuple[dict, KinematicTrace]:
    """Run the scenario on the kinematic vehicle, ticked by the run loop on simulated time; returns the
    summary and the per-pose trace."""
    vehicle = KinematicVehicle(mission)
    clock = SimulatedClock(mission.scenario.kinematic.step_s)
    last = int(round(mission.scenario.duration_s / clock.period))
    asyncio.run(tick_until(clock, vehicle.tick, lambda: vehicle.finished or clock.ticks > last))
    return vehicle.summary.result(), vehicle.trace
