"""Sensed obstacles (issue 26 §3): a sonar or camera node publishes obstacles on zenoh with a timestamp and an
uncertainty; the daemon holds them in bounded slots (count, rate, staleness) and the guidance avoids them as
it avoids mocap obstacles."""

from __future__ import annotations

import json

import pytest
import yaml

from drivers.wire_json import MAX_SENSED_OBSTACLES, WireError, decode_sensed, encode_sensed
from drivers.zenoh_link import ZenohLink
from drivers.zenoh_settings import SessionSpec
from mamba_core.config import CONFIG_DIR, ConfigError, load_mission
from mamba_core.config.lab import SensedObstaclesSpec
from mamba_hil.runners.dynamic import DynamicBatch
from mamba_hil.sensed_obstacles import SensedStore
from mamba_vocabulary import FaultKind
from mamba_vocabulary.samples import SensedObstacle, SensedObstacles
from support.zenoh_support import Inbox, endpoint, free_port, put_until_seen, raw_session, wait_for

ADDED, DROPPED, REFUSED = (FaultKind.SENSED_OBSTACLE_ADDED, FaultKind.SENSED_OBSTACLE_DROPPED,
                           FaultKind.SENSED_OBSTACLE_REFUSED)
DIVER = SensedObstacle("diver", 20.0, 0.0, 0.5, 0.1)


def seen(t: float, *obstacles: SensedObstacle, source: str = "sonar") -> SensedObstacles:
    return SensedObstacles(t, source, tuple(obstacles))


# ----- the wire ----------------------------------------------------------------------------------------

def _payload(**changes) -> bytes:
    data = {"t": 1.0, "source": "sonar", "obstacles": [{"id": "a", "x": 1.0, "y": 2.0, "r_s": 0.5, "sigma_m": 0.1}]}
    data.update(changes)
    return json.dumps(data).encode()


@pytest.mark.parametrize("payload, says", [
    (b'{"t": NaN, "source": "s", "obstacles": []}', "NaN is not JSON"),
    (_payload(obstacles=[{"id": str(k), "x": 0, "y": 0, "r_s": 1, "sigma_m": 0} for k in range(MAX_SENSED_OBSTACLES + 1)]),
     "at most 16"),
    (_payload(obstacles=[{"id": "a", "x": 0, "y": 0, "r_s": 0, "sigma_m": 0}]), "'r_s' must be > 0"),
    (_payload(obstacles=[{"id": "a", "x": 0, "y": 0, "r_s": 1, "sigma_m": -0.1}]), "'sigma_m' >= 0"),
    (_payload(obstacles=[{"id": "a", "x": 0, "y": 0, "r_s": 1, "sigma_m": 0, "vx": 0.1}]), "both 'vx' and 'vy'"),
    (_payload(obstacles=[{"id": "a", "x": 0, "y": 0, "r_s": 1, "sigma_m": 0}] * 2), "given twice"),
    (_payload(obstacles=[{"id": "a", "x": None, "y": 0, "r_s": 1, "sigma_m": 0}]), "'x' must be a number"),
    (_payload(obstacles=[{"id": "a", "x": 1e400, "y": 0, "r_s": 1, "sigma_m": 0}]), "Infinity is not JSON"),
    (_payload(obstacles=["a"]), "must be an object"),
    (_payload(z=1), "unknown field 'z'"),
    (_payload(source=""), "'source' must be a string"),
    (b'{"t": 1, "source": "s", "obstacles": [' + b'{"id": "a", "x": 0, "y": 0, "r_s": 1, "sigma_m": 0},' * 400 + b"]}",
     "exceeds"),
])
def test_a_malformed_sensed_message_is_refused(payload, says):
    with pytest.raises(WireError) as refused:
        decode_sensed(payload)
    assert says in str(refused.value), refused.value


def test_a_sensed_message_round_trips():
    message = seen(1.5, DIVER, SensedObstacle("boat", 3.0, -1.0, 1.0, 0.0, 0.05, -0.02))
    assert decode_sensed(encode_sensed(message)) == message


def test_sensed_obstacles_cross_zenoh_and_garbage_is_counted():
    port = free_port()
    with ZenohLink(SessionSpec(listen=[endpoint(port)])) as daemon, \
            ZenohLink(SessionSpec(listen=[], connect=[endpoint(port)])) as sonar:
        got = Inbox()
        daemon.subscribe_sensed_obstacles(got)
        message = seen(2.0, DIVER)
        wait_for(lambda: sonar.publish_sensed_obstacles(message) and got.items, "a sensed message")
        assert got.items[-1] == message
        attacker = raw_session(endpoint(port))
        try:
            n = len(got.items)
            put_until_seen(attacker, daemon.keys.sensed_obstacles, [b"[]", _payload(source="")],
                           encode_sensed(seen(3.0)), lambda: len(got.items) > n)
            wait_for(lambda: daemon.stats.sensed_rejected >= 2, "the garbage counted")
        finally:
            attacker.close()
        assert all(isinstance(m, SensedObstacles) for m in got.items)


