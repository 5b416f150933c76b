"""Holding the path in a current (issue 14): integral LOS, the current observer, their switch behaviour,
anti-windup, and the zero-current equivalence with the paper's guidance."""

import math
from itertools import pairwise

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pydantic import ValidationError

from mamba_core.config import CONFIG_DIR, load_mission
from mamba_core.config.loader import Mission
from mamba_core.config.scenario import CurrentSpec
from mamba_hil.current import CurrentObserver, IntegralLOS, crab_angle, ilos_offset, ilos_rate
from mamba_hil.guidance import path_following_velocity
from mamba_hil.guidance_controller import GuidanceController
from mamba_hil.runners.dynamic import run_closed_loop
from mamba_hil.runners.kinematic_preview import run_kinematic

SCENARIOS = CONFIG_DIR / "scenarios"


def with_current(mission: Mission, current=(0.0, 0.0), obstacles=None, **spec) -> Mission:
    sc = mission.scenario
    g = sc.guidance
    update = {"guidance": g.model_copy(update={"current": g.current.model_copy(update=spec)}),
              "sim": sc.sim.model_copy(update={"current_m_s": tuple(current)})}
    if obstacles is not None:
        update["obstacles"] = obstacles
    return mission.with_scenario(sc.model_copy(update=update))


# ----- the laws ---------------------------------------------------------------------------------------

@given(st.floats(-5, 5), st.floats(-50, 50), st.floats(0.1, 10))
def test_integral_los_with_zero_gain_is_the_paper_law(y, y_int, delta):
    k_tran, v = 0.05 / delta, 0.05
    theta_ilos = -math.atan(ilos_offset(y, y_int, 0.0) / delta)
    theta_paper = math.atan2(*path_following_velocity(np.array([0.0, y]), k_tran, v)[::-1])
    assert theta_ilos == pytest.approx(theta_paper, abs=1e-12)
    assert ilos_rate(y, y_int, 0.0, delta) == pytest.approx(delta * y / (y * y + delta * delta))


@given(st.floats(0, 2 * math.pi), st.floats(0.0, 0.099), st.floats(-math.pi, math.pi), st.floats(0.1, 0.5))
def test_crab_angle_makes_the_ground_velocity_point_along_the_course(direction, speed, course, u):
    current = speed * np.array([math.cos(direction), math.sin(direction)])
    crab = crab_angle(current, course, u, math.radians(60))
    if abs(-math.sin(course) * current[0] + math.cos(course) * current[1]) > math.sin(math.radians(60)) * u:
        assert abs(crab) == pytest.approx(math.radians(60))  # too strong to hold: saturated
        return
    psi = course + crab
    ground = u * np.array([math.cos(psi), math.sin(psi)]) + current
    across = -math.sin(course) * ground[0] + math.cos(course) * ground[1]
    along = math.cos(course) * ground[0] + math.sin(course) * ground[1]
    assert abs(across) < 1e-12 and along > 0


def swim(current, heading, speed=0.2, seconds=120.0, rate=10.0, sway=0.02, period=4.0):
    """A robot swimming straight at ``heading`` through a current, with the gait's sway and head swing."""
    t = np.arange(0.0, seconds, 1.0 / rate)
    e, n = np.array([math.cos(heading), math.sin(heading)]), np.array([-math.sin(heading), math.cos(heading)])
    p = t[:, None] * (speed * e + np.asarray(current)) + sway * np.sin(2 * math.pi * t / period)[:, None] * n
    return t, p, heading + math.radians(12) * np.cos(2 * math.pi * t / period)


@given(st.floats(0, 2 * math.pi), st.floats(0.0, 0.08), st.floats(-math.pi, math.pi))
def test_the_observer_finds_a_constant_current_of_any_direction(direction, speed, heading):
    current = speed * np.array([math.cos(direction), math.sin(direction)])
    observer = CurrentObserver(speed=0.2, window_s=4.0, time_constant_s=8.0, max_speed=0.15)
    for t, p, psi in zip(*swim(current, heading), strict=True):
        observer.update(t, p, psi)
    # The head swings symmetrically, so its circular mean is the swimming direction; the sway averages out.
    np.testing.assert_allclose(observer.estimate, current, atol=2e-3)


