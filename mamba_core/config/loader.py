"""Loading YAML files into validated config objects, with one-line errors naming file and field."""

from __future__ import annotations

import difflib
import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, TypeVar, get_args

import yaml
from pydantic import BaseModel, ValidationError

from mamba_core.config import yaml_reader
from mamba_core.config.errors import ConfigError
from mamba_core.config.lab import LabConfig
from mamba_core.config.motion import ObstacleTrack
from mamba_core.config.robot import RobotConfig
from mamba_core.config.scenario import ScenarioConfig, given_r_s, sim_fault_errors, unsafe_end

Model = TypeVar("Model", bound=BaseModel)

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"
DEFAULT_SCENARIO = CONFIG_DIR / "scenarios" / "fig7.yaml"
MAX_CONFIG_BYTES = 1024 * 1024  # the largest config file read; the project's are a few KiB


def _field_path(loc: tuple[object, ...]) -> str:
    """``a.b[2].c``; a key that is not printable (a newline, say) is quoted so the error stays one line."""
    text = ""
    for part in loc:
        if isinstance(part, int):
            text += f"[{part}]"
        else:
            name = str(part)
            text += ("." if text else "") + (name if name.isprintable() else repr(name))
    return text


class MissingFile(ConfigError):
    """The file to load does not exist."""


