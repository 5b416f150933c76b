"""The daemon's joint-bus driver against an independent peer: cantools with the DBC file alone."""

from __future__ import annotations

import math

import can
import cantools
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.can_endpoint import CanInterfaceMissing
from drivers.joint_bus import JointBus, sanitize_references
from drivers.joint_protocol import DBC_PATH
from drivers.joint_spec import CanChannel
from mamba_core.config import CONFIG_DIR, load_robot
from mamba_core.driver_specs import can_channel, joint_bus_spec

DB = cantools.database.load_file(str(DBC_PATH))  # the independent peer: no project code
ROBOT = load_robot(CONFIG_DIR / "robot" / "mamba.yaml")
SPEC = joint_bus_spec(ROBOT)
LIMIT = ROBOT.joints.limit_rad
LSB = 1e-4


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def rig():
    """A JointBus on an in-process virtual bus, and a raw peer bus on the same channel."""
    channel = f"test_can_bus_{id(object())}"
    daemon_side = can.Bus(interface="virtual", channel=channel)
    peer = can.Bus(interface="virtual", channel=channel)
    clock = Clock()
    bus = JointBus(SPEC, bus=daemon_side, clock=clock)
    yield bus, peer, clock
    bus.close()
    daemon_side.shutdown()
    peer.shutdown()


def drain(peer: can.BusABC) -> list[can.Message]:
    out = []
    while (msg := peer.recv(timeout=0)) is not None:
        out.append(msg)
    return out


def status_frame(node_id: int, **values) -> can.Message:
    """A status frame encoded by cantools straight from the DBC."""
    message = DB.get_message_by_name(f"JointStatus_{node_id:02d}")
    signals = {
        "Angle": 0.0, "Temperature": 25.0, "AppliedCounter": 0, "Enabled": 1, "Leak": 0, "OverTemperature": 0,
        "ReferenceTimeout": 0, "WatchdogFallback": 0, "ReferenceRejected": 0, "Mode": "tracking", "Sequence": 0,
    }
    signals.update(values)
    return can.Message(arbitration_id=message.frame_id, is_extended_id=False, data=message.encode(signals))


def test_reference_frames_decode_with_cantools_from_the_dbc(rig):
    bus, peer, _ = rig
    phi = np.radians(np.linspace(-40, 40, ROBOT.n_joints))
    bus.send_references(phi)
    bus.send_references(phi, enable=False)
    frames = drain(peer)
    assert len(frames) == 2 * len(ROBOT.modules)
    decoded = {}
    for msg in frames:
        message = DB.get_message_by_frame_id(msg.arbitration_id)
        assert not msg.is_extended_id and len(msg.data) == message.length
        decoded.setdefault(message.name, []).append(message.decode(msg.data))
    for module in ROBOT.modules:
        first, second = decoded[f"JointRef_{module.node_id:02d}"]
        expected = phi[module.joint - 1] if module.axis == "horizontal" else 0.0
        assert first["AngleRef"] == pytest.approx(expected, abs=LSB / 2 + 1e-12)
        assert (first["Enable"], second["Enable"]) == (1, 0)
        assert second["Counter"] == (first["Counter"] + 1) % 256


def test_counters_roll_over_per_module(rig):
    bus, peer, _ = rig
    for _ in range(300):
        bus.send_references(np.zeros(ROBOT.n_joints))
    counters = [DB.decode_message(m.arbitration_id, m.data)["Counter"] for m in drain(peer) if m.arbitration_id == 0x201]
    assert counters == [(k + 1) % 256 for k in range(300)]


def test_cantools_encoded_status_is_understood(rig):
    bus, peer, clock = rig
    clock.t = 12.5
    peer.send(status_frame(3, Angle=0.3141, Temperature=40.5, AppliedCounter=0, Leak=1, Mode="hold",
                           ReferenceTimeout=1, Sequence=7))
    peer.send(status_frame(4, Angle=0.0, Mode="limp"))
    assert bus.poll() == 2
    status = bus.status()
    s3 = status[3]
    assert (s3.joint, s3.axis) == (2, "horizontal")
    assert s3.angle == pytest.approx(0.3141, abs=1e-9)
    assert s3.temperature_c == 40.5 and s3.leak and s3.mode == "hold"
    assert s3.faults == {"leak", "reference_timeout"}
    assert s3.sequence == 7 and s3.last_seen == 12.5
    assert status[4].mode == "limp" and not status[4].faults
    angles = bus.joint_angles()
    assert angles[1] == pytest.approx(0.3141) and np.isnan(angles[0]) and np.isnan(angles[2:]).all()
    assert bus.stats.status == 2 and bus.stats.malformed == bus.stats.unknown_id == 0


