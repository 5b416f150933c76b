"""The one vocabulary: every stop reason gives its exit status on the host, and the README, the DBC
mapping, the config schema and the log schema all say what :mod:`mamba_vocabulary` says."""

from __future__ import annotations

import re
from pathlib import Path
from typing import get_args

import numpy as np
import pytest

from drivers.joint_protocol import FAULT_SIGNALS
from drivers.wire_json import decode_command
from mamba_core.config import CONFIG_DIR, load_mission
from mamba_core.config.scenario import FaultResponse, Response
from mamba_hil.control_loop import ControlLoop, ModuleHealth
from mamba_hil.run_log import log_channels as ch
from mamba_hil.summary import _PRECEDENCE, judge
from mamba_vocabulary import Command, ExitCode, FaultKind, State, Stop, StopReason
from mamba_vocabulary.samples import PoseSample

README = Path(__file__).resolve().parents[1] / "README.md"
DT = 0.02


def test_the_readme_exit_status_table_is_the_enum():
    text = README.read_text()
    section = text[text.index("### Exit status"):]
    rows = re.findall(r"^\| (\d+) \| `(\w+)` \| (.+?) \|$", section, re.M)
    assert [(int(c), n, d) for c, n, d in rows] == [(int(c), c.name.lower(), c.description) for c in ExitCode]
    order = re.search(r"the status is the first of\s+(.+?) that does", section, re.S).group(1)
    assert re.findall(r"`(\w+)`", order) == [c.name.lower() for c in _PRECEDENCE]


# ----- every stop reason, driven through the control loop ---------------------------------------

@pytest.fixture(scope="module")
def mission():
    m = load_mission(CONFIG_DIR / "scenarios" / "fig7.yaml")
    control = m.scenario.control.model_copy(update={"wait_timeout_s": 1.0, "start_ramp_s": 0.2, "stop_ramp_s": 0.2})
    return m.with_scenario(m.scenario.model_copy(update={"duration_s": 3.0, "control": control}))


class Robot:
    """A robot moving along +x at 0.15 m/s seen at 10 Hz; its joints follow the references."""

    def __init__(self, mission, health=None, poses=True):
        self.loop = ControlLoop(mission)
        self.health = health
        self.poses = poses
        self.t = 0.0
        self.k = 0
        self.refs = np.zeros(self.loop.n_joints)

    def run(self, seconds, until=None):
        for _ in range(int(round(seconds / DT))):
            if self.poses and self.k % 5 == 0:
                self.loop.on_pose(PoseSample(self.t, self.k, 0.15 * self.t, 0.0, 0.1, 0.0), self.t)
            health = self.health(self) if self.health else ModuleHealth(self.refs)
            self.refs = self.loop.tick(self.t, health).horizontal
            self.t += DT
            self.k += 1
            if until is not None and until(self.loop):
                return
            if self.loop.lifecycle.finished:
                return


def _path_end(mission):
    m = mission.with_scenario(mission.scenario.model_copy(
        update={"path": mission.scenario.path.model_copy(update={"waypoints": [(0.0, 0.0), (0.3, 0.0)]}),
                "obstacles": [], "duration_s": 60.0}))
    r = Robot(m)
    r.run(30.0)
    return r.loop


def _operator(command):
    def drive(mission):
        r = Robot(mission)
        r.run(1.0, until=lambda loop: loop.state == State.RUNNING)
        r.loop.command(command, r.t, origin="SIGTERM")
        r.run(2.0)
        return r.loop
    return drive


def _duration(mission):
    r = Robot(mission)
    r.run(10.0)
    return r.loop


def _wait_timeout(mission):
    r = Robot(mission, poses=False)
    r.run(3.0)
    return r.loop


def _module_fault(mission):
    def health(robot):
        faulty = robot.t > 1.5
        return ModuleHealth(robot.refs, faults={5: frozenset({FaultKind.OVER_TEMPERATURE})} if faulty else {})
    r = Robot(mission, health=health)
    r.run(5.0)
    return r.loop


def _pose_lost(mission):
    r = Robot(mission)
    r.run(1.0, until=lambda loop: loop.state == State.RUNNING)
    r.poses = False
    r.run(10.0)
    return r.loop


def _mocap_fault(mission):
    """The mocap stream freezes (the last pose repeated with new frame numbers) while the robot swims."""
    class Frozen(Robot):
        def run(self, seconds, until=None):
            for _ in range(int(round(seconds / DT))):
                if self.k % 5 == 0:
                    self.loop.on_pose(PoseSample(self.t, self.k, min(0.15 * self.t, 0.3), 0.0, 0.1, 0.0), self.t)
                self.refs = self.loop.tick(self.t, ModuleHealth(self.refs)).horizontal
                self.t += DT
                self.k += 1
                if self.loop.lifecycle.finished:
                    return
    r = Frozen(mission)
    r.run(5.0)
    return r.loop


def _estimate_non_finite(mission):
    loop = ControlLoop(mission)
    loop.tick(0.0, ModuleHealth(np.zeros(loop.n_joints)))
    with np.errstate(over="ignore"):  # a finite first pose whose CM estimate overflows
        loop.on_pose(PoseSample(0.0, 1, 1.7e308, 0.0, 0.1, 0.0), 0.0)
    return loop


def _plant_non_finite(mission):
    r = Robot(mission)
    r.run(1.0, until=lambda loop: loop.state == State.RUNNING)
    r.loop.fail(r.t, Stop(StopReason.PLANT_NON_FINITE, "after 1.000 s"))  # what the simulators call
    return r.loop


def _log_lost(mission):
    r = Robot(mission)
    r.run(1.0, until=lambda loop: loop.state == State.RUNNING)
    r.loop.lose_log(r.t, "cannot write run.mcap: No space left on device")  # what the daemon's core calls
    r.run(2.0)
    return r.loop


