"""Issue 23, sections 1, 2 and the time gap of 5, on the control loop without wires: poses judged on the
daemon's clock and by what the robot can do, joint angles judged, references after a gap in the loop."""

from __future__ import annotations

import math

import numpy as np
import pytest

import test_control_loop
from mamba_core.body_geometry import estimate_links
from mamba_core.config import CONFIG_DIR, load_mission
from mamba_hil.control_loop import ControlLoop, ModuleHealth
from mamba_hil.lifecycle import State
from mamba_hil.pose_judge import HEADING_FLOOR_RAD, POSITION_FLOOR_M, PoseJudge
from mamba_vocabulary import FaultKind, StopReason
from mamba_vocabulary.samples import PoseSample

DT = 0.02  # 50 Hz ticks
POSE_EVERY = 5  # 10 Hz poses
SPEED = 0.15  # m/s along +x


class ListSink(test_control_loop.ListSink):
    def faults(self, kind):
        return [m for m in self.of("/faults") if m["kind"] == kind]


@pytest.fixture(scope="module")
def mission():
    return load_mission(CONFIG_DIR / "scenarios" / "fig7.yaml")


class Run:
    """The loop with a robot swimming along +x at SPEED, its head swaying (a swimming head is never still),
    poses at 10 Hz on a mocap clock ``offset`` s from the daemon's; its joints follow the references a tick late."""

    def __init__(self, mission, sink=None):
        self.sink = sink or ListSink()
        self.loop = ControlLoop(mission, self.sink)
        self.t = 0.0
        self.k = 0
        self.frame0 = 1000
        self.offset = 100.0  # QTM's clock is not the daemon's
        self.refs = np.zeros(self.loop.n_joints)
        self.angles = None  # measured angles: None = the references, else a function of (refs, t)

    def pose(self, t: float) -> PoseSample:
        return PoseSample(t + self.offset, self.frame0 + self.k, SPEED * t, 0.02 * math.sin(1.2 * t), 0.1,
                          0.3 * math.sin(1.2 * t))

    def step(self, pose: PoseSample | None | bool = True) -> None:
        if pose is True and self.k % POSE_EVERY == 0:
            pose = self.pose(self.t)
        if isinstance(pose, PoseSample):
            self.loop.on_pose(pose, self.t)
        measured = self.refs if self.angles is None else self.angles(self.refs, self.t)
        self.refs = self.loop.tick(self.t, ModuleHealth(np.asarray(measured, dtype=float))).horizontal
        self.t += DT
        self.k += 1

    def run(self, seconds: float, poses=True) -> None:
        for _ in range(int(round(seconds / DT))):
            if self.loop.lifecycle.finished:
                return
            self.step(poses)

    def swimming(self) -> "Run":
        self.run(3.0)  # past the 2 s start ramp: full gait
        assert self.loop.state == State.RUNNING
        return self


# ----- poses ------------------------------------------------------------------------------------

@pytest.mark.parametrize("dt_s, dx_m", [(1000.0, 500.0), (1.5, 2.9), (1000.0, 0.0), (1.5, 0.0)])
def test_a_glitched_frame_is_refused_and_the_run_goes_on(mission, dt_s, dx_m):
    """One frame stamped dt_s ahead with y + dx_m: refused, and the genuine frames after it are not."""
    r = Run(mission).swimming()
    rejected, updates = r.loop.stats.poses_rejected, r.loop.stats.guidance_updates
    while r.k % POSE_EVERY:
        r.step()
    genuine = r.pose(r.t)
    glitch = PoseSample(genuine.t + dt_s, genuine.frame, genuine.x, genuine.y + dx_m, genuine.z, genuine.heading)
    r.step(glitch)
    assert r.loop.stats.poses_rejected == rejected + 1
    r.run(5.0)
    assert r.loop.state == State.RUNNING, r.loop.stop_reason
    assert r.loop.stats.poses_rejected == rejected + 1  # nothing after it refused: not poisoned
    assert r.loop.stats.guidance_updates == updates + 50  # 5 s of genuine poses at 10 Hz
    assert abs(r.loop.last_step.cross_track) < 0.5
    assert len(r.sink.faults(FaultKind.POSE_REFUSED)) == 1


