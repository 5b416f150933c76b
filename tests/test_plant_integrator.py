"""The fixed-step integrator against scipy's adaptive reference solution on the lab gait."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from mamba_core.config import CONFIG_DIR, load_robot
from mamba_core.config.scenario import ControlSpec, SimSpec
from sim_plant.batch import BatchPlant, servo_derivative
from sim_plant.gait_study import Gait
from sim_plant.params import PlantParams

ROBOT = load_robot(CONFIG_DIR / "robot" / "mamba.yaml")
LAB_GAIT = Gait(math.radians(30), math.radians(90), math.radians(50))


def fixed_and_reference_cm(params: PlantParams, seconds: float = 20.0) -> tuple[np.ndarray, np.ndarray]:
    """CM after ``seconds`` of the lab gait: fixed-step plant, and DOP853 (rtol 1e-10) on the same
    references, which arrive at the CAN rate and are held."""
    hold = 1.0 / ControlSpec().rate_hz
    per_hold = int(round(hold / params.step_s))
    plant = BatchPlant(params, 1)
    y = plant.y[0].copy()
    on = np.ones((1, params.n_joints), dtype=bool)
    for k in range(int(round(seconds / hold))):
        t0 = k * hold
        reference = LAB_GAIT.angles(t0, params.n_joints)
        plant.set_references(reference)
        plant.step(per_hold)
        f = servo_derivative(params, reference[None], on)
        sol = solve_ivp(lambda t, z, f=f: f(t, z[None])[0], (t0, t0 + hold), y, method="DOP853", rtol=1e-10, atol=1e-12)
        y = sol.y[:, -1]
    return plant.cm[0], y[params.n_links : params.n_links + 2]


@pytest.mark.slow  # ~15 s of CPU: 1000 adaptive solves
def test_configured_step_stays_within_1cm_of_the_reference_solution_after_20s_of_gait():
    fixed, reference = fixed_and_reference_cm(PlantParams.from_robot(ROBOT, step_s=SimSpec().step_s))
    assert np.linalg.norm(reference) > 2.0  # it swam
    assert np.linalg.norm(fixed - reference) < 0.01
