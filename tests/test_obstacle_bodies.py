"""Obstacles tracked as QTM 6D bodies (issue 26 §1): the lab file names them, the driver streams them with the
robot's body, the daemon's tracker keeps each one's position and a velocity estimate (refusing teleports,
holding a lost body and flagging it, stopping the run if the lab says so), and the emulated QTM serves the
scenario's obstacles as those bodies."""

from __future__ import annotations

import math

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.qtm_mocap import QtmMocap
from mamba_core.config import CONFIG_DIR, ConfigError, load_mission
from mamba_core.config.lab import MAX_OBSTACLE_BODIES, ObstacleBodiesSpec, ObstacleBodySpec, QtmSpec, QtmTransform
from mamba_core.config.loader import Obstacle
from mamba_core.config.scenario import MocapSim
from mamba_core.driver_specs import qtm_driver_spec
from mamba_hil.obstacle_tracker import HISTORY, ObstacleTracker
from mamba_hil.runners.dynamic import DynamicBatch
from mamba_vocabulary import FaultKind
from mamba_vocabulary.samples import ObstacleFrame, PoseSample
from sim_plant.qtm_server import QtmServer
from support.asyncio_support import run, until

SCENARIOS = CONFIG_DIR / "scenarios"
LAB = CONFIG_DIR / "lab" / "loopback_obstacles.yaml"
TRACKED = SCENARIOS / "crossing_tracked.yaml"


def lab_file(tmp_path, obstacles: dict):
    data = yaml.safe_load(LAB.read_text())
    data["qtm"]["obstacles"] = obstacles
    path = tmp_path / "lab.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


# ----- the lab file ---------------------------------------------------------------------------------

def test_a_lab_body_takes_the_scenario_obstacle_of_its_name_with_the_lab_s_radii(tmp_path):
    ob = load_mission(TRACKED).obstacles[0]
    assert (ob.body, ob.r_s, ob.r_m) == ("crossing", 1.0, 2.5) and ob.track is not None
    lab = lab_file(tmp_path, {"bodies": [{"name": "crossing", "r_o": 0.3}]})
    ob = load_mission(SCENARIOS / "crossing.yaml", lab).obstacles[0]
    robot = load_mission(SCENARIOS / "crossing.yaml").robot
    assert ob.r_s == pytest.approx(0.3 + robot.length_m / 2) and ob.r_m == pytest.approx(ob.r_s + 1.5)
    assert load_mission(SCENARIOS / "crossing.yaml").obstacles[0].body is None  # the plain lab: from the scenario


@pytest.mark.parametrize("obstacles, field, says", [
    ({"bodies": [{"name": "buoy"}]}, "qtm.obstacles.bodies[0].name", "no obstacle of the scenario is named 'buoy'"),
    ({"bodies": [{"name": "crossing"}, {"name": "crossing"}]}, "qtm.obstacles", "named twice"),
    ({"bodies": [{"name": "mamba_head"}]}, "qtm", "is the robot's body"),
    ({"bodies": [{"name": "crossing", "r_s": 1.0, "r_o": 0.3}]}, "qtm.obstacles.bodies[0]", "at most one of r_s and r_o"),
    ({"bodies": [{"name": "crossing", "r_s": 1.0, "r_m": 0.5}]}, "qtm.obstacles.bodies[0].r_m", "greater than r_s"),
    ({"bodies": [{"name": "crossing", "r_s": 12.0, "r_m": 14.0}]}, "qtm.obstacles.bodies[0]", "start inside its safe radius"),
    ({"bodies": [{"name": f"b{k}"} for k in range(MAX_OBSTACLE_BODIES + 1)]}, "qtm.obstacles.bodies", "at most 16"),
    ({"bodies": [], "lost_after_s": ".nan"}, "qtm.obstacles.lost_after_s", "finite"),
    ({"bodies": [], "on_lost": "ignore"}, "qtm.obstacles.on_lost", "'hold' or 'stop'"),
    ({"bodies": [], "max_speed_m_s": 0.0}, "qtm.obstacles.max_speed_m_s", "greater than or equal to 0.01"),
])
def test_a_bad_obstacle_body_is_refused_in_one_line_naming_the_lab_file_and_field(tmp_path, obstacles, field, says):
    path = lab_file(tmp_path, obstacles)
    path.write_text(path.read_text().replace("'.nan'", ".nan"))
    with pytest.raises(ConfigError) as refused:
        load_mission(SCENARIOS / "crossing.yaml", path)
    assert refused.value.file == str(path) and refused.value.field == field and says in refused.value.message, refused.value
    assert "\n" not in str(refused.value)


