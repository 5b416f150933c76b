"""The run log written by a process of its own (mamba_hil.run_log.log_writer): the same file as in-process
recording, refusals known at once, the file completed when the run's process dies, and a dead
writer never stopping the run."""

from __future__ import annotations

import io
import math
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest
from mcap.reader import make_reader

from mamba_hil import plots
from mamba_hil.processes import log_process
from mamba_hil.run_log import log_channels as ch
from mamba_hil.run_log import log_pipe, log_reader, log_writer
from mamba_hil.run_log.log_pipe import Op
from mamba_hil.run_log.log_writer import LogFile, LogWriter
from mamba_hil.run_log.recording import CheckedChannels, encode_json
from mamba_hil.timebase import LOCKSTEP_START_EPOCH_NS
from test_recording import MISSION_MESSAGE, sample_messages

TICKS = 60


def run_messages() -> list[tuple[str, dict, float]]:
    """A run's messages in order: the mission, then per tick every channel, /loop_timing last."""
    out = [(ch.MISSION, MISSION_MESSAGE, 0.0)]
    for k in range(TICKS):
        t = 0.02 * k
        tick = {name: m for name, m in sample_messages(t).items() if name != ch.MISSION}
        out += [(name, m, t) for name, m in tick.items() if name != ch.LOOP_TIMING]
        out.append((ch.LOOP_TIMING, tick[ch.LOOP_TIMING], t))
    out.append((ch.CONTROL, {"t": 2.0, "phi0": math.nan, "heading": 0.0, "heading_rate": 0.0, "heading_error": 0.0}, 2.0))
    return out


def records(path) -> list[tuple[str, int, bytes]]:
    """(topic, log_time, data) of every message in the file, in file order."""
    with open(path, "rb") as f:
        return [(channel.topic, message.log_time, message.data)
                for _, channel, message in make_reader(f).iter_messages(log_time_order=False)]


class _InProcess(CheckedChannels):
    """The same checks, feeding a LogFile in this process: the reference for the writer process."""

    def __init__(self, path) -> None:
        super().__init__()
        self.file = LogFile(path, LOCKSTEP_START_EPOCH_NS)

    def _add(self, channel, data, t, derive=True) -> None:
        self.file.add(channel, data, t, derive)


@pytest.mark.parametrize("own_process", [True, False], ids=["writer process", "one core: in the run's process"])
def test_the_writer_process_writes_the_file_in_process_recording_writes(tmp_path, own_process):
    reference = _InProcess(tmp_path / "reference.mcap")
    writer = LogWriter(tmp_path / "run.mcap", LOCKSTEP_START_EPOCH_NS, own_process=own_process)
    accepted = []
    for k, (channel, message, t) in enumerate(run_messages()):
        accepted.append((reference.write(channel, message, t), writer.write(channel, message, t)))
        if channel == ch.LOOP_TIMING:
            writer.flush_if_due(0.1 * k)
    report = reference.file.close()
    writer.close()
    assert accepted[-1] == (False, False) and all(a == b for a, b in accepted)  # the NaN refused at once by both
    assert writer.rejected == reference.rejected == 1
    assert records(tmp_path / "run.mcap") == records(tmp_path / "reference.mcap")
    assert writer.counts == report["counts"] and writer.counts["/tf"] > 0 and writer.counts[ch.FAULTS] == TICKS + 1
    assert writer.view_errors == 0 and not writer.failed
    log = log_reader.load(tmp_path / "run.mcap")
    assert log.complete and log.count(ch.LOOP_TIMING) == TICKS


CHILD = textwrap.dedent(
    """
    import os, signal, sys
    from mamba_hil.run_log.log_writer import LogWriter
    from test_log_writer import run_messages
    writer = LogWriter(sys.argv[1], 0, flush_interval_s=3600.0)
    for channel, message, t in run_messages()[:-1]:
        writer.write(channel, message, t)
    writer.flush_if_due(0.0)  # handed over, never flushed to disk by the flush interval
    print(writer._process.pid, flush=True)
    os.kill(os.getpid(), signal.SIGKILL)
    """
)


