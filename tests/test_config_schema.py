"""The whole config schema, field by field and generated: every number has physical bounds, every
count is bounded, YAML 1.1 surprises and alias bombs are refused in any file, and no config makes
loading or the work built on it hang, blow up or raise anything but a one-line ConfigError."""

from __future__ import annotations

import copy
import math
import time
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mamba_core.config import CONFIG_DIR, ConfigError, load_lab, load_mission, load_robot, yaml_reader
from sim_plant.params import PlantParams
from sim_plant.plant import Plant
from sim_plant.stability import max_stable_step, stiffest_mode
from support.budget import Budget
from support.config_schema import MODELS, all_fields, document, dump_value, field_names, inside, numeric_bounds

SCENARIO = CONFIG_DIR / "scenarios" / "fig7.yaml"
ROBOT = CONFIG_DIR / "robot" / "mamba.yaml"
LAB = CONFIG_DIR / "lab" / "mclab.yaml"
SHIPPED = {"scenario": SCENARIO, "robot": ROBOT, "lab": LAB}
FIELDS = all_fields()


@pytest.fixture(scope="module")
def budget():
    yield from Budget(seconds=60.0, memory_bytes=2 << 30).fixture()


def base(kind: str) -> dict:
    data = yaml.safe_load(SHIPPED[kind].read_text())
    if kind == "scenario":
        data["robot"] = str(ROBOT)
        # a rehearsed fault, so that a bad value of one of its fields is the only error in the entry
        data.setdefault("sim", {})["faults"] = [{"at_s": 1.0, "kind": "leak", "node": 3}]
        # likewise a timed waypoint of a moving obstacle (issue 26)
        data["obstacles"][0]["motion"] = {"waypoints": [{"at_s": 20.0, "position": [8.0, 0.5]}]}
    return data


def write(tmp_path: Path, kind: str, data) -> Path:
    f = tmp_path / f"{kind}.yaml"
    f.write_text(data if isinstance(data, str) else yaml.safe_dump(dump_value(data), sort_keys=False))
    return f


def load(kind: str, f: Path):
    return {"scenario": load_mission, "robot": load_robot, "lab": load_lab}[kind](f)


def dotted(path: tuple) -> str:
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else ("." if out else "") + p
    return out


# ----- every field is bounded ------------------------------------------------------------------------

def test_every_field_of_the_schema_is_bounded():
    unbounded = []
    for kind, fields in FIELDS.items():
        for path, leaf in fields:
            t = leaf.get("type")
            ok = {"number": lambda f: None not in numeric_bounds(f), "integer": lambda f: None not in numeric_bounds(f),
                  "string": lambda f: "maxLength" in f or "enum" in f,
                  "array": lambda f: "maxItems" in f, "object": lambda f: "maxProperties" in f}.get(t, lambda f: True)(leaf)
            if "enum" in leaf or "const" in leaf or t == "boolean":
                ok = True
            if not ok:
                unbounded.append(f"{kind}: {dotted(path)} ({t})")
    assert not unbounded, unbounded
    counts = {kind: len(fields) for kind, fields in FIELDS.items()}
    assert sum(counts.values()) >= 130, counts  # the issue counted 133 fields; the shipped YAML sets 69


# ----- config mutations: over the schema's fields, not the shipped YAML's ----------------------------

def _bad_value(leaf: dict):
    """A value the field must refuse: beyond a bound, of the wrong type, or too long."""
    t = leaf.get("type")
    if "enum" in leaf or "const" in leaf:
        return "no-such-choice"
    if t in ("number", "integer"):
        low, high = numeric_bounds(leaf)
        return high * 10 + 1
    if t == "boolean":
        return "yes"  # YAML 1.1's true, a string here: refused, not guessed
    if t == "string":
        return "x" * (leaf["maxLength"] + 1)
    return 12345  # an array or an object


