"""The exit status of ``demo`` and ``run`` for each outcome, on the host (``run --with-sim``: no vcan), as the
README's table says (``mamba_vocabulary.ExitCode``): the status is what a lab's script acts on, so a command
that exits 0 on a fault must fail a test.

Where each (command, outcome) is checked:

| outcome | ``demo`` | ``run`` (``--with-sim``) |
| --- | --- | --- |
| ok (0) | tests/test_demo.py (the lab runs) | tests/test_startup_failures.py (SIGTERM, SIGHUP: an orderly stop) |
| fault (1) | tests/test_recording_disk_full.py (the log lost) | tests/test_recording_disk_full.py (the log lost) |
| usage (2) | tests/test_startup_failures.py | tests/test_startup_failures.py |
| aborted (3) | here | tests/test_daemon_run.py (a second signal) |
| not started (4) | tests/test_outcomes.py | here |
| incomplete (5) | here | tests/test_zenoh_telemetry.py |
| r_s violated (6) | here | here |
"""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import pytest

from mamba_core.config import CONFIG_DIR
from mamba_vocabulary import ExitCode, State, StopReason
from support.run_support import cli, free_port, private_scenario

HIL_SHORT = CONFIG_DIR / "scenarios" / "hil_short.yaml"
# hil_short on a 6 m path with a small rock 1.6 m ahead whose r_m is just outside r_s: too late to turn away
# (the CM comes ~0.47 m into r_s in lockstep), 10 s: not to the path end.
THROUGH_R_S = {"duration_s": 10.0, "path": {"waypoints": [[0.0, 0.0], [6.0, 0.0]]},
               "obstacles": [{"name": "rock", "center": [1.6, 0.0], "r_s": 0.5, "r_m": 0.55}]}


def finished(proc, timeout_s: float = 300.0) -> tuple[int, str, str]:
    """The exit status, stdout and stderr of ``proc`` once it has ended (killed after ``timeout_s``)."""
    try:
        out, err = proc.communicate(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return proc.returncode, out, err


def summary_of(runs: Path) -> dict:
    (path,) = runs.glob("*/summary.json")
    return json.loads(path.read_text())


def test_demo_through_r_s_exits_r_s_violated(tmp_path):
    runs = tmp_path / "runs"
    status, out, err = finished(cli("demo", "--scenario", str(private_scenario(tmp_path, HIL_SHORT, **THROUGH_R_S)),
                            "--out", str(runs), "--quiet", "--no-figures"))
    assert status == ExitCode.R_S_VIOLATED, err[-3000:]
    assert summary_of(runs)["r_s_violated"] and "exit 6 (r_s_violated)" in out


def test_demo_short_of_the_path_end_exits_incomplete(tmp_path):
    runs = tmp_path / "runs"
    status, out, err = finished(cli("demo", "--scenario", str(private_scenario(tmp_path, HIL_SHORT, duration_s=5.0)),
                            "--out", str(runs), "--quiet", "--no-figures"))
    assert status == ExitCode.INCOMPLETE, err[-3000:]
    assert summary_of(runs)["stop"]["reason"] == StopReason.DURATION_REACHED


def test_demo_aborted_by_a_second_signal_exits_aborted(tmp_path):
    runs = tmp_path / "runs"
    proc = cli("demo", "--no-figures", "--scenario", str(private_scenario(tmp_path, HIL_SHORT, control={"stop_ramp_s": 20.0})),
               "--realtime", "--quiet", "--out", str(runs))
    try:
        deadline = time.monotonic() + 120
        while not list(runs.glob("*/config.yaml")):
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.2)
        time.sleep(3.0)  # into the run (real time)
        proc.send_signal(signal.SIGINT)  # an orderly stop (a 20 s ramp) ...
        time.sleep(1.0)
        proc.send_signal(signal.SIGINT)  # ... aborted
    finally:
        status, out, err = finished(proc)
    assert status == ExitCode.ABORTED, err[-3000:]
    summary = summary_of(runs)
    assert summary["final_state"] == State.ABORTED and summary["stop"]["reason"] == StopReason.OPERATOR_ABORT


def test_run_that_never_starts_exits_not_started(tmp_path):
    runs = tmp_path / "runs"
    # One module never reports (a silent module from the start): the wait for every module cannot end,
    # however fast the poses come (a wait of 0.01 s alone was won by the poses and modules under load).
    scenario = private_scenario(tmp_path, HIL_SHORT, control={"wait_timeout_s": 1.0},
                                sim={"faults": [{"at_s": 0.0, "kind": "silent", "node": 3}]})
    status, out, err = finished(cli("run", "--no-figures", "--with-sim", "--config", str(scenario), "--runs-dir", str(runs),
                            "--qtm-port", str(free_port())))
    assert status == ExitCode.NOT_STARTED, err[-3000:]
    assert summary_of(runs)["stop"]["reason"] == StopReason.WAIT_TIMEOUT


@pytest.mark.timeout(300)
def test_run_through_r_s_exits_r_s_violated(tmp_path):
    runs = tmp_path / "runs"
    scenario = private_scenario(tmp_path, HIL_SHORT, **THROUGH_R_S)
    status, out, err = finished(cli("run", "--no-figures", "--with-sim", "--config", str(scenario), "--runs-dir", str(runs),
                            "--qtm-port", str(free_port())))
    assert status == ExitCode.R_S_VIOLATED, err[-3000:]
    assert summary_of(runs)["r_s_violated"] and "exit 6 (r_s_violated)" in out

