"""The daemon's real-time process settings: SCHED_FIFO where permitted, a reason (no crash) where not; a CPU
reserved for the loop, its helper processes on the others."""

import json
import os
import subprocess
import sys

import pytest

from mamba_core.config import CONFIG_DIR

CHILD = """
import os, sys
from mamba_hil.rt_process import use_fifo_scheduler, use_normal_scheduler
if sys.argv[1] == "unprivileged":
    os.setgid(65534); os.setuid(65534)
problem = use_fifo_scheduler(10)
print(problem, os.sched_getscheduler(0) == os.SCHED_FIFO)
use_normal_scheduler()
print(os.sched_getscheduler(0) == os.SCHED_OTHER)
"""


def child(mode: str) -> list[str]:
    proc = subprocess.run([sys.executable, "-c", CHILD, mode], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout.splitlines()


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to set and to drop privileges")
def test_fifo_is_set_where_permitted_and_dropped_again():
    assert child("privileged") == ["None True", "True"]


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to drop privileges")
def test_without_the_capability_it_says_why_and_the_process_runs_on():
    problem, fifo = child("unprivileged")[0].rsplit(" ", 1)
    assert problem.startswith("SCHED_FIFO 10 not set:") and fifo == "False"


PLACEMENT = """
import json, os, sys
from mamba_hil import rt_process
from mamba_hil.live_view import LiveView
from mamba_hil.run_log.log_writer import LogWriter
allowed = sorted(os.sched_getaffinity(0))
rt_process.reserve_cpu_for_loop(allowed[0])
view = LiveView(port=0)
writer = LogWriter(sys.argv[1], 0)
print(json.dumps({"loop": sorted(os.sched_getaffinity(0)), "view": sorted(os.sched_getaffinity(view._process.pid)),
                  "writer": sorted(os.sched_getaffinity(writer._process.pid)), "allowed": allowed}))
writer.close()
view.close()
"""


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs: one for the loop, one for its helpers")
def test_a_cpu_reserved_for_the_loop_keeps_the_log_writer_and_the_live_view_off_it(tmp_path):
    proc = subprocess.run([sys.executable, "-c", PLACEMENT, str(tmp_path / "run.mcap")], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    cpus = json.loads(proc.stdout.splitlines()[-1])
    loop = cpus["allowed"][0]
    assert cpus["loop"] == [loop]
    assert cpus["view"] == cpus["writer"] == [c for c in cpus["allowed"] if c != loop]  # the writer: a process of its own


def test_a_cpu_the_process_may_not_use_is_refused_in_one_line(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "mamba_hil.cli", "run", "--no-figures", "--with-sim", "--config",
                           str(CONFIG_DIR / "scenarios" / "hil_short.yaml"), "--runs-dir", str(tmp_path),
                           "--loop-cpu", str(max(os.sched_getaffinity(0)) + 1)], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2 and "--loop-cpu: CPU" in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    assert not any(tmp_path.iterdir())  # nothing ran
