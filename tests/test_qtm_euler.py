"""QTM's Euler angles (drivers/qtm_wire.py) in closed form, held to scipy's intrinsic "XYZ" over all
rotations: the driver and the emulator convert once per frame without scipy."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from drivers import qtm_wire as wire

ANGLE = st.floats(-180.0, 180.0)
PITCH = st.floats(-90.0, 90.0)


@given(ANGLE, PITCH, ANGLE)
def test_the_matrix_of_euler_angles_is_scipys(roll, pitch, yaw):
    expected = Rotation.from_euler(wire.EULER_SEQUENCE, [roll, pitch, yaw], degrees=True).as_matrix()
    assert np.allclose(wire.rotation_from_euler(roll, pitch, yaw), expected, rtol=0.0, atol=1e-14)


@given(st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 1e-3))
def test_the_euler_angles_of_any_rotation_are_scipys_and_give_it_back(quaternion):
    rotation = Rotation.from_quat(quaternion)
    matrix = rotation.as_matrix()
    angles = wire.euler_from_rotation(matrix)
    assert np.allclose(wire.rotation_from_euler(*angles), matrix, rtol=0.0, atol=1e-9)  # the same rotation
    if abs(matrix[0, 2]) < 1.0 - 1e-9:  # away from gimbal lock the angles are unique: scipy's
        expected = rotation.as_euler(wire.EULER_SEQUENCE, degrees=True)
        apart = (np.subtract(angles, expected) + 180.0) % 360.0 - 180.0  # -180 and 180 are one angle
        assert np.allclose(apart, 0.0, rtol=0.0, atol=1e-6), (angles, expected)


def test_at_gimbal_lock_yaw_is_zero_as_scipy_has_it():
    for pitch in (90.0, -90.0):
        matrix = np.array(wire.rotation_from_euler(30.0, pitch, 0.0))
        roll, got_pitch, yaw = wire.euler_from_rotation(matrix)
        assert (round(roll, 9), got_pitch, yaw) == (30.0, pitch, 0.0)
        assert math.isclose(got_pitch, pitch)
