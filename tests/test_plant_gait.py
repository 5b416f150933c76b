"""Open-loop swimming on the dynamic plant: forward motion, heading, turning sign, amplitude, current."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from mamba_core.config import CONFIG_DIR, load_robot
from mamba_core.config.scenario import ControlSpec
from mamba_hil.cli import main
from sim_plant.batch import BatchPlant
from sim_plant.gait_study import Gait, characterise
from sim_plant.params import PlantParams

ROBOT = load_robot(CONFIG_DIR / "robot" / "mamba.yaml")
PARAMS = PlantParams.from_robot(ROBOT, step_s=0.01)
DEG = math.radians
# One batch: the lab gait (alpha 30, omega 90, delta 50) with phi0 = 0, +10, -10 deg, then alpha 10, 20.
ALPHA = np.radians([30, 30, 30, 10, 20])
PHI0 = np.radians([0, 10, -10, 0, 0])


@pytest.fixture(scope="module")
def swims():
    return characterise(PARAMS, Gait(ALPHA, DEG(90), DEG(50), PHI0), 48.0, reference_rate_hz=ControlSpec().rate_hz)


def test_lab_gait_moves_the_robot_forward_along_its_heading(swims):
    assert swims.forward_speed[0] > 0.1  # m/s; about a tenth of a body length per second or more
    assert swims.cm_lateral_amplitude[0] < 0.05
    assert swims.tracking_rms[0] < math.radians(3)  # the servos follow the gait


def test_zero_offset_keeps_the_mean_heading(swims):
    assert abs(math.degrees(swims.turn_rate[0])) * 60.0 < 1.0  # deg/min, after the first cycles


def test_positive_offset_turns_clockwise_negative_counter_clockwise(swims):
    # docs/conventions.md: phi0 > 0 turns clockwise, so phi0 = +kp * (theta - theta_ref) is stabilising.
    assert swims.turn_rate[1] < -DEG(2)
    assert swims.turn_rate[2] > DEG(2)
    assert swims.turn_rate[1] == pytest.approx(-swims.turn_rate[2], rel=1e-6)


def test_forward_speed_grows_with_amplitude_from_10_to_30_deg(swims):
    v10, v20, v30 = swims.forward_speed[3], swims.forward_speed[4], swims.forward_speed[0]
    assert 0 < v10 < v20 < v30


def test_constant_current_carries_a_passive_robot_along():
    current = (0.03, 0.04)  # 0.05 m/s, not along the body
    params = PlantParams.from_robot(ROBOT, step_s=0.01, current=current)
    plant = BatchPlant(params, 2)
    plant.reset(cm=(0.0, 0.0), heading=np.array([0.0, 2.0]))
    plant.set_modes("limp", robots=1)  # one holds its joints straight, one is limp
    plant.step(4000)
    np.testing.assert_allclose(plant.cm_velocity, np.broadcast_to(current, (2, 2)), atol=1e-4)
    np.testing.assert_allclose(plant.joint_angles(), 0.0, atol=1e-9)


def test_gait_command_prints_the_three_numbers_and_the_parameters(capsys):
    argv = ["gait", "--alpha-deg", "30", "--omega-deg-s", "90", "--delta-deg", "50", "--duration-s", "12", "--json"]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["forward_speed_m_s"] > 0.1
    assert abs(out["turn_rate_deg_s"]) < 0.1
    assert 0 < out["cm_lateral_amplitude_m"] < 0.05
    assert set(out["params"]) == {
        "n_links", "link_length_m", "link_mass_kg", "link_inertia_kg_m2", "c_t", "c_n", "mu_n",
        "lambda_1", "lambda_2", "lambda_3", "step_s",
    }
    assert out["params"]["c_n"] == pytest.approx(8.4)


def test_gait_command_rejects_a_run_too_short_to_average(capsys):
    argv = ["gait", "--alpha-deg", "30", "--omega-deg-s", "90", "--delta-deg", "50", "--duration-s", "5"]
    assert main(argv) == 2
    assert "gait cycles" in capsys.readouterr().err
