"""The run log's channels: one name and one JSON Schema per channel, in one place.

Every message is a JSON object; all angles are in radians, positions in metres, ``t`` is the
control time in seconds (sim time in lockstep, the daemon's monotonic run time in real time).
The schemas use only ``type``, ``enum``, ``items``, ``properties`` and ``required`` so that the
recorder can check a message cheaply (:func:`compile_checks`) and Foxglove Studio can read them.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from mamba_vocabulary import FaultKind, MissionVerdict, Mode, State, StopReason

if TYPE_CHECKING:
    from collections.abc import Sequence

    from mamba_core.config import Mission, Obstacle
    from mamba_hil.obstacles import ObstacleState
    from mamba_vocabulary.samples import PoseSample

MISSION = "/mission"
STATE = "/state"
POSE = "/pose"
CM = "/cm"
GUIDANCE = "/guidance"
CONTROL = "/control"
JOINT_REFS = "/joint_refs"
MODULE_STATUS = "/module_status"
FAULTS = "/faults"
LOOP_TIMING = "/loop_timing"
TRUTH = "/truth"
QTM_CAPTURE = "/qtm_capture"  # the QTM measurement recorded alongside the run (lab.qtm.capture)
OBSTACLES = "/obstacles"  # where the guidance had the obstacles, at each update (only when some move or are tracked)

STATES = tuple(s.value for s in State)
MODES = tuple(int(m) for m in Mode)
FAULT_KINDS = tuple(k.value for k in FaultKind) + tuple(k.cleared for k in FaultKind.module_faults())

_NUMBER = {"type": "number"}
_NUMBER_OR_NULL = {"type": ["number", "null"]}
_INTEGER = {"type": "integer"}
_INTEGER_OR_NULL = {"type": ["integer", "null"]}
_BOOLEAN = {"type": "boolean"}
_STRING = {"type": "string"}
_STRING_OR_NULL = {"type": ["string", "null"]}
_TIME = {"type": "number", "description": "control time, s"}
_XY = {"type": "array", "items": _NUMBER, "minItems": 2, "maxItems": 2}
_NUMBERS = {"type": "array", "items": _NUMBER}


def _object(title: str, required: dict[str, dict], optional: dict[str, dict] | None = None) -> dict:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "type": "object",
        "properties": {**required, **(optional or {})},
        "required": list(required),
    }


SCHEMAS: dict[str, dict[str, Any]] = {
    MISSION: _object(
        "mamba_hil.Mission",
        {
            "scenario": _STRING,
            "robot": _STRING,
            "waypoints": {"type": "array", "items": _XY},
            "obstacles": {
                "type": "array",
                "items": _object(
                    "mamba_hil.Obstacle",
                    {"name": _STRING, "center": _XY, "r_s": _NUMBER, "r_m": _NUMBER},
                    # a moving obstacle's track (mamba_core.config.motion): knots [t, x, y], then final_velocity
                    {"track": _object("mamba_hil.ObstacleTrack", {"knots": {"type": "array", "items": _NUMBERS},
                                                                  "final_velocity": _XY}),
                     "body": {**_STRING, "description": "the QTM 6D body that tracks it (lab.qtm.obstacles)"}},
                ),
            },
            "n_links": _INTEGER,
            "link_length_m": _NUMBER,
            "joint_limit_rad": _NUMBER,
            "rates": _object(
                "mamba_hil.Rates",
                {"control_hz": _NUMBER, "pose_hz": _NUMBER, "status_hz": _NUMBER},
            ),
        },
        {"phi0_max_rad": _NUMBER, "duration_s": _NUMBER, "seed": _INTEGER,
         # a mission changed at run time (ctl mission): in force from t (control time), what was asked and when
         "t": _TIME,
         "change": _object("mamba_hil.MissionChange",
                           {"requested_t": _TIME, "t": _TIME,
                            "verdict": {"type": "string", "enum": [v.value for v in MissionVerdict]},
                            "detail": _STRING, "source": _STRING},
                           {"id": _STRING_OR_NULL})},
    ),
    STATE: _object(
        "mamba_hil.State",
        {
            "t": _TIME,
            "state": {"type": "string", "enum": list(STATES)},
            "previous": {"type": ["string", "null"], "enum": [*STATES, None]},
            "reason": _STRING_OR_NULL,
        },
        # the kind of the stop that this transition starts or ends (reason is its readable text)
        {"stop": {"type": "string", "enum": [r.value for r in StopReason]}},
    ),
    POSE: _object(
        "mamba_hil.Pose",
        {
            "t": _TIME,
            "stamp": {"type": "number", "description": "the mocap system's own timestamp, s"},
            "frame": _INTEGER,
            "x": _NUMBER_OR_NULL,
            "y": _NUMBER_OR_NULL,
            "z": _NUMBER_OR_NULL,
            "heading": _NUMBER_OR_NULL,
            "valid": _BOOLEAN,
            "source": _STRING,
        },
    ),
    CM: _object("mamba_hil.CenterOfMass", {"t": _TIME, "x": _NUMBER, "y": _NUMBER, "heading": _NUMBER},
                {"joint_angles": {**_NUMBERS, "description": "the joint angles of the estimate, rad"}}),
    GUIDANCE: _object(
        "mamba_hil.Guidance",
        {
            "t": _TIME,
            "mode": {"type": "integer", "enum": list(MODES)},
            "obstacle": _STRING_OR_NULL,
            "segment": _INTEGER,
            "cross_track": _NUMBER,
            "theta_ref_raw": _NUMBER,
            "theta_ref_smoothed": _NUMBER,
            "theta_ref_filtered": _NUMBER,
            "theta_ref_rate": _NUMBER,
            "switched": _BOOLEAN,
        },
        {  # the current's correction (docs/guidance.md): world-frame estimate m/s, sigma*y_int m, crab rad
            "current_estimate": _XY,
            "ilos_offset": _NUMBER,
            "crab": _NUMBER,
        },
    ),
    CONTROL: _object(
        "mamba_hil.Control",
        {"t": _TIME, "phi0": _NUMBER, "heading": _NUMBER, "heading_rate": _NUMBER, "heading_error": _NUMBER},
    ),
    JOINT_REFS: _object(
        "mamba_hil.JointRefs",
        {"t": _TIME, "enable": _BOOLEAN, "horizontal": _NUMBERS, "vertical": _NUMBERS},
    ),
    MODULE_STATUS: _object(
        "mamba_hil.ModuleStatus",
        {
            # Every status frame received since the previous message; item k of each array is frame k.
            "t": _TIME,
            "node_id": {"type": "array", "items": _INTEGER},
            "rx_t": {"type": "array", "items": _NUMBER, "description": "control time each frame was received, s"},
            "sequence": {"type": "array", "items": _INTEGER},
            "angle": {"type": "array", "items": _NUMBER_OR_NULL},
            "temperature_c": {"type": "array", "items": _NUMBER_OR_NULL},
            "enabled": {"type": "array", "items": _BOOLEAN},
            "mode": {"type": "array", "items": _STRING},
            "leak": {"type": "array", "items": _BOOLEAN},
            "faults": {"type": "array", "items": {"type": "array", "items": _STRING}},
            "applied_counter": {"type": "array", "items": _INTEGER_OR_NULL},
        },
    ),
    FAULTS: _object(
        "mamba_hil.Fault",
        {"t": _TIME, "kind": {"type": "string", "enum": list(FAULT_KINDS)}, "severity": _STRING,
         "node_id": _INTEGER_OR_NULL, "message": _STRING},
    ),
    LOOP_TIMING: _object(
        "mamba_hil.LoopTiming",
        {"t": _TIME, "period": _NUMBER, "compute": _NUMBER, "overruns": _INTEGER},
    ),
    TRUTH: _object(
        "mamba_hil.Truth",
        {"t": _TIME, "cm_x": _NUMBER, "cm_y": _NUMBER, "heading": _NUMBER},
        {"joint_angles": {**_NUMBERS, "description": "the plant's joint angles, rad"},
         "sim_t": {**_NUMBER, "description": "run --with-sim: the simulated robot's own time, s (sim.faults' at_s)"}},
    ),
    OBSTACLES: _object(
        "mamba_hil.Obstacles",
        {
            # Item k of each array is obstacle k of /mission, as the guidance had it at t (world frame, SI); then
            # the sensed obstacles held at t (lab.sensed_obstacles), named <source>/<id>.
            "t": _TIME,
            "name": {"type": "array", "items": _STRING},
            "x": _NUMBERS,
            "y": _NUMBERS,
            "vx": {"type": "array", "items": _NUMBER_OR_NULL, "description": "m/s; null: it stands still"},
            "vy": {"type": "array", "items": _NUMBER_OR_NULL},
            "lost": {"type": "array", "items": _BOOLEAN, "description": "not tracked lately: held where last seen"},
        },
        {"r_s": {**_NUMBERS, "description": "m (a sensed one's grown by its uncertainty)"}, "r_m": _NUMBERS},
    ),
    QTM_CAPTURE: _object(
        "mamba_hil.QtmCapture",
        {"t": _TIME, "event": {"type": "string", "enum": ["started", "saved", "failed"]}, "message": _STRING},
        {"file": {"type": ["string", "null"]}},
    ),
}

CHANNELS: tuple[str, ...] = tuple(SCHEMAS)
FIGURE_CHANNELS = (MISSION, GUIDANCE, CONTROL, CM, TRUTH)  # what the run's figures (mamba_hil.plots) read

# JSON type name -> Python types accepted for it (numpy scalars and arrays are converted on write).
_PY_TYPES: dict[str, tuple[type, ...]] = {
    "number": (int, float, np.integer, np.floating),
    "integer": (int, np.integer),
    "boolean": (bool, np.bool_),
    "string": (str,),
    "null": (type(None),),
    "array": (list, tuple, np.ndarray),
    "object": (dict,),
}

# One compiled check per top-level property: (key, required, accepted types, bool allowed, enum or None).
FieldCheck = tuple[str, bool, tuple[type, ...], bool, frozenset | None]


def compile_checks(schema: dict[str, Any]) -> tuple[FieldCheck, ...]:
    """The cheap per-message checks of a channel's schema: key presence and top-level types."""
    required = set(schema.get("required", ()))
    checks = []
    for key, spec in schema["properties"].items():
        names = spec["type"] if isinstance(spec["type"], list) else [spec["type"]]
        types: tuple[type, ...] = ()
        for name in names:
            types += _PY_TYPES[name]
        enum = frozenset(spec["enum"]) if "enum" in spec else None
        checks.append((key, key in required, types, "boolean" in names, enum))
    return tuple(checks)


