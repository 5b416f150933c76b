"""The mission changed at run time (issue 26 §3): ``mamba-hil ctl mission`` sends a new path and/or obstacle set
over zenoh; the daemon validates it as strictly as a config file, applies it at a safe point (never inside
Mode 2), logs it in ``/mission`` with the time it took effect, and refuses what it cannot apply with a reason
that ctl prints (exit 7) while the run goes on."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
import yaml

from drivers.wire_json import MAX_MISSION_BYTES, MissionRequest, WireError, decode_mission, encode_mission
from mamba_core.config import CONFIG_DIR, ConfigError, load_mission
from mamba_core.config.scenario import MAX_OBSTACLES
from mamba_hil.mission_change import MIN_INTERVAL_S, MissionChange, changed_mission
from mamba_hil.run_log import log_reader
from mamba_hil.runners.dynamic import DynamicBatch
from mamba_vocabulary import ExitCode, FaultKind

SCENARIOS = CONFIG_DIR / "scenarios"
FIG7 = load_mission(SCENARIOS / "fig7.yaml")  # path (0, 0) - (30, 0), an obstacle r_s 1 m at (8, 0)
NEW_PATH = {"waypoints": [[0.0, 0.0], [10.0, 3.0], [40.0, 3.0]]}
NEW_OBSTACLES = [{"name": "buoy", "center": [20.0, 3.0], "r_s": 1.0}]


# ----- the wire ------------------------------------------------------------------------------------

@pytest.mark.parametrize("payload, says", [
    (b"[]", "not a JSON object"),
    (b"{}", "needs 'path', 'obstacles' or both"),
    (b'{"path": [[0, 0]]}', "'path' must be an object"),
    (b'{"obstacles": {"center": [1, 2]}}', "'obstacles' must be an array"),
    (b'{"path": {"waypoints": [[0, NaN]]}}', "NaN is not JSON"),
    (b'{"path": {}, "speed": 1}', "unknown field 'speed'"),
    (b'{"path": {"waypoints": [[0, 1' + b"0" * 30 + b']]}}', "beyond the range"),
    (b'{"path": ' + b"[" * 100_000 + b"]" * 100_000 + b"}", "exceeds"),
    (b'{"obstacles": ' + b"[" * 20_000 + b"]" * 20_000 + b"}", "not JSON"),
    (b'{"path": {}, "id": ""}', "'id' must be a string"),
])
def test_a_malformed_mission_is_refused_on_the_wire(payload, says):
    with pytest.raises(WireError) as refused:
        decode_mission(payload)
    assert says in str(refused.value) and "\n" not in str(refused.value)
    assert len(b'{"path":{}}') < MAX_MISSION_BYTES


def test_a_mission_round_trips():
    request = MissionRequest(NEW_PATH, NEW_OBSTACLES, id="c1", source="p.yaml + o.yaml")
    assert decode_mission(encode_mission(request)) == request


# ----- validated as a config file --------------------------------------------------------------------

@pytest.mark.parametrize("change, position, field, says", [
    (MissionChange(path={"waypoints": [[0, 0], [math.nan, 1]]}), None, "path.waypoints[1][0]", "finite"),
    (MissionChange(path={"waypoints": [[0, 0]]}), None, "path.waypoints", "at least 2"),
    (MissionChange(path={"waypoint": [[0, 0], [1, 0]]}), None, "path.waypoint", "did you mean 'waypoints'"),
    (MissionChange(obstacles=[{"center": [20.0, 3.0], "r_s": -1.0}]), None, "obstacles[0].r_s", "greater than or equal to 0.01"),
    (MissionChange(obstacles=[{"center": [float(k), 30.0], "r_s": 0.1} for k in range(MAX_OBSTACLES + 1)]), None,
     "obstacles", "at most 64"),
    (MissionChange(path={"waypoints": [[0, 0], [20, 3]]}, obstacles=NEW_OBSTACLES), None, "path.waypoints[1]",
     "inside obstacle 'buoy'"),
    (MissionChange(obstacles=[{"name": "here", "center": [12.0, 0.5], "r_s": 1.0}]), (12.2, 0.0), "obstacles",
     "the robot's position now (12.2, 0) lies inside obstacle 'here'"),
    (MissionChange(obstacles=[{"name": "here", "center": [0.5, 0.0], "r_s": 1.0}]), None, "start.position",
     "the start (0, 0) lies inside obstacle 'here'"),  # between runs: the next run's start
    (MissionChange(obstacles=[{"center": [20.0, 3.0], "r_s": 1.0, "motion": {"velocity": [0.3, 0.0]}}]), None,
     "obstacles[0].motion", "not below the robot's speed"),
    (MissionChange(obstacles=[{"name": "a", "center": [20.0, 3.0], "r_s": 1.0}, {"name": "a", "center": [25, 3], "r_s": 1}]),
     None, "obstacles[1].name", "named twice"),
    (MissionChange(), None, "", "needs a path, obstacles or both"),
])
def test_a_change_is_judged_as_a_scenario_file_is_naming_its_source_and_field(change, position, field, says):
    change = MissionChange(change.path, change.obstacles, source="change.yaml")
    with pytest.raises(ConfigError) as refused:
        changed_mission(FIG7, change, position)
    assert refused.value.file == "change.yaml" and refused.value.field == field and says in refused.value.message, refused.value


def test_a_change_keeps_the_run_s_start_and_resolves_r_o():
    new = changed_mission(FIG7, MissionChange(NEW_PATH, [{"name": "buoy", "center": [20.0, 3.0], "r_o": 0.2}]), (12.0, 0.0))
    assert new.scenario.start == FIG7.scenario.start and new.scenario.path.waypoints[-1] == (40.0, 3.0)
    (ob,) = new.obstacles
    assert ob.r_s == pytest.approx(0.2 + FIG7.robot.length_m / 2)


def test_a_change_must_keep_every_obstacle_body_of_the_lab():
    tracked = load_mission(SCENARIOS / "crossing_tracked.yaml")
    with pytest.raises(ConfigError) as refused:
        changed_mission(tracked, MissionChange(obstacles=NEW_OBSTACLES, source="o.yaml"), None)
    assert refused.value.field == "qtm.obstacles.bodies[0].name" and "no obstacle of the scenario is named 'crossing'" \
        in refused.value.message and refused.value.file.endswith("loopback_obstacles.yaml")


# ----- applied at a safe point in a run --------------------------------------------------------------

class Log:
    def __init__(self) -> None:
        self.messages: list[tuple[str, dict]] = []

    def write(self, channel, message, t):
        self.messages.append((channel, message))

    def channel(self, name):
        return [m for c, m in self.messages if c == name]


def run_with_changes(mission, changes):
    """A dynamic run of ``mission``; ``changes``: (time, MissionChange) sent to its loop at those times. Returns
    the run, its log, and each change's answer (None: accepted)."""
    log = Log()
    batch = DynamicBatch([mission], [log])
    (robot,) = batch.runs
    answers, pending = [], sorted(changes, key=lambda c: c[0])
    while batch.step():
        now = batch.ticks * batch.tick
        while pending and now >= pending[0][0]:
            answers.append(robot.loop.request_mission(pending.pop(0)[1], now))
    assert robot.error is None
    return robot, log, answers


