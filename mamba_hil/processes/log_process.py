"""The run log's writer process: ``python -m mamba_hil.processes.log_process PATH START_EPOCH_NS``, started by
:class:`mamba_hil.run_log.log_writer.LogWriter`, which feeds it on its standard input and reads its reports on its
standard output.

Besides the run's files it draws the run's figures (:mod:`mamba_hil.plots`) from the messages it kept as it
wrote them, so the file is not read back, and side by side on the machine's cores. matplotlib is imported
and its fonts loaded by a thread while the run goes on, so the figures cost the run only their drawing.
Told ``--no-figures`` (a run that draws none), it does neither.

It ignores SIGINT, SIGTERM and SIGHUP: a Ctrl-C or a service stop reaches the run's process, which
stops in order and closes the pipe; the writer then completes the files and ends.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from typing import NoReturn

from drivers.can_capture import FrameLog
from mamba_hil.run_log import log_channels as ch
from mamba_hil.run_log.log_reader import RunLog
from mamba_hil.run_log.log_writer import NO_FIGURES_FLAG, serve


def _prepare_figures() -> None:
    from mamba_hil import plots

    plots.prepare()


def draw_figures(run_dir: str, log: RunLog | None = None, processes: int = 1) -> list[str]:
    """The run's figures, drawn into its folder from ``log``, or else from its completed file."""
    from mamba_hil import plots  # matplotlib: only where figures are drawn
    from mamba_hil.run_log import log_reader  # matplotlib: only where figures are drawn

    if log is None:
        log = log_reader.load(run_dir, ch.FIGURE_CHANNELS)
    return [str(p) for p in plots.save_figures(log, run_dir, processes)]


def main(argv: list[str]) -> NoReturn:
    path, start_epoch_ns, *flags = argv
    figures = NO_FIGURES_FLAG not in flags
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)
    # The reports go on a descriptor of their own: nothing printed here (or by a forked drawing process)
    # can reach the run's process as a report.
    reply = os.fdopen(os.dup(sys.stdout.fileno()), "wb")
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())
    preparing = threading.Thread(target=_prepare_figures, name="prepare-figures", daemon=True)
    if figures:
        preparing.start()

    def prepared_then_drawn(run_dir: str, log: RunLog | None) -> list[str]:
        preparing.join()  # and no other thread runs: the drawing processes are forked
        return draw_figures(run_dir, log, processes=len(os.sched_getaffinity(0)))

    serve(path, int(start_epoch_ns), sys.stdin.buffer, reply, frame_log=FrameLog,
          draw_figures=prepared_then_drawn if figures else None)
    # Every file is complete and closed, the reports are sent: end at once. The interpreter's teardown
    # (freeing the kept messages, matplotlib's state) would keep the run's command waiting ~0.2 s.
    os._exit(0)


if __name__ == "__main__":
    main(sys.argv[1:])
