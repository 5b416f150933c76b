"""What the guidance knows of each obstacle at one moment: where it is, how it moves, whether it is lost.

The guidance (:mod:`mamba_hil.guidance_controller`) and the run summaries take the obstacles as a sequence of
:class:`ObstacleState`, in the mission's order. Where they come from is the caller's business: the
scenario's tracks (:func:`known_states`: the kinematic and dynamic runners move their obstacles directly,
and a daemon without obstacle bodies knows the scenario's motion on its own clock), or the motion-capture
bodies the daemon tracks (:mod:`mamba_hil.obstacle_tracker`), or a sensor node's
(:mod:`mamba_hil.sensed_obstacles`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from mamba_core.config import Obstacle

REPORT_AGAIN_S = 1.0  # a kind of refused obstacle input is reported again after this long without one


@dataclass(frozen=True, slots=True)
class ObstacleState:
    """One obstacle at one moment (SI units, world frame). ``velocity`` None: it stands still (the paper's
    obstacle, handled exactly as the paper does); ``lost``: not tracked lately, held where it was last seen."""

    name: str
    position: tuple[float, float]
    velocity: tuple[float, float] | None
    r_s: float
    r_m: float
    lost: bool = False

    @property
    def moves(self) -> bool:
        return self.velocity is not None


def known_state(ob: Obstacle, t: float) -> ObstacleState:
    """``ob`` at simulated time ``t`` as its track has it (a static one at its centre)."""
    return ObstacleState(ob.name, ob.position(t), ob.velocity(t), ob.r_s, ob.r_m)


def known_states(obstacles: Sequence[Obstacle], t: float) -> tuple[ObstacleState, ...]:
    """The obstacles at simulated time ``t`` as their tracks have them."""
    return tuple(known_state(ob, t) for ob in obstacles)


def any_moving(obstacles: Sequence[Obstacle]) -> bool:
    """Whether any of the mission's obstacles has a track."""
    return any(ob.track is not None for ob in obstacles)