# ----- the driver and the emulated QTM -----------------------------------------------------------------

TRANSFORM = QtmTransform(translation_m=(-3.0, 1.5, 0.25), yaw_deg=135.0)


def test_the_driver_streams_the_obstacle_bodies_with_the_robot_s_before_its_pose():
    """The emulator lists the obstacle bodies after the head (and a decoy before it); the driver finds each by
    name, hands every frame's obstacles over in the world frame (through the lab's transform) just before that
    frame's pose, and a body not tracked in a frame is None there."""
    ways = {"a": lambda t: (1.0 + 0.1 * t, -2.0), "b": lambda t: None if 0.3 <= t < 0.6 else (4.0, 0.5 - t)}

    async def scenario():
        spec = QtmSpec(world_from_qtm=TRANSFORM, stream_rate_hz=10.0, reconnect_s=0.05).model_copy(update={"port": 0})
        server = QtmServer(spec, MocapSim(capture_rate_hz=100.0), other_bodies=("wand",), obstacle_bodies=list(ways.items()))
        await server.start()
        got: list = []
        lab_bodies = ObstacleBodiesSpec(bodies=[ObstacleBodySpec(name="b"), ObstacleBodySpec(name="a")])
        driver = qtm_driver_spec(spec.model_copy(update={"obstacles": lab_bodies}), port=server.port)
        assert driver.obstacle_bodies == ("b", "a")
        mocap = QtmMocap(driver, got.append, on_obstacles=got.append)
        await mocap.start()
        for k in range(100):
            server.publish(0.01 * k, (0.5, 2.0, 0.1, 0.3))
            if (k + 1) % 10 == 0:
                n = len(got)
                await until(lambda n=n: len(got) >= n + 2)
        await mocap.stop()
        await server.stop()
        return got

    got = run(scenario())
    frames = got[0::2]
    assert all(isinstance(f, ObstacleFrame) for f in frames) and all(isinstance(p, PoseSample) for p in got[1::2])
    assert len(frames) == 10 and [f.frame for f in frames] == [p.frame for p in got[1::2]]
    for f in frames:
        b, a = f.positions
        assert a == pytest.approx(ways["a"](f.t), abs=1e-4)
        assert (b is None) == (0.3 <= f.t + 1e-9 < 0.6) and (b is None or b == pytest.approx(ways["b"](f.t), abs=1e-4))


def test_a_lab_body_qtm_does_not_have_is_no_stream():
    """As for the robot's body: an obstacle body QTM does not define leaves the driver unconnected (it retries)."""
    async def scenario():
        spec = QtmSpec(stream_rate_hz=10.0, reconnect_s=0.05).model_copy(update={"port": 0})
        server = QtmServer(spec, MocapSim(capture_rate_hz=100.0))
        await server.start()
        buoy = ObstacleBodiesSpec(bodies=[ObstacleBodySpec(name="buoy")])
        mocap = QtmMocap(qtm_driver_spec(spec.model_copy(update={"obstacles": buoy}), port=server.port), lambda s: None)
        await mocap.start()
        connected = mocap.connected
        await mocap.stop()
        await server.stop()
        return connected

    assert run(scenario()) is False


# ----- the tracker -----------------------------------------------------------------------------------

def tracker(**spec) -> ObstacleTracker:
    obstacles = [Obstacle("still", (0.0, 5.0), 1.0, 2.5), Obstacle("buoy", (3.0, -1.0), 1.0, 2.5, body="buoy")]
    return ObstacleTracker(obstacles, ObstacleBodiesSpec(bodies=[{"name": "buoy"}], **spec))


