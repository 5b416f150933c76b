"""config/sweeps/slurm.yaml makes a dask-jobqueue SLURM batch script with one single-threaded worker per
job (rendered by dask-jobqueue itself; no SLURM needed); without sbatch (or dask-jobqueue) the tool says
so in one line and ends."""

import subprocess
import sys
from pathlib import Path

import pytest

TOOL = Path(__file__).resolve().parents[1] / "tools" / "slurm-cluster"


def test_without_sbatch_the_tool_is_one_line_and_an_exit(tmp_path):
    out = subprocess.run([sys.executable, str(TOOL), "--jobs", "2"], capture_output=True, text=True, timeout=120,
                         env={"PATH": str(tmp_path), "HOME": str(tmp_path)})  # a PATH without sbatch
    assert out.returncode == 2 and out.stdout == ""
    assert out.stderr.count("\n") == 1 and "Traceback" not in out.stderr
    try:
        import dask_jobqueue  # noqa: F401
    except ImportError:
        assert "dask-jobqueue is not installed" in out.stderr
    else:
        assert out.stderr.startswith("slurm-cluster: no sbatch on PATH")


def test_the_example_cluster_file_renders_a_batch_script():
    pytest.importorskip("dask_jobqueue", reason="the slurm extra is not installed")
    out = subprocess.run([sys.executable, str(TOOL), "--print-job-script"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    script = out.stdout
    assert "#SBATCH --cpus-per-task=1" in script and "#SBATCH -t 01:00:00" in script
    assert "--nthreads 1" in script and "distributed.cli.dask_worker tcp://" in script
    assert "source .venv/bin/activate" in script
