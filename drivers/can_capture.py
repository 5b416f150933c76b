"""A run's CAN capture: every frame on the joint bus into a python-can log file, on the run's clock.

A *tap* (a second end on the bus's channel) hears every frame on the wire: on SocketCAN the kernel
gives a second raw socket the frames of every sender on the host, the daemon's own included; on the
``inprocess`` and ``virtual`` interfaces the tap is one more end of the channel. python-can's
``Notifier`` reads the tap in its own thread and python-can's ``Logger`` writes each frame
(``.log``: candump ``-L`` format, which ``python -m cantools decode`` and ``python -m can.player``
read; ``.blf``, ``.asc`` and the others python-can knows work as well). The control loop pays only
for delivering each frame to one more end.

Frames are stamped by the interface (the kernel's or python-can's ``time.time()``, or the
``inprocess`` bus's own clock); ``offset_s`` moves them onto the clock of the run's other logs.

On the ``inprocess`` bus the file may be written by another process (the run's log writer, on the
machine's other core): :class:`HandedOverCapture` only takes what the tap heard, as plain
``(timestamp, id, extended, data)`` tuples, and a :class:`FrameLog` in that process writes them with
python-can's ``Logger``.
"""

from __future__ import annotations

import copy
import logging
import socket
import time
from collections.abc import Callable
from pathlib import Path

import can
from can.interfaces.socketcan import SocketcanBus
from can.interfaces.virtual import VirtualBus

from drivers.inprocess_bus import InProcessBus

LOG = logging.getLogger(__name__)
# The notifier thread's wait: on the in-process bus (senders do not wake it) it reads what queued once per
# wait, about one control period's frames in real time (a fraction of a millisecond of GIL at a time, like
# a reader woken at every frame) and large batches in lockstep (no GIL hand-over at every frame).
NOTIFIER_TIMEOUT_S = 0.02
# The tap's socket buffer: seconds of a busy bus (a frame takes ~1 KiB of it), so that a capture thread kept
# off the CPU on a loaded machine catches up instead of the kernel dropping frames (its default is ~200 KiB,
# a tenth of a second of the robot's bus). As root beyond net.core.rmem_max (SO_RCVBUFFORCE), else up to it.
TAP_RECEIVE_BUFFER_BYTES = 8 << 20
SO_RCVBUFFORCE = 33  # Linux (socket(7)); the socket module does not name it
# The end of a capture is the moment stop() is called: frames the kernel stamped before it may still be on
# their way to the tap (its backlog), so stop() reads on until one stamped later arrives, or the bus is quiet.
END_QUIET_S = 0.1


def open_tap(bus: can.BusABC) -> can.BusABC:
    """A second end on ``bus``'s channel, stamping frames on the same clock as ``bus`` receives them.

    A wrapping bus with the wrapped one in ``.bus`` (``sim_plant.lossy_bus.LossyBus``) is tapped on the
    wire it wraps. ValueError for an interface this function cannot open a second end of.
    """
    while isinstance(getattr(bus, "bus", None), can.BusABC):
        bus = bus.bus
    if isinstance(bus, InProcessBus):  # read in batches: senders do not wake the capture's thread
        return InProcessBus(bus.channel_id, clock=bus.clock, wake_on_send=False)
    if isinstance(bus, VirtualBus):
        return can.Bus(interface="virtual", channel=bus.channel_id)
    if isinstance(bus, SocketcanBus):
        tap = can.Bus(interface="socketcan", channel=bus.channel)
        _enlarge_receive_buffer(tap.socket)
        return tap
    raise ValueError(f"cannot tap a {type(bus).__name__}")


def _enlarge_receive_buffer(sock) -> None:
    for option in (SO_RCVBUFFORCE, socket.SO_RCVBUF):
        try:
            sock.setsockopt(socket.SOL_SOCKET, option, TAP_RECEIVE_BUFFER_BYTES)
            return
        except OSError:  # SO_RCVBUFFORCE needs CAP_NET_ADMIN
            continue


def bus_time(tap: can.BusABC) -> float:
    """Now, on the clock ``tap`` stamps frames with."""
    return tap.clock() if isinstance(tap, InProcessBus) else time.time()


