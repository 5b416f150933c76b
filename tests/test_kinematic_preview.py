"""The kinematic preview of the lab scenarios: Theorem 1 at the kinematic level, and frame invariance."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from mamba_core.config import CONFIG_DIR, load_mission
from mamba_core.config.loader import Mission
from mamba_hil.runners.kinematic_preview import run_kinematic

SCENARIOS = ["fig6", "fig7", "fig8"]


@pytest.fixture(scope="module", params=SCENARIOS)
def preview(request):
    mission = load_mission(CONFIG_DIR / "scenarios" / f"{request.param}.yaml")
    summary, trace = run_kinematic(mission)
    return mission, summary, trace


def test_no_violation_switch_inside_r_m_and_return_to_path(preview):
    mission, summary, trace = preview
    assert not summary["r_s_violated"]
    assert min(summary["min_clearance_m"]) > 0.0
    into2 = [s for s in summary["mode_switches"] if s["to"] == 2]
    assert into2, "the robot never avoided the obstacle"
    ob = mission.obstacles[0]
    for s in into2:
        assert s["inside_r_m"] and s["distance_m"] < ob.r_m
    assert abs(summary["final_cross_track_m"]) < 0.1
    assert trace.steps[-1].finished  # reached the end of the path


def test_robot_leaves_the_path_on_the_side_away_from_the_obstacle(preview):
    mission, _, trace = preview
    ob = mission.obstacles[0]
    y = np.array([p[1] for p in trace.cm])
    x = np.array([p[0] for p in trace.cm])
    beside = np.abs(x - ob.center[0]) < 0.5
    side = np.sign(np.mean(y[beside] - ob.center[1]))
    expected = -1 if ob.center[1] > 0 else +1  # nu: obstacle left -> pass right
    assert side == expected


def rotated(mission: Mission, angle: float, shift=(3.0, -2.0)) -> Mission:
    c, s = math.cos(angle), math.sin(angle)
    rot = lambda p: [c * p[0] - s * p[1] + shift[0], s * p[0] + c * p[1] + shift[1]]  # noqa: E731
    sc = mission.scenario
    new = sc.model_copy(
        update={
            "path": sc.path.model_copy(update={"waypoints": [tuple(rot(w)) for w in sc.path.waypoints]}),
            "obstacles": [o.model_copy(update={"center": tuple(rot(o.center))}) for o in sc.obstacles],
            "start": sc.start.model_copy(
                update={"position": tuple(rot(sc.start.position)), "heading_deg": sc.start.heading_deg + math.degrees(angle)}
            ),
        }
    )
    return mission.with_scenario(new)


@pytest.mark.parametrize("angle_deg", [90.0, -135.0, 200.0])
def test_a_rotated_scenario_gives_the_same_result(angle_deg):
    mission = load_mission(CONFIG_DIR / "scenarios" / "fig6.yaml")
    base, _ = run_kinematic(mission)
    turned, _ = run_kinematic(rotated(mission, math.radians(angle_deg)))
    assert turned["min_clearance_m"] == pytest.approx(base["min_clearance_m"], abs=1e-3)
    assert [s["t"] for s in turned["mode_switches"]] == pytest.approx([s["t"] for s in base["mode_switches"]])
    assert turned["final_cross_track_m"] == pytest.approx(base["final_cross_track_m"], abs=1e-3)


def test_polyline_path_advances_to_the_next_segment(tmp_path):
    text = (CONFIG_DIR / "scenarios" / "fig7.yaml").read_text()
    text = text.replace("waypoints: [[0.0, 0.0], [30.0, 0.0]]", "waypoints: [[0.0, 0.0], [15.0, 0.0], [15.0, 15.0]]")
    text = text.replace("robot: ../robot/mamba.yaml", f"robot: {CONFIG_DIR / 'robot' / 'mamba.yaml'}")
    f = tmp_path / "corner.yaml"
    f.write_text(text)
    summary, trace = run_kinematic(load_mission(f))
    segments = {s.segment for s in trace.steps}
    assert segments == {0, 1}
    assert trace.steps[-1].finished
    assert abs(trace.cm[-1][0] - 15.0) < 0.1  # back on the second leg, x = 15
    assert not summary["r_s_violated"]


def test_kinematic_command_prints_the_json_summary():
    out = subprocess.run(
        [sys.executable, "-m", "mamba_hil.cli", "kinematic", "--scenario", str(CONFIG_DIR / "scenarios" / "fig7.yaml"), "--json"],
        capture_output=True, text=True, check=True,
    )
    summary = json.loads(out.stdout)
    for key in ("r_s_violated", "min_clearance_m", "mode_switches", "final_cross_track_m", "max_abs_phi0_deg"):
        assert key in summary
    assert summary["r_s_violated"] is False
    assert {"t", "from", "to", "obstacle"} <= set(summary["mode_switches"][0])