def test_a_killed_run_process_leaves_a_complete_file(tmp_path):
    """SIGKILL of the process that writes the log: its writer writes everything it was handed and
    completes the file (nothing was flushed before)."""
    path = tmp_path / "run.mcap"
    proc = subprocess.run([sys.executable, "-c", CHILD, str(path)], capture_output=True, text=True, timeout=60,
                          env={**os.environ, "PYTHONPATH": os.path.dirname(__file__)})
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    writer_pid = int(proc.stdout.split()[0])
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and os.path.exists(f"/proc/{writer_pid}"):
        time.sleep(0.05)
    log = log_reader.load(path)
    assert log.complete and log.count(ch.LOOP_TIMING) == TICKS and log.count(ch.MISSION) == 1


def test_a_dead_writer_is_reported_and_never_stops_the_run(tmp_path, caplog):
    writer = LogWriter(tmp_path / "run.mcap", LOCKSTEP_START_EPOCH_NS)
    writer._process.kill()
    writer._process.wait()
    for k, (channel, message, t) in enumerate(run_messages()[:50]):
        assert writer.write(channel, message, t)
        writer.flush_if_due(float(k))
    writer.close()  # no exception: the run goes on without its log
    assert writer.failed
    assert sum("log writer" in r.getMessage() for r in caplog.records) == 1


class _Mirror:
    """A live view's side of LogWriter: what it was told, in order."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def start_run(self, start_epoch_ns: int) -> None:
        self.calls.append(("start", start_epoch_ns))

    def send(self, batch: bytes) -> None:
        self.calls.append(("batch", log_pipe.read(io.BytesIO(batch))))


@pytest.mark.parametrize("own_process", [True, False], ids=["writer process", "one core: in the run's process"])
def test_the_mirror_hears_of_the_run_start_first_then_gets_every_batch(tmp_path, own_process):
    mirror = _Mirror()
    writer = LogWriter(tmp_path / "run.mcap", LOCKSTEP_START_EPOCH_NS, own_process=own_process, mirror=mirror)
    for channel, message, t in run_messages()[:-1]:
        writer.write(channel, message, t)
        if channel == ch.LOOP_TIMING:
            writer.flush_if_due(t)
    writer.close()
    assert mirror.calls[0] == ("start", LOCKSTEP_START_EPOCH_NS)
    mirrored = [op for kind, ops in mirror.calls[1:] for op in ops if kind == "batch" and op[0] == Op.RECORD]
    assert [(op[1], op[2]) for op in mirrored] == [(topic, data) for topic, _, data in records(tmp_path / "run.mcap")
                                                   if topic in ch.CHANNELS]


def test_records_are_encoded_as_the_recorder_encodes_them(tmp_path):
    writer = LogWriter(tmp_path / "run.mcap", LOCKSTEP_START_EPOCH_NS)
    message = sample_messages(0.5)[ch.CONTROL]
    writer.write(ch.CONTROL, message, 0.5)
    writer.close()
    assert [data for topic, _, data in records(tmp_path / "run.mcap") if topic == ch.CONTROL] == [encode_json(message)]


def test_the_kept_messages_are_what_the_file_holds(tmp_path):
    """Every channel kept (the figures keep five): the copy equals the completed file read back, the
    refused NaN's /faults entry (not derived) in its place among the derived ones."""
    log_file = _InProcess(tmp_path / "run.mcap")
    log_file.file = LogFile(tmp_path / "run.mcap", LOCKSTEP_START_EPOCH_NS, kept=ch.CHANNELS)
    for channel, message, t in run_messages():
        log_file.write(channel, message, t)
    log_file.file.close()
    kept = log_file.file.kept_log()
    assert kept is not None and kept.messages == log_reader.load(tmp_path / "run.mcap").messages
    assert kept.count(ch.FAULTS) == TICKS + 1 and kept.complete


def test_a_full_disk_met_while_writing_a_foxglove_view_loses_the_log_it_is_no_view_error(tmp_path, monkeypatch):
    """ENOSPC can strike on whichever record fills the chunk: on a derived Foxglove message it is the disk
    (the log is lost, one line), not a bug of the view (counted, with a traceback once)."""
    log_file = LogFile(tmp_path / "run.mcap", LOCKSTEP_START_EPOCH_NS)

    def full(*_args) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(log_file.recorder, "write_foxglove", full)
    with pytest.raises(OSError, match="No space"):
        for channel, message, t in run_messages():
            log_file.add(channel, encode_json(message), t, derive=True)
    assert log_file.view_errors == 0