def clock_offset(log_clock: Callable[[], float], tap: can.BusABC) -> float:
    """log time − frame time, both read now, once the tap is open: opening it takes milliseconds inside
    user-mode Linux, and a "now" read before would shift every captured frame by that much."""
    return log_clock() - bus_time(tap)


class _OnRunClock(can.Listener):
    """Hands each frame to ``writer`` with its timestamp moved by ``offset_s`` (a copy: frames may be shared)."""

    def __init__(self, writer: can.Listener, offset_s: float) -> None:
        self.writer = writer
        self.offset_s = offset_s
        self.frames = 0

    def on_message_received(self, msg: can.Message) -> None:
        if self.offset_s:
            msg = copy.copy(msg)
            msg.timestamp += self.offset_s
        self.writer.on_message_received(msg)
        self.frames += 1

    def stop(self) -> None:
        """Nothing: the capture drains the tap into the writer after the notifier has stopped."""


class CanCapture:
    """Capture every frame on ``tap`` into ``path`` until :meth:`stop`; frame time + ``offset_s`` = log time."""

    def __init__(self, tap: can.BusABC, path: Path | str, offset_s: float = 0.0) -> None:
        self.path = Path(path)
        self.tap = tap
        self._writer = can.Logger(self.path)
        self._listener = _OnRunClock(self._writer, offset_s)
        self._notifier = can.Notifier(tap, [self._listener], timeout=NOTIFIER_TIMEOUT_S)

    @classmethod
    def start(cls, bus: can.BusABC, path: Path | str, log_clock: Callable[[], float]) -> CanCapture:
        """Capture the channel of ``bus``; ``log_clock()`` is now on the clock of the run's other logs."""
        tap = open_tap(bus)
        return cls(tap, path, clock_offset(log_clock, tap))

    def stop(self) -> int:
        """Write every frame stamped up to now (those still on their way included), close the file and the
        tap; the number of frames written."""
        end = bus_time(self.tap)
        self._notifier.stop()
        try:
            while (msg := self.tap.recv(timeout=END_QUIET_S)) is not None:
                self._listener.on_message_received(msg)
                if msg.timestamp > end:  # delivered in order: everything stamped before it is in
                    break
        finally:
            self._writer.stop()
            self.tap.shutdown()
        return self._listener.frames


CapturedFrame = tuple[float, int, bool, bytes]  # (timestamp on the log's clock, arbitration ID, extended ID, data)


class HandedOverCapture:
    """A capture of an ``inprocess`` bus whose file another process writes: :meth:`take` hands over the
    frames heard since the last call, on the clock of the run's other logs (a :class:`FrameLog` writes them)."""

    def __init__(self, tap: InProcessBus, offset_s: float = 0.0) -> None:
        self.tap = tap
        self.offset_s = offset_s
        self.channel = str(tap.channel_id)
        self.frames = 0

    @classmethod
    def start(cls, bus: can.BusABC, log_clock: Callable[[], float]) -> HandedOverCapture:
        """Tap the channel of ``bus`` (ValueError unless it is an ``inprocess`` bus)."""
        tap = open_tap(bus)
        if not isinstance(tap, InProcessBus):
            tap.shutdown()
            raise ValueError(f"only an in-process bus can hand its frames over, not a {type(bus).__name__}")
        return cls(tap, clock_offset(log_clock, tap))

    def take(self) -> list[CapturedFrame]:
        """Every frame heard since the last call, oldest first."""
        queue, offset = self.tap.take_all(), self.offset_s
        self.frames += len(queue)
        return [(m.timestamp + offset, m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in queue]

    def stop(self) -> list[CapturedFrame]:
        """The frames still to hand over; the tap is closed."""
        try:
            return self.take()
        finally:
            self.tap.shutdown()


class FrameLog:
    """Writes handed-over frames into ``path`` with python-can's ``Logger`` (the format from the suffix)."""

    def __init__(self, path: Path | str, channel: str) -> None:
        self._writer = can.Logger(Path(path))
        self.channel = channel
        self.frames = 0

    def write(self, frames: list[CapturedFrame]) -> None:
        for timestamp, arbitration_id, extended, data in frames:
            self._writer.on_message_received(can.Message(timestamp=timestamp, arbitration_id=arbitration_id,
                                                         is_extended_id=extended, data=data, channel=self.channel))
        self.frames += len(frames)

    def close(self) -> int:
        self._writer.stop()
        return self.frames
