"""The live view's front: the WebSocket endpoint viewers connect to, in front of foxglove-sdk's server.

foxglove-sdk's server (0.30, and its main branch as of this writing) accepts every TCP connection,
takes a client's message up to tungstenite's default 64 MiB (a fragmented one is buffered whole), gives
a silent connection all the time it wants, speaks only the ``foxglove.sdk.v1`` subprotocol, and from
Python cannot send a message to one client (its ``Client`` has no sink id): it has no option for any
of these. So the live server puts this front before it: foxglove-sdk still speaks the protocol and
encodes the stream, on a loopback port of its own; each viewer of the front gets a connection to it.

The front (the ``websockets`` package) bounds what a viewer can cost and says why it ends a connection:

* a message from a viewer above :data:`MESSAGE_MAX_BYTES` (fragments count together): close 1009;
* more than :data:`VIEWERS_MAX` viewers: the next one is closed with 1013 (try again later); more than
  :data:`CONNECTIONS_MAX` TCP connections at once (viewers and handshakes): closed as accepted;
* a handshake not done within :data:`HANDSHAKE_S`: closed; a viewer that does not answer a ping
  within :data:`PING_S`: closed (1011, websockets' keepalive);
* a viewer that takes nothing for :data:`SLOW_VIEWER_S` (meanwhile foxglove-sdk drops the oldest of its
  queue, as it does for any slow client): close 1008.

Each refusal is logged (repeats with a growing interval). Both subprotocols are offered: Lichtblick
and older Foxglove ask for ``foxglove.websocket.v1``, the protocol foxglove-sdk's v1 implements under
its new name; the front speaks ``foxglove.sdk.v1`` to foxglove-sdk either way and passes the messages
through unchanged.

Latched channels (the protocol has no word for them; ROS's latched topics are what Foxglove's ROS bridge
serves this way): a viewer that subscribes to one gets its last message once, as the subscription's
first Message Data, stamped with the time it was logged; later messages come from foxglove-sdk.
"""

from __future__ import annotations

import asyncio
import json
import logging
import struct
import threading
from collections.abc import Callable

from websockets.asyncio.client import ClientConnection, connect
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.frames import CloseCode
from websockets.typing import Subprotocol

from mamba_hil.run_log.service_log import RepeatBackoff

LOG = logging.getLogger("mamba_hil.live_view")

# what a viewer may ask for, preferred first
SUBPROTOCOLS = (Subprotocol("foxglove.sdk.v1"), Subprotocol("foxglove.websocket.v1"))
BACKEND_SUBPROTOCOL = Subprotocol("foxglove.sdk.v1")  # the only one foxglove-sdk's server accepts
VIEWERS_MAX = 16  # a lab's screens, with room to spare
CONNECTIONS_MAX = 2 * VIEWERS_MAX  # TCP connections at once: viewers and handshakes in progress
MESSAGE_MAX_BYTES = 64 << 10  # a viewer's largest message (a subscription to every channel is ~2 kB)
QUEUE_MAX = 4  # a viewer's messages received and not yet passed on
HANDSHAKE_S = 5.0
PING_S = 10.0  # keepalive: a ping this often, answered within this time
SLOW_VIEWER_S = 10.0  # a viewer that takes nothing for this long is let go
LATCH_CHECK_S = 1.0  # after a subscription, a latched message that changed meanwhile is sent again
BACKEND_MAX_BYTES = 64 << 20  # foxglove-sdk's messages (our own process's): generous
MESSAGE_DATA = 0x01  # the protocol's binary opcode: uint32 subscription id, uint64 log time, payload
_MESSAGE_DATA = struct.Struct("<BIQ")

# channel id -> the last (payload, log time ns) of a latched channel, or None
Latched = Callable[[int], "tuple[bytes, int] | None"]


def _refusal_logger(kind: str) -> logging.Logger:
    logger = logging.getLogger(f"mamba_hil.live_view.{kind}")
    if not any(isinstance(f, RepeatBackoff) for f in logger.filters):
        logger.addFilter(RepeatBackoff(first_interval_s=1.0, max_interval_s=60.0))
    return logger


_REFUSED = {kind: _refusal_logger(kind) for kind in ("connections", "viewers", "size", "slow", "handshake")}


