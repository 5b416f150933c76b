"""The run's events an operator reads: state changes, mode switches, faults, warnings, the stop reason.

One place turns the run log's messages into one-line events with a severity, so the service log
(journald), the Foxglove ``Log`` channel and the live view say the same thing.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

from mamba_hil.guidance import OBSTACLE_AVOIDANCE
from mamba_hil.run_log import log_channels as ch

# A fault's severity (control.fault_response or a warning/info) -> logging level.
_FAULT_LEVEL = {"info": logging.INFO, "warning": logging.WARNING, "stop": logging.ERROR, "abort": logging.CRITICAL}
_FINAL_STATES = ("stopped", "aborted")


@dataclass(frozen=True)
class Event:
    level: int  # a logging level
    text: str


def mode_text(mode: int, obstacle: str | None) -> str:
    if mode == OBSTACLE_AVOIDANCE:
        return f"mode 2: avoiding {obstacle}"
    return "mode 1: path following"


def event(channel: str, message: dict[str, Any]) -> Event | None:
    """The event a message is, or None for the periodic channels (poses, references, timing ...)."""
    if channel == ch.STATE:
        text = f"state {message['previous']} -> {message['state']} ({message['reason']})"
        if message["state"] in _FINAL_STATES:
            text = f"run ended: {message['state']} ({message['reason']})"
            level = logging.WARNING if message["state"] == "aborted" else logging.INFO
        else:
            level = logging.INFO
        return Event(level, text)
    if channel == ch.GUIDANCE and message.get("switched"):
        return Event(logging.INFO, f"switch to {mode_text(message['mode'], message['obstacle'])} at t = {message['t']:.2f} s")
    if channel == ch.FAULTS:
        node = f" (node {message['node_id']})" if message.get("node_id") is not None else ""
        level = _FAULT_LEVEL.get(message["severity"], logging.WARNING)
        return Event(level, f"{message['kind']}{node}: {message['message']}")
    return None
