"""The daemon's mocap driver: the head body's pose from Qualisys QTM, via the qtm-rt package.

Connects with qtm-rt's protocol behind a framing check (:mod:`drivers.qtm_connect`), checks the
protocol version reply, finds the body by name in ``GetParameters General 6D``, streams 6D Euler (or
6D) with residuals at ``Frequency:n`` and hands every frame to ``on_pose`` as a :class:`PoseSample` in
the world frame and SI units. Transport ``tcp``: frames on the command connection; ``udp``: the TCP
connection stays for commands and events, and ``StreamFrames ... UDP:<port>`` brings the frames to
a UDP socket the driver owns (one Data packet per datagram, parsed with qtm-rt's packet class).
A UDP stream is locked to one source, QTM's address and the port its stream comes from: the first
source on QTM's address whose frame agrees with the frame QTM reports on the TCP connection
(``GetCurrentFrame``, within ``LOCK_TOLERANCE_S``). Datagrams from any other source are ignored and
counted (``stats.foreign``), so another process on the same host cannot steer the robot; when the
locked source goes silent for ``stream_timeout_s`` the driver reconnects and locks afresh (a stream
taken over ends in silence, then a pose timeout, never in a blind run). A background task reconnects
after ``reconnect_s`` whenever the connection drops, the stream turns out unusable, or (UDP) the
stream is silent. Nothing a server sends can raise out of the driver.

What reaches ``on_pose``: one sample per frame whose header passes the checks (the component
asked for, the body in it, timestamp >= 0, frame number and timestamp increasing within the
connection, not a repeat of the last frame delivered). A lost body (NaN) gives an invalid sample
(``stats.invalid``); a pose that is not finite, absurdly far or not a rotation, or whose residual
is negative or not finite, gives an invalid sample too and counts in ``stats.rejected``. Frames
failing the header checks, and packets that cannot be decoded, count in ``stats.rejected`` and are
not delivered; of those, a frame number equal to the last one counts in ``stats.duplicates``, an
older one in ``stats.late`` (a reordered or late datagram). Frame tracking starts afresh on every
connection and after QTM's Connected / CaptureStarted / RTfromFileStarted events, since QTM numbers
frames anew then; frame number and timestamp both going back by more than ``RESTART_BACK_S`` is such
a new measurement too (its frames may come before the event: UDP, or a fast simulation), counted in
``stats.restarts``. A frame number that jumps further ahead than the capture rate allows in the time
received, or a timestamp that does not match the frame number at the capture rate, is refused,
counted (``stats.implausible``) and logged; the frames after it are judged against the last good one.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
import xml.etree.ElementTree as ET
from collections import deque
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass, field, replace
from functools import partial
from typing import Any, Literal

from qtm_rt.packet import QRTEvent, QRTPacket

from drivers import qtm_wire as wire
from drivers.qtm_connect import CheckedConnection, connect, data_packet
from mamba_vocabulary.angles import wrap
from mamba_vocabulary.samples import ObstacleFrame, PoseSample

LOG = logging.getLogger(__name__)

NO_MORE_DATA = wire.HEADER.pack(wire.HEADER.size, wire.QRTPacketType.PacketNoMoreData.value)

MAX_POSITION_MM = 1e7  # 10 km: anything farther is not a pose in a lab
STALE_LIMIT = 20  # consecutive non-increasing or implausible frames: the stream is unusable, reconnect
LOCK_TOLERANCE_S = 1.0  # a UDP source is QTM's when its frame is this close to QTM's current frame (TCP)
VERIFY_EVERY_S = 0.5  # a source found not to be QTM's is not checked again for this long
LOCK_SETTLE_TURNS = 20  # event-loop turns for the datagrams sent before QTM's reply to arrive
MAX_CHECKS = 4  # sources checked at once
PRE_REQUEST_LISTEN_S = 0.05  # the UDP socket listens this long before the stream request (a 20 Hz sender is heard)
LOCK_BACKLOG = 64  # datagrams of the source being checked, kept to be delivered once it is QTM's
JUMP_SLACK_S = 2.0  # frame numbers may run this far ahead of the receive time (jitter, a simulation faster than real time)
TIMESTAMP_TOLERANCE_S = 0.25  # timestamp against frame number / capture rate between two frames
RESTART_BACK_S = 1.0  # frame number and timestamp both this far back: a new measurement, not a late frame
WARN_EVERY_S = 1.0  # refused streams are logged at most this often
CONTEST_QUIET_S = 5.0  # after two sources sent QTM's frames, no source is locked until this long without
# Events after which QTM numbers frames afresh (a new measurement or playback).
RESTART_EVENTS = {QRTEvent.EventConnected, QRTEvent.EventCaptureStarted, QRTEvent.EventRTfromFileStarted}


@dataclass(frozen=True)
class QtmTransformSpec:
    """World frame from QTM's frame: p_world = Rz(yaw) * p_qtm + translation (SI units)."""

    translation_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_deg: float = 0.0


