"""Run folders: unique timestamped names, the resolved config, the summary, the /mission message."""

from __future__ import annotations

import json
import math
from datetime import datetime

import numpy as np
import pytest
import yaml

from mamba_core.config import CONFIG_DIR, DEFAULT_SCENARIO, LabConfig, RobotConfig, ScenarioConfig, load_mission
from mamba_hil.run_log import log_channels as ch
from mamba_hil.run_log import run_folder

NOW = datetime(2026, 12, 12, 18, 3, 5)


def test_folders_started_in_the_same_second_get_distinct_names(tmp_path):
    runs = tmp_path / "runs"  # created on demand
    folders = [run_folder.create(runs, "fig7", now=NOW) for _ in range(3)]
    assert [f.name for f in folders] == ["2026-12-12T18-03-05_fig7", "2026-12-12T18-03-05_fig7_2",
                                         "2026-12-12T18-03-05_fig7_3"]
    assert all(f.is_dir() and f.parent == runs for f in folders)


@pytest.mark.parametrize(("name", "expected"), [("fig 7/../x", "fig-7-..-x"), ("../..", "run"), ("", "run")])
def test_scenario_names_cannot_escape_the_runs_dir(tmp_path, name, expected):
    folder = run_folder.create(tmp_path, name, now=NOW)
    assert folder.parent == tmp_path and folder.name == f"2026-12-12T18-03-05_{expected}"


def test_config_yaml_holds_the_whole_resolved_config_and_validates_back(tmp_path):
    mission = load_mission(CONFIG_DIR / "scenarios" / "fig6.yaml", CONFIG_DIR / "lab" / "mclab.yaml")
    path = run_folder.write_config(tmp_path, mission)
    data = yaml.safe_load(path.read_text())
    assert ScenarioConfig.model_validate(data["scenario"]) == mission.scenario
    assert RobotConfig.model_validate(data["robot"]) == mission.robot
    assert LabConfig.model_validate(data["lab"]) == mission.lab
    assert data["scenario"]["control"]["rate_hz"] == mission.scenario.control.rate_hz  # defaults are filled in
    assert data["files"]["lab"].endswith("mclab.yaml")
    [obstacle] = data["obstacles"]
    assert obstacle["r_s"] == mission.obstacles[0].r_s and obstacle["r_m"] == mission.obstacles[0].r_m
    assert not list(tmp_path.glob("*.tmp"))


def test_summary_json_is_strict_json_even_from_nan_and_numpy(tmp_path):
    summary = {"min_clearance_m": np.float64(0.41), "switches": np.array([12.5, 40.0]), "final_cross_track_m": math.nan,
               "rs_violated": np.bool_(False), "stop_reason": None, "counts": {"/cm": np.int64(3)}}
    path = run_folder.write_summary(tmp_path, summary)
    assert json.loads(path.read_text()) == {"min_clearance_m": 0.41, "switches": [12.5, 40.0],
                                            "final_cross_track_m": None, "rs_violated": False,
                                            "stop_reason": None, "counts": {"/cm": 3}}


def test_mission_message_describes_the_mission():
    mission = load_mission(DEFAULT_SCENARIO)
    message = ch.mission_message(mission)
    assert message["scenario"] == "fig7" and message["n_links"] == 10
    assert message["waypoints"] == [[0.0, 0.0], [30.0, 0.0]]
    assert message["obstacles"] == [{"name": "obstacle", "center": [8.0, 0.0], "r_s": 1.0, "r_m": 2.5}]
    assert message["phi0_max_rad"] == pytest.approx(math.radians(20))
    assert message["joint_limit_rad"] == pytest.approx(math.radians(60))
    assert message["rates"] == {"control_hz": 50.0, "pose_hz": 10.0, "status_hz": 50.0}
