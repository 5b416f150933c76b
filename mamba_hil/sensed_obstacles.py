"""Obstacles a sensor node publishes on zenoh (issue 26 §3): a sonar or camera sees them, the guidance avoids them.

A message (drivers.wire_json.SensedObstacles, already well-formed) is what one sensor (``source``) sees at its
time ``t`` (Unix s). The store (:class:`SensedStore`) holds at most ``lab.sensed_obstacles.slots`` of them at
once, each in a fixed slot (the guidance's index of it stays put while it is sensed), named
``<source>/<id>``. A message is refused whole if it comes faster than ``max_rate_hz`` (a token bucket: a
flood), or if its stamp is more than ``max_age_s`` from the daemon's wall clock (stale, or from a clock that
is off); an obstacle in it is refused if its position is less certain than ``max_sigma_m``, its safe radius
with the uncertainty, r_s + ``sigma_factor`` σ, beyond ``max_r_s_m``, its speed not below the robot's (the
guidance cannot keep r_s from it), or if no slot is free. An obstacle not sensed again for ``stale_after_s``
(on the daemon's clock) is dropped and its slot freed. r_m = that r_s + the scenario's ``r_m_margin``.
Each obstacle added or dropped, and each burst of refusals of a kind (one line, again only after
``REPORT_AGAIN_S`` without one), is reported (``take_events``) for ``/faults``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from mamba_core.config.lab import SensedObstaclesSpec
from mamba_hil.obstacles import REPORT_AGAIN_S, ObstacleState
from mamba_vocabulary import FaultKind
from mamba_vocabulary.samples import SensedObstacle, SensedObstacles


@dataclass
class _Slot:
    key: tuple[str, str]  # (source, id)
    state: ObstacleState
    updated: float  # daemon time of the last message that had it


@dataclass
class SensedStats:
    messages: int = 0
    refused_rate: int = 0
    refused_stale: int = 0
    refused_obstacles: int = 0  # uncertain, too large, too fast, no free slot
    added: int = 0
    dropped: int = 0


class SensedStore:
    def __init__(self, spec: SensedObstaclesSpec, r_m_margin: float, robot_speed_m_s: float) -> None:
        self.spec = spec
        self.r_m_margin = r_m_margin
        self.robot_speed = robot_speed_m_s
        self.slots: list[_Slot | None] = [None] * spec.slots
        self.stats = SensedStats()
        self._tokens = spec.max_rate_hz  # a second's worth
        self._t_tokens: float | None = None
        self._events: list[tuple[float, FaultKind, str]] = []  # (daemon time, kind, message) for /faults
        self._refused_at: dict[str, float] = {}  # kind of refusal -> when it last happened (daemon time)

    def on_message(self, message: SensedObstacles, now: float, wall_now: float) -> None:
        """A sensor's message received at daemon time ``now``, wall clock ``wall_now`` (Unix s)."""
        spec = self.spec
        if self._t_tokens is not None:
            self._tokens = min(spec.max_rate_hz, self._tokens + max(0.0, now - self._t_tokens) * spec.max_rate_hz)
        self._t_tokens = now
        if self._tokens < 1.0:
            self.stats.refused_rate += 1
            self._refuse(now, "rate", f"sensed obstacles from {message.source}: more than {spec.max_rate_hz:g} "
                                      "messages a second refused")
            return
        self._tokens -= 1.0
        age = wall_now - message.t
        if not abs(age) <= spec.max_age_s:
            self.stats.refused_stale += 1
            when = f"{age:.3g} s old" if age > 0 else f"{-age:.3g} s ahead of the daemon's clock"
            self._refuse(now, "stale", f"sensed obstacles from {message.source} stamped {when} "
                                       f"(at most {spec.max_age_s:g} s either way) refused")
            return
        self.stats.messages += 1
        for ob in message.obstacles:
            problem = self._problem(ob)
            if problem is None:
                r_s = ob.r_s + spec.sigma_factor * ob.sigma_m
                velocity = (ob.vx, ob.vy) if ob.vx is not None and ob.vy is not None else None
                if velocity is not None and math.hypot(*velocity) < 1e-9:
                    velocity = None
                name = f"{message.source}/{ob.id}"
                state = ObstacleState(name, (ob.x, ob.y), velocity, r_s, r_s + self.r_m_margin)
                problem = self._place((message.source, ob.id), state, now)
            if problem is not None:
                self.stats.refused_obstacles += 1
                self._refuse(now, problem.split(":")[0], f"sensed obstacle {message.source}/{ob.id}: {problem}")

    def _problem(self, ob: SensedObstacle) -> str | None:
        spec = self.spec
        if ob.sigma_m > spec.max_sigma_m:
            return f"uncertain: sigma {ob.sigma_m:g} m, at most {spec.max_sigma_m:g} m"
        r_s = ob.r_s + spec.sigma_factor * ob.sigma_m
        if r_s > spec.max_r_s_m:
            return f"too large: r_s {r_s:g} m with its uncertainty, at most {spec.max_r_s_m:g} m"
        if ob.vx is not None and ob.vy is not None and not math.hypot(ob.vx, ob.vy) < self.robot_speed:
            return f"too fast: {math.hypot(ob.vx, ob.vy):.3g} m/s, not below the robot's {self.robot_speed:g} m/s"
        return None

    def _place(self, key: tuple[str, str], state: ObstacleState, now: float) -> str | None:
        free = None
        for k, slot in enumerate(self.slots):
            if slot is not None and slot.key == key:
                slot.state, slot.updated = state, now
                return None
            if slot is None and free is None:
                free = k
        if free is None:
            return f"no slot: {len(self.slots)} sensed obstacles held already (lab.sensed_obstacles.slots)"
        self.slots[free] = _Slot(key, state, now)
        self.stats.added += 1
        self._events.append((now, FaultKind.SENSED_OBSTACLE_ADDED, f"sensed obstacle {state.name} at ({state.position[0]:.2f}, "
                                           f"{state.position[1]:.2f}), r_s {state.r_s:.3g} m"))
        return None

    def _refuse(self, now: float, reason: str, message: str) -> None:
        """Report a refusal once a burst: again only after REPORT_AGAIN_S without one of its kind (a flood, or a
        sensor that keeps sending a bad obstacle, is one line, not one a message)."""
        if now - self._refused_at.get(reason, -math.inf) > REPORT_AGAIN_S:
            self._events.append((now, FaultKind.SENSED_OBSTACLE_REFUSED, message))
        self._refused_at[reason] = now

    def expire(self, now: float) -> None:
        """Drop the obstacles not sensed for ``stale_after_s``."""
        for k, slot in enumerate(self.slots):
            if slot is not None and now - slot.updated > self.spec.stale_after_s:
                self.slots[k] = None
                self.stats.dropped += 1
                self._events.append((now, FaultKind.SENSED_OBSTACLE_DROPPED, f"sensed obstacle {slot.state.name} not sensed for "
                                                     f"{self.spec.stale_after_s:g} s: dropped"))

    def states(self, now: float) -> tuple[ObstacleState | None, ...]:
        """The slots at ``now`` (None: free), each where it was last sensed; a moving one on from there."""
        self.expire(now)
        out: list[ObstacleState | None] = []
        for slot in self.slots:
            if slot is None or slot.state.velocity is None:
                out.append(None if slot is None else slot.state)
                continue
            dt = now - slot.updated
            (x, y), (vx, vy) = slot.state.position, slot.state.velocity
            out.append(ObstacleState(slot.state.name, (x + vx * dt, y + vy * dt), slot.state.velocity,
                                     slot.state.r_s, slot.state.r_m))
        return tuple(out)

    def take_events(self) -> list[tuple[float, FaultKind, str]]:
        events, self._events = self._events, []
        return events
