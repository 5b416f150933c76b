"""One guidance-and-heading-control update per pose: the chain every run mode shares.

CM and heading -> path segment and look-ahead point -> Algorithm 1 and the guidance law -> the current's
correction (integral LOS, observer; docs/guidance.md) -> switch smoothing (7) -> PD heading control (8) ->
phi_0, with the reference model giving the derivative of theta_ref. Time comes in with each sample (the
mocap stamp). Only a change of mode or of the avoided obstacle is a switch of (7); a new path segment is
not (the look-ahead reference is continuous along the path).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mamba_core.config import Mission, Obstacle
from mamba_core.config.scenario import GuidanceSpec, HeadingSpec
from mamba_hil.angles import unwrap_near
from mamba_hil.current import CurrentObserver, IntegralLOS, crab_angle
from mamba_hil.guidance import (
    OBSTACLE_AVOIDANCE,
    PATH_FOLLOWING,
    CircleObstacle,
    decide,
    heading_of,
    look_ahead_velocity,
)
from mamba_hil.heading_control import HeadingRateEstimator, heading_offset
from mamba_hil.obstacles import ObstacleState
from mamba_hil.path import PolylinePath, Segment
from mamba_hil.reference_model import ReferenceModel
from mamba_hil.smoothing import SwitchSmoother
from mamba_vocabulary import MovingObstacleMethod
from mamba_vocabulary.angles import wrap


@dataclass(frozen=True)
class ControlStep:
    """Everything one update decided, for the loop, the log and the summary (SI, radians)."""

    t: float
    mode: int
    obstacle: int | None
    segment: int
    cross_track: float
    theta_ref_raw: float  # active mode's heading reference, world frame, wrapped (current correction included)
    theta_ref_smoothed: float  # after (7), unwrapped
    theta_ref_filtered: float  # reference-model output, unwrapped
    theta_ref_rate: float
    heading: float
    heading_rate: float
    heading_error: float
    phi0: float
    switched: bool
    finished: bool  # the end of the path has been passed
    current_estimate: tuple[float, float] = (0.0, 0.0)  # observer's current, world frame, m/s
    ilos_offset: float = 0.0  # sigma * y_int of the integral LOS, m
    crab: float = 0.0  # heading reference minus the paper's reference of the mode (the current's correction), rad
    obstacle_r_m: float | None = None  # the mode-change radius in use for the avoided obstacle (a moving one's grows), m


class GuidanceController:
    def __init__(
        self,
        path: PolylinePath,
        obstacles: Sequence[Obstacle],
        guidance: GuidanceSpec,
        heading: HeadingSpec,
        gait_period_s: float = 4.0,
        speed_m_s: float | None = None,
    ) -> None:
        """``speed_m_s`` overrides ``guidance.current.speed_m_s`` (the kinematic vehicle knows its speed):
        the observer's still-water speed and the speed with which a moving obstacle's relative motion is judged."""
        self.path = path
        self.obstacles = tuple(obstacles)
        self.guidance = guidance
        self.heading_spec = heading
        self.smoother = SwitchSmoother(guidance.smoothing, guidance.smoothing_form)
        self.reference = ReferenceModel(heading.omega, heading.zeta)
        self.rate_estimator = HeadingRateEstimator(heading.derivative_filter_s)
        self.segment = 0
        self._in_frame: tuple[int, list[CircleObstacle]] | None = None  # (segment, the obstacles in its frame)
        self._key: tuple[int, int | None] | None = None
        self._latched: tuple[int, int] | None = None  # (obstacle, nu) of the Mode-2 episode under way
        self._latched_name: str | None = None  # its name, when the obstacles come as states
        self._t: float | None = None
        c = guidance.current
        self.speed = speed_m_s or c.speed_m_s  # the robot's speed over ground, for moving obstacles
        self.relative = guidance.moving_obstacles.method == MovingObstacleMethod.RELATIVE
        self.look_ahead = guidance.mode1.v / guidance.mode1.k_tran  # Delta of the LOS form of (4)
        self.max_crab = math.radians(c.max_crab_deg)
        self.ground_scaled_look_ahead = c.ground_scaled_look_ahead
        self.integral = IntegralLOS(c.integral_gain if c.method != "none" else 0.0, self.look_ahead, self.max_crab,
                                    c.integral_band_m)
        self.observer = (
            CurrentObserver(speed_m_s or c.speed_m_s, gait_period_s, c.observer_time_s, c.max_current_m_s,
                            math.radians(c.observer_max_turn_deg_s))
            if c.method == "integral_observer" else None
        )

    @classmethod
    def from_mission(cls, mission: Mission, speed_m_s: float | None = None) -> "GuidanceController":
        s = mission.scenario
        return cls(PolylinePath(s.path.waypoints), mission.obstacles, s.guidance, s.heading,
                   gait_period_s=2 * math.pi / s.gait.omega_rad_s, speed_m_s=speed_m_s)

    def change(self, path: PolylinePath | None, obstacles: Sequence[Obstacle]) -> None:
        """The mission changed at a safe point (Mode 1: no avoidance under way): a new path (None: the same),
        followed from its first segment with the integral LOS's state cleared (it was the old path's), and a
        new obstacle set. The heading's filters, the smoothing and the current's estimate go on: the
        reference stays continuous, and a new path's first heading step is smoothed as a switch of (7)."""
        if path is not None:
            self.path = path
            self.segment = 0
            self.integral.value = 0.0
            if self._key is not None:
                self._key = (self._key[0], -1)  # the next update is a switch of (7): the new path's reference
        self.obstacles = tuple(obstacles)
        self._in_frame = None
        self._latched = None

    def _obstacles_in_frame(self, states: Sequence[ObstacleState | None] | None = None
                            ) -> Sequence[CircleObstacle | None]:
        """The obstacles in the current segment's frame: the mission's static ones (the same until the
        segment changes), or ``states`` as they are now (a velocity only where one moves and the method is
        ``relative``; ``frozen`` takes each where it is now, as if it stood there)."""
        seg = self.path.segments[self.segment]
        if states is not None:
            return [None if o is None else self._in_segment_frame(seg, o) for o in states]
        if self._in_frame is None or self._in_frame[0] != self.segment:
            self._in_frame = (self.segment, [CircleObstacle(seg.to_frame(np.asarray(o.center)), o.r_s, o.r_m)
                                             for o in self.obstacles])
        return self._in_frame[1]

    def _in_segment_frame(self, seg: Segment, o: ObstacleState) -> CircleObstacle:
        """One obstacle as it is now in ``seg``'s frame. A moving one (method ``relative``) has its velocity and a
        mode-change radius whose margin grows with its speed, r_s + (r_m - r_s)(1 + |v_o|/U): Assumption 4 asks
        the margin for the distance the robot covers while it turns onto the circle, and relative to an
        obstacle coming at it the robot covers that distance up to (U + |v_o|)/U times faster."""
        center = seg.to_frame(np.asarray(o.position, dtype=float))
        if o.velocity is None or not self.relative:
            return CircleObstacle(center, o.r_s, o.r_m)
        r_m = o.r_s + (o.r_m - o.r_s) * (1.0 + math.hypot(*o.velocity) / self.speed)
        return CircleObstacle(center, o.r_s, r_m, seg.vector_to_frame(o.velocity))

    def update(self, t: float, cm: np.ndarray, heading: float,
               obstacles: Sequence[ObstacleState | None] | None = None) -> ControlStep:
        """One step at sample time ``t`` with the CM estimate and the measured head heading; ``obstacles``:
        the mission's obstacles as they are now, in its order (None: where the mission has them, still)."""
        self.segment, finished = self.path.advance(self.segment, cm)
        seg = self.path.segments[self.segment]
        p = seg.to_frame(cm)
        g = self.guidance
        target = seg.to_frame(self.path.look_ahead(self.segment, cm, self.look_ahead)) - p
        in_frame = self._obstacles_in_frame(obstacles)
        if self._latched is not None and obstacles is not None:  # a sensed obstacle's slot freed or taken anew
            latched = obstacles[self._latched[0]] if self._latched[0] < len(obstacles) else None
            if latched is None or latched.name != self._latched_name:
                self._latched = None
        decision = decide(p, in_frame, look_ahead_velocity(target, g.mode1.k_tran),
                          (g.mode2.k_tran, g.mode2.v), self._latched, self.speed)
        self._latched = (decision.obstacle, decision.nu) if (
            decision.mode == OBSTACLE_AVOIDANCE and decision.obstacle is not None) else None  # Mode 2 names its obstacle
        if self._latched is not None and obstacles is not None:
            chosen = obstacles[self._latched[0]]
            self._latched_name = chosen.name if chosen is not None else None  # (decide never chooses a free slot)

        dt = 0.0 if self._t is None else t - self._t
        self.integral.update(float(p[1]), dt, active=decision.mode == PATH_FOLLOWING)
        estimate = self.observer.update(t, cm, heading) if self.observer is not None else np.zeros(2)
        if decision.mode == PATH_FOLLOWING:  # integral LOS: the look-ahead target shifted by -sigma y_int
            if self.observer is not None and self.ground_scaled_look_ahead:
                # A current against the path slows the robot over ground; a look-ahead shortened in the same
                # ratio keeps the convergence time of still water, Delta / U (docs/guidance.md).
                along = self.observer.speed + math.cos(seg.angle) * estimate[0] + math.sin(seg.angle) * estimate[1]
                delta = self.look_ahead * min(1.0, max(0.5, along / self.observer.speed))
                target = seg.to_frame(self.path.look_ahead(self.segment, cm, delta)) - p
            course = heading_of(look_ahead_velocity(target - np.array([0.0, self.integral.offset]), g.mode1.k_tran))
        else:
            course = decision.theta_ref
        course = wrap(course + seg.angle)
        avoided = in_frame[decision.obstacle] if decision.obstacle is not None else None
        state = obstacles[decision.obstacle] if obstacles is not None and decision.obstacle is not None else None
        if avoided is not None and avoided.velocity is not None and state is not None and state.velocity is not None:
            # Mode 2 of a moving obstacle: the circle's course is relative to it; the heading that makes it good
            # is the crab of the relative "current" c - v_o (the water's, minus the obstacle's motion).
            moving = np.asarray(state.velocity, dtype=float)
            crab = crab_angle(estimate - moving, course, self.speed, self.max_crab)
        else:
            crab = crab_angle(estimate, course, self.observer.speed, self.max_crab) if self.observer is not None else 0.0
        theta_raw = wrap(course + crab)

        key = (decision.mode, decision.obstacle)
        switched = self._key is not None and key != self._key
        self._key = key
        smoothed = self.smoother.update(t, theta_raw, switched)

        heading_rate = self.rate_estimator.update(t, heading)
        if self._t is None:  # start the reference model at the measured heading: no initial kick
            self.reference.reset(unwrap_near(heading, smoothed))
        else:
            self.reference.update(smoothed, t - self._t)
        self._t = t
        h = self.heading_spec
        # As in the lab (Sec. VI-A): the P term acts on the smoothed reference of (7); the reference
        # model supplies theta_ref's derivative for the D term. Its filtered angle is logged only.
        phi0, error = heading_offset(heading, heading_rate, smoothed, self.reference.rate, h.kp, h.kd, h.phi0_max_rad)
        return ControlStep(
            t=t,
            mode=decision.mode,
            obstacle=decision.obstacle,
            segment=self.segment,
            cross_track=float(p[1]),
            theta_ref_raw=theta_raw,
            theta_ref_smoothed=smoothed,
            theta_ref_filtered=self.reference.value,
            theta_ref_rate=self.reference.rate,
            heading=heading,
            heading_rate=heading_rate,
            heading_error=error,
            phi0=phi0,
            switched=switched,
            finished=finished,
            current_estimate=(float(estimate[0]), float(estimate[1])),
            ilos_offset=self.integral.offset,
            crab=wrap(theta_raw - wrap(decision.theta_ref + seg.angle)),
            obstacle_r_m=avoided.r_m if avoided is not None else None,
        )
