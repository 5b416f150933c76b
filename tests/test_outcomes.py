"""Honest outcomes: a run that did not do its job exits non-zero and says why, in its last lines and in
summary.json; figures never come from non-finite samples."""

from __future__ import annotations

import asyncio
import json
import math
import subprocess
import sys

import numpy as np
import pytest
import yaml

from mamba_core.config import CONFIG_DIR, load_mission
from mamba_core.config.scenario import ScenarioConfig
from mamba_hil.cli import main
from mamba_hil.guidance_controller import ControlStep
from mamba_hil.run_log import log_reader
from mamba_hil.runners.lockstep import field_run
from mamba_hil.summary import RunSummary
from mamba_vocabulary import ExitCode, StopReason

FIG7 = CONFIG_DIR / "scenarios" / "fig7.yaml"


def scenario(tmp_path, **changes):
    data = yaml.safe_load(FIG7.read_text())
    data["robot"] = str(CONFIG_DIR / "robot" / "mamba.yaml")
    for key, value in changes.items():
        if isinstance(value, dict):
            data.setdefault(key, {}).update(value)
        else:
            data[key] = value
    f = tmp_path / "scenario.yaml"
    f.write_text(yaml.safe_dump(data))
    return f


def test_a_plant_that_goes_non_finite_stops_the_run_at_once_with_a_named_reason(tmp_path):
    m = load_mission(FIG7)
    mission = m.with_scenario(m.scenario.model_copy(update={"duration_s": 20.0}))
    t_nan = 8.0

    def poison(t, core, modules):
        if abs(t - t_nan) < 1e-9:
            modules.plant.reset(cm=(math.nan, math.nan))  # what a step beyond the stability bound leads to

    result = asyncio.run(field_run(mission, tmp_path, on_tick=poison, figures=False))
    s = result.summary
    assert s["stop"]["reason"] == StopReason.PLANT_NON_FINITE and s["final_state"] == "aborted"
    assert s["outcome"]["exit_code"] == ExitCode.FAULT and any("plant state not finite" in p for p in s["outcome"]["problems"])
    assert all(math.isfinite(c) for c in s["min_clearance_m"]) and math.isfinite(s["final_cross_track_m"])
    states = log_reader.load(result.run_dir).channel("/state")
    assert states[-1]["stop"] == "plant_non_finite" and t_nan <= states[-1]["t"] <= t_nan + 0.021


def test_figures_skip_non_finite_samples():
    m = load_mission(FIG7)
    from mamba_hil.guidance_controller import GuidanceController

    path = GuidanceController.from_mission(m).path
    summary = RunSummary(path, m.obstacles)
    step = ControlStep(0.0, 1, None, 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, False, False)
    summary.add(0.0, np.array([0.0, 0.0]), step)
    summary.add(0.1, np.array([math.nan, 0.0]), step)
    summary.add(0.2, np.array([0.0, math.inf]), step)
    r = summary.result()
    assert r["non_finite_samples"] == 2 and r["min_clearance_m"] == [7.0] and r["final_cross_track_m"] == 0.0


@pytest.mark.parametrize("command", ["kinematic", "dynamic"])
def test_a_preview_that_does_not_reach_the_path_end_exits_incomplete(tmp_path, capsys, command):
    f = scenario(tmp_path, duration_s=20.0)
    assert main([command, "--scenario", str(f)]) == ExitCode.INCOMPLETE
    last = capsys.readouterr().out.strip().splitlines()[-2:]
    assert last[0].startswith("outcome:            FAILED, exit 5 (incomplete)") and "duration reached" in last[1]
    assert main([command, "--scenario", str(f), "--json"]) == ExitCode.INCOMPLETE
    s = json.loads(capsys.readouterr().out)
    assert s["stop"]["reason"] == "duration_reached" and s["outcome"]["exit_code"] == 5


def test_a_kinematic_run_through_the_safe_radius_exits_r_s_violated(tmp_path, capsys):
    # r_m just outside r_s: the vehicle cannot turn away in time (the obstacle sits on the path).
    f = scenario(tmp_path, obstacles=[{"name": "rock", "center": [8.0, 0.0], "r_s": 1.0, "r_m": 1.05}])
    assert main(["kinematic", "--scenario", str(f), "--json"]) == ExitCode.R_S_VIOLATED
    s = json.loads(capsys.readouterr().out)
    assert s["r_s_violated"] and s["outcome"]["problems"][0].startswith("r_s violated")


def test_a_path_end_reached_is_ok(capsys):
    assert main(["kinematic", "--scenario", str(FIG7)]) == ExitCode.OK
    assert capsys.readouterr().out.strip().splitlines()[-1] == "outcome:            ok (exit 0)"


def test_demo_exits_non_zero_when_the_run_never_starts(tmp_path):
    # No module reports within the wait: the run never starts.
    f = scenario(tmp_path, duration_s=20.0, control={"wait_timeout_s": 0.01})
    out = subprocess.run([sys.executable, "-m", "mamba_hil.cli", "demo", "--no-figures", "--scenario", str(f), "--out",
                          str(tmp_path / "runs"), "--quiet"], capture_output=True, text=True, timeout=600)
    assert out.returncode == ExitCode.NOT_STARTED, (out.stdout, out.stderr)
    last = out.stdout.strip().splitlines()
    assert "exit 4 (not_started)" in last[-2] and "not started: wait timeout" in last[-1]
    summary = json.loads(next((tmp_path / "runs").glob("*/summary.json")).read_text())
    assert summary["outcome"]["exit_code"] == 4 and summary["stop"]["reason"] == "wait_timeout"


def test_every_scenario_field_default_keeps_the_shipped_scenarios_ok():
    for name in ("fig6", "fig7", "fig8", "hil_short"):
        assert isinstance(load_mission(CONFIG_DIR / "scenarios" / f"{name}.yaml").scenario, ScenarioConfig)
