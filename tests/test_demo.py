"""The simulated field run (``mamba-hil demo``): the lab scenarios end to end through the real drivers."""

import asyncio
import json
import subprocess
import sys

import numpy as np
import pytest

from mamba_core.config import CONFIG_DIR, load_mission
from mamba_core.config.scenario import SimFault
from mamba_hil.plots import FIGURE_NAMES
from mamba_hil.run_log import log_reader
from mamba_hil.runners.fault_campaign import with_faults
from mamba_hil.runners.lockstep import field_run
from mamba_vocabulary import ExitCode
from support import log_digest
from support.run_support import LAB_RUNS, LAB_SCENARIOS, cli
from support.scenario_support import short_scenario

CONTROL_CHANNELS = ("/guidance", "/control", "/joint_refs")


def short(mission, duration_s):
    return mission.with_scenario(mission.scenario.model_copy(update={"duration_s": duration_s}))


@pytest.fixture(params=LAB_SCENARIOS)
def lab_run(request, lab_runs):
    proc, run_dir = lab_runs[request.param]
    return request.param, proc, run_dir


@LAB_RUNS
def test_lab_scenario_avoids_the_obstacle_and_returns_to_the_path(lab_run):
    name, proc, run_dir = lab_run
    assert proc.returncode == 0, proc.stderr
    s = json.loads((run_dir / "summary.json").read_text())
    mission = load_mission(CONFIG_DIR / "scenarios" / f"{name}.yaml")
    assert s["r_s_violated"] is False and s["min_clearance_m"][0] > 0.0
    into2 = [sw for sw in s["mode_switches"] if sw["to"] == 2]
    assert into2 and all(sw["distance_m"] < mission.obstacles[0].r_m for sw in into2)
    assert abs(s["final_cross_track_mean_m"]) < 0.1
    assert s["final_state"] == "stopped" and s["stop_reason"] == "path end reached"
    assert "r_s violated:       no" in proc.stdout and str(run_dir) in proc.stdout


@LAB_RUNS
def test_lab_scenario_log_is_complete_and_consistent_with_the_rates(lab_run):
    name, _, run_dir = lab_run
    log = log_reader.load(run_dir)
    assert log.complete
    for channel in ("/mission", "/state", "/pose", "/cm", "/guidance", "/control", "/joint_refs",
                    "/module_status", "/loop_timing", "/truth"):
        assert log.count(channel) > 0, channel
    mission = load_mission(CONFIG_DIR / "scenarios" / f"{name}.yaml")
    t = log.column("/joint_refs", "t")
    span = t[-1] - t[0]
    control_hz = mission.scenario.control.rate_hz
    assert log.count("/joint_refs") == pytest.approx(span * control_hz + 1, abs=2)
    pose_hz = mission.lab.qtm.stream_rate_hz
    assert log.count("/pose") == pytest.approx(span * pose_hz, rel=0.02)
    n_modules = len(mission.robot.modules)
    status_hz = mission.robot.can.status_rate_hz
    nodes = [n for m in log.channel("/module_status") for n in m["node_id"]]
    sequences = [k for m in log.channel("/module_status") for k in m["sequence"]]
    assert len(nodes) == len(sequences) == pytest.approx(span * status_hz * n_modules, rel=0.02)
    for node in set(nodes):  # every frame logged: no module's sequence skips a number
        gaps = np.diff([k for n, k in zip(nodes, sequences, strict=True) if n == node]) % 256
        assert set(gaps) == {1}, node
    running = [m for m in log.channel("/state") if m["state"] in ("running", "stopped")]
    t_run, t_stop = running[0]["t"], running[-1]["t"]
    assert log.count("/guidance") == pytest.approx((t_stop - t_run) * pose_hz, rel=0.05)
    for name_ in ("trajectory.png", "heading.png", "phi0.png", "config.yaml"):
        assert (run_dir / name_).stat().st_size > 0


@LAB_RUNS
def test_lab_scenario_log_is_the_reference_log(lab_run):
    """The lockstep log is the one of the reference code (d7c7eb4), apart from the changes recorded in
    tests/fixtures/lockstep_digests.json with their reasons (tests/support/log_digest.py says how to add one)."""
    name, _, run_dir = lab_run
    expected = log_digest.load_fixture()["scenarios"][name]
    changed = log_digest.differences(expected, log_digest.digest(run_dir))
    assert not changed, (f"{name}: {changed} differ from the reference; if intended, "
                         f"run: python tests/support/log_digest.py update {run_dir} --reason '...'")


def test_demo_without_figures_leaves_the_rest_of_the_folder_and_plot_draws_them_later(tmp_path):
    runs = tmp_path / "runs"
    proc = cli("demo", "--no-figures", "--quiet", "--scenario", str(short_scenario(tmp_path, 5.0)), "--out", str(runs))
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == ExitCode.INCOMPLETE, err  # 5 s: short of the path end
    (run_dir,) = runs.iterdir()
    assert not list(run_dir.glob("*.png")) and log_reader.load(run_dir).complete
    assert {"config.yaml", "can.log", "summary.json"} <= {p.name for p in run_dir.iterdir()}
    plot = subprocess.run([sys.executable, "-m", "mamba_hil.cli", "plot", str(run_dir)], capture_output=True, text=True,
                          timeout=120)
    assert plot.returncode == 0, plot.stderr
    assert sorted(p.name for p in run_dir.glob("*.png")) == sorted(FIGURE_NAMES)


