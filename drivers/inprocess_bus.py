"""An in-process CAN bus for python-can that behaves as a real CAN controller on a real wire.

Registered as the python-can interface ``inprocess`` (entry point ``can.interface`` in
``pyproject.toml``): ``can.Bus(interface="inprocess", channel="name", bitrate=1_000_000, txqueuelen=10)``.
Every end of a channel in one process is one controller on one wire (the lockstep field run,
``mamba-hil run --with-sim``). What a real SocketCAN interface does, it does:

* **a transmit queue** of ``txqueuelen`` frames per controller (default 10, Linux's ``can_setup``), besides
  the one frame the controller is sending; a frame sent to a full queue is refused with the error
  python-can's socketcan raises (``can.CanOperationError``, errno ENOBUFS, "No buffer space available").
  ``send(msg, timeout)`` waits up to ``timeout`` for room (None and 0: not at all, as socketcan);
* **serialisation** at the channel's bit rate: a frame takes :func:`drivers.can_wire.frame_bits_worst_case`
  bit times (worst-case stuffing, the intermission included: 95 µs for a 4-byte frame at 1 Mbit/s), one
  frame at a time; it reaches the other ends when its last bit is on the wire, stamped with that moment;
* **arbitration**: when the wire is free, the lowest ID among the frames at the heads of the controllers'
  queues goes next (an 11-bit ID before a 29-bit one with the same base, a data frame before a remote one);
* **bus-off** (:func:`inject_bus_off`): for its duration no controller transmits, the queues fill and then
  refuse; receivers that take error frames (``ignore_rx_error_frames=False``, the default, as socketcan
  with ``CAN_RAW_ERR_FILTER``) get an error frame with ``CAN_ERR_BUSOFF``, then one with
  ``CAN_ERR_RESTARTED`` at the automatic restart (``ip link ... restart-ms``); :attr:`state` is
  ``BusState.ERROR`` meanwhile. The frame being sent when the bus went off is lost, as Linux flushes it.
  (Bus errors, ACK errors and error-passive are not modelled: a frame nobody else hears is still "sent".)

The wire's time is the controllers' clock (``clock``, default ``time.monotonic``). With the default the bus
waits in real time; with an injected clock (the lockstep run's simulated time) it cannot sleep on it, so a
wait moves the channel's own time on instead, deterministically: the channel's time is the latest of
its ends' clocks and of where waits took it, never behind the clock and never going back. Frames are stamped
on that time. The model is lazy: each call on any end first brings the wire up to now.

An end opened with ``local_to=other`` is a second socket on ``other``'s host (a capture's tap): frames that
``other`` sends reach it marked ``is_rx=False``, as SocketCAN marks frames from the local host
(``MSG_DONTROUTE``), and so are an end's own frames with ``receive_own_messages``. Receivers share the
delivered ``Message`` object otherwise and must not modify it. A blocking ``recv(timeout)`` (python-can's
``Notifier`` thread) is woken by a delivery only while it waits; an end opened with ``wake_on_send=False``
is never woken (a batch reader: it sleeps out its timeout, then reads everything queued).
"""

from __future__ import annotations

import copy
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import can
from can.typechecking import CanFilters

from drivers.can_wire import (
    CAN_ERR_BUSOFF,
    CAN_ERR_RESTARTED,
    LINUX_CAN_TXQUEUELEN,
    frame_bits_worst_case,
    transmit_queue_full,
)

DEFAULT_BITRATE = 1_000_000
_REAL_CLOCK = time.monotonic

_channels: dict[Any, "_Wire"] = {}
_channels_lock = threading.Lock()


def _priority(msg: can.Message) -> tuple[int, int, int, int]:
    """Arbitration order (lower wins): base ID, then IDE (standard first), the extension, then RTR."""
    if msg.is_extended_id:
        return msg.arbitration_id >> 18, 1, msg.arbitration_id & 0x3FFFF, int(msg.is_remote_frame)
    return msg.arbitration_id, 0, 0, int(msg.is_remote_frame)


