"""Rehearsed faults (the scenario's ``sim.faults``, issue 23 section 4): what each kind does to the
simulated robot (sim_plant.faults), and the daemon's documented reaction to each (docs/safety.md,
"Rehearsing faults from a scenario"): one check per kind (``REHEARSALS``), run on the kind's rehearsal
in lockstep and on its rehearsal through ``mamba-hil run --with-sim`` in real time.
"""

from __future__ import annotations

import asyncio
import json
import math
import subprocess
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import yaml

from mamba_core.config import CONFIG_DIR, Mission, load_mission
from mamba_core.config.scenario import SimFault
from mamba_hil.run_log import log_reader
from mamba_hil.runners.fault_campaign import with_faults
from mamba_hil.runners.lockstep import field_run
from mamba_vocabulary import ExitCode, FaultKind, StopReason
from mamba_vocabulary import SimFaultKind as K
from sim_plant.faults import FaultSchedule
from support.run_support import cli, free_port, private_scenario

DURATION_S = 16.0  # fig7 cut short: the robot swims along the first leg
AT_S = 8.0  # well after the start ramp
DETECTION_S = 2.0  # issue 23: a named fault within 2 s of the fault becoming detectable
ESTIMATE_ERROR_M = 0.5  # issue 23: the daemon's estimate never further from the true CM while it drives
TICK = 0.02
POSE = (1.0, 2.0, 0.1, 0.3)


# ----- the schedule: what each kind does to the cameras, the modules and the wire ---------------

def schedule(*faults: dict) -> FaultSchedule:
    return FaultSchedule([SimFault(**f) for f in faults], seed=1)


def test_a_frozen_stream_repeats_the_last_pose_before_it():
    s = schedule({"at_s": 1.0, "kind": "mocap_frozen"})
    assert s.capture(0.99, POSE).pose == POSE
    moved = (5.0, 6.0, 0.1, 1.0)
    assert [s.capture(t, moved).pose for t in (1.0, 1.01, 50.0)] == [POSE] * 3


def test_a_yaw_flip_turns_the_heading_half_round_from_its_time_on():
    s = schedule({"at_s": 1.0, "kind": "mocap_yaw_flip"})
    assert s.capture(0.5, POSE).pose == POSE
    for t in (1.0, 7.0):
        x, y, z, heading = s.capture(t, POSE).pose
        assert (x, y, z) == POSE[:3] and heading == pytest.approx(POSE[3] + math.pi)


def test_a_glitch_is_one_frame_off_in_x_and_in_its_time_stamp():
    s = schedule({"at_s": 1.0, "kind": "mocap_glitch", "value": 1.5})
    assert s.capture(0.99, POSE).t == 0.99
    lost = s.capture(1.0, None)  # the body is not seen: the glitch waits for a frame with it
    assert lost.pose is None and lost.t == 1.0
    glitched = s.capture(1.01, POSE)
    assert glitched.t == pytest.approx(2.51) and glitched.pose == (POSE[0] + 1.5, *POSE[1:])
    after = s.capture(1.02, POSE)
    assert after.t == 1.02 and after.pose == POSE


def test_a_new_measurement_restarts_once_dropouts_and_stalls_last_their_length():
    s = schedule({"at_s": 1.0, "kind": "mocap_new_measurement"}, {"at_s": 2.0, "kind": "pose_dropout", "value": 0.5},
                 {"at_s": 3.0, "kind": "latency_spike", "value": 0.4})
    assert [s.capture(t, POSE).new_measurement for t in (0.9, 1.0, 1.1)] == [False, True, False]
    assert [s.capture(t, POSE).pose for t in (1.99, 2.0, 2.49, 2.5)] == [POSE, None, None, POSE]
    assert [s.capture(t, POSE).extra_latency_s for t in (2.99, 3.0, 3.3)] == pytest.approx([0.0, 0.4, 0.1])
    assert s.capture(3.4, POSE).extra_latency_s == 0.0