# ----- the store: count, rate, staleness ---------------------------------------------------------------

def store(**spec) -> SensedStore:
    return SensedStore(SensedObstaclesSpec(slots=spec.pop("slots", 2), **spec), r_m_margin=1.5, robot_speed_m_s=0.2)


def test_the_uncertainty_grows_the_safe_radius_and_a_moving_one_moves_on():
    s = store(sigma_factor=2.0)
    s.on_message(seen(100.0, DIVER, SensedObstacle("boat", 3.0, -1.0, 1.0, 0.0, 0.1, 0.0)), 10.0, 100.0)
    diver, boat = s.states(10.5)
    assert (diver.name, diver.position, diver.velocity) == ("sonar/diver", (20.0, 0.0), None)
    assert diver.r_s == pytest.approx(0.7) and diver.r_m == pytest.approx(2.2)
    assert boat.position == pytest.approx((3.05, -1.0)) and boat.velocity == (0.1, 0.0)


def test_stale_future_uncertain_large_fast_and_too_many_are_refused_once_each():
    s = store(slots=1, max_age_s=0.5, max_sigma_m=0.5, max_r_s_m=3.0)
    s.on_message(seen(99.0, DIVER), 10.0, 100.0)  # stamped 1 s ago
    s.on_message(seen(101.0, DIVER), 10.1, 100.0)  # from a clock 1 s ahead
    s.on_message(seen(98.0, DIVER), 10.2, 100.0)
    s.on_message(seen(100.0, SensedObstacle("fog", 0, 0, 0.5, 0.6), SensedObstacle("whale", 0, 0, 2.5, 0.4),
                      SensedObstacle("jet", 0, 0, 0.5, 0.0, 0.2, 0.0), DIVER, SensedObstacle("more", 5, 5, 0.5, 0)),
                 10.3, 100.0)
    events = s.take_events()
    assert [k for _, k, _ in events] == [REFUSED, REFUSED, REFUSED, REFUSED, ADDED, REFUSED]
    texts = " | ".join(m for _, _, m in events)
    for says in ("stamped 1 s old", "uncertain: sigma 0.6 m", "too large: r_s 3.3 m", "too fast: 0.2 m/s", "no slot: 1"):
        assert says in texts, texts
    assert [o.name for o in s.states(10.3) if o] == ["sonar/diver"]
    assert (s.stats.refused_stale, s.stats.refused_obstacles) == (3, 4)


def test_a_flood_is_refused_beyond_the_rate_and_one_not_sensed_again_is_dropped():
    s = store(max_rate_hz=20.0, stale_after_s=1.0)
    for _ in range(100):  # 100 messages at once: a second's worth taken, the rest refused
        s.on_message(seen(100.0, DIVER), 10.0, 100.0)
    assert s.stats.messages == 20 and s.stats.refused_rate == 80
    s.on_message(seen(100.5, DIVER), 10.5, 100.5)  # the bucket refills at the rate: 10 more
    assert s.stats.messages == 21
    assert s.states(11.4)[0] is not None and s.states(11.6)[0] is None and s.stats.dropped == 1
    kinds = [k for _, k, _ in s.take_events()]
    assert kinds == [ADDED, REFUSED, DROPPED]  # the flood reported once


# ----- a run that meets a sensed obstacle ---------------------------------------------------------------

def sensed_mission(tmp_path, **sensed):
    lab = {"sensed_obstacles": {"slots": 2, **sensed}}
    (tmp_path / "lab.yaml").write_text(yaml.safe_dump(lab))
    return load_mission(CONFIG_DIR / "scenarios" / "fig7.yaml", tmp_path / "lab.yaml")


def test_a_bad_sensed_obstacles_section_is_refused_naming_the_field(tmp_path):
    with pytest.raises(ConfigError) as refused:
        sensed_mission(tmp_path, slots=17)
    assert refused.value.field == "sensed_obstacles.slots" and "less than or equal to 16" in refused.value.message


