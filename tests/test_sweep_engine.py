"""The sweep engine on a real LocalCluster of 2 worker processes (a handful of short kinematic points):
one row per point, a failed point as a row, resume, the figures, and a point's summary equal to the
single command's, run as its own process; dynamic points in batches, each equal to its single run."""

import json
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import yaml

from mamba_core.config import CONFIG_DIR, ConfigError, ScenarioConfig
from mamba_core.config.loader import validate
from mamba_hil.cli import main
from mamba_hil.sweep.engine import MAX_BATCH, SweepError, chunks, run_sweep, task_size
from mamba_hil.sweep.plots import FIGURES
from mamba_hil.sweep.points import point_mission, runner_function
from mamba_hil.sweep.results import RESULTS_FILE
from mamba_hil.sweep.spec import Point, Runner, load_spec

FIG7 = CONFIG_DIR / "scenarios" / "fig7.yaml"
AXES = {
    "guidance.r_m_margin": [1.5, -1.0],  # -1.0: refused by the config loader's bound -> a failed row
    "obstacles.0.center": [[8.0, 0.0], [8.0, 0.5]],
    "duration_s": [60.0],
}


def write_spec(folder: Path, runner: str = "kinematic", axes: dict = AXES) -> Path:
    path = folder / "spec.yaml"
    path.write_text(yaml.safe_dump({"base": str(FIG7), "runner": runner, "axes": axes}, sort_keys=False))
    return path


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    folder = tmp_path_factory.mktemp("sweep")
    out = folder / "out"
    assert main(["sweep", str(write_spec(folder)), "--out", str(out), "--workers", "2",
                 "--dashboard", "127.0.0.1:0"]) == 1  # a point failed (the dashboard on any free port: tests run side by side)
    return folder, out, pq.read_table(out / RESULTS_FILE).to_pylist()


def test_one_row_per_point_with_params_and_metrics(swept):
    folder, out, rows = swept
    spec = load_spec(folder / "spec.yaml")
    assert [r["point_key"] for r in rows] == [p.key for p in spec.points()]
    for row, point in zip(rows, spec.points(), strict=True):
        assert {k: row[k] for k in AXES} == point.params
    ok = [r for r in rows if r["status"] == "ok"]
    assert len(ok) == 2 and all(r["guidance.r_m_margin"] == 1.5 for r in ok)
    for r in ok:
        summary = json.loads(r["summary_json"])
        assert r["min_clearance_m"] == summary["min_clearance_m"] and r["mode_switches"] == len(summary["mode_switches"])
        assert r["stop_reason"] == "duration reached" and r["outcome"] == "incomplete" and r["exit_code"] == 5
        assert r["sim_time_s"] == pytest.approx(60.0, abs=0.2) and r["wall_time_s"] > 0
    assert yaml.safe_load((out / "spec.yaml").read_text()) == spec.resolved()


def test_a_point_the_config_loader_refuses_is_a_failed_row(swept):
    folder, _, rows = swept
    failed = [r for r in rows if r["status"] == "failed"]
    assert len(failed) == 2 and all(r["guidance.r_m_margin"] == -1.0 for r in failed)
    spec = load_spec(folder / "spec.yaml")
    with pytest.raises(ConfigError) as refused:  # the loader's own words for the bad point
        validate(ScenarioConfig, spec.scenario_data(spec.point(2)), spec.path)
    assert refused.value.field == "guidance.r_m_margin"
    assert all(r["error"].startswith(f"ConfigError: {refused.value}") for r in failed)
    assert all(r["r_s_violated"] is None and r["summary_json"] is None for r in failed)


def assert_equals_single_command(spec, row: dict, point, tmp_path: Path) -> None:
    """The row's summary is what ``mamba-hil RUNNER --scenario <the point's scenario> --json`` prints."""
    data = spec.scenario_data(point)
    data["robot"] = str((FIG7.parent / data["robot"]).resolve())
    scenario = tmp_path / "point.yaml"
    scenario.write_text(yaml.safe_dump(data))
    single = subprocess.run([sys.executable, "-m", "mamba_hil.cli", spec.runner.value, "--scenario", str(scenario), "--json"],
                            capture_output=True, text=True, timeout=600)
    assert single.returncode == row["exit_code"], single.stderr
    printed = json.loads(single.stdout)
    assert printed.pop("scenario") == "fig7"
    assert printed == json.loads(row["summary_json"])


def test_a_kinematic_point_equals_the_single_command(swept, tmp_path):
    folder, _, rows = swept
    spec = load_spec(folder / "spec.yaml")
    row, point = next((r, p) for r, p in zip(rows, spec.points(), strict=True) if r["status"] == "ok")
    assert_equals_single_command(spec, row, point, tmp_path)


