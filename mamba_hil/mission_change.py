"""A mission changed at run time (issue 26 §3): a new path and/or obstacle set for a running daemon.

``mamba-hil ctl mission`` sends a :class:`MissionChange` (the scenario's ``path`` section and/or its
``obstacles`` list, as a scenario file gives them) over zenoh; the daemon's loop
(:meth:`mamba_hil.control_loop.ControlLoop.request_mission`) judges it here as strictly as a config file
(:func:`changed_mission`: the scenario's own validation, every bound and count, r_o resolved, the lab's
obstacle bodies bound, one line naming the field), keeps it pending until a safe point (never inside Mode 2:
the avoidance under way ends first), checks it once more there against where the robot and the obstacles
are (:func:`unsafe_now`), and applies it; ``/mission`` in ``run.mcap`` gets the new mission with the time it
took effect. Times in a change (an obstacle's ``motion``) are the run's control time, as in the scenario.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from mamba_core.config import ConfigError, Mission, ScenarioConfig
from mamba_core.config.loader import bind_bodies, resolve_obstacles, validate
from mamba_hil.obstacles import ObstacleState

MIN_INTERVAL_S = 0.5  # at most one mission change a this long (a flood is refused, each one with its reason)


@dataclass(frozen=True)
class MissionChange:
    """A new ``path`` (the scenario's section: ``{waypoints: [...]}``) and/or ``obstacles`` (its list); None:
    as before. ``source`` names where it came from (the files ``ctl`` read), for the reason of a refusal."""

    path: Mapping[str, Any] | None = None
    obstacles: Sequence[Any] | None = None
    id: str | None = None
    source: str = "mission"


def changed_mission(mission: Mission, change: MissionChange, position: tuple[float, float] | None) -> Mission:
    """``mission`` with ``change`` applied, validated as a scenario file is: a ConfigError naming the change's
    source and the field. ``position`` is where the robot is (its CM; None between runs: the scenario's start):
    the checks of a start inside an obstacle's r_s apply there."""
    if change.path is None and change.obstacles is None:
        raise ConfigError(change.source, "", "a mission change needs a path, obstacles or both")
    source = Path(change.source)
    data = mission.scenario.model_dump(mode="json", exclude_unset=True)
    if change.path is not None:
        data["path"] = change.path
    if change.obstacles is not None:
        data["obstacles"] = change.obstacles
    if position is not None:
        data["start"] = {**data["start"], "position": [float(position[0]), float(position[1])]}
    try:
        judged = validate(ScenarioConfig, data, source)
        obstacles = resolve_obstacles(judged, mission.robot, source)
    except ConfigError as exc:
        if position is None or exc.field != "start.position":
            raise
        raise ConfigError(source, "obstacles", exc.message.replace("the start", "the robot's position now", 1)
                          .replace("the scenario cannot be run safely", "the change cannot be applied safely")) from None
    obstacles = bind_bodies(obstacles, mission.lab, mission.robot, mission.lab_path or source, judged)
    names = [ob.name for ob in obstacles]
    for k, name in enumerate(names):
        if name in names[:k]:
            raise ConfigError(source, f"obstacles[{k}].name", f"{name!r} is named twice (a change keeps obstacles by name)")
    scenario = judged.model_copy(update={"start": mission.scenario.start})  # the run's own start stands
    return replace(mission, scenario=scenario, obstacles=obstacles)


def unsafe_now(states: Sequence[ObstacleState], cm: tuple[float, float] | None) -> str | None:
    """Why a change cannot take effect with the robot's CM at ``cm`` and the new obstacles where ``states`` has
    them: inside one's r_s (None: it can)."""
    if cm is None or not all(math.isfinite(v) for v in cm):
        return None
    for ob in states:
        distance = math.hypot(cm[0] - ob.position[0], cm[1] - ob.position[1])
        if distance < ob.r_s:
            return (f"the robot at ({cm[0]:.2f}, {cm[1]:.2f}) is inside obstacle {ob.name!r} (r_s = {ob.r_s:g} m around "
                    f"({ob.position[0]:.2f}, {ob.position[1]:.2f}), {distance:.3g} m from its centre)")
    return None