def test_reference_lag_and_missed_status(rig):
    bus, peer, _ = rig
    for _ in range(5):
        bus.send_references(np.zeros(ROBOT.n_joints))
    peer.send(status_frame(1, AppliedCounter=3, Sequence=10))
    peer.send(status_frame(1, AppliedCounter=5, Sequence=13))  # 11 and 12 lost
    bus.poll()
    s = bus.status()[1]
    assert s.reference_lag == 0 and s.missed_status == 2
    bus.send_references(np.zeros(ROBOT.n_joints))
    peer.send(status_frame(1, AppliedCounter=5, Sequence=14))
    bus.poll()
    assert bus.status()[1].reference_lag == 1 and bus.status()[1].missed_status == 2


def test_silent_modules_by_freshness(rig):
    bus, peer, clock = rig
    configured = sorted(m.node_id for m in ROBOT.modules)
    assert bus.silent_modules(0.3) == configured
    clock.t = 1.0
    for node in configured:
        if node != 7:
            peer.send(status_frame(node))
    bus.poll()
    clock.t = 1.2
    assert bus.silent_modules(0.3) == [7]
    clock.t = 1.31
    assert bus.silent_modules(0.3) == configured


def test_unknown_and_malformed_frames_are_counted_and_ignored(rig):
    bus, peer, _ = rig
    peer.send(can.Message(arbitration_id=0x7FF, is_extended_id=False, data=b"\xff" * 8))
    peer.send(can.Message(arbitration_id=0x281, is_extended_id=True, data=b"\0" * 7))  # extended: not ours
    peer.send(status_frame(31))  # a node the robot does not have
    peer.send(can.Message(arbitration_id=0x281, is_extended_id=False, data=b"\0" * 3))  # wrong DLC
    peer.send(can.Message(arbitration_id=0x281, is_extended_id=False, is_remote_frame=True, dlc=7))
    peer.send(can.Message(arbitration_id=0x281, is_extended_id=False, is_error_frame=True))
    peer.send(can.Message(arbitration_id=0x201, is_extended_id=False, data=b"\0\0\1\1"))  # someone else's reference
    assert bus.poll() == 7
    assert (bus.stats.unknown_id, bus.stats.malformed, bus.stats.foreign, bus.stats.status) == (3, 2, 1, 0)
    assert bus.stats.error_frames == 1  # the interface's error report, counted as such (not a malformed frame)
    assert bus.status() == {}


frames = st.builds(
    lambda ident, ext, data: can.Message(arbitration_id=ident, is_extended_id=ext, data=data),
    st.one_of(st.integers(0, 0x7FF), st.sampled_from([0x000, 0x201, 0x212, 0x281, 0x292, 0x29F])),
    st.booleans(),
    st.binary(max_size=8),
)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(frames, max_size=20))
def test_random_frames_never_crash_poll(rig, messages):
    bus, peer, _ = rig
    before = bus.stats.rx
    for msg in messages:
        peer.send(msg)
    assert bus.poll() == len(messages)
    s = bus.stats
    assert s.rx - before == len(messages)
    assert s.rx == s.status + s.unknown_id + s.malformed + s.foreign
    for status in bus.status().values():
        assert math.isfinite(status.angle) and abs(status.angle) <= 3.2768


anything = st.one_of(
    st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=ROBOT.n_joints, max_size=ROBOT.n_joints),
    st.lists(st.floats(), max_size=20),
    st.floats(),
    st.text(max_size=5),
    st.none(),
    st.lists(st.one_of(st.floats(), st.text(max_size=2), st.none()), max_size=ROBOT.n_joints + 1),
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(anything, st.booleans())
def test_references_on_the_wire_are_always_within_the_limit(rig, phi, enable):
    bus, peer, _ = rig
    sent = bus.send_references(phi, enable=enable)
    frames = drain(peer)
    assert len(frames) == len(ROBOT.modules) and len(sent) == ROBOT.n_joints
    on_wire = {}
    for msg in frames:
        angle = DB.decode_message(msg.arbitration_id, msg.data)["AngleRef"]
        assert math.isfinite(angle) and abs(angle) <= LIMIT + LSB / 2
        on_wire[msg.arbitration_id] = angle
    for module in ROBOT.horizontal_modules():  # what send_references says it sent (and the log records) went out
        assert on_wire[bus.protocol.reference_id(module.node_id)] == pytest.approx(sent[module.joint - 1], abs=LSB / 2)