class _Connection(ServerConnection):
    """A viewer's connection; beyond CONNECTIONS_MAX at once, closed as it is accepted."""

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        super().connection_made(transport)
        if len(self.server.handler_tasks) > CONNECTIONS_MAX:  # this one counted
            _REFUSED["connections"].warning("live view: more than %d connections at once; closed one from %s",
                                            CONNECTIONS_MAX, _peer(transport))
            self.transport.abort()  # the same transport, as a stream's (asyncio.Transport)

    async def handshake(self, *args, **kwargs) -> None:
        try:
            await super().handshake(*args, **kwargs)
        except asyncio.CancelledError:  # websockets' open_timeout, or the server's end
            if self.request is None and self.server.is_serving():
                _REFUSED["handshake"].warning("live view: %s sent no handshake within %g s; closed",
                                              _peer(self.transport), HANDSHAKE_S)
            raise


def _peer(transport: asyncio.BaseTransport) -> str:
    peer = transport.get_extra_info("peername")
    return f"{peer[0]}:{peer[1]}" if isinstance(peer, tuple) and len(peer) >= 2 else "?"


class Front:
    """The front on ``host:port`` (0: any free port, then :attr:`port`), relaying to foxglove-sdk's server
    on ``backend_port`` (loopback), in a thread of its own until :meth:`stop`. Raises OSError if it
    cannot listen."""

    def __init__(self, host: str, port: int, backend_port: int, latched: Latched) -> None:
        self._backend_uri = f"ws://127.0.0.1:{backend_port}"
        self._latched = latched
        self._viewers = 0
        self._background: set[asyncio.Task] = set()  # the latch checks in flight (a task needs a reference)
        self._loop = asyncio.new_event_loop()
        self._server: Server | None = None
        self._stopped: asyncio.Event | None = None
        self._drain_s = 3.0  # how long stop() lets the viewers take what is on its way
        started: list[BaseException | None] = []
        ready = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(host, port, started, ready), name="live-view-front",
                                        daemon=True)
        self._thread.start()
        ready.wait()
        if started[0] is not None:
            self._thread.join()
            raise started[0]
        assert self._server is not None
        self.port: int = self._server.sockets[0].getsockname()[1]

    def stop(self, timeout_s: float = 3.0) -> None:
        """Take no more viewers; each goes once it has what foxglove-sdk's server sent it (stop that server
        first: its connections end), or after ``timeout_s`` (1001, going away); end the thread."""
        self._drain_s = timeout_s
        if self._stopped is not None:
            self._loop.call_soon_threadsafe(self._stopped.set)
        self._thread.join(timeout_s + 2 * HANDSHAKE_S)

    def _run(self, host: str, port: int, started: list, ready: threading.Event) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self._main(host, port, started, ready))
        finally:
            if not ready.is_set():
                started.append(None)
                ready.set()
            self._loop.close()

    async def _main(self, host: str, port: int, started: list, ready: threading.Event) -> None:
        try:
            self._server = await serve(
                self._serve_viewer, host, port, create_connection=_Connection, subprotocols=list(SUBPROTOCOLS),
                compression=None, open_timeout=HANDSHAKE_S, ping_interval=PING_S, ping_timeout=PING_S,
                close_timeout=2.0, max_size=MESSAGE_MAX_BYTES, max_queue=QUEUE_MAX, server_header=None)
        except OSError as exc:
            started.append(exc)
            ready.set()
            return
        self._stopped = asyncio.Event()
        started.append(None)
        ready.set()
        await self._stopped.wait()
        for task in list(self._background):
            task.cancel()
        self._server.close(close_connections=False)
        try:
            await asyncio.wait_for(asyncio.shield(self._server.wait_closed()), self._drain_s)
        except TimeoutError:
            await asyncio.gather(*(viewer.close(CloseCode.GOING_AWAY) for viewer in list(self._server.connections)),
                                 return_exceptions=True)
            await self._server.wait_closed()

    async def _serve_viewer(self, viewer: ServerConnection) -> None:
        peer = _peer(viewer.transport)
        if self._viewers >= VIEWERS_MAX:
            _REFUSED["viewers"].warning("live view: %d viewers already; refused %s (1013, try again later)",
                                        VIEWERS_MAX, peer)
            await viewer.close(CloseCode.TRY_AGAIN_LATER, f"the live view has {VIEWERS_MAX} viewers; try again later")
            return
        self._viewers += 1
        try:
            async with connect(self._backend_uri, subprotocols=[BACKEND_SUBPROTOCOL], compression=None,
                               max_size=BACKEND_MAX_BYTES, ping_interval=None, open_timeout=HANDSHAKE_S,
                               close_timeout=1.0) as backend:
                to_viewer = asyncio.create_task(self._to_viewer(backend, viewer, peer))
                to_backend = asyncio.create_task(self._to_backend(viewer, backend, peer))
                done, pending = await asyncio.wait((to_viewer, to_backend), return_when=asyncio.FIRST_COMPLETED)
                for task in pending:
                    task.cancel()
                await asyncio.gather(*pending, return_exceptions=True)
        except (OSError, ConnectionClosed, TimeoutError) as exc:  # foxglove-sdk's server is gone: the view ends
            LOG.debug("live view: %s: no connection to the server: %s", peer, exc)
        finally:
            self._viewers -= 1
            await viewer.close()

    async def _to_viewer(self, backend: ClientConnection, viewer: ServerConnection, peer: str) -> None:
        """foxglove-sdk's messages, unchanged; a viewer that takes none of them for SLOW_VIEWER_S is let go."""
        try:
            async for message in backend:
                try:
                    await asyncio.wait_for(viewer.send(message), SLOW_VIEWER_S)
                except TimeoutError:
                    _REFUSED["slow"].warning("live view: %s took nothing for %g s; closed (1008)", peer, SLOW_VIEWER_S)
                    await viewer.close(CloseCode.POLICY_VIOLATION, f"took nothing for {SLOW_VIEWER_S:g} s")
                    return
        except ConnectionClosed:
            pass

    async def _to_backend(self, viewer: ServerConnection, backend: ClientConnection, peer: str) -> None:
        """The viewer's messages to foxglove-sdk; a subscription to a latched channel gets its last message first."""
        subscribed: dict[int, int] = {}  # subscription id -> channel id
        try:
            async for message in viewer:
                if isinstance(message, str):
                    for sub_id, channel_id in _subscriptions(message, subscribed):
                        await self._send_latched(viewer, sub_id, channel_id, subscribed)
                await backend.send(message)
        except ConnectionClosed as closed:
            if closed.rcvd is None and closed.sent is not None and closed.sent.code == CloseCode.MESSAGE_TOO_BIG:
                _REFUSED["size"].warning("live view: %s sent a message above %d bytes; closed (1009)",
                                         peer, MESSAGE_MAX_BYTES)

    async def _send_latched(self, viewer: ServerConnection, sub_id: int, channel_id: int,
                            subscribed: dict[int, int]) -> None:
        latest = self._latched(channel_id)
        if latest is not None:
            await viewer.send(_message_data(sub_id, *latest))

        async def again_if_changed(sent: tuple[bytes, int] | None) -> None:
            # foxglove-sdk sends what is logged once it has taken the subscription, which the front forwards
            # right after this: a message logged in between would reach this viewer from neither.
            await asyncio.sleep(LATCH_CHECK_S)
            now = self._latched(channel_id)
            if now is not None and now is not sent and subscribed.get(sub_id) == channel_id:
                try:
                    await viewer.send(_message_data(sub_id, *now))
                except ConnectionClosed:
                    pass

        task = asyncio.create_task(again_if_changed(latest))
        self._background.add(task)
        task.add_done_callback(self._background.discard)