def check_message(checks: tuple[FieldCheck, ...], message: Any) -> str | None:
    """Why ``message`` does not fit, or None. Finiteness of numbers is checked by the JSON encoder."""
    if not isinstance(message, dict):
        return f"message is a {type(message).__name__}, not an object"
    for key, required, types, bool_ok, enum in checks:
        if key not in message:
            if required:
                return f"missing key {key!r}"
            continue
        value = message[key]
        if not isinstance(value, types) or (isinstance(value, bool) and not bool_ok):
            return f"{key!r} has the wrong type ({type(value).__name__})"
        if enum is not None and value not in enum:
            return f"{key!r} = {value!r} is not one of {sorted(enum, key=str)}"
    return None


_INT_MAX = 2**63  # what a reader's int64 takes (a JSON integer may have thousands of digits)
_JSON_TYPES: dict[str, Callable[[Any], bool]] = {
    "number": lambda v: (type(v) is float and math.isfinite(v)) or (type(v) is int and abs(v) <= _INT_MAX),
    "integer": lambda v: type(v) is int and abs(v) <= _INT_MAX,
    "boolean": lambda v: type(v) is bool,
    "string": lambda v: type(v) is str,
    "null": lambda v: v is None,
    "array": lambda v: type(v) is list,
    "object": lambda v: type(v) is dict,
}

