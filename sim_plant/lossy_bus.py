"""A CAN link that loses frames: a python-can bus wrapping one end of the joint bus (the simulated
robot's, for the ``can_burst`` and ``can_random`` faults of ``sim.faults``).

``lose(direction)`` decides for each frame, ``"tx"`` (this end sending) or ``"rx"`` (this end
receiving), whether the wire drops it; a dropped send still succeeds for the sender, as on a real bus
where a frame lost to a bad connector is simply never acknowledged by the far end.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import can


class LossyBus(can.BusABC):
    """``bus`` with frames lost on the way; shutting it down shuts ``bus`` down if it ``owns_bus``."""

    def __init__(self, bus: can.BusABC, lose: Callable[[str], bool], *, owns_bus: bool = True, **kwargs: Any) -> None:
        super().__init__(channel=bus.channel_info, **kwargs)
        self.bus = bus
        self._owns_bus = owns_bus
        self.lose = lose
        self.lost = {"tx": 0, "rx": 0}
        self.channel_info = f"lossy {bus.channel_info}"

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.lose("tx"):
            self.lost["tx"] += 1
            return
        self.bus.send(msg, timeout=timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        while True:
            msg = self.bus.recv(timeout=timeout)
            if msg is None or not self.lose("rx"):
                return msg, False  # BusABC.recv applies this bus's own filters
            self.lost["rx"] += 1

    def shutdown(self) -> None:
        super().shutdown()
        if self._owns_bus:
            self.bus.shutdown()
