"""A running sweep, as a separate process on a real local dask cluster of one worker (issue 24 §1):
10^6 points with --yes produce rows at once with bounded memory, the dashboard's printed link answers,
Ctrl-C ends in one line keeping the finished rows (no worker tracebacks), a lockstep worker killed
mid-point leaves no run folder behind, and a scheduler whose workers come late is waited for."""

import glob
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import psutil
import pyarrow.parquet as pq
import yaml

from mamba_core.config import CONFIG_DIR
from mamba_hil.sweep.results import PARTS_DIR, RESULTS_FILE

SCENARIOS = CONFIG_DIR / "scenarios"


def write_spec(folder: Path, axes: dict, base: Path = SCENARIOS / "fig7.yaml", runner: str = "kinematic") -> Path:
    path = folder / "spec.yaml"
    path.write_text(yaml.safe_dump({"base": str(base), "runner": runner, "axes": axes}, sort_keys=False))
    return path


def sweep(args: list[str], **kwargs) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "mamba_hil.cli", "sweep", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True, **kwargs)


def wait_for(condition, timeout_s: float, what: str, process: subprocess.Popen) -> None:
    end = time.monotonic() + timeout_s
    while not condition():
        if process.poll() is not None:
            raise AssertionError(f"the sweep ended ({process.returncode}) before {what}: {process.stderr.read()[-3000:]}")
        if time.monotonic() > end:
            os.killpg(process.pid, signal.SIGKILL)
            raise AssertionError(f"no {what} within {timeout_s} s")
        time.sleep(0.2)


def peak_rss_bytes(pid: int) -> int:
    status = Path(f"/proc/{pid}/status").read_text()
    return int(status.split("VmHWM:")[1].split()[0]) * 1024


def test_a_million_points_start_at_once_and_ctrl_c_keeps_the_finished_ones_in_one_line(tmp_path):
    axes = {"guidance.r_m_margin": {"linspace": [1.0, 1.5, 1000]}, "obstacles.0.center.1": {"linspace": [-0.5, 0.5, 1000]},
            "duration_s": [2.0]}
    out = tmp_path / "out"
    run = sweep([str(write_spec(tmp_path, axes)), "--out", str(out), "--workers", "1", "--yes", "--dashboard", "127.0.0.1:0"])
    wait_for(lambda: glob.glob(str(out / PARTS_DIR / "part-*.parquet")), 120, "rows of the 10^6 points", run)
    assert peak_rss_bytes(run.pid) < 1024**3
    dashboard = run.stderr.readline()
    assert dashboard.startswith("dask dashboard: http://127.0.0.1:")
    with urllib.request.urlopen(dashboard.split(": ", 1)[1].strip(), timeout=30) as page:  # the link a user opens
        assert page.status == 200
    os.killpg(run.pid, signal.SIGINT)  # as a terminal's Ctrl-C: the sweep and its worker processes
    _, err = run.communicate(timeout=120)
    assert run.returncode == 130
    assert "Traceback" not in err and len(err.splitlines()) == 1, err[-3000:]
    kept = pq.read_table(out / RESULTS_FILE)
    assert err == f"mamba-hil sweep: interrupted: {kept.num_rows} points kept in {out / RESULTS_FILE}; `--resume` continues\n"
    assert kept.column("point_index").to_pylist() == list(range(kept.num_rows))
    assert not (out / PARTS_DIR).exists()


def test_a_lockstep_worker_killed_mid_point_leaves_no_run_folder(tmp_path):
    # A short TMPDIR of the test's own: the forkserver's AF_UNIX socket lives there (at most 107 bytes of
    # path), and an xdist worker's tmp_path is longer than that.
    tmp = Path(tempfile.mkdtemp(prefix="mh-sweep-", dir="/tmp"))
    try:
        _killed_worker_leaves_nothing(tmp_path, tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _killed_worker_leaves_nothing(tmp_path, tmp) -> None:
    spec = write_spec(tmp_path, {"duration_s": [3.0]}, SCENARIOS / "hil_short.yaml", "lockstep")
    run = sweep([str(spec), "--out", str(tmp_path / "out"), "--workers", "1", "--dashboard", "off"],
                env={**os.environ, "TMPDIR": str(tmp)})
    wait_for(lambda: glob.glob(str(tmp / "**" / "mamba-hil-sweep-*" / "*"), recursive=True), 120, "a run folder", run)
    workers = [p for p in psutil.Process(run.pid).children(recursive=True)
               if "spawn_main" in " ".join(p.cmdline()) or "forkserver" in " ".join(p.parent().cmdline())]
    assert workers
    for worker in workers:
        worker.kill()  # mid-point: its run folder stays where it is
    _, err = run.communicate(timeout=300)
    assert run.returncode in (0, 1), err[-3000:]
    assert "Traceback" not in err
    # the sweep's scratch folder and every run folder in it are gone (dask's own dask-scratch-space stays)
    assert glob.glob(str(tmp / "**" / "mamba-hil-sweep-*"), recursive=True) == []
    assert pq.read_table(tmp_path / "out" / RESULTS_FILE).num_rows == 1


def test_a_scheduler_whose_workers_come_late_is_waited_for_with_the_count(tmp_path):
    from distributed import LocalCluster

    out = tmp_path / "out"
    spec = write_spec(tmp_path, {"guidance.r_m_margin": [1.0, 1.5], "duration_s": [2.0]})
    with LocalCluster(n_workers=0, processes=True, threads_per_worker=1, dashboard_address=None) as cluster:
        run = sweep([str(spec), "--out", str(out), "--scheduler", cluster.scheduler_address, "--wait-workers", "300"])
        waiting = run.stderr.readline()
        assert waiting.startswith(f"waiting for workers: 0 connected to {cluster.scheduler_address}"), waiting
        cluster.scale(1)  # the SLURM job starts
        _, err = run.communicate(timeout=300)
    assert run.returncode == 0, err[-3000:]
    assert err.startswith(f"dask scheduler {cluster.scheduler_address}: 1 worker threads")
    assert pq.read_table(out / RESULTS_FILE).num_rows == 2
