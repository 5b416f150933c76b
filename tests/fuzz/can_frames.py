"""atheris target: frames on the joint bus into the daemon's ``JointBus.poll()``, then references out.

One input is a run of frame records, then the references to send. A record is a flag byte (bit 0
extended ID, 1 remote, 2 error, 3 FD, 4 the interface raises on this read, 5 a second ID byte),
the ID (1 or 2 bytes, little-endian; 4 with the extended bit), a length byte (up to 8, 64 for FD)
and the data. Whatever follows the record marked by length byte 0xFF is the references, as float64.
Checked against cantools with the DBC alone (an independent decoder), on every input:

- ``poll()`` never raises; every frame read is counted exactly once, in the class cantools predicts
  (status from a configured module, unknown ID, malformed, foreign);
- the status the driver keeps for each module is what cantools decodes from its last valid frame;
- the references on the wire are one frame per module, finite and within the joint limit, 0 for
  vertical modules, whatever was asked for.
"""

from __future__ import annotations

import math
import struct

import atheris
import can
import cantools
import numpy as np

with atheris.instrument_imports(include=["drivers"]):
    from drivers.joint_bus import JointBus
    from drivers.joint_protocol import DBC_PATH, FAULT_SIGNALS, JointProtocol

from harness import main

from mamba_core.config import CONFIG_DIR, load_robot
from mamba_core.driver_specs import joint_bus_spec

DB = cantools.database.load_file(str(DBC_PATH))
ROBOT = load_robot(CONFIG_DIR / "robot" / "mamba.yaml")
NODES = {m.node_id: m for m in ROBOT.modules}
PROTOCOL = JointProtocol()  # loading the DBC takes milliseconds: once, not per input
LSB = 1e-4
END = 0xFF  # length byte that ends the frames: the references follow


class _Bus:
    """Hands out the fuzzed frames (or an interface error) and records what is sent."""

    channel_info = "fuzzed frames"  # python-can's name of a bus, which the driver's can.log takes

    def __init__(self, incoming: list[can.Message | None]) -> None:
        self.incoming = incoming
        self.sent: list[can.Message] = []

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if not self.incoming:
            return None
        msg = self.incoming.pop(0)
        if msg is None:
            raise can.CanError("interface error (fuzzed)")
        return msg

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append(msg)


def parse(data: bytes) -> tuple[list[can.Message | None], bytes]:
    """The frames (None: a read that raises) and the reference bytes of one input."""
    frames: list[can.Message | None] = []
    pos = 0
    while pos < len(data):
        flags = data[pos]
        id_size = 4 if flags & 1 else 2 if flags & 32 else 1
        if pos + 1 + id_size >= len(data):
            break
        ident = int.from_bytes(data[pos + 1:pos + 1 + id_size], "little")
        length = data[pos + 1 + id_size]
        pos += 2 + id_size
        if length == END:
            return frames, data[pos:]
        length = min(length, 64 if flags & 8 else 8)
        payload = data[pos:pos + length]
        pos += length
        if flags & 16:
            frames.append(None)
        extended = bool(flags & 1)
        frames.append(can.Message(
            arbitration_id=ident & (0x1FFFFFFF if extended else 0x7FF), is_extended_id=extended,
            is_remote_frame=bool(flags & 2) and not flags & 8, is_error_frame=bool(flags & 4),
            is_fd=bool(flags & 8), data=payload, dlc=len(payload), check=False,
        ))
    return frames, b""


def expected_class(msg: can.Message) -> tuple[str, dict | None]:
    """What the protocol says about ``msg``, decided with cantools: (class, decoded status or None).
    An error frame is the interface's report (its ID holds the error classes), whatever its ID."""
    if msg.is_error_frame:
        return "error_frames", None
    if msg.is_extended_id:
        return "unknown_id", None
    try:
        message = DB.get_message_by_frame_id(msg.arbitration_id)
    except KeyError:
        return "unknown_id", None
    if msg.is_remote_frame or msg.is_fd or len(msg.data) != message.length:
        return "malformed", None
    values = message.decode(bytes(msg.data), decode_choices=False)
    for signal in message.signals:
        if not signal.minimum - 1e-9 <= values[signal.name] <= signal.maximum + 1e-9:
            return "malformed", None
    if not message.name.startswith("JointStatus_"):
        return "foreign", None
    if int(message.name.removeprefix("JointStatus_")) not in NODES:
        return "unknown_id", None
    return "status", values


