"""Every invalid, missing or unknown config field gives one clear error naming the file and the field."""

import os
import subprocess
import sys

import pytest
import yaml

from mamba_core.config import CONFIG_DIR, ConfigError, load_lab, load_mission, load_robot
from mamba_core.config.lab import LabConfig
from mamba_core.config.loader import MAX_CONFIG_BYTES
from mamba_core.config.robot import RobotConfig
from mamba_core.config.scenario import ScenarioConfig

ROBOT = CONFIG_DIR / "robot" / "mamba.yaml"
SCENARIO = CONFIG_DIR / "scenarios" / "fig7.yaml"
LAB = CONFIG_DIR / "lab" / "loopback.yaml"


def leaves(data, prefix=()):
    """(path, value) for every leaf of a YAML mapping; list items as indices."""
    if isinstance(data, dict):
        for k, v in data.items():
            yield from leaves(v, prefix + (k,))
    elif isinstance(data, list) and data and isinstance(data[0], dict):
        for i, v in enumerate(data):
            yield from leaves(v, prefix + (i,))
    else:
        yield prefix, data


def dotted(path):
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else ("." if out else "") + p
    return out


def mutate(data, path, value=None, delete=False):
    node = data
    for p in path[:-1]:
        node = node.setdefault(p, {}) if isinstance(node, dict) else node[p]
    if delete:
        del node[path[-1]]
    else:
        node[path[-1]] = value


def write(tmp_path, name, data):
    f = tmp_path / name
    f.write_text(yaml.safe_dump(data))
    return f


def scenario_data():
    data = yaml.safe_load(SCENARIO.read_text())
    data["robot"] = str(ROBOT)
    return data


FILES = {
    "robot": (ROBOT, RobotConfig, load_robot),
    "lab": (LAB, LabConfig, load_lab),
    "scenario": (SCENARIO, ScenarioConfig, lambda f: load_mission(f)),
}


def cases(skip_modules=False):
    for kind, (path, _, _) in FILES.items():
        data = scenario_data() if kind == "scenario" else yaml.safe_load(path.read_text())
        for leaf, value in leaves(data):
            if skip_modules and leaf[0] == "modules" and leaf[1] > 0:
                continue  # the module entries all have the same shape: the first stands for them
            yield pytest.param(kind, leaf, value, id=f"{kind}:{dotted(leaf)}")


def required(model, path):
    """Whether the field at ``path`` has no default (walking nested models)."""
    for p in path:
        if isinstance(p, int):
            continue
        field = model.model_fields[p]
        if p == path[-1] or not isinstance(p, str):
            return field.is_required()
        ann = field.annotation
        args = getattr(ann, "__args__", ())
        model = next((a for a in (ann, *args) if isinstance(a, type) and hasattr(a, "model_fields")), None)
        if model is None:
            return field.is_required()
    return False


@pytest.mark.parametrize("kind, leaf, value", list(cases()))
def test_wrong_type_names_file_and_field(tmp_path, kind, leaf, value):
    path, model, load = FILES[kind]
    data = scenario_data() if kind == "scenario" else yaml.safe_load(path.read_text())
    bad = {"text"} if isinstance(value, str) else "not-a-number"  # a set dumps as a YAML mapping
    mutate(data, leaf, {"bogus": 1} if isinstance(value, str) else bad)
    f = write(tmp_path, f"{kind}.yaml", data)
    with pytest.raises(ConfigError) as exc:
        load(f)
    assert exc.value.file == str(f)
    assert exc.value.field.startswith(dotted(leaf)), str(exc.value)
    assert "\n" not in str(exc.value)


@pytest.mark.parametrize("kind, leaf, value", list(cases(skip_modules=True)))
def test_missing_field(tmp_path, kind, leaf, value):
    path, model, load = FILES[kind]
    data = scenario_data() if kind == "scenario" else yaml.safe_load(path.read_text())
    mutate(data, leaf, delete=True)
    f = write(tmp_path, f"{kind}.yaml", data)
    if leaf[0] == "obstacles" and leaf[-1] == "r_s":  # r_s and r_o: exactly one must be given
        with pytest.raises(ConfigError) as exc:
            load(f)
        assert exc.value.field == dotted(leaf[:-1]) and "exactly one of r_s and r_o" in exc.value.message
    elif required(model, leaf):
        with pytest.raises(ConfigError) as exc:
            load(f)
        assert exc.value.field == dotted(leaf)
        assert "missing" in exc.value.message
    else:
        load(f)  # an optional field falls back to its default


@pytest.mark.parametrize("kind", FILES)
def test_unknown_key_at_every_level_is_an_error(tmp_path, kind):
    path, _, load = FILES[kind]
    base = scenario_data() if kind == "scenario" else yaml.safe_load(path.read_text())
    mappings = {leaf[:-1] for leaf, _ in leaves(base)}
    assert len(mappings) > 2
    for parent in mappings:
        data = scenario_data() if kind == "scenario" else yaml.safe_load(path.read_text())
        node = data
        for p in parent:
            node = node[p]
        node["surprise_key"] = 1
        f = write(tmp_path, f"{kind}.yaml", data)
        with pytest.raises(ConfigError) as exc:
            load(f)
        assert exc.value.field == dotted(parent + ("surprise_key",))
        assert exc.value.message == "unknown key"