@dataclass(frozen=True)
class QtmDriverSpec:
    """What the driver needs to know: where QTM is, which body, how to stream it (the application builds it from
    the lab file's ``qtm`` section, :func:`mamba_core.driver_specs.qtm_driver_spec`)."""

    host: str = "127.0.0.1"
    port: int = 22223
    body: str = "mamba_head"
    version: str = "1.25"
    stream_rate_hz: float = 10.0
    components: Literal["6deuler", "6d"] = "6deuler"
    transport: Literal["tcp", "udp"] = "tcp"
    udp_port: int | None = None  # the driver's UDP port; None: any free one
    world_from_qtm: QtmTransformSpec = QtmTransformSpec()
    reconnect_s: float = 1.0
    obstacle_bodies: tuple[str, ...] = ()  # further 6D bodies streamed with the robot's: obstacles (issue 26)


@dataclass
class QtmStats:
    received: int = 0  # data packets
    invalid: int = 0  # frames with the body lost (NaN)
    rejected: int = 0  # undecodable, non-finite, frame number not increasing, absurd timestamps
    duplicates: int = 0  # of the rejected: the frame number of the last frame again
    late: int = 0  # of the rejected: an older frame number (reordered or late)
    gaps: int = 0  # capture frames missing between consecutive frames of the stream
    reconnects: int = 0  # sessions opened by the background task after the first attempt
    stream_timeouts: int = 0  # UDP streams that went silent (the driver reconnected)
    foreign: int = 0  # UDP datagrams not from the source of QTM's stream (ignored)
    implausible: int = 0  # of the rejected: frame-number jumps and timestamps the capture rate cannot explain
    restarts: int = 0  # new measurements seen in the numbering (frame number and timestamp restarted)
    contested: int = 0  # UDP: another source sent frames as plausible as the locked one's (taken over?)


class _Unusable(Exception):
    """The server answered, but not in a way the driver can stream from."""


