"""The run log, written by a process of its own: the run's process only checks and encodes.

:class:`LogWriter` has the recorder's surface (``write``, ``flush_if_due``, ``close``, ``counts``,
``rejected``). It checks every message against its channel's schema and encodes it at once, so the
caller learns at once whether a message was refused, as with :class:`mamba_hil.run_log.recording.RunRecorder`.
The encoded records go, a tick's worth at a time, through a pipe to ``python -m mamba_hil.processes.log_process``
on the machine's other core. That process owns the MCAP file: it writes the records, derives and
writes their Foxglove view (:class:`mamba_hil.foxglove_view.FoxgloveView`), puts complete chunks on
disk when told to flush, and completes the file at the end.

The run's CAN capture can go the same way (:meth:`LogWriter.open_can_log`, :meth:`LogWriter.add_can_frames`):
the frames an in-process bus carried, written into ``can.log`` by the writer with python-can's Logger
(``drivers.can_capture.FrameLog``, given to :func:`serve` by the writer's entry point
``mamba_hil.processes.log_process``, the application layer, which may use the drivers).

On one core the writer's code runs in the run's process instead (:func:`own_process_by_default`): the
same file, the old costs, and a kill loses what the recorder's flush interval says.

A file that cannot be written (a full disk, a file-size limit, an I/O error) loses the log: the writer
says so in one line (:class:`LogLost`) and ends, the file kept as far as it got; :attr:`LogWriter.failure`
then holds that line, and the run's process treats the loss as a fault (``control.fault_response.log_lost``,
:mod:`mamba_hil.runners.daemon_core`).

What a kill loses: if the run's process dies, even by SIGKILL, the writer reads the end of the pipe,
writes every record it was sent and completes the file, so the log loses at most the tick in
progress. If both die at once (SIGKILL to the process group), the file holds what was last flushed, at
most the flush interval old, and stays readable (the recorder's guarantee). The writer ignores
SIGINT, SIGTERM and SIGHUP: a Ctrl-C or a service stop reaches the run's process, which stops in
order and closes the log; the writer ends with it.
"""

from __future__ import annotations

import contextlib
import fcntl
import importlib.metadata
import logging
import math
import os
import pickle
import platform
import subprocess
import sys
from collections.abc import Callable, Collection
from pathlib import Path
from typing import Any, BinaryIO, Protocol

import orjson

from mamba_hil import __version__, rt_process
from mamba_hil.foxglove_view import SCHEMAS as FOXGLOVE_SCHEMAS
from mamba_hil.foxglove_view import FoxgloveView
from mamba_hil.run_log import log_channels as ch
from mamba_hil.run_log import log_pipe, run_folder
from mamba_hil.run_log.log_pipe import Op
from mamba_hil.run_log.log_reader import RunLog
from mamba_hil.run_log.recording import FLUSH_INTERVAL_S, CheckedChannels, RunRecorder

LOG = logging.getLogger(__name__)
PIPE_BYTES = 1 << 20  # the pipe's capacity (Linux's default maximum): seconds of records while the writer starts
CLOSE_TIMEOUT_S = 60.0  # how long close() waits for the writer to complete the file
WRITER_END_S = 1.0  # how long a writer whose pipe broke is given to end (it is ending: its account is in the pipe)
KEPT_MESSAGES_MAX = 100_000  # decoded messages kept for the figures (~80 MB; fig7's run: 12,600)


WRITER_MODULE = "mamba_hil.processes.log_process"  # the writer's entry point (python -m)
NO_FIGURES_FLAG = "--no-figures"  # the writer's process draws no figures


class DrawFigures(Protocol):
    """Draws a run's figures into ``run_dir``: from ``log`` (the figures' channels, kept as the file holds
    them), or from the completed file when that is None; returns their paths."""

    def __call__(self, run_dir: str, log: RunLog | None) -> list[str]: ...


class BatchSink(Protocol):
    """Another reader of the batches (the live view), told of each run's start: takes each at once and
    never blocks."""

    def start_run(self, start_epoch_ns: int) -> None: ...

    def send(self, batch: bytes) -> None: ...


class FrameSink(Protocol):
    """Where handed-over CAN frames go (drivers.can_capture.FrameLog)."""

    def write(self, frames: list) -> None: ...

    def close(self) -> int: ...


