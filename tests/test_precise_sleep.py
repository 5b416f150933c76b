"""sleep_until: never returns before its deadline, and keeps the event loop and ``meanwhile`` running."""

from __future__ import annotations

import asyncio
import time

from mamba_hil.precise_sleep import sleep_until


def test_returns_at_or_after_the_deadline_and_runs_meanwhile_and_other_tasks_while_spinning():
    async def main() -> tuple[float, int, int]:
        turns = {"meanwhile": 0, "other": 0}

        async def other() -> None:
            while True:
                turns["other"] += 1
                await asyncio.sleep(0)

        task = asyncio.create_task(other())
        deadline = time.monotonic() + 0.01
        await sleep_until(deadline, spin_s=0.005, meanwhile=lambda: turns.__setitem__("meanwhile", turns["meanwhile"] + 1))
        returned = time.monotonic()
        task.cancel()
        return returned - deadline, turns["meanwhile"], turns["other"]

    late, meanwhile, other = asyncio.run(main())
    assert late >= 0.0
    assert meanwhile > 0 and other > 0


def test_a_deadline_in_the_past_returns_at_once_without_spinning():
    calls = []
    asyncio.run(sleep_until(time.monotonic() - 1.0, spin_s=0.005, meanwhile=lambda: calls.append(1)))
    assert calls == []
