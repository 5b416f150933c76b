"""Moving obstacles (issue 26 §1-2): a scenario obstacle's ``motion``, validated at load like every field;
the guidance in the obstacle's frame (docs/guidance.md, "Moving obstacles"); the kinematic and dynamic
runners move the obstacles on their tracks; each run's summary gives per obstacle the closest approach,
when it was, and whether r_s was entered. Static obstacles stay the paper's, bit for bit."""

from __future__ import annotations

import math

import numpy as np
import pytest
import yaml
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from mamba_core.config import CONFIG_DIR, ConfigError, load_mission
from mamba_core.config.motion import ObstacleTrack
from mamba_hil.current import crab_angle
from mamba_hil.guidance import CircleObstacle, circling_direction, decide, demands_avoidance, relative_course
from mamba_hil.guidance_controller import GuidanceController
from mamba_hil.obstacles import known_states
from mamba_hil.runners.dynamic import run_closed_loop
from mamba_hil.runners.kinematic_preview import run_kinematic
from mamba_hil.summary import format_summary

SCENARIOS = CONFIG_DIR / "scenarios"
ROBOT = CONFIG_DIR / "robot" / "mamba.yaml"
U = 0.205  # the robot's still-water speed, guidance.current.speed_m_s


def with_obstacle(base: str, center, motion: dict | None, method: str = "relative", **obstacle):
    """The scenario ``base`` with its one obstacle at ``center`` moving by ``motion`` (a MotionSpec's fields)."""
    mission = load_mission(SCENARIOS / base)
    s = mission.scenario
    spec = s.obstacles[0].model_copy(update={"center": tuple(center), "motion": None, **obstacle})
    if motion is not None:
        spec = type(spec).model_validate({**spec.model_dump(exclude_none=True), "motion": motion})
    guidance = s.guidance.model_copy(update={"moving_obstacles": s.guidance.moving_obstacles.model_copy(
        update={"method": method})})
    return mission.with_scenario(s.model_copy(update={"obstacles": [spec], "guidance": guidance}))


def scenario_file(tmp_path, obstacle: dict, waypoints=((0.0, 0.0), (30.0, 0.0))):
    data = yaml.safe_load((SCENARIOS / "crossing.yaml").read_text())
    data.update(robot=str(ROBOT), obstacles=[obstacle], path={"waypoints": [list(w) for w in waypoints]})
    path = tmp_path / "scenario.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


# ----- the config ----------------------------------------------------------------------------------

def test_each_form_of_motion_is_the_track_it_says(tmp_path):
    constant = load_mission(scenario_file(tmp_path, {"center": [10.0, -2.5], "r_s": 1.0,
                                                     "motion": {"velocity": [0.0, 0.05]}})).obstacles[0]
    assert constant.position(0.0) == (10.0, -2.5) and constant.position(50.0) == pytest.approx((10.0, 0.0))
    assert constant.velocity(123.0) == (0.0, 0.05)
    polar = load_mission(scenario_file(tmp_path, {"center": [10.0, -2.5], "r_s": 1.0,
                                                  "motion": {"speed_m_s": 0.05, "heading_deg": 90}})).obstacles[0]
    assert polar.position(50.0) == pytest.approx((10.0, 0.0)) and polar.velocity(1.0) == pytest.approx((0.0, 0.05))
    stopping = load_mission(scenario_file(tmp_path, {"center": [10.0, -3.0], "r_s": 1.0, "motion": {"waypoints": [
        {"at_s": 20.0, "position": [10.0, -2.0]}, {"at_s": 40.0, "position": [10.0, 0.0]}]}})).obstacles[0]
    assert stopping.position(10.0) == pytest.approx((10.0, -2.5)) and stopping.velocity(10.0) == pytest.approx((0.0, 0.05))
    assert stopping.position(30.0) == pytest.approx((10.0, -1.0)) and stopping.velocity(30.0) == pytest.approx((0.0, 0.1))
    assert stopping.position(400.0) == (10.0, 0.0) and stopping.velocity(400.0) == (0.0, 0.0)
    still = load_mission(SCENARIOS / "fig7.yaml").obstacles[0]
    assert still.track is None and still.velocity(5.0) is None and still.position(5.0) == still.center