class LogLost(Exception):
    """A file of the run's log cannot be written; the text is one line naming the file and the error."""

    @classmethod
    def of(cls, what: str, exc: OSError) -> "LogLost":
        return cls(f"cannot write {what}: {exc.strerror or exc}")


class LogFile:
    """The writing end: a run's MCAP with its Foxglove view, fed with checked and encoded records.

    The view of a tick's messages is derived at the tick's ``/loop_timing`` record, which the run writes
    after its references are out. A failure of the view is counted in ``view_errors`` and never stops
    the log.

    The messages of the ``kept`` channels are also kept, decoded, as the file holds them, so that the
    run's figures need not read the file back (:meth:`kept_log`); a run longer than
    :data:`KEPT_MESSAGES_MAX` of them drops its copy, and its figures are drawn from the file.
    """

    def __init__(self, path: Path | str, start_epoch_ns: int, kept: Collection[str] = ()) -> None:
        self.path = Path(path)
        self.recorder = RunRecorder(path, start_epoch_ns=start_epoch_ns)  # flushed when the run's process says
        describe_run(self.recorder, self.path.parent)
        self.view = FoxgloveView(start_epoch_ns)
        self.view_errors = 0
        self._pending: list[tuple[str, bytes, float, bool]] = []
        self._kept: dict[str, list[dict[str, Any]]] | None = {channel: [] for channel in kept}
        self._kept_count = 0

    def add(self, channel: str, data: bytes, t: float, derive: bool) -> None:
        self.recorder.write_checked(channel, data, t)
        if derive or (self._kept is not None and channel in self._kept):
            self._pending.append((channel, data, t, derive))
            if channel == ch.LOOP_TIMING:
                self.derive_pending()

    def derive_pending(self) -> None:
        """Record the Foxglove view of the records added since the last call, and keep the kept ones."""
        pending, self._pending = self._pending, []
        for channel, data, t, derive in pending:
            message = orjson.loads(data)
            self._keep(channel, message)
            if not derive:
                continue
            try:
                for topic, derived in self.view.derive(channel, message, t):
                    self.recorder.write_foxglove(topic, derived, t)
            except OSError:  # the disk, not the view: the log is lost, as for any other record
                raise
            except Exception:  # noqa: BLE001 - a view's bug must not cost the run its log
                self.view_errors += 1
                if self.view_errors == 1:
                    LOG.exception("log writer: deriving the Foxglove view of %s failed (further failures are counted)",
                                  channel)

    def _keep(self, channel: str, message: dict[str, Any]) -> None:
        if self._kept is None or channel not in self._kept:
            return
        self._kept_count += 1
        if self._kept_count > KEPT_MESSAGES_MAX:
            self._kept = None  # a long run: its figures read the file, its memory stays bounded
        else:
            self._kept[channel].append(message)

    def kept_log(self) -> RunLog | None:
        """The kept channels as :func:`mamba_hil.run_log.log_reader.load` would read them from the completed file;
        None if the copy was dropped."""
        if self._kept is None:
            return None
        return RunLog(path=self.path, messages={name: msgs for name, msgs in self._kept.items() if msgs},
                      complete=True)

    def flush(self) -> None:
        self.recorder.flush()

    def close(self) -> dict[str, Any]:
        """Derive what is pending and complete the file; the counts per channel and the view's errors."""
        self.derive_pending()
        self.recorder.close()
        return {"counts": dict(self.recorder.counts), "view_errors": self.view_errors}


RUN_METADATA = "mamba-hil"  # the Metadata record of what wrote the file
CONFIG_MEDIA_TYPE = "application/yaml"


def describe_run(recorder: RunRecorder, run_dir: Path) -> None:
    """What the file alone tells about the run: the software that wrote it (a Metadata record) and the
    run's resolved configuration, the folder's ``config.yaml`` (an Attachment), when it is there."""
    recorder.add_metadata(RUN_METADATA, software_metadata())
    config = run_dir / run_folder.CONFIG_NAME
    try:
        data, mtime_ns = config.read_bytes(), config.stat().st_mtime_ns
    except OSError:  # a log outside a run folder (tests, tools)
        return
    recorder.add_attachment(run_folder.CONFIG_NAME, CONFIG_MEDIA_TYPE, data, mtime_ns)


