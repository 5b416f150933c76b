"""``mamba-hil run`` as a process: signals, the run folder, and a SIGKILL that leaves a readable log.

The daemon runs in real time beside the simulated robot in the same process (``--with-sim``: a
python-can virtual bus and QTM on loopback), so these tests need no vcan; the two-process version over
vcan0 is in test_hil_vcan.py.
"""

import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from mamba_core.config import CONFIG_DIR, load_mission
from mamba_hil.run_log import log_reader
from mamba_hil.run_log.log_writer import own_process_by_default
from mamba_vocabulary import ExitCode
from support.run_support import ctl, free_port, private_scenario, rearm_then_exit, wait_for_state, wait_until_complete


@pytest.fixture
def short_scenario(tmp_path):
    """fig7 for 60 s on a lab of free ports, without the emulator's discovery (tests that give ``--lab``
    choose their own free ports)."""
    return private_scenario(tmp_path, duration_s=60.0, control={"stop_ramp_s": 2.0, "start_ramp_s": 1.0},
                            name="short.yaml")


@pytest.fixture(autouse=True)
def no_leftover_processes(monkeypatch):
    """Every process a test starts is killed at its end, passed or failed (a --persist daemon never exits)."""
    started: list[subprocess.Popen] = []
    real_popen = subprocess.Popen

    def tracked(*args, **kwargs):
        proc = real_popen(*args, **kwargs)
        started.append(proc)
        return proc

    monkeypatch.setattr(subprocess, "Popen", tracked)
    yield
    for proc in started:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def start_daemon(scenario: Path, runs: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "mamba_hil.cli", "run", "--config", str(scenario), "--with-sim",
         "--runs-dir", str(runs), "--qtm-port", str(free_port())],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )


def test_sigterm_gives_an_orderly_stop_and_a_complete_run_folder(short_scenario, tmp_path):
    proc = start_daemon(short_scenario, tmp_path)
    run_dir = wait_for_state(tmp_path, "running", proc)
    time.sleep(2.0)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    log = log_reader.load(run_dir)
    assert log.complete
    states = [m["state"] for m in log.channel("/state")]
    assert states == ["wait", "armed", "running", "stopping", "stopped"]
    assert log.channel("/state")[3]["reason"] == "stop by SIGTERM"
    refs = np.array([m["horizontal"] for m in log.channel("/joint_refs")])
    t = log.column("/joint_refs", "t")
    limit = load_mission(short_scenario).robot.joints.max_rate_rad_s
    rates = np.abs(np.diff(refs, axis=0)) / np.diff(t)[:, None]
    assert np.max(rates) <= limit * 1.001  # slew-limited on the daemon's own clock: nothing jumps
    np.testing.assert_allclose(refs[-1], 0.0, atol=1e-9)
    for name in ("config.yaml", "summary.json", "trajectory.png", "heading.png", "phi0.png"):
        assert (run_dir / name).stat().st_size > 0, name
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["final_state"] == "stopped" and summary["stop_reason"] == "stop by SIGTERM"
    assert summary["log_counts"]["/pose"] > 0 and summary["log_counts"]["/module_status"] > 0


def test_a_second_signal_aborts_to_zero_at_once(short_scenario, tmp_path):
    proc = start_daemon(short_scenario, tmp_path)
    run_dir = wait_for_state(tmp_path, "running", proc)
    time.sleep(3.0)
    proc.send_signal(signal.SIGINT)
    time.sleep(0.3)
    proc.send_signal(signal.SIGINT)
    proc.communicate(timeout=60)
    assert proc.returncode == 3
    log = log_reader.load(run_dir)
    states = log.channel("/state")
    assert [m["state"] for m in states][-2:] == ["stopping", "aborted"]
    t_abort = states[-1]["t"]
    after = [m["horizontal"] for m in log.channel("/joint_refs") if m["t"] >= t_abort]
    assert after and all(math.isclose(v, 0.0, abs_tol=0.0) for refs in after for v in refs)


def test_sigkill_leaves_a_readable_log(short_scenario, tmp_path):
    proc = start_daemon(short_scenario, tmp_path)
    run_dir = wait_for_state(tmp_path, "running", proc)
    time.sleep(3.0)
    killed_at = time.monotonic()
    proc.kill()
    proc.communicate(timeout=30)
    own = own_process_by_default()  # a log writer of its own outlives the daemon and completes the file
    log = wait_until_complete(run_dir) if own else log_reader.load(run_dir)
    assert log.complete == own
    poses = log.column("/pose", "t")
    refs_t = log.column("/joint_refs", "t")
    # at most the last second is lost: the log runs to within ~1 s of the kill (the daemon's clock)
    running_since = next(m["t"] for m in log.channel("/state") if m["state"] == "running")
    assert refs_t[-1] - running_since >= 3.0 - 1.0 - (time.monotonic() - killed_at)
    assert len(poses) > 10


def test_bad_config_is_one_line_and_a_nonzero_exit(tmp_path):
    f = tmp_path / "bad.yaml"
    data = yaml.safe_load((CONFIG_DIR / "scenarios" / "fig7.yaml").read_text())
    data["robot"] = str(CONFIG_DIR / "robot" / "mamba.yaml")
    data["heading"]["kp"] = -1
    f.write_text(yaml.safe_dump(data))
    for command in ("run", "sim"):
        out = subprocess.run([sys.executable, "-m", "mamba_hil.cli", command, "--config", str(f)],
                             capture_output=True, text=True, timeout=60)
        assert out.returncode == 2
        assert "Traceback" not in out.stderr
        assert out.stderr.strip().count("\n") == 0 and "heading.kp" in out.stderr
    assert not any(tmp_path.glob("*/run.mcap"))  # nothing started