@settings(max_examples=150, deadline=None)
@given(v=st.tuples(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3)), noise=st.floats(0.0, 0.002), seed=st.integers(0, 2**16))
def test_the_velocity_estimate_is_the_body_s_velocity(v, noise, seed):
    """Fixes of a body at constant velocity, with QTM-like noise (a few mm): the estimate is within the noise's
    slope error of the velocity; below still_below_m_s the body stands still (None, the paper's obstacle)."""
    rng = np.random.default_rng(seed)
    tr = tracker()
    for k in range(40):  # 4 s at 10 Hz
        t = 0.1 * k
        tr.on_frame(ObstacleFrame(t, k, ((3.0 + v[0] * t + rng.normal(0, noise), -1.0 + v[1] * t + rng.normal(0, noise)),)), t)
    still, buoy = tr.states(3.9)
    assert still.position == (0.0, 5.0) and still.velocity is None
    speed = math.hypot(*v)
    if speed > 0.03:
        assert buoy.velocity == pytest.approx(v, abs=0.02) and not buoy.lost
    elif speed < 0.002 and noise < 0.0005:
        assert buoy.velocity is None
    assert buoy.position == pytest.approx((3.0 + v[0] * 3.9, -1.0 + v[1] * 3.9), abs=0.01)


def test_a_teleport_is_refused_held_then_lost_then_taken_afresh():
    tr = tracker(lost_after_s=1.0, max_speed_m_s=0.5)
    for k in range(10):
        tr.on_frame(ObstacleFrame(0.1 * k, k, ((3.0, -1.0),)), 0.1 * k)
    for k in range(10, 40):  # moved 5 m in one frame and kept there: 50 m/s
        t = 0.1 * k
        tr.on_frame(ObstacleFrame(t, k, ((8.0, -1.0),)), t)
        (_, buoy) = tr.states(t)
        if t < 0.9 + 1.0:
            assert buoy.position == (3.0, -1.0) and not buoy.lost
    changes, refused = tr.take_changes()
    assert len(refused) == 1 and refused[0][1] == "buoy" and refused[0][2] == pytest.approx(50.0)
    assert [(c.lost, c.position) for c in changes] == [(True, (3.0, -1.0)), (False, (8.0, -1.0))]
    assert tr.states(4.0)[1].position == (8.0, -1.0) and tr.stats.teleports >= 9 and tr.stats.lost == 1


def test_a_body_not_seen_is_held_at_its_scenario_centre_and_lost():
    tr = tracker(lost_after_s=0.5)
    assert tr.unseen() == ["buoy"]
    tr.check(10.0)
    assert tr.lost() == [] and tr.states(10.4)[1].position == (3.0, -1.0)  # lost_after_s from the first look
    (_, buoy) = tr.states(10.6)
    assert buoy.lost and buoy.velocity is None and buoy.position == (3.0, -1.0)


@settings(max_examples=300, deadline=None)
@given(frames=st.lists(st.tuples(
    st.floats(allow_nan=True, allow_infinity=True),
    st.lists(st.one_of(st.none(), st.tuples(st.floats(allow_nan=True, allow_infinity=True),
                                             st.floats(allow_nan=True, allow_infinity=True))), max_size=4),
), max_size=60))
def test_whatever_frames_come_the_obstacles_are_finite_and_no_faster_than_a_body_can_move(frames):
    """Hostile frames (NaN and infinite times and positions, too many or too few bodies, out of order, huge
    jumps): every state's position is finite and its speed at most max_speed_m_s; the history stays bounded."""
    tr = tracker(max_speed_m_s=0.5)
    for k, (t, positions) in enumerate(frames):
        tr.on_frame(ObstacleFrame(t, k, tuple(positions)), 0.1 * k)
        for state in tr.states(0.1 * k):
            assert all(math.isfinite(v) for v in state.position)
            assert state.velocity is None or math.hypot(*state.velocity) <= 0.5 + 1e-9
    assert all(len(b.history) <= HISTORY for b in tr._bodies)


# ----- runs --------------------------------------------------------------------------------------------