def software_metadata() -> dict[str, str]:
    """mamba-hil's version, its git commit when it runs from a checkout (``-dirty``: with changes), and
    the versions of Python and of the libraries that shape the files."""
    entries = {"version": __version__, "python": platform.python_version()}
    for package in ("foxglove-sdk", "mcap", "numpy"):
        try:
            entries[package] = importlib.metadata.version(package)
        except importlib.metadata.PackageNotFoundError:
            pass
    source = Path(__file__).resolve().parent
    try:
        commit = subprocess.run(["git", "-C", str(source), "rev-parse", "HEAD"], capture_output=True, text=True,
                                timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(source), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5, check=True).stdout.strip()
        entries["commit"] = commit + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):  # installed from a wheel, or no git
        pass
    return entries


class _Writing:
    """What the writer does with the operations, in its own process (:func:`serve`) or in the run's."""

    def __init__(self, path: str, start_epoch_ns: int, frame_log: Callable[[str, str], FrameSink] | None,
                 draws_figures: bool) -> None:
        self.log = LogFile(path, start_epoch_ns, ch.FIGURE_CHANNELS if draws_figures else ())
        self.frame_log = frame_log
        self.frames: FrameSink | None = None
        self.can_log_name = ""  # the CAN capture's file, once opened
        self.closed = False
        self.figures_dir: str | None = None

    def apply(self, ops: list[tuple]) -> None:
        """Carry out ``ops``; LogLost if a file cannot be written."""
        for op in ops:
            try:
                self._apply(op)
            except OSError as exc:
                can = op[0] in (Op.CAN_LOG, Op.CAN_FRAMES)
                raise LogLost.of(self.can_log_name if can else self.log.path.name, exc) from None

    def _apply(self, op: tuple) -> None:
        if op[0] == Op.RECORD:
            self.log.add(*op[1:])
        elif op[0] == Op.CAN_FRAMES and self.frames is not None:
            self.frames.write(op[1])
        elif op[0] == Op.FLUSH:
            self.log.flush()
        elif op[0] == Op.CAN_LOG and self.frame_log is not None:
            self.can_log_name = Path(op[1]).name
            self.frames = self.frame_log(*op[1:])
        elif op[0] == Op.CLOSE:
            self.closed, self.figures_dir = True, op[1]

    def finish(self) -> dict[str, Any]:
        """Complete the files; the report. LogLost if one cannot be completed (then both are let go)."""
        try:
            report = self.log.close()
        except OSError as exc:
            self.abandon()
            raise LogLost.of(self.log.path.name, exc) from None
        try:
            report["can_frames"] = None if self.frames is None else self.frames.close()
        except OSError as exc:
            raise LogLost.of(self.can_log_name, exc) from None
        return report

    def abandon(self) -> None:
        """After a LogLost: let go of the files as they are on disk (readable up to their last complete part)."""
        self.log.recorder.abandon()
        frames, self.frames = self.frames, None
        if frames is not None:
            with contextlib.suppress(OSError):
                frames.close()


def _figures_report(draw_figures: DrawFigures, writing: _Writing) -> dict[str, Any]:
    assert writing.figures_dir is not None
    try:
        return {"figures": draw_figures(writing.figures_dir, writing.log.kept_log())}
    except Exception as exc:  # noqa: BLE001 - told to the run's process, which logs it
        return {"figures_error": f"{type(exc).__name__}: {exc}"}


def serve(path: str, start_epoch_ns: int, source: BinaryIO, reply: BinaryIO,
          frame_log: Callable[[str, str], FrameSink] | None = None,
          draw_figures: DrawFigures | None = None) -> None:
    """Write the records read from ``source`` into ``path`` until CLOSE or the end of the pipe, then
    complete the file and send the report to ``reply``. ``frame_log(path, channel)`` opens the CAN
    capture's file when the run hands its frames over; ``draw_figures`` draws the run's figures when
    CLOSE asks for them, and a second report says how that went."""
    writing = _Writing(path, start_epoch_ns, frame_log, draw_figures is not None)
    try:
        try:
            while not writing.closed:
                ops = log_pipe.read(source)
                if ops is None:
                    break  # the run's process ended without CLOSE (it died): keep what it sent
                writing.apply(ops)
        except LogLost:
            raise
        except BaseException:  # a bug: the file completed all the same, then the traceback
            _report(reply, writing.finish())
            raise
        report = writing.finish()
    except LogLost as lost:  # one line for the run's process, which acts on it; this process ends
        writing.abandon()
        _report(reply, {"error": str(lost)})
        return
    _report(reply, report)
    if writing.figures_dir is not None and draw_figures is not None:
        _report(reply, _figures_report(draw_figures, writing))