@pytest.mark.parametrize("motion, field, message", [
    ({"velocity": [0.3, 0.0]}, "obstacles[0].motion", "not below the robot's speed guidance.current.speed_m_s = 0.205"),
    ({"velocity": [0.05]}, "obstacles[0].motion.velocity", "a list of 2 numbers"),
    ({"velocity": [".nan", 0.0]}, "obstacles[0].motion.velocity[0]", "finite"),
    ({"velocity": [10.0, 0.0]}, "obstacles[0].motion.velocity[0]", "less than or equal to 5"),
    ({"speed_m_s": 0.05}, "obstacles[0].motion", "speed_m_s and heading_deg go together"),
    ({"speed_m_s": 0.05, "heading_deg": 400}, "obstacles[0].motion.heading_deg", "less than or equal to 360"),
    ({"velocity": [0.0, 0.05], "waypoints": [{"at_s": 10.0, "position": [10.0, 0.0]}]}, "obstacles[0].motion",
     "exactly one of velocity"),
    ({"waypoints": [{"at_s": 30.0, "position": [10.0, 0.0]}, {"at_s": 20.0, "position": [10.0, 1.0]}]},
     "obstacles[0].motion", "waypoints[1].at_s = 20 s must be later than waypoints[0].at_s = 30 s"),
    ({"waypoints": [{"at_s": 5.0, "position": [10.0, 0.0]}]}, "obstacles[0].motion", "up to 0.5 m/s"),
    ({"waypoints": [{"at_s": 0.0, "position": [10.0, 0.0]}]}, "obstacles[0].motion.waypoints[0].at_s", "greater than 0"),
    ({"waypoints": [{"at_s": float(k + 1) * 100, "position": [10.0, -2.5]} for k in range(65)]},
     "obstacles[0].motion.waypoints", "at most 64"),
    ({"velocty": [0.0, 0.05]}, "obstacles[0].motion.velocty", "unknown key (did you mean 'velocity'?)"),
])
def test_a_bad_motion_is_refused_in_one_line_naming_file_and_field(tmp_path, motion, field, message):
    f = scenario_file(tmp_path, {"center": [10.0, -2.5], "r_s": 1.0, "motion": motion})
    text = f.read_text().replace("'.nan'", ".nan")  # YAML's NaN, not the string
    f.write_text(text)
    with pytest.raises(ConfigError) as refused:
        load_mission(f)
    error = refused.value
    assert error.file == str(f) and error.field == field and message in error.message, str(error)
    assert "\n" not in str(error)


def test_an_end_where_the_obstacle_comes_to_rest_is_refused_and_one_that_moves_on_is_not(tmp_path):
    rest_at_end = {"center": [20.0, -3.0], "r_s": 1.0, "motion": {"waypoints": [{"at_s": 60.0, "position": [30.0, 0.2]}]}}
    with pytest.raises(ConfigError) as refused:
        load_mission(scenario_file(tmp_path, rest_at_end))
    assert refused.value.field == "path.waypoints[1]" and "obstacles[0]" in refused.value.message
    load_mission(scenario_file(tmp_path, {"center": [20.0, -3.0], "r_s": 1.0, "motion": {"velocity": [0.0, 0.05]}}))
    with pytest.raises(ConfigError) as refused:  # the start is judged where the obstacle is at t = 0
        load_mission(scenario_file(tmp_path, {"center": [0.5, 0.0], "r_s": 1.0, "motion": {"velocity": [0.05, 0.0]}}))
    assert refused.value.field == "start.position"


@settings(max_examples=200, deadline=None)
@given(legs=st.lists(st.tuples(st.floats(0.1, 50.0), st.floats(-20, 20), st.floats(-20, 20)), min_size=1, max_size=6),
       final=st.tuples(st.floats(-0.2, 0.2), st.floats(-0.2, 0.2)), t=st.floats(-5.0, 400.0))