def world_from_qtm(
    position_mm: tuple[float, float, float], heading_qtm: float, transform: QtmTransformSpec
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
    r = wire.rotation_from_euler(roll_deg, pitch_deg, yaw_deg)
    return math.atan2(r[1][0], r[0][0])


def parse_parameters(text: bytes | str, body: str, others: tuple[str, ...] = ()) -> tuple[int, float, tuple[int, ...]]:
    """Index of ``body`` among QTM's 6D bodies, the capture frequency (Hz) and the indices of ``others`` (each
    must be a body too), from the XML."""
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise _Unusable(f"GetParameters reply is not XML: {exc}") from None
    names = [(name.text or "").strip() for name in root.findall("The_6D/Body/Name")]
    for name in (body, *others):
        if name not in names:
            raise _Unusable(f"rigid body {name!r} is not defined in QTM (bodies: {names})")
    try:
        frequency = float(root.findtext("General/Frequency", ""))
    except ValueError:
        raise _Unusable("GetParameters General has no capture frequency") from None
    if not math.isfinite(frequency) or frequency <= 0:
        raise _Unusable(f"capture frequency {frequency} is not usable")
    return names.index(body), frequency, tuple(names.index(name) for name in others)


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

    connection: CheckedConnection
    lost: asyncio.Event
    body_index: int
    euler: bool
    frame_step: int  # capture frames between two streamed frames
    capture_hz: float
    obstacle_indices: tuple[int, ...] = ()  # of the lab's obstacle bodies, in QTM's body list
    udp: asyncio.DatagramTransport | None = None
    last_arrival: float = 0.0  # monotonic time of the last datagram from the locked source (UDP)
    last_frame: int | None = None
    last_timestamp_us: int | None = None
    last_received: float = 0.0  # monotonic time of the last frame accepted
    stale_run: int = 0
    requested: bool = False  # (UDP) QTM has been asked for the stream: datagrams before are none of its
    provisional: bool = False  # (UDP) the source is locked, its check against QTM's current frame pending
    heard: tuple[str, int] | None = None  # (UDP) the first source on QTM's address heard from
    others: bool = False  # (UDP) a second one has been heard: every lock waits for its check
    source: tuple[str, int] | None = None  # (UDP) the locked source of QTM's stream
    checks: dict[tuple[str, int], "_SourceCheck"] = field(default_factory=dict)  # (UDP) sources being checked
    refused: dict[tuple[str, int], float] = field(default_factory=dict)  # (UDP) sources found not QTM's, and when

    def close(self) -> None:
        for check in self.checks.values():
            check.task.cancel()
        with contextlib.suppress(Exception):
            self.connection.disconnect()
        if self.udp is not None:
            self.udp.close()


@dataclass
class _SourceCheck:
    """A UDP source on QTM's address being compared with QTM's current frame: its newest frame and its
    latest datagrams, delivered if it turns out to be QTM's."""

    newest: tuple[int, int]  # frame number, timestamp (us)
    task: asyncio.Task[None]
    backlog: deque[bytes] = field(default_factory=lambda: deque(maxlen=LOCK_BACKLOG))


class _UdpFrames(asyncio.DatagramProtocol):
    """The driver's UDP socket: every datagram goes to ``on_datagram`` with its source (address, port)."""

    def __init__(self, on_datagram: Callable[[bytes, tuple[str, int]], None]) -> None:
        self._on_datagram = on_datagram

    def datagram_received(self, data: bytes, addr: tuple[Any, ...]) -> None:
        self._on_datagram(data, (addr[0], addr[1]))


class QtmMocap:
    """Poses of the head body from QTM; ``on_pose`` gets every frame, valid or not."""

    def __init__(
        self,
        spec: QtmDriverSpec,
        on_pose: Callable[[PoseSample], None],
        *,
        on_obstacles: Callable[[ObstacleFrame], None] | None = None,
        timeout_s: float = 5.0,
        stream_timeout_s: float | None = None,
        sleep: Callable[[float], Awaitable[None]] = asyncio.sleep,
    ) -> None:
        self._spec = spec
        self._on_pose = on_pose
        self._on_obstacles = on_obstacles
        self._obstacles: ObstacleFrame | None = None  # of the frame being decoded
        self._timeout_s = timeout_s
        # UDP: no datagram this long means the stream is gone (default: ten stream periods, >= 1 s)
        self._stream_timeout_s = stream_timeout_s or max(1.0, 10.0 / self.stream_rate_hz)
        self._sleep = sleep
        self._stats = QtmStats()
        self._session: _Session | None = None
        self._task: asyncio.Task[None] | None = None
        self._last_delivered: tuple[int, int] | None = None  # (frame, timestamp) across sessions
        self._warned: dict[str, float] = {}  # what was last logged as refused, and when
        self._contested_at = -math.inf  # monotonic time two UDP sources last sent QTM's frames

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

    @property
    def udp_port(self) -> int | None:
        """The port of the driver's UDP socket while a UDP stream is up."""
        session = self._session
        if session is None or session.udp is None:
            return None
        port: int = session.udp.get_extra_info("sockname")[1]
        return port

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
                current = asyncio.current_task()
                if current is not None and current.cancelling():  # stop() itself is being cancelled: pass it on
                    raise
        session, self._session = self._session, None
        if session is not None:
            with contextlib.suppress(Exception):
                async with asyncio.timeout(self._timeout_s):
                    await session.connection.stream_frames_stop()
            session.close()

    # --- connection life cycle -------------------------------------------------------------

    async def _supervise(self) -> None:
        while True:
            _raise_if_cancelling()
            if self._session is not None:
                await self._watch(self._session)
                self._session.close()
                self._session = None
                LOG.warning("QTM connection lost; reconnecting in %.1f s", self._spec.reconnect_s)
            await self._sleep(self._spec.reconnect_s)
            if await self._open_session():
                self._stats.reconnects += 1

    async def _watch(self, session: _Session) -> None:
        """Until the connection is lost or (UDP) the stream has been silent for ``stream_timeout_s``."""
        if session.udp is None:
            await session.lost.wait()
            return
        while not session.lost.is_set():
            silent = time.monotonic() - session.last_arrival
            if silent > self._stream_timeout_s:
                self._stats.stream_timeouts += 1
                LOG.warning("QTM UDP stream silent for %.1f s", silent)
                return
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(self._stream_timeout_s - silent + 0.01):
                    await session.lost.wait()

    async def _open_session(self) -> bool:
        spec = self._spec
        lost = asyncio.Event()
        connection = await connect(
            spec.host, spec.port, spec.version, on_event=self._on_event, on_disconnect=lambda exc: lost.set(),
            timeout=self._timeout_s, on_malformed=self._on_malformed,
        )
        if connection is None:
            return False
        try:
            async with asyncio.timeout(self._timeout_s):
                await self._set_up(connection, lost)
            _raise_if_cancelling()
        except asyncio.CancelledError:
            self._drop_session(connection)
            raise
        except Exception as exc:  # noqa: BLE001 - whatever went wrong, this connection is useless
            LOG.warning("QTM at %s:%d unusable: %r", spec.host, spec.port, exc)
            self._drop_session(connection)
            return False
        LOG.info("QTM streaming %s at %d Hz over %s from %s:%d", spec.body, self.stream_rate_hz,
                 spec.transport.upper(), spec.host, spec.port)
        return True

    def _drop_session(self, connection: CheckedConnection) -> None:
        session, self._session = self._session, None
        if session is not None:
            session.close()
        with contextlib.suppress(Exception):
            connection.disconnect()

    async def _set_up(self, connection: CheckedConnection, lost: asyncio.Event) -> None:
        spec = self._spec
        parameters = await connection.get_parameters(["general", "6d"])
        body_index, capture_hz, obstacle_indices = parse_parameters(parameters, spec.body, spec.obstacle_bodies)
        euler = spec.components == "6deuler"
        session = _Session(connection, lost, body_index, euler,
                           frame_step=max(1, round(capture_hz / self.stream_rate_hz)), capture_hz=capture_hz,
                           obstacle_indices=obstacle_indices)
        frames, components = f"frequency:{self.stream_rate_hz}", ["6deulerres" if euler else "6dres"]
        try:
            if spec.transport == "tcp":
                await connection.stream_frames(frames=frames, components=components,
                                               on_packet=partial(self._on_packet, session))
            else:
                session.udp, _ = await asyncio.get_running_loop().create_datagram_endpoint(
                    lambda: _UdpFrames(partial(self._on_datagram, session)),
                    local_addr=(connection.local_host, spec.udp_port or 0))
                session.last_arrival = time.monotonic()
                # A moment to hear who sends before QTM is asked to: a source heard then is not QTM's stream,
                # and no source is locked before QTM vouches for it.
                await asyncio.sleep(PRE_REQUEST_LISTEN_S)
                session.requested = True
                await connection.stream_frames_udp(frames, session.udp.get_extra_info("sockname")[1], components)
        except BaseException:
            session.close()  # its UDP socket too
            raise
        self._session = session  # connected only once QTM took the stream request

    def _on_event(self, event: QRTEvent) -> None:
        LOG.info("QTM event %s", event.name)
        if event in RESTART_EVENTS:  # numbered afresh: the new measurement's frames repeat numbers and times
            self._last_delivered = None
            if self._session is not None:
                self._session.last_frame = self._session.last_timestamp_us = None

    def _on_malformed(self, what: str) -> None:
        self._stats.rejected += 1
        LOG.warning("QTM sent garbage: %s", what)

    # --- frames ----------------------------------------------------------------------------

    def _warn(self, what: str, message: str, *args: object) -> None:
        """A warning about refused frames, at most every WARN_EVERY_S per kind (a flood is one line a second)."""
        now = time.monotonic()
        if now - self._warned.get(what, -math.inf) >= WARN_EVERY_S:
            self._warned[what] = now
            LOG.warning(message, *args)

    def _on_datagram(self, session: _Session, datagram: bytes, source: tuple[str, int]) -> None:
        if source == session.source:
            self._on_stream_datagram(session, datagram)
            if session.provisional:  # its newest frame, for the check under way
                self._check_source(session, datagram, source)
            return
        if datagram == NO_MORE_DATA:  # what QTM sends before the first frame: nothing to judge
            return
        on_qtm_host = source[0] == session.connection.peer_host
        if on_qtm_host and (not session.requested or session.heard not in (None, source)):
            session.others = True  # sent before QTM was asked for frames, or a second source
        if on_qtm_host and session.requested:
            session.heard = session.heard or source
            if session.provisional and source != session.source:
                self._check_source(session, datagram, source)
                return
            if session.source is None and time.monotonic() - self._contested_at >= CONTEST_QUIET_S:
                if not session.others and not session.checks:
                    # The only source QTM's host has sent from: its stream, at once (a simulation in lockstep
                    # meets no extra delay); the check against QTM's current frame follows, and a source
                    # that fails it is dropped.
                    session.source, session.provisional = source, True
                    self._on_stream_datagram(session, datagram)
                    self._check_source(session, datagram, source)
                else:
                    self._check_source(session, datagram, source)
                return
            if session.source is not None:
                self._check_contest(session, datagram, source)
        self._stats.foreign += 1
        self._warn("foreign", "QTM UDP: datagrams from %s:%d ignored: not the source of QTM's stream (%s)",
                   source[0], source[1], "%s:%d" % session.source if session.source else "none locked")

    def _check_source(self, session: _Session, datagram: bytes, source: tuple[str, int]) -> None:
        """Check this source's newest frame against QTM's current frame (asked on TCP); until it passes, keep its
        latest datagrams (a provisionally locked source: they are delivered meanwhile)."""
        try:
            packet = data_packet(datagram)
        except Exception:  # noqa: BLE001 - undecodable: nothing to check it with
            packet = None
        check = session.checks.get(source)
        if check is not None:
            if not session.provisional:
                check.backlog.append(datagram)
            if packet is not None and packet.framenumber > check.newest[0]:
                check.newest = (packet.framenumber, packet.timestamp)
            return
        now = time.monotonic()
        if packet is None or len(session.checks) >= MAX_CHECKS or now - session.refused.get(source, -math.inf) < VERIFY_EVERY_S:
            if source != session.source:
                self._stats.foreign += 1
            return
        check = _SourceCheck((packet.framenumber, packet.timestamp), asyncio.ensure_future(self._lock_if_qtm(session, source)))
        if not session.provisional:
            check.backlog.append(datagram)
        session.checks[source] = check

    async def _lock_if_qtm(self, session: _Session, source: tuple[str, int]) -> None:
        try:
            current = await session.connection.current_frame(["6d"])
        except Exception as exc:  # noqa: BLE001 - no answer: check again at a later datagram
            LOG.debug("QTM GetCurrentFrame failed: %r", exc)
            current = None
        check = session.checks[source]
        tolerance_frames = LOCK_TOLERANCE_S * session.capture_hz + session.frame_step

        def matches(current: QRTPacket) -> bool:
            frame, timestamp = check.newest
            return bool(abs(current.framenumber - frame) <= tolerance_frames
                        and abs(current.timestamp - timestamp) <= LOCK_TOLERANCE_S * 1e6)

        for _ in range(LOCK_SETTLE_TURNS):  # datagrams sent before the reply may still wait in the socket
            if current is None or matches(current):
                break
            await asyncio.sleep(0)
        del session.checks[source]
        provisional = session.provisional and session.source == source
        if (current is None or not matches(current)) and provisional:  # QTM has no such frame: not its stream
            LOG.error("QTM UDP: the stream from %s:%d is not QTM's (its frame %d, QTM's %s): dropped", *source,
                      check.newest[0], "none" if current is None else current.framenumber)
            session.source, session.provisional, session.last_frame, session.others = None, False, None, True
            session.refused[source] = time.monotonic()
            return
        if current is None:  # QTM has no frame to compare with: checked again at a later datagram
            self._stats.foreign += len(check.backlog)
            return
        if not matches(current):
            self._stats.foreign += len(check.backlog)
            if len(session.refused) >= LOCK_BACKLOG:  # many ports: forget the oldest
                del session.refused[min(session.refused, key=session.refused.__getitem__)]
            session.refused[source] = time.monotonic()
            frame, timestamp = check.newest
            self._warn("refused", "QTM UDP: %s:%d sends frame %d at %.3f s, QTM is at frame %d at %.3f s: not "
                       "QTM's stream, ignored", source[0], source[1], frame, timestamp / 1e6, current.framenumber,
                       current.timestamp / 1e6)
            return
        if provisional:
            session.provisional = False
            LOG.info("QTM UDP stream from %s:%d confirmed", *source)
            return
        locked = session.source  # None after a contest (the session is lost then)
        if session.provisional and locked is not None:  # QTM vouches for this one, not (yet) for the provisional one
            LOG.error("QTM UDP: %s:%d sends QTM's frames, not %s:%d: locked to it instead", *source, *locked)
            session.refused[locked] = time.monotonic()
            session.source, session.provisional, session.last_frame = None, False, None
        if session.source is not None or time.monotonic() - self._contested_at < CONTEST_QUIET_S or session.lost.is_set():
            self._stats.foreign += len(check.backlog)
            return
        session.source = source
        LOG.info("QTM UDP stream locked to %s:%d", *source)
        for datagram in check.backlog:
            self._on_stream_datagram(session, datagram)

    def _check_contest(self, session: _Session, datagram: bytes, source: tuple[str, int]) -> None:
        """A datagram from another port of QTM's host while a source is locked: if its frame is as plausible
        as the stream's, either may be the impostor. The session ends, and no source is locked again until
        CONTEST_QUIET_S pass without this: no poses (the daemon's pose timeouts stop the run), never a
        stream that may be someone else's."""
        locked = session.source
        if locked is None or session.last_frame is None:
            return
        try:
            packet = data_packet(datagram)
        except Exception:  # noqa: BLE001 - undecodable: not a frame at all
            return
        if packet is None or abs(packet.framenumber - session.last_frame) > (
                LOCK_TOLERANCE_S * session.capture_hz + session.frame_step):
            return
        self._stats.contested += 1
        self._contested_at = time.monotonic()
        LOG.error("QTM UDP: %s:%d sends frames as plausible as the locked stream's (%s:%d): the stream may be taken "
                  "over; no poses until %.0f s without this", source[0], source[1], *locked, CONTEST_QUIET_S)
        session.source = None  # nothing more from either
        session.lost.set()

    def _on_stream_datagram(self, session: _Session, datagram: bytes) -> None:
        session.last_arrival = time.monotonic()
        try:
            packet = data_packet(datagram)
        except Exception as exc:  # noqa: BLE001 - qtm-rt could not parse it: one bad datagram
            packet = None
            LOG.debug("QTM datagram undecodable: %r", exc)
        if packet is not None:
            self._on_packet(session, packet)
        elif datagram != NO_MORE_DATA:  # sent before the first frame: no garbage
            self._on_malformed(f"a UDP datagram that is not one Data packet ({len(datagram)} bytes)")

    def _on_packet(self, session: _Session, packet: QRTPacket) -> None:
        try:
            sample = self._decode(session, packet)
        except Exception as exc:  # noqa: BLE001 - a packet qtm-rt parsed but that makes no sense
            self._stats.rejected += 1
            LOG.debug("QTM frame rejected: %r", exc)
            return
        if sample is None:
            self._obstacles = None
            return
        self._last_delivered = (sample.frame, packet.timestamp)
        obstacles, self._obstacles = self._obstacles, None
        if obstacles is not None and self._on_obstacles is not None:  # first: the pose's guidance sees them
            try:
                self._on_obstacles(obstacles)
            except Exception:  # noqa: BLE001 - a consumer's bug must not take the stream down
                LOG.exception("on_obstacles callback failed")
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
        now = time.monotonic()
        # The last accepted frame and its timestamp: both are set together, so last_us is known wherever
        # last_frame is (last_frame alone is cleared when the locked UDP source changes).
        last_frame, last_us = session.last_frame, session.last_timestamp_us
        if (last_frame is not None and last_us is not None and frame < last_frame
                and timestamp < last_us - RESTART_BACK_S * 1e6):
            stats.restarts += 1
            LOG.info("QTM numbers frames afresh (frame %d at %.3f s after frame %d at %.3f s): a new measurement",
                     frame, timestamp / 1e6, last_frame, last_us / 1e6)
            session.last_frame = session.last_timestamp_us = last_frame = last_us = None
        if last_frame is not None and last_us is not None and (
            frame <= last_frame or timestamp <= last_us
        ) or (frame, timestamp) == self._last_delivered:
            stats.rejected += 1
            if last_frame is not None and frame == last_frame or (frame, timestamp) == self._last_delivered:
                stats.duplicates += 1
            elif last_frame is not None and frame < last_frame:
                stats.late += 1
            session.stale_run += 1
            if session.stale_run >= STALE_LIMIT:
                LOG.warning("QTM frame numbers stopped increasing; reconnecting")
                session.lost.set()
            return None
        if last_frame is not None and last_us is not None:
            problem = _jump_problem(session, frame, timestamp, now, last_frame, last_us)
            if problem is not None:
                stats.rejected += 1
                stats.implausible += 1
                self._warn("implausible", "QTM frame refused: %s", problem)
                session.stale_run += 1
                if session.stale_run >= STALE_LIMIT:
                    LOG.warning("QTM frames keep jumping; reconnecting")
                    session.lost.set()
                return None
            stats.gaps += max(0, round((frame - last_frame) / session.frame_step) - 1)
        session.last_frame, session.last_timestamp_us, session.stale_run = frame, timestamp, 0
        session.last_received = now

        t = timestamp / 1e6
        if session.obstacle_indices:  # the obstacle bodies of a frame that passed the checks, the robot's lost or not
            self._obstacles = ObstacleFrame(t, frame, tuple(self._obstacle_position(got[1], k)
                                                            for k in session.obstacle_indices))
        position, rotation, residual = got[1][session.body_index]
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


    def _obstacle_position(self, bodies: Sequence[Any], index: int) -> tuple[float, float] | None:
        """One obstacle body of a frame, world x, y (m); None if not tracked, not finite or absurdly far."""
        if index >= len(bodies):
            return None
        position = bodies[index][0]
        if not all(math.isfinite(v) for v in position) or max(abs(v) for v in position) > MAX_POSITION_MM:
            return None
        x, y, _, _ = world_from_qtm((float(position[0]), float(position[1]), float(position[2])), 0.0,
                                    self._spec.world_from_qtm)
        return x, y


def _jump_problem(session: _Session, frame: int, timestamp: int, now: float, last_frame: int,
                  last_us: int) -> str | None:
    """Why a frame after the last accepted one of ``session`` (``last_frame`` at ``last_us``) cannot be
    QTM's next (None: it can)."""
    frames = frame - last_frame
    capture_s = frames / session.capture_hz
    received_s = now - session.last_received
    if capture_s > received_s + JUMP_SLACK_S:
        return (f"frame number jumped {frames} ({capture_s:.1f} s of capture) in {received_s:.1f} s received, "
                f"from {last_frame} to {frame}")
    stamped_s = (timestamp - last_us) / 1e6
    if abs(stamped_s - capture_s) > TIMESTAMP_TOLERANCE_S + 0.01 * capture_s:
        return f"timestamp advanced {stamped_s:.3f} s over {frames} frames ({capture_s:.3f} s at {session.capture_hz:g} Hz)"
    return None
