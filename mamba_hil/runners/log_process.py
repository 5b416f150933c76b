"""The run log's writer process: ``python -m mamba_hil.runners.log_process PATH START_EPOCH_NS``, started by
:class:`mamba_hil.log_writer.LogWriter`, which feeds it on its standard input.

It ignores SIGINT, SIGTERM and SIGHUP: a Ctrl-C or a service stop reaches the run's process, which
stops in order and closes the pipe; the writer then completes the files and ends.
"""

from __future__ import annotations

import signal
import sys

from drivers.can_capture import FrameLog
from mamba_hil.log_writer import serve


def main(argv: list[str]) -> int:
    path, start_epoch_ns = argv
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)
    serve(path, int(start_epoch_ns), sys.stdin.buffer, sys.stdout.buffer, frame_log=FrameLog)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
