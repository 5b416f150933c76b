"""``mamba-hil busload`` and the generated CAN protocol document."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from drivers.joint_protocol import JointProtocol
from mamba_core.config import CONFIG_DIR, load_mission
from mamba_hil.cli import main
from mamba_hil.commands.busload import compute_bus_load

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = CONFIG_DIR / "scenarios" / "fig7.yaml"


def test_mamba_at_its_configured_rates_stays_within_30_percent():
    mission = load_mission(SCENARIO)
    robot = mission.robot
    load = compute_bus_load(robot, mission.scenario.control.rate_hz, 1_000_000, JointProtocol())
    assert load.modules == 18
    assert load.frames_per_s == 18 * (mission.scenario.control.rate_hz + robot.can.status_rate_hz)
    assert load.load_pct <= 30.0 and load.within_goal
    # by hand: 18 x 50 Hz x (95 + 125) bits at 1 Mbit/s
    assert load.load_pct == pytest.approx(18 * 50 * (95 + 125) / 1e6 * 100)


def test_cli_table_and_json(capsys):
    assert main(["busload", "--config", str(SCENARIO)]) == 0
    table = capsys.readouterr().out
    assert "19.80 %" in table and "OK" in table
    assert main(["busload", "--config", str(SCENARIO), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["within_goal"] and data["load_pct"] == 19.8 and data["bitrate"] == 1_000_000


def _fast_scenario(tmp_path, control_rate_hz: float) -> Path:
    """fig7 with its control loop (the rate the daemon sends references at) at ``control_rate_hz``."""
    raw = yaml.safe_load(SCENARIO.read_text())
    raw.setdefault("control", {})["rate_hz"] = control_rate_hz
    raw.setdefault("sim", {})["step_s"] = 1.0 / control_rate_hz  # the plant steps a whole control period
    for key in ("robot", "lab", "obstacles_file"):
        if isinstance(raw.get(key), str):
            raw[key] = str((SCENARIO.parent / raw[key]).resolve())
    fast = tmp_path / "fast.yaml"
    fast.write_text(yaml.safe_dump(raw))
    return fast


def test_the_load_follows_the_rate_the_daemon_sends_at(tmp_path, capsys):
    assert main(["busload", "--config", str(_fast_scenario(tmp_path, 100.0)), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    refs = next(m for m in data["messages"] if m["message"] == "JointRef_nn")
    assert refs["rate_hz"] == 100.0 and data["frames_per_s"] == 18 * (100 + 50)


def test_cli_fails_when_the_rates_overload_the_bus(tmp_path, capsys):
    assert main(["busload", "--config", str(_fast_scenario(tmp_path, 200.0)), "--bitrate", "500000"]) == 1
    assert "OVER THE GOAL" in capsys.readouterr().out


def test_cli_config_error_is_one_line_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\n")
    assert main(["busload", "--config", str(bad)]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_protocol_document_is_generated_from_the_current_dbc():
    result = subprocess.run([sys.executable, str(ROOT / "tools" / "gen_can_doc.py"), "--check"],
                            capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
