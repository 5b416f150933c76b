"""Helpers for tests that run the daemon as a process."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from mamba_core.config import CONFIG_DIR
from mamba_hil.run_log import log_reader

STARTUP_TIMEOUT_S = 120.0
# The daemon and the simulator listen on fixed ports by default (zenoh on tcp/127.0.0.1:7447, so that ctl
# finds the daemon; the QTM emulator on 22223, its discovery on UDP 22226), which a lab PC's zenohd or
# another mamba-hil may hold. Tests never use them: their processes get a lab on free ports and a scenario
# without discovery (:func:`private_lab`, :func:`private_scenario`), or a network namespace of their own
# where a test is about the documented port itself (:func:`in_own_netns`). DAEMON_PROCESSES (one
# pytest-xdist worker, in turn: pyproject.toml's --dist loadgroup) is left for tests that must share
# something else.
DAEMON_PROCESSES = pytest.mark.xdist_group("daemon-processes")
# The lab scenarios that conftest.py's session fixture ``lab_runs`` runs once; the tests that read those runs
# share one worker, so that it is run once, not once per worker.
LAB_SCENARIOS = ("fig6", "fig7", "fig8")
LAB_RUNS = pytest.mark.xdist_group("lab-runs")


def cli(*args: str, **kwargs) -> subprocess.Popen:
    """``mamba-hil ARGS`` as a process; stdout and stderr piped as text unless ``kwargs`` say otherwise."""
    options = {"stdout": subprocess.PIPE, "stderr": subprocess.PIPE, "text": True, **kwargs}
    return subprocess.Popen([sys.executable, "-m", "mamba_hil.cli", *args], **options)


def start_sim(scenario: Path, port: int, **kwargs) -> subprocess.Popen:
    """``mamba-hil sim`` on vcan0 with its QTM emulator on ``port``, once that port listens."""
    proc = cli("sim", "--config", str(scenario), "--qtm-port", str(port), "--can-channel", "vcan0", **kwargs)
    deadline = time.monotonic() + STARTUP_TIMEOUT_S / 2
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"mamba-hil sim exited: {proc.communicate()[1][-2000:]}")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return proc
        time.sleep(0.2)
    raise AssertionError("mamba-hil sim did not come up")


def stop(proc: subprocess.Popen) -> int:
    """SIGTERM to a process still running, then wait for it; its exit status."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=60)
    return proc.returncode


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _merge(into: dict, changes: dict) -> dict:
    for key, value in changes.items():
        if isinstance(value, dict) and isinstance(into.get(key), dict):
            _merge(into[key], value)
        else:
            into[key] = value
    return into


def private_lab(folder: Path, name: str = "lab.yaml", **sections) -> Path:
    """``folder/name``: the default lab (everything on loopback) on ports free at this moment, for zenoh and
    the QTM server, with ``sections`` merged in (``zenoh={"key_prefix": ...}``)."""
    data = _merge({"zenoh": {"listen": [f"tcp/127.0.0.1:{free_port()}"]}, "qtm": {"port": free_port()}}, sections)
    path = Path(folder) / name
    path.write_text(yaml.safe_dump(data))
    return path


def zenoh_endpoint(lab: Path) -> str:
    """The zenoh endpoint a lab file's daemon listens on (where a client connects)."""
    return yaml.safe_load(Path(lab).read_text())["zenoh"]["listen"][0]


def private_scenario(folder: Path, base: Path = CONFIG_DIR / "scenarios" / "fig7.yaml", lab: Path | None = None,
                     name: str | None = None, **changes) -> Path:
    """``base`` written into ``folder`` (its robot by absolute path) on ``lab`` (default: a new
    :func:`private_lab`) and without the QTM emulator's discovery, with ``changes`` merged in
    (``duration_s=8.0``, ``control={...}``): the processes of a test meet nobody else's on a fixed port."""
    data = yaml.safe_load(Path(base).read_text())
    data["robot"] = str((Path(base).parent / data["robot"]).resolve())
    data["lab"] = str(lab if lab is not None else private_lab(folder))
    _merge(data, {"sim": {"mocap": {"server": {"discovery_port": None}}}})
    _merge(data, changes)
    path = Path(folder) / (name or Path(base).name)
    path.write_text(yaml.safe_dump(data))
    return path


