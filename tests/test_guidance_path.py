"""The path's geometry decides the motion, not its sampling (issue 11 §4).

The same line as 2 waypoints or thousands, rotated and shifted anywhere, gives the same run; dense polylines
of curves are followed smoothly; a segment change is never a switch of (7).
"""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mamba_core.config import CONFIG_DIR, load_mission
from mamba_core.config.loader import Mission
from mamba_hil.guidance_controller import GuidanceController
from mamba_hil.path import SEARCH_WINDOW, PolylinePath
from mamba_hil.runners.dynamic import run_closed_loop
from mamba_hil.runners.kinematic_preview import run_kinematic

FIG7 = CONFIG_DIR / "scenarios" / "fig7.yaml"


def transformed(mission: Mission, waypoints: np.ndarray, angle: float = 0.0, shift=(0.0, 0.0)) -> Mission:
    """The mission with the given path (in the scenario's frame), everything rotated by ``angle`` and shifted."""
    c, s = math.cos(angle), math.sin(angle)

    def move(p):
        return (c * p[0] - s * p[1] + shift[0], s * p[0] + c * p[1] + shift[1])

    sc = mission.scenario
    return mission.with_scenario(sc.model_copy(update={
        "path": sc.path.model_copy(update={"waypoints": [move(w) for w in np.asarray(waypoints)]}),
        "obstacles": [o.model_copy(update={"center": move(o.center)}) for o in sc.obstacles],
        "start": sc.start.model_copy(update={"position": move(sc.start.position),
                                             "heading_deg": sc.start.heading_deg + math.degrees(angle)}),
    }))


def line(length: float, spacing: float | None) -> np.ndarray:
    n = 2 if spacing is None else int(round(length / spacing)) + 1
    return np.column_stack((np.linspace(0.0, length, n), np.zeros(n)))


def same_run(a: dict, b: dict, clearance_m: float = 0.02, switch_s: float = 0.5) -> None:
    assert b["min_clearance_m"] == pytest.approx(a["min_clearance_m"], abs=clearance_m)
    assert [(s["from"], s["to"]) for s in b["mode_switches"]] == [(s["from"], s["to"]) for s in a["mode_switches"]]
    assert [s["t"] for s in b["mode_switches"]] == pytest.approx([s["t"] for s in a["mode_switches"]], abs=switch_s)