def test_a_path_and_an_obstacle_set_changed_mid_run_take_effect_and_are_logged():
    """At 20 s (Mode 1, fig7's obstacle just ahead) the path turns off to y = 3 and fig7's obstacle is replaced by
    one on the new path: applied at once, /mission says so with the time; the robot avoids the new obstacle, keeps
    its r_s and ends on the new path; an invalid change a moment before is refused and changes nothing."""
    robot, log, answers = run_with_changes(FIG7, [
        (19.0, MissionChange({"waypoints": [[0, 0], [30, math.inf]]}, source="bad.yaml")),
        (20.0, MissionChange(NEW_PATH, NEW_OBSTACLES, id="c1", source="p.yaml + o.yaml")),
    ])
    assert answers[0].startswith("bad.yaml: path.waypoints[1][1]") and answers[1] is None
    s = robot.summary
    assert s["outcome"]["ok"] and s["stop_reason"] == "path end reached" and s["returned_to_path"], s
    old, new = s["obstacles"]
    assert (old["name"], new["name"]) == ("obstacle", "buoy") and not new["r_s_entered"] and new["t_s"] > 20.0
    assert old["t_s"] <= 20.0 + 0.1  # no longer judged once removed
    assert [w["obstacle"] for w in s["mode_switches"]] == ["buoy", "buoy"]
    (changed,) = log.channel("/mission")  # the loop's; the first, the run's own, is the daemon's (DaemonCore)
    assert changed["change"] == {"id": "c1", "source": "p.yaml + o.yaml", "requested_t": 20.0, "t": 20.0,
                                 "verdict": "applied", "detail": "path and 1 obstacles"}
    assert changed["t"] == 20.0 and changed["waypoints"][-1] == [40.0, 3.0] and changed["obstacles"][0]["name"] == "buoy"
    kinds = [f["kind"] for f in log.channel("/faults")]
    assert kinds == [FaultKind.MISSION_REFUSED, FaultKind.MISSION_APPLIED]
    assert [c["verdict"] for c in robot.loop.mission_changes] == ["refused", "applied"]