DRIVERS = {
    StopReason.PATH_END: (_path_end, ExitCode.OK),
    StopReason.OPERATOR_STOP: (_operator(Command.STOP), ExitCode.OK),
    StopReason.OPERATOR_ABORT: (_operator(Command.ABORT), ExitCode.ABORTED),
    StopReason.DURATION_REACHED: (_duration, ExitCode.INCOMPLETE),
    StopReason.WAIT_TIMEOUT: (_wait_timeout, ExitCode.NOT_STARTED),
    StopReason.MODULE_FAULT: (_module_fault, ExitCode.FAULT),
    StopReason.POSE_LOST: (_pose_lost, ExitCode.FAULT),
    StopReason.ESTIMATE_NON_FINITE: (_estimate_non_finite, ExitCode.FAULT),
    StopReason.PLANT_NON_FINITE: (_plant_non_finite, ExitCode.FAULT),
    StopReason.MOCAP_FAULT: (_mocap_fault, ExitCode.FAULT),
    StopReason.LOG_LOST: (_log_lost, ExitCode.FAULT),
}


@pytest.mark.parametrize("reason", list(StopReason), ids=str)
def test_every_stop_reason_gives_its_exit_status(mission, reason):
    drive, expected = DRIVERS[reason]  # a KeyError here: a new stop reason without its test
    loop = drive(mission)
    assert loop.stop is not None and loop.stop.reason == reason, loop.stop_reason
    assert reason.exit_code == expected
    outcome = judge(loop.summary.result(), loop.stop, loop.started)
    assert outcome.exit_code == expected, outcome
    assert (outcome.exit_code == ExitCode.OK) == (not outcome.problems)
    assert all(loop.stop.text in p for p in outcome.problems if p.startswith(expected.name.lower().replace("_", " ")))
    if expected != ExitCode.OK:
        assert any(loop.stop.text in p for p in outcome.problems), outcome.problems


def test_the_recorded_stop_texts_stay_readable():
    assert str(Stop(StopReason.OPERATOR_STOP, "SIGTERM")) == "stop by SIGTERM"
    assert str(Stop(StopReason.MODULE_FAULT, "module 5: module silent")) == "module 5: module silent"
    assert str(Stop(StopReason.POSE_LOST, "3 s")) == "pose lost for 3 s"
    assert str(Stop(StopReason.PATH_END)) == "path end reached"


def test_an_r_s_violation_outranks_every_stop():
    summary = {"r_s_violated": True, "min_clearance_m": [-0.25]}
    for reason in StopReason:
        outcome = judge(summary, Stop(reason, "x"), started=True)
        assert outcome.exit_code == ExitCode.R_S_VIOLATED and "0.250 m inside" in outcome.problems[0]


def test_a_run_that_never_started_or_never_ended_is_not_ok():
    clean = {"r_s_violated": False, "min_clearance_m": [1.0]}
    assert judge(clean, Stop(StopReason.OPERATOR_STOP, "SIGTERM"), started=False).exit_code == ExitCode.OK  # between runs
    assert judge(clean, Stop(StopReason.PLANT_NON_FINITE, "x"), started=False).exit_code == ExitCode.FAULT
    assert judge(clean, Stop(StopReason.PLANT_NON_FINITE, "x"), started=False).problems[-1] == "the run never started"
    assert judge(clean, None, started=True).exit_code == ExitCode.INCOMPLETE
    assert judge({**clean, "non_finite_samples": 3}, Stop(StopReason.PATH_END), started=True).exit_code == ExitCode.FAULT


# ----- the other users of the vocabulary say the same ---------------------------------------------

def test_the_can_fault_bits_are_the_status_bit_faults():
    assert set(FAULT_SIGNALS.values()) == {k for k in FaultKind if k.status_bit}
    assert all(k.is_module_fault for k in FAULT_SIGNALS.values())


def test_fault_response_has_one_key_per_module_fault_and_the_lost_log():
    assert set(FaultResponse.model_fields) == {k.value for k in FaultKind.module_faults()} | {"other", FaultKind.LOG_LOST}
    assert FaultResponse().leak == "abort" and FaultResponse().module_silent == "stop"
    assert FaultResponse().log_lost == "stop"
    assert set(get_args(Response)) == {Command.STOP.value, Command.ABORT.value}  # a response is a command


def test_the_log_schema_names_the_vocabulary():
    state = ch.SCHEMAS[ch.STATE]["properties"]
    assert state["state"]["enum"] == [s.value for s in State]
    assert state["stop"]["enum"] == [r.value for r in StopReason]
    assert ch.SCHEMAS[ch.GUIDANCE]["properties"]["mode"]["enum"] == [1, 2]
    kinds = set(ch.SCHEMAS[ch.FAULTS]["properties"]["kind"]["enum"])
    assert {k.value for k in FaultKind} <= kinds and "joint_stuck_cleared" in kinds


def test_a_decoded_command_is_a_member():
    for command in Command:
        assert decode_command(f'{{"name": "{command}"}}'.encode()).name is command


def test_an_abort_during_an_orderly_stop_is_the_stop_that_counts(mission):
    fresh = Robot(mission)
    fresh.run(1.0, until=lambda lp: lp.state == State.RUNNING)
    fresh.loop.command(Command.STOP, fresh.t, origin="SIGINT")
    fresh.loop.command(Command.ABORT, fresh.t + 0.3, origin="SIGINT")
    assert fresh.loop.stop == Stop(StopReason.OPERATOR_ABORT, "SIGINT")
    assert judge(fresh.loop.summary.result(), fresh.loop.stop, fresh.loop.started).exit_code == ExitCode.ABORTED
