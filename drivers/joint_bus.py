"""Daemon side of the CAN joint bus: send references, receive module status, track freshness and faults.

The driver is the last line of defence before the joints: every angle it sends is finite and within
``robot.joints.limit_rad``, whatever it is given. Received frames that are not valid status frames
from configured modules are counted and dropped; nothing raises out of :meth:`JointBus.poll`.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import can
import numpy as np

from drivers.joint_protocol import FrameError, JointProtocol, MalformedFrame, Status
from mamba_hil.config.lab import CanBusSpec
from mamba_hil.config.robot import Module, RobotConfig


RECEIVED_KEPT = 2048  # statuses kept for take_received(): ~2 s of 18 modules at 50 Hz


class JointBusError(RuntimeError):
    """The CAN interface could not be opened or the robot's modules do not fit the protocol."""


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
class BusStats:
    tx: int = 0
    tx_errors: int = 0  # sends the interface refused (e.g. buffer full, bus off)
    rx: int = 0  # every frame read from the bus
    status: int = 0  # valid status frames from configured modules
    unknown_id: int = 0  # IDs the DBC does not define, extended IDs, status from unconfigured nodes
    malformed: int = 0  # known IDs with a bad length, frame type or value
    foreign: int = 0  # valid frames not meant for the topside (another sender's references or group frames)
    rejected_references: int = 0  # reference values replaced (NaN/inf/unusable input) before sending
    clamped_references: int = 0  # reference values clamped to the joint limit
    rx_errors: int = 0  # errors reading from the interface


@dataclass
class _Track:
    module: Module
    counter: int = 0  # counter of the last reference sent
    status: ModuleStatus | None = None
    missed: int = 0


def open_bus(spec: CanBusSpec) -> can.BusABC:
    """A python-can bus for the configured interface; JointBusError (one line) if it cannot be opened."""
    kwargs = {"bitrate": spec.bitrate} if spec.interface != "socketcan" else {}
    try:
        return can.Bus(interface=spec.interface, channel=spec.channel, **kwargs)
    except (can.CanError, OSError, ValueError) as exc:
        raise JointBusError(f"cannot open CAN bus {spec.interface}:{spec.channel}: {exc}") from None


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


class JointBus:
    """The topside end of the joint bus.

    Give either ``can_spec`` (the driver opens and owns the bus) or an open python-can ``bus``.
    ``clock`` stamps received status (``last_seen``) and ages it in :meth:`silent_modules`.
    """

    def __init__(
        self,
        robot: RobotConfig,
        can_spec: CanBusSpec | None = None,
        *,
        bus: can.BusABC | None = None,
        clock: Callable[[], float] = time.monotonic,
        protocol: JointProtocol | None = None,
    ) -> None:
        self.protocol = protocol or JointProtocol()
        unsupported = sorted(m.node_id for m in robot.modules if m.node_id not in self.protocol.node_ids)
        if unsupported:
            raise JointBusError(f"node IDs {unsupported} have no messages in {self.protocol.dbc_path}")
        low, high = self.protocol.reference_angle_range()
        self.limit = min(robot.joints.limit_rad, -low, high)
        self.robot = robot
        self.clock = clock
        self.stats = BusStats()
        self._tracks = {m.node_id: _Track(m) for m in robot.modules}
        self._status_ids = {self.protocol.status_id(m.node_id): m.node_id for m in robot.modules}
        self._horizontal = [m.node_id for m in robot.horizontal_modules()]
        self._received: deque[ModuleStatus] = deque(maxlen=RECEIVED_KEPT)
        # (node, track, index into phi_1..phi_{N-1}, or None for a vertical module: it gets 0)
        self._reference_slots = [(node, track, track.module.joint - 1 if track.module.axis == "horizontal" else None)
                                 for node, track in self._tracks.items()]
        if bus is None:
            if can_spec is None:
                raise ValueError("JointBus needs a can_spec or an open bus")
            bus = open_bus(can_spec)
            self._owns_bus = True
        else:
            self._owns_bus = False
        self.bus = bus

    # --- sending --------------------------------------------------------------------------

    def _send(self, msg: can.Message) -> bool:
        try:
            self.bus.send(msg, timeout=0)
        except can.CanError:
            self.stats.tx_errors += 1
            return False
        self.stats.tx += 1
        return True

    def send_references(self, phi: object, enable: bool = True) -> list[float]:
        """One reference frame to every module: ``phi`` (N-1 rad) to the horizontal ones, 0 to the vertical.
        Returns the N-1 angles sent, after the sanitising."""
        angles, replaced, clamped = sanitize_references(phi, self.robot.n_joints, self.limit)
        self.stats.rejected_references += replaced
        self.stats.clamped_references += clamped
        enable = bool(enable)
        for node_id, track, joint_index in self._reference_slots:
            track.counter = (track.counter + 1) % 256
            angle = 0.0 if joint_index is None else angles[joint_index]
            self._send(self.protocol.encode_reference(node_id, angle, enable, track.counter))
        return angles

    def send_enable_all(self, enable: bool) -> None:
        """The group frame: False is the emergency stop (all modules limp until enabled again)."""
        self._send(self.protocol.encode_group_enable(bool(enable)))

    # --- receiving ------------------------------------------------------------------------

    def poll(self) -> int:
        """Process every frame waiting on the bus without blocking; the number of frames read."""
        count = 0
        while True:
            try:
                msg = self.bus.recv(timeout=0)
            except (can.CanError, OSError, ValueError):
                self.stats.rx_errors += 1
                return count
            if msg is None:
                return count
            count += 1
            self.stats.rx += 1
            self._handle(msg)

    def _handle(self, msg: can.Message) -> None:
        try:
            frame = self.protocol.decode(msg)
        except MalformedFrame:
            self.stats.malformed += 1
            return
        except FrameError:
            self.stats.unknown_id += 1
            return
        if not isinstance(frame, Status):
            self.stats.foreign += 1
            return
        if msg.arbitration_id not in self._status_ids:
            self.stats.unknown_id += 1
            return
        self.stats.status += 1
        self._record(frame)

    def _record(self, frame: Status) -> None:
        track = self._tracks[frame.node_id]
        previous = track.status
        if previous is not None:
            track.missed += (frame.sequence - previous.sequence - 1) % 256
        lag = (track.counter - frame.applied_counter) % 256
        track.status = status = ModuleStatus(
            node_id=frame.node_id,
            axis=track.module.axis,
            joint=track.module.joint,
            angle=frame.angle,
            temperature_c=frame.temperature_c,
            enabled=frame.enabled,
            mode=frame.mode,
            faults=frame.faults,
            applied_counter=frame.applied_counter,
            reference_lag=lag,
            sequence=frame.sequence,
            missed_status=track.missed,
            last_seen=self.clock(),
        )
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
        out = np.full(self.robot.n_joints, never_heard)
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

    def close(self) -> None:
        if self._owns_bus:
            self.bus.shutdown()