def test_a_change_sent_in_mode_2_waits_for_mode_1_and_a_flood_is_refused():
    """fig7 avoids its obstacle in Mode 2 from about 26 s: a change sent at 30 s takes effect only once the
    guidance is back in Mode 1; a second one sent while it waits, and one within MIN_INTERVAL_S, are refused."""
    robot, log, answers = run_with_changes(FIG7, [
        (30.0, MissionChange(obstacles=[{"name": "far", "center": [25.0, 4.0], "r_s": 1.0}], id="w")),
        (30.0 + MIN_INTERVAL_S / 2, MissionChange(obstacles=[])),
        (31.0, MissionChange(obstacles=[])),
    ])
    assert answers[0] is None and "at most one every" in answers[1] and "waits for a safe point already" in answers[2]
    (back,) = [w["t"] for w in robot.summary["mode_switches"] if w["to"] == 1]
    (applied,) = [c for c in robot.loop.mission_changes if c["verdict"] == "applied"]
    assert applied["requested_t"] == 30.0 and back <= applied["t"] <= back + 0.2, (back, applied)
    assert robot.summary["outcome"]["ok"] and not robot.summary["r_s_violated"]


def test_a_change_that_would_put_the_robot_inside_an_r_s_at_its_safe_point_is_refused_there():
    """Valid when sent in Mode 2 (the robot 4 m away from the new obstacle then), but the avoidance under way
    brings the robot to where the new obstacle is by the time it is back in Mode 1 (at 51.7 s, CM (9.3, 1.8)):
    refused at the safe point, and the run goes on with the mission it had."""
    robot, log, answers = run_with_changes(FIG7, [
        (30.0, MissionChange(obstacles=[{"name": "onto", "center": [9.3, 1.8], "r_s": 0.5}])),
    ])
    assert answers == [None]
    (verdict,) = robot.loop.mission_changes
    assert verdict["verdict"] == "refused" and "at its safe point: the robot at" in verdict["detail"], verdict
    assert "inside obstacle 'onto'" in verdict["detail"] and verdict["t"] > 50.0
    assert [o["name"] for o in robot.summary["obstacles"]] == ["obstacle"] and robot.summary["outcome"]["ok"]
    assert not log.channel("/mission")


def test_a_lockstep_run_takes_a_changed_mission_at_a_safe_point_and_logs_it(tmp_path):
    """The whole stack in lockstep (emulated QTM over qtm-rt, the CAN bus, DaemonCore), fig7 cut to 12 s: at 2 s an
    invalid change (an end inside the new obstacle) is refused, at 3 s a new path and obstacle set is applied at
    once (Mode 1); run.mcap has both /mission messages, the second with the time it took effect, /faults the
    verdicts, summary.json mission_changes, and the plant's truth judges the new obstacle from then on."""
    import asyncio

    from mamba_hil.runners.lockstep import field_run

    mission = FIG7.with_scenario(FIG7.scenario.model_copy(update={"duration_s": 12.0}))
    answers = {}

    def on_tick(t, core, robot):
        for when, change in ((2.0, MissionChange({"waypoints": [[0, 0], [20, 3]]}, NEW_OBSTACLES, id="bad")),
                             (3.0, MissionChange(NEW_PATH, NEW_OBSTACLES, id="good", source="p.yaml"))):
            if when <= t and change.id not in answers:
                answers[change.id] = core.loop.request_mission(change, t)

    result = asyncio.run(field_run(mission, tmp_path, on_tick=on_tick, figures=False))
    assert answers["good"] is None and "path.waypoints[1]" in answers["bad"]
    log = log_reader.load(result.run_dir)
    first, changed = log.channel("/mission")
    assert "change" not in first and changed["change"]["id"] == "good"
    assert changed["t"] == changed["change"]["requested_t"] == pytest.approx(3.0, abs=0.02)
    assert [f["kind"] for f in log.channel("/faults") if f["kind"].startswith("mission")] == ["mission_refused",
                                                                                              "mission_applied"]
    s = result.summary
    assert [c["id"] for c in s["mission_changes"]] == ["bad", "good"]
    assert [o["name"] for o in s["obstacles"]] == ["obstacle", "buoy"] and s["obstacles"][1]["t_s"] > 3.0
    assert s["outcome"]["exit_name"] == "incomplete"  # 12 s: the new path is not done yet


