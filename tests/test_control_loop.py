"""The daemon's control logic without wires: lifecycle, watchdogs, fault responses, reference safety."""

import math

import numpy as np
import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st

from mamba_core.config import CONFIG_DIR, load_mission
from mamba_hil.control_loop import ControlLoop, ModuleHealth
from mamba_hil.gait import lateral_undulation
from mamba_hil.lifecycle import State
from mamba_vocabulary.samples import PoseSample

DT = 0.02  # 50 Hz ticks
POSE_EVERY = 5  # 10 Hz poses


class ListSink:
    def __init__(self):
        self.messages = []

    def write(self, channel, message, t):
        self.messages.append((channel, message))

    def of(self, channel):
        return [m for c, m in self.messages if c == channel]


@pytest.fixture(scope="module")
def mission():
    return load_mission(CONFIG_DIR / "scenarios" / "fig7.yaml")


def healthy(n=9, silent=(), faults=None):
    return ModuleHealth(np.zeros(n), tuple(silent), faults or {})


def drive(loop, seconds, t0=0.0, pose=True, health=None, speed=0.15, frame0=0, heading=0.0):
    """Tick the loop for ``seconds``; a robot moving along +x, pointing at ``heading``, sends poses at
    10 Hz while ``pose``.

    Without ``health`` the modules are healthy and their joints follow the references one tick late.
    """
    refs = []
    n = int(round(seconds / DT))
    for k in range(n):
        now = t0 + k * DT
        if pose and k % POSE_EVERY == 0:
            loop.on_pose(PoseSample(now, frame0 + k, speed * now, 0.0, 0.1, heading), now)
        following = ModuleHealth(refs[-1] if refs else np.zeros(loop.n_joints))
        refs.append(loop.tick(now, health or following).horizontal)
    return np.array(refs), t0 + n * DT


def started(mission, sink=None):
    loop = ControlLoop(mission, sink)
    refs, t = drive(loop, 1.0)
    assert loop.state == State.RUNNING
    return loop, t


def test_lifecycle_runs_through_every_state_to_an_orderly_stop(mission):
    sink = ListSink()
    loop = ControlLoop(mission.with_scenario(mission.scenario.model_copy(update={"duration_s": 10.0})), sink)
    refs, t = drive(loop, 20.0)
    states = [m["state"] for m in sink.of("/state")]
    assert states == ["wait", "armed", "running", "stopping", "stopped"]
    assert loop.stop_reason == "duration reached"
    limit = mission.robot.joints.max_rate_rad_s * DT + 1e-12
    assert np.max(np.abs(np.diff(refs, axis=0))) <= limit  # nothing jumps, start or stop
    np.testing.assert_allclose(refs[-1], 0.0, atol=1e-12)  # a straight, still robot


def run_start(sink) -> float:
    return next(m["t"] for m in sink.of("/state") if m["state"] == "running")


def test_no_valid_pose_holds_straight_then_stops(mission):
    """A turn in force when the poses stop: kept until ``pose_timeout_s``, then slewed out; once the slew
    has settled the references are the straight gait itself, not a fraction of the turn."""
    sink = ListSink()
    loop, t = started(mission, sink)
    # The head points 0.6 rad off the path: the heading controller commands a hard turn.
    _, t = drive(loop, 8.0, t0=t, frame0=1000, heading=-0.6)
    phi0 = loop.last_step.phi0
    assert abs(phi0) > 0.1
    last_pose = t - POSE_EVERY * DT  # drive() sends its last pose POSE_EVERY ticks before its end
    refs, t_end = drive(loop, 1.0, t0=t, pose=False)
    now = t + DT * np.arange(len(refs))
    g = mission.scenario.gait
    straight = np.array([lateral_undulation(s - run_start(sink), g.alpha_rad, g.omega_rad_s, g.delta_rad, 0.0, 9)
                         for s in now])
    c = mission.scenario.control
    holding = now - last_pose <= c.pose_timeout_s
    slew_s = abs(phi0) / mission.robot.joints.max_rate_rad_s
    settled = now - last_pose > c.pose_timeout_s + slew_s + DT
    assert holding.sum() >= 10 and settled.sum() >= 10
    np.testing.assert_allclose(refs[holding], straight[holding] + phi0, rtol=0, atol=1e-9)  # the turn, until the timeout
    np.testing.assert_allclose(refs[settled], straight[settled], rtol=0, atol=1e-9)  # then phi0 = 0 exactly
    timeouts = [f for f in sink.of("/faults") if f["kind"] == "pose_timeout"]
    assert len(timeouts) == 1 and timeouts[0]["t"] == pytest.approx(now[~holding][0])
    assert loop.state == State.RUNNING
    drive(loop, 3.0, t0=t_end, pose=False)
    assert loop.state in (State.STOPPING, State.STOPPED)
    assert "pose lost" in loop.stop_reason


def test_silent_module_stops_in_order(mission):
    loop, t = started(mission)
    drive(loop, 0.5, t0=t, health=healthy(silent=(5,)), frame0=500)
    assert loop.state == State.STOPPING
    assert loop.stop_reason == "module 5: module silent"


