"""Daemon side of the CAN joint bus: send references, receive module status, track freshness and faults.

The driver is the last line of defence before the joints: every angle it sends is finite and within
the spec's ``limit_rad``, whatever it is given. Received frames that are not valid status frames
from configured modules are counted and dropped; nothing raises out of :meth:`JointBus.poll`.
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import can
import numpy as np

from drivers.can_capture import CanCapture, CapturedFrame, HandedOverCapture
from drivers.can_endpoint import CanBusError, CanEndpoint, EndpointStats
from drivers.joint_protocol import Frame, JointProtocol, Status, shared_protocol
from drivers.joint_spec import CanChannel, JointBusSpec, JointModule

LOG = logging.getLogger(__name__)
RECEIVED_KEPT = 2048  # statuses kept for take_received(): ~2 s of 18 modules at 50 Hz


class ModuleStatus(NamedTuple):
    """The latest status of one module, as the daemon sees it (a named tuple: cheap to build, immutable)."""

    node_id: int
    axis: str  # "horizontal" | "vertical"
    joint: int  # i of phi_i
    angle: float  # rad, measured phi_i
    temperature_c: float
    enabled: bool
    mode: str  # "disabled" | "tracking" | "hold" | "limp" | "zero"
    faults: frozenset[str]  # drivers.joint_protocol.FAULT_NAMES
    applied_counter: int  # counter of the last reference the module applied
    reference_lag: int  # references sent since the one the module applied (0 = up to date)
    sequence: int  # the module's status counter
    missed_status: int  # status frames lost so far (gaps in the sequence)
    last_seen: float  # driver clock at reception

    @property
    def leak(self) -> bool:
        return "leak" in self.faults


@dataclass
class BusStats(EndpointStats):
    status: int = 0  # valid status frames from configured modules (unknown_id: from unconfigured nodes)
    foreign: int = 0  # valid frames not meant for the topside (another sender's references or group frames)
    rejected_references: int = 0  # reference values replaced (NaN/inf/unusable input) before sending
    clamped_references: int = 0  # reference values clamped to the joint limit


@dataclass
class _Track:
    module: JointModule
    counter: int = 0  # counter of the last reference sent
    status: ModuleStatus | None = None
    missed: int = 0


def sanitize_references(phi: object, n: int, limit: float) -> tuple[list[float], int, int]:
    """``n`` finite angles within +-limit from whatever ``phi`` is.

    Returns (angles, replaced, clamped). Non-finite entries become 0; input that is not ``n`` numbers
    becomes all zeros (every value counted as replaced).
    """
    try:
        values = np.asarray(phi, dtype=float).reshape(-1)
    except (TypeError, ValueError, OverflowError):
        return [0.0] * n, n, 0
    if values.shape != (n,):
        return [0.0] * n, n, 0
    angles, replaced, clamped = [], 0, 0
    for value in values.tolist():  # a plain loop: n is small, and this runs at the loop rate
        if not math.isfinite(value):
            value, replaced = 0.0, replaced + 1
        elif abs(value) > limit:
            value, clamped = math.copysign(limit, value), clamped + 1
        angles.append(value)
    return angles, replaced, clamped


class JointBus(CanEndpoint):
    """The topside end of the joint bus.

    Give either ``channel`` (the driver opens and owns the bus) or an open python-can ``bus``.
    ``clock`` stamps received status (``last_seen``) and ages it in :meth:`silent_modules`.
    """

    def __init__(
        self,
        spec: JointBusSpec,
        channel: CanChannel | None = None,
        *,
        bus: can.BusABC | None = None,
        clock: Callable[[], float] = time.monotonic,
        protocol: JointProtocol | None = None,
    ) -> None:
        protocol = protocol or shared_protocol()
        unsupported = sorted(m.node_id for m in spec.modules if m.node_id not in protocol.node_ids)
        if unsupported:
            raise CanBusError(f"node IDs {unsupported} have no messages in {protocol.dbc_path}")
        low, high = protocol.reference_angle_range()
        self.limit = min(spec.limit_rad, -low, high)
        self.spec = spec
        self.clock = clock
        self._tracks = {m.node_id: _Track(m) for m in spec.modules}
        self._horizontal = [m.node_id for m in spec.horizontal_modules()]
        self._received: deque[ModuleStatus] = deque(maxlen=RECEIVED_KEPT)
        # (node, track, index into phi_1..phi_{N-1}, or None for a vertical module: it gets 0)
        self._reference_slots = [(node, track, track.module.joint - 1 if track.module.axis == "horizontal" else None)
                                 for node, track in self._tracks.items()]
        self._capture: CanCapture | HandedOverCapture | None = None
        super().__init__(BusStats(), bus=bus, channel=channel, protocol=protocol)

    # --- sending --------------------------------------------------------------------------

    def send_references(self, phi: object, enable: bool = True) -> list[float]:
        """One reference frame to every module: ``phi`` (N-1 rad) to the horizontal ones, 0 to the vertical.
        Returns the N-1 angles sent, after the sanitising."""
        angles, replaced, clamped = sanitize_references(phi, self.spec.n_joints, self.limit)
        self.stats.rejected_references += replaced
        self.stats.clamped_references += clamped
        enable = bool(enable)
        for node_id, track, joint_index in self._reference_slots:
            track.counter = (track.counter + 1) % 256
            angle = 0.0 if joint_index is None else angles[joint_index]
            self.send(self.protocol.encode_reference(node_id, angle, enable, track.counter))
        return angles

    # --- receiving ------------------------------------------------------------------------

    def on_frame(self, frame: Frame) -> None:
        if not isinstance(frame, Status):
            self.stats.foreign += 1
        elif frame.node_id not in self._tracks:
            self.stats.unknown_id += 1
        else:
            self.stats.status += 1
            self._record(frame)

    def _record(self, frame: Status) -> None:
        track = self._tracks[frame.node_id]
        previous = track.status
        if previous is not None:
            track.missed += (frame.sequence - previous.sequence - 1) % 256
        module = track.module
        # positional, in ModuleStatus's field order: 18 of these a tick, and keywords cost twice as much
        track.status = status = ModuleStatus(
            frame.node_id, module.axis, module.joint, frame.angle, frame.temperature_c, frame.enabled,
            frame.mode, frame.faults, frame.applied_counter, (track.counter - frame.applied_counter) % 256,
            frame.sequence, track.missed, self.clock())
        self._received.append(status)

    # --- state ----------------------------------------------------------------------------

    def status(self) -> dict[int, ModuleStatus]:
        """node_id -> latest status, for the modules heard from so far."""
        return {node: t.status for node, t in self._tracks.items() if t.status is not None}

    def take_received(self) -> list[ModuleStatus]:
        """Every valid status received since the last call, oldest first (the newest RECEIVED_KEPT)."""
        received = list(self._received)
        self._received.clear()
        return received

    def _per_joint(self, value: Callable[[ModuleStatus], float], never_heard: float) -> np.ndarray:
        """``value`` of the latest status of each horizontal module, ordered as phi_1..phi_{N-1}."""
        out = np.full(self.spec.n_joints, never_heard)
        for node_id in self._horizontal:
            track = self._tracks[node_id]
            if track.status is not None:
                out[track.module.joint - 1] = value(track.status)
        return out

    def joint_angles(self) -> np.ndarray:
        """Measured phi_1..phi_{N-1} from the horizontal modules (NaN where never heard)."""
        return self._per_joint(lambda status: status.angle, math.nan)

    def joint_angle_ages(self) -> np.ndarray:
        """Seconds since each of phi_1..phi_{N-1} was last reported (inf where never heard)."""
        now = self.clock()
        return self._per_joint(lambda status: now - status.last_seen, math.inf)

    def silent_modules(self, timeout_s: float) -> list[int]:
        """Configured node IDs not heard from within ``timeout_s`` of the clock's now."""
        now = self.clock()
        return sorted(
            node
            for node, t in self._tracks.items()
            if t.status is None or now - t.status.last_seen > timeout_s
        )

    def faulty_modules(self) -> dict[int, frozenset[str]]:
        """node_id -> faults, for the modules whose latest status reports any."""
        return {node: s.faults for node, s in self.status().items() if s.faults}

    # --- the capture ----------------------------------------------------------------------

    def start_capture(self, path: Path | str, log_clock: Callable[[], float]) -> bool:
        """Every frame on the bus into ``path`` (``.log``: candump -L) until :meth:`stop_capture`, stamped on
        ``log_clock``'s time. False (and a warning) where the bus cannot be tapped."""
        self.stop_capture()
        try:
            self._capture = CanCapture.start(self.bus, path, log_clock)
        except (ValueError, OSError, can.CanError) as exc:
            LOG.warning("no CAN capture in %s: %s", path, exc)
            return False
        return True

    def hand_over_capture(self, log_clock: Callable[[], float]) -> str | None:
        """Capture every frame on an ``inprocess`` bus for another process to write (:meth:`take_captured`,
        stamped on ``log_clock``'s time); the channel's name, or None (and no capture) for any other bus."""
        self.stop_capture()
        try:
            capture = HandedOverCapture.start(self.bus, log_clock)
        except ValueError:
            return None
        self._capture = capture
        return capture.channel

    def take_captured(self) -> list[CapturedFrame]:
        """The frames a handed-over capture heard since the last call (none for any other capture)."""
        return self._capture.take() if isinstance(self._capture, HandedOverCapture) else []

    def stop_capture(self) -> int | None:
        """End the capture; the number of frames it wrote or handed over (None: there was none). What a
        handed-over capture heard since the last :meth:`take_captured` is dropped."""
        capture, self._capture = self._capture, None
        if isinstance(capture, HandedOverCapture):
            capture.stop()
            return capture.frames
        return None if capture is None else capture.stop()

    def close(self) -> None:
        self.stop_capture()
        super().close()
