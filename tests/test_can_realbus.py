"""The daemon's end of the joint bus against a real controller's limits (issue 23 §3): a tick's references are paced
into a 10-frame transmit queue, refused references and bus-off become faults, error frames are counted."""

from __future__ import annotations

import asyncio
import errno
import json
import uuid

import can
import numpy as np
import pytest

from drivers.can_wire import CAN_ERR_BUSOFF, transmit_queue_full
from drivers.inprocess_bus import InProcessBus, inject_bus_off
from drivers.joint_bus import BUS_NODE, JointBus
from mamba_core.config import CONFIG_DIR, load_mission, load_robot
from mamba_core.driver_specs import MAX_NODES, joint_bus_spec
from mamba_hil.run_log import log_reader
from mamba_vocabulary import FaultKind

ROBOT = load_robot(CONFIG_DIR / "robot" / "mamba.yaml")
N = len(ROBOT.modules)


class SimClock:
    def __init__(self) -> None:
        self.t = 10.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def rig():
    """The daemon's JointBus on a default in-process end (10-frame queue, 1 Mbit/s), the robot's end, a clock."""
    clock = SimClock()
    channel = f"realbus-{uuid.uuid4().hex}"
    daemon_end = InProcessBus(channel, clock=clock)
    robot_end = InProcessBus(channel, clock=clock, txqueuelen=MAX_NODES)
    yield JointBus(joint_bus_spec(ROBOT), bus=daemon_end, clock=clock), robot_end, clock, channel
    daemon_end.shutdown()
    robot_end.shutdown()


def _references_heard(robot_end: InProcessBus) -> list[int]:
    assert robot_end.wait_idle(0.1)
    return [m.arbitration_id for m in iter(lambda: robot_end.recv(timeout=0), None)]


def test_a_ticks_references_all_get_out_through_a_ten_frame_queue(rig):
    bus, robot_end, clock, _ = rig
    for _ in range(3):
        bus.send_references(np.full(ROBOT.n_joints, 0.1))
        assert sorted(_references_heard(robot_end)) == sorted(bus.own_ids)
        clock.t += 0.02
    assert bus.stats.refused_references == 0 and bus.stats.tx == 3 * N


def test_without_pacing_the_burst_overflows_the_queue(rig):
    """The limit the pacing meets: 10 queued + 1 on the wire, the other 7 of a burst of 18 refused."""
    bus, robot_end, _, _ = rig
    bus.pacing_s = 0.0
    bus.send_references(np.zeros(ROBOT.n_joints))
    assert bus.stats.refused_references == N - 11 and len(_references_heard(robot_end)) == 11


class StallingBus(can.BusABC):
    """The daemon's end on a computer that stalls for ``stall_s`` before its ``at``-th send of a burst (the wire
    runs on meanwhile); a wrapper, as sim_plant.lossy_bus.LossyBus, over the in-process end in ``.bus``."""

    def __init__(self, bus: InProcessBus, clock: SimClock, at: int, stall_s: float) -> None:
        super().__init__(channel=bus.channel_info)
        self.bus, self.clock, self.at, self.stall_s, self.sends = bus, clock, at, stall_s, 0

    def send(self, msg, timeout=None):
        self.sends += 1
        if self.sends == self.at:
            self.clock.t += self.stall_s
        self.bus.send(msg, timeout=timeout)

    def _recv_internal(self, timeout):
        return self.bus.recv(timeout=timeout), False


def test_a_stall_in_the_middle_of_a_burst_does_not_cost_the_rest_its_wait_for_room(rig):
    """On a loaded computer a tick's burst may take longer than the pacing budget; each reference still waits
    for room as the queue drains (a budget per frame), none is refused (one budget per burst refused 8 here)."""
    _, robot_end, clock, channel = rig
    daemon_end = InProcessBus(channel, clock=clock, txqueuelen=4)
    try:
        bus = JointBus(joint_bus_spec(ROBOT), bus=StallingBus(daemon_end, clock, at=6, stall_s=0.006))
        bus.send_references(np.zeros(ROBOT.n_joints))
        assert bus.stats.refused_references == 0
        assert sorted(_references_heard(robot_end)) == sorted(bus.own_ids)
    finally:
        daemon_end.shutdown()


