"""Generated invalid configs: one line naming the file and the field, exit 2 from ``run`` and ``demo``.

test_config.py checks every field one at a time; here hypothesis combines wrong types, missing and
unknown keys, missing robot and lab files and arbitrary edits of the YAML text, and hostile
texts that made the loader raise something else than ConfigError (found while writing its atheris
target, tests/fuzz/config_yaml.py). The config format has no include mechanism: a
scenario names one robot and one lab file, and those name no further config files, so there is no
circular reference to test.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mamba_core.config import CONFIG_DIR, ConfigError, Mission, load_mission, load_robot
from mamba_core.config.scenario import MAX_SIM_FAULTS, ScenarioConfig, SimFault
from mamba_hil.cli import main
from mamba_vocabulary import SimFaultKind
from test_config import dotted, leaves, mutate, required, scenario_data

BASE = scenario_data()
LEAVES = [leaf for leaf, _ in leaves(BASE)]
MAPPINGS = sorted({leaf[:-1] for leaf in LEAVES}, key=str)
REQUIRED = [leaf for leaf in LEAVES if required(ScenarioConfig, leaf) and leaf[-1] != "r_s"]
NOT_A_NUMBER = st.one_of(st.text(min_size=1, max_size=8).filter(lambda t: t.strip()), st.lists(st.text(max_size=3),
                                                                                               min_size=3, max_size=3),
                         st.dictionaries(st.text(min_size=1, max_size=3), st.integers(), min_size=1, max_size=2))
NOT_A_STRING = st.one_of(st.integers(), st.floats(allow_nan=False), st.lists(st.integers(), min_size=1, max_size=3))


def _wrong_type(leaf: tuple):
    node = BASE
    for p in leaf:
        node = node[p]
    return NOT_A_STRING if isinstance(node, str) else NOT_A_NUMBER


# One edit each: (description, the edit, the field the error must name).
edits = st.one_of(
    st.builds(lambda leaf, key: (lambda d: mutate(d, leaf + (key,), 1), dotted(leaf + (key,))),
              st.sampled_from(MAPPINGS), st.from_regex(r"[a-z_]{1,12}", fullmatch=True).filter(
                  lambda k: k not in {p for leaf in LEAVES for p in leaf if isinstance(p, str)})),
    st.builds(lambda leaf: (lambda d: mutate(d, leaf, delete=True), dotted(leaf)), st.sampled_from(REQUIRED)),
    st.sampled_from([leaf for leaf in LEAVES if leaf[-1] not in ("name", "description")]).flatmap(
        lambda leaf: _wrong_type(leaf).map(lambda v: (lambda d: mutate(d, leaf, v), dotted(leaf)))),
    st.sampled_from(["robot", "lab"]).map(lambda key: (lambda d: d.update({key: f"no-such-{key}.yaml"}), key)),
)


def write(tmp_path: Path, data) -> Path:
    f = tmp_path / "scenario.yaml"
    f.write_text(data if isinstance(data, str) else yaml.safe_dump(data))
    return f


def assert_one_line_error(f: Path, field: str | None, capsys, in_file: Path | None = None) -> None:
    """load_mission, ``run --config`` and ``demo --scenario`` all refuse ``f`` in one line naming
    ``field`` of ``in_file`` (default: ``f``)."""
    with pytest.raises(ConfigError) as exc:
        load_mission(f)
    assert exc.value.file == str(in_file or f) and "\n" not in str(exc.value)
    if field is not None:
        assert exc.value.field.startswith(field), str(exc.value)
    capsys.readouterr()
    for argv in (["run", "--config", str(f)], ["demo", "--scenario", str(f), "--out", str(f.parent / "runs")]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and str(exc.value) in err and "Traceback" not in err, err
    assert not (f.parent / "runs").exists()


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(edits, min_size=1, max_size=3, unique_by=lambda edit: edit[1]))
def test_generated_invalid_configs_are_one_line_errors_and_exit_2(tmp_path, capsys, chosen):
    data = scenario_data()
    for edit, _ in chosen:
        edit(data)
    fields = {field for _, field in chosen}
    f = write(tmp_path, data)
    with pytest.raises(ConfigError) as exc:
        load_mission(f)
    assert any(exc.value.field.startswith(field) for field in fields), (str(exc.value), fields)
    assert_one_line_error(f, None, capsys)


TEXT = yaml.safe_dump(BASE)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.integers(0, len(TEXT)), st.integers(0, 40), st.text(max_size=12))
def test_any_edit_of_the_yaml_text_is_a_mission_or_a_one_line_error(tmp_path, cut, drop, insert):
    f = write(tmp_path, TEXT[:cut] + insert + TEXT[cut + drop:])
    try:
        assert isinstance(load_mission(f), Mission)
    except ConfigError as exc:
        assert "\n" not in str(exc) and str(exc).startswith(f"{exc.file}: {exc.field or '<top level>'}: ")


def _with(**changes) -> str:
    """The base scenario as YAML text with some top-level keys changed."""
    return yaml.safe_dump({**BASE, **changes})


LONG = "r" * 300 + ".yaml"


@pytest.mark.parametrize("text, field, in_file", [
    ("path: " + "[" * 700, "", None),  # PyYAML recursed out of the stack: RecursionError
    (TEXT.replace("seed: 7", "seed: " + "9" * 4301), "", None),  # ValueError: beyond the integer digit limit
    (_with(robot="~no_such_user_here/robot.yaml"), "robot", None),  # RuntimeError from expanduser
    (_with(robot="robot\0.yaml"), "robot", None),  # ValueError: embedded null byte
    (_with(robot=LONG), "", LONG),  # OSError (file name too long) from exists()
    (_with(**{"bad\nkey": 1}), "'bad\\nkey'", None),  # the key's newline made the error two lines
    (_with(lab="no-such-lab.yaml"), "lab", None),
])
def test_hostile_texts_are_one_line_errors(tmp_path, capsys, text, field, in_file):
    assert_one_line_error(write(tmp_path, text), field, capsys, in_file and tmp_path / in_file)


# ----- sim.faults: rehearsed faults (issue 23 section 4) -----------------------------------------

_ROBOT = load_robot(CONFIG_DIR / "robot" / "mamba.yaml")
HORIZONTAL = sorted(m.node_id for m in _ROBOT.modules if m.axis == "horizontal")
VERTICAL = sorted(m.node_id for m in _ROBOT.modules if m.axis == "vertical")
ABSENT = sorted(set(range(1, 32)) - {m.node_id for m in _ROBOT.modules})
DURATION_S = float(BASE["duration_s"])
VALUES = {"rad": st.floats(-6.0, 6.0).filter(lambda v: abs(v) > 1e-3), "m": st.floats(-1000.0, 1000.0).filter(lambda v: v),
          "s": st.floats(1e-3, 600.0)}


@st.composite
def valid_faults(draw, kinds=tuple(SimFaultKind)):
    kind = draw(st.sampled_from(kinds))
    fault = {"at_s": draw(st.floats(0.0, DURATION_S)), "kind": kind.value}
    if kind.target == "module":
        fault["node"] = draw(st.sampled_from(HORIZONTAL if kind.horizontal else HORIZONTAL + VERTICAL))
    if kind.unit is not None:
        fault["value"] = draw(VALUES[kind.unit])
    return fault


def _spoil(draw, fault: dict) -> tuple[dict, str]:
    """One way ``fault`` becomes one the loader refuses, and the field of the entry it must name."""
    kind = SimFaultKind(fault["kind"])
    ways = ["kind", "at_s", "key"] + (["no_node", "absent_node"] if kind.target == "module" else ["node"])
    ways += ["vertical"] if kind.horizontal else []
    ways += ["no_value"] + (["bad_length"] if kind.unit == "s" else []) if kind.unit is not None else ["value"]
    way = draw(st.sampled_from(ways))
    fault = dict(fault)
    if way == "kind":
        fault["kind"] = draw(st.text(min_size=1, max_size=12).filter(lambda t: t not in set(SimFaultKind)))
        return fault, "kind"
    if way == "at_s":
        fault["at_s"] = draw(st.floats(DURATION_S, 4 * 3600.0, exclude_min=True))
        return fault, "at_s"
    if way == "key":
        key = draw(st.from_regex(r"[a-z_]{1,10}", fullmatch=True).filter(lambda k: k not in SimFault.model_fields))
        fault[key] = 1
        return fault, key
    if way == "no_node":
        del fault["node"]
    elif way == "absent_node":
        fault["node"] = draw(st.sampled_from(ABSENT))
    elif way == "vertical":
        fault["node"] = draw(st.sampled_from(VERTICAL))
    elif way == "node":
        fault["node"] = draw(st.sampled_from(HORIZONTAL))
    if way in ("no_node", "absent_node", "vertical", "node"):
        return fault, "node"
    if way == "no_value":
        del fault["value"]
    elif way == "bad_length":
        fault["value"] = draw(st.one_of(st.floats(-600.0, 0.0), st.floats(600.0, 1e6, exclude_min=True)))
    else:
        fault["value"] = draw(VALUES["s"])
    return fault, "value"


@st.composite
def spoiled_lists(draw):
    faults = draw(st.lists(valid_faults(), max_size=3))
    bad, field = _spoil(draw, draw(valid_faults()))
    k = draw(st.integers(0, len(faults)))
    faults.insert(k, bad)
    return faults, f"sim.faults[{k}].{field}"


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(spoiled_lists())
def test_a_spoiled_sim_fault_is_a_one_line_error_naming_its_field(tmp_path, capsys, case):
    faults, field = case
    data = scenario_data()
    data.setdefault("sim", {})["faults"] = faults
    assert_one_line_error(write(tmp_path, data), field, capsys)


@settings(max_examples=40, deadline=None)
@given(st.lists(valid_faults(), max_size=MAX_SIM_FAULTS))
def test_valid_sim_faults_load_as_written(faults):
    data = scenario_data()
    data.setdefault("sim", {})["faults"] = faults
    with tempfile.TemporaryDirectory() as folder:
        mission = load_mission(write(Path(folder), data))
    loaded = [f.model_dump(mode="json", exclude_none=True) for f in mission.scenario.sim.faults]
    assert loaded == [{k: float(v) if k in ("at_s", "value") else v for k, v in f.items()} for f in faults]


def test_sim_faults_are_bounded_in_number(tmp_path, capsys):
    data = scenario_data()
    data.setdefault("sim", {})["faults"] = [{"at_s": 1.0, "kind": "mocap_yaw_flip"}] * (MAX_SIM_FAULTS + 1)
    assert_one_line_error(write(tmp_path, data), "sim.faults", capsys)
