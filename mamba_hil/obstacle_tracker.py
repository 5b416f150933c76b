"""Obstacles tracked as motion-capture bodies (issue 26): where each one is, how it moves, whether it is lost.

The mocap driver hands the daemon every frame's obstacle bodies (:class:`ObstacleFrame`, in the order of the
lab's ``qtm.obstacles.bodies``); the tracker keeps, per body, its last accepted fix and a velocity estimate,
and gives the guidance the mission's obstacles as they are now (:meth:`ObstacleTracker.states`): a tracked
one where it was last seen, moving at its estimate; the others (not bodies) on their scenario tracks.

What a fix must be to be accepted: finite (the driver already turns NaN and absurd positions into None), of
a mocap time later than the body's last accepted fix, and not farther from that fix than
``max_speed_m_s`` allows in the time between (a body that *teleports*: refused and counted, the body held
where it was). A body with no accepted fix for ``lost_after_s`` on the daemon's clock is *lost*: held at its
last known position (the scenario's ``center`` before its first fix), with no velocity, and flagged; once
lost, its next usable fix is accepted as a fresh start wherever it is (the body was moved while not
tracked, or a long-held teleport was real), and the body is found again.

The velocity is the least-squares slope of the accepted fixes of the last ``velocity_window_s`` (at least
two, spanning at least a fifth of the window), clamped to ``max_speed_m_s``; slower than
``still_below_m_s`` it is None, a body standing still, for which the guidance is exactly the paper's.
Bounded work: at most ``HISTORY`` fixes a body, a frame's bodies as many as the lab names (at most 16).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

from mamba_core.config import Obstacle
from mamba_core.config.lab import ObstacleBodiesSpec
from mamba_hil.obstacles import REPORT_AGAIN_S, ObstacleState, known_state
from mamba_vocabulary.samples import ObstacleFrame

HISTORY = 256  # accepted fixes kept a body (a 1 s window at QTM's highest stream rates)


@dataclass
class TrackerStats:
    fixes: int = 0  # accepted
    untracked: int = 0  # positions None in a frame (NaN from QTM)
    teleports: int = 0  # refused: faster than max_speed_m_s
    stale: int = 0  # refused: not later than the body's last accepted fix
    lost: int = 0  # times a body was lost


@dataclass
class _Body:
    index: int  # in the mission's obstacles
    position: tuple[float, float]
    t_fix: float | None = None  # mocap time of the last accepted fix
    seen_at: float | None = None  # daemon time of the last accepted fix (or of the first check without one)
    lost: bool = False
    refused_at: float = -math.inf  # daemon time of its last fix refused as a teleport
    history: deque[tuple[float, float, float]] = field(default_factory=lambda: deque(maxlen=HISTORY))


@dataclass(frozen=True)
class Change:
    """A body lost or found at daemon time ``t`` (for the run log's /faults)."""

    t: float
    name: str
    lost: bool
    position: tuple[float, float]


class ObstacleTracker:
    """The mission's obstacles, those with a ``body`` tracked from mocap frames, the others on their tracks."""

    def __init__(self, obstacles: Sequence[Obstacle], spec: ObstacleBodiesSpec) -> None:
        self.obstacles = tuple(obstacles)
        self.spec = spec
        index = {ob.body: k for k, ob in enumerate(self.obstacles) if ob.body is not None}
        # the driver's frames list the lab's bodies in the lab's order
        self._bodies = [_Body(index[b.name], self.obstacles[index[b.name]].center)
                        for b in spec.bodies if b.name in index]
        self._names = {k: name for name, k in index.items()}  # obstacle index -> its body
        self.stats = TrackerStats()
        self.changes: list[Change] = []  # lost / found, oldest first; the caller takes them
        self.teleported: list[tuple[float, str, float]] = []  # (daemon time, body, implied speed m/s) refused

    def rebind(self, obstacles: Sequence[Obstacle]) -> None:
        """A mission change's obstacle set (mamba_hil.mission_change): each body keeps its fixes and state,
        bound to the new set's obstacle of its name (the loader binds every lab body to one of them)."""
        self.obstacles = tuple(obstacles)
        index = {ob.body: k for k, ob in enumerate(self.obstacles) if ob.body is not None}
        missing = [self._names[b.index] for b in self._bodies if self._names[b.index] not in index]
        if missing:  # the frames list every lab body: none may go (bind_bodies refuses such a set)
            raise ValueError(f"the new obstacles leave out the bodies {missing}")
        for body in self._bodies:
            body.index = index[self._names[body.index]]
            if body.t_fix is None:
                body.position = self.obstacles[body.index].center
        self._names = {k: ob.body for k, ob in enumerate(self.obstacles) if ob.body is not None}

    @property
    def bodies(self) -> int:
        return len(self._bodies)

    def on_frame(self, frame: ObstacleFrame, now: float) -> None:
        """One mocap frame's obstacle bodies, received at daemon time ``now``."""
        if not math.isfinite(frame.t):
            return
        for body, fix in zip(self._bodies, frame.positions, strict=False):  # a frame with more positions: the rest ignored
            if fix is None or not (math.isfinite(fix[0]) and math.isfinite(fix[1])):
                self.stats.untracked += 1
                continue
            self._accept(body, (float(fix[0]), float(fix[1])), frame.t, now)

    def _accept(self, body: _Body, fix: tuple[float, float], t: float, now: float) -> None:
        name = self.obstacles[body.index].name
        if body.t_fix is not None and not body.lost:
            dt = t - body.t_fix
            if dt <= 0.0:
                self.stats.stale += 1
                return
            speed = math.hypot(fix[0] - body.position[0], fix[1] - body.position[1]) / dt
            if speed > self.spec.max_speed_m_s:
                self.stats.teleports += 1
                if now - body.refused_at > REPORT_AGAIN_S:  # once a burst: a body that keeps jumping is one line
                    self.teleported.append((now, name, speed))
                body.refused_at = now
                return
        if body.lost or body.t_fix is None:
            body.history.clear()
        if body.lost:
            body.lost = False
            self.changes.append(Change(now, name, False, fix))
        body.position, body.t_fix, body.seen_at = fix, t, now
        body.history.append((t, fix[0], fix[1]))
        self.stats.fixes += 1

    def check(self, now: float) -> None:
        """Mark the bodies not tracked for ``lost_after_s`` as lost (their changes queued)."""
        for body in self._bodies:
            if body.seen_at is None:
                body.seen_at = now
            elif not body.lost and now - body.seen_at > self.spec.lost_after_s:
                body.lost = True
                self.stats.lost += 1
                self.changes.append(Change(now, self.obstacles[body.index].name, True, body.position))

    def unseen(self) -> list[str]:
        """The bodies without a fix yet."""
        return [self.obstacles[b.index].name for b in self._bodies if b.t_fix is None]

    def lost(self) -> list[str]:
        return [self.obstacles[b.index].name for b in self._bodies if b.lost]

    def take_changes(self) -> tuple[list[Change], list[tuple[float, str, float]]]:
        """The losses and finds, and the first refused teleport of each burst of them, since the last call."""
        out, self.changes = self.changes, []
        refused, self.teleported = self.teleported, []
        return out, refused

    def _velocity(self, body: _Body) -> tuple[float, float] | None:
        if body.lost or len(body.history) < 2:
            return None
        t_last = body.history[-1][0]
        window = self.spec.velocity_window_s
        recent = [h for h in body.history if h[0] >= t_last - window]
        if len(recent) < 2 or recent[-1][0] - recent[0][0] < window / 5.0:
            return None
        n = len(recent)
        mt = sum(h[0] for h in recent) / n
        mx = sum(h[1] for h in recent) / n
        my = sum(h[2] for h in recent) / n
        stt = sum((h[0] - mt) ** 2 for h in recent)
        if not stt > 0.0:
            return None
        vx = sum((h[0] - mt) * (h[1] - mx) for h in recent) / stt
        vy = sum((h[0] - mt) * (h[2] - my) for h in recent) / stt
        speed = math.hypot(vx, vy)
        if not math.isfinite(speed) or speed < self.spec.still_below_m_s:
            return None
        if speed > self.spec.max_speed_m_s:
            vx, vy = vx * self.spec.max_speed_m_s / speed, vy * self.spec.max_speed_m_s / speed
        return vx, vy

    def states(self, now: float) -> tuple[ObstacleState, ...]:
        """The mission's obstacles at daemon time ``now``, in its order: a body where it was last seen (moving at
        its estimate, or held and flagged if lost); an obstacle that is no body on its scenario track."""
        self.check(now)
        out = [known_state(ob, now) for ob in self.obstacles]
        for body in self._bodies:
            ob = self.obstacles[body.index]
            out[body.index] = ObstacleState(ob.name, body.position, self._velocity(body), ob.r_s, ob.r_m,
                                            lost=body.lost)
        return tuple(out)
