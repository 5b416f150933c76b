"""The run log's writer process: ``python -m mamba_hil.runners.log_process PATH START_EPOCH_NS``, started by
:class:`mamba_hil.log_writer.LogWriter`, which feeds it on its standard input.

Besides the run's files it draws the run's figures from the completed log (:mod:`mamba_hil.plots`);
matplotlib is imported and its fonts loaded by a thread while the run goes on, so the figures cost the
run only their drawing.

It ignores SIGINT, SIGTERM and SIGHUP: a Ctrl-C or a service stop reaches the run's process, which
stops in order and closes the pipe; the writer then completes the files and ends.
"""

from __future__ import annotations

import signal
import sys
import threading

from drivers.can_capture import FrameLog
from mamba_hil.log_writer import serve


def _prepare_figures() -> None:
    from mamba_hil import plots

    plots.prepare()


def draw_figures(run_dir: str) -> list[str]:
    """The run's figures, drawn from its completed log into its folder."""
    from mamba_hil import plots, runlog  # matplotlib: only where figures are drawn

    return [str(p) for p in plots.save_figures(runlog.load(run_dir, plots.CHANNELS), run_dir)]


def main(argv: list[str]) -> int:
    path, start_epoch_ns = argv
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)
    preparing = threading.Thread(target=_prepare_figures, name="prepare-figures", daemon=True)
    preparing.start()

    def prepared_then_drawn(run_dir: str) -> list[str]:
        preparing.join()
        return draw_figures(run_dir)

    serve(path, int(start_epoch_ns), sys.stdin.buffer, sys.stdout.buffer, frame_log=FrameLog,
          draw_figures=prepared_then_drawn)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