def test_module_faults_and_bus_off_are_due_once_at_their_time():
    s = schedule({"at_s": 2.0, "kind": "bus_off", "value": 1.0}, {"at_s": 1.0, "kind": "leak", "node": 3},
                 {"at_s": 1.0, "kind": "angle_offset", "node": 5, "value": 0.2})
    assert s.due(0.98) == []
    assert [f.kind for f in s.due(1.0)] == [K.LEAK, K.ANGLE_OFFSET]
    assert s.due(1.5) == []
    assert [f.kind for f in s.due(2.5)] == [K.BUS_OFF] and s.due(9.0) == []


def test_can_bursts_lose_every_frame_and_random_loss_a_fifth():
    s = schedule({"at_s": 1.0, "kind": "can_burst", "value": 0.25}, {"at_s": 5.0, "kind": "can_random", "value": 10.0})
    assert [s.lose_frame(t) for t in (0.99, 1.0, 1.24, 1.25)] == [False, True, True, False]
    lost = [s.lose_frame(6.0) for _ in range(5000)]
    assert 0.17 < np.mean(lost) < 0.23 and not s.lose_frame(15.0)


# ----- the daemon's reaction: one check per kind, the same in lockstep and in run --with-sim -------

@dataclass(frozen=True)
class Rehearsed:
    """A run with one rehearsed fault, in lockstep or through ``run --with-sim``."""

    mission: Mission
    fault: SimFault
    log: log_reader.RunLog
    summary: dict
    exit_code: int  # the run's exit status (lockstep: the one demo would exit with)
    t_fault: float  # the run's time when the simulated robot applied the fault (lockstep: its at_s)
    # How far from its lockstep moment the run's clock may put a reaction (s), either way: 0 in lockstep. In
    # real time (REAL_TIME_SLACK_S) the truth marking the fault is stamped a hand-over after the capture it
    # follows, the last pose or status before the fault left up to a period before it, and a shared
    # machine's scheduler delays what the daemon reads.
    slack_s: float = 0.0

    @property
    def control(self):
        return self.mission.scenario.control

    @property
    def status_period(self) -> float:
        return 1.0 / self.mission.robot.can.status_rate_hz


def reaction(log):
    """The first /state message that ends the driving (stopping or aborted) before the mission's own end, or None."""
    return next((m for m in log.channel("/state") if m["state"] in ("stopping", "aborted")
                 and not StopReason(m.get("stop", StopReason.OPERATOR_STOP)).mission_end), None)


def estimate_errors_while_driving(log) -> np.ndarray:
    """|estimated CM - true CM| (m) at each estimate while the state is running: the true CM at the estimate's
    time, interpolated between /truth messages (lockstep logs both at the same ticks; run --with-sim logs the
    truth at each capture of the simulated robot, on the run's clock)."""
    states = log.channel("/state")
    t_run = next(m["t"] for m in states if m["state"] == "running")
    end = reaction(log)
    t_end = end["t"] if end is not None else math.inf
    truth = log.channel("/truth")
    t, x, y = (np.array([m[k] for m in truth]) for k in ("t", "cm_x", "cm_y"))
    cm = [m for m in log.channel("/cm") if t_run <= m["t"] < t_end and t[0] <= m["t"] <= t[-1]]
    assert cm
    at = np.array([m["t"] for m in cm])
    return np.hypot(np.array([m["x"] for m in cm]) - np.interp(at, t, x), np.array([m["y"] for m in cm]) - np.interp(at, t, y))


def assert_ends(r: Rehearsed, stop: StopReason | None) -> None:
    """The run ended on ``stop`` (None: its normal end, the path's end or its duration), in the state that
    goes with it, with the exit status of that stop."""
    reason = StopReason(r.summary["stop"]["reason"])
    if stop is None:
        assert reaction(r.log) is None, reaction(r.log)
        assert reason in (StopReason.PATH_END, StopReason.DURATION_REACHED), r.summary["stop"]
    else:
        assert reason == stop, r.summary["stop"]
    final = "aborted" if r.log.channel("/state")[-1]["state"] == "aborted" else "stopped"
    assert r.log.channel("/state")[-1]["state"] == r.summary["final_state"] == final
    assert r.exit_code == r.summary["outcome"]["exit_code"] == reason.exit_code


def assert_normal_end(r: Rehearsed) -> None:
    assert_ends(r, None)
    assert estimate_errors_while_driving(r.log).max() <= ESTIMATE_ERROR_M