def test_the_observer_holds_while_turning_and_saturates():
    observer = CurrentObserver(speed=0.2, window_s=4.0, time_constant_s=2.0, max_speed=0.05,
                               max_turn_rate=math.radians(2.0))
    for t, p, psi in zip(*swim((0.0, 0.3), 0.0, seconds=60.0), strict=True):  # far faster than the limit
        est = observer.update(t, p, psi)
    assert math.hypot(*est) == pytest.approx(0.05)
    end = p
    held = None
    for k in range(1, 400):  # then a turn of 6 deg/s: once the window sees the turn, no more learning
        a = math.radians(6.0) * 0.1 * k
        observer.update(60.0 + 0.1 * k, end + np.array([5 * math.sin(a), 5 * (1 - math.cos(a))]), a)
        if k == 40:
            held = observer.estimate.copy()
    np.testing.assert_array_equal(observer.estimate, held)


def test_integral_is_clamped_and_only_integrates_near_the_path():
    ilos = IntegralLOS(gain=0.1, look_ahead=2.5, max_crab=math.radians(30), band=0.15)
    for _ in range(100000):
        ilos.update(0.1, 0.1, active=True)
    assert ilos.offset == pytest.approx(2.5 * math.tan(math.radians(30)))  # |sigma y_int| <= Delta tan(max crab)
    before = ilos.value
    ilos.update(-0.5, 0.1, active=True)  # outside the band: the return from Mode 2 is not a bias
    ilos.update(-0.1, 0.1, active=False)  # Mode 2: frozen
    assert ilos.value == before


def test_current_spec_is_validated():
    with pytest.raises(ValidationError, match="method"):
        CurrentSpec(method="magic")
    for field, bad in [("integral_gain", -0.1), ("speed_m_s", 0.0), ("max_crab_deg", 90.0), ("observer_time_s", 0.0)]:
        with pytest.raises(ValidationError, match=field):
            CurrentSpec(**{field: bad})


# ----- closed loop: kinematic preview ----------------------------------------------------------------

def test_kinematic_preview_drifts_with_the_current_and_the_default_holds_the_path():
    fig7 = load_mission(SCENARIOS / "fig7.yaml")
    paper, _ = run_kinematic(with_current(fig7, (0.0, 0.04), obstacles=[], method="none"))
    held, _ = run_kinematic(with_current(fig7, (0.0, 0.04), obstacles=[]))
    # The paper's law settles where k_tran * y * U / v balances the current: y = c * Delta / U (0.49 m).
    speed = fig7.scenario.kinematic.speed_m_s
    assert paper["final_cross_track_mean_m"] == pytest.approx(0.04 * 2.5 / speed, abs=0.05)
    assert abs(held["final_cross_track_mean_m"]) < 0.05


@pytest.mark.parametrize("name", ["fig6", "fig7", "fig8"])
def test_still_water_default_is_the_paper_run_within_tolerance_kinematic(name):
    mission = load_mission(SCENARIOS / f"{name}.yaml")
    paper, _ = run_kinematic(with_current(mission, method="none"))
    default, _ = run_kinematic(mission)
    assert default["min_clearance_m"][0] == pytest.approx(paper["min_clearance_m"][0], abs=0.05)
    assert [s["t"] for s in default["mode_switches"]] == pytest.approx([s["t"] for s in paper["mode_switches"]], abs=1.0)


def test_integral_method_with_zero_gain_is_the_paper_run_exactly():
    mission = with_current(load_mission(SCENARIOS / "fig7.yaml"), (0.02, -0.03))
    _, paper = run_kinematic(with_current(mission, (0.02, -0.03), method="none"))
    _, zero = run_kinematic(with_current(mission, (0.02, -0.03), method="integral", integral_gain=0.0))
    assert [s.theta_ref_raw for s in zero.steps] == [s.theta_ref_raw for s in paper.steps]
    assert [s.phi0 for s in zero.steps] == [s.phi0 for s in paper.steps]


def test_at_a_switch_the_integral_is_kept_and_frozen_through_mode2_and_the_estimate_runs_on():
    mission = with_current(load_mission(SCENARIOS / "fig7.yaml"), (0.0, 0.04))
    _, trace = run_kinematic(mission)
    steps = trace.steps
    entered = [k for k in range(1, len(steps)) if steps[k].mode == 2 and steps[k - 1].mode == 1]
    left = [k for k in range(1, len(steps)) if steps[k].mode == 1 and steps[k - 1].mode == 2]
    assert entered and left
    frozen = steps[entered[0] - 1].ilos_offset
    assert frozen != 0.0  # it had learnt something before the obstacle
    assert all(s.ilos_offset == frozen for s in steps[entered[0]:left[-1]])
    assert steps[left[-1]].ilos_offset == pytest.approx(frozen, abs=1e-4)  # kept at the switch back
    estimates = np.array([s.current_estimate for s in steps])
    jumps = np.abs(np.diff(estimates, axis=0)).max()
    assert jumps < 0.01  # never reset at a switch: a property of the water, not of the mode
    assert estimates[-1] == pytest.approx([0.0, 0.04], abs=0.01)


