"""What `mamba-hil sweep` and `sweep plot` refuse, each in one line with exit status 2 and nothing left
behind (issue 24 §1, §3): a scheduler that is not there, a scheduler without workers past the wait,
`--resume` on a truncated, foreign or non-regular table, a folder another sweep holds, and hostile
result files for `sweep plot` (hypothesis), read within bounded memory."""

import os
import resource
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mamba_core.config import CONFIG_DIR
from mamba_hil.cli import main
from mamba_hil.sweep import results
from mamba_hil.sweep.engine import sweep_lock
from mamba_hil.sweep.plots import FIGURES
from mamba_hil.sweep.results import RESULTS_FILE, ResultsStore, schema
from mamba_hil.sweep.spec import load_spec

FIG7 = CONFIG_DIR / "scenarios" / "fig7.yaml"
AXES = {"guidance.r_m_margin": [1.0, 1.5], "obstacles.0.center.1": [0.0, 0.5], "duration_s": [2.0]}


def write_spec(folder: Path, axes: dict = AXES) -> Path:
    path = folder / "spec.yaml"
    path.write_text(yaml.safe_dump({"base": str(FIG7), "runner": "kinematic", "axes": axes}, sort_keys=False))
    return path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def one_line(text: str) -> str:
    assert text.count("\n") == 1 and "Traceback" not in text, text[-3000:]
    return text


@pytest.mark.parametrize("address", ["tcp://127.0.0.1:{port}", "nothing-here:{port}", "tcp://[::1:{port}"])
def test_a_scheduler_that_is_not_there_is_one_line_exit_2_and_leaves_no_table(tmp_path, address):
    spec, out = write_spec(tmp_path), tmp_path / "out"
    run = subprocess.run([sys.executable, "-m", "mamba_hil.cli", "sweep", str(spec), "--out", str(out),
                          "--scheduler", address.format(port=free_port())], capture_output=True, text=True, timeout=60)
    assert run.returncode == 2, run.stderr[-3000:]
    assert "no dask scheduler answers" in one_line(run.stderr)
    assert not ResultsStore(out, load_spec(spec).axes).exists()  # the next run is not blocked


def test_a_scheduler_without_workers_says_so_and_gives_up_after_the_wait(tmp_path):
    from distributed import LocalCluster

    spec, out = write_spec(tmp_path), tmp_path / "out"
    with LocalCluster(n_workers=0, processes=False, dashboard_address=None, scheduler_port=free_port()) as cluster:
        run = subprocess.run([sys.executable, "-m", "mamba_hil.cli", "sweep", str(spec), "--out", str(out),
                              "--scheduler", cluster.scheduler_address, "--wait-workers", "1.5"],
                             capture_output=True, text=True, timeout=60)
    assert run.returncode == 2
    waiting, gave_up = run.stderr.splitlines()
    assert waiting.startswith("waiting for workers: 0 connected") and "giving up after 1.5 s" in waiting
    assert "has had no worker for" in gave_up and "--wait-workers 1.5" in gave_up
    assert not (out / RESULTS_FILE).exists()


def resume(tmp_path: Path, capsys) -> tuple[int, str]:
    spec = write_spec(tmp_path)
    out = tmp_path / "out"
    (out / "spec.yaml").write_text(yaml.safe_dump(load_spec(spec).resolved(), sort_keys=False))
    code = main(["sweep", str(spec), "--out", str(out), "--resume", "--dashboard", "off"])
    return code, one_line(capsys.readouterr().err)


def this_specs_table(tmp_path: Path) -> pa.Table:
    spec = load_spec(write_spec(tmp_path))
    rows = [{"point_key": p.key, "point_index": p.index, **p.params, "status": "ok"} for p in spec.points()]
    return pa.Table.from_pylist(rows, schema=schema(spec.axes))


