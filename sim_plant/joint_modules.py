"""Emulated joint modules: one CAN node per configured module, driving the plant's joint servos.

Each module behaves like the firmware the protocol (``drivers/mamba_joints.dbc``) describes:
- a reference is valid when its angle is within the joint limit and its counter differs from the
  last one; valid references are applied to the plant (horizontal modules; vertical ones have no
  planar joint and report angle 0);
- watchdog: no valid reference for ``reference_timeout_s`` -> hold the last reference for ``hold_s``
  -> go limp or to zero (``robot.module_watchdog.then``), with the fault bits set, until a valid
  reference arrives again;
- a status frame at ``robot.can.status_rate_hz``.
Time comes only from ``tick(now)``, so a lockstep run on a simulated clock is deterministic.

On a bus in real time, for HIL tests of the daemon's driver: ``python -m mamba_hil.runners.modules_rig``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import can
import numpy as np
from cantools.database.can import Signal

from drivers.can_capture import innermost
from drivers.can_endpoint import CanEndpoint, EndpointStats
from drivers.inprocess_bus import InProcessBus
from drivers.joint_protocol import Frame, JointProtocol, Reference, Status
from mamba_core.config.lab import CanBusSpec
from mamba_core.config.robot import Module, ModuleWatchdog, RobotConfig
from mamba_core.driver_specs import can_channel
from mamba_vocabulary import FaultKind, SimFaultKind

# The faults a module can be given, and the flag of the emulated firmware that each one sets.
INJECTABLE: dict[SimFaultKind, str] = {
    SimFaultKind.LEAK: "leak",
    SimFaultKind.OVER_TEMPERATURE: "hot",
    SimFaultKind.SILENT: "silent",  # no status frames (it still listens)
    SimFaultKind.STUCK: "stuck",  # the joint locks; no fault bit: the daemon must see it in the angles
}
OVER_TEMPERATURE_C = 70.0  # the module's own limit
HOT_C = 80.0  # what an over-temperature injection makes the sensor read
MAX_LATE_S = 0.5  # how far the status schedule may lag (a stalled process) before it skips frames
TIME_TOLERANCE_S = 1e-6  # float slack when comparing the clock with the status schedule
_FAULT_MODES = frozenset({"hold", "limp", "zero"})  # the watchdog's modes: ReferenceTimeout is set
_NO_FAULTS: frozenset[FaultKind] = frozenset()


def _signal_range(signal: Signal) -> tuple[float, float]:
    if signal.minimum is None or signal.maximum is None:
        raise ValueError(f"the status frame's {signal.name} signal has no range in the DBC")
    return float(signal.minimum), float(signal.maximum)


class JointPlant(Protocol):
    def set_reference(self, joint: int, angle_rad: float) -> None: ...
    def set_mode(self, joint: int, mode: str) -> None: ...
    def joint_angles(self) -> Sequence[float] | np.ndarray: ...


def watchdog_mode(
    *, reference_enabled: bool, last_valid_t: float | None, now: float, watchdog: ModuleWatchdog
) -> str:
    """The module's mode at ``now``. A module never commanded (or told Enable=0) stays disabled (limp)."""
    if last_valid_t is None or not reference_enabled:
        return "disabled"
    age = now - last_valid_t
    if age <= watchdog.reference_timeout_s:
        return "tracking"
    if age <= watchdog.reference_timeout_s + watchdog.hold_s:
        return "hold"
    return watchdog.then


def plant_command(mode: str, reference: float, stuck: bool) -> tuple[str, float]:
    """(plant joint mode, reference) that a module in ``mode`` puts on its servo."""
    if stuck:
        return "stuck", reference
    if mode in ("tracking", "hold"):
        return "servo", reference
    if mode == "zero":
        return "servo", 0.0
    return "limp", reference


@dataclass
class ModuleStats(EndpointStats):
    references: int = 0  # valid references applied
    rejected: int = 0  # references out of range or with a repeated counter
    ignored: int = 0  # frames for other nodes, status of other modules


@dataclass
class _Node:
    module: Module
    reference: float = 0.0
    reference_enabled: bool = False
    last_counter: int | None = None
    last_valid_t: float | None = None
    rejected: bool = False
    sequence: int = 0
    next_status_k: int = 0
    leak: bool = False
    hot: bool = False
    silent: bool = False
    stuck: bool = False
    angle_offset: float = 0.0  # rad added to the reported angle (a slipped encoder)
    applied: tuple[str, float] | None = None  # last (mode, reference) given to the plant


