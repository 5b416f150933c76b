"""A runs directory that fills mid-run, for real: a small tmpfs mounted for the test (in a mount namespace of
its own, so nothing outlives it) or a file-size limit (RLIMIT_FSIZE) on a child process.

The lost log is a fault with its response (``control.fault_response.log_lost``, stop by default): the run
stops in order with ``log_lost`` and exit status 1 (``fault``), the summary is written (it has room kept
from the run's start), every failure is one line, and nothing prints a traceback.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from mamba_core.config import CONFIG_DIR, load_mission
from mamba_hil.control_loop import ControlLoop, ModuleHealth
from mamba_hil.run_log import run_folder
from mamba_vocabulary import ExitCode, FaultKind, State, StopReason
from mamba_vocabulary.samples import PoseSample
from support.run_support import free_port, private_scenario

ROOT = Path(__file__).resolve().parents[1]
TMPFS_BYTES = 1 << 20  # a 20 s hil_short run writes ~3.4 MB: the disk fills after a few seconds of it


def _can_mount_a_tmpfs() -> str | None:
    """Why a private tmpfs cannot be mounted here (None: it can)."""
    if shutil.which("unshare") is None:
        return "needs unshare (util-linux) to mount a tmpfs in a mount namespace of its own"
    probe = subprocess.run(["unshare", "--mount", "--propagation", "private", "sh", "-c",
                            "mount -t tmpfs -o size=64k tmpfs /mnt"], capture_output=True, text=True)
    if probe.returncode != 0:
        return f"mounting a tmpfs is not permitted here (root in a mount namespace): {probe.stderr.strip()}"
    return None


def in_a_small_tmpfs(folder: Path, *command: str) -> subprocess.CompletedProcess:
    """``command`` with a tmpfs of TMPFS_BYTES mounted on ``folder``, seen by it alone (a mount namespace)."""
    reason = _can_mount_a_tmpfs()
    if reason is not None:
        pytest.skip(reason)
    folder.mkdir(parents=True, exist_ok=True)
    script = f'mount -t tmpfs -o size={TMPFS_BYTES} tmpfs "$1" && shift && "$@"'
    return subprocess.run(["unshare", "--mount", "--propagation", "private", "sh", "-c", script, "sh",
                           str(folder), *command], capture_output=True, text=True, timeout=300, cwd=ROOT)


@pytest.mark.parametrize("how", ["demo", "demo on one core", "run --with-sim"])
def test_a_runs_directory_that_fills_mid_run_stops_the_run_with_its_summary(tmp_path, how):
    """``demo`` (lockstep) or ``run --with-sim`` (the daemon in real time) into a 1 MiB tmpfs: the log writer
    meets ENOSPC a few seconds in. Before, the writer died with a chained traceback, the run went on
    unrecorded, ``write_summary`` raised, and no summary.json was left."""
    disk = tmp_path / "disk"
    scenario = private_scenario(tmp_path, CONFIG_DIR / "scenarios" / "hil_short.yaml", duration_s=20.0)
    if how == "run --with-sim":
        command = [sys.executable, "-m", "mamba_hil.cli", "run", "--with-sim", "--config", str(scenario),
                   "--runs-dir", str(disk / "runs"), "--qtm-port", str(free_port())]
    else:
        command = [sys.executable, "-m", "mamba_hil.cli", "demo", "--scenario", str(scenario),
                   "--out", str(disk / "runs"), "--quiet"]
    if how == "demo on one core":  # the log written in the run's process (log_writer.own_process_by_default)
        command = ["taskset", "-c", "0", *command]
    proc = in_a_small_tmpfs(disk, "sh", "-c", '"$@"; echo "@@ $?"; cat "$0"/runs/*/summary.json; echo @@; ls -a "$0"/runs/*/',
                            str(disk), *command)
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    _, status_and_summary, listing = proc.stdout.split("@@")
    status, _, summary_text = status_and_summary.partition("\n")
    assert int(status) == ExitCode.FAULT, proc.stdout + proc.stderr[-3000:]
    summary = json.loads(summary_text)
    assert summary["stop"]["reason"] == StopReason.LOG_LOST and summary["final_state"] == State.STOPPED  # in order
    assert "No space left on device" in summary["log_lost"] and summary["log_lost"] in summary["stop_reason"]
    assert summary["outcome"]["exit_code"] == ExitCode.FAULT
    assert summary["duration_s"] < 15.0  # it stopped: not driven on to the 20 s unrecorded
    lost = [line for line in proc.stderr.splitlines() if "the run log is lost" in line]
    assert len(lost) == 1 and "No space left on device" in lost[0], proc.stderr
    assert f"{FaultKind.LOG_LOST}: run log lost" in proc.stderr  # the fault, in the service log
    assert "summary.json.reserved" not in listing.split() and "summary.json.tmp" not in listing.split()


@pytest.fixture(scope="module")
def mission():
    m = load_mission(CONFIG_DIR / "scenarios" / "fig7.yaml")
    control = m.scenario.control.model_copy(update={"start_ramp_s": 0.2, "stop_ramp_s": 1.0})
    return m.with_scenario(m.scenario.model_copy(update={"control": control}))


def _running_loop(mission) -> tuple[ControlLoop, float]:
    loop = ControlLoop(mission)
    t = 0.0
    for k in range(100):
        if k % 5 == 0:
            loop.on_pose(PoseSample(t, k + 1, 0.01 * t, 0.0, 0.1, 0.0), t)
        loop.tick(t, ModuleHealth(np.zeros(loop.n_joints)))
        t += 0.02
    assert loop.state == State.RUNNING
    return loop, t


@pytest.mark.parametrize("response", ["stop", "abort"])
def test_the_response_to_a_lost_log_is_the_configured_one(mission, response):
    responses = mission.scenario.control.fault_response.model_copy(update={"log_lost": response})
    control = mission.scenario.control.model_copy(update={"fault_response": responses})
    loop, t = _running_loop(mission.with_scenario(mission.scenario.model_copy(update={"control": control})))
    loop.lose_log(t, "cannot write run.mcap: No space left on device")
    refs = loop.tick(t + 0.02, ModuleHealth(np.zeros(loop.n_joints))).horizontal
    assert loop.stop.reason == StopReason.LOG_LOST and loop.stop.reason.exit_code == ExitCode.FAULT
    if response == "abort":
        assert loop.state == State.ABORTED and not refs.any()
    else:
        assert loop.state == State.STOPPING and refs.any()  # the gait winds down


def test_a_lost_log_before_the_run_moves_ends_it_and_a_stop_under_way_keeps_its_reason(mission):
    waiting = ControlLoop(mission)
    waiting.start_waiting(0.0)
    waiting.lose_log(0.1, "cannot write run.mcap: File too large")
    assert waiting.state == State.STOPPED and waiting.stop.reason == StopReason.LOG_LOST
    loop, t = _running_loop(mission)
    loop.command("stop", t, origin="SIGTERM")
    loop.lose_log(t, "cannot write can.log: No space left on device")
    assert loop.state == State.STOPPING and loop.stop.reason == StopReason.OPERATOR_STOP


# The log writer under a file-size limit, both ways it runs: a child process with RLIMIT_FSIZE (its writer
# process inherits it) writes records past the limit, then closes: one line, no exception, the reason kept.
FILE_SIZE_LIMIT = textwrap.dedent(
    """
    import json, resource, sys, time
    from mamba_hil.run_log.log_writer import LogWriter
    from test_log_writer import run_messages
    resource.setrlimit(resource.RLIMIT_FSIZE, (100_000, 100_000))
    writer = LogWriter(sys.argv[1], 0, own_process=sys.argv[2] == "own")
    deadline = time.monotonic() + 60
    k = 0
    while writer.failure is None and time.monotonic() < deadline:  # as a run does, a tick at a time
        for channel, message, t in run_messages()[1:-1]:
            writer.write(channel, message, t + 1.2 * k)
        writer.flush_if_due(float(k))
        k += 1
    failure_before_close = writer.failure
    writer.close()
    print(json.dumps({"before_close": failure_before_close, "failure": writer.failure}))
    """
)


@pytest.mark.parametrize("own_process", ["own", "in the run's process"])
def test_a_file_size_limit_loses_the_log_in_one_line_without_an_exception(tmp_path, own_process):
    proc = subprocess.run([sys.executable, "-c", FILE_SIZE_LIMIT, str(tmp_path / "run.mcap"), own_process],
                          capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT / "tests"), str(ROOT)])})
    assert proc.returncode == 0 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
    report = json.loads(proc.stdout.splitlines()[-1])
    assert report["before_close"] == report["failure"] == "cannot write run.mcap: File too large"
    assert [line for line in proc.stderr.splitlines() if "the run log is lost" in line] != []
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr


SUMMARY_ON_A_FULL_DISK = textwrap.dedent(
    """
    import json, os, sys
    from pathlib import Path
    from mamba_hil.run_log import run_folder
    disk = Path(sys.argv[1])
    kept, bare = disk / "kept", disk / "bare"
    kept.mkdir(); bare.mkdir()
    run_folder.reserve_summary(kept)
    try:  # fill the disk to the last byte
        with open(disk / "filler", "wb") as f:
            while True:
                f.write(b"x" * 4096)
                f.flush()
    except OSError:
        pass
    summary = {"stop_reason": "run log lost: cannot write run.mcap: No space left on device", "x": list(range(300))}
    try:  # first: the kept summary frees the rest of its room once written
        run_folder.write_summary(bare, summary)
        bare_error = None
    except OSError as exc:
        bare_error = exc.strerror
    run_folder.write_summary(kept, summary)
    print(json.dumps({"kept": json.loads((kept / "summary.json").read_text()) == summary,
                      "kept_files": sorted(os.listdir(kept)), "bare_error": bare_error, "bare_files": os.listdir(bare)}))
    """
)


def test_the_summary_has_room_on_a_disk_that_filled_and_a_summary_without_it_leaves_nothing(tmp_path):
    disk = tmp_path / "disk"
    proc = in_a_small_tmpfs(disk, sys.executable, "-c", SUMMARY_ON_A_FULL_DISK, str(disk))
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout)
    assert report == {"kept": True, "kept_files": [run_folder.SUMMARY_NAME], "bare_error": "No space left on device",
                      "bare_files": []}
