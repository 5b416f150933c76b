"""atheris target: the byte stream a QTM server sends, into the daemon's mocap driver.

One input is one flag byte and the TCP stream that follows the handshake. Flag bits: 0 = 6D Euler
(else 6D matrix) components, 1-2 = index of the head body, 3-7 = chunking of the stream into
``data_received`` calls (0: one call). The stream goes into the driver's framing check
(``CheckedProtocol``), qtm-rt's receiver and the driver's frame checks, exactly as on a socket.
Guarantees checked on every input:

- nothing raises out of ``data_received``;
- broken framing (size < 8 or > 16 MiB, unknown type) aborts the connection, and only that does;
  a stream ending inside a packet leaves the stall timer running, and when it fires the driver
  hangs up;
- every Data packet is accounted for: delivered valid, counted ``invalid`` or counted ``rejected``
  (and ``rejected`` counts nothing else but bad packets, the broken framing and the stall);
- every sample delivered has frame numbers and timestamps increasing (afresh after QTM's restart
  events), and a valid one is finite, within 10 km of the lab origin, heading within [-pi, pi],
  with a finite residual >= 0.
"""

from __future__ import annotations

import asyncio
import logging
import math
import struct

import atheris

with atheris.instrument_imports(include=["drivers", "qtm_rt"]):
    from drivers.qtm_connect import PACKET_TYPES, CheckedProtocol
    from drivers.qtm_mocap import MAX_POSITION_MM, RESTART_BACK_S, RESTART_EVENTS, QtmMocap, _Session
    from drivers.qtm_wire import MAX_PACKET
    from mamba_vocabulary.samples import PoseSample

from harness import main
from scipy.spatial.transform import Rotation

from mamba_core.config.lab import QtmSpec, QtmTransform
from mamba_core.driver_specs import qtm_driver_spec
from sim_plant import qtm_codec as codec
from sim_plant.qtm_codec import BodyPose, Component, Event

HEADER = struct.Struct("<II")
DATA = 3
TRANSFORM = QtmTransform(translation_m=(-3.0, 1.5, 0.25), yaw_deg=135.0)
SPEC = qtm_driver_spec(QtmSpec(world_from_qtm=TRANSFORM, stream_rate_hz=10.0))
LIMIT_M = MAX_POSITION_MM / 1000.0 * math.sqrt(3) + math.dist((0, 0, 0), TRANSFORM.translation_m)
logging.disable(logging.CRITICAL)  # the driver warns about every bad packet: millions here


class _Timer:
    def __init__(self, callback, args) -> None:
        self.callback, self.args, self.cancelled = callback, args, False

    def cancel(self) -> None:
        self.cancelled = True


class _Loop:
    """The protocol's event loop, as far as it uses one here: timers that the target fires itself."""

    def __init__(self) -> None:
        self.timers: list[_Timer] = []

    def call_later(self, delay: float, callback, *args) -> _Timer:
        self.timers.append(_Timer(callback, args))
        return self.timers[-1]

    def pending(self) -> list[_Timer]:
        return [t for t in self.timers if not t.cancelled]


class _Transport:
    def __init__(self) -> None:
        self.aborted = False

    def abort(self) -> None:
        self.aborted = True


class _Connection:
    def __init__(self) -> None:
        self.disconnected = False

    def disconnect(self) -> None:
        self.disconnected = True


def framed(stream: bytes) -> tuple[list[int], bool, bool]:
    """Packet types of the complete packets in ``stream`` up to broken framing, whether it broke,
    and whether it ends inside a packet."""
    kinds, offset = [], 0
    while len(stream) - offset >= HEADER.size:
        size, kind = HEADER.unpack_from(stream, offset)
        if not HEADER.size <= size <= MAX_PACKET or kind not in PACKET_TYPES:
            return kinds, True, False
        if len(stream) - offset < size:
            break
        kinds.append(kind)
        offset += size
    return kinds, False, offset < len(stream)


def check_sample(sample: PoseSample) -> None:
    assert 0 <= sample.frame < 2**32 and math.isfinite(sample.t) and sample.t >= 0, sample
    if sample.valid:
        values = (sample.x, sample.y, sample.z, sample.heading)
        assert all(math.isfinite(v) for v in values), sample
        assert math.dist((0, 0, 0), (sample.x, sample.y, sample.z)) <= LIMIT_M, sample
        assert -math.pi <= sample.heading <= math.pi, sample
        assert 0.0 <= sample.residual < math.inf, sample
    else:
        assert math.isnan(sample.x) and math.isnan(sample.heading), sample