def test_a_track_is_continuous_and_its_velocity_is_its_derivative(legs, final, t):
    knots, at = [(0.0, 1.0, 2.0)], 0.0
    for dt, x, y in legs:
        at += dt
        knots.append((at, x, y))
    track = ObstacleTrack(tuple(knots), final)
    for tk, xk, yk in knots:  # every knot is passed through, from either side
        assert track.position(tk) == pytest.approx((xk, yk), abs=1e-9)
        assert track.position(tk - 1e-7) == pytest.approx((xk, yk), abs=1e-4) or tk == 0.0
    h = 1e-4
    if all(abs(t - k[0]) > 2 * h for k in knots) and t > 2 * h:  # inside a leg: the difference quotient
        (x0, y0), (x1, y1) = track.position(t - h), track.position(t + h)
        assert ((x1 - x0) / (2 * h), (y1 - y0) / (2 * h)) == pytest.approx(track.velocity(t), rel=1e-5, abs=1e-5)
    assert track.position(t) == track.position(max(0.0, t))
    if t > at:
        assert track.velocity(t) == final


# ----- the guidance --------------------------------------------------------------------------------

@settings(max_examples=400, deadline=None)
@given(p=st.tuples(st.floats(-4, 4), st.floats(-4, 4)), v=st.tuples(st.floats(-0.2, 0.2), st.floats(-0.2, 0.2)),
       theta=st.floats(-math.pi, math.pi))
def test_algorithm_1_switches_exactly_when_the_robot_closes_in_on_a_moving_obstacle(p, v, theta):
    """Inside r_m, Mode 2 exactly when the task derivative sigma_o' = d/|d| . (U e(theta1) - v_o) is negative:
    the tangent-cone test of Def. 3 for an obstacle that moves (for v_o = 0 the paper's test)."""
    assume(math.hypot(*v) < U and 1e-3 < math.hypot(*p) < 4.999)  # inside r_m = 5
    obstacle = CircleObstacle(np.zeros(2), 1.0, 5.0, np.asarray(v))
    d = np.asarray(p)
    closing = float(d @ (U * np.array([math.cos(theta), math.sin(theta)]) - np.asarray(v)))
    assume(abs(closing) > 1e-9)
    assert demands_avoidance(np.asarray(p), obstacle, theta, U) is (closing < 0)
    still = float(d @ np.array([math.cos(theta), math.sin(theta)]))
    if abs(still) > 1e-9:
        assert demands_avoidance(np.asarray(p), CircleObstacle(np.zeros(2), 1.0, 5.0), theta) is (still < 0)
    far = CircleObstacle(np.zeros(2), 1.0, math.hypot(*p), np.asarray(v))
    assert not demands_avoidance(np.asarray(p), far, theta, U)  # outside r_m: never


@settings(max_examples=300, deadline=None)
@given(gap=st.floats(0.5, 5.0), y0=st.floats(-3, 3), v=st.tuples(st.floats(-0.19, 0.19), st.floats(-0.19, 0.19)))
def test_the_circling_direction_is_the_side_the_obstacle_is_on_once_the_robot_has_passed_it(gap, y0, v):
    """A robot on the path swimming at U passes a moving obstacle on the side of the path where the obstacle is
    once the robot has passed its safe circle (found here by stepping both along): behind one that crosses
    the path. A static obstacle's side is the paper's."""
    assume(U - v[0] > 0.02)
    r_s = 1.0
    obstacle = CircleObstacle(np.array([gap, y0]), r_s, 3.0, np.asarray(v))
    t = np.arange(0.0, 400.0, 0.01)
    passed = np.argmax(U * t >= gap + r_s + v[0] * t)
    y_then = y0 + v[1] * t[passed]
    assume(abs(y_then) > 0.01)
    assert circling_direction(obstacle, np.zeros(2), U) == (-1 if y_then > 0 else +1)
    assert circling_direction(CircleObstacle(np.array([gap, y0]), r_s, 3.0)) == (-1 if y0 > 1e-9 else +1)