class _Wire:
    """One channel: its controllers (the ends), the frame on the wire, bus-off, the channel's time.

    The moment of the next event on the wire is kept (``due``) and recomputed only when the wire's state
    changes (:meth:`changed`), so that bringing the wire up to now is a comparison when nothing is due: a
    lockstep run asks for the wire's time several times a frame."""

    def __init__(self, bitrate: int) -> None:
        self.bitrate = bitrate
        self.ends: tuple[InProcessBus, ...] = ()
        self.lock = threading.Lock()
        self.room = threading.Condition(self.lock)  # a queue's head went onto the wire, or the wire shut down
        self.room_waiters = 0  # threads waiting on room (real-time sends and waits; never on a simulated clock)
        self.t = -float("inf")  # the channel's time: the latest moment the wire was brought up to
        self.free_at = -float("inf")  # the wire is free from then on
        self.sending: tuple[InProcessBus, can.Message] | None = None
        self.done_at = 0.0  # the end of the frame being sent
        self.off_until: float | None = None  # bus-off until then (the automatic restart)
        self.due: float | None = None  # the next event's moment (None: nothing will happen on its own)
        self._frame_s: dict[tuple[int, bool], float] = {}  # a frame's time on the wire, by (dlc, extended)

    def changed(self) -> None:
        """Recompute :attr:`due` after any change of the frame sent, bus-off, the queues or the ends."""
        if self.sending is not None:
            self.due = self.done_at
        elif self.off_until is not None:
            self.due = self.off_until
        else:
            first = None
            for end in self.ends:
                if end._tx and (first is None or end._tx[0][0] < first):
                    first = end._tx[0][0]
            self.due = None if first is None else max(self.free_at, first)

    def next_event(self) -> float | None:
        return self.due

    def advance(self, now: float) -> float:
        """Run the wire up to ``now`` (or the channel's time, if later); the channel's time after."""
        due = self.due
        while due is not None and due <= now:
            self._event(due)
            due = self.due
        if now > self.t:
            self.t = now
        return self.t

    def busy(self) -> bool:
        """Whether a frame is on the wire or queued (a bus-off holds the queues)."""
        return self.sending is not None or any(end._tx for end in self.ends)

    def advance_while_busy(self, deadline: float) -> bool:
        """Run the wire from event to event until it is idle or the next event is after ``deadline`` (then
        up to ``deadline``); whether it is idle. The channel's time is left at the last event's moment."""
        while self.busy():
            due = self.due
            if due is None or due > deadline:
                self.advance(deadline)
                return False
            self.advance(due)
        return True

    def frame_s(self, msg: can.Message) -> float:
        key = (min(msg.dlc, 8), msg.is_extended_id)
        duration = self._frame_s.get(key)
        if duration is None:
            duration = self._frame_s[key] = frame_bits_worst_case(*key) / self.bitrate
        return duration

    def _event(self, at: float) -> None:
        if self.sending is not None:
            sender, msg = self.sending
            self.sending, self.free_at = None, at
            msg.timestamp = at
            self.changed()
            self.deliver(msg, sender)
        elif self.off_until is not None:
            self.off_until, self.free_at = None, at
            self.changed()
            self.deliver(_error_frame(CAN_ERR_RESTARTED, at), None)
        else:
            winner = None
            for end in self.ends:
                if end._tx and end._tx[0][0] <= at and (winner is None or end._tx[0][1] < winner._tx[0][1]):
                    winner = end
            assert winner is not None  # due says a head is queued by now
            msg = winner._tx.popleft()[2]
            self.sending = (winner, msg)
            self.done_at = at + self.frame_s(msg)
            self.changed()
            if self.room_waiters:
                self.room.notify_all()

    def deliver(self, msg: can.Message, sender: InProcessBus | None) -> None:
        local = None
        for end in self.ends:
            if msg.is_error_frame:
                if end.ignore_rx_error_frames:
                    continue
            elif end is sender and not end.receive_own_messages:
                continue
            if sender is not None and (end is sender or end.local_to is sender):
                if local is None:
                    local = copy.copy(msg)
                    local.is_rx = False
                end._queue.append(local)
            else:
                end._queue.append(msg)
        self.wake_readers()

    def wake_readers(self) -> None:
        for end in self.ends:
            if end._waiting:
                with end._ready:
                    end._ready.notify()

    def bus_off(self, now: float, duration_s: float) -> None:
        self.advance(now)
        self.sending = None  # the frame being sent is lost
        self.off_until = self.t + duration_s
        self.changed()
        self.deliver(_error_frame(CAN_ERR_BUSOFF, self.t), None)


