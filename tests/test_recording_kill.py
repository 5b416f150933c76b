"""A run killed with SIGKILL leaves a readable log: complete up to the tick in progress when the daemon
alone is killed (its log writer completes the file), up to its last flush (at most the flush interval
and two ticks before the kill) when the log writer dies with it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from mcap.exceptions import EndOfFile
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader

from mamba_core.config import load_mission
from mamba_hil.run_log import log_channels as ch
from mamba_hil.run_log import log_reader
from mamba_hil.run_log.log_writer import WRITER_MODULE, own_process_by_default
from support.run_support import cli, free_port, private_scenario, wait_for_state, wait_until_complete

REPO = Path(__file__).resolve().parents[1]

# 50 ticks, then a flush that is due, then 20 more ticks that stay in memory, then SIGKILL.
CHILD = textwrap.dedent(
    """
    import os, signal, sys
    from mamba_hil.run_log.recording import RunRecorder
    rec = RunRecorder(sys.argv[1], flush_interval_s=0.5)
    rec.flush_if_due(0.0)
    for k in range(70):
        t = 0.02 * k
        rec.write("/control", {"t": t, "phi0": 0.001 * k, "heading": 0.0, "heading_rate": 0.0,
                               "heading_error": 0.0}, t)
        rec.write("/joint_refs", {"t": t, "enable": True, "horizontal": [0.01 * k] * 9, "vertical": [0.0] * 9}, t)
        if k == 49:
            rec.flush_if_due(1.0)
        else:
            rec.flush_if_due(0.2)  # not due: nothing more reaches the disk
    os.kill(os.getpid(), signal.SIGKILL)
    """
)


def test_sigkill_after_a_flush_leaves_every_flushed_message_readable(tmp_path):
    path = tmp_path / "run.mcap"
    proc = subprocess.run([sys.executable, "-c", CHILD, str(path)], cwd=REPO, capture_output=True, timeout=60)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()

    log = log_reader.load(path)
    assert not log.complete
    assert log.count(ch.CONTROL) == 50 and log.count(ch.JOINT_REFS) == 50
    assert [m["t"] for m in log.channel(ch.CONTROL)] == [0.02 * k for k in range(50)]
    assert log.channel(ch.JOINT_REFS)[-1]["horizontal"] == [0.01 * 49] * 9

    # The mcap package's own stream reader gets the same messages before it meets the cut-off end.
    count = 0
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f).records:
                count += isinstance(record, Message)
        except EndOfFile:  # no footer: the killed file ends after its last flushed chunk
            pass
    assert count == 100


# --- the daemon itself, SIGKILLed mid-run ------------------------------------------------------

CLAIMED_LOSS_S = 0.5  # docs/safety.md: a SIGKILL loses at most this (the recorder's flush interval)
POLL_S = 0.005
WATCH_S = 3.0  # how long the file is watched before the kill, at most


def run_queue_wait_s(pid: int) -> float:
    """How long the process's main thread (the control loop) has been runnable but not running."""
    return int(Path(f"/proc/{pid}/task/{pid}/schedstat").read_text().split()[1]) * 1e-9


def log_writer_pid(daemon_pid: int) -> int:
    """The daemon's log writer process (python -m WRITER_MODULE)."""
    for child in Path(f"/proc/{daemon_pid}/task/{daemon_pid}/children").read_text().split():
        if WRITER_MODULE.encode() in Path(f"/proc/{child}/cmdline").read_bytes():
            return int(child)
    raise AssertionError(f"no log writer among the children of {daemon_pid}")


@pytest.fixture
def short_scenario(tmp_path):
    return private_scenario(tmp_path, duration_s=60.0, name="short.yaml")  # free ports, no discovery


@pytest.mark.skipif(not Path("/proc/thread-self/schedstat").exists(),
                    reason="no /proc/<pid>/task/<tid>/schedstat (CONFIG_SCHED_INFO) to tell the scheduler's delays")
