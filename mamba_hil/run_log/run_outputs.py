"""Where every message of a run goes: the run log (:class:`mamba_hil.run_log.log_writer.LogWriter`: the
project's channels and their Foxglove view, written by a process of its own), the service log
(journald) and any live observers (the Foxglove live view).

The control loop and the daemon core write to one :class:`RunOutputs`; it is their ``sink``.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol

from mamba_hil.run_log import run_events
from mamba_hil.run_log.log_writer import LogWriter

LOG = logging.getLogger("mamba_hil.run")


class Observer(Protocol):
    """Sees every accepted message; must return at once (it runs on the control loop's path)."""

    def write(self, channel: str, message: dict[str, Any], t: float) -> object: ...


class RunOutputs:
    def __init__(self, recorder: LogWriter, observers: Sequence[Observer] = ()) -> None:
        self.recorder = recorder
        self.observers = tuple(observers)
        self.errors = 0

    def write(self, channel: str, message: dict[str, Any], t: float) -> bool:
        """Record ``message``; False if the recorder refused it (then nothing else sees it)."""
        if not self.recorder.write(channel, message, t):
            return False
        try:
            event = run_events.event(channel, message)
            if event is not None:
                LOG.log(event.level, "%s", event.text)
            for observer in self.observers:
                observer.write(channel, message, t)
        except Exception:  # an observer's bug must never reach the control loop: the run's own log is written
            self.errors += 1
            if self.errors == 1:
                LOG.exception("run outputs: passing on %s failed (further failures are counted)", channel)
        return True

    def close(self, figures_dir: Path | None = None) -> None:
        """Close the run log (the MCAP is then complete); with ``figures_dir`` its writer draws the run's
        figures there next (``recorder.wait_for_figures``)."""
        self.recorder.close(figures_dir)


class HeldOutputs:
    """The control loop's sink between a pose and its references: messages are held, in order, and
    written to ``outputs`` by :meth:`release` once the references are out, so that checking, encoding
    and passing them on (a third of a pose's handling) is not on the pose-to-reference path."""

    def __init__(self, outputs: RunOutputs) -> None:
        self.outputs = outputs
        self._held: list[tuple[str, dict[str, Any], float]] = []

    def write(self, channel: str, message: dict[str, Any], t: float) -> None:
        self._held.append((channel, message, t))

    def release(self) -> None:
        """Write every held message, oldest first."""
        held, self._held = self._held, []
        write = self.outputs.write
        for channel, message, t in held:
            write(channel, message, t)