def test_a_long_mode2_arc_winds_nothing_up():
    """Ten minutes of circling an obstacle far from the path: the integral is frozen, the estimate holds."""
    mission = load_mission(SCENARIOS / "fig7.yaml")
    controller = GuidanceController.from_mission(mission)
    center, radius, omega = np.array([8.0, 0.0]), 1.6, 0.12
    steps = []
    for k in range(6000):
        t = 0.1 * k
        a = math.pi - omega * t  # clockwise from behind the obstacle, as nu = +1 turns
        p = center + radius * np.array([math.cos(a), math.sin(a)])
        steps.append(controller.update(t, p, a - math.pi / 2))
    in2 = [s for s in steps if s.mode == 2]
    assert len(in2) > 1000
    for before, step in pairwise(steps):
        if step.mode == 2:  # frozen through every Mode-2 stretch
            assert step.ilos_offset == before.ilos_offset
    assert max(abs(s.ilos_offset) for s in steps) < 0.01  # the brief Mode-1 crossings of the path add ~nothing
    assert max(math.hypot(*s.current_estimate) for s in steps) < 0.02  # turning: the observer does not learn
    assert all(abs(s.crab) <= math.radians(mission.scenario.guidance.current.max_crab_deg) + 1e-12 for s in steps)


# ----- closed loop: dynamic plant --------------------------------------------------------------------

@pytest.mark.parametrize("direction_deg", [0, 90, 315])
def test_dynamic_plant_in_a_current_keeps_r_s_and_returns_to_the_path(direction_deg):
    a = math.radians(direction_deg)
    mission = with_current(load_mission(SCENARIOS / "fig7.yaml"), (0.05 * math.cos(a), 0.05 * math.sin(a)))
    paper, _ = run_closed_loop(with_current(mission, mission.scenario.sim.current_m_s, method="none"))
    summary, _ = run_closed_loop(mission)
    assert not summary["r_s_violated"]
    assert summary["stop_reason"] == "path end reached"
    assert abs(summary["final_cross_track_mean_m"]) < 0.05
    assert summary["min_clearance_m"][0] > 0.05
    if direction_deg == 90:  # across the path the paper's law keeps a large offset
        assert abs(paper["final_cross_track_mean_m"]) > 0.3


class CrossTrack:
    """The guidance's cross-track and mode at every update (a control-loop sink)."""

    def __init__(self) -> None:
        self.rows: list[tuple[float, float, int]] = []

    def write(self, channel: str, message: dict, t: float) -> None:
        if channel == "/guidance":
            self.rows.append((message["t"], message["cross_track"], message["mode"]))

    def settle_time(self, period: float = 4.0, tolerance: float = 0.05) -> float:
        """Seconds from the last switch back to Mode 1 until the gait-cycle mean stays within ``tolerance``."""
        t, y, mode = (np.array(v) for v in zip(*self.rows, strict=True))
        back = np.flatnonzero((mode[1:] == 1) & (mode[:-1] == 2))[-1] + 1
        mean = np.array([y[(t > ti - period) & (t <= ti)].mean() for ti in t])
        outside = np.flatnonzero((np.abs(mean) >= tolerance) | (np.arange(t.size) < back))
        return float(t[outside[-1] + 1] - t[back]) if outside[-1] < t.size - 1 else math.inf


def test_a_head_current_is_settled_as_fast_as_still_water_with_the_ground_scaled_look_ahead():
    mission = with_current(load_mission(SCENARIOS / "fig7.yaml"), (-0.05, 0.0))
    settled = {}
    for scaled in (True, False):
        trace = CrossTrack()
        summary, _ = run_closed_loop(with_current(mission, (-0.05, 0.0), ground_scaled_look_ahead=scaled), trace)
        assert not summary["r_s_violated"]
        settled[scaled] = trace.settle_time()
    assert settled[True] <= 60.0
    assert settled[True] < settled[False] - 5.0  # the fixed look-ahead needs longer at 0.15 m/s over ground


def test_shipped_current_scenario_holds_the_path_on_the_dynamic_plant():
    summary, _ = run_closed_loop(load_mission(SCENARIOS / "current.yaml"))
    assert not summary["r_s_violated"] and summary["stop_reason"] == "path end reached"
    assert abs(summary["final_cross_track_mean_m"]) < 0.05