@settings(max_examples=300, deadline=None)
@given(course=st.floats(-math.pi, math.pi), v=st.tuples(st.floats(-0.1, 0.1), st.floats(-0.1, 0.1)))
def test_the_heading_of_mode_2_makes_good_the_course_relative_to_the_obstacle(course, v):
    """The crab of the relative 'current' -v_o turns the robot so that its velocity relative to the obstacle,
    U e(psi) - v_o, lies along the circle's relative course (while the crab is within max_crab_deg)."""
    max_crab = math.radians(35.0)
    across_v = -math.sin(course) * v[0] + math.cos(course) * v[1]
    assume(abs(across_v) < 0.999 * U * math.sin(max_crab))  # beyond, the crab saturates: not held
    crab = crab_angle(-np.asarray(v), course, U, max_crab)
    relative = U * np.array([math.cos(course + crab), math.sin(course + crab)]) - np.asarray(v)
    along, across = np.array([math.cos(course), math.sin(course)]), np.array([-math.sin(course), math.cos(course)])
    assert float(relative @ across) == pytest.approx(0.0, abs=1e-12)
    assert float(relative @ along) >= U - math.hypot(*v) - 1e-12
    assert relative_course(course + crab, U, np.asarray(v)) == pytest.approx(course, abs=1e-9) or math.isclose(
        abs(relative_course(course + crab, U, np.asarray(v)) - course), 2 * math.pi, abs_tol=1e-9)


@pytest.mark.parametrize("name", ["fig6", "fig7", "fig8", "two_obstacles"])
def test_static_obstacles_given_as_states_are_the_paper_s_run_bit_for_bit(name):
    """The path the moving obstacles take through the guidance changes nothing for static ones: every update of
    the lab runs is the same, to the last bit, whether the obstacles come as states or from the mission."""
    mission = load_mission(SCENARIOS / f"{name}.yaml")
    _, trace = run_kinematic(mission)
    a, b = GuidanceController.from_mission(mission), GuidanceController.from_mission(mission)
    states = known_states(mission.obstacles, 0.0)
    assert all(not o.moves for o in states)
    for t, cm, step in zip(trace.t, trace.cm, trace.steps, strict=True):
        assert a.update(t, cm, step.heading) == b.update(t, cm, step.heading, states)


def test_decide_with_a_static_obstacle_is_unchanged_by_the_speed():
    obstacle = CircleObstacle(np.array([3.0, 0.2]), 1.0, 2.5)
    for x in np.linspace(0.0, 6.0, 61):
        p = np.array([x, 0.0])
        a, b = decide(p, [obstacle], (0.02, 0.05), (0.012, 0.05)), decide(p, [obstacle], (0.02, 0.05), (0.012, 0.05), speed=U)
        assert (a.mode, a.obstacle, a.theta_ref, a.theta_ref_mode1, a.nu) == (b.mode, b.obstacle, b.theta_ref,
                                                                               b.theta_ref_mode1, b.nu)
        assert (a.mu == b.mu).all()


# ----- runs ----------------------------------------------------------------------------------------

ENCOUNTERS = {  # name: (centre at t = 0, motion): each meets the robot swimming along y = 0 from x = 0
    "crossing right to left": ((10.0, -2.5), {"velocity": [0.0, 0.05]}),
    "crossing left to right": ((10.0, 2.5), {"velocity": [0.0, -0.05]}),
    "head-on": ((16.0, 0.0), {"velocity": [-0.05, 0.0]}),
    "head-on, 0.3 m off the path": ((16.0, 0.3), {"velocity": [-0.05, 0.0]}),
    "overtaken": ((5.0, 0.0), {"velocity": [0.05, 0.0]}),
    "stops on the path": ((10.0, -3.0), {"waypoints": [{"at_s": 30.0, "position": [10.0, 0.0]}]}),
    "crossing at 0.1 m/s": ((10.0, -5.0), {"velocity": [0.0, 0.1]}),
    "head-on at 0.1 m/s": ((20.0, 0.0), {"velocity": [-0.1, 0.0]}),
    "diagonal": ((14.0, -4.0), {"speed_m_s": 0.05, "heading_deg": 135}),
}


def distances(mission, trace) -> np.ndarray:
    ob = mission.obstacles[0]
    return np.array([math.hypot(cm[0] - ob.position(t)[0], cm[1] - ob.position(t)[1])
                     for t, cm in zip(trace.t, trace.cm, strict=True)])