def dynamic_run(mission, view=None):
    batch = DynamicBatch([mission], [None])
    (robot,) = batch.runs
    if view is not None:
        robot.obstacle_view = view
    (robot,) = batch.run()
    assert robot.error is None
    return robot


def test_a_dynamic_run_through_the_tracker_is_the_run_on_the_track():
    """The dynamic runner hands the loop the bodies' fixes as the emulated QTM serves them: the same run as with
    the scenario's track (the velocity estimate of noise-free fixes is the track's)."""
    tracked = dynamic_run(load_mission(TRACKED))
    direct = dynamic_run(load_mission(SCENARIOS / "crossing.yaml"))
    assert tracked.summary["obstacles"] == direct.summary["obstacles"] and tracked.summary["outcome"]["ok"]
    assert tracked.loop.obstacle_tracker.stats.fixes > 1000 and tracked.loop.obstacle_tracker.stats.lost == 0


@pytest.mark.parametrize("on_lost", ["hold", "stop"])
def test_a_body_lost_mid_run_is_held_and_flagged_or_stops_the_run(tmp_path, on_lost):
    """The crossing body untracked from 30 s on (before the robot meets it): `hold` keeps it where it was last
    seen, logged as lost, and the run goes on to the path's end; `stop` stops the run in order (a mocap fault)
    within lost_after_s and a control period."""
    mission = load_mission(SCENARIOS / "crossing.yaml", lab_file(tmp_path, {"bodies": [{"name": "crossing"}],
                                                                          "lost_after_s": 1.0, "on_lost": on_lost}))
    robot = dynamic_run(mission, lambda ob, now: None if now >= 30.0 else ob.position(now))
    s, loop = robot.summary, robot.loop
    assert loop.obstacle_tracker.stats.lost == 1 and loop.obstacle_tracker.lost() == ["crossing"]
    states = loop.obstacle_tracker.states(loop.last_step.t)
    assert states[0].lost and states[0].position == pytest.approx(mission.obstacles[0].position(29.9), abs=1e-6)
    if on_lost == "hold":
        assert s["stop_reason"] == "path end reached"
    else:
        assert s["stop"]["reason"] == "mocap_fault" and "obstacle crossing lost for 1 s" in s["stop_reason"]
        assert not s["outcome"]["ok"]


def test_a_body_never_seen_keeps_the_run_from_arming(tmp_path):
    mission = load_mission(TRACKED)
    mission = mission.with_scenario(mission.scenario.model_copy(update={"control": mission.scenario.control.model_copy(
        update={"wait_timeout_s": 3.0})}))
    robot = dynamic_run(mission, lambda ob, now: None)
    assert robot.summary["stop"]["reason"] == "wait_timeout"
    assert robot.summary["stop_reason"] == "wait timeout: obstacle bodies not seen: crossing"
    assert FaultKind.OBSTACLE_LOST  # the vocabulary names it (logged when a seen body goes)


def test_a_body_that_teleports_mid_run_is_held_and_the_run_goes_on(tmp_path):
    """The crossing body's fixes jump 5 m aside for 0.5 s at 30 s (a mislabelled marker, say): each refused
    (obstacle_refused once on /faults), the body held where it was, never lost; back on its track it is
    followed again and the run keeps r_s and ends on the path as without the jump."""
    from mamba_hil.run_log import log_channels as ch

    class Faults:
        def __init__(self) -> None:
            self.kinds: list[str] = []

        def write(self, channel, message, t):
            if channel == ch.FAULTS:
                self.kinds.append(message["kind"])

    mission = load_mission(TRACKED)
    faults = Faults()
    batch = DynamicBatch([mission], [faults])
    (robot,) = batch.runs
    robot.obstacle_view = lambda ob, now: ((ob.position(now)[0] + 5.0, ob.position(now)[1]) if 30.0 <= now < 30.5
                                           else ob.position(now))
    (robot,) = batch.run()
    tracker = robot.loop.obstacle_tracker
    assert tracker.stats.teleports == 5 and tracker.stats.lost == 0 and faults.kinds == [FaultKind.OBSTACLE_REFUSED]
    assert robot.summary["outcome"]["ok"] and not robot.summary["r_s_violated"] and robot.summary["returned_to_path"]
