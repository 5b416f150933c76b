"""One run of the daemon, ticked over a clock: the same code for the real-time daemon and the lockstep run.

The runner owns the run's tick loop: the lifecycle from waiting to its end, then ``DRAIN_S`` more ticks of
(zero) references, each tick's timing in the log. The clock owns what happens between two ticks:

* real time (:class:`mamba_hil.runners.daemon.RealTimeClock`): sleep to the next deadline on the monotonic clock,
  reading the joint bus meanwhile, with the schedule phase-locked to the mocap stream;
* lockstep (:class:`mamba_hil.runners.lockstep.LockstepClock`): advance the simulated robot by one period (plant,
  emulated modules, poses over loopback) and return at once.

Hooks that belong to every tick (telemetry, watchdog notification) go in :meth:`DaemonCore.tick`; what
happens between ticks goes in a clock.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import NamedTuple, Protocol

from mamba_hil.runners.daemon_core import DaemonCore

DRAIN_S = 0.2  # zero references keep going out this long after the run finished


class Tick(NamedTuple):
    t: float  # control time of the tick, s
    period: float | None  # since the previous tick, s (None: the first of a schedule)
    late: float = 0.0  # how long after its deadline the tick started, s


class Clock(Protocol):
    period: float  # the control period, s

    def now(self) -> float:
        """The control time (the daemon's clock)."""
        ...

    async def next_tick(self) -> Tick:
        """Wait for (or bring about) the next tick's moment."""
        ...

    def ticked(self, tick: Tick) -> None:
        """After the tick's references are out: schedule the next one."""
        ...

    def overran(self, tick: Tick, compute: float) -> bool:
        """Whether the tick missed its deadline."""
        ...


async def tick_until(clock: Clock, on_tick: Callable[[Tick], None], done: Callable[[], bool]) -> None:
    """Call ``on_tick`` on every tick of ``clock`` until ``done()``."""
    while not done():
        tick = await clock.next_tick()
        on_tick(tick)
        clock.ticked(tick)


async def drive(core: DaemonCore, clock: Clock, until: float | None = None) -> None:
    """Tick ``core`` from waiting until ``DRAIN_S`` after its run finished (or the control time ``until``)."""
    drain_ticks = round(DRAIN_S / clock.period)
    left: int | None = None  # ticks still to drain, once the run finished

    def on_tick(tick: Tick) -> None:
        nonlocal left
        started = time.perf_counter()
        core.tick(tick.t)
        compute = time.perf_counter() - started
        core.record_timing(tick.t, tick.period, compute, clock.overran(tick, compute))
        core.recorder.flush_if_due(time.monotonic())
        if left is not None:
            left -= 1
        elif core.loop.lifecycle.finished:
            left = drain_ticks

    def done() -> bool:
        return (left is not None and left <= 0) or (until is not None and clock.now() >= until)

    core.loop.start_waiting(clock.now())
    await tick_until(clock, on_tick, done)
