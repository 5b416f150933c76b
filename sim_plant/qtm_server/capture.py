"""The capture model: what QTM's cameras make of the plant's head pose, frame by frame.

Frames are numbered and stamped per measurement (a new one starts at frame 1, timestamp 0), measured
with the scenario's noise and held for its latency; they leave in capture order.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from functools import partial
from typing import Any, cast

import numpy as np

from mamba_core.config.lab import QtmSpec, QtmTransform
from mamba_core.config.scenario import MocapSim
from sim_plant import qtm_codec as codec
from sim_plant.mocap_noise import MocapNoise, WorldPose
from sim_plant.qtm_codec import BodyPose, Component, FrameContent
from sim_plant.qtm_measurement import Measurement

LOG = logging.getLogger(__package__)  # the emulator's one logger, sim_plant.qtm_server

ObstacleTrack = Callable[[float], tuple[float, float] | None]  # world x, y (m) at simulated time t; None: not tracked


def qtm_from_world(
    pose: tuple[float, float, float, float], transform: QtmTransform
) -> tuple[np.ndarray, float]:
    """A world pose (x, y, z m, heading rad) in QTM's frame: position in mm, heading in rad.

    Inverse of the lab transform p_world = Rz(yaw) p_qtm + translation.
    """
    x, y, z, heading = pose
    yaw = math.radians(transform.yaw_deg)
    tx, ty, tz = transform.translation_m
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy = x - tx, y - ty
    position_m = np.array([c * dx + s * dy, -s * dx + c * dy, z - tz])
    return position_m * 1000.0, heading - yaw


def _checked_pose(pose: object) -> tuple[float, float, float, float] | None:
    """The pose as four finite floats; anything else from the plant is a lost body."""
    if pose is None:
        return None
    try:  # anything: not iterable, or not four numbers, is a TypeError or a ValueError
        x, y, z, heading = (float(v) for v in cast(Iterable[Any], pose))
    except (TypeError, ValueError):
        x = y = z = heading = math.nan
    if not all(math.isfinite(v) for v in (x, y, z, heading)):
        LOG.warning("QTM emulator: unusable head pose %r, sent as a lost body", pose)
        return None
    return x, y, z, heading


def _yaw_matrix(angle: float) -> np.ndarray:
    """The rotation by ``angle`` (rad) about z: the body of a planar robot (a hundred a second, where
    scipy's Rotation costs ten times as much)."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array(((c, -s, 0.0), (s, c, 0.0), (0.0, 0.0, 1.0)))


@dataclass
class Frame:
    """One capture frame: the measured pose, turned into QTM's components only when a packet of it is
    built (most frames of a 100 Hz capture streamed at 10 Hz are never sent)."""

    number: int
    timestamp_us: int
    seen: WorldPose | None  # the head body's measured world pose (None: not tracked)
    due_t: float
    to_content: Callable[[WorldPose | None], FrameContent]
    encoded: dict[tuple[Component, ...], bytes] = field(default_factory=dict)
    _content: FrameContent | None = None

    def packet(self, components: tuple[Component, ...]) -> bytes:
        if components not in self.encoded:
            if self._content is None:
                self._content = self.to_content(self.seen)
            parts = [codec.frame_component(kind, self._content) for kind in components]
            self.encoded[components] = codec.data(self.timestamp_us, self.number, parts)
        return self.encoded[components]


class Capture:
    """The frames of the current measurement; ``latest`` is the last one that left (None: none yet).

    Bodies as :class:`~sim_plant.qtm_server.QtmServer` lists them: ``other_bodies`` (never tracked),
    the head body, then the obstacle bodies, level on the floor and without noise.
    """

    def __init__(self, qtm_spec: QtmSpec, mocap_sim: MocapSim, seed: int, measurement: Measurement, *,
                 other_bodies: Sequence[str], obstacle_bodies: Sequence[tuple[str, ObstacleTrack]]) -> None:
        self._spec = qtm_spec
        self._sim = mocap_sim
        self._noise = MocapNoise(mocap_sim, seed)
        self._measurement = measurement
        self.body_names = (*other_bodies, qtm_spec.body, *(name for name, _ in obstacle_bodies))
        self._obstacle_tracks = tuple(where for _, where in obstacle_bodies)
        self._head_index = len(other_bodies)
        self.markers_mm = tuple((1000.0 * x, 1000.0 * y, 1000.0 * z) for x, y, z in mocap_sim.markers_m)
        self.frame_number = 0
        self._time_origin = 0.0  # simulated time of the current measurement's timestamp 0
        self.renumber = False  # a new measurement began: the next frame is its first
        self._pending: deque[Frame] = deque()
        self.latest: Frame | None = None

    def restart(self) -> None:
        """A new measurement: nothing captured before it leaves after it."""
        self.renumber, self.latest = True, None
        self._pending.clear()

    def capture(self, t: float, pose: tuple[float, float, float, float] | None, extra_latency_s: float) -> list[Frame]:
        """One capture frame at simulated time t (s); the frames due by t, oldest first (see QtmServer.publish)."""
        if not math.isfinite(t):
            LOG.warning("QTM emulator: ignoring a capture frame at non-finite time %r", t)
            return []
        if self.renumber:
            self.renumber, self.frame_number, self._time_origin = False, 0, t
        self.frame_number += 1
        seen = self._noise.observe(_checked_pose(pose))
        self._measurement.record(self.frame_number, seen)
        due = t + self._sim.latency_s + max(0.0, extra_latency_s)
        if self._pending:
            due = max(due, self._pending[-1].due_t)
        timestamp_us = round((t - self._time_origin) * 1e6)
        content = self._content
        if self._obstacle_tracks:
            content = partial(self._content, obstacles=self._obstacles_at(t))
        self._pending.append(Frame(self.frame_number, timestamp_us, seen, due, content))
        released = []
        while self._pending and self._pending[0].due_t <= t + 1e-9:
            self.latest = self._pending.popleft()
            released.append(self.latest)
        return released

    def _obstacles_at(self, t: float) -> tuple[BodyPose | None, ...]:
        """The obstacle bodies at simulated time ``t``, in QTM's frame (None: not tracked)."""
        out: list[BodyPose | None] = []
        for where in self._obstacle_tracks:
            xy = where(t)
            if xy is None or not all(math.isfinite(v) for v in xy):
                out.append(None)
                continue
            position_mm, _ = qtm_from_world((float(xy[0]), float(xy[1]), 0.0, 0.0), self._spec.world_from_qtm)
            out.append(BodyPose((float(position_mm[0]), float(position_mm[1]), float(position_mm[2])), np.eye(3)))
        return tuple(out)

    def _content(self, seen: WorldPose | None, obstacles: tuple[BodyPose | None, ...] = ()) -> FrameContent:
        """What the cameras report of a measured pose: QTM's frame and units, the 6D body and its markers."""
        others: list[BodyPose | None] = [None] * self._head_index
        if seen is None:
            return FrameContent([*others, None, *obstacles], [None] * len(self.markers_mm))
        position_mm, heading = qtm_from_world(seen, self._spec.world_from_qtm)
        residual_mm = self._noise.residual_m * 1000.0
        head = BodyPose((float(position_mm[0]), float(position_mm[1]), float(position_mm[2])),
                        _yaw_matrix(heading), residual_mm=residual_mm)
        return FrameContent([*others, head, *obstacles], list(head.markers_mm(self.markers_mm)),
                            residual_mm)
