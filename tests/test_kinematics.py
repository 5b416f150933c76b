"""The estimator recovers link poses and the CM exactly from forward-kinematics head poses."""

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from mamba_core.body_geometry import estimate_links, marker_from_head_center

L = 0.14


def forward_kinematics(cm, link_angles):
    """Independent construction from the plant-model notes: X = -l K^T cos(theta) + e p_x (l = L/2)."""
    n = len(link_angles)
    a = np.zeros((n - 1, n))
    d = np.zeros((n - 1, n))
    for i in range(n - 1):
        a[i, i] = a[i, i + 1] = 1
        d[i, i], d[i, i + 1] = 1, -1
    k = a.T @ np.linalg.inv(d @ d.T) @ d
    half = L / 2
    x = -half * k.T @ np.cos(link_angles) + cm[0]
    y = -half * k.T @ np.sin(link_angles) + cm[1]
    return np.column_stack((x, y))


@settings(max_examples=200)
@given(
    arrays(float, 10, elements=st.floats(-math.pi, math.pi)),
    st.floats(-20, 20),
    st.floats(-20, 20),
    st.tuples(st.floats(-0.1, 0.1), st.floats(-0.1, 0.1)),
)
def test_estimator_recovers_links_and_cm(theta, cx, cy, offset):
    centers = forward_kinematics(np.array([cx, cy]), theta)
    phi = theta[:-1] - theta[1:]
    marker = marker_from_head_center(centers[-1], theta[-1], offset)
    est = estimate_links(marker, theta[-1], phi, L, offset)
    np.testing.assert_allclose(est.centers, centers, atol=1e-9)
    np.testing.assert_allclose(est.angles, theta, atol=1e-12)
    np.testing.assert_allclose(est.cm, [cx, cy], atol=1e-9)


def test_adjacent_link_ends_meet():
    rng = np.random.default_rng(3)
    theta = rng.uniform(-1, 1, 10)
    est = estimate_links(np.zeros(2), theta[-1], theta[:-1] - theta[1:], L)
    d = np.column_stack((np.cos(est.angles), np.sin(est.angles)))
    front = est.centers[:-1] + L / 2 * d[:-1]
    back = est.centers[1:] - L / 2 * d[1:]
    np.testing.assert_allclose(front, back, atol=1e-12)