def _judge_after_one_pose(mission, gap_s: float) -> PoseJudge:
    judge = PoseJudge(mission.robot.motion)
    assert judge.judge(PoseSample(10.0, 1, 0.0, 0.0, 0.0, 0.0), 50.0).accepted
    return judge


@pytest.mark.parametrize("gap_s", [0.1, 1.0, 3.0])
def test_the_pose_speed_bound_is_what_the_robot_can_do(mission, gap_s):
    """A jump 5 % beyond max_speed * dt (+ the noise floor) is refused, 5 % within it accepted; on both
    clocks (the mocap's and the daemon's), and the Mamba's bound is no looser than 1 m/s (its head: 0.3 m/s)."""
    v = mission.robot.motion.max_speed_m_s
    assert v <= 1.0
    bound = v * gap_s + POSITION_FLOOR_M
    for factor, accepted in ((1.05, False), (0.95, True)):
        judge = _judge_after_one_pose(mission, gap_s)
        verdict = judge.judge(PoseSample(10.0 + gap_s, 2, factor * bound, 0.0, 0.0, 0.0), 50.0 + gap_s)
        assert verdict.accepted == accepted, verdict
    # the daemon's receive time is the stricter clock: the same pose stamped 1000 s later is still refused
    judge = _judge_after_one_pose(mission, gap_s)
    assert not judge.judge(PoseSample(1010.0, 2, 1.05 * bound, 0.0, 0.0, 0.0), 50.0 + gap_s).accepted


@pytest.mark.parametrize("gap_s", [1.0, 2.0])
def test_the_running_loop_refuses_a_pose_beyond_the_speed_bound(mission, gap_s):
    """The same bound in the running loop, after gap_s without poses: a jump 5 % beyond max_speed * gap_s
    (+ floor) never reaches the guidance (the old 2 m/s and 0.5 m floor let it through), 5 % within does."""
    bound = mission.robot.motion.max_speed_m_s * gap_s + POSITION_FLOOR_M
    for factor, accepted in ((1.05, False), (0.95, True)):
        r = Run(mission).swimming()
        while r.k % POSE_EVERY:
            r.step()
        last = r.pose(r.t - POSE_EVERY * DT)
        r.run(gap_s - POSE_EVERY * DT, poses=False)
        updates = r.loop.stats.guidance_updates
        p = r.pose(r.t)
        r.step(PoseSample(p.t, p.frame, last.x + factor * bound, last.y, p.z, last.heading))
        assert (r.loop.stats.guidance_updates == updates + 1) == accepted


@pytest.mark.parametrize("gap_s", [0.1, 0.4])
def test_the_yaw_rate_bound_is_what_the_robot_can_do(mission, gap_s):
    w = mission.robot.motion.max_yaw_rate_rad_s
    assert w <= math.radians(180.0)
    bound = w * gap_s + HEADING_FLOOR_RAD
    for factor, accepted in ((1.05, False), (0.95, True)):
        judge = _judge_after_one_pose(mission, gap_s)
        assert judge.judge(PoseSample(10.0 + gap_s, 2, 0.0, 0.0, 0.0, factor * bound), 50.0 + gap_s).accepted == accepted


def test_the_innovation_gate_refuses_what_the_speed_bound_lets_through(mission):
    """Straight along +x at 0.15 m/s, then 0.12 m sideways in 0.1 s (1.2 m/s, within no gate of a robot that
    can accelerate at max_acceleration): refused though within the speed bound's 0.1 m + floor."""
    judge = PoseJudge(mission.robot.motion)
    for k in range(5):
        assert judge.judge(PoseSample(0.1 * k, k, 0.015 * k, 0.0, 0.0, 0.0), 0.1 * k).accepted
    sideways = PoseSample(0.5, 5, 0.075, 0.12, 0.0, 0.0)
    assert math.hypot(0.075 - 0.06, 0.12) < mission.robot.motion.max_speed_m_s * 0.1 + POSITION_FLOOR_M
    verdict = judge.judge(sideways, 0.5)
    assert not verdict.accepted and "predicted" in verdict.reason
    assert judge.judge(PoseSample(0.6, 6, 0.09, 0.0, 0.0, 0.0), 0.6).accepted  # the track goes on