def assert_named_fault(r: Rehearsed, fault_kinds, t_detectable: float, bound_s: float = DETECTION_S):
    """The driving ends within ``bound_s`` of ``t_detectable`` on a fault, one of ``fault_kinds`` (None: any
    fault kind but the pose timeout) logged on /faults; the estimate holds while it drives."""
    log = r.log
    end = reaction(log)
    assert end is not None and StopReason(end["stop"]).is_fault, end
    assert t_detectable - r.slack_s <= end["t"] <= t_detectable + bound_s + r.slack_s, (end, t_detectable)
    logged = {f["kind"] for f in log.channel("/faults") if t_detectable - TICK - r.slack_s <= f["t"] <= end["t"]}
    wanted = set(fault_kinds) if fault_kinds is not None else set(FaultKind) - {FaultKind.POSE_TIMEOUT, FaultKind.POSE_RECOVERED}
    assert logged & wanted, logged
    assert estimate_errors_while_driving(log).max() <= ESTIMATE_ERROR_M
    return end


def leak_aborts(r: Rehearsed) -> None:
    assert_ends(r, StopReason.MODULE_FAULT)
    end = assert_named_fault(r, {FaultKind.LEAK}, r.t_fault, 3 * r.status_period + TICK)
    assert end["state"] == "aborted"  # fault_response.leak: abort
    assert next(f for f in r.log.channel("/faults") if f["kind"] == FaultKind.LEAK)["node_id"] == r.fault.node


def over_temperature_stops(r: Rehearsed) -> None:
    assert_ends(r, StopReason.MODULE_FAULT)
    end = assert_named_fault(r, {FaultKind.OVER_TEMPERATURE}, r.t_fault, 3 * r.status_period + TICK)
    assert end["state"] == "stopping"


def silence_stops_after_the_module_timeout(r: Rehearsed) -> None:
    assert_ends(r, StopReason.MODULE_FAULT)
    c = r.control
    end = assert_named_fault(r, {FaultKind.MODULE_SILENT}, r.t_fault, c.module_timeout_s + 2 * r.status_period + TICK)
    assert end["t"] >= r.t_fault + c.module_timeout_s - TICK - r.slack_s and end["state"] == "stopping"
    assert named_modules(r, {FaultKind.MODULE_SILENT}, end) == {r.fault.node}  # that module alone


def named_modules(r: Rehearsed, kinds, end) -> set[int]:
    """The modules named by a fault of one of ``kinds`` on /faults up to the driving's ``end``."""
    return {f["node_id"] for f in r.log.channel("/faults") if f["kind"] in kinds and f["t"] <= end["t"]}


def a_stuck_joint_stops_within_the_window(r: Rehearsed) -> None:
    assert_ends(r, StopReason.MODULE_FAULT)
    end = assert_named_fault(r, {FaultKind.JOINT_STUCK}, r.t_fault,
                             r.control.stuck_joint.window_s + 2 * r.status_period + TICK)
    assert end["state"] == "stopping"


def an_angle_beyond_the_limit_is_a_module_fault(r: Rehearsed) -> None:
    """2.5 rad off: every reading lies beyond the 1.047 rad limit from the first status on."""
    assert_ends(r, StopReason.MODULE_FAULT)
    assert_named_fault(r, {FaultKind.JOINT_ANGLE_IMPLAUSIBLE}, r.t_fault)
    assert next(m for m in r.log.channel("/module_status") if m["t"] >= r.t_fault + TICK)


def a_frozen_stream_is_named_once_the_head_has_moved(r: Rehearsed) -> None:
    """Detectable once the true CM has left the frozen pose by more than the mocap could explain (0.1 m)."""
    assert_ends(r, StopReason.MOCAP_FAULT)
    truth = [m for m in r.log.channel("/truth") if m["t"] >= r.t_fault]
    x0, y0 = truth[0]["cm_x"], truth[0]["cm_y"]
    t_detectable = next(m["t"] for m in truth if math.hypot(m["cm_x"] - x0, m["cm_y"] - y0) > 0.1)
    assert_named_fault(r, {FaultKind.MOCAP_FROZEN}, r.t_fault, t_detectable - r.t_fault + DETECTION_S)