def last_log_time_s(mcap: Path, topic: str) -> float:
    """The log_time (Unix time, s) of the last message on ``topic`` in a killed MCAP."""
    ids, last = set(), None
    with open(mcap, "rb") as f:
        try:
            for record in StreamReader(f).records:
                if isinstance(record, Channel) and record.topic == topic:
                    ids.add(record.id)
                elif isinstance(record, Message) and record.channel_id in ids:
                    last = record.log_time
        except EndOfFile:  # no footer: the killed file ends after its last flushed chunk
            pass
    return last * 1e-9


@pytest.mark.parametrize("killed", ["daemon", "process group"])
def test_sigkill_of_the_daemon_loses_at_most_the_flush_interval_and_two_ticks(short_scenario, tmp_path, killed):
    """``mamba-hil run --with-sim`` killed when its log on disk is oldest: as soon as the file has not
    grown for CLAIMED_LOSS_S + 0.1 s (a recorder that keeps its promise has flushed again by then), or after WATCH_S.

    The daemon alone killed: its log writer (mamba_hil.run_log.log_writer, a process of its own) writes what it was
    handed, a tick's records at the end of each tick, and completes the file. The whole process group
    killed (the writer too): the file holds what was last flushed. The kill time is taken just before the
    signal, on the log's clock (Unix time: the MCAP's log_time); the time the scheduler kept the control
    loop (and the writer, whose flush it is in the second case) off the CPU after the next hand-over was due is
    allowed on top."""
    if killed == "daemon" and not own_process_by_default():
        pytest.skip("one core: the daemon writes its log itself, so killing it is the process-group case")
    mission = load_mission(short_scenario)
    tick_s = 1.0 / mission.scenario.control.rate_hz
    claimed_s = tick_s if killed == "daemon" else CLAIMED_LOSS_S
    bound_s = claimed_s + 2 * tick_s
    proc = cli("run", "--no-figures", "--config", str(short_scenario), "--with-sim", "--runs-dir", str(tmp_path),
               "--qtm-port", str(free_port()), start_new_session=True)
    try:
        run_dir = wait_for_state(tmp_path, "running", proc)
        writer = log_writer_pid(proc.pid) if own_process_by_default() else None
        mcap = run_dir / log_reader.LOG_NAME
        size, grew = mcap.stat().st_size, time.time()
        waits: list[tuple[float, float]] = []  # (time, run-queue wait so far of the loop and the writer)

        def waited() -> float:
            return run_queue_wait_s(proc.pid) + (run_queue_wait_s(writer) if writer and killed != "daemon" else 0.0)

        end = time.time() + WATCH_S
        while (now := time.time()) < end and now - grew < CLAIMED_LOSS_S + 0.1:
            waits.append((now, waited()))
            if (new_size := mcap.stat().st_size) != size:
                size, grew = new_size, now
            time.sleep(POLL_S)
        waits.append((time.time(), waited()))
        killed_at = time.time()
        if killed == "daemon":
            os.kill(proc.pid, signal.SIGKILL)
        else:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
    assert proc.returncode == -signal.SIGKILL
    if killed == "daemon":
        assert wait_until_complete(run_dir).complete, "the log writer did not complete the file"
    else:
        assert not log_reader.load(run_dir).complete
    last_ref = last_log_time_s(mcap, ch.JOINT_REFS)
    lost_s = killed_at - last_ref
    # The scheduler's share: the control loop's run-queue wait (and the writer's, when the file is the flushed
    # one) from when the next hand-over was due (the last sample before) to the kill.
    due = last_ref + claimed_s
    waited_s = waits[-1][1] - max((w for t, w in waits if t <= due), default=waits[0][1])
    assert lost_s <= bound_s + waited_s, (
        f"{lost_s:.3f} s of references lost, bound {bound_s:.3f} s + {waited_s:.3f} s the control loop "
        f"waited for a CPU after the next hand-over was due"
    )