class EmulatedModules(CanEndpoint):
    """The robot's joint modules on one python-can bus (give ``bus`` or ``can_spec``)."""

    stats: ModuleStats

    def __init__(
        self,
        robot: RobotConfig,
        plant: JointPlant,
        bus: can.BusABC | None = None,
        *,
        can_spec: CanBusSpec | None = None,
        protocol: JointProtocol | None = None,
        temperature_c: float = 25.0,
    ) -> None:
        self.robot = robot
        self.plant = plant
        self.temperature_c = temperature_c
        self._nodes = {m.node_id: _Node(m) for m in robot.modules}
        self._period = 1.0 / robot.can.status_rate_hz
        self._t0: float | None = None
        self._limit = robot.joints.limit_rad + 1e-4  # one LSB of slack for the sender's rounding
        self._now = 0.0  # the tick being run: when a reference arrived
        super().__init__(ModuleStats(), bus=bus, channel=None if can_spec is None else can_channel(can_spec),
                         protocol=protocol)
        wire = innermost(self.bus)
        self._wire = wire if isinstance(wire, InProcessBus) else None
        # sensor readings are limited to what the status frame can carry (the DBC's ranges)
        status = self.protocol.status_message(robot.modules[0].node_id)
        ranges = {s.name: _signal_range(s) for s in status.signals}
        self._angle_range, self._temperature_range = ranges["Angle"], ranges["Temperature"]

    def inject(self, node_id: int, fault: SimFaultKind | str) -> None:
        """Fault injection: one of :data:`INJECTABLE` (a :class:`SimFaultKind` or its value) on one module."""
        if fault not in INJECTABLE:
            raise ValueError(f"fault must be one of {[str(k) for k in INJECTABLE]}, not {fault!r}")
        # by value: mypy takes the members' __new__ (value, target, ...) for the lookup's signature
        setattr(self._node(node_id), INJECTABLE[SimFaultKind(fault)], True)  # type: ignore[call-arg]

    def offset_angle(self, node_id: int, offset_rad: float) -> None:
        """Fault injection: the module reports its angle ``offset_rad`` off from now on (its servo is unchanged)."""
        self._node(node_id).angle_offset += offset_rad

    def clear(self, node_id: int) -> None:
        """Every injected fault of the module goes away."""
        node = self._node(node_id)
        node.leak = node.hot = node.silent = node.stuck = False
        node.angle_offset = 0.0

    def _node(self, node_id: int) -> _Node:
        if node_id not in self._nodes:
            raise ValueError(f"no module with node ID {node_id}")
        return self._nodes[node_id]

    def tick(self, now: float) -> None:
        """Receive what is waiting, run every module's watchdog and servo command, send status when due."""
        if self._t0 is None:
            self._t0 = now
        self._now = now
        if self._wire is not None and self._wire.simulated:
            # A tick stands for the firmware's work over the period that starts now: on a simulated clock the
            # frames still on the wire (the daemon's references of this tick: 1.7 ms at 1 Mbit/s) arrive first.
            self._wire.wait_idle(self._period / 2)
        self.poll()
        angles = list(self.plant.joint_angles())  # plain floats: indexed once per module
        for node in self._nodes.values():
            mode = self._mode(node, now)
            self._command_plant(node, mode)
            if now >= self._t0 + node.next_status_k * self._period - TIME_TOLERANCE_S:
                self._send_status(node, mode, angles, now)

    def _mode(self, node: _Node, now: float) -> str:
        return watchdog_mode(
            reference_enabled=node.reference_enabled,
            last_valid_t=node.last_valid_t,
            now=now,
            watchdog=self.robot.module_watchdog,
        )

    # --- receiving ------------------------------------------------------------------------

    def on_frame(self, frame: Frame) -> None:
        if isinstance(frame, Reference) and frame.node_id in self._nodes:
            self._accept(self._nodes[frame.node_id], frame, self._now)
        else:
            self.stats.ignored += 1

    def _accept(self, node: _Node, ref: Reference, now: float) -> None:
        if abs(ref.angle) > self._limit or ref.counter == node.last_counter:
            node.rejected = True
            self.stats.rejected += 1
            return
        node.rejected = False
        node.reference = ref.angle
        node.reference_enabled = ref.enable
        node.last_counter = ref.counter
        node.last_valid_t = now
        self.stats.references += 1

    # --- acting ---------------------------------------------------------------------------

    def _command_plant(self, node: _Node, mode: str) -> None:
        if node.module.axis != "horizontal":
            return
        joint_mode, reference = plant_command(mode, node.reference, node.stuck)
        previous = node.applied
        if previous is None or previous[0] != joint_mode:
            self.plant.set_mode(node.module.joint, joint_mode)
        if previous is None or previous[1] != reference:
            self.plant.set_reference(node.module.joint, reference)
        node.applied = (joint_mode, reference)

    def _send_status(self, node: _Node, mode: str, angles, now: float) -> None:
        assert self._t0 is not None
        node.next_status_k += 1
        # Late ticks send the missed frames one per tick, keeping the rate; beyond MAX_LATE_S, resync.
        if self._t0 + node.next_status_k * self._period + MAX_LATE_S <= now:
            node.next_status_k = math.floor((now - self._t0) / self._period) + 1
        if node.silent:
            return
        angle = float(angles[node.module.joint - 1]) + node.angle_offset if node.module.axis == "horizontal" else 0.0
        temperature = HOT_C if node.hot else self.temperature_c
        faults = (self._faults(node, mode, temperature)
                  if node.leak or node.rejected or mode in _FAULT_MODES or temperature > OVER_TEMPERATURE_C
                  else _NO_FAULTS)
        low, high = self._angle_range
        status = Status(  # positional, in the field order (node_id, angle, temperature_c, applied_counter,
            # enabled, mode, faults, sequence): 18 a tick
            node.module.node_id,
            min(max(angle, low), high) if math.isfinite(angle) else 0.0,
            min(max(temperature, self._temperature_range[0]), self._temperature_range[1]),
            node.last_counter or 0, node.reference_enabled, mode, faults, node.sequence)
        node.sequence = (node.sequence + 1) % 256
        self.send(self.protocol.encode_status(status))

    @staticmethod
    def _faults(node: _Node, mode: str, temperature: float) -> frozenset[FaultKind]:
        """The fault bits a module in ``mode`` reports."""
        faults = set()
        if node.leak:
            faults.add(FaultKind.LEAK)
        if temperature > OVER_TEMPERATURE_C:
            faults.add(FaultKind.OVER_TEMPERATURE)
        if mode in _FAULT_MODES:
            faults.add(FaultKind.REFERENCE_TIMEOUT)
        if mode in ("limp", "zero"):
            faults.add(FaultKind.WATCHDOG_FALLBACK)
        if node.rejected:
            faults.add(FaultKind.REFERENCE_REJECTED)
        return frozenset(faults)