def _message_data(sub_id: int, payload: bytes, stamp_ns: int) -> bytes:
    return _MESSAGE_DATA.pack(MESSAGE_DATA, sub_id, stamp_ns) + payload


def _subscriptions(text: str, subscribed: dict[int, int]) -> list[tuple[int, int]]:
    """The new (subscription id, channel id) pairs of a viewer's ``subscribe`` message, with ``subscribed``
    (its subscriptions) brought up to date by it or an ``unsubscribe``. foxglove-sdk checks the message
    itself: a subscription it would ignore (an id in use, a channel already subscribed) is not new here."""
    try:
        message = json.loads(text)
    except ValueError:
        return []
    if not isinstance(message, dict):
        return []
    if message.get("op") == "unsubscribe" and isinstance(message.get("subscriptionIds"), list):
        for sub_id in message["subscriptionIds"]:
            if isinstance(sub_id, int):
                subscribed.pop(sub_id, None)
        return []
    if message.get("op") != "subscribe" or not isinstance(message.get("subscriptions"), list):
        return []
    new = []
    for sub in message["subscriptions"]:
        if not isinstance(sub, dict):
            continue
        sub_id, channel_id = sub.get("id"), sub.get("channelId")
        if (type(sub_id) is int and type(channel_id) is int and 0 <= sub_id < 1 << 32
                and sub_id not in subscribed and channel_id not in subscribed.values()):
            subscribed[sub_id] = channel_id
            new.append((sub_id, channel_id))
    return new
