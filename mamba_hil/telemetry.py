"""zenoh telemetry at about 10 Hz: the run's latest pose, CM estimate, mode, guidance, references and
module health, each on its own topic (``P/telemetry/<topic>``, docs/zenoh.md).

An observer of the run outputs: it keeps the latest message of each kind and publishes them once per
``PERIOD_S`` of control time, on the tick's ``/loop_timing`` message (written after the references
are out, so never between a pose and its references). The link drops rather than blocks when zenoh
is congested.
"""

from __future__ import annotations

import math
from typing import Any, Protocol

from mamba_hil.run_log import log_channels as ch
from mamba_hil.run_log import run_events

PERIOD_S = 0.1

# topic -> the fields it carries (docs/zenoh.md)
TOPICS = ("pose", "cm", "mode", "guidance", "references", "modules")


class TelemetryLink(Protocol):
    def publish_telemetry(self, topic: str, payload: dict) -> bool: ...


class TelemetryFeed:
    def __init__(self, link: TelemetryLink) -> None:
        self._link = link
        self._latest: dict[str, dict[str, Any]] = {}
        self._modules: dict[int, dict[str, Any]] = {}  # node ID -> its latest status
        self._next_t = -math.inf

    def write(self, channel: str, message: dict[str, Any], t: float) -> None:
        latest = self._latest
        if channel == ch.POSE:
            latest["pose"] = message
        elif channel == ch.CM:
            latest["cm"] = {k: message[k] for k in ("t", "x", "y", "heading")}
        elif channel == ch.GUIDANCE:
            latest["mode"] = {"t": message["t"], "mode": message["mode"], "obstacle": message["obstacle"],
                              "text": run_events.mode_text(message["mode"], message["obstacle"])}
            latest["guidance"] = {k: message[k] for k in ("t", "theta_ref_raw", "theta_ref_smoothed",
                                                          "theta_ref_filtered", "cross_track", "segment")}
        elif channel == ch.CONTROL:
            guidance = latest.setdefault("guidance", {"t": message["t"]})
            guidance.update(heading=message["heading"], phi0=message["phi0"])
        elif channel == ch.JOINT_REFS:
            latest["references"] = {"t": message["t"], "enable": message["enable"], "horizontal": message["horizontal"]}
        elif channel == ch.MODULE_STATUS:
            for k, node in enumerate(message["node_id"]):
                self._modules[node] = {"node_id": node, "rx_t": message["rx_t"][k], "angle": message["angle"][k],
                                       "temperature_c": message["temperature_c"][k], "enabled": message["enabled"][k],
                                       "mode": message["mode"][k], "leak": message["leak"][k],
                                       "faults": message["faults"][k]}
        elif channel == ch.LOOP_TIMING and t >= self._next_t:
            self._next_t = t + PERIOD_S
            if self._modules:
                latest["modules"] = {"t": t, "modules": [self._modules[n] for n in sorted(self._modules)]}
            for topic in TOPICS:
                if topic in latest:
                    self._link.publish_telemetry(topic, latest.pop(topic))