def a_flipped_heading_is_named(r: Rehearsed) -> None:
    assert_ends(r, StopReason.MOCAP_FAULT)
    assert_named_fault(r, {FaultKind.MOCAP_IMPLAUSIBLE}, r.t_fault)


def poses_keep_coming(r: Rehearsed) -> None:
    """No pose timeout from the fault on, and valid poses a second after it: the stream was not poisoned."""
    assert not [f for f in r.log.channel("/faults") if f["t"] >= r.t_fault and f["kind"] == FaultKind.POSE_TIMEOUT]
    assert any(m["t"] > r.t_fault + 1.0 and m["valid"] for m in r.log.channel("/pose"))


def a_glitch_is_refused_and_the_run_goes_on(r: Rehearsed) -> None:
    """One frame 1.5 m off in x and stamped 1.5 s ahead: refused (by the QTM driver, on its time stamp), the
    run goes on."""
    assert_normal_end(r)
    assert r.summary["mocap"]["implausible"] == 1, r.summary["mocap"]
    poses_keep_coming(r)


def a_new_measurement_is_rebaselined_and_the_run_goes_on(r: Rehearsed) -> None:
    """QTM's New mid-run: numbering and time stamps restart, the daemon re-baselines."""
    assert_normal_end(r)
    assert any(f["kind"] == FaultKind.POSE_REBASELINED and f["t"] >= r.t_fault for f in r.log.channel("/faults"))
    poses_keep_coming(r)


def a_short_dropout_holds_straight_and_goes_on(r: Rehearsed) -> None:
    c = r.control
    warn = next(f for f in r.log.channel("/faults") if f["kind"] == FaultKind.POSE_TIMEOUT)
    t_warn = r.t_fault + c.pose_timeout_s
    assert t_warn - TICK - r.slack_s <= warn["t"] <= t_warn + 2 * TICK + r.slack_s, warn
    assert any(f["kind"] == FaultKind.POSE_RECOVERED and f["t"] > r.t_fault + r.fault.value - r.slack_s
               for f in r.log.channel("/faults"))
    assert_normal_end(r)


def a_long_stall_stops_as_the_poses_are_lost(r: Rehearsed) -> None:
    assert_ends(r, StopReason.POSE_LOST)
    c = r.control
    end = assert_named_fault(r, {FaultKind.POSE_TIMEOUT}, r.t_fault, c.pose_lost_timeout_s + 2 * TICK)
    assert end["t"] >= r.t_fault + c.pose_lost_timeout_s - TICK - r.slack_s


def bus_off_is_named(r: Rehearsed) -> None:
    """Every controller on the in-process bus bus-off for 1 s: a named fault."""
    assert_ends(r, StopReason.MODULE_FAULT)
    assert_named_fault(r, {FaultKind.BUS_OFF}, r.t_fault)


def a_long_can_burst_stops_after_the_module_timeout(r: Rehearsed) -> None:
    assert_ends(r, StopReason.MODULE_FAULT)
    kinds = {FaultKind.MODULE_SILENT, FaultKind.REFERENCE_TIMEOUT}
    end = assert_named_fault(r, kinds, r.t_fault, r.control.module_timeout_s + 2 * r.status_period + TICK)
    # every frame lost at the robot's end of the bus: every module falls silent, not one
    assert named_modules(r, kinds, end) == {m.node_id for m in r.mission.robot.modules}


def status_frames_lost(log, t0: float, t1: float) -> int:
    """The modules' status frames lost between ``t0`` and ``t1``: the gaps in each module's status counter."""
    last, lost = {}, 0
    for m in log.channel("/module_status"):
        for node, sequence in zip(m["node_id"], m["sequence"], strict=True):
            if t0 <= m["t"] <= t1 and node in last:
                lost += (sequence - last[node] - 1) % 256
            last[node] = sequence
    return lost


def random_can_loss_goes_on(r: Rehearsed) -> None:
    assert_normal_end(r)
    faults = r.log.channel("/faults")
    assert not [f for f in faults if f["t"] >= r.t_fault and f["kind"] == FaultKind.MODULE_SILENT]
    assert status_frames_lost(r.log, r.t_fault, r.t_fault + r.fault.value) > 0


