"""systemd service notification (sdnotify): READY when armed, STATUS lines, the watchdog from the loop,
STOPPING when the daemon begins to shut down.

An observer of the run outputs (:class:`mamba_hil.run_log.run_outputs.RunOutputs`): it reads the state, the
mode and the poses from the messages the run logs anyway, and pings the watchdog on every control tick
(``/loop_timing``), at most twice per ``WATCHDOG_USEC``. A hung control loop therefore stops the pings
and systemd restarts the daemon. Between runs the daemon's hold-straight loop calls :meth:`watchdog`.
Without ``NOTIFY_SOCKET`` (not under systemd) nothing is sent.
"""

from __future__ import annotations

import math
import os
import time
from typing import Any

import sdnotify

from mamba_hil.run_log import log_channels as ch
from mamba_hil.run_log import run_events

STATUS_PERIOD_S = 1.0  # control time between STATUS lines when nothing changes


class ServiceNotifier:
    def __init__(self, notifier: sdnotify.SystemdNotifier, watchdog_usec: int | None) -> None:
        self._notifier = notifier
        self._watchdog_every_s = None if not watchdog_usec else watchdog_usec / 2e6
        self._next_watchdog = -math.inf  # monotonic
        self._ready = False
        self._state = "configure"
        self._mode: str | None = None
        self._last_pose_t: float | None = None
        self._next_status_t = -math.inf
        self._status = ""

    @classmethod
    def from_environment(cls) -> "ServiceNotifier | None":
        """A notifier if this process runs under systemd with notification (``NOTIFY_SOCKET``)."""
        if not os.environ.get("NOTIFY_SOCKET"):
            return None
        usec = os.environ.get("WATCHDOG_USEC", "")
        return cls(sdnotify.SystemdNotifier(), int(usec) if usec.isdigit() else None)

    def _send(self, line: str) -> None:
        self._notifier.notify(line)

    def watchdog(self) -> None:
        if self._watchdog_every_s is None:
            return
        now = time.monotonic()
        if now >= self._next_watchdog:
            self._next_watchdog = now + self._watchdog_every_s
            self._send("WATCHDOG=1")

    def stopping(self) -> None:
        """The daemon is shutting down (its last run is over, or a signal ended it between runs): systemd
        shows the unit as deactivating rather than taking the exit for a crash (``STOPPING=1``)."""
        self._send("STOPPING=1")

    def status(self, text: str) -> None:
        if text != self._status:
            self._status = text
            self._send(f"STATUS={text}")

    # ----- the observer ----------------------------------------------------------------------
    def write(self, channel: str, message: dict[str, Any], t: float) -> None:
        if channel == ch.LOOP_TIMING:
            self.watchdog()
            if t >= self._next_status_t:
                self._report(t)
        elif channel == ch.STATE:
            self._state = message["state"]
            if self._state == "armed" and not self._ready:
                self._ready = True
                self._report(t)
                self._send("READY=1")
            else:
                self._report(t)
        elif channel == ch.GUIDANCE:
            mode = run_events.mode_text(message["mode"], message["obstacle"])
            if mode != self._mode:
                self._mode = mode
                self._report(t)
        elif channel == ch.POSE and message["valid"]:
            self._last_pose_t = t

    def _report(self, t: float) -> None:
        self._next_status_t = t + STATUS_PERIOD_S
        age = "no pose yet" if self._last_pose_t is None else f"pose age {t - self._last_pose_t:.2f} s"
        self.status(f"state {self._state}; {self._mode or 'no mode yet'}; {age}")