def _error_frame(error_class: int, at: float) -> can.Message:
    return can.Message(timestamp=at, arbitration_id=error_class, is_extended_id=False, is_error_frame=True,
                       dlc=8, data=bytes(8))


def inject_bus_off(channel: str, duration_s: float) -> None:
    """Every controller on the in-process ``channel`` goes bus-off for ``duration_s`` of the bus's time, then
    restarts (as ``restart-ms`` does). ValueError for a channel nobody has open or a negative duration."""
    if not duration_s >= 0.0:
        raise ValueError(f"a bus-off lasts 0 s or more, not {duration_s!r}")
    with _channels_lock:
        wire = _channels.get(channel)
    if wire is None or not wire.ends:
        raise ValueError(f"no in-process CAN channel {channel!r} is open")
    with wire.lock:
        wire.bus_off(max(end.clock() for end in wire.ends), duration_s)


class InProcessBus(can.BusABC):
    """One end of an in-process channel (any hashable name): a controller on the channel's wire."""

    def __init__(
        self,
        channel: Any = "inprocess-0",
        can_filters: CanFilters | None = None,
        receive_own_messages: bool = False,
        rx_queue_size: int = 0,
        clock: Callable[[], float] = _REAL_CLOCK,
        wake_on_send: bool = True,
        bitrate: int = DEFAULT_BITRATE,
        txqueuelen: int = LINUX_CAN_TXQUEUELEN,
        ignore_rx_error_frames: bool = False,
        local_to: InProcessBus | None = None,
        **kwargs: Any,
    ) -> None:
        """``rx_queue_size`` > 0 keeps only the newest that many unread frames (0: all of them). The channel's
        bit rate is its first end's; an end with another one is refused (ValueError), as a real wire would
        drown in error frames."""
        if not (isinstance(txqueuelen, int) and txqueuelen >= 1):
            raise ValueError(f"txqueuelen must be a whole number of frames >= 1, not {txqueuelen!r}")
        if not (isinstance(bitrate, int) and 0 < bitrate <= 1_000_000):
            raise ValueError(f"bitrate must be 1..1000000 bit/s (classic CAN), not {bitrate!r}")
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)
        self.channel_id = channel
        self.channel_info = f"in-process channel {channel!r}"
        self.receive_own_messages = receive_own_messages
        self.ignore_rx_error_frames = ignore_rx_error_frames
        self.local_to = local_to
        self.txqueuelen = txqueuelen
        self.clock = clock
        self._queue: deque[can.Message] = deque(maxlen=rx_queue_size or None)
        self._tx: deque[tuple[float, tuple[int, int, int, int], can.Message]] = deque()  # (queued at, priority,
        # frame): not yet on the wire
        self._ready = threading.Condition(threading.Lock())
        self._waiting = False
        self._wake_on_send = wake_on_send
        self._open = True
        with _channels_lock:
            wire = _channels.setdefault(channel, _Wire(bitrate))
            if wire.bitrate != bitrate:
                can.BusABC.shutdown(self)  # never opened
                raise ValueError(f"in-process channel {channel!r} runs at {wire.bitrate} bit/s, not {bitrate}")
            self._wire = wire
            with wire.lock:
                wire.ends = (*wire.ends, self)

    @property
    def simulated(self) -> bool:
        """Whether this end's clock is injected: its waits move the channel's time on instead of sleeping."""
        return self.clock is not _REAL_CLOCK

    @property
    def bitrate(self) -> int:
        return self._wire.bitrate

    @property
    def state(self) -> can.BusState:
        """``ERROR`` while the channel is bus-off, else ``ACTIVE``."""
        with self._wire.lock:
            self._wire.advance(self.clock())
            return can.BusState.ERROR if self._wire.off_until is not None else can.BusState.ACTIVE

    @state.setter
    def state(self, new_state: can.BusState) -> None:
        """The state follows the channel: it cannot be set (as BusABC says of an interface without it)."""
        raise NotImplementedError("Property is not implemented.")

    def now(self) -> float:
        """The channel's time (never behind this end's clock)."""
        with self._wire.lock:
            return self._wire.advance(self.clock())

    def _check_open(self) -> None:
        if not self._open:
            raise can.CanOperationError("the in-process bus is shut down")

    def _wait(self, wire: _Wire, until: float) -> float:
        """Under the wire's lock: wait until the channel's time ``until`` (or a change on the wire); its time after."""
        at = wire.next_event()
        until = until if at is None else min(at, until)
        if self.simulated:
            return wire.advance(until)
        wire.room_waiters += 1
        try:
            wire.room.wait(max(0.0, until - self.clock()))  # woken early by a shutdown
        finally:
            wire.room_waiters -= 1
        return wire.advance(self.clock())

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Queue ``msg`` for the wire; with the queue full wait up to ``timeout`` s for room, then refuse it
        as socketcan does (ENOBUFS)."""
        self._check_open()
        wire = self._wire
        with wire.lock:
            now = wire.advance(self.clock())
            deadline = now + (timeout or 0.0)
            while len(self._tx) >= self.txqueuelen:
                if now >= deadline or not self._open:
                    raise transmit_queue_full()
                now = self._wait(wire, deadline)
            msg.channel = self.channel_id
            self._tx.append((now, _priority(msg), msg))
            if len(self._tx) == 1:
                wire.changed()
            wire.advance(now)  # onto the wire at once if it is free
            wire.wake_readers()  # a reader waiting for the wire's next event: it comes sooner now

    def wait_idle(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s of the channel's time until nothing is queued or on the wire (a bus-off
        holds the queues); whether the wire is idle."""
        wire = self._wire
        with wire.lock:
            now = wire.advance(self.clock())
            deadline = now + timeout
            if self.simulated:  # no one to wait for: the wire's events in turn, up to the deadline
                return wire.advance_while_busy(deadline)
            while wire.busy():
                if now >= deadline:
                    return False
                now = self._wait(wire, deadline)
            return True

    def _apply_filters(self, filters: CanFilters | None) -> None:
        """Filtering happens in :meth:`_recv_internal`, as a kernel's filter would (no hardware to program)."""

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        """The oldest delivered frame that passes the filters, waiting up to ``timeout`` s (None: forever)
        for one; python-can's ``BusABC.recv`` owns the loop around it."""
        self._check_open()
        queue, wire = self._queue, self._wire
        if timeout == 0:  # a poll (a tick reads what is there, 36 frames a lockstep tick): no clock, no wait
            with wire.lock:
                wire.advance(self.clock())
            while queue:
                msg = queue.popleft()
                if self._filters is None or self._matches_filters(msg):
                    return msg, True
            return None, True
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            with wire.lock:
                wire.advance(self.clock())
                due = wire.next_event()
            while queue:
                msg = queue.popleft()
                if self._filters is None or self._matches_filters(msg):
                    return msg, True
            if deadline is not None and deadline <= time.monotonic():
                return None, True
            wait = None if deadline is None else max(0.0, deadline - time.monotonic())
            if due is not None and self._wake_on_send and not self.simulated:  # the next event on the wire
                wait = max(0.0, due - self.clock()) if wait is None else min(wait, max(0.0, due - self.clock()))
            with self._ready:
                self._waiting = self._wake_on_send
                try:
                    # A sender appends before it looks at _waiting: check the queue again under the lock.
                    if not queue:
                        self._ready.wait(wait)
                finally:
                    self._waiting = False
            if not self._open:
                return None, True

    def take_all(self) -> list[can.Message]:
        """Every frame delivered and unread, oldest first (the filters are not applied: for a tap)."""
        with self._wire.lock:
            self._wire.advance(self.clock())
        popleft = self._queue.popleft  # atomic: a sender in another thread may append meanwhile
        return [popleft() for _ in range(len(self._queue))]

    def shutdown(self) -> None:
        if self._open:
            self._open = False
            wire = self._wire
            with _channels_lock, wire.lock:
                wire.ends = tuple(end for end in wire.ends if end is not self)
                if wire.sending is not None and wire.sending[0] is self:
                    wire.sending = None  # a controller switched off mid-frame: the frame is lost
                self._tx.clear()
                wire.changed()
                if not wire.ends:
                    _channels.pop(self.channel_id, None)
                wire.room.notify_all()
            with self._ready:
                self._ready.notify_all()  # a Notifier thread waiting in recv returns
        super().shutdown()
