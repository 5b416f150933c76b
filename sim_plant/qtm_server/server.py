"""The emulated QTM real-time server: the plant's head body as Qualisys QTM would stream it.

TCP (little-endian protocol), several clients at once, each with its own StreamFrames settings,
over its TCP connection or to a UDP port (loopback, or an address the sim config allows). The
simulator drives it: ``publish(t, pose)`` is one capture frame at simulated time t; the server has
no frame clock of its own, so it runs in lockstep on a simulated clock as well as in real time.
Noise and dropouts come from :mod:`sim_plant.mocap_noise`, latency from the scenario's
``sim.mocap``: a run is reproducible.

Remote control as QTM has it (TakeControl/ReleaseControl, New, Close, Start, Stop, Trig, Load, Save,
SetQTMEvent) drives the emulated measurement of :mod:`sim_plant.qtm_measurement`; events follow a
command's reply after ``EVENT_DELAY_S``, as QTM's do (qtm-rt's clients wait for them only after the
reply). As QTM, a new measurement (New, a capture start, RT from file) numbers frames afresh: the
next frame captured is frame 1 at timestamp 0; :meth:`QtmServer.new_measurement` does what a lab's
New + Start does, without a client. Under load: at most ``max_connections`` (a new one evicts a client that does not read its
replies or is stuck mid-packet, else it is refused), idle and partial-packet timeouts, bounded
buffers per connection, and commands served in turns (one per client per loop turn, a client that
does not read is not served until it does), so that a flood cannot starve a good client.
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import logging
import math
import socket
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import lru_cache

from drivers import qtm_wire as wire
from mamba_hil.config.lab import QtmSpec
from mamba_hil.config.scenario import MocapSim
from sim_plant import qtm_codec as codec
from sim_plant.qtm_codec import Component, Event, PacketType, StreamRequest
from sim_plant.qtm_measurement import CommandRefused, Measurement
from sim_plant.qtm_server.capture import Capture, Frame
from sim_plant.qtm_server.discovery import Discovery
from sim_plant.qtm_server.udp import UdpSender

LOG = logging.getLogger(__package__)  # the emulator's one logger, sim_plant.qtm_server

PARAMETER_SECTIONS = {
    "all", "general", "3d", "6d", "analog", "force", "gazevector", "eyetracker", "image",
    "skeleton", "skeleton:global", "calibration",
}
MAX_CLIENT_PACKET = 64 << 10  # the biggest packet a client may send (commands are a few bytes)
MAX_CLIENT_BACKLOG = 1 << 20  # stream bytes queued for one TCP client before it is dropped as too slow
SOCKET_BUFFER = 64 << 10  # kernel send/receive buffer per connection
COMMAND_RATE_HZ = 100.0  # commands served per client and second, after a burst of COMMAND_BURST
COMMAND_BURST = 50
STUCK_S = 0.5  # a client this long mid-packet or not reading may be evicted to make room
BUSY_COMMANDS = 10  # so may a client that sent this many commands within a second (QTM scripts send a few)
EVENT_DELAY_S = 0.02  # an event leaves this long after the reply of the command that caused it
QTM_VERSION_REPLY = "QTM Version is 2.17 (build 4000), mamba-hil emulator"
CONTROL_COMMANDS = {"new", "close", "start", "stop", "load", "save", "trig", "event", "setqtmevent"}
NEED_CONTROL = "You must be master to issue this command"
# The events of a new measurement: the frames after them are numbered from 1, timestamps from 0.
NUMBERING_EVENTS = frozenset({Event.EventConnected, Event.EventCaptureStarted, Event.EventRTfromFileStarted})


def _is_stream_stop(command: str) -> bool:
    """``StreamFrames Stop``, in any letter case."""
    return [word.lower() for word in command.split(maxsplit=2)[:2]] == ["streamframes", "stop"]


@lru_cache(maxsize=64)
def _parameters_packet(version: tuple[int, int], sections: frozenset[str], rate_hz: float,
                       bodies: tuple[str, ...], markers_mm: tuple[tuple[float, float, float], ...],
                       cameras: tuple[codec.Camera, ...], start_on_trigger: bool) -> bytes:
    """GetParameters replies are the same until a setting changes: built once (a flood of them is cheap)."""
    return codec.xml(codec.parameters_xml(version, set(sections), rate_hz, list(bodies), marker_layout_mm=markers_mm,
                                          cameras=cameras, start_on_trigger=start_on_trigger))


MAX_AWAITING_CURRENT = 8  # GetCurrentFrame requests of one client held for a new measurement's first frame


@dataclass
class _Stream:
    divisor: int
    components: tuple[Component, ...]
    udp_target: tuple[str, int] | None


class _Phase(enum.Enum):
    """Where a connection's handler is: what makes it a candidate for eviction."""

    WAITING = "waiting for a command"
    MID_PACKET = "in the middle of a packet"
    BLOCKED = "not reading its replies"
    BUSY = "sending commands without pause"  # tracked apart: recent_commands