def _set(data: dict, path: tuple, value) -> None:
    node = data
    for p in path[:-1]:
        if isinstance(p, int):
            while len(node) <= p:
                node.append({})
            node = node[p]
        else:
            node = node.setdefault(p, [] if isinstance(path[path.index(p) + 1], int) else {})
    node[path[-1]] = value


MUTATIONS = [(kind, path, leaf) for kind, fields in FIELDS.items() for path, leaf in fields]


@pytest.mark.parametrize("kind, path, leaf", MUTATIONS, ids=[f"{k}:{dotted(p)}" for k, p, _ in MUTATIONS])
def test_every_field_refuses_a_bad_value_naming_itself(tmp_path, kind, path, leaf):
    data = base(kind)
    if path[:1] == ("obstacles",):  # the shipped obstacle gives r_s; r_o is its alternative
        data["obstacles"][0].pop("r_s", None) if path[-1] == "r_o" else None
        data["obstacles"][0].setdefault("r_o", 0.3) if path[-1] == "r_s" else None
        if path[-1] == "r_s":
            data["obstacles"][0].pop("r_o")
    if path[:3] == ("qtm", "obstacles", "bodies") and path[-1] != "name":  # a body without a name is refused first
        _set(data, (*path[:-1], "name"), "buoy")
    _set(data, path, _bad_value(leaf))
    f = write(tmp_path, kind, data)
    with pytest.raises(ConfigError) as exc:
        load(kind, f)
    assert exc.value.file == str(f) and exc.value.field.startswith(dotted(path)), str(exc.value)
    assert "\n" not in str(exc.value)


# ----- YAML 1.1 surprises ---------------------------------------------------------------------------

@pytest.mark.parametrize("line, field, message", [
    ("  heading_deg: 1e300", "start.heading_deg", "less than or equal to 360"),  # a float, not YAML 1.1's string
    ("  heading_deg: 1.0e+300", "start.heading_deg", "less than or equal to 360"),
    ("  heading_deg: .nan", "start.heading_deg", "finite"),
    ("  heading_deg: 010", "", "leading zero is ambiguous"),  # not YAML 1.1's octal 8
    ("  heading_deg: 1:30", "start.heading_deg", "valid number"),  # not YAML 1.1's sexagesimal 90
    ("  heading_deg: 1_0", "start.heading_deg", "valid number"),
])
def test_yaml_1_1_surprises_are_read_as_meant_or_refused(tmp_path, line, field, message):
    text = SCENARIO.read_text().replace("start: {position: [0.0, 0.0], heading_deg: 0.0}",
                                        "start:\n  position: [0.0, 0.0]\n" + line)
    text = text.replace("robot: ../robot/mamba.yaml", f"robot: {ROBOT}")
    with pytest.raises(ConfigError) as exc:
        load_mission(write(tmp_path, "scenario", text))
    assert exc.value.field == field and message in exc.value.message, str(exc.value)


def test_an_exponent_float_is_a_number_as_meant(tmp_path):
    text = SCENARIO.read_text().replace("duration_s: 240", "duration_s: 2.4e2").replace(
        "robot: ../robot/mamba.yaml", f"robot: {ROBOT}")
    assert load_mission(write(tmp_path, "scenario", text)).scenario.duration_s == 240.0


@pytest.mark.parametrize("kind", ["scenario", "robot", "lab"])
def test_a_duplicate_key_is_refused_naming_it(tmp_path, kind):
    text = SHIPPED[kind].read_text().replace("\nname: ", "\nname: first\nname: ", 1)
    with pytest.raises(ConfigError) as exc:
        load(kind, write(tmp_path, kind, text))
    assert "duplicate key 'name'" in exc.value.message and "line" in exc.value.message, str(exc.value)


def test_yaml_1_2_booleans_and_merge_keys():
    assert yaml_reader.load("a: yes\nb: true\nc: off") == {"a": "yes", "b": True, "c": "off"}
    assert yaml_reader.load("d: &d {x: 1, y: 2}\ne: {<<: *d, x: 3}")["e"] == {"x": 3, "y": 2}
    assert yaml_reader.load("a: 0o17\nb: 0x1f\nc: -0\nd: 2024-01-01") == {"a": 15, "b": 31, "c": 0, "d": "2024-01-01"}