def cli_in_own_netns(*args: str, **kwargs) -> subprocess.Popen:
    """:func:`cli` in a network namespace of its own with loopback up (``unshare -n``, which then is the
    process): a test of a documented fixed port meets nobody else on it. Skips where that is not permitted."""
    import shutil

    if shutil.which("unshare") is None or shutil.which("ip") is None:
        pytest.skip("needs unshare (util-linux) and ip (iproute2) for a network namespace of its own")
    probe = subprocess.run(["unshare", "-n", "ip", "link", "set", "lo", "up"], capture_output=True, text=True)
    if probe.returncode != 0:
        pytest.skip(f"a network namespace of its own is not permitted here: {probe.stderr.strip()}")
    options = {"stdout": subprocess.PIPE, "stderr": subprocess.PIPE, "text": True, **kwargs}
    return subprocess.Popen(["unshare", "-n", "sh", "-c", 'ip link set lo up && exec "$@"', "sh",
                             sys.executable, "-m", "mamba_hil.cli", *args], **options)


def logged_states(run_dir: Path) -> list[str]:
    """The states in a run's (flushed, not yet closed) log; none while the log writer has not written its
    first chunk (the run folder exists a moment before its run.mcap)."""
    try:
        return [m["state"] for m in log_reader.load(run_dir).channel("/state")]
    except Exception:  # noqa: BLE001 - not on disk yet, or its first chunk incomplete
        return []


def wait_for_state(runs: Path, state: str, proc: subprocess.Popen, timeout_s: float = STARTUP_TIMEOUT_S) -> Path:
    """Poll the daemon's (flushed, not yet closed) log under ``runs`` until it has reached ``state``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        for run_dir in runs.glob("*/"):
            if state in logged_states(run_dir):
                return run_dir
        time.sleep(0.2)
    raise AssertionError(f"the daemon never reached {state}")


def ctl(action: str, lab: Path) -> subprocess.CompletedProcess:
    """``mamba-hil ctl ACTION --lab LAB`` (a daemon that is not up yet just gets no reply)."""
    return subprocess.run([sys.executable, "-m", "mamba_hil.cli", "ctl", action, "--lab", str(lab)],
                          capture_output=True, text=True, timeout=60)


def rearm_then_exit(runs: Path, first: Path, lab: Path, proc: subprocess.Popen, timeout_s: float = 120.0) -> Path:
    """A persistent daemon whose first run has stopped: arm it until a second run is running, stop that
    run with SIGTERM, then end the daemon with a second SIGTERM between runs. Returns the second run."""

    def until(condition) -> None:
        deadline = time.monotonic() + timeout_s
        while not condition():
            assert time.monotonic() < deadline and proc.poll() is None  # the daemon stays up between runs
            time.sleep(0.5)

    def armed() -> bool:
        ctl("arm", lab)
        return len(list(runs.glob("*/"))) >= 2

    until(armed)
    second = next(d for d in runs.glob("*/") if d != first)
    until(lambda: "running" in logged_states(second))
    proc.send_signal(signal.SIGTERM)  # the second run stops in order ...
    until((second / "summary.json").exists)
    proc.send_signal(signal.SIGTERM)  # ... and a signal between runs ends the daemon
    proc.communicate(timeout=timeout_s)
    return second


def run_start_unix_s(run_dir: Path) -> float:
    """The Unix time of a run's t = 0 (its first message's log_time less its t): the daemon's control
    time is run-relative, its log times Unix time (mamba_hil.timebase)."""
    import json

    from mcap.records import Message
    from mcap.stream_reader import StreamReader

    with open(Path(run_dir) / log_reader.LOG_NAME, "rb") as f:
        for record in StreamReader(f).records:
            if isinstance(record, Message):
                try:
                    message = json.loads(record.data)
                except ValueError:  # a Foxglove channel's protobuf message
                    continue
                if isinstance(message, dict) and "t" in message:
                    return record.log_time * 1e-9 - message["t"]
    raise ValueError(f"{run_dir}: no message yet")


def wait_until_complete(run_dir: Path, timeout_s: float = 30.0) -> log_reader.RunLog:
    """The run's log once its writer (mamba_hil.run_log.log_writer, a process of its own, which outlives a killed
    daemon) has completed it, or as it is at the timeout."""
    deadline = time.monotonic() + timeout_s
    while not (log := log_reader.load(run_dir)).complete and time.monotonic() < deadline:
        time.sleep(0.05)
    return log