def check_status(bus: JointBus, last: dict[int, dict]) -> None:
    assert set(bus.status()) == set(last)
    for node, status in bus.status().items():
        values = last[node]
        assert status.angle == values["Angle"] and math.isfinite(status.angle)
        assert status.temperature_c == values["Temperature"]
        assert status.applied_counter == values["AppliedCounter"] and status.sequence == values["Sequence"]
        assert status.faults == {fault for signal, fault in FAULT_SIGNALS.items() if values[signal]}
        assert status.mode in bus.protocol.modes


def check_references(sent: list[can.Message], limit: float) -> None:
    assert sorted(msg.arbitration_id for msg in sent) == sorted(0x200 + node for node in NODES)
    for msg in sent:
        angle = DB.decode_message(msg.arbitration_id, msg.data)["AngleRef"]
        assert math.isfinite(angle) and abs(angle) <= limit + LSB / 2, (msg, angle)
        if NODES[msg.arbitration_id - 0x200].axis == "vertical":
            assert angle == 0.0


def test_one_input(data: bytes) -> None:
    frames, tail = parse(data)
    fake = _Bus(list(frames))
    bus = JointBus(joint_bus_spec(ROBOT), bus=fake, clock=lambda: 0.0, protocol=PROTOCOL)
    reads = 0
    for _ in range(len(frames) + 1):  # a read error ends one poll(); the next one goes on
        reads += bus.poll()
    assert not fake.incoming
    received = [msg for msg in frames if msg is not None]
    assert reads == bus.stats.rx == len(received)
    assert bus.stats.rx_errors == len(frames) - len(received)

    counts = {"status": 0, "unknown_id": 0, "malformed": 0, "foreign": 0, "error_frames": 0}
    last: dict[int, dict] = {}
    for msg in received:
        kind, values = expected_class(msg)
        counts[kind] += 1
        if values is not None:
            last[msg.arbitration_id - 0x280] = values
    s = bus.stats
    assert (s.status, s.unknown_id, s.malformed, s.foreign, s.error_frames) == tuple(counts.values()), (s, counts)
    check_status(bus, last)

    phi = np.frombuffer(tail[:len(tail) // 8 * 8], dtype="<f8") if len(tail) >= 8 else bus.joint_angles()
    bus.send_references(phi)
    check_references(fake.sent, bus.limit)


def seeds() -> list[bytes]:
    """Status frames as cantools encodes them from the DBC, references from another sender, references."""
    def record(msg: can.Message, flags: int = 32) -> bytes:
        ident = msg.arbitration_id.to_bytes(4 if flags & 1 else 2, "little")
        return bytes([flags]) + ident + bytes([len(msg.data)]) + bytes(msg.data)

    def status(node: int, **values) -> can.Message:
        message = DB.get_message_by_name(f"JointStatus_{node:02d}")
        signals = {"Angle": 0.1 * node, "Temperature": 25.0, "AppliedCounter": node, "Enabled": 1, "Leak": 0,
                   "OverTemperature": 0, "ReferenceTimeout": 0, "WatchdogFallback": 0, "ReferenceRejected": 0,
                   "Mode": "tracking", "Sequence": node, **values}
        return can.Message(arbitration_id=message.frame_id, data=message.encode(signals))

    reference = DB.get_message_by_name("JointRef_03")
    refs_end = bytes([32]) + b"\0\0" + bytes([END])
    phi = struct.pack(f"<{ROBOT.n_joints}d", *np.linspace(-2.0, 2.0, ROBOT.n_joints))
    return [
        b"".join(record(status(node)) for node in sorted(NODES)) + refs_end + phi,
        record(status(1, Leak=1, Mode="hold")) + record(status(31)) + record(status(2, Temperature=107.5), 16 | 32)
        + refs_end + struct.pack("<3d", math.nan, math.inf, -1e300),
        record(can.Message(arbitration_id=reference.frame_id, data=reference.encode(
            {"AngleRef": 0.5, "Enable": 1, "Counter": 7}))) + record(can.Message(
                arbitration_id=reference.frame_id + 1, data=bytes(4))),
        record(status(4), flags=1 | 32) + record(status(5), flags=4 | 32) + record(status(6), flags=8 | 32),
    ]


if __name__ == "__main__":
    main(test_one_input, seeds())