def read_yaml(path: Path) -> dict[str, Any]:
    """The top-level mapping of a YAML file; a ConfigError for anything else (also for a device, a
    pipe or a file over MAX_CONFIG_BYTES: a config named by mistake is refused, never read without end)."""
    try:
        regular = path.is_file()
        if regular:
            with open(path, "rb") as stream:
                raw = stream.read(MAX_CONFIG_BYTES + 1)
        elif not path.exists():
            raise FileNotFoundError(path)
    except FileNotFoundError:
        raise MissingFile(path, "", "file not found") from None
    except OSError as exc:  # e.g. a name too long, no permission (is_file() is False for a NUL in the path)
        raise ConfigError(path, "", f"cannot read: {exc}") from None
    if not regular:
        raise ConfigError(path, "", "not a regular file")
    if len(raw) > MAX_CONFIG_BYTES:
        raise ConfigError(path, "", f"larger than {MAX_CONFIG_BYTES // 1024} KiB: not a config file")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(path, "", f"cannot read: {exc}") from None
    try:
        data = yaml_reader.load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise ConfigError(path, "", f"invalid YAML: {where}{problem}") from None
    except RecursionError:  # PyYAML composes nested nodes recursively
        raise ConfigError(path, "", "invalid YAML: nested too deeply") from None
    except ValueError as exc:  # e.g. an integer beyond Python's 4300-digit limit
        raise ConfigError(path, "", f"invalid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(path, "", "the file must hold a mapping of keys to values")
    return data


def _models_in(annotation: Any) -> list[type[BaseModel]]:
    """The models a field's type holds (through Optional, unions, lists, dicts and Annotated)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    return [m for arg in get_args(annotation) for m in _models_in(arg)]


def keys_at(model: type[BaseModel], loc: tuple[object, ...]) -> list[str]:
    """The keys the schema allows in the mapping at ``loc`` (an error's location, the key itself excluded)."""
    models = [model]
    for part in loc:
        if isinstance(part, int):  # a list index: the item's models are the list's
            continue
        fields = [m.model_fields[part] for m in models if part in m.model_fields]
        if fields:
            models = [m for f in fields for m in _models_in(f.annotation)]
        else:  # a union member pydantic names, or a dict's key: the models stay
            models = [m for m in models if m.__name__ == part] or models
    return sorted({key for m in models for key in m.model_fields})


def unknown_key_message(model: type[BaseModel], loc: tuple[object, ...]) -> str:
    """``unknown key`` with the closest key the schema allows there (difflib's ratio, at least 0.5)."""
    key = str(loc[-1])
    keys = keys_at(model, loc[:-1])
    same_letters = [k for k in keys if k.lower() == key.lower()]
    closest = same_letters or difflib.get_close_matches(key, keys, n=1, cutoff=0.5)
    return f"unknown key (did you mean {closest[0]!r}?)" if closest else "unknown key"


def validate(model: type[Model], data: dict[str, Any], path: Path) -> Model:
    """Validate ``data`` into ``model``; the first error becomes a ConfigError. An unknown key comes
    first: a misspelt key is also a missing one, and the missing one is the consequence."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        errors = exc.errors()
        first = next((e for e in errors if e["type"] == "extra_forbidden"), errors[0])
        message = first["msg"].removeprefix("Value error, ")
        if first["type"] == "extra_forbidden":
            message = unknown_key_message(model, first["loc"])
        elif first["type"] == "missing":
            message = "required field is missing"
        raise ConfigError(path, _field_path(first["loc"]), message, more=len(errors) - 1) from None


def load_model(model: type[Model], path: Path | str) -> Model:
    path = Path(path)
    return validate(model, read_yaml(path), path)


def load_robot(path: Path | str) -> RobotConfig:
    return load_model(RobotConfig, path)


def load_lab(path: Path | str) -> LabConfig:
    return load_model(LabConfig, path)


@dataclass(frozen=True)
class Obstacle:
    """A resolved obstacle: centre in the world frame (at t = 0 if it moves), safe and mode-change radii in
    metres, and its track (None: it stands still at ``center``)."""

    name: str
    center: tuple[float, float]
    r_s: float
    r_m: float
    track: ObstacleTrack | None = None
    body: str | None = None  # the QTM 6D body that tracks it (lab.qtm.obstacles); None: known from the scenario

    def position(self, t: float) -> tuple[float, float]:
        """Where the obstacle's centre is at simulated time ``t``."""
        return self.center if self.track is None else self.track.position(t)

    def velocity(self, t: float) -> tuple[float, float] | None:
        """Its velocity at ``t`` (m/s); None for an obstacle that stands still (the paper's)."""
        return None if self.track is None else self.track.velocity(t)


@dataclass(frozen=True)
class Mission:
    """Everything one run needs: the scenario with its robot and lab files resolved."""

    scenario_path: Path
    scenario: ScenarioConfig
    robot_path: Path
    robot: RobotConfig
    lab_path: Path | None
    lab: LabConfig
    obstacles: tuple[Obstacle, ...]

    @property
    def name(self) -> str:
        return self.scenario.name or self.scenario_path.stem

    def with_scenario(self, scenario: ScenarioConfig) -> "Mission":
        """The same mission with an edited scenario (obstacle radii resolved again)."""
        obstacles = bind_bodies(resolve_obstacles(scenario, self.robot, self.scenario_path), self.lab, self.robot,
                                self.lab_path or self.scenario_path, scenario)
        check_sim_faults(scenario, self.robot, self.scenario_path)
        return replace(self, scenario=scenario, obstacles=obstacles)


def _resolve(base: Path, field: str, ref: str) -> Path:
    """The file ``ref`` names, relative to ``base``'s folder; a ConfigError on ``field`` if it cannot name one."""
    try:
        p = Path(ref).expanduser()
        return p if p.is_absolute() else (base.parent / p).resolve()
    except (RuntimeError, OSError, ValueError) as exc:  # ~unknown_user, a NUL, a name too long
        raise ConfigError(base, field, f"not a usable path: {exc}") from None


def resolve_obstacles(scenario: ScenarioConfig, robot: RobotConfig, path: Path) -> tuple[Obstacle, ...]:
    out = []
    for k, spec in enumerate(scenario.obstacles):
        r_s = spec.r_s if spec.r_s is not None else given_r_s(spec) + robot.length_m / 2.0
        r_m = spec.r_m if spec.r_m is not None else r_s + scenario.guidance.r_m_margin
        if r_m <= r_s:
            raise ConfigError(path, f"obstacles[{k}].r_m", f"must be greater than r_s = {r_s:.3f} m")
        out.append(Obstacle(spec.name or f"obstacle{k}", spec.center, r_s, r_m, spec.track()))
    resolved = {id(spec): ob.r_s for spec, ob in zip(scenario.obstacles, out, strict=True)}
    unsafe = unsafe_end(scenario, lambda spec: resolved[id(spec)])  # r_s = r_o + N*l/2 now known
    if unsafe is not None:
        raise ConfigError(path, _field_path(unsafe[0]), unsafe[1])
    return tuple(out)


def bind_bodies(obstacles: tuple[Obstacle, ...], lab: LabConfig, robot: RobotConfig, lab_file: Path,
                scenario: ScenarioConfig) -> tuple[Obstacle, ...]:
    """The scenario's obstacles with the lab's obstacle bodies bound to them by name: such an obstacle is
    tracked by its QTM body (``body``), with the lab's radii where it gives them. A body that names no obstacle
    of the scenario is a ConfigError on the lab file (the scenario says where it is expected at the start)."""
    bodies = lab.qtm.obstacles.bodies
    if not bodies:
        return obstacles
    by_name = {ob.name: k for k, ob in enumerate(obstacles)}
    out = list(obstacles)
    for k, b in enumerate(bodies):
        if b.name not in by_name:
            raise ConfigError(lab_file, f"qtm.obstacles.bodies[{k}].name",
                              f"no obstacle of the scenario is named {b.name!r} (it names {sorted(by_name)})")
        ob = obstacles[by_name[b.name]]
        r_s = b.r_s if b.r_s is not None else (b.r_o + robot.length_m / 2.0 if b.r_o is not None else ob.r_s)
        r_m = b.r_m if b.r_m is not None else (ob.r_m if r_s == ob.r_s else r_s + scenario.guidance.r_m_margin)
        if r_m <= r_s:
            raise ConfigError(lab_file, f"qtm.obstacles.bodies[{k}].r_m", f"must be greater than r_s = {r_s:.3f} m")
        (x, y), (cx, cy) = scenario.start.position, ob.center
        if math.hypot(x - cx, y - cy) < r_s:
            raise ConfigError(lab_file, f"qtm.obstacles.bodies[{k}]",
                              f"r_s = {r_s:.3f} m of {b.name!r} puts the scenario's start inside its safe radius")
        out[by_name[b.name]] = replace(ob, r_s=r_s, r_m=r_m, body=b.name)
    return tuple(out)


def check_sim_faults(scenario: ScenarioConfig, robot: RobotConfig, path: Path) -> None:
    """The scenario's ``sim.faults`` against its run and robot: the first problem as a ConfigError."""
    errors = sim_fault_errors(scenario, robot)
    if errors:
        field, message = errors[0]
        raise ConfigError(path, field, message, more=len(errors) - 1)


def load_mission(path: Path | str, lab_path: Path | str | None = None) -> Mission:
    """Load a scenario and the robot and lab files it names (``lab_path`` overrides the scenario's)."""
    path = Path(path).resolve()
    scenario = load_model(ScenarioConfig, path)
    robot_path = _resolve(path, "robot", scenario.robot)
    try:
        robot = load_robot(robot_path)
    except MissingFile:
        raise ConfigError(path, "robot", f"robot file {robot_path} not found") from None
    if lab_path is not None:
        lab_file: Path | None = Path(lab_path).resolve()
    elif scenario.lab is not None:
        lab_file = _resolve(path, "lab", scenario.lab)
    else:
        lab_file = None
    try:
        lab = load_lab(lab_file) if lab_file else LabConfig()
    except MissingFile:
        if lab_path is not None:
            raise
        raise ConfigError(path, "lab", f"lab file {lab_file} not found") from None
    obstacles = bind_bodies(resolve_obstacles(scenario, robot, path), lab, robot, lab_file or path, scenario)
    check_sim_faults(scenario, robot, path)
    return Mission(path, scenario, robot_path, robot, lab_file, lab, obstacles)