def test_lockstep_runs_are_deterministic(tmp_path):
    mission = short(load_mission(CONFIG_DIR / "scenarios" / "fig7.yaml"), 40.0)
    dirs = [asyncio.run(field_run(mission, tmp_path / str(k), figures=False)).run_dir for k in range(2)]
    assert not list(dirs[0].glob("*.png"))  # figures=False: none drawn, the log complete
    logs = [log_reader.load(d) for d in dirs]
    for channel in CONTROL_CHANNELS:
        a, b = (lg.channel(channel) for lg in logs)
        assert len(a) > 100 and a == b, channel


def test_lockstep_runs_side_by_side_leave_the_qtm_discovery_port_alone(tmp_path, caplog):
    """Each lockstep run's emulator is private (a free loopback port): none binds the discovery port, so
    parallel runs (sweeps, campaigns, pytest-xdist workers) do not race for it."""
    mission = short(load_mission(CONFIG_DIR / "scenarios" / "fig7.yaml"), 2.0)
    assert mission.scenario.sim.mocap.server.discovery_port is not None  # the scenario asks for discovery

    async def both():
        return await asyncio.gather(*(field_run(mission, tmp_path / str(k), figures=False) for k in range(2)))

    with caplog.at_level("WARNING", logger="sim_plant.qtm_server"):
        results = asyncio.run(both())
    assert all(r.summary["poses"] > 0 for r in results)
    assert not [r.message for r in caplog.records if "discovery" in r.message]


T_FAULT = 12.0


def run_with_module_fault(tmp_path, node, fault):
    """A 40 s fig7 run in which module ``node`` gets ``fault`` at T_FAULT (the scenario's sim.faults)."""
    mission = with_faults(short(load_mission(CONFIG_DIR / "scenarios" / "fig7.yaml"), 40.0),
                         SimFault(at_s=T_FAULT, kind=fault, node=node))
    result = asyncio.run(field_run(mission, tmp_path, figures=False))
    return mission, log_reader.load(result.run_dir)


def test_a_leak_mid_run_aborts_within_a_tick_and_is_logged(tmp_path):
    mission, log = run_with_module_fault(tmp_path, 5, "leak")
    t_fault = T_FAULT
    last = log.channel("/state")[-1]
    assert last["state"] == "aborted" and "leak" in last["reason"]
    assert t_fault <= last["t"] <= t_fault + 3 / mission.robot.can.status_rate_hz + 0.02
    leak = [f for f in log.channel("/faults") if f["kind"] == "leak"]
    assert leak and leak[0]["node_id"] == 5
    after = [m["horizontal"] for m in log.channel("/joint_refs") if m["t"] >= last["t"]]
    assert after and np.all(np.array(after) == 0.0)


def test_a_silent_module_stops_in_order_within_the_module_timeout(tmp_path):
    mission, log = run_with_module_fault(tmp_path, 8, "silent")
    t_fault = T_FAULT
    states = log.channel("/state")
    stopping = next(m for m in states if m["state"] == "stopping")
    assert "module 8" in stopping["reason"] and "silent" in stopping["reason"]
    timeout = mission.scenario.control.module_timeout_s
    assert t_fault < stopping["t"] <= t_fault + timeout + 2 / mission.robot.can.status_rate_hz + 0.02
    assert states[-1]["state"] == "stopped"
    refs = np.array([m["horizontal"] for m in log.channel("/joint_refs")])
    np.testing.assert_allclose(refs[-1], 0.0, atol=1e-12)


def test_a_pose_dropout_holds_straight_then_stops(tmp_path):
    """The mocap loses the body (QTM sends NaN) for good from t = 12 s."""
    t_fault = 12.0
    mission = with_faults(short(load_mission(CONFIG_DIR / "scenarios" / "fig7.yaml"), 40.0),
                         SimFault(at_s=t_fault, kind="pose_dropout", value=40.0 - t_fault))
    c = mission.scenario.control
    result = asyncio.run(field_run(mission, tmp_path, figures=False))
    log = log_reader.load(result.run_dir)
    warn = next(f for f in log.channel("/faults") if f["kind"] == "pose_timeout")
    stopping = next(m for m in log.channel("/state") if m["state"] == "stopping")
    last_valid = max(m["t"] for m in log.channel("/pose") if m["valid"])
    assert last_valid <= t_fault
    assert warn["t"] - last_valid == pytest.approx(c.pose_timeout_s, abs=0.05)
    assert stopping["t"] - last_valid == pytest.approx(c.pose_lost_timeout_s, abs=0.05)
    assert "pose lost" in stopping["reason"]
    invalid = [m for m in log.channel("/pose") if not m["valid"]]
    assert invalid and all(m["x"] is None for m in invalid)
    phi0_after = [m["phi0"] for m in log.channel("/control") if m["t"] > last_valid]
    assert phi0_after == []  # no guidance from invalid poses