# ----- ctl mission against a running daemon -----------------------------------------------------------

@contextmanager
def _running_with_sim(tmp_path: Path, scenario: Path) -> Iterator[tuple[subprocess.Popen, Path, str]]:
    """``mamba-hil run --with-sim`` of ``scenario`` into tmp_path/runs, once its run is running: the process,
    its run folder and the scenario's lab file; killed on the way out if it has not ended."""
    from support.run_support import cli, free_port, wait_for_state

    runs = tmp_path / "runs"
    runs.mkdir()
    proc = cli("run", "--config", str(scenario), "--with-sim", "--no-figures", "--runs-dir", str(runs),
               "--qtm-port", str(free_port()))
    try:
        yield proc, wait_for_state(runs, "running", proc), yaml.safe_load(scenario.read_text())["lab"]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def _ctl_mission(lab: str, *files: str) -> subprocess.CompletedProcess:
    """``mamba-hil ctl mission --lab LAB FILES...`` to its end (its wait for the verdict included)."""
    return subprocess.run([sys.executable, "-m", "mamba_hil.cli", "ctl", "mission", "--lab", lab, *files],
                          capture_output=True, text=True, timeout=90)


def test_ctl_mission_changes_a_running_daemon_s_path_and_obstacles_and_refuses_an_invalid_one(tmp_path):
    """``run --with-sim`` of fig7; ``ctl mission`` with an invalid obstacle set: exit 7, the reason printed, the
    run goes on; with a new path and obstacle set: exit 0, and run.mcap's /mission has it with the time it took
    effect (a safe point: the run is in Mode 1 that early). A sonar's obstacle published to the daemon on zenoh
    (lab.sensed_obstacles) is held by the run (sensed_obstacle_added on /faults)."""
    from drivers.zenoh_link import ZenohLink
    from drivers.zenoh_settings import SessionSpec
    from mamba_vocabulary.samples import SensedObstacle, SensedObstacles
    from support.run_support import ctl, private_lab, private_scenario, zenoh_endpoint

    lab_file = private_lab(tmp_path, sensed_obstacles={"slots": 2})
    scenario = private_scenario(tmp_path, lab=lab_file, duration_s=30.0, control={"stop_ramp_s": 1.0, "start_ramp_s": 0.5})
    with _running_with_sim(tmp_path, scenario) as (proc, run_dir, lab):
        (tmp_path / "p.yaml").write_text(yaml.safe_dump({"path": NEW_PATH}))
        (tmp_path / "bad.yaml").write_text(yaml.safe_dump({"obstacles": [{"center": [1.0, 0.0], "r_s": 5.0}]}))
        (tmp_path / "o.yaml").write_text(yaml.safe_dump(NEW_OBSTACLES))

        refused = _ctl_mission(lab, "--obstacles", str(tmp_path / "bad.yaml"))
        assert refused.returncode == ExitCode.REFUSED, refused.stderr
        assert "refused by the daemon:" in refused.stderr and "bad.yaml: obstacles: the robot's position now" in refused.stderr
        time.sleep(MIN_INTERVAL_S)
        accepted = _ctl_mission(lab, "--path", str(tmp_path / "p.yaml"), "--obstacles", str(tmp_path / "o.yaml"))
        assert accepted.returncode == 0, accepted.stderr
        reply, verdict = (json.loads(line) for line in accepted.stdout.splitlines())
        assert reply["accepted"] is True and verdict["id"] == reply["id"] and verdict["verdict"] == "applied", verdict
        with ZenohLink(SessionSpec(listen=[], connect=[zenoh_endpoint(lab_file)])) as sonar:
            for _ in range(10):  # at 10 Hz for a second: the first ones may go out before the daemon is known
                sonar.publish_sensed_obstacles(SensedObstacles(time.time(), "sonar", (
                    SensedObstacle("diver", 30.0, 5.0, 0.5, 0.1),)))
                time.sleep(0.1)
        assert ctl("stop", Path(lab)).returncode == 0
        proc.communicate(timeout=60)
    log = log_reader.load(run_dir)
    first, changed = log.channel("/mission")
    assert "change" not in first and changed["change"]["verdict"] == "applied" and changed["waypoints"][-1] == [40.0, 3.0]
    assert changed["change"]["source"].endswith("p.yaml + " + str(tmp_path / "o.yaml"))
    assert changed["change"]["requested_t"] <= changed["t"] < changed["change"]["requested_t"] + 0.1
    assert [f["kind"] for f in log.channel("/faults") if f["kind"].startswith("mission")] == ["mission_refused",
                                                                                              "mission_applied"]
    added = [f for f in log.channel("/faults") if f["kind"] == "sensed_obstacle_added"]
    assert len(added) == 1 and "sonar/diver at (30.00, 5.00), r_s 0.7 m" in added[0]["message"]
    assert any("sonar/diver" in m["name"] for m in log.channel("/obstacles"))
    summary = json.loads((run_dir / "summary.json").read_text())
    assert [c["verdict"] for c in summary["mission_changes"]] == ["refused", "applied"]
    assert [o["name"] for o in summary["obstacles"]] == ["obstacle", "buoy", "sonar/diver"]