# ----- alias bombs and deep nesting, in every file ---------------------------------------------------

def _bomb(levels: int = 9) -> str:
    """500 bytes that stand for 9**levels nodes."""
    lines = ['l0: &l0 ["x","x","x","x","x","x","x","x","x"]']
    lines += [f"l{i}: &l{i} [" + ",".join([f"*l{i - 1}"] * 9) + "]" for i in range(1, levels)]
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize("kind, anchor, placed", [
    ("scenario", "\nobstacles:\n", "\nobstacles: *l8\nunused:\n"),
    ("robot", "\nmodules:\n", "\nmodules: *l8\nunused:\n"),
    # all of it inside a free-form mapping, which the schema lets through: only the reader can stop it
    ("lab", "\nzenoh:\n", "\nzenoh:\n  extra:\n" + "".join("    " + line + "\n" for line in _bomb().splitlines())
     + "    bomb: *l8\n"),
])
def test_an_alias_bomb_in_any_file_is_refused_at_once(tmp_path, budget, kind, anchor, placed):
    text = (_bomb() if kind != "lab" else "") + SHIPPED[kind].read_text().replace(anchor, placed, 1)
    text = text.replace("robot: ../robot/mamba.yaml", f"robot: {ROBOT}")
    f = write(tmp_path, kind, text)
    started = time.process_time()
    result = budget.call("support.config_jobs:load_any", kind, str(f)) if kind != "scenario" else \
        budget.call("support.config_jobs:exercise_mission", str(f))
    assert result["file"] == str(f) and "expands to more than" in result["text"], result
    with pytest.raises(ConfigError):
        load(kind, f)
    assert time.process_time() - started < 1.0  # here, in this process: the refusal costs milliseconds


def test_deep_nesting_is_refused(tmp_path):
    with pytest.raises(ConfigError, match="nested deeper than"):
        load_robot(write(tmp_path, "robot", "name: " + "[" * 200 + "]" * 200))


# ----- bounded work ---------------------------------------------------------------------------------

def test_the_plant_step_is_bounded_by_the_robots_stiffest_mode(tmp_path):
    robot = load_robot(ROBOT)
    params = PlantParams.from_robot(robot, step_s=0.01)
    assert stiffest_mode(params) == pytest.approx(117.5, abs=0.5)
    bound = max_stable_step(params)
    assert 0.016 < bound < 0.018
    mission = load_mission(SCENARIO)
    for step, ok in ((0.01, True), (0.02, False)):  # both divide the 20 ms control period
        sim = mission.scenario.sim.model_copy(update={"step_s": step})
        m = mission.with_scenario(mission.scenario.model_copy(update={"sim": sim}))
        if ok:
            Plant.for_mission(m)
        else:
            with pytest.raises(ConfigError, match=r"sim\.step_s: must be at most 0\.017"):
                Plant.for_mission(m)
    # The bound is real: the same plant unchecked blows up on the lab gait at 0.025 s (and holds at 0.01).
    plant = Plant(PlantParams.from_robot(robot, step_s=0.025))
    plant.reset()
    for k in range(40):
        for j in range(1, robot.n_joints + 1):
            plant.set_reference(j, 0.5 * math.sin(1.57 * k * 0.025 + 0.87 * j))
        plant.step(1)
    assert not plant.is_finite() or abs(plant.joint_angles()).max() > 10


