"""The daemon's mocap driver: the head body's pose from Qualisys QTM, via the qtm-rt package.

Connects with qtm-rt's protocol, checks the protocol version reply, finds the body by name in
``GetParameters General 6D``, streams 6D Euler (or 6D) with residuals at ``Frequency:n`` over TCP
and hands every frame to ``on_pose`` as a :class:`PoseSample` in the world frame and SI units.
A background task reconnects after ``reconnect_s`` whenever the connection drops or the stream
turns out unusable. Nothing a server sends can raise out of the driver.

What reaches ``on_pose``: one sample per frame whose header passes the checks (the component
asked for, the body in it, timestamp >= 0, frame number and timestamp increasing within the
connection, not a repeat of the last frame delivered). A lost body (NaN) gives an invalid sample
(``stats.invalid``); a pose that is not finite, absurdly far or not a rotation, or whose residual
is negative or not finite, gives an invalid sample too and counts in ``stats.rejected``. Frames
failing the header checks, and packets that cannot be decoded, count in ``stats.rejected`` and are
not delivered. Frame tracking starts afresh on every connection and after QTM's Connected /
CaptureStarted / RTfromFileStarted events, since QTM numbers frames anew then.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import struct
import xml.etree.ElementTree as ET
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, replace
from functools import partial

from qtm_rt.packet import QRTEvent, QRTPacket
from qtm_rt.protocol import QTMProtocol
from qtm_rt.qrt import QRTConnection
from qtm_rt.receiver import Receiver
from scipy.spatial.transform import Rotation

from mamba_hil.angles import wrap
from mamba_hil.config import ConfigError
from mamba_hil.config.lab import QtmSpec, QtmTransform
from mamba_hil.samples import PoseSample

LOG = logging.getLogger(__name__)

HEADER = struct.Struct("<II")  # size incl. header, packet type
DATA_HEADER = struct.Struct("<qII")  # timestamp (us), frame number, component count
COMPONENT_HEADER = struct.Struct("<II")  # size incl. this header, component type
PACKET_TYPES = range(0, 9)  # Error .. QTMFile
DATA = 3
MAX_PACKET = 16 << 20
MAX_POSITION_MM = 1e7  # 10 km: anything farther is not a pose in a lab
STALE_LIMIT = 20  # consecutive non-increasing frames: the stream is unusable, reconnect
# Events after which QTM numbers frames afresh (a new measurement or playback).
RESTART_EVENTS = {QRTEvent.EventConnected, QRTEvent.EventCaptureStarted, QRTEvent.EventRTfromFileStarted}
# QTM's default ("Qualisys standard") Euler angles: R = Rx(roll) Ry(pitch) Rz(yaw), rotated axes.
EULER_SEQUENCE = "XYZ"


@dataclass
class QtmStats:
    received: int = 0  # data packets
    invalid: int = 0  # frames with the body lost (NaN)
    rejected: int = 0  # undecodable, non-finite, frame number not increasing, absurd timestamps
    gaps: int = 0  # capture frames missing between consecutive frames of the stream
    reconnects: int = 0  # sessions opened by the background task after the first attempt


class _Unusable(Exception):
    """The server answered, but not in a way the driver can stream from."""


def world_from_qtm(
    position_mm: tuple[float, float, float], heading_qtm: float, transform: QtmTransform
) -> tuple[float, float, float, float]:
    """QTM position (mm) and heading (rad) as world x, y, z (m) and heading (rad):
    p_world = Rz(yaw) p_qtm + translation."""
    yaw = math.radians(transform.yaw_deg)
    c, s = math.cos(yaw), math.sin(yaw)
    px, py, pz = (v / 1000.0 for v in position_mm)
    tx, ty, tz = transform.translation_m
    return c * px - s * py + tx, s * px + c * py + ty, pz + tz, wrap(heading_qtm + yaw)


def heading_from_matrix(matrix: tuple[float, ...]) -> float:
    """Heading of the body's x-axis projected on the horizontal plane, from QTM's 6D rotation
    (nine floats, column-major: r11 r21 r31 r12 ...). NaN when it is not a rotation."""
    x_axis = matrix[0:3]
    if abs(math.hypot(*x_axis) - 1.0) > 1e-2 or math.hypot(x_axis[0], x_axis[1]) < 1e-6:
        return math.nan
    return math.atan2(x_axis[1], x_axis[0])


def heading_from_euler(roll_deg: float, pitch_deg: float, yaw_deg: float) -> float:
    """Heading of the body's x-axis on the horizontal plane from QTM's default Euler angles
    (equal to yaw when roll and pitch are zero)."""
    r = Rotation.from_euler(EULER_SEQUENCE, [roll_deg, pitch_deg, yaw_deg], degrees=True).as_matrix()
    return math.atan2(r[1, 0], r[0, 0])


def parse_parameters(text: bytes | str, body: str) -> tuple[int, float]:
    """Index of ``body`` among QTM's 6D bodies and the capture frequency (Hz), from the XML."""
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise _Unusable(f"GetParameters reply is not XML: {exc}") from None
    names = [(name.text or "").strip() for name in root.findall("The_6D/Body/Name")]
    if body not in names:
        raise _Unusable(f"rigid body {body!r} is not defined in QTM (bodies: {names})")
    try:
        frequency = float(root.findtext("General/Frequency", ""))
    except ValueError:
        raise _Unusable("GetParameters General has no capture frequency") from None
    if not math.isfinite(frequency) or frequency <= 0:
        raise _Unusable(f"capture frequency {frequency} is not usable")
    return names.index(body), frequency


