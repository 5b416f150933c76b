"""The emulated QTM real-time server: the plant's head-marker pose as Qualisys QTM would stream it.

TCP (little-endian protocol), several clients at once, each with its own StreamFrames settings,
over its TCP connection or to a UDP port. The simulator drives it: ``publish(t, pose)`` is one
capture frame at simulated time t; the server has no timer of its own, so it runs in lockstep on a
simulated clock as well as in real time. Noise, dropouts and latency come from the scenario's
``sim.mocap`` settings and a seeded RNG, so a run is reproducible.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from mamba_hil.config.lab import QtmSpec, QtmTransform
from mamba_hil.config.scenario import MocapSim
from sim_plant import qtm_codec as codec
from sim_plant.qtm_codec import BodyPose, Component, Event, PacketType, StreamRequest

LOG = logging.getLogger(__name__)

PARAMETER_SECTIONS = {
    "all", "general", "3d", "6d", "analog", "force", "gazevector", "eyetracker", "image",
    "skeleton", "skeleton:global", "calibration",
}
MAX_CLIENT_BACKLOG = 4 << 20  # bytes queued for one TCP client before it is dropped as too slow
QTM_VERSION_REPLY = "QTM Version is 2.17 (build 4000), mamba-hil emulator"


def qtm_from_world(
    pose: tuple[float, float, float, float], transform: QtmTransform
) -> tuple[np.ndarray, float]:
    """A world pose (x, y, z m, heading rad) in QTM's frame: position in mm, heading in rad.

    Inverse of the lab transform p_world = Rz(yaw) p_qtm + translation.
    """
    x, y, z, heading = pose
    yaw = math.radians(transform.yaw_deg)
    tx, ty, tz = transform.translation_m
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy = x - tx, y - ty
    position_m = np.array([c * dx + s * dy, -s * dx + c * dy, z - tz])
    return position_m * 1000.0, heading - yaw


def _checked_pose(pose: object) -> tuple[float, float, float, float] | None:
    """The pose as four finite floats; anything else from the plant is a lost body."""
    if pose is None:
        return None
    try:
        values = tuple(float(v) for v in pose)  # type: ignore[union-attr]
    except (TypeError, ValueError):
        values = ()
    if len(values) != 4 or not all(math.isfinite(v) for v in values):
        LOG.warning("QTM emulator: unusable head pose %r, sent as a lost body", pose)
        return None
    return values  # type: ignore[return-value]


def _yaw_matrix(angle: float) -> np.ndarray:
    """The rotation by ``angle`` (rad) about z: the body of a planar robot (a hundred a second, where
    scipy's Rotation costs ten times as much)."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array(((c, -s, 0.0), (s, c, 0.0), (0.0, 0.0, 1.0)))


@dataclass
class _Frame:
    number: int
    timestamp_us: int
    bodies: list[BodyPose | None]
    due_t: float
    encoded: dict[tuple[Component, ...], bytes] = field(default_factory=dict)

    def packet(self, components: tuple[Component, ...]) -> bytes:
        if components not in self.encoded:
            parts = [codec.sixd_component(kind, self.bodies) for kind in components]
            self.encoded[components] = codec.data(self.timestamp_us, self.number, parts)
        return self.encoded[components]


@dataclass
class _Stream:
    divisor: int
    components: tuple[Component, ...]
    udp_target: tuple[str, int] | None


class _Client:
    def __init__(self, writer: asyncio.StreamWriter) -> None:
        self.writer = writer
        self.handler = asyncio.current_task()  # the connection's _serve task
        self.version = (1, 25)
        self.stream: _Stream | None = None
        peer = writer.get_extra_info("peername")
        self.host = peer[0] if peer else "127.0.0.1"

    def send(self, data: bytes) -> None:
        if self.writer.is_closing():
            return
        if self.writer.transport.get_write_buffer_size() > MAX_CLIENT_BACKLOG:
            LOG.warning("QTM emulator: dropping client %s, it does not read its stream", self.host)
            self.writer.transport.abort()
            return
        self.writer.write(data)


class QtmServer:
    """Emulated QTM. ``qtm_spec``: lab ``qtm`` section; ``mocap_sim``: scenario ``sim.mocap``.

    ``other_bodies`` are further rigid bodies of the QTM project, listed before the head body and
    never tracked (sent as NaN), so that clients must select the head body by name.
    """

    def __init__(
        self,
        qtm_spec: QtmSpec,
        mocap_sim: MocapSim,
        seed: int = 0,
        *,
        other_bodies: Sequence[str] = (),
    ) -> None:
        self._spec = qtm_spec
        self._sim = mocap_sim
        self._rng = np.random.default_rng(seed)
        self._body_names = [*other_bodies, qtm_spec.body]
        self._port = qtm_spec.port
        self._frame_number = 0
        self._pending: deque[_Frame] = deque()
        self._latest: _Frame | None = None
        self._clients: set[_Client] = set()
        self._state = Event.CONNECTED
        self._server: asyncio.Server | None = None
        self._udp: asyncio.DatagramTransport | None = None

    @property
    def port(self) -> int:
        """The TCP port; the one actually bound once started (qtm_spec.port 0 picks a free one)."""
        return self._port

    @property
    def frames_published(self) -> int:
        return self._frame_number

    async def start(self) -> None:
        if self._udp is None:
            loop = asyncio.get_running_loop()
            self._udp, _ = await loop.create_datagram_endpoint(
                asyncio.DatagramProtocol, local_addr=(self._spec.host, 0)
            )
        await self._listen()

    async def set_available(self, available: bool) -> None:
        """Take the server off the network (listener and all connections closed) or bring it back
        on the same port; frame numbering and the RNG carry on, as for a QTM restart seen by clients."""
        if available:
            await self._listen()
            return
        server, self._server = self._server, None
        if server is not None:
            server.close()
        clients = list(self._clients)
        for client in clients:
            client.writer.transport.abort()
        self._clients.clear()
        if server is not None:
            await server.wait_closed()
        # Let each connection's handler see its abort and end, rather than be cancelled later by
        # the event loop's shutdown (which Python 3.11's streams report with a traceback).
        handlers = [c.handler for c in clients if c.handler is not asyncio.current_task()]
        await asyncio.gather(*handlers, return_exceptions=True)

    async def stop(self) -> None:
        """Say goodbye as QTM does (event QTM shutting down), then close everything."""
        self.emit_event(Event.QTM_SHUTTING_DOWN)
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(1.0):
                await self.drain()
        await self.set_available(False)
        if self._udp is not None:
            self._udp.close()
            self._udp = None

    def emit_event(self, value: Event) -> None:
        """A QTM state change (capture started/stopped, ...): sent to every client, kept for GetState."""
        if value not in (Event.QTM_SHUTTING_DOWN, Event.CAPTURE_SAVED, Event.CAMERA_SETTINGS_CHANGED):
            self._state = value
        packet = codec.event(value)
        for client in list(self._clients):
            client.send(packet)

    def publish(self, t: float, pose: tuple[float, float, float, float] | None, extra_latency_s: float = 0.0) -> None:
        """One capture frame at simulated time t (s): the head body's world pose, or None if lost.

        Frames leave once publish() has been called with t >= t_capture + latency (the scenario's,
        plus ``extra_latency_s`` for this frame: a latency spike); each goes to every streaming client
        whose rate selects its frame number. Frames leave in capture order: a frame is never overtaken.
        """
        if not math.isfinite(t):
            LOG.warning("QTM emulator: ignoring a capture frame at non-finite time %r", t)
            return
        self._frame_number += 1
        head = self._observe(pose)
        bodies: list[BodyPose | None] = [None] * (len(self._body_names) - 1) + [head]
        due = t + self._sim.latency_s + max(0.0, extra_latency_s)
        if self._pending:
            due = max(due, self._pending[-1].due_t)
        self._pending.append(_Frame(self._frame_number, round(t * 1e6), bodies, due))
        while self._pending and self._pending[0].due_t <= t + 1e-9:
            self._release(self._pending.popleft())

    async def drain(self) -> None:
        """Wait until everything sent so far has been handed to the sockets."""
        for client in list(self._clients):
            with contextlib.suppress(ConnectionError, OSError):
                await client.writer.drain()

    # --- capture model ---------------------------------------------------------------------

    def _observe(self, pose: tuple[float, float, float, float] | None) -> BodyPose | None:
        """What the cameras report: QTM frame and units, plus noise; None for a lost body."""
        # Draw the same numbers every frame so the noise sequence does not depend on dropouts.
        dropped = self._rng.random() < self._sim.dropout_probability
        noise_mm = self._rng.normal(size=3) * self._sim.position_noise_m * 1000.0
        noise_deg = self._rng.normal() * self._sim.heading_noise_deg
        pose = _checked_pose(pose)
        if pose is None or dropped:
            return None
        position_mm, heading = qtm_from_world(pose, self._spec.world_from_qtm)
        rotation = _yaw_matrix(heading + math.radians(noise_deg))
        position = position_mm + noise_mm
        return BodyPose((float(position[0]), float(position[1]), float(position[2])), rotation,
                        residual_mm=self._sim.position_noise_m * 1000.0)

    def _release(self, frame: _Frame) -> None:
        self._latest = frame
        for client in list(self._clients):
            stream = client.stream
            if stream is not None and frame.number % stream.divisor == 0:
                self._send_stream(client, stream, frame.packet(stream.components))

    def _send_stream(self, client: _Client, stream: _Stream, data: bytes) -> None:
        if stream.udp_target is None:
            client.send(data)
        elif self._udp is not None:
            self._udp.sendto(data, stream.udp_target)

    # --- network ---------------------------------------------------------------------------

    async def _listen(self) -> None:
        if self._server is not None:
            return
        self._server = await asyncio.start_server(self._serve, self._spec.host, self._port)
        self._port = self._server.sockets[0].getsockname()[1]

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        client = _Client(writer)
        self._clients.add(client)
        client.send(codec.command(codec.WELCOME))
        try:
            while True:
                size, kind = codec.HEADER.unpack(await reader.readexactly(codec.HEADER.size))
                if not codec.HEADER.size <= size <= codec.MAX_PACKET:
                    LOG.warning("QTM emulator: client %s sent a packet of size %d; closing", client.host, size)
                    break
                payload = await reader.readexactly(size - codec.HEADER.size)
                if kind == PacketType.COMMAND:
                    self._on_command(client, payload.rstrip(b"\0").decode("ascii", "replace"))
                elif kind == PacketType.XML:
                    client.send(codec.error("Setting parameters failed: the emulator's settings are fixed"))
                else:
                    client.send(codec.error(f"Unexpected packet type {kind}"))
        except (asyncio.IncompleteReadError, ConnectionError, OSError):
            pass
        finally:
            self._clients.discard(client)
            writer.close()

    def _on_command(self, client: _Client, text: str) -> None:
        words = text.split()
        if not words:
            client.send(codec.error("Parse error"))
            return
        name, args = words[0].lower(), words[1:]
        handler = {
            "version": self._cmd_version,
            "byteorder": self._cmd_byte_order,
            "getstate": self._cmd_get_state,
            "qtmversion": self._cmd_qtm_version,
            "getparameters": self._cmd_get_parameters,
            "getcurrentframe": self._cmd_get_current_frame,
            "streamframes": self._cmd_stream_frames,
        }.get(name)
        if handler is None:
            client.send(codec.error(f"Command not supported by the emulator: {words[0]}"))
            return
        handler(client, args)

    def _cmd_version(self, client: _Client, args: list[str]) -> None:
        if not args:
            client.send(codec.command("Version is {}.{}".format(*client.version)))
            return
        version = codec.parse_version(args[0])
        if version is None:
            client.send(codec.error("Parse error"))
        elif not codec.version_supported(version):
            lo, hi = codec.OLDEST_VERSION, codec.NEWEST_VERSION
            client.send(codec.error(f"Version NOT supported: use {lo[0]}.{lo[1]} to {hi[0]}.{hi[1]}"))
        else:
            client.version = version
            client.send(codec.command("Version set to {}.{}".format(*version)))

    def _cmd_byte_order(self, client: _Client, args: list[str]) -> None:
        if args and args[0].lower() == "bigendian":
            client.send(codec.error("The emulator speaks little endian only"))
        else:
            client.send(codec.command("Byte order is little endian"))

    def _cmd_get_state(self, client: _Client, args: list[str]) -> None:
        client.send(codec.event(self._state))

    def _cmd_qtm_version(self, client: _Client, args: list[str]) -> None:
        client.send(codec.command(QTM_VERSION_REPLY))

    def _cmd_get_parameters(self, client: _Client, args: list[str]) -> None:
        sections = {a.lower() for a in args}
        if not sections or not sections <= PARAMETER_SECTIONS:
            client.send(codec.error("Parse error"))
            return
        if "all" in sections:
            sections |= {"general", "6d"}
        text = codec.parameters_xml(client.version, sections, self._sim.capture_rate_hz, self._body_names)
        client.send(codec.xml(text))

    def _cmd_get_current_frame(self, client: _Client, args: list[str]) -> None:
        try:
            request = codec.parse_stream_frames(["allframes", *args])
        except ValueError as exc:
            client.send(codec.error(str(exc)))
            return
        if self._latest is None:
            client.send(codec.no_more_data())
        else:
            client.send(self._latest.packet(request.components))

    def _cmd_stream_frames(self, client: _Client, args: list[str]) -> None:
        if args and args[0].lower() == "stop":
            client.stream = None
            return
        try:
            request = codec.parse_stream_frames(args)
        except ValueError as exc:
            client.send(codec.error(str(exc)))
            return
        stream = _Stream(self._divisor(request), request.components, self._udp_target(client, request))
        client.stream = stream
        # A live QTM sends the next frame within one capture period; without a clock of its own the
        # emulator answers at once with the latest frame, or NoMoreData before the first one.
        if self._latest is None:
            self._send_stream(client, stream, codec.no_more_data())
        else:
            self._send_stream(client, stream, self._latest.packet(stream.components))

    def _divisor(self, request: StreamRequest) -> int:
        if request.divisor is not None:
            return request.divisor
        assert request.frequency_hz is not None
        return max(1, round(self._sim.capture_rate_hz / request.frequency_hz))

    @staticmethod
    def _udp_target(client: _Client, request: StreamRequest) -> tuple[str, int] | None:
        if request.udp_port is None:
            return None
        return (request.udp_host or client.host, request.udp_port)