def test_a_frozen_stream_is_a_mocap_fault(mission):
    """The last pose repeated with new frame numbers while the gait runs: mocap_frozen within 2 s."""
    r = Run(mission).swimming()
    frozen_at = r.t
    still = r.pose(r.t)
    while not r.loop.lifecycle.finished and r.t < frozen_at + 5.0:
        pose = PoseSample(still.t + r.t - frozen_at, r.frame0 + r.k, still.x, still.y, still.z, still.heading)
        r.step(pose if r.k % POSE_EVERY == 0 else None)
        if r.loop.state != State.RUNNING:
            break
    assert r.loop.stop is not None and r.loop.stop.reason == StopReason.MOCAP_FAULT, r.loop.stop_reason
    (fault,) = r.sink.faults(FaultKind.MOCAP_FROZEN)
    assert fault["t"] - frozen_at <= 2.0 and fault["severity"] == "stop"


def test_a_flipped_heading_is_a_mocap_fault_and_never_steers(mission):
    """The heading reported 180 deg off from one frame on: refused, mocap_implausible within 2 s."""
    r = Run(mission).swimming()
    flipped_at = r.t
    headings = []
    while r.loop.state == State.RUNNING and r.t < flipped_at + 5.0:
        if r.k % POSE_EVERY == 0:
            p = r.pose(r.t)
            r.step(PoseSample(p.t, p.frame, p.x, p.y, p.z, p.heading + math.pi))
            if r.loop.last_step is not None:
                headings.append(r.loop.last_step.heading)
        else:
            r.step(None)
    assert r.loop.stop is not None and r.loop.stop.reason == StopReason.MOCAP_FAULT, r.loop.stop_reason
    (fault,) = r.sink.faults(FaultKind.MOCAP_IMPLAUSIBLE)
    assert fault["t"] - flipped_at <= 2.0
    assert max(abs(h) for h in headings) < 0.5  # the guidance only saw true headings


def test_a_new_measurement_rebaselines_without_a_stop(mission):
    """Frame numbers and timestamps restart (QTM's New, a capture start): a few poses refused, then the
    run goes on on the new clock, without a pose timeout."""
    r = Run(mission).swimming()
    r.run(0.5)
    r.frame0, r.offset = 1 - r.k, -r.t  # frame 1 at mocap time 0 now
    restarted_at = r.t
    r.run(10.0)
    assert r.loop.state == State.RUNNING, r.loop.stop_reason
    (rebased,) = r.sink.faults(FaultKind.POSE_REBASELINED)
    assert rebased["t"] - restarted_at <= 0.3
    assert not r.sink.faults(FaultKind.POSE_TIMEOUT)


def test_a_spoofed_restart_far_away_is_not_a_new_measurement(mission):
    """Poses on a restarted clock at a place the robot cannot have reached never become the baseline."""
    r = Run(mission).swimming()
    updates = r.loop.stats.guidance_updates
    for k in range(50):
        r.step(PoseSample(0.02 * k, 1 + k, 20.0, 5.0, 0.1, 0.0) if r.k % POSE_EVERY == 0 else None)
    assert r.loop.stats.guidance_updates == updates
    assert r.loop.stop is not None and r.loop.stop.reason == StopReason.MOCAP_FAULT, r.loop.stop_reason


# ----- joint angles -----------------------------------------------------------------------------

def test_an_angle_beyond_the_limit_is_a_fault_and_never_feeds_the_estimate(mission):
    """Module 9 (joint 5) reports its angle 1.2 rad off: beyond 60 deg + margin at once; the CM estimate
    keeps the reference in its place."""
    sink = ListSink()
    r = Run(mission, sink).swimming()
    bad = 4
    r.angles = lambda refs, t: np.where(np.arange(len(refs)) == bad, refs - 1.2 - 0.6, refs)
    at = r.t
    r.run(1.0)
    assert r.loop.stop is not None and r.loop.stop.reason == StopReason.MODULE_FAULT, r.loop.stop_reason
    (fault,) = sink.faults(FaultKind.JOINT_ANGLE_IMPLAUSIBLE)
    assert fault["node_id"] == mission.robot.horizontal_modules()[bad].node_id
    assert fault["t"] - at <= 2 * DT and fault["severity"] == mission.scenario.control.fault_response.joint_angle_implausible
    for cm in (m for m in sink.of("/cm") if m["t"] > at):
        assert abs(cm["joint_angles"][bad]) <= mission.robot.joints.limit_rad


