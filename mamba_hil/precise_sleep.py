"""Waiting for a monotonic-clock deadline in asyncio with sub-millisecond precision.

The event loop's timers wake up to a millisecond late (epoll takes its timeout in whole
milliseconds, rounded up), so the last ``spin_s`` of a wait is spent yielding to the loop in a tight
cycle instead: other tasks and I/O keep running, and the wait ends within one loop turn of the
deadline. The daemon's 50 Hz schedule and the emulated QTM's frame clock both use it.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable


async def sleep_until(deadline: float, spin_s: float, meanwhile: Callable[[], object] | None = None,
                      until: Callable[[], bool] | None = None) -> None:
    """Return at ``time.monotonic()`` >= ``deadline``, or in the spin as soon as ``until()`` is true;
    ``meanwhile`` runs on every turn of the spin."""
    remaining = deadline - time.monotonic()
    if remaining > spin_s:
        await asyncio.sleep(remaining - spin_s)
    while time.monotonic() < deadline:
        if until is not None and until():
            return
        if meanwhile is not None:
            meanwhile()
        await asyncio.sleep(0)