@dataclass(frozen=True)
class Rehearsal:
    """One kind's ``sim.faults`` entry (without its time) and the check of docs/safety.md's reaction to it."""

    fault: dict
    check: Callable[[Rehearsed], None]
    with_sim_duration_s: float  # the run --with-sim rehearsal's duration_s: its normal end, or a fault's bound
    # its fault's time there, on the simulated robot's clock: early, the daemon running (its run's log began at
    # the robot's 0.02-0.05 s in the runs measured), the gait in its start ramp (2 s) where that does not matter
    with_sim_at_s: float = 1.0


REHEARSALS = {
    K.LEAK: Rehearsal({"node": 5}, leak_aborts, 4.0),
    K.OVER_TEMPERATURE: Rehearsal({"node": 6}, over_temperature_stops, 4.0),
    K.SILENT: Rehearsal({"node": 8}, silence_stops_after_the_module_timeout, 4.0),
    K.STUCK: Rehearsal({"node": 3}, a_stuck_joint_stops_within_the_window, 5.0),
    K.ANGLE_OFFSET: Rehearsal({"node": 3, "value": 2.5}, an_angle_beyond_the_limit_is_a_module_fault, 4.0),
    # frozen once the gait runs at full amplitude (FrozenWatch judges only then): in the start ramp the freeze
    # would be judged from the ramp's end, the estimate drifting from the frozen pose meanwhile
    K.MOCAP_FROZEN: Rehearsal({}, a_frozen_stream_is_named_once_the_head_has_moved, 7.0, with_sim_at_s=3.0),
    K.MOCAP_YAW_FLIP: Rehearsal({}, a_flipped_heading_is_named, 4.0),
    K.MOCAP_GLITCH: Rehearsal({"value": 1.5}, a_glitch_is_refused_and_the_run_goes_on, 2.5),
    K.MOCAP_NEW_MEASUREMENT: Rehearsal({}, a_new_measurement_is_rebaselined_and_the_run_goes_on, 2.5),
    K.POSE_DROPOUT: Rehearsal({"value": 1.0}, a_short_dropout_holds_straight_and_goes_on, 3.0),
    K.LATENCY_SPIKE: Rehearsal({"value": 4.0}, a_long_stall_stops_as_the_poses_are_lost, 5.5),
    K.BUS_OFF: Rehearsal({"value": 1.0}, bus_off_is_named, 4.0),
    K.CAN_BURST: Rehearsal({"value": 0.6}, a_long_can_burst_stops_after_the_module_timeout, 4.0),
    K.CAN_RANDOM: Rehearsal({"value": 1.5}, random_can_loss_goes_on, 3.0),
}


def test_every_kind_has_its_rehearsal():
    assert set(REHEARSALS) == set(K)


# ----- in lockstep ------------------------------------------------------------------------------

def rehearse(tmp_path, kind: K, duration_s: float = DURATION_S, **fault) -> Rehearsed:
    """fig7 cut to ``duration_s`` with ``kind`` (REHEARSALS' entry, updated by ``fault``) at AT_S, in lockstep."""
    entry = SimFault(at_s=AT_S, kind=kind, **{**REHEARSALS[kind].fault, **fault})
    m = load_mission(CONFIG_DIR / "scenarios" / "fig7.yaml")
    mission = with_faults(m.with_scenario(m.scenario.model_copy(update={"duration_s": duration_s})), entry)
    result = asyncio.run(field_run(mission, tmp_path, figures=False))  # no check looks at a figure
    return Rehearsed(mission, entry, log_reader.load(result.run_dir), result.summary,
                     result.summary["outcome"]["exit_code"], AT_S)


def test_leak(tmp_path):
    REHEARSALS[K.LEAK].check(rehearse(tmp_path, K.LEAK))


def test_over_temperature(tmp_path):
    REHEARSALS[K.OVER_TEMPERATURE].check(rehearse(tmp_path, K.OVER_TEMPERATURE))


def test_silent(tmp_path):
    REHEARSALS[K.SILENT].check(rehearse(tmp_path, K.SILENT))


def test_stuck(tmp_path):
    REHEARSALS[K.STUCK].check(rehearse(tmp_path, K.STUCK))


