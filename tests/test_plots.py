"""The three figures and ``mamba-hil plot``, from a synthetic run log."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

from mamba_hil import plots
from mamba_hil.cli import main
from mamba_hil.run_log import log_channels as ch
from mamba_hil.run_log import log_reader
from mamba_hil.run_log.recording import RunRecorder

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
OBSTACLE = {"name": "obstacle", "center": [8.0, 0.0], "r_s": 1.0, "r_m": 2.5}
MISSION = {
    "scenario": "synthetic", "robot": "mamba", "waypoints": [[0.0, 0.0], [16.0, 0.0]], "obstacles": [OBSTACLE],
    "n_links": 10, "link_length_m": 0.14, "joint_limit_rad": math.radians(60),
    "rates": {"control_hz": 50.0, "pose_hz": 10.0, "status_hz": 50.0}, "phi0_max_rad": math.radians(20),
}


def write_synthetic_run(path, duration_s: float = 90.0) -> list[float]:
    """A unicycle that follows the x-axis, circles the obstacle clockwise in Mode 2 and comes back.

    Returns the switch times it logged."""
    cx, cy = OBSTACLE["center"]
    radius = OBSTACLE["r_s"] + 0.5
    x, y, heading, mode, dt = 0.0, 0.0, 0.0, 1, 0.02
    switches = []
    with RunRecorder(path) as rec:
        rec.write(ch.MISSION, MISSION, 0.0)
        for k in range(int(duration_s / dt)):
            t = k * dt
            follow = -math.atan(y / 1.5)
            dist, bearing = math.hypot(x - cx, y - cy), math.atan2(y - cy, x - cx)
            circle = bearing - math.pi / 2 - 0.8 * math.atan(dist - radius)
            away = abs(math.remainder(follow - bearing, 2 * math.pi)) <= math.pi / 2
            new_mode = 2 if dist < OBSTACLE["r_m"] and not away else 1
            switched = new_mode != mode
            if switched:
                switches.append(t)
            mode = new_mode
            ref = circle if mode == 2 else follow
            heading += dt * math.remainder(ref - heading, 2 * math.pi) / 1.0
            wiggle = 0.05 * math.sin(math.pi / 2 * t)
            x += dt * 0.2 * math.cos(heading)
            y += dt * 0.2 * math.sin(heading)
            error = math.remainder(heading - ref, 2 * math.pi)
            phi0 = max(-MISSION["phi0_max_rad"], min(MISSION["phi0_max_rad"], 0.56 * error))
            rec.write(ch.GUIDANCE, {"t": t, "mode": mode, "obstacle": "obstacle" if mode == 2 else None,
                                    "segment": 0, "cross_track": y, "theta_ref_raw": ref,
                                    "theta_ref_smoothed": ref, "theta_ref_filtered": ref, "theta_ref_rate": 0.0,
                                    "switched": switched}, t)
            rec.write(ch.CONTROL, {"t": t, "phi0": phi0, "heading": heading + wiggle, "heading_rate": 0.0,
                                   "heading_error": error}, t)
            rec.write(ch.CM, {"t": t, "x": x, "y": y + wiggle * 0.1, "heading": heading}, t)
            rec.write(ch.TRUTH, {"t": t, "cm_x": x, "cm_y": y, "heading": heading}, t)
    return switches


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("run")
    switches = write_synthetic_run(folder / "run.mcap")
    assert len(switches) >= 2  # the synthetic robot entered and left Mode 2
    return folder


def assert_pngs(paths):
    assert [p.name for p in paths] == list(plots.FIGURE_NAMES)
    for path in paths:
        data = path.read_bytes()
        assert data.startswith(PNG_MAGIC) and len(data) > 10_000, path


def test_the_three_figures_are_drawn_from_the_log_alone(run_dir, tmp_path):
    assert_pngs(plots.save_figures(log_reader.load(run_dir), tmp_path))


@pytest.mark.parametrize("processes", [2, 3])
def test_figures_drawn_side_by_side_are_the_figures_drawn_one_by_one(run_dir, tmp_path, processes):
    log = log_reader.load(run_dir)
    one_by_one = plots.save_figures(log, tmp_path / "one")
    side_by_side = plots.save_figures(log, tmp_path / "side", processes)
    assert [p.read_bytes() for p in side_by_side] == [p.read_bytes() for p in one_by_one]


def test_a_drawing_process_that_fails_is_named(run_dir, tmp_path, monkeypatch):
    def broken(log):
        raise ValueError("no heading today")

    monkeypatch.setattr(plots, "heading_figure", broken)  # the second figure: the forked process's share
    with pytest.raises(RuntimeError, match="draw heading.png"):
        plots.save_figures(log_reader.load(run_dir), tmp_path, processes=2)


def test_switch_times_and_mode2_spans_come_from_the_guidance_channel(run_dir):
    log = log_reader.load(run_dir)
    flagged = [m["t"] for m in log.channel(ch.GUIDANCE) if m["switched"]]
    assert plots.switch_times(log).tolist() == flagged
    spans = plots.mode2_spans(log)
    assert [s for span in spans for s in span] == flagged
    mode = log.column(ch.GUIDANCE, "mode")
    t = log.column(ch.GUIDANCE, "t")
    start, end = spans[0]
    assert np.all(mode[(t >= start) & (t < end)] == 2)


def test_min_clearance_is_the_distance_to_the_safe_circle():
    x = np.array([5.0, 8.0, 9.5])
    y = np.array([0.0, 1.6, 0.0])
    assert plots.min_clearance(x, y, [OBSTACLE]) == pytest.approx(0.5)
    assert plots.min_clearance(np.array([8.5]), np.array([0.0]), [OBSTACLE]) == pytest.approx(-0.5)
    assert plots.min_clearance(x, y, []) == math.inf


def test_plot_command_redraws_the_pngs_in_the_run_folder(run_dir, capsys):
    for name in plots.FIGURE_NAMES:
        (run_dir / name).unlink(missing_ok=True)
    assert main(["plot", str(run_dir)]) == 0
    assert_pngs([run_dir / name for name in plots.FIGURE_NAMES])
    assert str(run_dir / "trajectory.png") in capsys.readouterr().out


def test_plot_command_on_a_missing_or_broken_log_says_so_without_a_traceback(tmp_path, capsys):
    assert main(["plot", str(tmp_path)]) == 2
    assert "no run log" in capsys.readouterr().err
    (tmp_path / "run.mcap").write_bytes(b"garbage")
    assert main(["plot", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "not an MCAP file" in err and "Traceback" not in err


def test_a_log_killed_early_or_without_mission_still_gives_three_figures(run_dir, tmp_path, capsys):
    data = (run_dir / "run.mcap").read_bytes()
    cut = tmp_path / "cut"
    cut.mkdir()
    (cut / "run.mcap").write_bytes(data[: len(data) // 2])
    assert main(["plot", str(cut / "run.mcap")]) == 0
    assert "not closed properly" in capsys.readouterr().err
    assert_pngs([cut / name for name in plots.FIGURE_NAMES])

    empty = tmp_path / "empty"
    empty.mkdir()
    with RunRecorder(empty / "run.mcap") as rec:
        rec.write(ch.STATE, {"t": 0.0, "state": "configure", "previous": None, "reason": None}, 0.0)
    paths = plots.save_figures(log_reader.load(empty), empty)
    assert all(os.path.getsize(p) > 0 for p in paths)


def _units(label: str) -> set[str]:
    import re

    return set(re.findall(r"\[([^\]]+)\]", label))


def test_each_axis_shows_one_quantity_with_its_legend_off_the_data(tmp_path):
    """heading.png with the current's correction: angles in degrees on one axis, the current estimate
    [m/s] and the integral offset [m] each on its own; no legend over any axes' data."""
    path = tmp_path / "run.mcap"
    with RunRecorder(path) as rec:
        rec.write(ch.MISSION, MISSION, 0.0)
        for k in range(200):
            t = 0.05 * k
            rec.write(ch.GUIDANCE, {"t": t, "mode": 1, "obstacle": None, "segment": 0, "cross_track": 0.0,
                                    "theta_ref_raw": 0.1, "theta_ref_smoothed": 0.1, "theta_ref_filtered": 0.1,
                                    "theta_ref_rate": 0.0, "switched": False, "current_estimate": [0.05, -0.02],
                                    "ilos_offset": 0.01 * t, "crab": 0.02}, t)
            rec.write(ch.CONTROL, {"t": t, "phi0": 0.0, "heading": 0.1, "heading_rate": 0.0, "heading_error": 0.0}, t)
            rec.write(ch.CM, {"t": t, "x": 0.1 * t, "y": 0.0, "heading": 0.1}, t)
    log = log_reader.load(path)
    for draw in (plots.trajectory_figure, plots.heading_figure, plots.phi0_figure):
        from matplotlib.backends.backend_agg import FigureCanvasAgg

        fig = draw(log)
        canvas = FigureCanvasAgg(fig)
        canvas.draw()
        renderer = canvas.get_renderer()
        for ax in fig.axes:
            assert len(_units(ax.get_ylabel())) == 1, ax.get_ylabel()
            legend = ax.get_legend()
            if legend is not None:
                for other in fig.axes:
                    assert not legend.get_window_extent(renderer).overlaps(other.get_window_extent(renderer))
        if draw is plots.heading_figure:
            assert [_units(ax.get_ylabel()) for ax in fig.axes] == [{"deg"}, {"m/s"}, {"m"}]
        if draw is plots.phi0_figure:
            assert _units(fig.axes[0].get_ylabel()) == {"deg"}