def test_a_long_run_drops_its_copy_and_keeps_its_memory_bounded(tmp_path, monkeypatch):
    monkeypatch.setattr(log_writer, "KEPT_MESSAGES_MAX", 2 * TICKS)
    log_file = LogFile(tmp_path / "run.mcap", LOCKSTEP_START_EPOCH_NS, kept=ch.FIGURE_CHANNELS)
    for channel, message, t in run_messages()[:-1]:
        log_file.add(channel, encode_json(message), t, derive=True)
    log_file.close()
    assert log_file.kept_log() is None
    assert log_reader.load(tmp_path / "run.mcap").count(ch.CONTROL) == TICKS  # the file has it all


@pytest.mark.parametrize("own_process", [True, False], ids=["writer process", "one core: in the run's process"])
def test_the_writer_draws_the_figures_the_file_gives(tmp_path, own_process):
    """Drawn from the messages the writer kept, side by side in its process: the same PNGs as drawn
    from the completed file, one after the other."""
    writer = LogWriter(tmp_path / "run.mcap", LOCKSTEP_START_EPOCH_NS, own_process=own_process,
                       draw_figures=log_process.draw_figures)
    for channel, message, t in run_messages()[:-1]:
        writer.write(channel, message, t)
    writer.close(figures_dir=tmp_path)
    figures = writer.wait_for_figures()
    assert sorted(os.path.basename(f) for f in figures) == sorted(plots.FIGURE_NAMES)
    redrawn = plots.save_figures(log_reader.load(tmp_path / "run.mcap", ch.FIGURE_CHANNELS), tmp_path / "redrawn")
    assert {os.path.basename(f): open(f, "rb").read() for f in figures} == {p.name: p.read_bytes() for p in redrawn}
    assert log_reader.load(tmp_path / "run.mcap").complete


@pytest.mark.parametrize("own_process", [True, False], ids=["writer process", "one core: in the run's process"])
def test_a_writer_without_figures_draws_none_and_completes_the_file(tmp_path, own_process):
    """A campaign's or a sweep's runs: no figures asked for, none drawn, even where close() names a folder;
    the writer's process is not even told to prepare them."""
    writer = LogWriter(tmp_path / "run.mcap", LOCKSTEP_START_EPOCH_NS, own_process=own_process)
    if own_process:
        assert log_writer.NO_FIGURES_FLAG in writer._process.args
    for channel, message, t in run_messages():
        writer.write(channel, message, t)
    writer.close(figures_dir=tmp_path)
    assert writer.wait_for_figures() is None and not writer.failed
    assert not list(tmp_path.glob("*.png"))
    assert log_reader.load(tmp_path / "run.mcap").complete


def test_figures_that_cannot_be_drawn_are_reported_not_raised(tmp_path, caplog):
    blocked = tmp_path / "not-a-directory"
    blocked.write_text("a file where the figures would go")
    writer = LogWriter(tmp_path / "run.mcap", LOCKSTEP_START_EPOCH_NS, draw_figures=log_process.draw_figures)
    writer.write(*run_messages()[0])
    writer.close(figures_dir=blocked)
    assert writer.wait_for_figures() is None and not writer.failed
    assert "figures could not be drawn" in caplog.text


ONE_CORE = textwrap.dedent(
    """
    import os, sys
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})  # as on a one-core board
    from mamba_hil.run_log.log_writer import LogWriter
    writer = LogWriter(sys.argv[1], 0)
    print(writer.own_process)
    writer.close()
    """
)


def test_on_one_core_the_log_is_written_in_the_runs_process(tmp_path):
    proc = subprocess.run([sys.executable, "-c", ONE_CORE, str(tmp_path / "run.mcap")], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split()[0] == "False"
    assert log_reader.load(tmp_path / "run.mcap").complete
    if len(os.sched_getaffinity(0)) >= 2:
        writer = LogWriter(tmp_path / "other.mcap", 0)
        writer.close()
        assert writer.own_process