class _CommandBudget:
    """A token bucket: COMMAND_RATE_HZ commands a second after a burst of COMMAND_BURST."""

    def __init__(self) -> None:
        self._tokens = float(COMMAND_BURST)
        self._at = time.monotonic()

    def wait_s(self) -> float:
        """Take one command's token: how long to wait before serving it (0: at once)."""
        now = time.monotonic()
        self._tokens = min(COMMAND_BURST, self._tokens + (now - self._at) * COMMAND_RATE_HZ)
        self._at = now
        self._tokens -= 1.0
        return 0.0 if self._tokens >= 0 else -self._tokens / COMMAND_RATE_HZ


class _Client:
    def __init__(self, writer: asyncio.StreamWriter) -> None:
        self.writer = writer
        self.handler = asyncio.current_task()  # the connection's _serve task
        self.version = (1, 25)
        self.stream: _Stream | None = None
        self.phase = _Phase.WAITING
        self.since = time.monotonic()  # when the phase began
        self.budget = _CommandBudget()
        self.recent_commands: deque[float] = deque(maxlen=BUSY_COMMANDS)  # when the last ones were read
        peer = writer.get_extra_info("peername")
        self.host = peer[0] if peer else "127.0.0.1"

    def enter(self, phase: _Phase) -> None:
        self.phase, self.since = phase, time.monotonic()

    def misbehaving_since(self, phase: _Phase, now: float) -> float:
        """How long the client has been misbehaving in this way (-1: it is not)."""
        if phase is _Phase.BUSY:
            recent = self.recent_commands
            busy = len(recent) == recent.maxlen and now - recent[0] < 1.0
            return now - recent[0] if busy else -1.0
        return now - self.since if self.phase is phase else -1.0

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
    never tracked (sent as NaN), so that clients must select the head body by name. ``obstacle_bodies`` are
    (name, where) pairs listed after it: bodies tracked at ``where(t)`` (world x, y in m at simulated time t;
    None: not tracked in that frame), level on the floor (z = 0, no rotation), without noise: the scenario's
    obstacles, served when the lab file names them as obstacle bodies (issue 26).
    """

    def __init__(
        self,
        qtm_spec: QtmSpec,
        mocap_sim: MocapSim,
        seed: int = 0,
        *,
        other_bodies: Sequence[str] = (),
        obstacle_bodies: Sequence[tuple[str, Callable[[float], tuple[float, float] | None]]] = (),
    ) -> None:
        self._spec = qtm_spec
        self._sim = mocap_sim
        self._limits = mocap_sim.server
        self._cameras = tuple(
            codec.Camera(40_000 + k, (3000.0 * math.cos(2 * math.pi * k / self._limits.cameras),
                                      3000.0 * math.sin(2 * math.pi * k / self._limits.cameras), 2500.0))
            for k in range(self._limits.cameras))
        self._port = qtm_spec.port
        self.packets_streamed = 0  # data packets handed to a TCP connection or the UDP socket
        # GetCurrentFrame asked while a new measurement has no frame yet: answered with its first, as QTM does
        self._awaiting_current: list[tuple[_Client, tuple[Component, ...]]] = []
        self._clients: set[_Client] = set()
        self._master: _Client | None = None
        self._state = Event.EventConnected
        self._measurement = Measurement(mocap_sim.server, capture_rate_hz=mocap_sim.capture_rate_hz)
        self._capture = Capture(qtm_spec, mocap_sim, seed, self._measurement,
                                other_bodies=other_bodies, obstacle_bodies=obstacle_bodies)
        self._server: asyncio.Server | None = None
        self._udp = UdpSender(qtm_spec.host, self._limits.udp_allowed_hosts)
        self._discovery = Discovery(qtm_spec.host, self._limits.discovery_port, self._limits.cameras,
                                    lambda: self._port, self._udp.may_send)
        self._timers: set[asyncio.TimerHandle] = set()
        self._refused = self._evicted = 0
        self._refusal_logged = -math.inf

    @property
    def port(self) -> int:
        """The TCP port; the one actually bound once started (qtm_spec.port 0 picks a free one)."""
        return self._port

    @property
    def discovery_port(self) -> int | None:
        """The UDP discovery port once started (None: discovery off or its port was taken)."""
        return self._discovery.port

    @property
    def frames_published(self) -> int:
        """The number of the last frame captured (frames of the current measurement)."""
        return self._capture.frame_number

    @property
    def connections(self) -> int:
        return len(self._clients)

    @property
    def measurement(self) -> Measurement:
        return self._measurement

    async def start(self) -> None:
        await self._udp.open()
        await self._discovery.open()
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
        self._master = None
        if server is not None:
            await server.wait_closed()
        # Let each connection's handler see its abort and end, rather than be cancelled later by
        # the event loop's shutdown (which Python 3.11's streams report with a traceback).
        handlers = [c.handler for c in clients if c.handler is not asyncio.current_task() and c.handler is not None]
        await asyncio.gather(*handlers, return_exceptions=True)

    async def stop(self) -> None:
        """Say goodbye as QTM does (event QTM shutting down), then close everything."""
        for timer in self._timers:
            timer.cancel()
        self._timers.clear()
        self.emit_event(Event.EventQTMShuttingDown)
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(1.0):
                await self.drain()
        await self.set_available(False)
        self._udp.close()
        self._discovery.close()

    def emit_event(self, value: Event) -> None:
        """A QTM state change (capture started/stopped, ...): sent to every client, kept for GetState."""
        if value not in (Event.EventQTMShuttingDown, Event.EventCaptureSaved, Event.EventCameraSettingsChanged):
            self._state = value
        packet = codec.event(value)
        for client in list(self._clients):
            client.send(packet)

    def publish(self, t: float, pose: tuple[float, float, float, float] | None, extra_latency_s: float = 0.0) -> None:
        """One capture frame at simulated time t (s): the head body's world pose, or None if lost.

        Frames leave once publish() has been called with t >= t_capture + latency (the scenario's,
        plus ``extra_latency_s`` for this frame: a latency spike); each goes to every streaming client
        whose rate selects its frame number. Frames leave in capture order: a frame is never overtaken.
        While no measurement is open (after Close, or a file loaded but not playing) nothing is streamed.
        """
        for frame in self._capture.capture(t, pose, extra_latency_s):
            self._release(frame)

    async def drain(self) -> None:
        """Wait until everything sent so far has been handed to the sockets."""
        for client in list(self._clients):
            with contextlib.suppress(ConnectionError, OSError):
                await client.writer.drain()

    def _release(self, frame: Frame) -> None:
        if not self._measurement.streams:
            return
        awaiting, self._awaiting_current = self._awaiting_current, []
        for client, components in awaiting:
            if client in self._clients:
                client.send(frame.packet(components))
        for client in list(self._clients):
            stream = client.stream
            if stream is not None and frame.number % stream.divisor == 0:
                self._send_stream(client, stream, frame.packet(stream.components))

    def _send_stream(self, client: _Client, stream: _Stream, data: bytes) -> None:
        self.packets_streamed += 1
        if stream.udp_target is None:
            client.send(data)
        else:
            self._udp.send(data, stream.udp_target)

    # --- network ---------------------------------------------------------------------------

    async def _listen(self) -> None:
        if self._server is not None:
            return
        self._server = await asyncio.start_server(self._serve, self._spec.host, self._port, limit=MAX_CLIENT_PACKET)
        self._port = self._server.sockets[0].getsockname()[1]

    def _make_room(self) -> bool:
        """At the connection cap: evict the client that misbehaves longest (sending commands without
        pause, then not reading its replies, then stuck mid-packet); False when every client behaves."""
        now = time.monotonic()
        for phase, grace in ((_Phase.BUSY, 0.0), (_Phase.BLOCKED, STUCK_S), (_Phase.MID_PACKET, STUCK_S)):
            stuck = [c for c in self._clients if c.misbehaving_since(phase, now) > grace]
            if stuck:
                victim = max(stuck, key=lambda c: c.misbehaving_since(phase, now))
                LOG.debug("QTM emulator: at %d connections, closing %s (%s)", len(self._clients), victim.host,
                          phase.value)
                self._evicted += 1
                self._drop(victim)
                return True
        return False

    def _drop(self, client: _Client) -> None:
        self._clients.discard(client)
        if self._master is client:
            self._master = None
        client.writer.transport.abort()

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        sock = writer.get_extra_info("socket")
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SOCKET_BUFFER)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, SOCKET_BUFFER)
        writer.transport.set_write_buffer_limits(high=SOCKET_BUFFER)
        if len(self._clients) >= self._limits.max_connections and not self._make_room():
            self._refused += 1
            if time.monotonic() - self._refusal_logged > 1.0:
                LOG.warning("QTM emulator: at %d connections, refused %d so far", len(self._clients), self._refused)
                self._refusal_logged = time.monotonic()
            writer.write(codec.error(f"Too many connections (at most {self._limits.max_connections})"))
            writer.close()
            return
        client = _Client(writer)
        self._clients.add(client)
        client.send(codec.command(codec.WELCOME))
        try:
            while True:
                await self._serve_one(client, reader)
        except (asyncio.IncompleteReadError, ConnectionError, OSError, TimeoutError, _HangUp):
            pass
        finally:
            self._drop(client)
            writer.close()

    async def _serve_one(self, client: _Client, reader: asyncio.StreamReader) -> None:
        """Read one packet, answer it, and wait until the client has room for more."""
        client.enter(_Phase.WAITING)
        idle = None if client.stream is not None else self._limits.idle_timeout_s
        async with asyncio.timeout(idle):
            header = await reader.readexactly(wire.HEADER.size)
        client.enter(_Phase.MID_PACKET)
        size, kind = wire.HEADER.unpack(header)
        if not wire.HEADER.size <= size <= MAX_CLIENT_PACKET:
            LOG.warning("QTM emulator: client %s sent a packet of size %d; closing", client.host, size)
            client.send(codec.error(f"Packet size {size} out of range (8 to {MAX_CLIENT_PACKET})"))
            raise _HangUp
        async with asyncio.timeout(self._limits.partial_packet_timeout_s):
            payload = await reader.readexactly(size - wire.HEADER.size)
        client.recent_commands.append(time.monotonic())
        text = payload.rstrip(b"\0").decode("ascii", "replace") if kind == PacketType.PacketCommand.value else ""
        # Stopping a stream is served at once, as QTM does: a frame sent after it would reach qtm-rt as the
        # reply to the client's next command (it hands a Data packet to the next waiting command).
        wait = 0.0 if _is_stream_stop(text) else client.budget.wait_s()
        if wait > 0:
            await asyncio.sleep(wait)
        if kind == PacketType.PacketCommand.value:
            self._on_command(client, text)
        elif kind == PacketType.PacketXML.value:
            client.send(codec.error("Setting parameters failed: the emulator's settings are fixed"))
        else:
            client.send(codec.error(f"Unexpected packet type {kind}"))
        client.enter(_Phase.BLOCKED)
        await client.writer.drain()  # a client that does not read is not served more
        await asyncio.sleep(0)  # one command per client per turn: the others get theirs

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
            "takecontrol": self._cmd_take_control,
            "releasecontrol": self._cmd_release_control,
        }.get(name)
        try:
            if handler is not None:
                handler(client, args)
            elif name in CONTROL_COMMANDS:
                self._control(client, name, text.split(None, 1)[1] if len(words) > 1 else "")
            else:
                client.send(codec.error(f"Command not supported by the emulator: {words[0][:40]}"))
        except Exception as exc:  # noqa: BLE001 - a command the emulator trips over is that client's error
            LOG.warning("QTM emulator: command %r failed: %r", text[:80], exc)
            client.send(codec.error("Internal error in the emulator"))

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
            sections |= {"general", "3d", "6d"}
        client.send(_parameters_packet(client.version, frozenset(sections & {"general", "3d", "6d"}),
                                       self._sim.capture_rate_hz, self._capture.body_names, self._capture.markers_mm,
                                       self._cameras,
                                       self._limits.start_on_trigger))

    def _cmd_get_current_frame(self, client: _Client, args: list[str]) -> None:
        try:
            components = codec.parse_components(args)
        except ValueError as exc:
            client.send(codec.error(str(exc)))
            return
        latest = self._capture.latest
        if not self._measurement.streams:
            client.send(codec.no_more_data())
        elif latest is None and self._capture.renumber and (
                sum(c is client for c, _ in self._awaiting_current) < MAX_AWAITING_CURRENT):
            self._awaiting_current.append((client, components))  # a measurement just begun: its first frame
        elif latest is None:
            client.send(codec.no_more_data())
        else:
            client.send(latest.packet(components))

    def _cmd_stream_frames(self, client: _Client, args: list[str]) -> None:
        if args and args[0].lower() == "stop":
            client.stream = None
            return
        try:
            request = codec.parse_stream_frames(args)
        except ValueError as exc:
            client.send(codec.error(str(exc)))
            return
        target = None
        if request.udp_port is not None:
            target = (request.udp_host or client.host, request.udp_port)
            if not self._udp.may_send(target[0]):
                client.send(codec.error(f"UDP streaming to {target[0]} is not allowed: loopback only, or an address"
                                        " listed in sim.mocap.server.udp_allowed_hosts"))
                return
        stream = _Stream(self._divisor(request), request.components, target)
        client.stream = stream
        # A live QTM sends the next frame within one capture period; without a clock of its own the
        # emulator answers at once with the latest frame, or NoMoreData before the first one.
        latest = self._capture.latest
        if latest is None or not self._measurement.streams:
            self._send_stream(client, stream, codec.no_more_data())
        else:
            self._send_stream(client, stream, latest.packet(stream.components))

    def _divisor(self, request: StreamRequest) -> int:
        if request.divisor is not None:
            return request.divisor
        assert request.frequency_hz is not None
        return max(1, round(self._sim.capture_rate_hz / request.frequency_hz))

    # --- remote control --------------------------------------------------------------------

    def _cmd_take_control(self, client: _Client, args: list[str]) -> None:
        password = self._limits.password
        if self._master is client:
            client.send(codec.command("You are already master"))
        elif self._master is not None:
            client.send(codec.error("The client at {} is already master".format(self._master.host)))
        elif password is not None and (args[0] if args else "") != password:
            client.send(codec.error("Wrong or missing password"))
        else:
            self._master = client
            client.send(codec.command("You are now master"))

    def _cmd_release_control(self, client: _Client, args: list[str]) -> None:
        if self._master is client:
            self._master = None
            client.send(codec.command("You are now a regular client"))
        else:
            client.send(codec.command("You are already a regular client"))

    def _control(self, client: _Client, name: str, argument: str) -> None:
        """A command that needs control: the measurement answers, its events follow the reply."""
        if self._master is not client:
            client.send(codec.error(NEED_CONTROL))
            return
        try:
            reply, events = self._measurement.command(name, argument, self._capture.frame_number)
        except CommandRefused as refused:
            client.send(codec.error(str(refused)))
            return
        client.send(codec.command(reply))
        self._follow(events)

    def new_measurement(self) -> None:
        """What a lab's New + Start (after a Stop, if one is running) does: the capture restarts, its frames
        are numbered from 1 and stamped from 0, and every client gets the events QTM sends for it
        (CaptureStopped, Connected, CaptureStarted or WaitingForTrigger). Call it in the event loop."""
        events: list[Event] = []
        for name in ("stop", "new", "start"):
            try:
                events += self._measurement.command(name, "", self._capture.frame_number)[1]
            except CommandRefused:  # Stop with nothing running, New in preview: QTM's answer, no event
                pass
        self._follow(events)

    def _follow(self, events: list[Event]) -> None:
        """A command's events, EVENT_DELAY_S apart after its reply; a new measurement numbers frames afresh."""
        if NUMBERING_EVENTS.intersection(events):  # nothing captured before it is streamed after it
            self._capture.restart()
        loop = asyncio.get_running_loop()
        for k, value in enumerate(events, start=1):
            timer = loop.call_later(EVENT_DELAY_S * k, self._timed_event, value)
            self._timers.add(timer)

    def _timed_event(self, value: Event) -> None:
        self._timers = {t for t in self._timers if not t.cancelled() and t.when() > asyncio.get_running_loop().time()}
        self.emit_event(value)


class _HangUp(Exception):
    """The client broke the protocol: close its connection."""