@pytest.mark.parametrize("encounter", list(ENCOUNTERS))
def test_kinematic_runs_keep_r_s_of_a_moving_obstacle_and_return_to_the_path(encounter):
    center, motion = ENCOUNTERS[encounter]
    mission = with_obstacle("crossing.yaml", center, motion)
    summary, trace = run_kinematic(mission)
    assert summary["r_s_violated"] is False and summary["min_clearance_m"][0] > 0.15, summary["min_clearance_m"]
    assert summary["path_end_reached"] and summary["returned_to_path"]
    assert [(s["from"], s["to"]) for s in summary["mode_switches"]] == [(1, 2), (2, 1)]
    (near,) = summary["obstacles"]
    d = distances(mission, trace)
    k = int(np.argmin(d))
    assert near["closest_approach_m"] == pytest.approx(d[k], abs=1e-4) and near["t_s"] == pytest.approx(trace.t[k])
    assert near["clearance_m"] == summary["min_clearance_m"][0] and near["r_s_entered"] is False
    assert f"closest approach:   {near['closest_approach_m']:.3f} m at t = {near['t_s']:.2f} s from crossing" in (
        format_summary(summary))


@pytest.mark.parametrize("velocity, passes", [((0.0, 0.05), "below"), ((0.0, -0.05), "above")])
def test_a_crossing_obstacle_is_passed_behind(velocity, passes):
    """The shorter way round relative to an obstacle crossing the path is behind it: the robot is on the side
    it comes from when it is closest."""
    mission = with_obstacle("crossing.yaml", (10.0, -2.5 if velocity[1] > 0 else 2.5), {"velocity": list(velocity)})
    summary, trace = run_kinematic(mission)
    k = int(np.argmin(distances(mission, trace)))
    below = bool(trace.cm[k][1] < mission.obstacles[0].position(trace.t[k])[1])
    assert below is (passes == "below")
    assert summary["switches_into_mode2_inside_r_m"]  # inside the r_m the guidance used (a moving obstacle's grows)


@pytest.mark.parametrize("scenario", ["crossing.yaml", "head_on.yaml"])
def test_dynamic_plant_keeps_r_s_of_the_issue_s_moving_obstacles_and_returns_to_the_path(scenario):
    summary, _ = run_closed_loop(load_mission(SCENARIOS / scenario))
    assert summary["outcome"]["ok"], summary["outcome"]
    assert summary["min_clearance_m"][0] > 0.2 and summary["returned_to_path"]
    (near,) = summary["obstacles"]
    assert near["r_s_entered"] is False and near["clearance_m"] == summary["min_clearance_m"][0]


def test_without_the_relative_law_the_dynamic_robot_enters_r_s_of_an_oncoming_obstacle():
    """The paper's law around where the obstacle is now (method frozen) lets an obstacle coming at the robot at
    half its speed into r_s; the law of the obstacle's frame keeps half a metre."""
    frozen, _ = run_closed_loop(with_obstacle("head_on.yaml", (20.0, 0.0), {"velocity": [-0.1, 0.0]}, "frozen"))
    relative, _ = run_closed_loop(with_obstacle("head_on.yaml", (20.0, 0.0), {"velocity": [-0.1, 0.0]}))
    assert frozen["r_s_violated"] and frozen["obstacles"][0]["r_s_entered"]
    assert frozen["outcome"]["exit_name"] == "r_s_violated"
    assert relative["min_clearance_m"][0] > 0.4 and relative["outcome"]["ok"]


def test_a_static_run_reports_its_closest_approach():
    summary, trace = run_kinematic(load_mission(SCENARIOS / "two_obstacles.yaml"))
    first, second = summary["obstacles"]
    assert (first["name"], second["name"]) == ("first", "second")
    assert first["t_s"] < second["t_s"] and not first["r_s_entered"] and not second["r_s_entered"]
    assert [first["clearance_m"], second["clearance_m"]] == summary["min_clearance_m"]
    assert first["closest_approach_m"] == pytest.approx(first["clearance_m"] + 1.0, abs=1e-4)