def test_angle_offset_beyond_the_limit(tmp_path):
    REHEARSALS[K.ANGLE_OFFSET].check(rehearse(tmp_path, K.ANGLE_OFFSET))


def test_mocap_frozen(tmp_path):
    REHEARSALS[K.MOCAP_FROZEN].check(rehearse(tmp_path, K.MOCAP_FROZEN))


def test_mocap_yaw_flip(tmp_path):
    REHEARSALS[K.MOCAP_YAW_FLIP].check(rehearse(tmp_path, K.MOCAP_YAW_FLIP))


def test_mocap_glitch(tmp_path):
    REHEARSALS[K.MOCAP_GLITCH].check(rehearse(tmp_path, K.MOCAP_GLITCH))


def test_mocap_new_measurement(tmp_path):
    REHEARSALS[K.MOCAP_NEW_MEASUREMENT].check(rehearse(tmp_path, K.MOCAP_NEW_MEASUREMENT))


def test_pose_dropout_shorter_than_the_stop_timeout_holds_straight_and_goes_on(tmp_path):
    REHEARSALS[K.POSE_DROPOUT].check(rehearse(tmp_path, K.POSE_DROPOUT))


def test_latency_spike_longer_than_the_stop_timeout_stops(tmp_path):
    REHEARSALS[K.LATENCY_SPIKE].check(rehearse(tmp_path, K.LATENCY_SPIKE))


def test_bus_off(tmp_path):
    REHEARSALS[K.BUS_OFF].check(rehearse(tmp_path, K.BUS_OFF))


def test_can_burst_longer_than_the_module_timeout_stops(tmp_path):
    r = rehearse(tmp_path, K.CAN_BURST)
    REHEARSALS[K.CAN_BURST].check(r)
    assert r.summary["can_frames_lost"]["tx"] > 0 and r.summary["can_frames_lost"]["rx"] > 0


def test_can_random_loss_goes_on(tmp_path):
    r = rehearse(tmp_path, K.CAN_RANDOM, value=5.0)
    REHEARSALS[K.CAN_RANDOM].check(r)
    assert r.summary["can_frames_lost"]["rx"] > 0


# ----- the same list in real time: run --with-sim ------------------------------------------------
# Each kind once, in a short fig7 (the fault early, an orderly stop of STOP_RAMP_S), checked as in lockstep
# (REHEARSALS). The runs follow each other: the next one starts as the last one's driving has ended (its
# reaction or its normal end logged), so that its start-up (the interpreter, the imports) overlaps the last
# one's stop ramp and end (the summary, the figures), and no two runs drive at once.

STOP_RAMP_S = 0.3
REAL_TIME_SLACK_S = 0.1  # Rehearsed.slack_s in real time: 5 ticks
# One worker runs them (the module's fixture once), in turn; they share no port or file with other tests.
REHEARSALS_IN_REAL_TIME = pytest.mark.xdist_group("sim-fault-rehearsals")
# the daemon's log lines as its driving ends: a stop begins, or the run aborts (mamba_hil.run_log.run_events)
DRIVING_ENDED = ("state running -> ", "run ended: ")
RUN_TIMEOUT_S = 120.0


@dataclass
class _Launched:
    kind: K
    scenario: Path
    runs: Path
    proc: subprocess.Popen
    driving_ended: threading.Event
    err: list[str]
    reader: threading.Thread | None = None


def _launch(folder: Path, kind: K) -> _Launched:
    rehearsal = REHEARSALS[kind]
    folder.mkdir(parents=True)
    # free ports, no QTM discovery: nobody else's zenoh or discovery port is needed (a lab PC may run zenohd)
    scenario = private_scenario(folder, duration_s=rehearsal.with_sim_duration_s, control={"stop_ramp_s": STOP_RAMP_S},
                                sim={"faults": [{"at_s": rehearsal.with_sim_at_s, "kind": kind.value, **rehearsal.fault}]})
    runs = folder / "runs"
    proc = cli("run", "--with-sim", "--config", str(scenario), "--runs-dir", str(runs), "--qtm-port", str(free_port()),
               "--no-figures", stdout=subprocess.DEVNULL)  # its outcome line; the service log (stderr) is read as it comes
    launched = _Launched(kind, scenario, runs, proc, threading.Event(), [])

    def read_stderr() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            launched.err.append(line)
            if any(marker in line for marker in DRIVING_ENDED):
                launched.driving_ended.set()
        launched.driving_ended.set()

    launched.reader = threading.Thread(target=read_stderr, daemon=True)
    launched.reader.start()
    return launched


