"""The live view: a Foxglove WebSocket server (foxglove-sdk) streaming the run's channels as they happen.

The same channels as the run's MCAP: the project's own (JSON, with their JSON Schemas) and the
Foxglove view of them (:mod:`mamba_hil.foxglove_view`). Publishing is off the control loop's path:
:meth:`LiveView.write` only appends to a bounded queue (the oldest message is dropped when a slow
consumer lets it fill); a thread of its own derives, encodes and hands the messages to the server,
one at a time with a yield between them, so it never holds the interpreter long. The real-time daemon
also tells it when its next tick is due (:meth:`LiveView.quiet_from`): the thread holds off from shortly
before each deadline until the tick's references are out, so that no message of its own stands
between a pose and its references.

The server listens on loopback unless a host is given *and* allowed (``--foxglove-any-host``): the
stream shows the lab, so offering it on the network is an explicit decision.
"""

from __future__ import annotations

import argparse
import collections
import ipaddress
import logging
import threading
import time
from typing import Any

import foxglove
from foxglove import channels as fox_channels

from mamba_hil import log_channels
from mamba_hil.config import ConfigError
from mamba_hil.foxglove_view import SCHEMAS, FoxgloveView
from mamba_hil.recording import encode_json
from mamba_hil.timebase import epoch_ns

LOG = logging.getLogger("mamba_hil.live_view")

LOOPBACK = "127.0.0.1"
LATCHED = (log_channels.MISSION, log_channels.STATE)  # repeated for late viewers: rare, and needed to draw
QUEUE_LIMIT = 20_000  # messages (several seconds of a run) waiting for the publishing thread
IDLE_S = 0.005  # the publishing thread's sleep when the queue is empty
# A latched topic's last message goes out again this often: a viewer that subscribes late (the server
# activates a subscription some time after announcing it, longer on a loaded machine) has it within
# this time; the repeats are the same message, harmless to a viewer.
LATCH_REPEAT_S = 0.5
QUIET_BEFORE_S = 0.002  # the publishing thread holds off this long before each tick's deadline (a message takes < 1 ms)


class EndpointError(ConfigError):
    """A --foxglove value that is not [HOST:]PORT, or a non-loopback host without permission (exit 2)."""

    def __init__(self, message: str) -> None:
        super().__init__("command line", "--foxglove", message)


def parse_endpoint(text: str, allow_any_host: bool = False) -> tuple[str, int]:
    """``PORT`` or ``HOST:PORT`` (``[v6]:PORT``) -> (host, port); host defaults to loopback."""
    host, sep, port_text = text.rpartition(":")
    host = host.strip("[]") if sep else LOOPBACK
    try:
        port = int(port_text)
    except ValueError:
        raise EndpointError(f"{text!r}: expected [HOST:]PORT") from None
    if not 0 <= port <= 65535:
        raise EndpointError(f"{text!r}: port must be 0..65535")
    if not host:
        raise EndpointError(f"{text!r}: empty host")
    if not _is_loopback(host) and not allow_any_host:
        raise EndpointError(f"{host} is not loopback; the live view shows the lab, "
                            "add --foxglove-any-host to offer it on the network")
    return host, port


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--foxglove", metavar="[HOST:]PORT", default=None,
                        help="stream the run live to Foxglove (WebSocket, e.g. 8765; loopback unless a host is "
                             "given with --foxglove-any-host)")
    parser.add_argument("--foxglove-any-host", action="store_true",
                        help="allow --foxglove to listen on a host other than loopback (the stream shows the lab)")


def open_from_args(args: argparse.Namespace) -> "LiveView | None":
    """The live view the command line asks for (None without --foxglove). Raises EndpointError."""
    if args.foxglove is None:
        return None
    host, port = parse_endpoint(args.foxglove, args.foxglove_any_host)
    if not _is_loopback(host):
        LOG.warning("live view on %s:%d: anyone who can reach it sees the run", host, port)
    return LiveView(host, port)


class LiveView:
    """A Foxglove WebSocket server with the run's channels; an observer of :class:`RunOutputs`."""

    def __init__(self, host: str = LOOPBACK, port: int = 8765, name: str = "mamba-hil") -> None:
        self._context = foxglove.Context()
        self._queue: collections.deque = collections.deque(maxlen=QUEUE_LIMIT)
        self._server = foxglove.start_server(name=name, host=host, port=port, context=self._context)
        self.host, self.port = host, self._server.port
        self._channels: dict[str, Any] = {}  # created on a topic's first message: every advertised one has data
        self._latched: dict[str, tuple[bytes, int]] = {}
        self._view: FoxgloveView | None = None
        self.published = 0
        self.errors = 0
        self._quiet_from = float("inf")  # monotonic time from which the thread holds off (inf: never)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._publish_forever, name="foxglove-live-view", daemon=True)
        self._thread.start()
        LOG.info("live view: Foxglove WebSocket on ws://%s:%d", host, self.port)

    # ----- the producer side (the control loop's thread): O(1), never blocks -----------------
    def start_run(self, start_epoch_ns: int) -> None:
        """A new run (time base) begins: its messages follow."""
        self._queue.append((None, start_epoch_ns, 0.0))

    def write(self, channel: str, message: dict[str, Any], t: float) -> None:
        self._queue.append((channel, message, t))

    def quiet_from(self, deadline: float) -> None:
        """The control loop's next tick is due at ``deadline`` (monotonic): publish until shortly before it,
        then hold off until the next call (made once that tick's references are out)."""
        self._quiet_from = deadline - QUIET_BEFORE_S

    # ----- the publishing thread --------------------------------------------------------------
    def _publish_forever(self) -> None:
        repeat_at = time.monotonic() + LATCH_REPEAT_S
        while not self._stop.is_set() or self._queue:
            if time.monotonic() >= self._quiet_from and not self._stop.is_set():
                time.sleep(IDLE_S / 10)  # a tick is due: hold off until it has sent its references
                continue
            if time.monotonic() >= repeat_at:
                repeat_at += LATCH_REPEAT_S
                for topic, (data, stamp) in list(self._latched.items()):
                    self._channel(topic).log(data, log_time=stamp)
            try:
                channel, message, t = self._queue.popleft()
            except IndexError:
                time.sleep(IDLE_S)
                continue
            try:
                self._publish(channel, message, t)
            except Exception:  # a bad message must not end the view
                self.errors += 1
                if self.errors == 1:
                    LOG.exception("live view: publishing %s failed (further failures are counted)", channel)
            time.sleep(0)  # let the control loop's thread take the interpreter between messages

    def _channel(self, topic: str):
        channel = self._channels.get(topic)
        if channel is None:
            if topic in SCHEMAS:
                channel = getattr(fox_channels, f"{SCHEMAS[topic].__name__}Channel")(topic, context=self._context)
            else:
                channel = foxglove.Channel(topic, schema=log_channels.SCHEMAS[topic], message_encoding="json",
                                           context=self._context)
            self._channels[topic] = channel
        return channel

    def _publish(self, channel: str | None, message: Any, t: float) -> None:
        if channel is None:
            self._view = FoxgloveView(message)
            return
        view = self._view
        if view is None:
            return
        stamp = epoch_ns(view.start_epoch_ns, t)
        data = encode_json(message)
        self._channel(channel).log(data, log_time=stamp)
        if channel in LATCHED:
            self._latched[channel] = (data, stamp)
        for topic, derived in view.derive(channel, message, t):
            self._channel(topic).log(derived, log_time=stamp)
        self.published += 1

    def close(self) -> None:
        """Publish what is queued, then stop the server."""
        self._stop.set()
        self._thread.join(timeout=5.0)
        self._server.stop()