def test_resume_on_a_truncated_table_names_the_file_and_what_to_do(tmp_path, capsys):
    (tmp_path / "out").mkdir()
    pq.write_table(this_specs_table(tmp_path), tmp_path / "out" / RESULTS_FILE)
    whole = (tmp_path / "out" / RESULTS_FILE).read_bytes()
    (tmp_path / "out" / RESULTS_FILE).write_bytes(whole[: len(whole) // 2])
    code, err = resume(tmp_path, capsys)
    assert code == 2 and f"{tmp_path / 'out' / RESULTS_FILE}: not a readable parquet table" in err
    assert "move it away, or run into another --out" in err


@pytest.mark.parametrize("foreign", ["other columns", "other points", "a FIFO", "a folder"])
def test_resume_on_a_foreign_table_names_the_file_and_what_to_do(tmp_path, capsys, foreign):
    out = tmp_path / "out"
    out.mkdir()
    table = this_specs_table(tmp_path)
    if foreign == "other columns":
        pq.write_table(pa.table({"a": [1, 2]}), out / RESULTS_FILE)
    elif foreign == "other points":
        keys = table.column("point_key").to_pylist()
        pq.write_table(table.set_column(0, "point_key", pa.array(keys[::-1])), out / RESULTS_FILE)
    elif foreign == "a FIFO":
        os.mkfifo(out / RESULTS_FILE)
    else:
        (out / RESULTS_FILE).mkdir()
    code, err = resume(tmp_path, capsys)
    assert code == 2 and err.startswith(f"mamba-hil sweep: {out / RESULTS_FILE}")
    assert {"other columns": "other columns than this spec's", "other points": "not a point of this spec",
            "a FIFO": "not a regular file", "a folder": "not a regular file"}[foreign] in err


def test_a_folder_another_sweep_holds_is_refused_and_left_alone(tmp_path, capsys):
    spec, out = write_spec(tmp_path), tmp_path / "out"
    with sweep_lock(out):  # as the first sweep holds it while it runs
        code = main(["sweep", str(spec), "--out", str(out), "--dashboard", "off", "--workers", "1"])
        err = one_line(capsys.readouterr().err)
        assert code == 2 and f"{out} is in use by another sweep (pid {os.getpid()})" in err
        assert sorted(p.name for p in out.iterdir()) == [".sweep.lock"]
    # released with its holder: the next sweep runs
    assert main(["sweep", str(spec), "--out", str(out), "--dashboard", "off", "--workers", "1"]) == 0
    assert pq.read_table(out / RESULTS_FILE).num_rows == 4


def test_the_lock_is_released_when_its_holder_is_killed(tmp_path):
    out = tmp_path / "out"
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time; from pathlib import Path; "
                               "from mamba_hil.sweep.engine import sweep_lock\n"
                               f"with sweep_lock(Path({str(out)!r})):\n print('held', flush=True); time.sleep(600)"],
                              stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline() == "held\n"
    with pytest.raises(Exception, match="in use by another sweep"):
        with sweep_lock(out):
            pass
    holder.kill()
    holder.wait()
    with sweep_lock(out):
        pass


# sweep plot on hostile files
def good_table(n: int = 6) -> pa.Table:
    rows = [{"point_key": f"k{i}", "point_index": i, "guidance.r_m_margin": [1.0, 1.5][i % 2],
             "obstacles.0.center.1": float(i // 2), "status": "ok", "r_s_violated": i == 3, "min_clearance_min_m": 0.1 * i - 0.2,
             "final_cross_track_mean_m": 0.01 * i} for i in range(n)]
    return pa.Table.from_pylist(rows, schema=schema(load_spec(CONFIG_DIR / "sweeps" / "fig7-small.yaml").axes))


def plot(out: Path, capsys, x: str = "obstacles.0.center.1", y: str = "guidance.r_m_margin") -> tuple[int, str]:
    code = main(["sweep", "plot", str(out), "--x", x, "--y", y, "--figures", str(out / "figs")])
    captured = capsys.readouterr()
    return code, captured.err


def test_sweep_plot_draws_a_good_table(tmp_path, capsys):
    pq.write_table(good_table(), tmp_path / RESULTS_FILE)
    code, err = plot(tmp_path, capsys)
    assert code == 0 and err == ""
    assert sorted(p.name for p in (tmp_path / "figs").iterdir()) == sorted(FIGURES)


def test_sweep_plot_refuses_a_row_group_that_would_expand_beyond_the_bound(tmp_path, capsys, monkeypatch):
    table = good_table(1).set_column(good_table(1).schema.get_field_index("summary_json"), "summary_json",
                                     pa.array(["x" * 5_000_000], pa.string()))
    pq.write_table(table, tmp_path / RESULTS_FILE, compression="zstd")
    assert (tmp_path / RESULTS_FILE).stat().st_size < 50_000  # a 5 MB string in a few KB: a small bomb
    monkeypatch.setattr(results, "MAX_ROW_GROUP_BYTES", 1_000_000)
    code, err = plot(tmp_path, capsys)
    assert code == 2 and "row group 0 expands to 5 MiB" in one_line(err)


def test_sweep_plot_refuses_a_grid_too_large_to_map(tmp_path, capsys):
    n = 2000
    t = good_table(n)
    t = t.set_column(t.schema.get_field_index("obstacles.0.center.1"), "obstacles.0.center.1",
                     pa.array(np.arange(n, dtype=float)))
    t = t.set_column(t.schema.get_field_index("guidance.r_m_margin"), "guidance.r_m_margin", pa.array(np.arange(n, dtype=float)))
    pq.write_table(t, tmp_path / RESULTS_FILE)
    code, err = plot(tmp_path, capsys)
    assert code == 2 and "too many cells to map" in one_line(err)


def test_sweep_plot_refuses_a_fifo_at_once(tmp_path, capsys):
    os.mkfifo(tmp_path / RESULTS_FILE)
    code, err = plot(tmp_path, capsys)
    assert code == 2 and "not a regular file" in one_line(err)


def _hostile_file(kind: str, data: st.DataObject) -> bytes | pa.Table:
    good = good_table()
    if kind == "bytes":
        return data.draw(st.binary(max_size=2000))
    buffer = pa.BufferOutputStream()
    pq.write_table(good, buffer)
    whole = bytearray(buffer.getvalue().to_pybytes())
    if kind == "truncated":
        return bytes(whole[: data.draw(st.integers(0, len(whole) - 1))])
    if kind == "flipped":
        for _ in range(data.draw(st.integers(1, 8))):
            whole[data.draw(st.integers(0, len(whole) - 1))] = data.draw(st.integers(0, 255))
        return bytes(whole)
    # a parquet table whose columns are what a sweep never writes
    column = data.draw(st.sampled_from(good.column_names))
    values = data.draw(st.lists(st.one_of(st.none(), st.floats(), st.integers(-2**63, 2**63 - 1), st.text(max_size=5),
                                          st.booleans()), min_size=good.num_rows, max_size=good.num_rows))
    kinds = {type(v) for v in values if v is not None}
    if len(kinds) > 1:
        values = [None if v is None else str(v) for v in values]
    columns = {name: good.column(name) for name in good.column_names}
    if data.draw(st.booleans()):
        columns[column] = pa.array(values)
    else:
        del columns[column]
    return pa.table(columns)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(kind=st.sampled_from(["bytes", "truncated", "flipped", "table"]), data=st.data())
def test_sweep_plot_on_any_hostile_file_is_bounded_and_one_line(tmp_path, capsys, kind, data):
    hostile = _hostile_file(kind, data)
    path = tmp_path / RESULTS_FILE
    if isinstance(hostile, pa.Table):
        pq.write_table(hostile, path)
    else:
        path.write_bytes(hostile)
    code, err = plot(tmp_path, capsys)
    assert code in (0, 2)
    if code == 2:
        one_line(err)
    else:
        assert err == ""
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss < 1024 * 1024  # KiB: the test process's peak, < 1 GB


def test_the_clearance_map_makes_a_small_violation_unmistakable():
    """A -0.03 m clearance beside +0.5 m elsewhere: its cell is at the red end of the scale (not nearly
    white on a +-0.5 m one), hatched, and its value is printed in it."""
    import matplotlib.collections

    from mamba_hil.sweep import plots

    clearance = np.array([[0.5, 0.2], [-0.03, 0.4]])
    norm = plots.clearance_norm(clearance)
    assert norm(-0.03) <= 0.01 and norm(0.0) == 0.5 and norm(0.5) >= 0.99
    fig = plots._map(np.array([1.0, 2.0]), np.array([1.0, 2.0]), clearance, "a", "b", "t", "m", "RdBu", norm,
                     "+.2f", clearance < 0)
    (ax, _) = fig.axes
    assert {t.get_text() for t in ax.texts} == {"+0.50", "+0.20", "-0.03", "+0.40"}
    hatched = [c for c in ax.collections if isinstance(c, matplotlib.collections.Collection) and c.get_hatch()]
    assert len(hatched) == 1