def _collect(run: _Launched) -> Rehearsed:
    run.proc.wait(timeout=RUN_TIMEOUT_S)
    if run.reader is not None:
        run.reader.join(10)  # stderr read to its end
    err = "".join(run.err)[-3000:]
    run_dirs = list(run.runs.iterdir()) if run.runs.is_dir() else []
    assert len(run_dirs) == 1, (f"{run.kind}: exit {run.proc.returncode}, run folders {run_dirs}", err)
    (run_dir,) = run_dirs
    log = log_reader.load(run_dir)
    assert log.complete, err
    assert not list(run_dir.glob("*.png")), err  # --no-figures
    summary = json.loads((run_dir / "summary.json").read_text())
    mission = load_mission(run.scenario)
    (fault,) = mission.scenario.sim.faults
    # the fault's moment on the run's clock: the simulated robot's clock started a little before the run's
    truth = log.channel("/truth")
    assert truth and truth[0]["sim_t"] < fault.at_s, (f"{run.kind}: the run's log begins at the simulated robot's "
                                                      f"{truth[0]['sim_t'] if truth else None} s, its fault was due "
                                                      f"at {fault.at_s} s", err)
    t_fault = next(m["t"] for m in truth if m["sim_t"] >= fault.at_s - 1e-9)
    return Rehearsed(mission, fault, log, summary, run.proc.returncode, t_fault, REAL_TIME_SLACK_S)


@pytest.fixture(scope="module")
def with_sim_rehearsals(request, tmp_path_factory) -> dict[K, Rehearsed | Exception]:
    """The run --with-sim rehearsal of each kind the session runs, one after the other (see above)."""
    kinds = [item.callspec.params["kind"] for item in request.session.items
             if getattr(item, "originalname", None) == "test_each_kind_in_run_with_sim_ends_as_in_lockstep"]
    root = tmp_path_factory.mktemp("with_sim")
    launched: list[_Launched] = []
    try:
        for kind in kinds:
            launched.append(_launch(root / kind.value, kind))
            launched[-1].driving_ended.wait(RUN_TIMEOUT_S)
        results: dict[K, Rehearsed | Exception] = {}
        for run in launched:
            try:
                results[run.kind] = _collect(run)
            except Exception as exc:  # noqa: BLE001 - that kind's test fails with it
                results[run.kind] = exc
        return results
    finally:
        for run in launched:
            if run.proc.poll() is None:
                run.proc.kill()
                run.proc.wait()


@REHEARSALS_IN_REAL_TIME
@pytest.mark.parametrize("kind", list(K), ids=str)
def test_each_kind_in_run_with_sim_ends_as_in_lockstep(kind, with_sim_rehearsals):
    """The same list in real time, beside the daemon in one process: each kind ends as documented."""
    rehearsed = with_sim_rehearsals[kind]
    if isinstance(rehearsed, Exception):
        raise rehearsed
    REHEARSALS[kind].check(rehearsed)


def test_sim_on_a_bus_that_cannot_go_bus_off_refuses_at_start_in_one_line(tmp_path, capsys):
    from mamba_hil.cli import main

    data = yaml.safe_load((CONFIG_DIR / "scenarios" / "fig7.yaml").read_text())
    data["robot"] = str(CONFIG_DIR / "robot" / "mamba.yaml")
    data.setdefault("sim", {})["faults"] = [{"at_s": 1.0, "kind": "bus_off", "value": 1.0}]
    scenario = tmp_path / "bus_off.yaml"
    scenario.write_text(yaml.safe_dump(data))
    assert main(["sim", "--config", str(scenario), "--can-interface", "virtual", "--qtm-port", str(free_port()),
                 "--duration-s", "1"]) == ExitCode.USAGE
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "bus_off" in err and str(scenario) in err and "Traceback" not in err, err
