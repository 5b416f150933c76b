"""How a scenario obstacle moves: its track, a pure function of time.

A scenario obstacle with ``motion`` (``mamba_core.config.scenario.MotionSpec``) starts at its ``center`` at
t = 0, the start of the simulated world (the plant's clock in lockstep and ``mamba-hil dynamic``, the
preview's in ``mamba-hil kinematic``), and then either keeps a constant velocity or goes through timed
waypoints in straight legs at constant speed, standing still after the last one. The kinematic and
dynamic runners move their obstacles with it, the emulated QTM serves them as bodies from it, and the run
summaries judge the clearance against it (the true position of each obstacle at each moment).

It lives with the configuration, being the resolved form of a config field, so that the simulator (which
imports the configuration, never the daemon's logic) serves the same track the preview moves.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass, field


@dataclass(frozen=True)
class ObstacleTrack:
    """Knots ``(t, x, y)`` (t strictly increasing from 0) joined by straight legs; after the last knot the
    obstacle moves on at ``final_velocity`` (zero for a track of waypoints: it stops there)."""

    knots: tuple[tuple[float, float, float], ...]
    final_velocity: tuple[float, float] = (0.0, 0.0)
    _times: tuple[float, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not self.knots or self.knots[0][0] != 0.0:
            raise ValueError("a track starts with a knot at t = 0")
        if any(b[0] <= a[0] for a, b in zip(self.knots, self.knots[1:], strict=False)):
            raise ValueError("the knots' times must increase")
        object.__setattr__(self, "_times", tuple(k[0] for k in self.knots))

    @classmethod
    def constant(cls, center: Sequence[float], velocity: Sequence[float]) -> "ObstacleTrack":
        return cls(((0.0, float(center[0]), float(center[1])),), (float(velocity[0]), float(velocity[1])))

    @classmethod
    def through(cls, center: Sequence[float], waypoints: Sequence[tuple[float, Sequence[float]]]) -> "ObstacleTrack":
        """From ``center`` at t = 0 through ``(at_s, (x, y))`` waypoints, still after the last."""
        knots = [(0.0, float(center[0]), float(center[1]))]
        knots += [(float(t), float(p[0]), float(p[1])) for t, p in waypoints]
        return cls(tuple(knots))

    def _leg(self, t: float) -> int:
        """The index of the knot that starts the leg at ``t`` (the last knot beyond it)."""
        return max(0, bisect.bisect_right(self._times, t) - 1)

    def position(self, t: float) -> tuple[float, float]:
        """Where the obstacle's centre is at ``t`` (before t = 0: at its first knot)."""
        t = max(0.0, t)
        k = self._leg(t)
        t0, x0, y0 = self.knots[k]
        vx, vy = self._velocity_of_leg(k)
        return x0 + vx * (t - t0), y0 + vy * (t - t0)

    def velocity(self, t: float) -> tuple[float, float]:
        """The obstacle's velocity at ``t`` (m/s; that of the leg that starts at or before ``t``)."""
        return self._velocity_of_leg(self._leg(max(0.0, t)))

    def _velocity_of_leg(self, k: int) -> tuple[float, float]:
        if k + 1 >= len(self.knots):
            return self.final_velocity
        (t0, x0, y0), (t1, x1, y1) = self.knots[k], self.knots[k + 1]
        return (x1 - x0) / (t1 - t0), (y1 - y0) / (t1 - t0)

    @property
    def max_speed(self) -> float:
        """The fastest the obstacle moves on its track, m/s."""
        return max(math.hypot(*self._velocity_of_leg(k)) for k in range(len(self.knots)))
