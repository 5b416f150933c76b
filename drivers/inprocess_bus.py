"""An in-process CAN bus for python-can: every end of a channel in one process, delivered synchronously.

Registered as the python-can interface ``inprocess`` (entry point ``can.interface`` in
``pyproject.toml``): ``can.Bus(interface="inprocess", channel="name")``. It replaces python-can's
``virtual`` bus where both ends of the joint bus live in one process (the lockstep field run,
``mamba-hil run --with-sim``): ``send`` appends the frame to the receive deque of every other end
of the channel before it returns, so a ``recv(timeout=0)`` right after it sees the frame, in send
order, with no thread, no ``queue.Queue`` and no copy per receiver. Receivers share the sent
``Message`` object and must not modify it (python-can's listeners and this project's endpoints only
read it).

A blocking ``recv(timeout)`` (python-can's ``Notifier`` thread) waits on a condition that a sender
notifies only while someone waits; an end opened with ``wake_on_send=False`` is never woken by a
sender (a batch reader such as the run's CAN capture: its thread sleeps out its timeout, then reads
everything queued, instead of taking the GIL from the sender at every frame). ``clock`` (default ``time.time``) stamps every frame at send:
the lockstep run passes its simulated clock so a capture of the bus is deterministic.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import can
from can.typechecking import CanFilters

_channels: dict[Any, tuple["InProcessBus", ...]] = {}
_channels_lock = threading.Lock()


class InProcessBus(can.BusABC):
    """One end of an in-process channel (any hashable name)."""

    def __init__(
        self,
        channel: Any = "inprocess-0",
        can_filters: CanFilters | None = None,
        receive_own_messages: bool = False,
        rx_queue_size: int = 0,
        clock: Callable[[], float] = time.time,
        wake_on_send: bool = True,
        **kwargs: Any,
    ) -> None:
        """``rx_queue_size`` > 0 keeps only the newest that many unread frames (0: all of them)."""
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)
        self.channel_id = channel
        self.channel_info = f"in-process channel {channel!r}"
        self.receive_own_messages = receive_own_messages
        self.clock = clock
        self._queue: deque[can.Message] = deque(maxlen=rx_queue_size or None)
        self._ready = threading.Condition(threading.Lock())
        self._waiting = False
        self._wake_on_send = wake_on_send
        self._open = True
        with _channels_lock:
            _channels[channel] = (*_channels.get(channel, ()), self)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Deliver ``msg`` (stamped with the clock) to every other end of the channel; never blocks."""
        if not self._open:
            raise can.CanOperationError("the in-process bus is shut down")
        msg.timestamp = self.clock()
        msg.channel = self.channel_id
        for end in _channels.get(self.channel_id, ()):
            if end is self and not self.receive_own_messages:
                continue
            end._queue.append(msg)
            if end._waiting:
                with end._ready:
                    end._ready.notify()

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The oldest unread frame that passes the filters; wait up to ``timeout`` s (None: forever)."""
        if not self._open:
            raise can.CanOperationError("the in-process bus is shut down")
        deadline = None if timeout is None else time.monotonic() + timeout
        queue = self._queue
        while True:
            while queue:
                msg = queue.popleft()
                if self._filters is None or self._matches_filters(msg):
                    return msg
            if deadline is not None and deadline <= time.monotonic():
                return None
            with self._ready:
                self._waiting = self._wake_on_send
                try:
                    # A sender appends before it looks at _waiting: check the queue again under the lock.
                    if not queue:
                        self._ready.wait(None if deadline is None else max(0.0, deadline - time.monotonic()))
                finally:
                    self._waiting = False
            if not self._open:
                return None

    def take_all(self) -> list[can.Message]:
        """Every unread frame at once, oldest first (the filters are not applied: for a tap)."""
        popleft = self._queue.popleft  # atomic: a sender in another thread may append meanwhile
        return [popleft() for _ in range(len(self._queue))]

    def shutdown(self) -> None:
        if self._open:
            self._open = False
            with _channels_lock:
                ends = tuple(end for end in _channels.get(self.channel_id, ()) if end is not self)
                if ends:
                    _channels[self.channel_id] = ends
                else:
                    _channels.pop(self.channel_id, None)
            with self._ready:
                self._ready.notify_all()  # a Notifier thread waiting in recv returns
        super().shutdown()