@given(
    angle=st.floats(-math.pi, math.pi),
    shift=st.tuples(st.floats(-50, 50), st.floats(-50, 50)),
    n=st.integers(2, 2000),
    p=st.tuples(st.floats(-5, 35), st.floats(-4, 4)),
)
def test_look_ahead_point_and_cross_track_do_not_depend_on_the_sampling(angle, shift, n, p):
    c, s = math.cos(angle), math.sin(angle)
    rot = np.array([[c, -s], [s, c]])
    sparse = PolylinePath(line(30.0, None) @ rot.T + shift)
    dense = PolylinePath(np.column_stack((np.linspace(0, 30, n), np.zeros(n))) @ rot.T + shift)
    q = rot @ np.array(p) + shift
    i, _ = sparse.advance(0, q)
    j = 0
    for _ in range(n // SEARCH_WINDOW + 1):  # a start far along the path is caught up within bounded steps
        j, _ = dense.advance(j, q)
    np.testing.assert_allclose(dense.look_ahead(j, q, 2.5), sparse.look_ahead(i, q, 2.5), atol=1e-9)
    assert dense.cross_track(j, q) == pytest.approx(sparse.cross_track(i, q), abs=1e-9)


def test_advance_examines_a_bounded_window_of_segments():
    path = PolylinePath(line(1000.0, 0.01))  # 100 001 waypoints
    far = np.array([900.0, 0.3])
    index, finished = path.advance(0, far)
    assert index == SEARCH_WINDOW - 1 and not finished  # one update looks SEARCH_WINDOW segments ahead, no more


@pytest.mark.parametrize("spacing", [0.1, 0.01])
def test_fig7_as_dense_collinear_waypoints_is_the_same_run_kinematic(spacing):
    mission = load_mission(FIG7)
    base, _ = run_kinematic(mission)
    dense, trace = run_kinematic(transformed(mission, line(30.0, spacing)))
    same_run(base, dense)
    assert not any(s.switched and s.mode == 1 and trace.steps[k - 1].mode == 1 for k, s in enumerate(trace.steps))


@settings(max_examples=6, deadline=None)
@given(angle=st.floats(-math.pi, math.pi), shift=st.tuples(st.floats(-20, 20), st.floats(-20, 20)),
       spacing=st.sampled_from([None, 0.5, 0.05, 0.02]))
def test_fig7_rotated_shifted_and_resampled_is_the_same_run_kinematic(angle, shift, spacing):
    mission = load_mission(FIG7)
    base, _ = run_kinematic(mission)
    moved, _ = run_kinematic(transformed(mission, line(30.0, spacing), angle, shift))
    same_run(base, moved)


def test_fig7_as_one_centimetre_waypoints_is_the_same_run_dynamic():
    mission = load_mission(FIG7)
    base, _ = run_closed_loop(mission)
    dense, _ = run_closed_loop(transformed(mission, line(30.0, 0.01), math.radians(30), (4.0, -3.0)))
    same_run(base, dense, switch_s=1.0)


def arc(radius: float, sweep: float, spacing: float) -> np.ndarray:
    """A straight lead-in of 3 m, then an arc turning left, sampled every ``spacing`` metres."""
    n = max(2, int(round(radius * sweep / spacing)) + 1)
    a = np.linspace(0.0, sweep, n)
    curve = np.column_stack((3.0 + radius * np.sin(a), radius * (1 - np.cos(a))))
    return np.vstack(([0.0, 0.0], curve))


def arc_mission(spacing: float) -> Mission:
    mission = load_mission(FIG7)
    sc = mission.scenario
    return transformed(mission.with_scenario(sc.model_copy(update={"obstacles": []})), arc(12.0, math.pi / 2, spacing))


@pytest.mark.parametrize("spacing", [0.02, 0.5])
def test_a_densely_sampled_arc_is_followed_smoothly_kinematic(spacing):
    summary, trace = run_kinematic(arc_mission(spacing))
    assert trace.steps[-1].finished and summary["mode_switches"] == []
    assert not any(s.switched for s in trace.steps)
    raw = np.unwrap([s.theta_ref_raw for s in trace.steps])
    assert np.max(np.abs(np.diff(raw))) < math.radians(1.0)  # 10 Hz poses: no step in the reference
    end = np.array(trace.cm[-1])
    assert abs(math.hypot(end[0] - 3.0, end[1] - 12.0) - 12.0) < 0.1  # on the arc at the end


def test_a_densely_sampled_arc_and_a_coarse_one_give_the_same_track_dynamic():
    fine, loop_fine = run_closed_loop(arc_mission(0.02))
    coarse, _ = run_closed_loop(arc_mission(0.2))
    for s in (fine, coarse):
        assert s["stop_reason"] == "path end reached"
        assert s["mode_switches"] == []
    assert fine["final_cross_track_mean_m"] == pytest.approx(coarse["final_cross_track_mean_m"], abs=0.02)
    # Line of sight on a circle of radius R cuts inside by about Delta^2 / (2 R) (docs/guidance.md): 0.26 m.
    assert 0.0 < fine["final_cross_track_mean_m"] < 2.5**2 / (2 * 12.0) + 0.02


def test_a_segment_change_is_not_a_switch_even_in_mode2():
    mission = transformed(load_mission(FIG7), line(30.0, 0.05))
    controller = GuidanceController.from_mission(mission)
    # Hold the robot beside the obstacle, moving along the path: Mode 2 over many segment changes.
    steps = [controller.update(0.1 * k, np.array([6.2 + 0.01 * k, 0.3]), 0.3) for k in range(60)]
    assert all(s.mode == 2 for s in steps[1:])
    assert len({s.segment for s in steps}) > 5
    assert not any(s.switched for s in steps[2:])