def components_fit(packet: bytes) -> bool:
    """Whether a Data packet's components lie inside it, each at least as long as its header.

    qtm-rt walks ``component count`` entries without a bound: a count of 2**32 - 1 with a component
    of size 0 keeps it re-reading the same 8 bytes for hours, blocking the event loop.
    """
    if len(packet) < HEADER.size + DATA_HEADER.size:
        return False
    _, _, count = DATA_HEADER.unpack_from(packet, HEADER.size)
    offset = HEADER.size + DATA_HEADER.size
    for _ in range(count):  # at most len(packet) / 8 rounds: every component is >= 8 bytes
        if len(packet) - offset < COMPONENT_HEADER.size:
            return False
        size, _ = COMPONENT_HEADER.unpack_from(packet, offset)
        if size < COMPONENT_HEADER.size:
            return False
        offset += size
    return offset <= len(packet)


class _CheckedProtocol(QTMProtocol):
    """qtm-rt's protocol behind a framing check.

    qtm-rt's receiver spins forever on a Command, Error or XML header whose size is 0, buffers
    without limit on a huge one, waits forever for the rest of a packet whose size field is larger
    than what was sent, spins for hours on a Data packet with a huge component count and a
    component of size 0, and an exception while it parses one packet closes the connection. Here
    each packet is delimited and checked first: a Data packet whose components do not fit in it,
    or a packet qtm-rt cannot parse, is dropped on its own; broken framing, or a packet still
    incomplete ``stall_s`` after the last complete one, closes the connection (the driver
    reconnects); requests still waiting for a reply fail at once when the connection is lost
    instead of at their timeout.
    """

    def __init__(self, *, on_malformed: Callable[[str], None], stall_s: float, **kwargs) -> None:
        super().__init__(**kwargs)
        self._buffer = bytearray()
        self._on_malformed = on_malformed
        self._stall_s = stall_s
        self._stall: asyncio.TimerHandle | None = None

    def data_received(self, data: bytes) -> None:
        self._buffer += data
        progressed = False
        while len(self._buffer) >= HEADER.size:
            size, kind = HEADER.unpack_from(self._buffer)
            if not HEADER.size <= size <= MAX_PACKET or kind not in PACKET_TYPES:
                self._hang_up(f"broken framing (packet size {size}, type {kind})")
                return
            if len(self._buffer) < size:
                break
            packet = bytes(self._buffer[:size])
            del self._buffer[:size]
            progressed = True
            if kind == DATA and not components_fit(packet):
                self._on_malformed("Data packet whose components do not fit in it")
                continue
            try:
                super().data_received(packet)
            except Exception as exc:  # noqa: BLE001 - anything qtm-rt trips over is one bad packet
                self._receiver = Receiver(self._handlers)  # forget qtm-rt's copy of it
                self._on_malformed(f"undecodable packet of type {kind}: {exc!r}")
        self._watch_stall(progressed)

    def _watch_stall(self, progressed: bool) -> None:
        """Time a packet left incomplete from the last complete one (QTM sends whole packets at once)."""
        if progressed or not self._buffer:
            self._cancel_stall()
        if self._buffer and self._stall is None:
            self._stall = self.loop.call_later(
                self._stall_s, self._hang_up, f"a packet stayed incomplete for {self._stall_s:g} s")

    def _hang_up(self, why: str) -> None:
        self._buffer.clear()
        self._cancel_stall()
        self._on_malformed(why)
        if self.transport is not None:
            self.transport.abort()

    def _cancel_stall(self) -> None:
        if self._stall is not None:
            self._stall.cancel()
            self._stall = None

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_stall()
        super().connection_lost(exc)
        while self.request_queue:
            future = self.request_queue.popleft()
            if not future.done():
                future.set_exception(ConnectionError("QTM connection lost"))


