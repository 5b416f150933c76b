"""The daemon as a systemd service: notifications on a real AF_UNIX datagram socket (a fake
NOTIFY_SOCKET) from a real daemon process, journald-style logging, the repeat backoff."""

from __future__ import annotations

import logging
import os
import re
import socket
import threading

import pytest

from mamba_hil.run_log.service_log import RepeatBackoff
from mamba_hil.service_notify import ServiceNotifier
from mamba_vocabulary import ExitCode
from support.run_support import DAEMON_PROCESSES, cli, free_port
from support.scenario_support import short_scenario

pytestmark = DAEMON_PROCESSES


def test_a_message_repeated_every_second_is_let_through_ever_more_rarely():
    backoff = RepeatBackoff(first_interval_s=1.0, max_interval_s=60.0)

    def record(msg: str, created: float) -> logging.LogRecord:
        r = logging.LogRecord("drivers.qtm_mocap", logging.WARNING, __file__, 1, msg, ("h", 1, "refused"), None)
        r.created = created
        return r

    passed = [t for t in range(600) if backoff.filter(record("QTM at %s:%d not reachable: %s", float(t)))]
    assert passed == [0, 1, 3, 7, 15, 31, 63, 123, 183, 243, 303, 363, 423, 483, 543]  # 1, 2, 4 ... 60 s apart
    last = record("QTM at %s:%d not reachable: %s", 603.0)
    assert backoff.filter(last) and "repeated 56 times" in last.getMessage()  # 544 ... 599
    # another message (the connection is back) starts afresh: the next failure is reported at once
    assert backoff.filter(record("QTM streaming %s", 604.0))
    assert backoff.filter(record("QTM at %s:%d not reachable: %s", 604.5))


def test_stopping_reaches_a_real_notify_socket(tmp_path, monkeypatch):
    path = str(tmp_path / "notify.sock")
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as receiver:
        receiver.bind(path)
        receiver.settimeout(5.0)
        monkeypatch.setenv("NOTIFY_SOCKET", path)
        notifier = ServiceNotifier.from_environment()
        notifier.stopping()
        assert receiver.recv(4096) == b"STOPPING=1"


@pytest.mark.timeout(300)
def test_the_daemon_notifies_systemd_and_logs_for_journald(tmp_path):
    notify_path = str(tmp_path / "notify.sock")
    receiver = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    receiver.bind(notify_path)
    receiver.settimeout(0.2)
    datagrams: list[str] = []
    done = threading.Event()

    def receive() -> None:
        while not done.is_set():
            try:
                datagrams.append(receiver.recv(4096).decode())
            except TimeoutError:
                continue

    thread = threading.Thread(target=receive)
    thread.start()
    stderr_path = tmp_path / "stderr.txt"
    with open(stderr_path, "wb") as stderr:
        st = os.fstat(stderr.fileno())
        env = {**os.environ, "NOTIFY_SOCKET": notify_path, "WATCHDOG_USEC": "1000000",
               "JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"}
        proc = cli("run", "--no-figures", "--with-sim", "--config", str(short_scenario(tmp_path, 3.0)), "--runs-dir",
                   str(tmp_path / "runs"), "--qtm-port", str(free_port()), env=env, stderr=stderr)
        try:
            proc.communicate(timeout=240)
        finally:
            done.set()
            thread.join()
            receiver.close()
            if proc.poll() is None:
                proc.kill()
    assert proc.returncode in (ExitCode.INCOMPLETE, ExitCode.FAULT)  # 3 s: not to the path's end (or a fault under load)
    assert "READY=1" in datagrams
    ready = datagrams.index("READY=1")
    assert datagrams[ready - 1].startswith("STATUS=state armed;")  # READY when armed, not before
    statuses = [d for d in datagrams if d.startswith("STATUS=")]
    assert any(re.fullmatch(r"STATUS=state running; mode 1: path following; pose age \d+\.\d\d s", s) for s in statuses)
    assert any(s.startswith("STATUS=state stopped;") for s in statuses)
    assert datagrams[-1] == "STOPPING=1" and datagrams.count("STOPPING=1") == 1  # the last word, after the run
    # the loop pings at most twice per WATCHDOG_USEC (1 s), and it does all along the run (> 3 s)
    assert datagrams.count("WATCHDOG=1") >= 4
    lines = stderr_path.read_text().splitlines()
    assert lines and all(re.match(r"<[0-7]>", line) for line in lines), lines[:5]
    assert not any(re.search(r"\d{4}-\d\d-\d\d \d\d:\d\d", line) for line in lines)  # journald stamps the time
    assert "<6>mamba_hil.run: state wait -> armed (poses valid and every module reporting)" in lines
    assert any(line.startswith("<6>mamba_hil.run: run ended: stopped") for line in lines)


def test_an_unreachable_qtm_is_logged_ever_more_rarely_through_the_real_loggers(monkeypatch):
    """The README's promise, on the loggers the messages really come from: the QTM client's connection
    attempt (drivers.qtm_connect) fails every second, the stream coming back (drivers.qtm_mocap) resets."""
    import asyncio
    import io

    from drivers.qtm_connect import connect
    from mamba_hil.run_log import service_log

    stream = io.StringIO()
    monkeypatch.setattr(service_log.sys, "stderr", stream)
    service_log.setup("info")
    try:
        caught: list[logging.LogRecord] = []
        catcher = logging.Handler()
        catcher.emit = caught.append  # type: ignore[method-assign]
        logging.getLogger().addHandler(catcher)
        assert asyncio.run(connect("127.0.0.1", port=free_port(), timeout=2)) is None
        logging.getLogger().removeHandler(catcher)
        (failure,) = [r for r in caught if "not reachable" in r.getMessage()]
        assert failure.name == "drivers.qtm_connect"
        stream.seek(0)
        stream.truncate()

        def replay(name: str, msg: str, args: tuple, t: float) -> None:
            record = logging.LogRecord(name, logging.WARNING, __file__, 1, msg, args, None)
            record.created = t
            logging.getLogger(name).handle(record)

        base = failure.created + 100.0
        replay("drivers.qtm_mocap", "QTM streaming %s", ("head",), base - 1.0)  # the stream was up
        stream.seek(0)
        stream.truncate()
        for t in range(600):  # then QTM went away: a connection attempt fails every second for 10 min
            replay(failure.name, failure.msg, failure.args, base + t)
        lines = [line for line in stream.getvalue().splitlines() if "not reachable" in line]
        assert len(lines) == 10, lines  # 0, 1, 3, 7 ... 555 s: 1, 2, 4 ... 300 s apart, not 600 lines
        replay("drivers.qtm_mocap", "QTM streaming %s", ("head",), base + 600.5)
        replay(failure.name, failure.msg, failure.args, base + 601.0)  # the next failure after it: at once
        assert stream.getvalue().splitlines()[-1].endswith(failure.getMessage())
    finally:
        logging.getLogger().handlers.clear()
