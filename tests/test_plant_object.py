"""The Plant object's interface: conventions, references, joint modes, outputs, batch consistency."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from mamba_core.body_geometry import links_from_head, marker_from_head_center
from mamba_core.config import CONFIG_DIR, load_robot
from sim_plant import dynamics
from sim_plant.batch import BatchPlant
from sim_plant.params import PlantParams
from sim_plant.plant import Plant

ROBOT = load_robot(CONFIG_DIR / "robot" / "mamba.yaml")
PARAMS = PlantParams.from_robot(ROBOT, step_s=0.01)


def settled_plant(references: dict[int, float], seconds: float = 3.0, params: PlantParams = PARAMS) -> Plant:
    plant = Plant(params)
    plant.reset(cm=(1.0, -2.0), heading=0.5)
    for joint, angle in references.items():
        plant.set_reference(joint, angle)
    plant.step(int(round(seconds / params.step_s)))
    return plant


def test_reset_gives_a_straight_robot_at_rest():
    plant = Plant(PARAMS)
    plant.reset(cm=(1.0, -2.0), heading=0.5)
    poses = plant.link_poses()
    assert plant.t == 0.0
    np.testing.assert_allclose(plant.cm, [1.0, -2.0])
    np.testing.assert_allclose(poses.angles, 0.5)
    np.testing.assert_allclose(poses.cm, [1.0, -2.0], atol=1e-12)
    np.testing.assert_allclose(plant.joint_angles(), 0.0)
    np.testing.assert_allclose(plant.cm_velocity, 0.0)
    # The head link is the last one, ahead of the CM along the heading.
    ahead = (poses.centers[-1] - plant.cm) @ np.array([math.cos(0.5), math.sin(0.5)])
    assert ahead == pytest.approx(4.5 * PARAMS.link_length)


def test_servo_drives_joint_angle_phi_i_of_the_convention():
    plant = settled_plant({1: 0.3, 9: -0.2})
    phi = plant.joint_angles()
    assert phi[0] == pytest.approx(0.3, abs=2e-3) and phi[8] == pytest.approx(-0.2, abs=2e-3)
    np.testing.assert_allclose(phi[1:8], 0.0, atol=2e-3)
    theta = plant.link_poses().angles
    assert theta[0] - theta[1] == pytest.approx(phi[0])  # phi_1 = theta_1 - theta_2 (tail joint)
    np.testing.assert_allclose(plant.joint_rates(), 0.0, atol=1e-3)


def test_link_poses_and_marker_agree_with_the_estimator_kinematics():
    plant = settled_plant({j: 0.1 * (-1) ** j for j in range(1, 10)}, seconds=1.0)
    poses = plant.link_poses()
    rebuilt = links_from_head(poses.centers[-1], poses.heading, plant.joint_angles(), PARAMS.link_length)
    np.testing.assert_allclose(rebuilt.centers, poses.centers, atol=1e-12)
    np.testing.assert_allclose(poses.cm, plant.cm, atol=1e-12)
    marked = replace(PARAMS, head_marker_offset=(0.05, 0.01), head_marker_height=0.15)
    p2 = settled_plant({3: 0.2}, seconds=0.5, params=marked)
    x, y, z, heading = p2.head_marker_pose()
    expected = marker_from_head_center(p2.link_poses().centers[-1], heading, (0.05, 0.01))
    np.testing.assert_allclose([x, y], expected)
    assert z == 0.15 and heading == p2.link_poses().heading


def test_bad_references_never_reach_a_joint():
    plant = Plant(PARAMS)
    plant.reset()
    plant.set_reference(4, 0.2)
    plant.set_reference(4, float("nan"))
    plant.set_reference(5, float("inf"))
    plant.set_reference(6, 5.0)  # beyond the 60 deg joint limit
    refs = plant.joint_references()
    assert refs[3] == 0.2 and refs[4] == 0.0 and refs[5] == pytest.approx(math.radians(60))
    with pytest.raises(ValueError):
        plant.set_reference(0, 0.1)
    with pytest.raises(ValueError):
        plant.set_reference(10, 0.1)
    with pytest.raises(ValueError):
        plant.set_mode(2, "floppy")
    plant.step(100)
    assert np.all(np.isfinite(plant.joint_angles()))


def test_limp_joint_gives_no_torque_and_stuck_joint_keeps_its_angle():
    plant = settled_plant({2: 0.3, 5: 0.3}, seconds=2.0)
    plant.set_mode(2, "stuck")
    plant.set_mode(5, "limp")
    stuck_angle = plant.joint_angles()[1]
    for j in range(1, 10):
        plant.set_reference(j, 0.4 * math.sin(j))
    plant.step(200)
    assert plant.joint_angles()[1] == pytest.approx(stuck_angle, abs=1e-10)
    assert plant.joint_torques()[4] == 0.0
    assert plant.joint_modes()[1:5] == ["stuck", "servo", "servo", "limp"]
    plant.set_mode(2, "servo")
    plant.step(300)
    assert plant.joint_angles()[1] == pytest.approx(0.4 * math.sin(2), abs=5e-3)


def test_reference_delay_postpones_the_motion():
    delayed = replace(PARAMS, servo=replace(PARAMS.servo, delay_s=0.1))
    plant = Plant(delayed)
    plant.reset()
    plant.set_reference(3, 0.3)
    plant.step(9)
    assert plant.joint_references()[2] == 0.0 and abs(plant.joint_angles()[2]) < 1e-9
    plant.step(2)
    assert plant.joint_references()[2] == 0.3


def test_batch_robots_evolve_like_single_plants():
    batch = BatchPlant(PARAMS, 3)
    batch.reset(cm=np.array([[0, 0], [1, 1], [2, -1.0]]), heading=np.array([0.0, 1.0, -2.0]))
    singles = []
    for cm, heading in (((0, 0), 0.0), ((1, 1), 1.0), ((2, -1.0), -2.0)):
        plant = Plant(PARAMS)
        plant.reset(cm=cm, heading=heading)
        singles.append(plant)
    for step in range(60):
        refs = 0.4 * np.sin(0.2 * step + np.arange(3)[:, None] + np.arange(9)[None, :])
        batch.set_references(refs)
        for k, plant in enumerate(singles):
            for j in range(9):
                plant.set_reference(j + 1, refs[k, j])
        batch.step()
        for plant in singles:
            plant.step()
    for k, plant in enumerate(singles):
        np.testing.assert_allclose(batch.cm[k], plant.cm, atol=1e-12)
        np.testing.assert_allclose(batch.joint_angles()[k], plant.joint_angles(), atol=1e-12)


def test_a_large_batch_gives_its_robots_the_result_of_a_small_one():
    count = 64
    big = BatchPlant(PARAMS, count)
    small = BatchPlant(PARAMS, 2)
    refs = 0.5 * np.sin(np.arange(count)[:, None] + np.arange(9)[None, :])
    big.set_references(refs)
    small.set_references(refs[:2])
    big.step(100)
    small.step(100)
    np.testing.assert_allclose(big.y[:2], small.y, atol=1e-10)


@settings(max_examples=300, deadline=None)
@given(arrays(float, (3, ROBOT.n_links), elements=st.floats(-1e6, 1e6, allow_nan=False)))
def test_joint_angles_and_rates_are_the_difference_matrix_bit_for_bit(theta):
    """The batch's phi = theta_i - theta_{i+1} (a slice difference) is D theta exactly, as the dynamics use it."""
    batch = BatchPlant(PARAMS, 3)
    n = ROBOT.n_links
    batch.y = np.concatenate((theta, np.zeros((3, 2)), theta[:, ::-1], np.zeros((3, 2))), axis=1)
    d = dynamics.difference_matrix(n)
    assert np.array_equal(batch.joint_angles(), theta @ d.T)
    assert np.array_equal(batch.joint_rates(), theta[:, ::-1] @ d.T)