@pytest.mark.parametrize("edit, message", [
    ({"sim": {"step_s": 0.015}}, "divide the control period"),
    ({"sim": {"step_s": 0.03}}, "divide the control period"),
    ({"control": {"rate_hz": 200.0}, "duration_s": 14400}, "control ticks"),
    ({"kinematic": {"step_s": 1e-4}, "duration_s": 14400}, "preview steps"),
    ({"kinematic": {"step_s": 0.5, "heading_lag_s": 0.1}}, "heading_lag_s"),
    ({"control": {"rate_hz": 1e-6}}, "greater than or equal to 1"),
    ({"kinematic": {"step_s": 1e-7}}, "greater than or equal to 0.0001"),
    ({"sim": {"step_s": 10}}, "less than or equal to 0.1"),
    ({"duration_s": 1e9}, "less than or equal to 14400"),
])
def test_work_per_run_is_bounded(tmp_path, edit, message):
    data = base("scenario")
    for key, value in edit.items():
        if isinstance(value, dict):
            data.setdefault(key, {}).update(value)
        else:
            data[key] = value
    with pytest.raises(ConfigError) as exc:
        load_mission(write(tmp_path, "scenario", data))
    assert message in str(exc.value)


# ----- generated: every field of all three files -----------------------------------------------------

@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                 HealthCheck.too_slow, HealthCheck.data_too_large])
@given(scenario=document(MODELS["scenario"]), robot=document(MODELS["robot"]), lab=document(MODELS["lab"]),
       valid_files=st.booleans())
def test_any_generated_config_loads_or_is_one_line_error_within_budget(tmp_path_factory, budget, scenario, robot, lab,
                                                                       valid_files):
    """Every field of all three files drawn at once (mostly refused: with 133 fields, one of them is nearly
    always out of bounds); valid configs at their extremes are test_valid_extremes_of_any_fields_run_within_budget."""
    tmp = tmp_path_factory.mktemp("gen")
    files = {"robot": write(tmp, "robot", robot), "lab": write(tmp, "lab", lab)}
    scenario = copy.deepcopy(scenario)
    if valid_files:  # the shipped robot and lab, so that the scenario's own fields get through more often
        scenario.update(robot=str(ROBOT), lab=str(CONFIG_DIR / "lab" / "loopback.yaml"))
    else:
        scenario.update(robot=str(files["robot"]), lab=str(files["lab"]))
    f = write(tmp, "scenario", scenario)
    result = budget.call("support.config_jobs:exercise_mission", str(f))
    if "ok" in result:
        assert result["plant_finite"], result
        return
    assert "\n" not in result["text"]
    kind = {str(f): "scenario", str(files["robot"]): "robot", str(files["lab"]): "lab"}.get(result["file"])
    if kind is not None and result["field"]:
        named = result["field"].replace("[", ".[")
        assert any(named.startswith(name.replace("[0]", "").replace("[", ".[")) or
                   name.startswith(result["field"].split("[")[0]) for name in field_names(kind)) or \
            result["field"] in ("robot", "lab"), result


SCALARS = [(kind, path, leaf) for kind, fields in FIELDS.items() for path, leaf in fields
           if 0 not in path and (leaf.get("type") in ("number", "integer", "boolean") or "enum" in leaf
                                 or any(s.get("type") in ("number", "integer") for s in leaf.get("anyOf", [])))]


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(data=st.data(), chosen=st.lists(st.sampled_from(SCALARS), min_size=1, max_size=4, unique_by=lambda f: f[:2]))
def test_valid_extremes_of_any_fields_run_within_budget(tmp_path_factory, budget, data, chosen):
    """The shipped scenario, robot and lab with up to four fields anywhere within their bounds (edges
    included): it loads (or a cross-field rule refuses it in one line) and the preview, the loop and the
    plant run."""
    tmp = tmp_path_factory.mktemp("extreme")
    docs = {kind: base(kind) for kind in MODELS}
    for kind, path, leaf in chosen:
        _set(docs[kind], path, data.draw(inside(leaf), label=f"{kind}:{dotted(path)}"))
    docs["scenario"].update(robot=str(write(tmp, "robot", docs["robot"])), lab=str(write(tmp, "lab", docs["lab"])))
    f = write(tmp, "scenario", docs["scenario"])
    result = budget.call("support.config_jobs:exercise_mission", str(f))
    if "ok" in result:
        assert result["plant_finite"], result
    else:
        assert result["file"].startswith(str(tmp)) and "\n" not in result["text"], result
