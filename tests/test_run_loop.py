"""The one run loop (mamba_hil.runners.run_loop.tick_until) over its clocks, and the simulated robot's one
step (sim_plant.simulated_robot.SimulatedRobot.step) that it advances in every mode."""

from __future__ import annotations

import asyncio
import math
import time

import pytest

from mamba_core.config import CONFIG_DIR, load_mission
from mamba_core.driver_specs import inprocess_pair
from mamba_hil.runners.run_loop import SimulatedClock, Tick, WallClock, tick_until
from sim_plant.simulated_robot import SimulatedRobot

FIG7 = load_mission(CONFIG_DIR / "scenarios" / "fig7.yaml")


def ticks_of(clock, n: int, on_tick=None) -> list[Tick]:
    seen: list[Tick] = []

    def record(tick: Tick):
        seen.append(tick)
        return None if on_tick is None else on_tick(tick)

    asyncio.run(tick_until(clock, record, lambda: len(seen) >= n))
    return seen


def test_simulated_time_ticks_at_whole_periods_from_where_it_starts():
    assert [t.t for t in ticks_of(SimulatedClock(0.02), 4)] == [0.0, 0.02, 0.04, pytest.approx(0.06)]
    resumed = ticks_of(SimulatedClock(0.5, ticks=10), 2)
    assert [t.t for t in resumed] == [5.0, 5.5] and all(t.period == 0.5 for t in resumed)


def test_an_on_tick_that_waits_is_awaited_before_the_next_tick():
    order: list[str] = []

    async def hand_over(tick: Tick) -> None:
        order.append(f"start {tick.t}")
        await asyncio.sleep(0)
        order.append(f"end {tick.t}")

    ticks_of(SimulatedClock(1.0), 2, hand_over)
    assert order == ["start 0.0", "end 0.0", "start 1.0", "end 1.0"]


def test_the_wall_clock_skips_the_deadlines_a_long_tick_missed():
    """A tick that runs over by several periods does not leave a burst of late ticks behind it: the next
    tick is at a deadline still ahead, every tick's time is a whole number of periods, and it is counted."""
    period = 0.02
    clock = WallClock(period, spin_s=0.001)

    def stall_once(tick: Tick) -> None:
        if tick.t == 0.0:
            time.sleep(3.5 * period)

    seen = ticks_of(clock, 3, stall_once)
    assert clock.late_ticks >= 1
    assert seen[1].t >= 4 * period - 1e-9  # not the deadlines at 1, 2 and 3 periods
    for tick in seen:
        assert tick.t / period == pytest.approx(round(tick.t / period))
    assert seen[0].period is None and seen[1].period == period


@pytest.fixture
def robot():
    bus, daemons_end = inprocess_pair(FIG7.lab.can)  # the robot's end: a frame's room for every module
    r = SimulatedRobot.for_mission(FIG7, bus=bus)
    yield r
    r.close()
    for end in (bus, daemons_end):
        end.shutdown()


def test_a_step_moves_the_plant_to_its_end_and_queues_the_captures_due_on_the_way(robot):
    h = robot.plant.params.step_s
    capture = 1.0 / FIG7.scenario.sim.mocap.capture_rate_hz
    robot.step(0.0, 0.1)
    assert robot.plant.t == pytest.approx(0.1)
    robot.step(0.1, 0.1 + h / 2)  # a step that would end past its moment is not taken
    assert robot.plant.t == pytest.approx(0.1)
    # the first capture (t = 0) and every one due up to 0.1 s, once each
    assert [f.t for f in robot._queued] == pytest.approx([k * capture for k in range(math.floor(0.1 / capture + 1e-9) + 1)])
    assert robot.publish() == 1 + round(0.1 / capture) and robot.publish() == 0


def test_a_step_on_a_budget_leaves_the_plant_behind_and_the_next_catches_up(robot):
    """The modules rig's plant gets a share of each tick: with none, one plant step a tick, then the rest
    follows when there is time."""
    h = robot.plant.params.step_s
    robot.step(0.0, 10 * h, budget_s=0.0)
    assert robot.plant.t == pytest.approx(h)
    robot.step(10 * h, 10 * h)
    assert robot.plant.t == pytest.approx(10 * h)


def test_the_modules_answer_at_the_steps_moment(robot):
    """The step's first half is the modules' tick at t: their first status frames go out at once."""
    robot.step(0.0, 0.02)
    assert robot.modules.stats.tx == len(FIG7.robot.modules)