# A compiled schema: the value -> None if it fits, else (the path to what does not, why)
Validator = Callable[[Any], "tuple[list[str], str] | None"]


def compile_validator(schema: dict[str, Any]) -> Validator:
    """The full check of a decoded JSON value against ``schema`` (the keywords the channels use: type,
    enum, properties, required, items, minItems, maxItems; numbers finite). For what a reader takes
    from a file; the recorder checks its own messages cheaply (:func:`check_message`)."""
    names = schema.get("type")
    names = [] if names is None else names if isinstance(names, list) else [names]
    type_checks = [_JSON_TYPES[name] for name in names]
    enum = [(e, type(e)) for e in schema["enum"]] if "enum" in schema else None
    required = list(schema.get("required", ()))
    properties = [(key, compile_validator(spec)) for key, spec in schema.get("properties", {}).items()]
    items = compile_validator(schema["items"]) if "items" in schema else None
    min_items, max_items = schema.get("minItems", 0), schema.get("maxItems", math.inf)
    leaf_types = _leaf_types(schema["items"]) if "items" in schema else None

    def check(value: Any) -> tuple[list[str], str] | None:
        if type_checks and not any(fits(value) for fits in type_checks):
            return [], f"is {_describe(value)}, not {' or '.join(names)}"
        if enum is not None and not any(value == e and type(value) is t for e, t in enum):
            return [], f"= {_describe(value)} is not one of {[e for e, _ in enum]}"
        if type(value) is dict:
            for key in required:
                if key not in value:
                    return [key], "is missing"
            for key, check_property in properties:
                if key in value and (why := check_property(value[key])) is not None:
                    why[0].append(key)
                    return why
        elif type(value) is list:
            if not min_items <= len(value) <= max_items:
                return [], f"has {len(value)} items"
            if items is not None and not (leaf_types is not None and _all_fit(value, leaf_types)):
                for k, item in enumerate(value):
                    if (why := items(item)) is not None:
                        why[0].append(f"[{k}]")
                        return why
        return None

    return check


