"""Logging for a terminal or for journald, one setup for every command.

Under systemd (``JOURNAL_STREAM`` set and naming this process's stderr) the journal stamps each line
itself, so a line carries no time of its own; it starts with the syslog priority (``<4>`` ...), which
journald reads as the entry's level. On a terminal a line starts with the local time.

A message shows as one line whatever it holds: a control character in it (a newline or an ANSI escape
from a name, a peer's reply, an exception's text) is written as its escape (:mod:`mamba_core.visible_text`),
so no message forges another line or recolours the terminal; only a traceback spans lines.

A message repeated by a reconnecting driver (QTM unreachable, every ``reconnect_s``) is let through
with a growing interval (:class:`RepeatBackoff`), with the number of repeats it held back.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys

from mamba_core.visible_text import visible

LEVELS = ("debug", "info", "warning", "error")
DEFAULT_LEVEL = "info"  # every command's: state changes, mode switches and faults are shown, chatter is not
# The loggers of one activity that may retry forever (the QTM client reconnecting: its connection attempt
# logs from drivers.qtm_connect, the stream's state from drivers.qtm_mocap): their repeated messages are
# thinned out together, so the stream coming back (any other message of the group) starts the count afresh.
RETRYING_LOGGERS = ("drivers.qtm_connect", "drivers.qtm_mocap", "drivers.qtm_capture")
_SYSLOG_PRIORITY = {logging.DEBUG: 7, logging.INFO: 6, logging.WARNING: 4, logging.ERROR: 3, logging.CRITICAL: 2}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--log-level", choices=LEVELS, default=DEFAULT_LEVEL,
                        help=f"the least severe messages to log on stderr (default: {DEFAULT_LEVEL})")


def under_journald(stream=None) -> bool:
    """True if ``stream`` (stderr) is the journal stream systemd handed this process."""
    value = os.environ.get("JOURNAL_STREAM", "")
    device, _, inode = value.partition(":")
    if not (device.isdigit() and inode.isdigit()):
        return False
    try:
        st = os.fstat((stream or sys.stderr).fileno())
    except (OSError, ValueError, AttributeError):
        return False
    return (st.st_dev, st.st_ino) == (int(device), int(inode))


class VisibleFormatter(logging.Formatter):
    """A formatter whose line (logger name, message) shows every control character as its escape; the
    traceback of ``exc_info`` follows on lines of its own."""

    def formatMessage(self, record: logging.LogRecord) -> str:
        return visible(super().formatMessage(record))


class JournalFormatter(VisibleFormatter):
    """``<priority>logger: message``: no timestamp (journald adds its own), the level as syslog priority."""

    def format(self, record: logging.LogRecord) -> str:
        priority = _SYSLOG_PRIORITY.get(record.levelno, 6 if record.levelno < logging.WARNING else 3)
        text = super().format(record).replace("\n", "\n" + f"<{priority}>")  # a traceback stays one entry per line
        return f"<{priority}>{text}"


class RepeatBackoff(logging.Filter):
    """Lets a repeated message (same template) through after 1, 2, 4 ... ``max_interval_s`` seconds.

    Any other message starts the count afresh (e.g. "QTM streaming" after "not reachable"). ``loggers``:
    judge only the records of these loggers (as a handler's filter), let every other record through.
    """

    def __init__(self, first_interval_s: float = 1.0, max_interval_s: float = 300.0,
                 loggers: tuple[str, ...] | None = None) -> None:
        super().__init__()
        self.loggers = loggers
        self.first_interval_s = first_interval_s
        self.max_interval_s = max_interval_s
        self._template: object = None
        self._next_s = 0.0
        self._interval_s = first_interval_s
        self._held = 0

    def filter(self, record: logging.LogRecord) -> bool:
        if self.loggers is not None and record.name not in self.loggers:
            return True
        if record.msg != self._template:
            self._template, self._interval_s, self._held = record.msg, self.first_interval_s, 0
            self._next_s = record.created + self._interval_s
            return True
        if record.created < self._next_s:
            self._held += 1
            return False
        if self._held:
            record.msg = f"{record.msg} (repeated {self._held} times since the last report)"
        self._held = 0
        self._interval_s = min(2 * self._interval_s, self.max_interval_s)
        self._next_s = record.created + self._interval_s
        return True


def setup(level: str = DEFAULT_LEVEL) -> None:
    """Configure the root logger for this process (call once, at the start of a command)."""
    handler = logging.StreamHandler(sys.stderr)
    if under_journald():
        handler.setFormatter(JournalFormatter("%(name)s: %(message)s"))
    else:
        handler.setFormatter(VisibleFormatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    for old in list(root.handlers):
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(level.upper())
    handler.addFilter(RepeatBackoff(loggers=RETRYING_LOGGERS))
