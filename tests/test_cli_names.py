"""What a person reads holds no line a config name or a message made: any unicode obstacle name through
``mamba-hil demo``'s console output (its report on stdout, its log on stderr), any message through
the service log's formatters (terminal and journald)."""

from __future__ import annotations

import logging
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, example, given, settings

from mamba_core.config import CONFIG_DIR
from mamba_core.visible_text import first_hidden, visible
from mamba_hil.run_log import service_log
from support.hostile_text import FORGED, names, yaml_quoted

# The lines of demo's report, by how they start (summary.format_summary, format_outcome, demo.report).
REPORT = ("run folder:", "ended:", "r_s violated:", "min clearance:", "closest approach:", "mode switches:", "  t = ",
          "final cross-track:", "max |phi0|:", "outcome:", "  incomplete:")
LOG_LINE = re.compile(r"\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3} (DEBUG|INFO|WARNING|ERROR|CRITICAL) [\w.]+: ")


def _scenario(tmp_path: Path, obstacle: str) -> Path:
    """fig7 cut to 3 s with its obstacle 2.55 m ahead: Mode 2 starts at about 2.1 s, naming the obstacle."""
    data = yaml.safe_load((CONFIG_DIR / "scenarios" / "fig7.yaml").read_text())
    data.update(robot=str(CONFIG_DIR / "robot" / "mamba.yaml"), duration_s=3)
    data["obstacles"][0].update(center=[2.55, 0.0], name="name_goes_here")
    f = tmp_path / "scenario.yaml"
    f.write_text(yaml.safe_dump(data).replace("name_goes_here", yaml_quoted(obstacle)))
    return f


@pytest.mark.timeout(900)
@settings(max_examples=2, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(name=names(24))
@example(name=FORGED)
@example(name="ob ✓ ünïcode")
def test_demo_shows_any_obstacle_name_on_no_line_of_its_own(tmp_path, name):
    f = _scenario(tmp_path, name)
    out = subprocess.run([sys.executable, "-m", "mamba_hil.cli", "demo", "--no-figures", "--scenario", str(f), "--out",
                          str(tmp_path / "runs")], capture_output=True, text=True, timeout=300)
    for line in (out.stdout + out.stderr).splitlines():
        assert first_hidden(line) is None, repr(line)
    if out.returncode == 2:  # refused at load: one line naming the file and the field
        assert first_hidden(name) is not None and not out.stdout
        assert out.stderr.startswith(f"mamba-hil demo: config error: {f}: obstacles[0].name: must be one line")
        assert out.stderr.count("\n") == 1, out.stderr
        return
    assert first_hidden(name) is None
    shown = name or "obstacle0"
    report, log = out.stdout.splitlines(), out.stderr.splitlines()
    assert all(line.startswith(REPORT) for line in report), report
    assert sum(line.startswith("ended:") for line in report) == 1
    assert any(line.startswith("  t = ") and line.endswith(f" from {shown}") for line in report), report
    assert log and all(LOG_LINE.match(line) for line in log), log
    assert sum("run ended:" in line for line in log) == 1
    assert any(f"switch to mode 2: avoiding {shown} at t = " in line for line in log), log


def _record(message: str, *args: object, exc_info=None) -> logging.LogRecord:
    return logging.LogRecord("mamba_hil.run", logging.INFO, __file__, 1, message, args, exc_info)


@settings(max_examples=200)
@given(name=names(24))
@example(name=FORGED)
def test_the_service_log_shows_any_message_on_one_line(name):
    for formatter, start in ((service_log.VisibleFormatter("%(asctime)s %(levelname)s %(name)s: %(message)s"),
                              LOG_LINE),
                             (service_log.JournalFormatter("%(name)s: %(message)s"), re.compile(r"<6>mamba_hil\.run: "))):
        text = formatter.format(_record("switch to mode 2: avoiding %s at t = %.2f s", name, 4.5))
        assert "\n" not in text and first_hidden(text) is None, repr(text)
        assert start.match(text) and text.endswith(f"avoiding {visible(name)} at t = 4.50 s"), repr(text)


def test_a_traceback_still_spans_lines_after_its_one_line_message():
    try:
        raise ValueError("boom")
    except ValueError:
        record = _record("failed for %s", FORGED, exc_info=sys.exc_info())
    lines = service_log.JournalFormatter("%(name)s: %(message)s").format(record).split("\n")
    assert lines[0] == f"<6>mamba_hil.run: failed for {visible(FORGED)}"
    assert lines[1] == "<6>Traceback (most recent call last):" and lines[-1] == "<6>ValueError: boom"


def test_every_command_s_log_goes_through_the_visible_formatter(capsys):
    root = logging.getLogger()
    saved = list(root.handlers), root.level
    try:
        service_log.setup("info")
        logging.getLogger("mamba_hil.run").info("run of %s", FORGED)
    finally:
        for handler in list(root.handlers):
            root.removeHandler(handler)
        for handler in saved[0]:
            root.addHandler(handler)
        root.setLevel(saved[1])
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.rstrip("\n").endswith(f"run of {visible(FORGED)}"), err
