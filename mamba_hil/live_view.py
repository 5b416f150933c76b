"""The live view: a Foxglove WebSocket server (foxglove-sdk) streaming the run's channels as they happen.

The same channels as the run's MCAP: the project's own (JSON, with their JSON Schemas) and the
Foxglove view of them (:mod:`mamba_hil.foxglove_view`). The server runs in a process of its own
(:mod:`mamba_hil.processes.live_server`) for as long as the command: a ``--persist`` daemon's viewers stay
connected from one run to the next. It gets the records the log writer gets, the same batches
(:class:`mamba_hil.run_log.log_writer.LogWriter` hands each to :meth:`LiveView.send` too), so the run's process
encodes nothing more for it, and none of its work shares the control loop's interpreter. Handing a
batch over never blocks: what the pipe cannot take waits, up to a bound, and a batch beyond that is
dropped and counted.

The server listens on loopback unless a host is given *and* allowed (``--foxglove-any-host``): the
stream shows the lab, so offering it on the network is an explicit decision.
"""

from __future__ import annotations

import argparse
import fcntl
import ipaddress
import logging
import os
import select
import subprocess
import sys
import threading
import time
from typing import Any

from mamba_core.config import ConfigError
from mamba_hil import rt_process
from mamba_hil.run_log import log_pipe
from mamba_hil.run_log.log_pipe import Op
from mamba_hil.run_log.recording import encode_json

LOG = logging.getLogger("mamba_hil.live_view")

LOOPBACK = "127.0.0.1"
SERVER_MODULE = "mamba_hil.processes.live_server"  # the server's process (python -m)
PIPE_BYTES = 1 << 20  # the pipe's capacity: seconds of a run's records
BACKLOG_BYTES = 1 << 20  # what waits beyond the pipe for a busy server, before batches are dropped
CLOSE_TIMEOUT_S = 5.0  # how long close() lets the server take what waits, and end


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
    """The live view's server process, from construction to :meth:`close`; it serves the command's runs
    one after the other. Raises EndpointError if it cannot listen on ``host:port``."""

    def __init__(self, host: str = LOOPBACK, port: int = 8765, name: str = "mamba-hil") -> None:
        self._process = subprocess.Popen([sys.executable, "-m", SERVER_MODULE, host, str(port), name],
                                         stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        rt_process.place_helper(self._process.pid)
        assert self._process.stdin is not None and self._process.stdout is not None
        answer = self._process.stdout.readline().decode(errors="replace").strip()
        self._process.stdout.close()
        if not answer.isdigit():
            self._process.stdin.close()
            self._process.wait()
            raise EndpointError(f"cannot listen on {host}:{port}: "
                                f"{answer.removeprefix('error: ') or 'the server process ended'}")
        self.host, self.port = host, int(answer)
        self._pipe = self._process.stdin
        self._fd = self._pipe.fileno()
        try:
            fcntl.fcntl(self._fd, fcntl.F_SETPIPE_SZ, PIPE_BYTES)
        except OSError:  # above /proc/sys/fs/pipe-max-size: the default capacity will do
            pass
        os.set_blocking(self._fd, False)
        self._backlog = bytearray()
        self._lock = threading.Lock()
        self.dropped = 0  # batches the server was too busy to take
        self.errors = 0  # messages that could not be encoded
        self.failed = False
        LOG.info("live view: Foxglove WebSocket on ws://%s:%d", host, self.port)

    def start_run(self, start_epoch_ns: int) -> None:
        """A new run (time base) begins: its records follow. Never dropped."""
        self._hand_over(log_pipe.frame([(Op.START, start_epoch_ns)]), droppable=False)

    def write(self, channel: str, message: dict[str, Any], t: float) -> None:
        """One message of a command that keeps no run log (``sim``, ``mocap-bridge``)."""
        try:
            data = encode_json(message)
        except (TypeError, ValueError):  # a bad message must not end the command
            self.errors += 1
            if self.errors == 1:
                LOG.exception("live view: %s cannot be encoded (further failures are counted)", channel)
            return
        self._hand_over(log_pipe.frame([(Op.RECORD, channel, data, t, True)]))

    def send(self, batch: bytes) -> None:
        """A batch of the run log's (:class:`mamba_hil.run_log.log_writer.BatchSink`)."""
        self._hand_over(batch)

    def _hand_over(self, batch: bytes, droppable: bool = True) -> None:
        with self._lock:  # a --persist daemon's run is finished by a worker thread while the loop goes on
            if self.failed:
                return
            if droppable and len(self._backlog) + len(batch) > BACKLOG_BYTES:
                self.dropped += 1
                if self.dropped == 1:
                    LOG.warning("live view: the server is behind; batches are dropped (further drops are counted)")
                return
            self._backlog += batch
            self._drain()

    def _drain(self) -> None:
        """Write what the pipe takes now; a batch cut short is finished first next time (framing kept)."""
        try:
            while self._backlog:
                del self._backlog[:os.write(self._fd, self._backlog)]
        except BlockingIOError:
            pass
        except OSError:
            self.failed = True
            LOG.error("live view: its server process is gone (exit status %s); the run goes on without it",
                      self._process.poll())

    def close(self) -> None:
        """Let the server take what waits (within CLOSE_TIMEOUT_S), then end it: its viewers are disconnected."""
        deadline = time.monotonic() + CLOSE_TIMEOUT_S
        with self._lock:
            while self._backlog and not self.failed and time.monotonic() < deadline:
                select.select([], [self._fd], [], max(0.0, deadline - time.monotonic()))
                self._drain()
        try:
            self._pipe.close()
        except OSError:
            pass
        try:
            self._process.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            self._process.kill()
            self._process.wait()