@pytest.mark.parametrize(
    "leaf, value, words",
    [
        (("duration_s",), -1.0, "greater than or equal to 1"),
        (("seed",), -3, "greater than or equal to 0"),
        (("heading", "phi0_max_deg"), 120.0, "less than or equal to 90"),
        (("guidance", "mode1", "k_tran"), 0.0, "greater than or equal to 0.0001"),
        (("path", "waypoints"), [[0.0, 0.0]], "at least 2"),
        (("path", "waypoints"), [[0.0, 0.0], [0.0, 0.0]], "zero-length"),
        (("obstacles",), [{"center": [1.0, 1.0]}], "exactly one of r_s and r_o"),
        (("obstacles",), [{"center": [1.0, 1.0], "r_s": 1.0, "r_m": 0.5}], "greater than r_s"),
        (("start", "position"), [1.0], "must be a list of 2 numbers"),
        (("gait", "omega_deg_s"), float("inf"), "finite"),
        (("sim", "mocap", "dropout_probability"), 1.5, "less than or equal to 1"),
        (("control",), {"pose_timeout_s": 2.0, "pose_lost_timeout_s": 1.0}, "greater than pose_timeout_s"),
    ],
)
def test_out_of_range_scenario_values(tmp_path, leaf, value, words):
    data = scenario_data()
    mutate(data, leaf, value)
    f = write(tmp_path, "s.yaml", data)
    with pytest.raises(ConfigError) as exc:
        load_mission(f)
    assert words in exc.value.message
    assert str(f) in str(exc.value)


@pytest.mark.parametrize(
    "edit, words",
    [
        (lambda d: d["modules"].append({"node_id": 1, "axis": "vertical", "joint": 1}), "node_id 1 is used more"),
        (lambda d: d["modules"].pop(0), "joint 1 has no horizontal module"),
        (lambda d: d["modules"].append({"node_id": 30, "axis": "horizontal", "joint": 12}), "joint > 9"),
        (lambda d: d["joints"].update(limit_deg=0), "greater than or equal to 0.1"),
        (lambda d: d["links"].update(count=1), "greater than or equal to 2"),
    ],
)
def test_robot_module_table_is_checked(tmp_path, edit, words):
    data = yaml.safe_load(ROBOT.read_text())
    edit(data)
    with pytest.raises(ConfigError) as exc:
        load_robot(write(tmp_path, "r.yaml", data))
    assert words in str(exc.value)


def test_broken_yaml_and_missing_files(tmp_path):
    f = tmp_path / "broken.yaml"
    f.write_text("path: [1, 2\nstart: {")
    with pytest.raises(ConfigError, match="invalid YAML: line"):
        load_mission(f)
    with pytest.raises(ConfigError, match="file not found"):
        load_mission(tmp_path / "nope.yaml")
    data = scenario_data()
    data["robot"] = "missing-robot.yaml"
    with pytest.raises(ConfigError) as exc:
        load_mission(write(tmp_path, "s.yaml", data))
    assert exc.value.field == "robot" and "not found" in exc.value.message
    f.write_text("- just\n- a list\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_mission(f)


@pytest.mark.parametrize("kind", ["device", "directory", "fifo", "huge file"])
def test_a_config_path_that_is_no_config_file_is_refused_without_reading_it_through(tmp_path, kind):
    data = scenario_data()
    if kind == "device":
        data["robot"] = "/dev/zero"  # would be read forever
        words = "not a regular file"
    elif kind == "directory":
        data["robot"] = str(tmp_path)
        words = "not a regular file"
    elif kind == "fifo":
        os.mkfifo(tmp_path / "pipe.yaml")  # opening it would wait for a writer
        data["robot"] = str(tmp_path / "pipe.yaml")
        words = "not a regular file"
    else:
        (tmp_path / "huge.yaml").write_bytes(b"# " + b"x" * MAX_CONFIG_BYTES + b"\n")
        data["robot"] = str(tmp_path / "huge.yaml")
        words = "larger than"
    with pytest.raises(ConfigError) as exc:
        load_mission(write(tmp_path, "s.yaml", data))
    assert words in exc.value.message and exc.value.file == data["robot"]


def test_degrees_in_yaml_radians_inside():
    m = load_mission(SCENARIO)
    assert m.scenario.heading.phi0_max_rad == pytest.approx(0.3490658504)
    assert m.scenario.gait.omega_rad_s == pytest.approx(1.5707963268)
    assert m.robot.joints.limit_rad == pytest.approx(1.0471975512)


def test_r_o_gives_remark_4_safe_radius(tmp_path):
    data = scenario_data()
    data["obstacles"] = [{"center": [5.0, 0.0], "r_o": 0.3}]
    m = load_mission(write(tmp_path, "s.yaml", data))
    assert m.obstacles[0].r_s == pytest.approx(0.3 + 10 * 0.14 / 2)
    assert m.obstacles[0].r_m == pytest.approx(m.obstacles[0].r_s + 1.5)


def test_cli_reports_a_bad_config_in_one_line_without_traceback(tmp_path):
    data = scenario_data()
    data["guidance"]["mode1"]["k_tran"] = "fast"
    f = write(tmp_path, "bad.yaml", data)
    out = subprocess.run([sys.executable, "-m", "mamba_hil.cli", "kinematic", "--scenario", str(f)],
                         capture_output=True, text=True)
    assert out.returncode == 2
    assert "Traceback" not in out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "guidance.mode1.k_tran" in lines[0] and str(f) in lines[0]
