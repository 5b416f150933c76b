"""The guidance core on the dynamic plant, in one process, no wires: the paper's Figs. 6-8 with the lab's gains.

The plant is the Kelasidi model with the joint servos; poses reach the guidance at the lab's 10 Hz.
"""

import math

import pytest

from mamba_core.config import CONFIG_DIR, load_mission
from mamba_hil.runners.dynamic import run_closed_loop


@pytest.fixture(scope="module", params=["fig6", "fig7", "fig8"])
def closed_loop(request):
    mission = load_mission(CONFIG_DIR / "scenarios" / f"{request.param}.yaml")
    summary, loop = run_closed_loop(mission)
    return mission, summary, loop


def test_cm_never_enters_the_safe_radius(closed_loop):
    _, summary, _ = closed_loop
    assert summary["r_s_violated"] is False
    assert summary["min_clearance_m"][0] > 0.0


def test_switch_into_mode2_happens_inside_r_m(closed_loop):
    mission, summary, _ = closed_loop
    into2 = [s for s in summary["mode_switches"] if s["to"] == 2]
    assert into2
    assert all(s["distance_m"] < mission.obstacles[0].r_m for s in into2)


def test_robot_returns_to_the_path_after_the_obstacle(closed_loop):
    mission, summary, loop = closed_loop
    assert summary["stop_reason"] == "path end reached"
    assert abs(summary["final_cross_track_mean_m"]) < 0.1  # mean over the last gait cycle
    last_switch = summary["mode_switches"][-1]
    assert last_switch["to"] == 1 and last_switch["t"] < summary["duration_s"] - 60.0


def test_heading_controller_is_stabilising_on_the_plant(closed_loop):
    """Well after the obstacle the heading error stays small: (8) with the project's sign converges."""
    _, _, loop = closed_loop
    step = loop.last_step
    assert abs(math.degrees(step.heading_error)) < 25.0  # the head link swings ~+-12 deg with the gait
    assert abs(step.cross_track) < 0.15


@pytest.mark.parametrize("name", ["fig6", "fig7", "fig8"])
def test_still_water_default_guidance_is_the_paper_run_within_tolerance(name):
    """guidance.current's default must not make still water worse: clearance within 5 cm, switches within 1 s."""
    mission = load_mission(CONFIG_DIR / "scenarios" / f"{name}.yaml")
    g = mission.scenario.guidance
    paper_guidance = g.model_copy(update={"current": g.current.model_copy(update={"method": "none"})})
    paper, _ = run_closed_loop(mission.with_scenario(mission.scenario.model_copy(update={"guidance": paper_guidance})))
    default, _ = run_closed_loop(mission)
    assert default["min_clearance_m"][0] == pytest.approx(paper["min_clearance_m"][0], abs=0.05)
    assert [(s["from"], s["to"]) for s in default["mode_switches"]] == [(s["from"], s["to"]) for s in paper["mode_switches"]]
    assert [s["t"] for s in default["mode_switches"]] == pytest.approx([s["t"] for s in paper["mode_switches"]], abs=1.0)
