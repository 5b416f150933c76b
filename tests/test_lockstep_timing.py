"""What a lockstep run reports of its loop's timing is measured, not the simulated clock's zeros
(issue 24 §4: ``demo --realtime`` reported ``pose_to_refs_ms_p99 0.0`` and ``jitter_ms_p99 0.0``)."""

from __future__ import annotations

import asyncio

from mamba_core.config import load_mission
from mamba_hil.runners.lockstep import field_run
from support.scenario_support import short_scenario


def test_a_realtime_lockstep_run_reports_the_wall_clocks_latency_and_jitter(tmp_path) -> None:
    mission = load_mission(short_scenario(tmp_path, 3.0))
    timing = asyncio.run(field_run(mission, tmp_path / "runs", realtime=True, figures=False)).summary["loop_timing"]
    assert timing["pose_to_refs_ms_p50"] > 0.0 and timing["pose_to_refs_ms_p99"] >= timing["pose_to_refs_ms_p50"]
    assert timing["jitter_ms_p99"] > 0.0  # no sleep wakes at exactly its deadline
    assert 15.0 < timing["period_ms_p50"] < 25.0  # the 50 Hz loop, on the wall clock


def test_a_lockstep_run_measures_pose_to_references_on_the_wall_clock(tmp_path) -> None:
    mission = load_mission(short_scenario(tmp_path, 3.0))
    timing = asyncio.run(field_run(mission, tmp_path / "runs", figures=False)).summary["loop_timing"]
    assert timing["pose_to_refs_ms_p50"] > 0.0  # the daemon's own work: it takes time in any clock
    assert timing["jitter_ms_p99"] == 0.0 and timing["period_ms_p50"] == 20.0  # the simulated schedule is exact