_PY_TYPES_OF_JSON: dict[str, set[type]] = {"number": {float, int}, "integer": {int}, "boolean": {bool},
                                           "string": {str}, "null": {type(None)}}


def _leaf_types(schema: dict[str, Any]) -> frozenset[type] | None:
    """The Python types a schema of a plain JSON type takes (None: a schema with more to it)."""
    if set(schema) - {"type", "description"} or "type" not in schema:
        return None
    names = schema["type"] if isinstance(schema["type"], list) else [schema["type"]]
    return frozenset().union(*(_PY_TYPES_OF_JSON.get(name, ()) for name in names)) if all(
        name in _PY_TYPES_OF_JSON for name in names) else None


def _all_fit(values: list, types: frozenset[type]) -> bool:
    """Whether every item is of ``types`` and every number finite and in range, checked at C speed (a
    False only sends the caller to check the items one by one)."""
    kinds = set(map(type, values))
    if not kinds <= types:
        return False
    if float in kinds or int in kinds:
        if type(None) in kinds:
            return False
        try:
            if not math.isfinite(math.fsum(values)):
                return False
        except OverflowError:
            return False
        if int in kinds and not -_INT_MAX <= min(values) <= max(values) <= _INT_MAX:
            return False
    return True


def schema_error(validator: Validator, message: Any) -> str | None:
    """Why ``message`` does not fit (its compiled schema ``validator``), or None."""
    why = validator(message)
    if why is None:
        return None
    path, text = why
    where = "".join(p if p.startswith("[") else f".{p}" for p in reversed(path)).lstrip(".")
    return f"{where or 'the message'} {text}"


def _describe(value: Any) -> str:
    text = repr(value)
    return f"{type(value).__name__} {text if len(text) <= 40 else text[:37] + '...'}"


VALIDATORS: dict[str, Validator] = {name: compile_validator(schema) for name, schema in SCHEMAS.items()}


def finite_or_none(value: float) -> float | None:
    """A float for the log: NaN and infinities become null (e.g. the pose fields of a lost body)."""
    return value if math.isfinite(value) else None


def pose_message(sample: "PoseSample", t: float, source: str) -> dict[str, Any]:
    """The ``/pose`` message of a mocap sample received at control time ``t``."""
    return {"t": t, "stamp": sample.t, "frame": sample.frame, "x": finite_or_none(sample.x),
            "y": finite_or_none(sample.y), "z": finite_or_none(sample.z), "heading": finite_or_none(sample.heading),
            "valid": bool(sample.valid), "source": source}


def obstacles_message(t: float, obstacles: "Sequence[ObstacleState | None]") -> dict[str, Any]:
    """The ``/obstacles`` message: each obstacle where the guidance had it at control time ``t`` (a free slot
    of the sensed obstacles, None, left out)."""
    obstacles = [o for o in obstacles if o is not None]
    return {"t": t, "name": [o.name for o in obstacles], "x": [o.position[0] for o in obstacles],
            "y": [o.position[1] for o in obstacles],
            "vx": [None if o.velocity is None else o.velocity[0] for o in obstacles],
            "vy": [None if o.velocity is None else o.velocity[1] for o in obstacles],
            "lost": [o.lost for o in obstacles], "r_s": [o.r_s for o in obstacles], "r_m": [o.r_m for o in obstacles]}


def _obstacle_entry(o: "Obstacle") -> dict[str, Any]:
    entry: dict[str, Any] = {"name": o.name, "center": list(o.center), "r_s": o.r_s, "r_m": o.r_m}
    if o.track is not None:  # a static obstacle's entry is as it always was
        entry["track"] = {"knots": [list(k) for k in o.track.knots], "final_velocity": list(o.track.final_velocity)}
    if o.body is not None:  # tracked as a QTM body (lab.qtm.obstacles): center and track are what is expected
        entry["body"] = o.body
    return entry


def mission_message(mission: "Mission") -> dict[str, Any]:
    """The ``/mission`` message of a run, from the loaded mission."""
    scenario, robot = mission.scenario, mission.robot
    return {
        "scenario": mission.name,
        "robot": robot.name,
        "waypoints": [list(w) for w in scenario.path.waypoints],
        "obstacles": [_obstacle_entry(o) for o in mission.obstacles],
        "n_links": robot.n_links,
        "link_length_m": robot.links.length_m,
        "joint_limit_rad": robot.joints.limit_rad,
        "rates": {
            "control_hz": scenario.control.rate_hz,
            "pose_hz": mission.lab.qtm.stream_rate_hz,
            "status_hz": robot.can.status_rate_hz,
        },
        "phi0_max_rad": scenario.heading.phi0_max_rad,
        "duration_s": scenario.duration_s,
        "seed": scenario.seed,
    }