def check_order(delivered: list[PoseSample | str]) -> None:
    """Frames and timestamps increase between two samples unless a restart event came between, or both went
    back by more than RESTART_BACK_S (QTM numbers a new measurement afresh; its event may come after it)."""
    last: PoseSample | None = None
    for item in delivered:
        if isinstance(item, str):
            last = None
            continue
        if last is not None:
            restarted = item.frame < last.frame and item.t < last.t - RESTART_BACK_S
            assert restarted or (item.frame > last.frame and item.t > last.t), (last, item)
        last = item


def test_one_input(data: bytes) -> None:
    if not data:
        return
    flags, stream = data[0], data[1:]
    delivered: list[PoseSample | str] = []
    mocap = QtmMocap(SPEC, delivered.append)

    def on_event(event) -> None:
        if event in RESTART_EVENTS:
            delivered.append("restart")
        mocap._on_event(event)

    loop = _Loop()
    protocol = CheckedProtocol(loop=loop, on_disconnect=None, on_event=on_event, on_malformed=mocap._on_malformed,
                                stall_s=5.0)
    transport = _Transport()
    protocol.connection_made(transport)
    session = _Session(_Connection(), asyncio.Event(), body_index=(flags >> 1) & 3, euler=bool(flags & 1),
                       frame_step=10, capture_hz=100.0)  # the stream's 10 Hz of QTM's 100 Hz capture
    mocap._session = session
    protocol.set_on_packet(lambda packet: mocap._on_packet(session, packet))
    protocol._start_streaming = False  # the stream is running: the handshake is behind us

    chunk = (flags >> 3) * 7 or len(stream) or 1
    for start in range(0, len(stream), chunk):
        if transport.aborted:  # a real transport delivers nothing after abort()
            break
        protocol.data_received(stream[start:start + chunk])

    kinds, broken, partial = framed(stream)
    assert transport.aborted == broken
    timers = loop.pending()
    assert len(timers) == partial, (partial, timers)
    for timer in timers:  # the stall timer fires: the connection is given up
        timer.callback(*timer.args)
        assert transport.aborted
    samples = [s for s in delivered if isinstance(s, PoseSample)]
    for sample in samples:
        check_sample(sample)
    check_order(delivered)
    stats = mocap.stats
    n_data = kinds.count(DATA)
    accounted = sum(s.valid for s in samples) + stats.invalid + stats.rejected
    assert n_data <= accounted <= len(kinds) + broken + len(timers), (kinds, stats, samples)
    assert stats.received <= n_data


def _frame(number: int, kind: Component, bodies: list[BodyPose | None], timestamp_us: int | None = None) -> bytes:
    ts = 10_000 * number if timestamp_us is None else timestamp_us
    return codec.data(ts, number, [codec.sixd_component(kind, bodies)])


def seeds() -> list[bytes]:
    """Streams as the emulator's codec sends them: good frames, a lost body, events, errors."""
    def body(x_mm: float, yaw_deg: float) -> BodyPose:
        return BodyPose((x_mm, 200.0, 50.0), Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix(), 1.0)

    out = []
    for euler, kind in ((1, Component.Component6dEulerRes), (0, Component.Component6dRes)):
        three = [None, None, body(100.0, 30.0)]  # the head is the third body, two others not tracked
        good = b"".join(_frame(10 * k, kind, [body(100.0 + k, 3.0 * k)]) for k in range(1, 4))
        out.append(bytes([euler]) + good)
        out.append(bytes([euler | 2 << 1 | 3 << 3]) + _frame(10, kind, three) + _frame(20, kind, three))
        out.append(bytes([euler]) + _frame(10, kind, [None]) + codec.event(Event.EventCaptureStarted)
                   + _frame(5, kind, [body(0.0, -170.0)]) + codec.error("unsolicited") + codec.no_more_data())
        out.append(bytes([euler | 5 << 3]) + _frame(30, kind, [body(1e6, 90.0)]) + _frame(20, kind, [body(0.0, 0.0)])
                   + codec.command("Version set to 1.25") + _frame(40, kind, [body(0.0, 0.0)], timestamp_us=-1))
    return out


if __name__ == "__main__":
    main(test_one_input, seeds())