def test_leak_aborts_to_zero_at_once(mission):
    sink = ListSink()
    loop, t = started(mission, sink)
    drive(loop, 5.0, t0=t, frame0=300)
    refs, _ = drive(loop, 0.1, t0=t + 5.0, health=healthy(faults={3: frozenset({"leak"})}), frame0=900)
    assert loop.state == State.ABORTED
    np.testing.assert_array_equal(refs[0], 0.0)
    leak = [f for f in sink.of("/faults") if f["kind"] == "leak"]
    assert leak and leak[0]["node_id"] == 3 and leak[0]["severity"] == "abort"


def test_over_temperature_is_an_orderly_stop_by_default(mission):
    loop, t = started(mission)
    drive(loop, 0.1, t0=t, health=healthy(faults={7: frozenset({"over_temperature"})}), frame0=100)
    assert loop.state == State.STOPPING


def test_commands_in_the_wrong_state_are_refused(mission):
    sink = ListSink()
    control = mission.scenario.control.model_copy(update={"auto_start": False})
    loop = ControlLoop(mission.with_scenario(mission.scenario.model_copy(update={"control": control})), sink)
    loop.tick(0.0, healthy(silent=(1,)))
    assert loop.state == State.WAIT
    assert not loop.command("start", 0.0)  # start before armed
    drive(loop, 1.0, t0=0.02)
    assert loop.state == State.ARMED
    assert loop.command("start", 1.1)
    assert not loop.command("arm", 1.2)  # arm while running
    assert loop.command("stop", 1.3)
    assert loop.state == State.STOPPING
    assert not loop.command("start", 1.4)
    refused = [f for f in sink.of("/faults") if f["kind"] == "command_refused"]
    assert len(refused) == 3 and loop.stats.commands_refused == 3


def test_rearm_after_a_stop(mission):
    loop, t = started(mission)
    loop.command("abort", t)
    assert loop.state == State.ABORTED
    assert loop.command("arm", t + 0.1)
    drive(loop, 1.0, t0=t + 0.2, frame0=10_000)
    assert loop.state == State.RUNNING


def test_bad_poses_never_reach_the_guidance(mission):
    loop, t = started(mission)
    before = loop.stats.guidance_updates
    nan = math.nan
    bad = [
        PoseSample.invalid(t, 20_000),
        PoseSample(t + 0.1, 20_001, nan, 0.0, 0.0, 0.0),
        PoseSample(t + 0.2, 20_002, 0.0, 0.0, 0.0, math.inf),
        PoseSample(t - 5.0, 20_003, 0.15 * t, 0.0, 0.0, 0.0),  # time going backwards
        PoseSample(t + 0.3, 3, 0.15 * t, 0.0, 0.0, 0.0),  # frame number going backwards
        PoseSample(t + 0.4, 20_004, 50.0, 40.0, 0.0, 0.0),  # teleport
    ]
    for s in bad:
        assert loop.on_pose(s, t) is None
    assert loop.stats.guidance_updates == before
    assert loop.stats.poses_rejected == len(bad)


@pytest.fixture(scope="module")
def clamping_mission(mission):
    """fig7 with a gait that asks for more than the joints may do: alpha 80 deg against the 60 deg limit.
    The nine joints' phases span 400 deg, so at any moment one of them asks for at least
    80 cos(25 deg) = 72.5 deg, minus at most phi0_max (20 deg) on the other side: every tick at full
    amplitude must clamp. Full amplitude 0.5 s into the run."""
    s = mission.scenario
    gait = s.gait.model_copy(update={"alpha_deg": 80.0})
    control = s.control.model_copy(update={"start_ramp_s": 0.5})
    return mission.with_scenario(s.model_copy(update={"gait": gait, "control": control}))


ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True)
GENERATED_S = 3.0  # longer than the stuck-joint window (2 s): its stop, and the stop ramp, are in the run


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.tuples(ANY_FLOAT, ANY_FLOAT, ANY_FLOAT, st.integers(-5, 10**6), st.booleans()),
             min_size=1, max_size=int(GENERATED_S / DT / POSE_EVERY)),
    st.lists(st.lists(ANY_FLOAT, min_size=9, max_size=9), min_size=1, max_size=10),
)
def test_references_stay_within_limits_whatever_the_input(clamping_mission, poses, angles):
    """Arbitrary poses (one every POSE_EVERY ticks, repeated) and measured angles (one set a tick,
    repeated) for GENERATED_S: every reference finite and within the limit, and the limit reached."""
    loop, t = started(clamping_mission)
    assert GENERATED_S > clamping_mission.scenario.control.stuck_joint.window_s
    limit = clamping_mission.robot.joints.limit_rad
    clamped = 0
    for k in range(int(round(GENERATED_S / DT))):
        now = t + k * DT
        if k % POSE_EVERY == 0:
            x, y, heading, frame, valid = poses[k // POSE_EVERY % len(poses)]
            loop.on_pose(PoseSample(now, frame, x, y, 0.0, heading, valid), now)
        cmd = loop.tick(now, ModuleHealth(np.array(angles[k % len(angles)])))
        assert np.all(np.isfinite(cmd.horizontal)) and np.all(np.abs(cmd.horizontal) <= limit)
        clamped += bool(np.max(np.abs(cmd.horizontal)) >= limit - 1e-12)
    event(f"ended {loop.state.value}: {loop.stop_reason}")  # --hypothesis-show-statistics
    assert clamped >= 10  # the clamp was needed and held, not an untested bound