def test_a_persistent_gap_to_the_reference_is_a_fault(mission):
    """An angle offset within the limits (0.7 rad: the module reports a wrong zero) beyond what the servo can
    hold (torque_limit / kp = 0.625 rad): joint_tracking_error within the stuck-joint window; meanwhile the
    estimate may have believed it, never after."""
    sink = ListSink()
    r = Run(mission, sink).swimming()
    bad = 2
    r.angles = lambda refs, t: np.where(np.arange(len(refs)) == bad, np.clip(refs + 0.7, -1.2, 1.2), refs)
    at = r.t
    r.run(4.0)
    assert r.loop.stop is not None and r.loop.stop.reason == StopReason.MODULE_FAULT, r.loop.stop_reason
    (fault,) = sink.faults(FaultKind.JOINT_TRACKING_ERROR)
    assert fault["node_id"] == mission.robot.horizontal_modules()[bad].node_id
    assert fault["t"] - at <= mission.scenario.control.stuck_joint.window_s + 2 * DT
    refs_after = [m["joint_angles"][bad] for m in sink.of("/cm") if m["t"] > fault["t"]]
    assert refs_after and all(abs(a) < 0.7 for a in refs_after)


def test_a_servo_lag_is_no_tracking_error(mission):
    """A healthy servo that follows the references 0.3 s late and at 80 % never raises a joint fault."""
    sink = ListSink()
    r = Run(mission, sink)
    history = []

    def lagging(refs, t):
        history.append(np.array(refs))
        return 0.8 * history[max(0, len(history) - 1 - 15)]

    r.angles = lagging
    r.run(20.0)
    assert r.loop.state == State.RUNNING, r.loop.stop_reason
    assert not sink.faults(FaultKind.JOINT_TRACKING_ERROR) and not sink.faults(FaultKind.JOINT_ANGLE_IMPLAUSIBLE)


def test_the_estimate_uses_believed_angles_only(mission):
    loop = ControlLoop(mission)
    angles = np.full(loop.n_joints, 0.1)
    angles[3] = -1.78
    loop.tick(0.0, ModuleHealth(angles))
    loop.on_pose(PoseSample(0.0, 1, 1.0, 2.0, 0.1, 0.3), 0.0)
    r = mission.robot
    used = loop._joint_angles
    assert used[3] == 0.0 and np.all(used[np.arange(loop.n_joints) != 3] == 0.1)
    expected = estimate_links(np.array([1.0, 2.0]), 0.3, used, r.links.length_m, r.head_marker.offset_m).cm
    wrong = estimate_links(np.array([1.0, 2.0]), 0.3, angles, r.links.length_m, r.head_marker.offset_m).cm
    assert np.linalg.norm(expected - wrong) > 0.05


# ----- a gap in the loop ------------------------------------------------------------------------

@pytest.mark.parametrize("gap_s", [0.3, 6.0])
def test_after_a_gap_the_references_resume_within_the_slew_limit(mission, gap_s):
    """The process stopped for gap_s (SIGSTOP): after 6 s the modules' watchdog has put them at zero
    (module_watchdog.then), after 0.3 s they hold the last references. Every reference after the gap is
    within one period's worth of the slew limit of what the module holds."""
    assert mission.robot.module_watchdog.then == "zero"
    r = Run(mission).swimming()
    period = 1.0 / mission.scenario.control.rate_hz
    step = mission.robot.joints.max_rate_rad_s * period
    held = r.refs if gap_s < 0.7 else np.zeros(r.loop.n_joints)
    # the phase of the gait after the gap: far from the references before it
    r.t += gap_s
    r.k += int(round(gap_s / DT))
    previous = held
    for _ in range(20):
        r.step()
        assert np.max(np.abs(r.refs - previous)) <= step + 1e-12
        previous = r.refs
    assert np.max(np.abs(r.refs - held)) > 2 * step  # the slew limit was what held them