def test_dynamic_points_run_as_one_batch_each_with_the_summary_of_its_single_command(tmp_path):
    axes = {"guidance.r_m_margin": [1.5, -1.0], "obstacles.0.center.1": [0.3], "sim.current_m_s": [[0.02, -0.01], [0.0, 0.02]],
            "seed": [3], "duration_s": [25.0]}  # -1.0: refused by the loader -> a failed row, alone
    spec = load_spec(write_spec(tmp_path, "dynamic", axes))
    run_sweep(spec, tmp_path / "out", workers=1, batch=4)
    rows = pq.read_table(tmp_path / "out" / RESULTS_FILE).to_pylist()
    ok = [(r, p) for r, p in zip(rows, spec.points(), strict=True) if r["status"] == "ok"]
    assert [r["batch_size"] for r, _ in ok] == [2, 2]  # the two valid points ran together
    assert all(r["status"] == "failed" and r["batch_size"] == 1 for r in rows if r["guidance.r_m_margin"] == -1.0)
    for row, point in ok:  # each equals the single command's function on its own
        alone = runner_function(Runner.DYNAMIC)(point_mission(spec.base, spec.path, spec.scenario_data(point)))
        assert json.loads(row["summary_json"]) == alone
    assert json.loads(ok[0][0]["summary_json"]) != json.loads(ok[1][0]["summary_json"])
    assert_equals_single_command(spec, *ok[0], tmp_path)  # and the command itself, as its own process


@pytest.mark.parametrize(("runner", "points", "workers", "batch", "sizes"), [
    (Runner.DYNAMIC, 1000, 2, None, [MAX_BATCH] * 10),
    (Runner.DYNAMIC, 40, 2, None, [5] * 8),  # about four tasks per worker
    (Runner.DYNAMIC, 10, 2, 4, [4, 4, 2]),
    (Runner.KINEMATIC, 5, 2, 4, [1] * 5),  # only dynamic points are batched
])
def test_points_are_chunked_into_tasks_in_order(runner, points, workers, batch, sizes):
    todo = [Point(i, {}, str(i)) for i in range(points)]
    tasks = list(chunks(iter(todo), task_size(points, runner, workers, batch)))
    assert [len(t) for t in tasks] == sizes and [p for t in tasks for p in t] == todo


def test_resume_runs_only_the_points_missing_from_the_table(swept, tmp_path):
    folder, out, rows = swept
    spec = load_spec(folder / "spec.yaml")
    resumed = tmp_path / "out"
    resumed.mkdir()
    (resumed / "spec.yaml").write_text((out / "spec.yaml").read_text())
    table = pq.read_table(out / RESULTS_FILE)
    pq.write_table(table.slice(0, 1), resumed / RESULTS_FILE)  # as a sweep killed after its first point left it
    with pytest.raises(SweepError, match="--resume"):
        run_sweep(spec, resumed, workers=2)
    report = run_sweep(spec, resumed, workers=2, resume=True)
    assert (report.skipped, report.ran, report.failed) == (1, 3, 2)  # the failed points run again
    again = pq.read_table(resumed / RESULTS_FILE).to_pylist()
    assert again[0] == rows[0]  # kept as it was, not re-run
    strip = [{k: v for k, v in r.items() if k != "wall_time_s"} for r in again]
    assert strip == [{k: v for k, v in r.items() if k != "wall_time_s"} for r in rows]


def test_resume_refuses_another_spec(swept, tmp_path):
    _, out, _ = swept
    other = load_spec(write_spec(tmp_path, axes={**AXES, "duration_s": [50.0]}))
    with pytest.raises(SweepError, match="another sweep"):
        run_sweep(other, out, workers=1, resume=True)


def test_plots_are_written(swept, tmp_path):
    _, out, _ = swept
    assert main(["sweep", "plot", str(out), "--x", "obstacles.0.center", "--y", "guidance.r_m_margin"]) == 2  # a vector
    extra = {**AXES, "guidance.r_m_margin": [1.0, 1.5], "obstacles.0.center.1": [0.0, 0.5]}
    del extra["obstacles.0.center"]
    spec = load_spec(write_spec(tmp_path, axes=extra))
    run_sweep(spec, tmp_path / "grid", workers=2)
    figures = tmp_path / "figs"
    assert main(["sweep", "plot", str(tmp_path / "grid"), "--x", "obstacles.0.center.1", "--y", "guidance.r_m_margin",
                 "--figures", str(figures)]) == 0
    for name in FIGURES:
        assert (figures / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
