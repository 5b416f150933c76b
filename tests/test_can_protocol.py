"""The DBC itself and the cantools wrapper around it."""

from __future__ import annotations

import math

import can
import cantools
import pytest

from drivers.joint_protocol import (
    DBC_PATH,
    FAULT_NAMES,
    FAULT_SIGNALS,
    JointProtocol,
    MalformedFrame,
    Reference,
    Status,
    UnknownFrame,
    frame_bits_worst_case,
    shared_protocol,
)
from mamba_core.config import CONFIG_DIR, load_robot

DB = cantools.database.load_file(str(DBC_PATH))
PROTOCOL = JointProtocol()
ROBOT = load_robot(CONFIG_DIR / "robot" / "mamba.yaml")


def _layout(message):
    return [(s.name, s.start, s.length, s.is_signed, s.scale, s.offset, s.minimum, s.maximum) for s in message.signals]


def test_every_node_id_of_the_schema_has_a_reference_and_a_status_message():
    assert PROTOCOL.node_ids == frozenset(range(1, 32))
    assert {m.node_id for m in ROBOT.modules} <= PROTOCOL.node_ids


def test_all_ids_are_standard_unique_and_per_node_layouts_identical():
    ids = [m.frame_id for m in DB.messages]
    assert len(ids) == len(set(ids))
    assert all(not m.is_extended_frame and m.frame_id < 0x800 for m in DB.messages)
    refs = [PROTOCOL.reference_message(n) for n in range(1, 32)]
    statuses = [PROTOCOL.status_message(n) for n in range(1, 32)]
    assert all(_layout(m) == _layout(refs[0]) and m.length == refs[0].length for m in refs)
    assert all(_layout(m) == _layout(statuses[0]) and m.length == statuses[0].length for m in statuses)


def test_angle_resolution_and_range_suit_the_joints():
    ref = PROTOCOL.reference_message(1).get_signal_by_name("AngleRef")
    measured = PROTOCOL.status_message(1).get_signal_by_name("Angle")
    for signal in (ref, measured):
        assert signal.unit == "rad"
        assert math.degrees(signal.scale) <= 0.01
    assert ref.maximum >= math.radians(90) and ref.minimum <= -math.radians(90)  # the schema's largest limit
    assert measured.maximum > ROBOT.joints.limit_rad * 1.5  # a limp or pushed joint still reads correctly


def test_fault_names_cover_the_status_flag_bits():
    flags = {s.name for s in PROTOCOL.status_message(1).signals if s.length == 1} - {"Enabled"}
    assert flags == set(FAULT_SIGNALS)
    assert FAULT_NAMES == {"leak", "over_temperature", "reference_timeout", "watchdog_fallback", "reference_rejected"}


def test_reference_round_trip_resolution():
    msg = PROTOCOL.encode_reference(5, 0.523456, True, 257)
    frame = PROTOCOL.decode(msg)
    assert frame == Reference(5, pytest.approx(0.523456, abs=5e-5), True, 1)


def test_status_round_trip():
    status = Status(17, -0.25, 31.5, 200, True, "hold", frozenset({"leak", "reference_timeout"}), 42)
    assert PROTOCOL.decode(PROTOCOL.encode_status(status)) == status


@pytest.mark.parametrize("angle", [2.0, -2.0, math.nan, math.inf])
def test_encoding_a_reference_outside_the_dbc_range_refuses(angle):
    with pytest.raises(ValueError, match="AngleRef"):
        PROTOCOL.encode_reference(1, angle, True, 0)


@pytest.mark.parametrize("field, value, signal", [("angle", 3.5, "Angle"), ("angle", math.nan, "Angle"),
                                                  ("temperature_c", 120.0, "Temperature"),
                                                  ("temperature_c", -30.0, "Temperature")])
def test_encoding_a_status_outside_the_dbc_range_refuses(field, value, signal):
    status = Status(17, -0.25, 31.5, 200, True, "hold", frozenset(), 42)._replace(**{field: value})
    with pytest.raises(ValueError, match=signal):
        PROTOCOL.encode_status(status)


def test_flags_and_counters_are_encoded_within_their_fields():
    # counters wrap modulo 256, truthy values are flags: a frame never carries a neighbour's bits
    frame = PROTOCOL.decode(PROTOCOL.encode_reference(1, 0.5, 7, 256 + 3))
    assert frame.enable is True and frame.counter == 3
    status = PROTOCOL.decode(PROTOCOL.encode_status(Status(17, 0.0, 25.0, 511, 2, "tracking", frozenset(), 257)))
    assert (status.applied_counter, status.enabled, status.sequence, status.faults) == (255, True, 1, frozenset())


@pytest.mark.parametrize(
    "msg, error",
    [
        (can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\0" * 8), UnknownFrame),
        (can.Message(arbitration_id=0x281, is_extended_id=True, data=b"\0" * 7), UnknownFrame),
        (can.Message(arbitration_id=0x281, is_extended_id=False, data=b"\0" * 6), MalformedFrame),
        (can.Message(arbitration_id=0x281, is_extended_id=False, data=b"\0" * 8), MalformedFrame),
        (can.Message(arbitration_id=0x281, is_extended_id=False, is_remote_frame=True, dlc=7), MalformedFrame),
        # Mode 7 is not defined
        (can.Message(arbitration_id=0x281, is_extended_id=False, data=bytes([0, 0, 90, 0, 0, 7, 0])), MalformedFrame),
        # reference angle -3.2 rad: beyond the DBC's range
        (can.Message(arbitration_id=0x201, is_extended_id=False, data=(-32000).to_bytes(2, "little", signed=True) + b"\1\0"),
         MalformedFrame),
    ],
)
def test_bad_frames_raise_the_protocol_errors(msg, error):
    with pytest.raises(error):
        PROTOCOL.decode(msg)


def test_worst_case_frame_lengths():
    # 8 data bytes: 111 bits before stuffing, 135 with worst-case stuffing (Davis et al. 2007)
    assert frame_bits_worst_case(8) == 135
    assert frame_bits_worst_case(0) == 55
    assert frame_bits_worst_case(8, extended=True) == 160
    with pytest.raises(ValueError):
        frame_bits_worst_case(9)


def test_the_shared_protocol_is_loaded_once_per_version_of_the_dbc(tmp_path):
    assert shared_protocol() is shared_protocol() is shared_protocol(str(DBC_PATH))
    copy = tmp_path / "joints.dbc"
    copy.write_text(DBC_PATH.read_text())
    first = shared_protocol(copy)
    assert first is not shared_protocol() and first is shared_protocol(copy)
    # an edited file is loaded anew: here a module's reference moves to another frame ID
    copy.write_text(DBC_PATH.read_text().replace("BO_ 513 ", "BO_ 1793 ", 1))
    edited = shared_protocol(copy)
    assert edited is not first and 1793 in {m.frame_id for m in edited.db.messages}
