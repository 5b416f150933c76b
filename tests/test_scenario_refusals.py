"""Scenarios that cannot be run are refused at load, in one line naming the field: a start or path end inside
an obstacle's safe radius r_s (r_s given, or r_o + N*l/2 from the robot), naming the obstacle; a run of more
control ticks than its log and timing are sized for."""

from __future__ import annotations

import math

import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from mamba_core.config import CONFIG_DIR, ConfigError, load_mission, load_robot

ROBOT = CONFIG_DIR / "robot" / "mamba.yaml"
HALF_LENGTH_M = load_robot(ROBOT).length_m / 2.0  # N*l/2: r_s = r_o + this (Remark 4)


def scenario(tmp_path, obstacles, start=(0.0, 0.0), waypoints=((0.0, 0.0), (14.0, 0.0))):
    data = yaml.safe_load((CONFIG_DIR / "scenarios" / "hil_short.yaml").read_text())
    data.update(robot=str(ROBOT), obstacles=obstacles, path={"waypoints": [list(p) for p in waypoints]},
                start={"position": list(start), "heading_deg": 0.0})
    path = tmp_path / "scenario.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.mark.parametrize("case, field", [
    ({"start": (4.5, 0.2)}, "start.position"),
    ({"waypoints": ((0.0, 0.0), (5.2, -0.3))}, "path.waypoints[1]"),
    ({"waypoints": ((0.0, 0.0), (9.0, 0.0), (5.0, 0.9))}, "path.waypoints[2]"),
])
def test_a_start_or_path_end_inside_r_s_is_refused_naming_the_obstacle(tmp_path, case, field):
    obstacles = [{"name": "far", "center": [10.0, 5.0], "r_s": 1.0}, {"name": "rock", "center": [5.0, 0.0], "r_s": 1.0}]
    with pytest.raises(ConfigError) as refused:
        load_mission(scenario(tmp_path, obstacles, **case))
    assert refused.value.field == field and "'rock'" in refused.value.message and "obstacles[1]" in refused.value.message
    assert "\n" not in str(refused.value)


def test_r_s_from_r_o_and_the_robot_is_the_one_judged(tmp_path):
    """Inside r_s = r_o + N*l/2 but outside r_o: only the robot's length tells, so the loader judges it."""
    end = (5.0 + 0.1 + HALF_LENGTH_M / 2, 0.0)  # beyond r_o = 0.1, well inside r_s
    with pytest.raises(ConfigError) as refused:
        load_mission(scenario(tmp_path, [{"center": [5.0, 0.0], "r_o": 0.1}], waypoints=((0.0, 0.0), end)))
    assert refused.value.field == "path.waypoints[1]" and "'obstacle0'" in refused.value.message
    load_mission(scenario(tmp_path, [{"center": [5.0, 0.0], "r_o": 0.1}],
                          waypoints=((0.0, 0.0), (5.0 + 0.1 + HALF_LENGTH_M + 0.01, 0.0))))


def test_every_shipped_scenario_still_loads():
    for path in sorted((CONFIG_DIR / "scenarios").glob("*.yaml")):
        load_mission(path)


@settings(max_examples=60, deadline=None)
@given(angle=st.floats(0.0, 2 * math.pi), share=st.floats(0.0, 2.0).filter(lambda s: abs(s - 1.0) > 1e-6),
       r_s=st.floats(0.05, 5.0), where=st.sampled_from(["start", "end"]))
def test_refused_exactly_when_inside(tmp_path_factory, angle, share, r_s, where):
    """A point at ``share`` * r_s from the centre, in any direction: refused iff share < 1."""
    center = (20.0, 3.0)
    point = (center[0] + share * r_s * math.cos(angle), center[1] + share * r_s * math.sin(angle))
    start, far = (point, (40.0, 0.0)) if where == "start" else ((-5.0, 0.0), point)
    path = scenario(tmp_path_factory.mktemp("s"), [{"center": list(center), "r_s": r_s}], start=start,
                    waypoints=((-5.0, 0.0), far))
    if share < 1.0:
        with pytest.raises(ConfigError, match="lies inside obstacle 'obstacle0'"):
            load_mission(path)
    else:
        load_mission(path)


@pytest.mark.parametrize("duration_s, refused", [(10_000.0, False), (10_000.01, True)])
def test_at_most_a_million_control_ticks_per_run(tmp_path, duration_s, refused):
    """duration_s * control.rate_hz <= 1e6 (4 h at 50 Hz fits): exactly at the bound at 100 Hz, and just above it.
    The old test's 2.88e6 ticks let a bound raised to 2e6, or a '>=' for '>', pass."""
    path = scenario(tmp_path, [])
    data = yaml.safe_load(path.read_text())
    data.update(duration_s=duration_s, control={"rate_hz": 100.0}, sim={"step_s": 0.01})
    path.write_text(yaml.safe_dump(data))
    if refused:
        with pytest.raises(ConfigError, match=r"1e\+06 control ticks: at most 1e\+06 per run") as error:
            load_mission(path)
        assert error.value.field == "" and "\n" not in str(error.value)
    else:
        assert load_mission(path).scenario.duration_s * 100.0 == 1_000_000
