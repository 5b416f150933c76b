"""Kinematic preview: the guidance and heading reference on a constant-speed vehicle.

The level at which the paper proves Theorem 1: the vehicle moves at ``speed_m_s`` along its heading, plus
the scenario's current (``sim.current_m_s``), and its heading follows the reference-model output through a
first-order lag. Poses reach the guidance at the lab's mocap stream rate. Users tune r_m and the gains with
it in seconds before a wet run; the current observer uses the vehicle's own speed. Moving obstacles move on
their tracks (``obstacles[].motion``), the guidance seeing each where it is at the moment of the pose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mamba_core.config import Mission
from mamba_hil.angles import unwrap_near
from mamba_hil.guidance_controller import ControlStep, GuidanceController
from mamba_hil.obstacles import any_moving, known_states
from mamba_hil.summary import RunSummary


@dataclass
class KinematicTrace:
    t: list[float] = field(default_factory=list)
    cm: list[np.ndarray] = field(default_factory=list)
    steps: list[ControlStep] = field(default_factory=list)


def run_kinematic(mission: Mission) -> tuple[dict, KinematicTrace]:
    """Run the scenario on the kinematic vehicle; returns the summary and the per-pose trace."""
    s = mission.scenario
    k = s.kinematic
    controller = GuidanceController.from_mission(mission, speed_m_s=k.speed_m_s)
    current = np.asarray(s.sim.current_m_s, dtype=float)
    summary = RunSummary.for_mission(mission, controller.path)
    trace = KinematicTrace()
    p = np.array(s.start.position, dtype=float)
    psi = math.radians(s.start.heading_deg)
    pose_period = 1.0 / mission.lab.qtm.stream_rate_hz
    n_steps = int(round(s.duration_s / k.step_s))
    next_pose = 0.0
    theta_cmd = psi
    moving = any_moving(mission.obstacles)
    for i in range(n_steps + 1):
        t = i * k.step_s
        if t + 1e-9 >= next_pose:
            next_pose += pose_period
            step = controller.update(t, p, psi, known_states(mission.obstacles, t) if moving else None)
            theta_cmd = step.theta_ref_filtered
            summary.add(t, p, step)
            trace.t.append(t)
            trace.cm.append(p.copy())
            trace.steps.append(step)
            if step.finished:
                break
        psi += k.step_s / k.heading_lag_s * (unwrap_near(theta_cmd, psi) - psi)
        p = p + k.step_s * (k.speed_m_s * np.array([math.cos(psi), math.sin(psi)]) + current)
    return summary.result(), trace
