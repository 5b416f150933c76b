"""Names from config files are one line of visible text: any unicode name (hypothesis) either loads as
it is, without a control or format character, or is refused in one line naming the file and the field,
and that line itself shows no control character of the name or of the file's name."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from mamba_core.config import CONFIG_DIR, ConfigError, load_lab, load_mission, load_robot
from mamba_core.visible_text import first_hidden, visible
from support.hostile_text import FORGED, names, yaml_quoted

ROBOT = CONFIG_DIR / "robot" / "mamba.yaml"
PLACE = "name_goes_here"


def _write(f: Path, data: dict, name: str | None) -> Path:
    f.write_text(yaml.safe_dump(data).replace(PLACE, yaml_quoted(name) if name is not None else PLACE))
    return f


def _scenario(tmp_path: Path, name: str | None = None, obstacle_name: str | None = None,
              description: str | None = None) -> Path:
    data = yaml.safe_load((CONFIG_DIR / "scenarios" / "fig7.yaml").read_text())
    data["robot"] = str(ROBOT)
    text = name if name is not None else obstacle_name if obstacle_name is not None else description
    if name is not None:
        data["name"] = PLACE
    if obstacle_name is not None:
        data["obstacles"][0]["name"] = PLACE
    if description is not None:
        data["description"] = PLACE
    return _write(tmp_path / "scenario.yaml", data, text)


def _robot(tmp_path: Path, name: str) -> Path:
    data = yaml.safe_load(ROBOT.read_text())
    data["name"] = PLACE
    return _write(tmp_path / "robot.yaml", data, name)


def _lab(tmp_path: Path, name: str, section: str, key: str) -> Path:
    return _write(tmp_path / "lab.yaml", {section: {key: PLACE}}, name)


CASES = {  # where a name goes -> (the file holding it, its loader, the field, what the loaded name is)
    "scenario name": (lambda p, n: _scenario(p, name=n), load_mission, "name", lambda m: m.scenario.name),
    "obstacle name": (lambda p, n: _scenario(p, obstacle_name=n), load_mission, "obstacles[0].name",
                      lambda m: m.scenario.obstacles[0].name),
    "robot name": (_robot, load_robot, "name", lambda r: r.name),
    "QTM body": (lambda p, n: _lab(p, n, "qtm", "body"), load_lab, "qtm.body", lambda lab: lab.qtm.body),
    "QTM host": (lambda p, n: _lab(p, n, "qtm", "host"), load_lab, "qtm.host", lambda lab: lab.qtm.host),
    "CAN channel": (lambda p, n: _lab(p, n, "can", "channel"), load_lab, "can.channel", lambda lab: lab.can.channel),
}


@pytest.mark.parametrize("case", CASES)
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(name=names())
@example(name=FORGED)
@example(name="obstacle \u202eevil")
def test_a_name_loads_as_it_is_or_is_refused_in_one_visible_line(tmp_path, case, name):
    write, load, field, loaded = CASES[case]
    f = write(tmp_path, name)
    try:
        config = load(f)
    except ConfigError as exc:
        text = str(exc)
        assert first_hidden(text) is None and text.startswith(f"{f}: {field}: "), text
        assert first_hidden(name) is not None, text  # refused for that alone: the names are short enough
        return
    assert first_hidden(name) is None, repr(name)
    assert loaded(config) == name


def test_the_refusal_says_which_character(tmp_path):
    with pytest.raises(ConfigError) as caught:
        load_mission(_scenario(tmp_path, name=FORGED))
    assert str(caught.value) == (f"{tmp_path / 'scenario.yaml'}: name: must be one line of visible text, but "
                                 "character 2 is U+000A (a control or format character)")


def test_a_description_may_span_lines_and_is_escaped_where_shown(tmp_path):
    """Free text that is no name keeps its lines in the file; :func:`visible` is how it is shown."""
    mission = load_mission(_scenario(tmp_path, description="first line\nsecond \x1b[31mline"))
    assert mission.scenario.description == "first line\nsecond \x1b[31mline"
    assert visible(mission.scenario.description) == "first line\\nsecond \\x1b[31mline"
    assert visible(mission.scenario.description, keep="\n") == "first line\nsecond \\x1b[31mline"


def test_a_file_name_with_a_newline_is_named_in_one_line(tmp_path):
    f = _scenario(tmp_path).rename(tmp_path / "evil\nname.yaml")  # a valid file of a name with a newline
    mission = load_mission(f)
    with pytest.raises(ConfigError) as caught:
        load_mission(_scenario(tmp_path, name=FORGED).rename(tmp_path / "evil\x1b[2Kname.yaml"))
    assert "\n" not in str(caught.value) and "\x1b" not in str(caught.value) and "evil\\x1b[2Kname" in str(caught.value)
    assert mission.scenario_path.name == "evil\nname.yaml"


@given(text=st.text())
def test_visible_text_has_no_hidden_character_and_leaves_the_rest_alone(text):
    shown = visible(text)
    assert first_hidden(shown) is None
    if first_hidden(text) is None:
        assert shown == text
    assert visible(text, keep="\n").count("\n") == text.count("\n")
