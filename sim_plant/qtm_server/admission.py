"""Admission: which connections are taken, and when each client's next packet is read.

At most ``max_connections`` (a new one evicts a client that does not read its replies or is stuck
mid-packet, else it is refused), idle and partial-packet timeouts, bounded buffers per connection,
and commands served in turns (one per client per loop turn, a client that does not read is not
served until it does), so that a flood cannot starve a good client.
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
from collections.abc import Callable
from typing import TYPE_CHECKING

from drivers import qtm_wire as wire
from mamba_core.config.scenario import QtmServerSim
from sim_plant import qtm_codec as codec
from sim_plant.qtm_codec import PacketType

if TYPE_CHECKING:
    from sim_plant.qtm_server.streaming import Stream

LOG = logging.getLogger(__package__)  # the emulator's one logger, sim_plant.qtm_server

MAX_CLIENT_PACKET = 64 << 10  # the biggest packet a client may send (commands are a few bytes)
MAX_CLIENT_BACKLOG = 1 << 20  # stream bytes queued for one TCP client before it is dropped as too slow
SOCKET_BUFFER = 64 << 10  # kernel send/receive buffer per connection
COMMAND_RATE_HZ = 100.0  # commands served per client and second, after a burst of COMMAND_BURST
COMMAND_BURST = 50
STUCK_S = 0.5  # a client this long mid-packet or not reading may be evicted to make room
BUSY_COMMANDS = 10  # so may a client that sent this many commands within a second (QTM scripts send a few)


def _is_stream_stop(command: str) -> bool:
    """``StreamFrames Stop``, in any letter case."""
    return [word.lower() for word in command.split(maxsplit=2)[:2]] == ["streamframes", "stop"]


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


class Client:
    """One connection: its protocol version and stream settings, and how its handler is doing."""

    def __init__(self, writer: asyncio.StreamWriter) -> None:
        self.writer = writer
        self.handler = asyncio.current_task()  # the connection's serve task
        self.version = (1, 25)
        self.stream: Stream | None = None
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


class _HangUp(Exception):
    """The client broke the protocol: close its connection."""


class Admission:
    """The TCP listener and the connections it admitted (``clients``).

    ``answer(client, packet type, command text)`` serves a packet read ("" for other than a command);
    ``on_drop(client)`` hears of every connection closed.
    """

    def __init__(self, limits: QtmServerSim, clients: set[Client], port: int,
                 answer: Callable[[Client, int, str], None], on_drop: Callable[[Client], None]) -> None:
        self._limits = limits
        self.clients = clients
        self.port = port  # the one actually bound once listening (0 picks a free one)
        self._answer = answer
        self._on_drop = on_drop
        self._server: asyncio.Server | None = None
        self._refused = 0
        self._refusal_logged = -math.inf

    async def listen(self, host: str) -> None:
        if self._server is not None:
            return
        self._server = await asyncio.start_server(self._serve, host, self.port, limit=MAX_CLIENT_PACKET)
        self.port = self._server.sockets[0].getsockname()[1]

    async def close(self) -> None:
        """Close the listener and every connection, and wait for their handlers to end."""
        server, self._server = self._server, None
        if server is not None:
            server.close()
        clients = list(self.clients)
        for client in clients:
            client.writer.transport.abort()
        self.clients.clear()
        for client in clients:
            self._on_drop(client)
        if server is not None:
            await server.wait_closed()
        # Let each connection's handler see its abort and end, rather than be cancelled later by
        # the event loop's shutdown (which Python 3.11's streams report with a traceback).
        handlers = [c.handler for c in clients if c.handler is not asyncio.current_task() and c.handler is not None]
        await asyncio.gather(*handlers, return_exceptions=True)

    async def drain(self) -> None:
        """Wait until everything sent so far has been handed to the sockets."""
        for client in list(self.clients):
            with contextlib.suppress(ConnectionError, OSError):
                await client.writer.drain()

    def _make_room(self) -> bool:
        """At the connection cap: evict the client that misbehaves longest (sending commands without
        pause, then not reading its replies, then stuck mid-packet); False when every client behaves."""
        now = time.monotonic()
        for phase, grace in ((_Phase.BUSY, 0.0), (_Phase.BLOCKED, STUCK_S), (_Phase.MID_PACKET, STUCK_S)):
            stuck = [c for c in self.clients if c.misbehaving_since(phase, now) > grace]
            if stuck:
                victim = max(stuck, key=lambda c: c.misbehaving_since(phase, now))
                LOG.debug("QTM emulator: at %d connections, closing %s (%s)", len(self.clients), victim.host,
                          phase.value)
                self._drop(victim)
                return True
        return False

    def _drop(self, client: Client) -> None:
        self.clients.discard(client)
        self._on_drop(client)
        client.writer.transport.abort()

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        sock = writer.get_extra_info("socket")
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SOCKET_BUFFER)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, SOCKET_BUFFER)
        writer.transport.set_write_buffer_limits(high=SOCKET_BUFFER)
        if len(self.clients) >= self._limits.max_connections and not self._make_room():
            self._refused += 1
            if time.monotonic() - self._refusal_logged > 1.0:
                LOG.warning("QTM emulator: at %d connections, refused %d so far", len(self.clients), self._refused)
                self._refusal_logged = time.monotonic()
            writer.write(codec.error(f"Too many connections (at most {self._limits.max_connections})"))
            writer.close()
            return
        client = Client(writer)
        self.clients.add(client)
        client.send(codec.command(codec.WELCOME))
        try:
            while True:
                await self._serve_one(client, reader)
        except (asyncio.IncompleteReadError, ConnectionError, OSError, TimeoutError, _HangUp):
            pass
        finally:
            self._drop(client)
            writer.close()

    async def _serve_one(self, client: Client, reader: asyncio.StreamReader) -> None:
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
        self._answer(client, kind, text)
        client.enter(_Phase.BLOCKED)
        await client.writer.drain()  # a client that does not read is not served more
        await asyncio.sleep(0)  # one command per client per turn: the others get theirs