def _report(reply: BinaryIO, report: dict[str, Any]) -> None:
    try:
        reply.write(pickle.dumps(report))
        reply.flush()
    except OSError:
        pass  # nobody to tell: the run's process is gone


def own_process_by_default() -> bool:
    """Whether the log writer gets a process of its own: with two cores or more. On one core (a small
    board, tools/vcan-run's user-mode Linux guest) a second process would only take turns with the
    control loop, at the cost of a process switch a tick, so the log is written in the run's process.
    A process pinned to the CPU reserved for its loop has the others for its helpers."""
    return len(os.sched_getaffinity(0)) >= 2 or rt_process.helper_cpus() is not None


class LogWriter(CheckedChannels):
    """A run's ``run.mcap`` written by ``python -m WRITER_MODULE`` (see the module's docstring), or, with
    ``own_process`` false (the default on one core), by this process with the same code.

    ``counts`` holds the messages per channel: the run's own channels as sent, and after :meth:`close`
    every channel the file holds (the Foxglove view's too). ``view_errors`` counts the view's failures.
    A log that is lost (a file that cannot be written, a writer that died) is reported once in the
    service log, and :attr:`failure` says why in one line; what the run then does is its own choice.
    ``frame_log`` and ``draw_figures`` serve the in-process mode as they serve the writer's process
    (:mod:`mamba_hil.processes.log_process` gives both); without ``draw_figures`` the run draws no
    figures in either mode, and the writer's process neither loads matplotlib nor keeps the figures'
    messages (a campaign's runs: ``mamba-hil plot RUN_DIR`` draws them later). ``mirror`` (the live
    view) is told of the run's start, then handed every batch the writer gets.
    """

    def __init__(self, path: Path | str, start_epoch_ns: int, flush_interval_s: float = FLUSH_INTERVAL_S, *,
                 own_process: bool | None = None, frame_log: Callable[[str, str], FrameSink] | None = None,
                 draw_figures: DrawFigures | None = None, mirror: BatchSink | None = None) -> None:
        super().__init__()
        self.path = Path(path)
        self.start_epoch_ns = start_epoch_ns
        self.counts: dict[str, int] = dict.fromkeys([*ch.SCHEMAS, *FOXGLOVE_SCHEMAS], 0)
        self.view_errors = 0
        self.can_frames: int | None = None  # frames the writer put into the CAN log (after close)
        self.failure: str | None = None  # why the log is lost, once it is (one line)
        self._figures_pending = False
        self._flush_interval_s = flush_interval_s
        self._last_flush = -math.inf
        self._ops: list[tuple] = []
        self._mirror = mirror
        if mirror is not None:
            mirror.start_run(start_epoch_ns)
        self._draw_figures = draw_figures
        self.own_process = own_process_by_default() if own_process is None else own_process
        self._local: _Writing | None = None
        if not self.own_process:
            self._local = _Writing(str(self.path), start_epoch_ns, frame_log, draw_figures is not None)
            return
        self._process = subprocess.Popen(
            [sys.executable, "-m", WRITER_MODULE, str(self.path), str(start_epoch_ns),
             *(() if draw_figures is not None else (NO_FIGURES_FLAG,))],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        rt_process.place_helper(self._process.pid)
        assert self._process.stdin is not None and self._process.stdout is not None
        self._pipe, self._reply = self._process.stdin, self._process.stdout
        try:
            fcntl.fcntl(self._pipe.fileno(), fcntl.F_SETPIPE_SZ, PIPE_BYTES)
        except OSError:  # above /proc/sys/fs/pipe-max-size: the default capacity will do
            pass

    @property
    def failed(self) -> bool:
        """Whether the log is lost (:attr:`failure`)."""
        return self.failure is not None

    def _add(self, channel: str, data: bytes, t: float, derive: bool = True) -> None:
        self._ops.append((Op.RECORD, channel, data, t, derive))
        self.counts[channel] += 1

    def open_can_log(self, path: Path | str, channel: str) -> None:
        """The writer writes the CAN frames handed over from now on into ``path``."""
        with self._lock:
            self._ops.append((Op.CAN_LOG, str(path), channel))

    def add_can_frames(self, frames: list) -> None:
        """CAN frames for the file of :meth:`open_can_log`, sent with the next batch."""
        if frames:
            with self._lock:
                self._ops.append((Op.CAN_FRAMES, frames))

    def flush_if_due(self, wall_now: float) -> None:
        """Hand the records so far to the writer (once a tick); ask it to put them on disk as complete
        chunks if the last flush is older than the flush interval."""
        with self._lock:
            if self._closed:
                return
            if wall_now - self._last_flush >= self._flush_interval_s:
                self._ops.append((Op.FLUSH,))
                self._last_flush = wall_now
            self._send()

    def close(self, figures_dir: Path | str | None = None) -> None:
        """Send what is left, let the writer complete the file and take its counts. With ``figures_dir``
        the writer then draws the run's figures there (:class:`DrawFigures`, if it was given one):
        :meth:`wait_for_figures`."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._ops.append((Op.CLOSE, None if figures_dir is None else str(figures_dir)))
            self._send()
            if self._local is not None:
                report: dict[str, Any] | None = None if self.failed else self._finish_local()
            else:
                try:
                    self._pipe.close()
                except OSError:
                    pass
                report = self._writers_report()
            if report is not None:
                self.counts, self.view_errors = report["counts"], report["view_errors"]
                self.can_frames = report["can_frames"]
            self._figures_pending = figures_dir is not None and self._draw_figures is not None and report is not None
            if not self._figures_pending:
                self._end()

    def wait_for_figures(self) -> list[str] | None:
        """The paths of the figures the writer drew after :meth:`close`; None if it could not (logged)."""
        if not self._figures_pending:
            return None
        self._figures_pending = False
        if self._local is not None:
            if self._draw_figures is None or self._local.figures_dir is None:
                return None
            report: dict[str, Any] | None = _figures_report(self._draw_figures, self._local)
        else:
            report = self._writers_report()
        self._end()
        if report is None:
            return None
        if "figures_error" in report:
            LOG.error("the run's figures could not be drawn from %s: %s", self.path, report["figures_error"])
            return None
        return report["figures"]

    def _finish_local(self) -> dict[str, Any] | None:
        assert self._local is not None
        try:
            return self._local.finish()
        except LogLost as lost:
            self._fail(str(lost))
            return None

    def _read_report(self) -> dict[str, Any] | None:
        try:
            return pickle.load(self._reply)  # noqa: S301 - our own child's report
        except (EOFError, OSError, pickle.UnpicklingError):
            return None

    def _writers_report(self) -> dict[str, Any] | None:
        """The writer's next report; None (the log lost, and why) if it sent none or one of a lost file."""
        report = self._read_report()
        if report is None:
            self._fail("the log writer ended without its report")
        elif "error" in report:
            self._fail(report["error"])
            return None
        return report

    def _why_the_writer_ended(self) -> str:
        """A writer that stopped reading the pipe is ending: its own account of a file it could not write,
        else how it ended."""
        try:
            status = self._process.wait(timeout=WRITER_END_S)
        except subprocess.TimeoutExpired:
            return "the log writer stopped reading its pipe"
        report = self._read_report()  # it has ended: what it sent is in the pipe, nothing blocks
        if report is not None and "error" in report:
            return report["error"]
        return f"the log writer ended (exit status {status})"

    def _end(self) -> None:
        if self._local is not None:
            return
        self._reply.close()
        try:
            self._process.wait(timeout=CLOSE_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self._process.kill()
            self._fail(f"the log writer did not finish within {CLOSE_TIMEOUT_S:g} s")

    def __enter__(self) -> "LogWriter":
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _send(self) -> None:
        ops, self._ops = self._ops, []
        if not ops:
            return
        batch = log_pipe.frame(ops) if self._local is None or self._mirror is not None else b""
        if self._mirror is not None:
            self._mirror.send(batch)
        if self.failed:
            return
        if self._local is not None:
            try:
                self._local.apply(ops)
            except LogLost as lost:
                self._local.abandon()
                self._fail(str(lost))
            return
        try:
            self._pipe.write(batch)
            self._pipe.flush()
        except (BrokenPipeError, OSError, ValueError):
            self._fail(self._why_the_writer_ended())

    def _fail(self, why: str) -> None:
        if self.failure is None:
            self.failure = why
            LOG.error("the run log is lost: %s (what %s holds is kept as far as it got)", why, self.path.parent)
