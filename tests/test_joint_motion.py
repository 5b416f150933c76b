"""Stuck-joint detection: a joint that does not follow its reference stops the run; a lagging one does not."""

import math
import time
import uuid

import can
import numpy as np
import pytest

from drivers.joint_bus import JointBus
from drivers.joint_protocol import JointProtocol, Status
from mamba_core.config import CONFIG_DIR, load_mission
from mamba_core.driver_specs import joint_bus_spec
from mamba_hil.control_loop import ControlLoop, ModuleHealth
from mamba_hil.joint_motion import JointMotionMonitor
from mamba_hil.lifecycle import State
from mamba_vocabulary.samples import PoseSample

DT = 0.02
ALPHA = math.radians(30)
OMEGA = math.radians(90)


def monitor(window_s=2.0):
    return JointMotionMonitor(3, round(window_s / DT), math.radians(10), 0.25)


def sweep(mon, seconds, measured_of, t0=0.0):
    """Feed a 30 deg, 90 deg/s reference on every joint; ``measured_of(t, ref)`` gives what the modules report."""
    for k in range(round(seconds / DT)):
        t = t0 + k * DT
        ref = np.full(3, ALPHA * math.sin(OMEGA * t))
        mon.add(ref, measured_of(t, ref))


def test_a_lagging_attenuated_servo_is_not_stuck():
    mon = monitor()
    # half the amplitude and a quarter period behind: far worse than the servos of the robot config
    sweep(mon, 12.0, lambda t, ref: np.full(3, 0.5 * ALPHA * math.sin(OMEGA * t - math.pi / 2)))
    assert mon.stuck() == []


def test_a_frozen_joint_is_stuck_once_the_window_has_seen_it():
    mon = monitor()
    sweep(mon, 4.0, lambda t, ref: ref)
    frozen = {}

    def measured(t, ref):
        out = ref.copy()
        out[1] = frozen.setdefault("angle", float(ref[1]))
        return out

    found_at = None
    for k in range(round(3.0 / DT)):
        sweep(mon, DT, measured, t0=4.0 + k * DT)
        if mon.stuck():
            found_at = k * DT
            break
    assert mon.stuck() == [1]
    assert found_at is not None and found_at <= 2.0 + DT  # at the latest when the window is all stuck


def test_no_judgement_before_the_window_is_full_or_while_the_reference_barely_moves():
    mon = monitor()
    sweep(mon, 1.0, lambda t, ref: np.zeros(3))
    assert mon.stuck() == []  # half a window of a still joint: too early to tell
    mon.reset()
    for k in range(200):  # a reference sweeping 4 deg (a straight robot, a ramp): a still joint is fine
        mon.add(np.radians([2.0, -2.0, 2.0]) * math.sin(k * 0.3), np.zeros(3))
    assert mon.stuck() == []


def test_the_window_must_span_two_ticks():
    with pytest.raises(ValueError):
        JointMotionMonitor(3, 1, 0.1, 0.25)


def test_a_stuck_joint_stops_the_run_in_order_and_says_which_module():
    mission = load_mission(CONFIG_DIR / "scenarios" / "fig7.yaml")
    messages = []

    class Sink:
        def write(self, channel, message, t):
            messages.append((channel, message))

    loop = ControlLoop(mission, Sink())
    node_of_joint_4 = next(m.node_id for m in mission.robot.horizontal_modules() if m.joint == 4)
    refs = np.zeros(loop.n_joints)
    t_stuck, window = 8.0, mission.scenario.control.stuck_joint.window_s
    stuck_angle = None
    k = 0
    while loop.state not in (State.STOPPING, State.STOPPED) and k * DT < 20.0:
        now = k * DT
        if k % 5 == 0:
            loop.on_pose(PoseSample(now, k, 0.1 * now, 0.0, 0.1, 0.0), now)
        measured = refs.copy()
        if now >= t_stuck:
            stuck_angle = float(refs[3]) if stuck_angle is None else stuck_angle
            measured[3] = stuck_angle
        refs = loop.tick(now, ModuleHealth(measured)).horizontal
        k += 1
    assert loop.state == State.STOPPING
    assert loop.stop_reason == f"module {node_of_joint_4}: joint stuck"
    assert t_stuck < k * DT <= t_stuck + window + 2 * DT
    stuck = [m for c, m in messages if c == "/faults" and m["kind"] == "joint_stuck"]
    assert [m["node_id"] for m in stuck] == [node_of_joint_4] and stuck[0]["severity"] == "stop"


def test_a_stale_report_in_the_window_is_never_judged_stuck():
    mon = monitor()
    sweep(mon, 4.0, lambda t, ref: ref)
    # the module stops reporting: what the daemon holds is its last angle, marked stale (NaN)
    sweep(mon, 4.0, lambda t, ref: np.array([ref[0], np.nan, ref[2]]), t0=4.0)
    assert mon.stuck() == []


def test_a_silent_module_is_reported_silent_not_stuck():
    """The bus goes quiet: the held angles stop changing, but they are stale, so only silence is the cause."""
    mission = load_mission(CONFIG_DIR / "scenarios" / "fig7.yaml")
    loop = ControlLoop(mission)
    refs = np.zeros(loop.n_joints)
    frozen = None
    for k in range(round(12.0 / DT)):
        now = k * DT
        if k % 5 == 0:
            loop.on_pose(PoseSample(now, k, 0.1 * now, 0.0, 0.1, 0.0), now)
        quiet = now >= 8.0  # every status lost from here: the angles are the last ones heard
        frozen = refs.copy() if quiet and frozen is None else frozen
        health = ModuleHealth(frozen if quiet else refs.copy(), fresh=np.full(loop.n_joints, not quiet))
        refs = loop.tick(now, health).horizontal
    assert loop.state == State.RUNNING  # no stuck verdict on stale angles (silence is the bus driver's call)


def test_the_bus_driver_ages_each_joint_angle():
    robot = load_mission(CONFIG_DIR / "scenarios" / "fig7.yaml").robot
    channel = uuid.uuid4().hex
    clock = {"now": 10.0}
    modules = can.Bus(interface="virtual", channel=channel)
    bus = JointBus(joint_bus_spec(robot), bus=can.Bus(interface="virtual", channel=channel), clock=lambda: clock["now"])
    try:
        node = next(m for m in robot.horizontal_modules() if m.joint == 2).node_id
        modules.send(JointProtocol().encode_status(Status(node, 0.1, 25.0, 0, True, "tracking", frozenset(), 1)))
        time.sleep(0.05)
        bus.poll()
        clock["now"] = 10.25
        ages = bus.joint_angle_ages()
        assert ages[1] == pytest.approx(0.25) and np.isinf(np.delete(ages, 1)).all()
    finally:
        bus.close()
        bus.bus.shutdown()
        modules.shutdown()
