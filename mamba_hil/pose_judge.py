"""Is a mocap pose one the robot can have made? The daemon's judgement of each sample, on its own
receive clock as well as on the mocap's, against what the robot can do (robot file ``motion``).

A pose is judged against the last one accepted (the baseline):

* its clock: the mocap time since the baseline must match the daemon's own receive time since then
  within ``CLOCK_TOLERANCE_S``, and the frame number must grow. A frame stamped 1000 s ahead, or one
  that comes 1.5 s "later" after 0.1 s, is refused and leaves the baseline as it was, so it never
  poisons the frames after it;
* its motion, over the stricter of the two clocks: the head's speed and yaw rate within the robot's
  bounds, and the position within an innovation gate around the constant-velocity prediction from the
  accepted poses (its radius grows with the robot's largest acceleration over the time predicted).

A new mocap measurement (QTM's New, a capture start) restarts frame numbers and timestamps: poses on
a clock that is not the baseline's become candidates, and ``REBASELINE_POSES`` consecutive ones that
agree among themselves (on both clocks) and that the robot could have reached from the baseline in the
receive time re-baseline the judge on the new clock. Every bound has a floor for the mocap's noise.

:class:`FrozenWatch` tells a frozen stream (the last pose repeated with new frame numbers) from a
swimming robot, whose head always sways.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from mamba_core.config.robot import Motion
from mamba_vocabulary.angles import wrap
from mamba_vocabulary.samples import PoseSample

CLOCK_TOLERANCE_S = 0.25  # mocap time vs receive time between two poses: network jitter, a late frame
POSITION_FLOOR_M = 0.05  # added to every position bound: marker noise, a reconstruction's jitter
HEADING_FLOOR_RAD = math.radians(5.0)  # the same for the heading
REBASELINE_POSES = 3  # consistent poses on a new mocap clock that make it the baseline
FROZEN_WINDOW_S = 1.0  # a swimming robot's head moves more than the spans below within this
FROZEN_SPAN_M = 0.01  # (the lab gait: >= 9 cm and >= 1.7 deg in any second of the fig7 run)
FROZEN_SPAN_RAD = math.radians(0.5)


@dataclass(frozen=True)
class Verdict:
    accepted: bool
    reason: str | None = None  # why it was refused
    implausible: bool = False  # refused for its clock or motion (not for being invalid)
    rebaselined: bool = False  # accepted as the first pose on a new mocap clock


@dataclass(frozen=True)
class _Seen:
    sample: PoseSample
    rx: float  # the daemon's receive time


class PoseJudge:
    def __init__(self, motion: Motion) -> None:
        self.max_speed = motion.max_speed_m_s
        self.max_yaw_rate = motion.max_yaw_rate_rad_s
        self.max_acceleration = motion.max_acceleration_m_s2
        self.reset()

    def reset(self) -> None:
        """Forget the baseline: the next valid pose is accepted as it is (the robot is not driven)."""
        self._last: _Seen | None = None
        self._velocity: tuple[float, float, float] | None = None  # vx, vy (m/s) and the interval it spans (s)
        self._candidates: list[_Seen] = []

    def judge(self, sample: PoseSample, now: float) -> Verdict:
        """Accept (and make the baseline) or refuse ``sample``, received at ``now``."""
        if not sample.valid:
            return Verdict(False, "invalid")
        if not sample.is_finite():
            return Verdict(False, "non-finite")
        seen, last = _Seen(sample, now), self._last
        if last is None:
            self._accept(seen)
            return Verdict(True)
        clock = _clock_problem(last, seen)
        if clock is None:
            problem = self._motion_problem(last, seen, min(sample.t - last.sample.t, now - last.rx + CLOCK_TOLERANCE_S))
            if problem is None:
                self._accept(seen)
                return Verdict(True)
            return Verdict(False, problem, implausible=True)
        # Not on the baseline's clock: a glitch, or the first poses of a new measurement.
        chain = self._candidates
        if chain and _clock_problem(chain[-1], seen) is not None:
            chain.clear()
        if self._reachable(last, seen) is None:
            chain.append(seen)
            if len(chain) >= REBASELINE_POSES:
                self._last, self._velocity, self._candidates = seen, None, []
                return Verdict(True, rebaselined=True)
        else:
            chain.clear()
        return Verdict(False, clock, implausible=True)

    def _accept(self, seen: _Seen) -> None:
        last = self._last
        if last is not None:
            dt = seen.sample.t - last.sample.t
            self._velocity = ((seen.sample.x - last.sample.x) / dt, (seen.sample.y - last.sample.y) / dt, dt)
        self._last = seen
        self._candidates = []

    def _motion_problem(self, last: _Seen, seen: _Seen, dt: float) -> str | None:
        """Speed, yaw rate and innovation over ``dt`` (the stricter clock's time since the baseline)."""
        a, b = last.sample, seen.sample
        jump = math.hypot(b.x - a.x, b.y - a.y)
        if jump > self.max_speed * dt + POSITION_FLOOR_M:
            return f"jump of {jump:.2f} m in {dt:.2f} s"
        turn = abs(wrap(b.heading - a.heading))
        if turn > self.max_yaw_rate * dt + HEADING_FLOOR_RAD:
            return f"heading turned {math.degrees(turn):.0f} deg in {dt:.2f} s"
        if self._velocity is not None:
            vx, vy, span = self._velocity
            innovation = math.hypot(b.x - (a.x + vx * dt), b.y - (a.y + vy * dt))
            gate = POSITION_FLOOR_M + self.max_acceleration * dt * (dt + span / 2)  # the velocity is span/2 old
            if innovation > gate:
                return f"{innovation:.2f} m off the predicted position (gate {gate:.2f} m)"
        return None

    def _reachable(self, last: _Seen, seen: _Seen) -> str | None:
        """Whether the robot can have gone from the baseline to ``seen`` in the receive time between them."""
        return self._motion_problem(last, seen, max(0.0, seen.rx - last.rx))


def _clock_problem(last: _Seen, seen: _Seen) -> str | None:
    """Why ``seen`` is not on the clock of ``last`` (None: it is)."""
    a, b = last.sample, seen.sample
    if b.frame <= a.frame or b.t <= a.t:
        return f"frame {b.frame} at {b.t:.3f} s out of order after frame {a.frame} at {a.t:.3f} s"
    mocap, received = b.t - a.t, seen.rx - last.rx
    if abs(mocap - received) > CLOCK_TOLERANCE_S:
        return f"mocap time advanced {mocap:.3f} s in {received:.3f} s received"
    return None


class FrozenWatch:
    """Whether the accepted poses have stood still for ``FROZEN_WINDOW_S`` while the robot swims."""

    def __init__(self) -> None:
        self._window: deque[tuple[float, float, float, float]] = deque()  # rx, x, y, unwrapped heading

    def reset(self) -> None:
        self._window.clear()

    def add(self, sample: PoseSample, now: float) -> bool:
        """An accepted pose while the gait runs at full amplitude; True when the stream is frozen."""
        window = self._window
        heading = sample.heading
        if window:
            heading = window[-1][3] + wrap(heading - window[-1][3])
        window.append((now, sample.x, sample.y, heading))
        while len(window) > 1 and now - window[1][0] >= FROZEN_WINDOW_S:  # the shortest window that spans it
            window.popleft()
        if now - window[0][0] < FROZEN_WINDOW_S:
            return False
        xs, ys, hs = ([p[i] for p in window] for i in (1, 2, 3))
        return (math.hypot(max(xs) - min(xs), max(ys) - min(ys)) < FROZEN_SPAN_M
                and max(hs) - min(hs) < FROZEN_SPAN_RAD)