def test_the_robot_avoids_a_sensed_obstacle_and_it_is_dropped_when_no_longer_sensed(tmp_path):
    """fig7 (its obstacle at x = 8) with a sonar that sees a diver on the path at x = 20 (r_s 0.5 m, sigma 0.1 m:
    0.7 m held) at 10 Hz until the robot is past it: the robot avoids both, keeps the diver's r_s and returns to
    the path; the diver is dropped stale_after_s after the sonar stops seeing it."""
    mission = sensed_mission(tmp_path)
    log = []

    class Sink:
        def write(self, channel, message, t):
            if channel == "/faults":
                log.append(message)

    batch = DynamicBatch([mission], [Sink()])
    (robot,) = batch.runs
    wall0, stopped = 1.7e9, None
    while batch.step():
        now = batch.ticks * batch.tick
        if batch.ticks % 5 == 0 and stopped is None:
            robot.loop.on_sensed(seen(wall0 + now, DIVER), now, wall0 + now)
            if robot.loop._last_cm is not None and robot.loop._last_cm[0] > 24.0:
                stopped = now
    assert robot.error is None and stopped is not None
    s = robot.summary
    assert s["outcome"]["ok"] and s["returned_to_path"], s["outcome"]
    fig7, diver = robot.loop.summary.near_misses()
    assert diver["name"] == "sonar/diver" and diver["r_s_entered"] is False and diver["clearance_m"] > 0.0
    believed = robot.loop.summary.result()  # the daemon's: the simulated world has no diver, its truth no switch to it
    assert [w["obstacle"] for w in believed["mode_switches"]] == ["obstacle", "obstacle", "sonar/diver", "sonar/diver"]
    kinds = [(m["kind"], m["t"]) for m in log if m["kind"].startswith("sensed")]
    assert [k for k, _ in kinds] == [FaultKind.SENSED_OBSTACLE_ADDED, FaultKind.SENSED_OBSTACLE_DROPPED]
    assert stopped + 1.0 < kinds[1][1] <= stopped + 1.0 + 0.2


def test_a_sensed_obstacle_that_vanishes_in_mode_2_ends_the_avoidance(tmp_path):
    """The sonar stops seeing the diver while the robot circles it: the slot is freed, the guidance returns to
    Mode 1 (no latched circling direction left for a slot that is gone) and the run ends on the path."""
    mission = sensed_mission(tmp_path, stale_after_s=0.5)
    batch = DynamicBatch([mission])
    (robot,) = batch.runs
    lost_at = None
    while batch.step():
        now = batch.ticks * batch.tick
        step = robot.loop.last_step
        if lost_at is None and step is not None and step.mode == 2 and step.obstacle == 1:
            lost_at = now + 3.0  # three seconds into the avoidance
        if batch.ticks % 5 == 0 and (lost_at is None or now < lost_at):
            robot.loop.on_sensed(seen(1.7e9 + now, DIVER), now, 1.7e9 + now)
    s = robot.summary
    assert lost_at is not None and s["outcome"]["ok"], s["outcome"]
    back = [w for w in robot.loop.summary.result()["mode_switches"] if w["from"] == 2 and w["t"] > lost_at - 3.0]
    assert back and back[0]["t"] <= lost_at + 0.5 + 0.3, (back, lost_at)


def test_a_sensor_naming_a_new_obstacle_every_time_leaves_the_summary_bounded():
    """A sonar that gives each detection a new id: the summary keeps at most MAX_RECORDS records of their own, the rest share
    one (the one more), whose clearance still counts."""
    import numpy as np

    from mamba_hil.obstacles import ObstacleState
    from mamba_hil.path import PolylinePath
    from mamba_hil.summary import MAX_RECORDS, MORE, RunSummary

    summary = RunSummary(PolylinePath([(0.0, 0.0), (30.0, 0.0)]), [])
    for k in range(3 * MAX_RECORDS):
        summary.add(0.1 * k, np.array([0.0, 0.0]), None,
                    obstacles=[ObstacleState(f"sonar/{k}", (5.0, 0.0) if k < 10 else (0.5, 0.0), None, 1.0, 2.5)])
    near = summary.near_misses()
    assert len(near) == MAX_RECORDS + 1 and near[-1]["name"] == MORE and near[-1]["r_s_entered"] is True
    assert summary.result()["r_s_violated"] is True


def test_a_sustained_flood_is_reported_once_not_once_a_message():
    """A sender at 100 Hz against a limit of 20 Hz for 5 s: about a fifth taken, the rest refused, one report of
    the flood on /faults; a second flood after a quiet second is reported again."""
    s = store(max_rate_hz=20.0)
    for k in range(500):
        now = 10.0 + 0.01 * k
        s.on_message(seen(100.0 + 0.01 * k, DIVER), now, 100.0 + 0.01 * k)
    assert 100 <= s.stats.messages <= 125 and s.stats.refused_rate >= 375
    assert [k for _, k, _ in s.take_events()] == [ADDED, REFUSED]
    for k in range(200):
        now = 17.0 + 0.01 * k
        s.on_message(seen(107.0 + 0.01 * k, DIVER), now, 107.0 + 0.01 * k)
    assert [k for _, k, _ in s.take_events()] == [REFUSED]  # the diver is held still (no expiry was asked for)