@pytest.mark.parametrize("scenario", ["crossing.yaml", "head_on.yaml"])
def test_lockstep_full_stack_keeps_r_s_of_the_issue_s_moving_obstacle_bodies_and_returns_to_the_path(scenario, tmp_path):
    """Issue 26's "done when": the whole stack (emulated QTM over loopback read by qtm-rt, the CAN bus, the daemon's
    loop) with an obstacle *body* crossing the path, and one coming head-on, at 0.05 m/s (a quarter of the robot's
    speed): the lab names the scenario's obstacle as a QTM 6D body, the emulated QTM serves it on its track, the
    daemon's tracker estimates where it is and how it moves. Clearance >= 0 by the plant's true CM against the
    obstacle's true track, and back on the path at its end. (The same scenarios without bodies run through the
    same loop with the track known: the kinematic and dynamic tests above.)"""
    import asyncio

    from mamba_hil.run_log import log_reader
    from mamba_hil.runners.lockstep import field_run

    plain = load_mission(SCENARIOS / scenario)
    lab = yaml.safe_load((CONFIG_DIR / "lab" / "loopback_obstacles.yaml").read_text())
    lab["qtm"]["obstacles"]["bodies"] = [{"name": plain.obstacles[0].name}]
    (tmp_path / "lab.yaml").write_text(yaml.safe_dump(lab))
    mission = load_mission(SCENARIOS / scenario, tmp_path / "lab.yaml")
    result = asyncio.run(field_run(mission, tmp_path, figures=False))
    s = result.summary
    assert s["outcome"]["ok"] and s["stop_reason"] == "path end reached", s["outcome"]
    (near,) = s["obstacles"]
    assert near["r_s_entered"] is False and near["clearance_m"] >= 0.0 and s["returned_to_path"]
    assert abs(s["final_cross_track_mean_m"]) < 0.1
    assert [(w["from"], w["to"]) for w in s["mode_switches"]] == [(1, 2), (2, 1)]
    log = log_reader.load(result.run_dir)
    moved = log.channel("/obstacles")  # where the daemon's tracker had the body at each update: on its track
    assert len(moved) == log.count("/guidance") > 100 and not any(any(m["lost"]) for m in moved)
    assert not log.channel("/faults")  # never lost, no fix refused
    ob = mission.obstacles[0]
    for m in moved[:: len(moved) // 20]:
        assert (m["x"][0], m["y"][0]) == pytest.approx(ob.position(m["t"]), abs=0.002)  # QTM's mm, a frame's lag
        if m["t"] > moved[0]["t"] + 2.0:  # the estimate once its window has fixes
            assert (m["vx"][0], m["vy"][0]) == pytest.approx(ob.velocity(m["t"]), abs=1e-3)
    (entry,) = log.channel("/mission")[0]["obstacles"]
    assert entry["body"] == ob.name and entry["track"]["final_velocity"] == list(ob.velocity(0.0))


def test_a_sweep_varies_the_obstacle_s_speed_and_heading():
    """config/sweeps/moving-obstacle.yaml: each point's obstacle moves at the point's speed towards its heading (the
    loader's own checks apply to each point), and a point runs as `mamba-hil kinematic` would run it."""
    from mamba_hil.sweep.points import point_mission, runner_function
    from mamba_hil.sweep.spec import Runner, load_spec

    spec = load_spec(CONFIG_DIR / "sweeps" / "moving-obstacle.yaml")
    points = list(spec.points())
    assert spec.size() == len(points) == 9
    for point in points:
        ob = point_mission(spec.base, spec.path, spec.scenario_data(point)).obstacles[0]
        speed, heading = point.params["obstacles.0.motion.speed_m_s"], point.params["obstacles.0.motion.heading_deg"]
        a = math.radians(heading)
        assert ob.velocity(1.0) == pytest.approx((speed * math.cos(a), speed * math.sin(a)))
    summary = runner_function(Runner.KINEMATIC)(point_mission(spec.base, spec.path, spec.scenario_data(points[4])))
    assert summary["obstacles"][0]["r_s_entered"] is False
    too_fast = spec.scenario_data(points[0])
    too_fast["obstacles"][0]["motion"]["speed_m_s"] = 0.3
    with pytest.raises(ConfigError) as refused:
        point_mission(spec.base, spec.path, too_fast)
    assert refused.value.field == "obstacles[0].motion" and str(spec.path) == refused.value.file
