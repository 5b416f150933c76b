"""A demo run's MCAP as Foxglove reads it: well-known schemas, Unix-epoch times, every message valid."""

from __future__ import annotations

import collections
import json
import math

import jsonschema_rs
import pytest
from mcap.reader import make_reader

from mamba_core.config import CONFIG_DIR, load_mission
from mamba_hil.foxglove_view import CM_ESTIMATE, CM_TRUE, HEAD, HEAD_POSE, LOG, SCENE, TF, WORLD
from mamba_hil.run_log import log_channels as ch
from mamba_hil.timebase import LOCKSTEP_START_EPOCH_NS
from support.foxglove_support import decode_strictly, message_class
from support.run_support import LAB_RUNS

pytestmark = LAB_RUNS

FOXGLOVE_SCHEMAS = {TF: "foxglove.FrameTransform", SCENE: "foxglove.SceneUpdate",
                    HEAD_POSE: "foxglove.PoseInFrame", LOG: "foxglove.Log"}


@pytest.fixture(scope="module")
def demo_log(lab_runs):
    """fig7 through ``mamba-hil demo`` (obstacle on the path: both modes): its summary.json, the MCAP's summary,
    and topic -> [(log_time, decoded message)], every message checked against its channel's schema."""
    _, run_dir = lab_runs["fig7"]
    messages = collections.defaultdict(list)
    with open(run_dir / "run.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        classes = {}
        for schema, channel, message in reader.iter_messages():
            if channel.message_encoding == "json":
                # jsonschema-rs: the same Draft 2020-12 validation as jsonschema, six times as fast over 70k messages
                validator = classes.setdefault(channel.topic, jsonschema_rs.Draft202012Validator(json.loads(schema.data)))
                data = json.loads(message.data)
                validator.validate(data)
            else:
                assert channel.message_encoding == "protobuf" and schema.encoding == "protobuf"
                assert FOXGLOVE_SCHEMAS[channel.topic] == schema.name
                cls = classes.setdefault(channel.topic, message_class(schema.name, schema.data))
                data = decode_strictly(cls, message.data)
            assert message.log_time == message.publish_time
            messages[channel.topic].append((message.log_time, data))
    return json.loads((run_dir / "summary.json").read_text()), summary, messages


def stamp_ns(message) -> int:
    return message.timestamp.seconds * 1_000_000_000 + message.timestamp.nanos


def test_every_channel_is_there_with_the_foxglove_schemas(demo_log):
    _, summary, messages = demo_log
    topics = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    for topic, name in FOXGLOVE_SCHEMAS.items():
        assert topics[topic] == name and messages[topic]
    assert set(ch.CHANNELS) <= set(topics)  # the project's own channels stay


def test_log_times_are_unix_epoch_and_payloads_keep_the_run_time(demo_log):
    _, _, messages = demo_log
    for topic, entries in messages.items():
        for log_time, data in entries:
            assert LOCKSTEP_START_EPOCH_NS <= log_time < LOCKSTEP_START_EPOCH_NS + 10**12
            if isinstance(data, dict) and "t" in data:
                assert log_time == LOCKSTEP_START_EPOCH_NS + round(data["t"] * 1e9)
            elif topic == SCENE:
                assert all(stamp_ns(e) == log_time for e in data.entities)
            elif topic in FOXGLOVE_SCHEMAS:
                assert stamp_ns(data) == log_time


def test_transforms_put_the_head_and_both_cms_in_the_world(demo_log):
    _, _, messages = demo_log
    children = collections.Counter((m.parent_frame_id, m.child_frame_id) for _, m in messages[TF])
    assert {(WORLD, HEAD), (WORLD, CM_ESTIMATE), (WORLD, CM_TRUE)} == set(children)
    valid_poses = [m for _, m in messages[ch.POSE] if m["valid"]]
    assert children[(WORLD, HEAD)] == len(valid_poses) == len(messages[HEAD_POSE])
    for (_, pose), (_, fox) in zip([p for p in messages[ch.POSE] if p[1]["valid"]], messages[HEAD_POSE], strict=True):
        assert fox.frame_id == WORLD
        assert (fox.pose.position.x, fox.pose.position.y) == (pose["x"], pose["y"])
        q = fox.pose.orientation
        assert math.isclose(2 * math.atan2(q.z, q.w), pose["heading"], abs_tol=1e-9)


def test_the_scene_has_the_path_obstacles_links_and_mode_text(demo_log):
    run_summary, _, messages = demo_log
    mission = load_mission(CONFIG_DIR / "scenarios" / "fig7.yaml")
    entities = collections.defaultdict(list)
    for _, update in messages[SCENE]:
        for e in update.entities:
            entities[e.id].append(e)
    path = entities["path"][0].lines[0]
    assert [(p.x, p.y) for p in path.points] == [tuple(w) for w in mission.scenario.path.waypoints]
    for ob in mission.obstacles:
        r_s, r_m = entities[f"obstacle/{ob.name}"][0].cylinders
        assert (r_s.size.x, r_m.size.x) == (2 * ob.r_s, 2 * ob.r_m)
        assert r_m.color.a < r_s.color.a  # r_m drawn transparent
    n_links = mission.robot.n_links
    for which in ("links/cm_estimate", "links/cm_true"):
        assert entities[which] and all(len(e.cubes) == n_links for e in entities[which])
    texts = {e.texts[0].text for e in entities["mode"]}
    assert texts == {"mode 1: path following", "mode 2: avoiding obstacle"}
    # the drawn true links have the plant's CM
    last_truth = messages[ch.TRUTH][-1][1]
    cubes = entities["links/cm_true"][-1].cubes
    assert math.isclose(sum(c.pose.position.x for c in cubes) / n_links, last_truth["cm_x"], abs_tol=0.2)


def test_the_log_channel_tells_state_changes_mode_switches_and_the_stop_reason(demo_log):
    run_summary, _, messages = demo_log
    lines = [m.message for _, m in messages[LOG]]
    assert "state wait -> armed (poses valid and every module reporting)" in lines
    switches = [line for line in lines if line.startswith("switch to")]
    assert len(switches) == len(run_summary["estimated"]["mode_switches"]) >= 2
    assert lines[-1] == f"run ended: stopped ({run_summary['stop_reason']})"


def test_the_scene_shows_each_obstacle_where_it_is_now_with_its_track_and_follows_a_changed_mission():
    """Issue 26: from /obstacles the scene draws each obstacle where the guidance had it (r_s and r_m as it had
    them) with the track it came along; a sensed obstacle that is no longer there is deleted; a mission changed
    at run time (a /mission with its change) is drawn at once, its removed obstacles deleted."""
    from foxglove.messages import SceneUpdate

    from mamba_hil.foxglove_view import TRAIL_PERIOD_S, FoxgloveView
    from mamba_hil.obstacles import ObstacleState

    schema = SceneUpdate.get_schema()
    decoded = message_class(schema.name, bytes(schema.data))
    matching_id = 0  # SceneEntityDeletion.Type.MATCHING_ID

    mission = ch.mission_message(load_mission(CONFIG_DIR / "scenarios" / "crossing.yaml"))
    view = FoxgloveView(0)
    view.derive(ch.MISSION, mission, 0.0)
    entities: dict[str, list] = collections.defaultdict(list)
    deleted: list[str] = []

    def feed(channel, message, t):
        for topic, derived in view.derive(channel, message, t):
            if topic == SCENE:
                update = decode_strictly(decoded, derived.encode())
                for e in update.entities:
                    entities[e.id].append(e)
                deleted.extend(d.id for d in update.deletions if d.type == matching_id)

    for k in range(60):  # 6 s of updates at 10 Hz: crossing moves up at 0.05 m/s, a sensed diver is held 3 s
        t = 0.1 * k
        states = [ObstacleState("crossing", (10.0, -2.5 + 0.05 * t), (0.0, 0.05), 1.0, 2.5)]
        if t < 3.0:
            states.append(ObstacleState("sonar/diver", (20.0, 0.0), None, 0.7, 2.2))
        feed(ch.OBSTACLES, ch.obstacles_message(t, states), t)
    last = entities["obstacle/crossing"][-1]
    assert (last.cylinders[0].pose.position.y, last.cylinders[0].size.x, last.cylinders[1].size.x) == \
        pytest.approx((-2.5 + 0.05 * 5.9, 2.0, 5.0), abs=0.01)
    track = [(p.x, p.y) for p in last.lines[0].points]
    assert len(track) == 6 + 1 and track[0] == (10.0, -2.5) and track[1][1] == pytest.approx(-2.5 + 0.05 * TRAIL_PERIOD_S)
    diver = entities["obstacle/sonar/diver"][-1]
    assert diver.cylinders[0].size.x == pytest.approx(1.4) and "obstacle/sonar/diver" in deleted
    changed = {**mission, "obstacles": [{"name": "buoy", "center": [20.0, 3.0], "r_s": 1.0, "r_m": 2.5}], "t": 6.0,
               "change": {"id": "c1", "source": "o.yaml", "requested_t": 6.0, "t": 6.0, "verdict": "applied",
                          "detail": "1 obstacles"}}
    before = len(entities["obstacle/buoy"])
    feed(ch.MISSION, changed, 6.0)
    assert "obstacle/crossing" in deleted and len(entities["obstacle/buoy"]) == before + 1
