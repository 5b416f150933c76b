"""PD heading control (8) in the project's convention, saturation, and the heading-rate filter."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from mamba_core.body_geometry import link_angles
from mamba_hil.gait import clamp_references, lateral_undulation
from mamba_hil.heading_control import HeadingRateEstimator, heading_offset

KP, KD, MAX = 0.56, 0.03, math.radians(20)


def test_positive_offset_curves_the_body_clockwise_towards_the_head():
    """phi_i = theta_i - theta_{i+1}: a positive offset makes link angles fall from tail to head."""
    theta = link_angles(0.0, np.full(9, math.radians(5)))
    assert np.all(np.diff(theta) < 0)


@pytest.mark.parametrize("error_deg", [5.0, 30.0, -5.0, -30.0])
def test_heading_error_gives_the_offset_that_turns_back(error_deg):
    """Heading left of the reference (error > 0) needs a clockwise turn, which phi_0 > 0 gives."""
    phi0, err = heading_offset(math.radians(error_deg), 0.0, 0.0, 0.0, KP, KD, MAX)
    assert err == pytest.approx(math.radians(error_deg))
    assert math.copysign(1, phi0) == math.copysign(1, error_deg)
    turn_direction = -math.copysign(1, phi0)  # + is counter-clockwise; phi_0 > 0 turns clockwise
    assert turn_direction == -math.copysign(1, error_deg)  # always towards the reference


@given(st.floats(-100, 100), st.floats(-10, 10), st.floats(-100, 100), st.floats(-10, 10))
def test_offset_is_saturated(heading, rate, ref, ref_rate):
    phi0, err = heading_offset(heading, rate, ref, ref_rate, KP, KD, MAX)
    assert abs(phi0) <= MAX
    assert -math.pi < err <= math.pi


def test_error_is_wrapped_across_pi():
    phi0, err = heading_offset(math.radians(179), 0.0, math.radians(-179), 0.0, KP, 0.0, MAX)
    assert err == pytest.approx(math.radians(-2))
    assert phi0 == pytest.approx(KP * math.radians(-2))


def test_derivative_term_damps_the_rate_error():
    phi0, _ = heading_offset(0.0, 0.2, 0.0, 0.0, 0.0, KD, MAX)
    assert phi0 == pytest.approx(KD * 0.2)


def test_rate_estimator_follows_a_turn_across_the_wrap_and_filters_noise():
    rng = np.random.default_rng(1)
    est = HeadingRateEstimator(0.3)
    true_rate = 0.2
    for k in range(400):  # 40 s at 10 Hz: the heading wraps around +-pi more than once
        t = 0.1 * k
        est.update(t, math.remainder(true_rate * t + rng.normal(0, 0.005), 2 * math.pi))
    assert est.rate == pytest.approx(true_rate, abs=0.03)
    raw = HeadingRateEstimator(0.0)
    for k in range(400):
        raw.update(0.1 * k, math.remainder(true_rate * 0.1 * k, 2 * math.pi))
    assert raw.rate == pytest.approx(true_rate, abs=1e-9)


def test_rate_estimator_ignores_repeated_or_backward_stamps():
    est = HeadingRateEstimator(0.0)
    est.update(0.0, 0.0)
    est.update(0.1, 0.01)
    assert est.update(0.1, 5.0) == pytest.approx(0.1)
    assert est.update(0.05, -5.0) == pytest.approx(0.1)


def test_gait_is_the_lateral_undulation_with_offset():
    a, w, d = math.radians(30), math.radians(90), math.radians(50)
    phi = lateral_undulation(1.3, a, w, d, 0.1, 9)
    expected = [a * math.sin(w * 1.3 + i * d) + 0.1 for i in range(9)]
    np.testing.assert_allclose(phi, expected)
    np.testing.assert_allclose(lateral_undulation(1.3, a, w, d, 0.0, 9, amplitude_scale=0.0), 0.0)


@given(st.lists(st.one_of(st.floats(allow_nan=True, allow_infinity=True)), min_size=1, max_size=20))
def test_clamp_keeps_every_reference_inside_the_limits(values):
    out = clamp_references(np.array(values, dtype=float), math.radians(60))
    assert np.all(np.isfinite(out))
    assert np.all(np.abs(out) <= math.radians(60))