def test_ctl_mission_prints_a_refusal_at_the_safe_point_and_exits_7(tmp_path):
    """A change that is valid when it arrives (its obstacle's track starts r_s + 0.5 m from the robot) but not
    at its safe point (the obstacle, on timed waypoints below the robot's speed, is where the robot is by then):
    ctl waits for the verdict and prints the refusal, exit 7; the run goes on with its mission."""
    from support.run_support import ctl, private_scenario

    scenario = private_scenario(tmp_path, duration_s=60.0, control={"stop_ramp_s": 1.0})
    with _running_with_sim(tmp_path, scenario) as (proc, run_dir, lab):
        deadline = time.monotonic() + 60.0
        cm: list = []
        while not cm or cm[-1]["t"] < 10.0:  # the track must start far enough back for its speed bound
            assert time.monotonic() < deadline and proc.poll() is None, "the run never reached t = 10 s"
            time.sleep(0.5)
            cm = log_reader.load(run_dir, channels=["/cm"]).channel("/cm")
        x, y, t = cm[-1]["x"], cm[-1]["y"], cm[-1]["t"]
        r_s = 1.0
        track = {"name": "drifter", "center": [x, y + r_s + 0.5], "r_s": r_s,
                 "motion": {"waypoints": [{"at_s": t, "position": [x + 0.2, y]}]}}  # on the robot from t on
        (tmp_path / "o.yaml").write_text(yaml.safe_dump({"obstacles": [track]}))
        refused = _ctl_mission(lab, "--obstacles", str(tmp_path / "o.yaml"))
        assert ctl("stop", Path(lab)).returncode == 0
        proc.communicate(timeout=60)
    assert refused.returncode == ExitCode.REFUSED, (refused.stdout, refused.stderr)
    reply, verdict = (json.loads(line) for line in refused.stdout.splitlines())
    assert reply["accepted"] is True and verdict["id"] == reply["id"] and verdict["verdict"] == "refused"
    assert verdict["detail"].startswith("at its safe point: the robot at") and "'drifter'" in verdict["detail"]
    assert "refused by the daemon: at its safe point" in refused.stderr and refused.stderr.count("\n") == 1
    summary = json.loads((run_dir / "summary.json").read_text())
    assert [c["verdict"] for c in summary["mission_changes"]] == ["refused"]
    assert [o["name"] for o in summary["obstacles"]] == ["obstacle"]  # the run kept its own