def test_sanitize_references_counts_what_it_replaces():
    n = ROBOT.n_joints
    phi = np.zeros(n)
    phi[0], phi[1], phi[2] = math.nan, math.inf, -5.0
    angles, replaced, clamped = sanitize_references(phi, n, LIMIT)
    assert angles[0] == angles[1] == 0.0 and angles[2] == -LIMIT
    assert (replaced, clamped) == (2, 1)
    angles, replaced, _ = sanitize_references([1.0, 2.0], n, LIMIT)
    assert angles == [0.0] * n and replaced == n


def test_send_failures_are_counted_not_raised():
    class RefusingBus(can.BusABC):
        def __init__(self) -> None:
            super().__init__(channel="refusing")

        def send(self, msg, timeout=None):
            raise can.CanOperationError("transmit buffer full")

        def _recv_internal(self, timeout):
            raise can.CanOperationError("bus off")

    bus = JointBus(SPEC, bus=RefusingBus())
    for tick in range(1, 3):  # an interface that refuses a frame for good is not asked again in the tick,
        bus.send_references(np.zeros(ROBOT.n_joints))  # but again in the next
        assert bus.stats.tx_errors == tick and bus.stats.tx == 0
        assert bus.stats.refused_references == tick * len(ROBOT.modules)
    assert bus.poll() == 0 and bus.stats.rx_errors == 1


def test_both_ends_from_a_virtual_lab_spec_meet_in_process():
    from mamba_core.config.lab import CanBusSpec
    from sim_plant.joint_modules import EmulatedModules

    class StillPlant:  # test double: a plant whose joints stay at 0
        def set_reference(self, joint, angle_rad): ...
        def set_mode(self, joint, mode): ...
        def joint_angles(self):
            return np.zeros(ROBOT.n_joints)

    spec = CanBusSpec(interface="virtual", channel="test_can_bus_spec")
    clock = Clock()
    bus = JointBus(SPEC, can_channel(spec), clock=clock)
    modules = EmulatedModules(ROBOT, StillPlant(), can_spec=spec)
    try:
        bus.send_references(np.zeros(ROBOT.n_joints))
        modules.tick(0.0)
        assert bus.poll() == len(ROBOT.modules)
        assert modules.stats.references == len(ROBOT.modules)
        assert bus.silent_modules(0.1) == []
    finally:
        bus.close()
        modules.close()


def _open_missing_channel() -> CanInterfaceMissing:
    with pytest.raises(CanInterfaceMissing, match="^cannot open CAN bus socketcan:nosuchcan0: ") as info:
        JointBus(SPEC, CanChannel("socketcan", "nosuchcan0"))
    assert info.value.channel == CanChannel("socketcan", "nosuchcan0")
    return info.value


def test_a_channel_that_is_not_there_is_a_missing_interface():
    # a kernel without SocketCAN (this host) or, with it, no such interface (the vcan test below)
    assert _open_missing_channel().reason in ("Address family not supported by protocol", "No such device")


@pytest.mark.vcan
def test_a_channel_that_does_not_exist_is_a_missing_interface():
    assert _open_missing_channel().reason == "No such device"


def test_other_bus_errors_are_the_drivers_line_not_a_missing_interface():
    from dataclasses import replace

    from drivers.can_endpoint import CanBusError
    from mamba_hil.startup import can_unavailable

    unknown_node = replace(SPEC, modules=(replace(SPEC.modules[0], node_id=63),))
    with pytest.raises(CanBusError) as info:
        JointBus(unknown_node, CanChannel("virtual", "test_can_bus_unknown_node"))
    assert not isinstance(info.value, CanInterfaceMissing)
    assert str(can_unavailable(info.value)) == str(info.value)  # words alone never make it "missing"
    refused = CanBusError("cannot open CAN bus socketcan:can0: [Errno 1] Operation not permitted")
    assert str(can_unavailable(refused)) == str(refused)
