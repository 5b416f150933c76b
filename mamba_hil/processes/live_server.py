"""The live view's process: ``python -m mamba_hil.processes.live_server HOST PORT NAME``, started by
:class:`mamba_hil.live_view.LiveView`.

A Foxglove WebSocket server (foxglove-sdk) with the run's channels, fed on its standard input with the
batches of :mod:`mamba_hil.run_log.log_pipe`, the records the log writer gets: each goes out as it is (the
project's channels, JSON with their JSON Schemas) and with its Foxglove view (:mod:`mamba_hil.foxglove_view`).
Runs come and go (``Op.START``); the server stays, and so do its viewers. Viewers connect to its front
(:mod:`mamba_hil.live_front`: the limits, both subprotocols, the latched channels), which relays to
foxglove-sdk's server on a loopback port of its own. Its first line on standard output is the port it
listens on, or ``error: ...``; it serves until its standard input ends (the command closed it, or died).

It ignores SIGINT, SIGTERM and SIGHUP: a Ctrl-C or a service stop reaches the command, which stops in
order and closes the pipe.
"""

from __future__ import annotations

import logging
import os
import queue
import signal
import sys
import threading
import time
from typing import Any, BinaryIO

import foxglove
import orjson
from foxglove import channels as fox_channels

from mamba_hil.foxglove_view import LOG as LOG_TOPIC
from mamba_hil.foxglove_view import SCHEMAS, FoxgloveView
from mamba_hil.live_front import Front
from mamba_hil.run_log import log_channels, log_pipe, service_log
from mamba_hil.run_log.log_pipe import Op
from mamba_hil.timebase import epoch_ns

LOG = logging.getLogger("mamba_hil.live_view")
LOOPBACK = "127.0.0.1"  # foxglove-sdk's server: reached through the front only

# A viewer that subscribes to these gets their last message at once: rare messages, needed to draw the
# run or to know what happened before it came (a viewer subscribes once a channel is announced, which
# is when its first message is published: that message would reach no viewer)
LATCHED = frozenset({log_channels.MISSION, log_channels.STATE, log_channels.FAULTS, log_channels.QTM_CAPTURE, LOG_TOPIC})
# Once its input ends the server waits this long before it closes: the viewers get the last messages (the
# run's end), which its sockets may still hold.
CLOSE_GRACE_S = 0.5


class LiveServer:
    """The Foxglove server and its channels, created on a topic's first message (every advertised topic
    has data)."""

    def __init__(self, host: str, port: int, name: str) -> None:
        self._context = foxglove.Context()
        self._server = foxglove.start_server(name=name, host=LOOPBACK, port=0, context=self._context)
        self._channels: dict[str, Any] = {}
        self._latched: dict[int, tuple[bytes, int]] = {}  # channel id -> its last (payload, log time)
        try:
            self._front = Front(host, port, self._server.port, self._latched.get)
        except OSError:
            self._server.stop()
            raise
        self.port = self._front.port
        self._view: FoxgloveView | None = None
        self.errors = 0

    def apply(self, ops: list[tuple]) -> None:
        """Publish a batch's records; the other operations (the files') are the log writer's."""
        for op in ops:
            if op[0] == Op.START:
                self._view = FoxgloveView(op[1])
            elif op[0] == Op.RECORD:
                try:
                    self._publish(*op[1:])
                except Exception:  # a bad record must not end the view
                    self.errors += 1
                    if self.errors == 1:
                        LOG.exception("live view: publishing %s failed (further failures are counted)", op[1])

    def stop(self) -> None:
        self._server.stop()  # its connections end: the front's viewers go once they have what it sent
        self._front.stop()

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

    def _publish(self, channel: str, data: bytes, t: float, derive: bool) -> None:
        view = self._view
        if view is None:  # records before any run's start: no time base to stamp them with
            return
        stamp = epoch_ns(view.start_epoch_ns, t)
        fox_channel = self._channel(channel)
        fox_channel.log(data, log_time=stamp)
        if channel in LATCHED:
            self._latched[fox_channel.id()] = (data, stamp)  # read by the front's thread: one assignment
        if derive:
            for topic, derived in view.derive(channel, orjson.loads(data), t):
                fox_channel = self._channel(topic)
                fox_channel.log(derived, log_time=stamp)
                if topic in LATCHED:
                    self._latched[fox_channel.id()] = (derived.encode(), stamp)


def normal_priority(pid: int) -> None:
    """Every thread of process ``pid`` at normal priority (a policy is a thread's own on Linux)."""
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            os.sched_setscheduler(int(tid), os.SCHED_OTHER, os.sched_param(0))
        except OSError:  # the thread has ended
            pass


def serve(server: LiveServer, source: BinaryIO) -> None:
    """Publish the batches read from ``source`` until it ends."""
    batches: queue.SimpleQueue[list[tuple] | None] = queue.SimpleQueue()

    def read_all() -> None:
        try:
            while (ops := log_pipe.read(source)) is not None:
                batches.put(ops)
        finally:  # the end of the input, or a batch that does not decode: the server ends either way
            # The command is ending: what is left goes out at normal priority, or a busy machine could starve
            # the publishing, the front's and foxglove-sdk's threads past the command's wait.
            normal_priority(os.getpid())
            batches.put(None)

    threading.Thread(target=read_all, name="live-view-reader", daemon=True).start()
    while (ops := batches.get()) is not None:
        server.apply(ops)


def main(argv: list[str]) -> int:
    host, port, name = argv
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)
    service_log.setup("warning")
    # The view runs only on CPU time nobody else wants: never in the control loop's way (the loop's
    # process leaves most of a core idle; a view that falls behind has batches dropped, counted).
    os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    try:
        server = LiveServer(host, int(port), name)
    except RuntimeError as exc:  # foxglove's "Failed to bind port: ..."
        print(f"error: {str(exc).removeprefix('FoxgloveError: ')}", flush=True)
        return 2
    except OSError as exc:  # the front's port
        print(f"error: {exc.strerror or exc}", flush=True)
        return 2
    print(server.port, flush=True)
    try:
        serve(server, sys.stdin.buffer)
        time.sleep(CLOSE_GRACE_S)
    finally:
        server.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