class QueueFullBus(can.BusABC):
    """A socketcan-like interface whose queue refuses the first ``refusals`` sends with ENOBUFS, as python-can's
    socketcan does (at once, whatever the timeout)."""

    def __init__(self, refusals: int) -> None:
        super().__init__(channel="can0")
        self.refusals = refusals
        self.sent: list[can.Message] = []

    def send(self, msg, timeout=None):
        if self.refusals > 0:
            self.refusals -= 1
            raise transmit_queue_full()
        self.sent.append(msg)

    def _recv_internal(self, timeout):
        return None, False


def test_on_socketcan_a_refused_frame_is_tried_again_as_the_queue_drains():
    plain = QueueFullBus(refusals=5)
    bus = JointBus(joint_bus_spec(ROBOT), bus=plain, pacing_s=10.0)  # ample: however slowly this machine sleeps
    try:
        bus.send_references(np.zeros(ROBOT.n_joints))
        assert len(plain.sent) == N and bus.stats.refused_references == 0
        plain.refusals = 10**9  # never drains (bus-off): given up on within the pacing budget
        bus.pacing_s = 0.002
        bus.send_references(np.zeros(ROBOT.n_joints))
        assert bus.stats.refused_references == N
    finally:
        plain.shutdown()


def test_references_refused_for_the_watchdog_timeout_are_a_module_fault_and_bus_off_is_the_buses(rig):
    bus, robot_end, clock, channel = rig
    bus.send_references(np.zeros(ROBOT.n_joints))
    inject_bus_off(channel, 10.0)
    bus.poll()
    assert bus.bus_is_off and bus.stats.error_frames == 1 and bus.stats.bus_off == 1
    assert bus.faulty_modules() == {BUS_NODE: {FaultKind.BUS_OFF}}
    timeout = ROBOT.module_watchdog.reference_timeout_s
    for _ in range(int(timeout / 0.02) + 2):
        clock.t += 0.02
        bus.send_references(np.zeros(ROBOT.n_joints))
    assert bus.stats.refused_references > 0
    faults = bus.faulty_modules()
    assert faults.pop(BUS_NODE) == {FaultKind.BUS_OFF}
    assert faults == {m.node_id: {FaultKind.REFERENCES_MISSED} for m in ROBOT.modules}
    assert FaultKind.REFERENCES_MISSED.is_module_fault and FaultKind.BUS_OFF.is_module_fault
    clock.t += 10.0  # restarted: the queue drains, references get through again, the faults clear
    bus.poll()
    bus.send_references(np.zeros(ROBOT.n_joints))
    assert not bus.bus_is_off and bus.faulty_modules() == {}


def test_an_error_frame_is_counted_and_logged_not_taken_for_a_module(rig, caplog):
    bus, robot_end, _, _ = rig
    robot_end.send(can.Message(arbitration_id=0x004, is_error_frame=True, is_extended_id=False, dlc=8,
                               data=bytes([0, 0x04, 0, 0, 0, 0, 0, 0])))  # CAN_ERR_CRTL, rx error-warning
    robot_end.wait_idle(0.1)
    bus.poll()
    assert bus.stats.error_frames == 1 and bus.stats.malformed == 0 and bus.stats.unknown_id == 0
    assert "CAN error frame" in caplog.text and "controller problem" in caplog.text


def test_a_bus_off_in_lockstep_ends_the_run_in_the_named_fault_within_2_s(tmp_path):
    from mamba_hil.runners.lockstep import field_run

    mission = load_mission(CONFIG_DIR / "scenarios" / "hil_short.yaml")
    mission = mission.with_scenario(mission.scenario.model_copy(update={"duration_s": 8.0}))
    at = {"t": None}

    def on_tick(t, core, robot):
        if at["t"] is None and core.loop.state.value == "running" and t > 3.0:
            at["t"] = t
            inject_bus_off(robot.modules.bus.channel_id, 1.0)

    result = asyncio.run(field_run(mission, tmp_path, on_tick=on_tick, figures=False))
    s = result.summary
    assert at["t"] is not None
    assert s["stop"]["reason"] == "module_fault" and s["stop"]["detail"] == "CAN bus: bus off"
    assert s["outcome"]["exit_code"] == 1 and s["bus"]["bus_off"] == 1
    faults = log_reader.load(result.run_dir, {"/faults"}).messages["/faults"]
    first = next(f for f in faults if f["kind"] == "bus_off")
    assert first["node_id"] is None and 0.0 <= first["t"] - at["t"] <= 2.0
    json.dumps(s)  # the summary stays plain JSON with the new counters


def test_bus_off_error_frames_carry_socketcans_class_bit():
    assert CAN_ERR_BUSOFF == 0x40 and errno.ENOBUFS == transmit_queue_full().error_code
