"""A scenario's ``sim.faults`` as a schedule: what the simulated robot does differently, and from when.

Pure decisions over simulated time, no I/O: :class:`sim_plant.simulated_robot.SimulatedRobot` asks
at each modules tick which one-off faults are due (a module fault, a bus-off), at each capture how
the cameras' view is changed (and whether QTM starts a new measurement), and for each CAN frame
whether the wire loses it. A fault applies from the first tick or capture at or after its ``at_s``.
The kinds and what each takes are :class:`mamba_vocabulary.SimFaultKind`; docs/safety.md gives
each one's expected reaction.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mamba_core.config.scenario import SimFault
from mamba_vocabulary import SimFaultKind as K

RANDOM_LOSS = 0.2  # can_random: the fraction of frames lost
TIME_TOLERANCE_S = 1e-9  # a fault at a tick's or capture's time applies at it

Pose = tuple[float, float, float, float]


@dataclass(frozen=True)
class Capture:
    """One capture frame as the emulated QTM is to publish it."""

    t: float  # the frame's time stamp (s): the capture time, or a glitched one
    pose: Pose | None  # the head body as the cameras see it (None: lost)
    extra_latency_s: float = 0.0  # a latency spike
    new_measurement: bool = False  # QTM starts a new measurement before this frame


def loses_frames(faults: Sequence[SimFault]) -> bool:
    """Whether any of ``faults`` loses CAN frames (the modules' end of the bus must then be a lossy one)."""
    return any(f.kind in (K.CAN_BURST, K.CAN_RANDOM) for f in faults)


def _window(fault: SimFault) -> tuple[float, float]:
    return fault.at_s, fault.at_s + (fault.value or 0.0)


class FaultSchedule:
    """``faults`` in time order; ``seed``: the scenario's (random CAN loss draws from it)."""

    def __init__(self, faults: Sequence[SimFault], seed: int = 0) -> None:
        ordered = sorted(faults, key=lambda f: f.at_s)
        self._events = [f for f in ordered if f.kind.target == "module" or f.kind is K.BUS_OFF]
        self._mocap_events = [f for f in ordered if f.kind in (K.MOCAP_GLITCH, K.MOCAP_NEW_MEASUREMENT)]
        self._frozen_from = min((f.at_s for f in ordered if f.kind is K.MOCAP_FROZEN), default=math.inf)
        self._flipped_from = min((f.at_s for f in ordered if f.kind is K.MOCAP_YAW_FLIP), default=math.inf)
        self._dropouts = [_window(f) for f in ordered if f.kind is K.POSE_DROPOUT]
        self._stalls = [_window(f) for f in ordered if f.kind is K.LATENCY_SPIKE]
        self._bursts = [_window(f) for f in ordered if f.kind is K.CAN_BURST]
        self._random = [_window(f) for f in ordered if f.kind is K.CAN_RANDOM]
        self._rng = np.random.default_rng([seed, 1])
        self._frozen: Pose | None = None
        self._last: Pose | None = None
        self.kinds = frozenset(f.kind for f in ordered)

    def due(self, now: float) -> list[SimFault]:
        """The module faults and bus-offs whose time has come, each once."""
        k = 0
        while k < len(self._events) and self._events[k].at_s <= now + TIME_TOLERANCE_S:
            k += 1
        due, self._events = self._events[:k], self._events[k:]
        return due

    def capture(self, t: float, pose: Pose | None, streamed: bool = True) -> Capture:
        """The capture at ``t`` of the true head pose ``pose``, as the faulted cameras and QTM give it.
        ``streamed``: whether the daemon's stream carries this frame (a glitch waits for one that it does)."""
        reached = t + TIME_TOLERANCE_S
        if reached >= self._frozen_from:
            if self._frozen is None:
                self._frozen = self._last  # the pose of the last frame before the freeze, repeated
            pose = self._frozen
        if pose is not None and reached >= self._flipped_from:
            x, y, z, heading = pose
            pose = (x, y, z, heading + math.pi)
        if any(start <= reached < end for start, end in self._dropouts):
            pose = None
        extra = max((end - t for start, end in self._stalls if start <= reached < end), default=0.0)
        if reached < self._frozen_from:
            self._last = pose
        stamp, restart, waiting = t, False, []
        while self._mocap_events and self._mocap_events[0].at_s <= reached:
            fault = self._mocap_events.pop(0)
            if fault.kind is K.MOCAP_NEW_MEASUREMENT:
                restart = True
            elif pose is None or not streamed:  # a glitch waits for a frame the daemon gets, with the body in it
                waiting.append(fault)
            else:  # a glitch: this one frame off in x and in its time stamp
                assert fault.value is not None  # a mocap_glitch has one (SimFault's validator)
                stamp += fault.value
                x, y, z, heading = pose
                pose = (x + fault.value, y, z, heading)
        self._mocap_events[:0] = waiting
        return Capture(stamp, pose, extra, restart)

    def lose_frame(self, now: float) -> bool:
        """Whether the wire loses a CAN frame sent at ``now`` (either way)."""
        reached = now + TIME_TOLERANCE_S
        if any(start <= reached < end for start, end in self._bursts):
            return True
        return any(start <= reached < end for start, end in self._random) and bool(self._rng.random() < RANDOM_LOSS)