def test_zenoh_commands_drive_the_lifecycle(short_scenario, tmp_path):
    zport = free_port()
    lab = tmp_path / "lab.yaml"
    lab.write_text(yaml.safe_dump({"zenoh": {"listen": [f"tcp/127.0.0.1:{zport}"]}}))
    proc = subprocess.Popen(
        [sys.executable, "-m", "mamba_hil.cli", "run", "--no-figures", "--config", str(short_scenario), "--lab", str(lab),
         "--with-sim", "--wait-for-start", "--runs-dir", str(tmp_path), "--qtm-port", str(free_port())],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    run_dir = wait_for_state(tmp_path, "armed", proc)

    def command(action):
        out = ctl(action, lab)
        assert out.returncode == 0, out.stderr
        return json.loads(out.stdout)

    time.sleep(1.0)
    assert command("status")["state"] == "armed"  # no start command yet: it stays armed
    command("start")
    wait_for_state(tmp_path, "running", proc)
    refused_arm = ctl("arm", lab)  # wrong state: refused, logged, harmless, and ctl says so
    assert refused_arm.returncode == ExitCode.REFUSED and "refused by the daemon" in refused_arm.stderr
    assert json.loads(refused_arm.stdout)["state"] == "running"
    time.sleep(1.0)
    command("stop")
    proc.communicate(timeout=60)
    assert proc.returncode == 0
    log = log_reader.load(run_dir)
    states = log.channel("/state")
    assert [m["state"] for m in states] == ["wait", "armed", "running", "stopping", "stopped"]
    assert states[2]["reason"] == "start by zenoh" and states[3]["reason"] == "stop by zenoh"
    refused = [f for f in log.channel("/faults") if f["kind"] == "command_refused"]
    assert len(refused) == 1 and "'arm'" in refused[0]["message"]


def test_a_persistent_daemon_is_rearmed_for_a_second_run(short_scenario, tmp_path):
    zport = free_port()
    lab = tmp_path / "lab.yaml"
    lab.write_text(yaml.safe_dump({"zenoh": {"listen": [f"tcp/127.0.0.1:{zport}"]}}))
    runs = tmp_path / "runs"
    proc = subprocess.Popen(
        [sys.executable, "-m", "mamba_hil.cli", "run", "--config", str(short_scenario), "--lab", str(lab),
         "--with-sim", "--persist", "--runs-dir", str(runs), "--qtm-port", str(free_port())],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )

    first = wait_for_state(runs, "running", proc)
    ctl("stop", lab)
    wait_for_state(runs, "stopped", proc)
    # Between the runs: the state the last one ended in (a status sent in the last 80 ms before the log's
    # "stopped" may still say "stopping": the answer is the latest status, and a later one follows).
    for _ in range(3):
        between = ctl("status", lab)
        assert between.returncode == 0, between.stderr
        if json.loads(between.stdout)["state"] == "stopped":
            break
    assert json.loads(between.stdout)["state"] == "stopped", between.stdout
    second = rearm_then_exit(runs, first, lab, proc)
    assert proc.returncode == 0
    for run_dir in (first, second):
        log = log_reader.load(run_dir)
        assert log.complete and [m["state"] for m in log.channel("/state")][-1] == "stopped"
        assert (run_dir / "trajectory.png").exists()


def test_the_daemon_takes_its_poses_from_the_zenoh_mocap_bridge(short_scenario, tmp_path):
    """pose_source: zenoh. The simulated QTM feeds mamba-hil mocap-bridge, which republishes on zenoh."""
    qtm_port, zenoh_port = free_port(), free_port()
    daemon_lab = tmp_path / "daemon-lab.yaml"
    daemon_lab.write_text(yaml.safe_dump({"pose_source": "zenoh", "qtm": {"port": qtm_port},
                                          "zenoh": {"listen": [f"tcp/127.0.0.1:{zenoh_port}"]}}))
    bridge_lab = tmp_path / "bridge-lab.yaml"
    bridge_lab.write_text(yaml.safe_dump({"qtm": {"port": qtm_port},
                                          "zenoh": {"listen": [], "connect": [f"tcp/127.0.0.1:{zenoh_port}"]}}))
    runs = tmp_path / "runs"
    daemon = subprocess.Popen(
        [sys.executable, "-m", "mamba_hil.cli", "run", "--no-figures", "--config", str(short_scenario), "--lab", str(daemon_lab),
         "--with-sim", "--runs-dir", str(runs)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    bridge = subprocess.Popen([sys.executable, "-m", "mamba_hil.cli", "mocap-bridge", "--config", str(bridge_lab)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        run_dir = wait_for_state(runs, "running", daemon)
        time.sleep(3.0)
        daemon.send_signal(signal.SIGTERM)
        daemon.communicate(timeout=60)
    finally:
        bridge.send_signal(signal.SIGTERM)
        bridge.communicate(timeout=30)
        if daemon.poll() is None:
            daemon.kill()
    assert daemon.returncode == 0
    log = log_reader.load(run_dir)
    poses = log.channel("/pose")
    assert poses and {p["source"] for p in poses} == {"zenoh"}
    assert log.count("/guidance") > 10
    assert [m["state"] for m in log.channel("/state")][-1] == "stopped"