def _raise_if_cancelling() -> None:
    """Honour a cancellation that an ``asyncio.wait_for`` swallowed.

    Python 3.11's ``wait_for`` returns its result instead of raising when the cancellation lands
    just as the awaited reply arrives, and qtm-rt wraps every command in one. The task stays marked
    as cancelling, so checking that keeps ``stop()`` from waiting for ever on a supervisor that
    carried on.
    """
    task = asyncio.current_task()
    if task is not None and task.cancelling():
        raise asyncio.CancelledError


@dataclass
class _Session:
    """One connection and what the stream on it has shown so far."""

    connection: QRTConnection
    lost: asyncio.Event
    body_index: int
    euler: bool
    frame_step: int  # capture frames between two streamed frames
    last_frame: int | None = None
    last_timestamp_us: int | None = None
    stale_run: int = 0


class QtmMocap:
    """Poses of the head body from QTM; ``on_pose`` gets every frame, valid or not."""

    def __init__(
        self,
        qtm_spec: QtmSpec,
        on_pose: Callable[[PoseSample], None],
        *,
        timeout_s: float = 5.0,
        sleep: Callable[[float], Awaitable[None]] = asyncio.sleep,
    ) -> None:
        if qtm_spec.transport != "tcp":
            raise ConfigError("lab", "qtm.transport", "the QTM driver streams over TCP only (qtm-rt is TCP-only)")
        self._spec = qtm_spec
        self._on_pose = on_pose
        self._timeout_s = timeout_s
        self._sleep = sleep
        self._stats = QtmStats()
        self._session: _Session | None = None
        self._task: asyncio.Task | None = None
        self._last_delivered: tuple[int, int] | None = None  # (frame, timestamp) across sessions

    @property
    def stats(self) -> QtmStats:
        return replace(self._stats)

    @property
    def connected(self) -> bool:
        return self._session is not None and not self._session.lost.is_set()

    @property
    def stream_rate_hz(self) -> int:
        """The n of ``Frequency:n`` (QTM takes a whole number)."""
        return max(1, round(self._spec.stream_rate_hz))

    async def start(self) -> None:
        """First connection attempt now; after that the background task keeps the stream up."""
        if self._task is not None:
            return
        await self._open_session()
        self._task = asyncio.create_task(self._supervise(), name="qtm-mocap")

    async def stop(self) -> None:
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            try:
                await task
            except asyncio.CancelledError:
                if asyncio.current_task().cancelling():  # stop() itself is being cancelled: pass it on
                    raise
        session, self._session = self._session, None
        if session is not None:
            with contextlib.suppress(Exception):
                async with asyncio.timeout(self._timeout_s):
                    await session.connection.stream_frames_stop()
            with contextlib.suppress(Exception):
                session.connection.disconnect()

    # --- connection life cycle -------------------------------------------------------------

    async def _supervise(self) -> None:
        while True:
            _raise_if_cancelling()
            if self._session is not None:
                await self._session.lost.wait()
                with contextlib.suppress(Exception):
                    self._session.connection.disconnect()
                self._session = None
                LOG.warning("QTM connection lost; reconnecting in %.1f s", self._spec.reconnect_s)
            await self._sleep(self._spec.reconnect_s)
            if await self._open_session():
                self._stats.reconnects += 1

    async def _open_session(self) -> bool:
        loop = asyncio.get_running_loop()
        lost = asyncio.Event()
        spec = self._spec

        def factory() -> _CheckedProtocol:
            return _CheckedProtocol(
                loop=loop,
                on_disconnect=lambda exc: lost.set(),
                on_event=self._on_event,
                on_malformed=self._on_malformed,
                stall_s=self._timeout_s,
            )

        try:
            async with asyncio.timeout(self._timeout_s):
                transport, protocol = await loop.create_connection(factory, spec.host, spec.port)
        except (OSError, TimeoutError) as exc:
            LOG.warning("QTM at %s:%d not reachable: %s", spec.host, spec.port, exc)
            return False
        try:
            async with asyncio.timeout(self._timeout_s):
                await self._set_up(protocol, lost)
            _raise_if_cancelling()
        except asyncio.CancelledError:
            self._session = None
            transport.abort()
            raise
        except Exception as exc:  # noqa: BLE001 - whatever went wrong, this connection is useless
            LOG.warning("QTM at %s:%d unusable: %r", spec.host, spec.port, exc)
            self._session = None
            transport.abort()
            return False
        LOG.info("QTM streaming %s at %d Hz from %s:%d", spec.body, self.stream_rate_hz, spec.host, spec.port)
        return True

    async def _set_up(self, protocol: _CheckedProtocol, lost: asyncio.Event) -> None:
        spec = self._spec
        reply = await protocol.send_command(f"version {spec.version}")
        if not isinstance(reply, bytes) or not reply.startswith(b"Version set to"):
            raise _Unusable(f"QTM did not accept protocol version {spec.version}: {reply!r}")
        connection = QRTConnection(protocol, timeout=self._timeout_s)
        body_index, capture_hz = parse_parameters(await connection.get_parameters(["general", "6d"]), spec.body)
        euler = spec.components == "6deuler"
        session = _Session(
            connection, lost, body_index, euler, frame_step=max(1, round(capture_hz / self.stream_rate_hz))
        )
        self._session = session
        await connection.stream_frames(
            frames=f"frequency:{self.stream_rate_hz}",
            components=["6deulerres" if euler else "6dres"],
            on_packet=partial(self._on_packet, session),
        )

    def _on_event(self, event: QRTEvent) -> None:
        LOG.info("QTM event %s", event.name)
        if event in RESTART_EVENTS and self._session is not None:
            self._session.last_frame = self._session.last_timestamp_us = None

    def _on_malformed(self, what: str) -> None:
        self._stats.rejected += 1
        LOG.warning("QTM sent garbage: %s", what)

    # --- frames ----------------------------------------------------------------------------

    def _on_packet(self, session: _Session, packet: QRTPacket) -> None:
        try:
            sample = self._decode(session, packet)
        except Exception as exc:  # noqa: BLE001 - a packet qtm-rt parsed but that makes no sense
            self._stats.rejected += 1
            LOG.debug("QTM frame rejected: %r", exc)
            return
        if sample is None:
            return
        self._last_delivered = (sample.frame, packet.timestamp)
        try:
            self._on_pose(sample)
        except Exception:  # noqa: BLE001 - a consumer's bug must not take the stream down
            LOG.exception("on_pose callback failed")

    def _decode(self, session: _Session, packet: QRTPacket) -> PoseSample | None:
        stats = self._stats
        stats.received += 1
        timestamp, frame = packet.timestamp, packet.framenumber
        got = packet.get_6d_euler_residual() if session.euler else packet.get_6d_residual()
        if got is None or session.body_index >= len(got[1]) or timestamp < 0:
            stats.rejected += 1
            return None
        if session.last_frame is not None and (
            frame <= session.last_frame or timestamp <= session.last_timestamp_us
        ) or (frame, timestamp) == self._last_delivered:
            stats.rejected += 1
            session.stale_run += 1
            if session.stale_run >= STALE_LIMIT:
                LOG.warning("QTM frame numbers stopped increasing; reconnecting")
                session.connection.disconnect()
            return None
        if session.last_frame is not None:
            stats.gaps += max(0, round((frame - session.last_frame) / session.frame_step) - 1)
        session.last_frame, session.last_timestamp_us, session.stale_run = frame, timestamp, 0

        position, rotation, residual = got[1][session.body_index]
        t = timestamp / 1e6
        values = (*position, *(rotation if session.euler else rotation.matrix))
        if any(math.isnan(v) for v in values):
            stats.invalid += 1
            return PoseSample.invalid(t, frame)
        heading = heading_from_euler(*rotation) if session.euler else heading_from_matrix(rotation.matrix)
        # A residual is a mean marker distance: finite and >= 0 for a tracked body.
        if not all(math.isfinite(v) for v in values) or not math.isfinite(heading) or max(
            abs(v) for v in position
        ) > MAX_POSITION_MM or not 0.0 <= residual.residual < math.inf:
            stats.rejected += 1
            return PoseSample.invalid(t, frame)
        x, y, z, heading_world = world_from_qtm(tuple(position), heading, self._spec.world_from_qtm)
        return PoseSample(t, frame, x, y, z, heading_world, residual=residual.residual / 1000.0)
