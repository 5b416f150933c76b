"""Project-wide pytest plumbing: the ``vcan`` marker for tests that need SocketCAN, and the lab runs.

``@pytest.mark.vcan`` needs ``vcan0``; ``@pytest.mark.vcan("vcan0", "vcan1")`` names the
interfaces. Such a test runs where they are usable (a CAN socket binds and the link is up) and is
skipped otherwise, with the reason below. Inside ``tools/vcan-run`` they are usable everywhere.
``--require-vcan`` (CI, inside tools/vcan-run) fails the session if a vcan test was skipped or
none ran, so a broken vcan setup cannot pass as green.

The project's packages are byte-compiled once at the start: the suite starts hundreds of ``mamba-hil``
processes, and where ``PYTHONDONTWRITEBYTECODE`` is set (this workplace's machines, many CI images) each
of them would compile every module again (a process-heavy part of the suite: 51-54 s without, 37 s with).

``lab_runs``: the three lab scenarios through ``mamba-hil demo``, once per session for every module
that reads them (mark those tests ``run_support.LAB_RUNS``: one xdist worker, so they are run once).
"""

from __future__ import annotations

import compileall
import os
import socket
import subprocess
import sys
from functools import lru_cache
from pathlib import Path

import pytest

from mamba_core.config import CONFIG_DIR
from support.run_support import LAB_SCENARIOS

VCAN_SKIP_REASON = "no SocketCAN vcan here: run them with tools/vcan-run"
DEFAULT_VCAN_CHANNELS = ("vcan0",)
_IFF_UP = 0x1


@lru_cache(maxsize=None)
def vcan_usable(channel: str) -> bool:
    """Whether a raw CAN socket can bind to ``channel`` and the interface is up."""
    try:
        sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except (AttributeError, OSError):
        return False
    with sock:
        try:
            sock.bind((channel,))
        except OSError:
            return False
    try:
        flags = int(Path(f"/sys/class/net/{channel}/flags").read_text().strip(), 16)
    except (OSError, ValueError):
        return False
    return flags & _IFF_UP != 0


def vcan_channels(item: pytest.Item) -> tuple[str, ...]:
    marker = item.get_closest_marker("vcan")
    return tuple(marker.args) if marker is not None and marker.args else DEFAULT_VCAN_CHANNELS


@pytest.fixture(scope="session")
def lab_runs(tmp_path_factory) -> dict[str, tuple[subprocess.CompletedProcess, Path]]:
    """The three lab scenarios through ``mamba-hil demo`` (the command users run), side by side: one
    process each, so every core works. name -> (completed process, run folder)."""
    started = {}
    try:
        for name in LAB_SCENARIOS:
            out = tmp_path_factory.mktemp(name)
            args = [sys.executable, "-m", "mamba_hil.cli", "demo", "--scenario",
                    str(CONFIG_DIR / "scenarios" / f"{name}.yaml"), "--out", str(out), "--quiet"]
            started[name] = (out, subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
        runs = {}
        for name, (out, proc) in started.items():
            stdout, stderr = proc.communicate(timeout=900)
            runs[name] = (subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr), next(out.glob("*/")))
        return runs
    finally:
        for _, proc in started.values():
            if proc.poll() is None:
                proc.kill()
                proc.communicate()


def pytest_xdist_auto_num_workers(config: pytest.Config) -> int | None:
    """``-n auto`` (pyproject.toml): a worker per core this process may use; none (the tests run in
    this process) on one core, e.g. in tools/vcan-run's user-mode Linux guest. The environment
    variable PYTEST_XDIST_AUTO_NUM_WORKERS, if set, decides instead (xdist's own rule)."""
    if os.environ.get("PYTEST_XDIST_AUTO_NUM_WORKERS"):
        return None
    cores = len(os.sched_getaffinity(0))
    return cores if cores > 1 else 0


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--require-vcan", action="store_true",
        help="fail the session if any vcan-marked test was skipped or none ran",
    )


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if item.get_closest_marker("vcan") is None:
            continue
        item.add_marker(pytest.mark.xdist_group("vcan"))  # they share the interfaces: one worker, in turn
        if not all(vcan_usable(channel) for channel in vcan_channels(item)):
            item.add_marker(pytest.mark.skip(reason=VCAN_SKIP_REASON))


class _VcanTally:
    """Counts the vcan-marked tests that ran and those that were skipped (any phase)."""

    def __init__(self) -> None:
        self.ran: set[str] = set()
        self.skipped: set[str] = set()

    def pytest_runtest_logreport(self, report: pytest.TestReport) -> None:
        if "vcan" not in report.keywords:
            return
        if report.skipped and not hasattr(report, "wasxfail"):
            self.skipped.add(report.nodeid)
        elif report.when == "call":
            self.ran.add(report.nodeid)

    def problem(self) -> str | None:
        if self.skipped:
            return f"{len(self.skipped)} vcan test(s) skipped: " + ", ".join(sorted(self.skipped))
        if not self.ran:
            return "no vcan test ran"
        return None


_TALLY_KEY = pytest.StashKey[_VcanTally]()


def _compile_project() -> None:
    """Byte-compile the repository's packages (``__pycache__``, as pip does for installed ones)."""
    root = Path(__file__).resolve().parents[1]
    for package in sorted(p for p in root.iterdir() if (p / "__init__.py").is_file()):
        compileall.compile_dir(package, quiet=1)


def pytest_configure(config: pytest.Config) -> None:
    if not hasattr(config, "workerinput"):  # the controller, before xdist starts its workers
        _compile_project()
    if config.getoption("--require-vcan"):
        tally = _VcanTally()
        config.stash[_TALLY_KEY] = tally
        config.pluginmanager.register(tally, "vcan-tally")


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    tally = session.config.stash.get(_TALLY_KEY, None)
    if tally is not None and tally.problem() and exitstatus in (0, pytest.ExitCode.NO_TESTS_COLLECTED):
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


def pytest_terminal_summary(terminalreporter, exitstatus: int, config: pytest.Config) -> None:
    tally = config.stash.get(_TALLY_KEY, None)
    if tally is None:
        return
    problem = tally.problem()
    if problem:
        terminalreporter.write_line(f"--require-vcan: FAILED: {problem}", red=True)
    else:
        terminalreporter.write_line(f"--require-vcan: {len(tally.ran)} vcan test(s) ran, none skipped")
