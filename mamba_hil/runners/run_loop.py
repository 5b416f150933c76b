"""The run loop: every block that moves with time (the daemon, the simulated robot, the vehicles of the
previews) is ticked by :func:`tick_until` over a clock, whether real or simulated.

:func:`drive` ticks one run of the daemon: the lifecycle from waiting to its end, then ``DRAIN_S`` more ticks
of (zero) references, each tick's timing in the log. The clock owns what happens between two ticks:

* real time (:class:`mamba_hil.runners.daemon.RealTimeClock`): sleep to the next deadline on the monotonic clock,
  reading the joint bus meanwhile, with the schedule phase-locked to the mocap stream;
* lockstep (:class:`mamba_hil.runners.lockstep.LockstepClock`): hand the simulated robot's captures over
  (poses over loopback) and return at once; after the tick the robot takes its step;
* the wall clock alone (:class:`WallClock`): the simulated robot of ``mamba-hil sim`` and the modules rig;
* simulated time alone (:class:`SimulatedClock`): the dynamic runner and the kinematic preview, no wires.

Hooks that belong to every tick (telemetry, watchdog notification) go in :meth:`DaemonCore.tick`; what
happens between ticks goes in a clock.
"""

from __future__ import annotations

import math
import time
from collections.abc import Awaitable, Callable
from typing import TYPE_CHECKING, NamedTuple, Protocol

from mamba_hil.precise_sleep import sleep_until

if TYPE_CHECKING:  # the simulator's runners tick over these clocks without the daemon's imports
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


class SimulatedClock:
    """Simulated time alone: ticks at 0, ``period``, 2 ``period`` … (from tick number ``ticks`` on) as fast
    as they are handled."""

    def __init__(self, period: float, ticks: int = 0) -> None:
        self.period = period
        self.ticks = ticks

    def now(self) -> float:
        return self.ticks * self.period

    async def next_tick(self) -> Tick:
        return Tick(self.ticks * self.period, self.period)

    def ticked(self, tick: Tick) -> None:
        self.ticks += 1

    def overran(self, tick: Tick, compute: float) -> bool:
        return False


class WallClock:
    """Ticks at ``period`` on the monotonic clock from its first tick (control time 0), each within about
    ``spin_s`` of its deadline (:func:`mamba_hil.precise_sleep.sleep_until`). After a tick that ran over
    by more than a period the deadlines it missed are skipped (``late_ticks`` counts such ticks): the
    ticks do not pile up, and a tick's ``t`` is always its deadline's."""

    def __init__(self, period: float, spin_s: float) -> None:
        self.period = period
        self.spin_s = spin_s
        self.late_ticks = 0
        self._origin: float | None = None
        self._k = 0  # the next tick's number: its deadline is origin + k period

    def now(self) -> float:
        return 0.0 if self._origin is None else time.monotonic() - self._origin

    def monotonic_at(self, t: float) -> float:
        """The moment on the monotonic clock of the control time ``t`` (from the first tick on)."""
        assert self._origin is not None  # after the first next_tick
        return self._origin + t

    async def next_tick(self) -> Tick:
        if self._origin is None:
            self._origin = time.monotonic()
        deadline = self._origin + self._k * self.period
        await sleep_until(deadline, self.spin_s)
        late = time.monotonic() - deadline
        return Tick(self._k * self.period, self.period if self._k else None, late)

    def ticked(self, tick: Tick) -> None:
        assert self._origin is not None  # ticked after next_tick
        self._k += 1
        now = time.monotonic()
        if now - (self._origin + self._k * self.period) > self.period:  # whole periods missed
            self.late_ticks += 1
            self._k = math.floor((now - self._origin) / self.period) + 1  # the next deadline still ahead

    def overran(self, tick: Tick, compute: float) -> bool:
        return tick.late > self.period


async def tick_until(clock: Clock, on_tick: Callable[[Tick], Awaitable[None] | None], done: Callable[[], bool]) -> None:
    """Call ``on_tick`` on every tick of ``clock`` until ``done()``; an ``on_tick`` that must wait within
    its tick (the simulated robot's hand-over in real time) returns an awaitable, which is awaited."""
    while not done():
        tick = await clock.next_tick()
        pending = on_tick(tick)
        if pending is not None:
            await pending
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
