"""The run as Foxglove draws it: messages of Foxglove's well-known schemas (foxglove-sdk), derived from
the run's own channels (:mod:`mamba_hil.run_log.log_channels`).

One :class:`FoxgloveView` per run turns each logged message into zero or more Foxglove messages; the
recorder writes them into the MCAP beside the project's channels and the live view streams them. The
frames: ``world`` (the mocap world, z up), ``head_marker`` (the mocap body), ``cm_estimate`` (the
daemon's CM estimate, x along the head heading) and, in simulation, ``cm_true`` (the plant's CM).
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np
from foxglove.messages import (
    Color,
    CubePrimitive,
    CylinderPrimitive,
    FrameTransform,
    LinePrimitive,
    LinePrimitiveLineType,
    Log,
    LogLevel,
    Point3,
    Pose,
    PoseInFrame,
    Quaternion,
    SceneEntity,
    SceneEntityDeletion,
    SceneEntityDeletionType,
    SceneUpdate,
    TextPrimitive,
    Timestamp,
    Vector3,
)

from mamba_core.body_geometry import links_from_head
from mamba_hil.run_log import log_channels as ch
from mamba_hil.run_log import run_events
from mamba_hil.timebase import epoch_ns

TF = "/tf"  # FrameTransform: world -> head_marker, cm_estimate, cm_true
SCENE = "/scene"  # SceneUpdate: path, obstacles, links, mode text
HEAD_POSE = "/head_pose"  # PoseInFrame: every received valid pose
LOG = "/log"  # Log: state changes, mode switches, faults, stop reason

# topic -> the foxglove-sdk message type of its schema
SCHEMAS: dict[str, type[FrameTransform | SceneUpdate | PoseInFrame | Log]] = {
    TF: FrameTransform, SCENE: SceneUpdate, HEAD_POSE: PoseInFrame, LOG: Log}

WORLD, HEAD, CM_ESTIMATE, CM_TRUE = "world", "head_marker", "cm_estimate", "cm_true"

LINK_WIDTH_M = 0.12  # drawn cross-section of a link
OBSTACLE_HEIGHT_M = 0.4
SCENE_PERIOD_S = 0.1  # the links are redrawn at most this often (control time): 10 Hz
STATIC_PERIOD_S = 1.0  # the path, obstacles and mode text are re-sent this often, so a seek finds them
TRAIL_PERIOD_S = 1.0  # a moving obstacle's drawn track gets a point this often (control time)
MAX_TRAIL = 600  # points of one obstacle's drawn track (the last 10 min at TRAIL_PERIOD_S)

_PATH_COLOR = Color(r=1.0, g=1.0, b=1.0, a=1.0)
_R_S_COLOR = Color(r=0.9, g=0.2, b=0.2, a=0.7)
_R_M_COLOR = Color(r=1.0, g=0.6, b=0.1, a=0.15)
_TRACK_COLOR = Color(r=0.9, g=0.2, b=0.2, a=0.5)
_ESTIMATE_COLOR = Color(r=0.2, g=0.5, b=1.0, a=0.9)
_TRUE_COLOR = Color(r=0.2, g=0.9, b=0.3, a=0.5)
_TEXT_COLOR = Color(r=1.0, g=1.0, b=1.0, a=1.0)

_LOG_LEVEL = {logging.DEBUG: LogLevel.Debug, logging.INFO: LogLevel.Info, logging.WARNING: LogLevel.Warning,
              logging.ERROR: LogLevel.Error, logging.CRITICAL: LogLevel.Fatal}

Derived = list[tuple[str, Any]]  # (topic, foxglove-sdk message)


def _yaw(angle: float) -> Quaternion:
    return Quaternion(x=0.0, y=0.0, z=math.sin(0.5 * angle), w=math.cos(0.5 * angle))


def _pose(x: float, y: float, z: float = 0.0, yaw: float = 0.0) -> Pose:
    return Pose(position=Vector3(x=x, y=y, z=z), orientation=_yaw(yaw))


def links_from_cm(cm_xy: tuple[float, float], heading: float, joint_angles: np.ndarray, link_length: float):
    """The link poses of a snake whose CM and head heading are known (the drawn links)."""
    links = links_from_head(np.zeros(2), heading, joint_angles, link_length)
    return links_from_head(np.asarray(cm_xy) - links.cm, heading, joint_angles, link_length)


class FoxgloveView:
    """Derives the Foxglove messages of one run; ``start_epoch_ns`` is the run's t = 0."""

    def __init__(self, start_epoch_ns: int) -> None:
        self.start_epoch_ns = start_epoch_ns
        self._mission: dict[str, Any] | None = None
        self._mode_text = run_events.mode_text(1, None)
        self._next_links = {CM_ESTIMATE: -math.inf, CM_TRUE: -math.inf}
        self._next_static = -math.inf
        # Obstacles as /obstacles had them last (they move, are tracked or sensed: issue 26): name -> (x, y, r_s, r_m),
        # where each has been (its drawn track) and when that last got a point; none for a static run.
        self._now: dict[str, tuple[float, float, float, float]] = {}
        self._trails: dict[str, list[tuple[float, float]]] = {}
        self._trail_t: dict[str, float] = {}
        self._next_obstacles = -math.inf

    def _stamp(self, t: float) -> Timestamp:
        sec, nsec = divmod(epoch_ns(self.start_epoch_ns, t), 1_000_000_000)
        return Timestamp(sec=sec, nsec=nsec)

    def derive(self, channel: str, message: dict[str, Any], t: float) -> Derived:
        """The Foxglove messages for one message of ``channel`` logged at control time ``t``."""
        out: Derived = []
        if channel == ch.MISSION:
            if self._mission is not None and "change" in message:  # changed at run time: redrawn at once
                kept = {ob["name"] for ob in message["obstacles"]}
                gone = [ob["name"] for ob in self._mission["obstacles"] if ob["name"] not in kept]
                for name in gone:
                    self._forget(name)
                if gone:
                    out.append((SCENE, self._deletions(gone, t)))
                self._next_static = -math.inf
            self._mission = message
        elif channel == ch.OBSTACLES:
            out += self._obstacles_now(message, t)
        elif channel == ch.POSE:
            if message["valid"] and message["x"] is not None:
                stamp = self._stamp(t)
                x, y, z, heading = message["x"], message["y"], message["z"] or 0.0, message["heading"]
                out.append((HEAD_POSE, PoseInFrame(timestamp=stamp, frame_id=WORLD, pose=_pose(x, y, z, heading))))
                out.append((TF, FrameTransform(timestamp=stamp, parent_frame_id=WORLD, child_frame_id=HEAD,
                                               translation=Vector3(x=x, y=y, z=z), rotation=_yaw(heading))))
        elif channel == ch.CM:
            out.append(self._transform(CM_ESTIMATE, message["x"], message["y"], message["heading"], t))
            out += self._links(CM_ESTIMATE, message, (message["x"], message["y"]), t)
        elif channel == ch.TRUTH:
            out.append(self._transform(CM_TRUE, message["cm_x"], message["cm_y"], message["heading"], t))
            out += self._links(CM_TRUE, message, (message["cm_x"], message["cm_y"]), t)
        elif channel == ch.GUIDANCE:
            text = run_events.mode_text(message["mode"], message["obstacle"])
            if text != self._mode_text:
                self._mode_text = text
                out.append((SCENE, SceneUpdate(entities=[self._text_entity(t)])))
        event = run_events.event(channel, message)
        if event is not None:
            out.append((LOG, Log(timestamp=self._stamp(t), level=_LOG_LEVEL.get(event.level, LogLevel.Info),
                                 message=event.text, name="mamba-hil", file="", line=0)))
        if self._mission is not None and t >= self._next_static:
            self._next_static = t + STATIC_PERIOD_S
            out.append((SCENE, self._static_scene(self._mission, t)))
        return out

    def _forget(self, name: str) -> None:
        self._now.pop(name, None)
        self._trails.pop(name, None)
        self._trail_t.pop(name, None)

    def _deletions(self, names: list[str], t: float) -> SceneUpdate:
        return SceneUpdate(deletions=[SceneEntityDeletion(timestamp=self._stamp(t), type=SceneEntityDeletionType.MatchingId,
                                                          id=f"obstacle/{name}") for name in names])

    def _obstacles_now(self, message: dict[str, Any], t: float) -> Derived:
        """Each obstacle where the guidance had it at ``t``, with the track it has come along; one that is no
        longer there (a sensed obstacle dropped) deleted."""
        radii = {ob["name"]: (ob["r_s"], ob["r_m"]) for ob in (self._mission or {}).get("obstacles", [])}
        names = message["name"]
        r_s_list, r_m_list = message.get("r_s"), message.get("r_m")
        for k, name in enumerate(names):
            r_s, r_m = ((r_s_list[k], r_m_list[k]) if r_s_list is not None and r_m_list is not None
                        else radii.get(name, (0.0, 0.0)))
            x, y = message["x"][k], message["y"][k]
            self._now[name] = (x, y, r_s, r_m)
            if t >= self._trail_t.get(name, -math.inf) + TRAIL_PERIOD_S:
                self._trail_t[name] = t
                trail = self._trails.setdefault(name, [])
                trail.append((x, y))
                del trail[:-MAX_TRAIL]
        gone = [name for name in self._now if name not in names]
        for name in gone:
            self._forget(name)
        out: Derived = [(SCENE, self._deletions(gone, t))] if gone else []
        if t >= self._next_obstacles:
            self._next_obstacles = t + SCENE_PERIOD_S
            stamp = self._stamp(t)
            out.append((SCENE, SceneUpdate(entities=[self._obstacle_entity(name, *self._now[name], stamp)
                                                     for name in self._now])))
        return out

    def _obstacle_entity(self, name: str, x: float, y: float, r_s: float, r_m: float, stamp: Timestamp) -> SceneEntity:
        cylinders = [
            CylinderPrimitive(pose=_pose(x, y), size=Vector3(x=2 * r_s, y=2 * r_s, z=OBSTACLE_HEIGHT_M),
                              bottom_scale=1.0, top_scale=1.0, color=_R_S_COLOR),
            CylinderPrimitive(pose=_pose(x, y), size=Vector3(x=2 * r_m, y=2 * r_m, z=0.5 * OBSTACLE_HEIGHT_M),
                              bottom_scale=1.0, top_scale=1.0, color=_R_M_COLOR),
        ]
        label = TextPrimitive(pose=_pose(x, y, OBSTACLE_HEIGHT_M), billboard=True, font_size=12.0,
                              scale_invariant=True, color=_TEXT_COLOR, text=name)
        trail = self._trails.get(name, [])
        lines = [LinePrimitive(type=LinePrimitiveLineType.LineStrip, pose=_pose(0.0, 0.0), thickness=0.02,
                               scale_invariant=False, points=[Point3(x=px, y=py, z=0.0) for px, py in [*trail, (x, y)]],
                               color=_TRACK_COLOR)] if trail else []
        return SceneEntity(timestamp=stamp, frame_id=WORLD, id=f"obstacle/{name}", cylinders=cylinders, texts=[label],
                           lines=lines)

    def _transform(self, child: str, x: float, y: float, heading: float, t: float) -> tuple[str, FrameTransform]:
        return TF, FrameTransform(timestamp=self._stamp(t), parent_frame_id=WORLD, child_frame_id=child,
                                  translation=Vector3(x=x, y=y, z=0.0), rotation=_yaw(heading))

    def _links(self, which: str, message: dict[str, Any], cm: tuple[float, float], t: float) -> Derived:
        angles = message.get("joint_angles")
        if self._mission is None or angles is None or t < self._next_links[which]:
            return []
        self._next_links[which] = t + SCENE_PERIOD_S
        length = self._mission["link_length_m"]
        links = links_from_cm(cm, message["heading"], np.asarray(angles, dtype=float), length)
        color = _ESTIMATE_COLOR if which == CM_ESTIMATE else _TRUE_COLOR
        cubes = [CubePrimitive(pose=_pose(float(c[0]), float(c[1]), 0.0, float(a)),
                               size=Vector3(x=length, y=LINK_WIDTH_M, z=LINK_WIDTH_M), color=color)
                 for c, a in zip(links.centers, links.angles, strict=True)]
        entity = SceneEntity(timestamp=self._stamp(t), frame_id=WORLD, id=f"links/{which}", cubes=cubes)
        return [(SCENE, SceneUpdate(entities=[entity]))]

    def _text_entity(self, t: float) -> SceneEntity:
        text = TextPrimitive(pose=_pose(0.0, 0.0, 0.6), billboard=True, font_size=14.0, scale_invariant=True,
                             color=_TEXT_COLOR, text=self._mode_text)
        return SceneEntity(timestamp=self._stamp(t), frame_id=CM_ESTIMATE, id="mode", texts=[text])

    def _static_scene(self, mission: dict[str, Any], t: float) -> SceneUpdate:
        stamp = self._stamp(t)
        path = LinePrimitive(type=LinePrimitiveLineType.LineStrip, pose=_pose(0.0, 0.0), thickness=0.03,
                             scale_invariant=False, points=[Point3(x=x, y=y, z=0.0) for x, y in mission["waypoints"]],
                             color=_PATH_COLOR)
        entities = [SceneEntity(timestamp=stamp, frame_id=WORLD, id="path", lines=[path])]
        drawn = set()
        for ob in mission["obstacles"]:  # where /obstacles had it last (one that moves), else where /mission has it
            (x, y), r_s, r_m = ob["center"], ob["r_s"], ob["r_m"]
            if ob["name"] in self._now:
                x, y, r_s, r_m = self._now[ob["name"]]
            drawn.add(ob["name"])
            entities.append(self._obstacle_entity(ob["name"], x, y, r_s, r_m, stamp))
        entities += [self._obstacle_entity(name, *where, stamp) for name, where in self._now.items() if name not in drawn]
        entities.append(self._text_entity(t))
        return SceneUpdate(entities=entities)
