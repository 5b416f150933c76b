"""A misspelt key is named first, as unknown, with the closest key the schema allows there: every key
of every section of the three file types (walked from the models' JSON Schema), misspelt by one
edit (hypothesis), in an otherwise valid file. A misspelt required key is also a missing one; the
missing one must not hide the cause (``guidance.mode1.k_tran: required field is missing``)."""

from __future__ import annotations

import difflib
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mamba_core.config import CONFIG_DIR, ConfigError, load_lab, load_mission, load_robot
from support.config_schema import MODELS, _nullable, _resolve

ROBOT = CONFIG_DIR / "robot" / "mamba.yaml"
SHIPPED = {"scenario": CONFIG_DIR / "scenarios" / "fig7.yaml", "robot": ROBOT, "lab": CONFIG_DIR / "lab" / "mclab.yaml"}
LOAD = {"scenario": load_mission, "robot": load_robot, "lab": load_lab}
LETTERS = "abcdefghijklmnopqrstuvwxyz_0123456789"


def sections(schema: dict, root: dict | None = None, prefix: tuple = ()) -> Iterator[tuple[tuple, list[str]]]:
    """(path of a mapping, the keys it allows) for every mapping of the schema; a list of mappings at [0]."""
    root = root or schema
    node, _ = _nullable(schema, root)
    if node.get("type") == "object" and "properties" in node:
        yield prefix, sorted(node["properties"])
        for name, sub in node["properties"].items():
            yield from sections(sub, root, prefix + (name,))
    elif node.get("type") == "array" and "properties" in _resolve(node.get("items", {}), root):
        yield from sections(node["items"], root, prefix + (0,))


CASES = [(kind, path, key, keys) for kind, model in MODELS.items()
         for path, keys in sections(model.model_json_schema()) for key in keys]


def misspelt(key: str) -> st.SearchStrategy[str]:
    """``key`` after one edit: a letter dropped, added, replaced, two swapped, or one in the other case."""
    n = len(key)
    at, gap, letter = st.integers(0, n - 1), st.integers(0, n), st.sampled_from(LETTERS)
    edits = [
        at.map(lambda k: key[:k] + key[k + 1:]),
        st.tuples(gap, letter).map(lambda t: key[:t[0]] + t[1] + key[t[0]:]),
        st.tuples(at, letter).map(lambda t: key[:t[0]] + t[1] + key[t[0] + 1:]),
        at.map(lambda k: key[:k] + key[k].swapcase() + key[k + 1:]),
    ]
    if n >= 2:
        edits.append(st.integers(0, n - 2).map(lambda k: key[:k] + key[k + 1] + key[k] + key[k + 2:]))
    return st.one_of(edits)


def base(kind: str) -> dict:
    data = yaml.safe_load(SHIPPED[kind].read_text())
    if kind == "scenario":
        data["robot"] = str(ROBOT)
    return data


def dotted(path: tuple) -> str:
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else ("." if out else "") + p
    return out


def place(data: dict, path: tuple) -> dict:
    """The mapping at ``path`` in ``data``, made (empty) where the file leaves it out."""
    node = data
    for part, after in zip(path, path[1:] + (None,), strict=False):  # () for the top: no part
        fresh: object = [] if isinstance(after, int) else {}
        if isinstance(part, int):
            if not node:
                node.append({})
            node = node[part]
        else:
            if node.get(part) is None:
                node[part] = fresh
            node = node[part]
    return node


def test_every_section_of_every_file_is_walked():
    paths = {(kind, dotted(path)) for kind, path, _, _ in CASES}
    assert {("scenario", "guidance.mode1"), ("scenario", "obstacles[0]"), ("scenario", "sim.mocap"),
            ("robot", ""), ("lab", "zenoh.access_control.commanders"), ("lab", "qtm")} <= paths
    assert len(CASES) > 150


@pytest.mark.parametrize("kind, path, key, keys", CASES, ids=[f"{c[0]}:{dotted(c[1] + (c[2],))}" for c in CASES])
@settings(max_examples=2, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_a_misspelt_key_is_named_as_unknown_with_the_closest_key(tmp_path: Path, kind, path, key, keys, data):
    wrong = data.draw(misspelt(key).filter(lambda k: k and k not in keys), label="misspelt")
    doc = base(kind)
    section = place(doc, path)
    section[wrong] = section.pop(key, 1)
    f = tmp_path / f"{kind}.yaml"
    f.write_text(yaml.safe_dump(doc, sort_keys=False))
    with pytest.raises(ConfigError) as caught:
        LOAD[kind](f)
    err = caught.value
    assert err.file == str(f) and "\n" not in str(err)
    assert err.field == dotted(path + (wrong,)), str(err)
    assert err.message.startswith("unknown key"), str(err)
    suggested = err.message.partition("did you mean '")[2].partition("'?")[0]
    # one edit of a key of two or more letters always has a suggestion: the key itself, or one as close
    assert suggested or len(key) < 2, str(err)
    if suggested:
        assert suggested in keys, str(err)
        ratio = difflib.SequenceMatcher(None, wrong, suggested).ratio()
        assert suggested.lower() == wrong.lower() or ratio >= difflib.SequenceMatcher(None, wrong, key).ratio(), str(err)


def test_the_issue_s_k_trans(tmp_path):
    f = tmp_path / "fig7.yaml"
    f.write_text(yaml.safe_dump(base("scenario")).replace("k_tran:", "k_trans:"))
    with pytest.raises(ConfigError) as caught:
        load_mission(f)
    assert str(caught.value).startswith(f"{f}: guidance.mode1.k_trans: unknown key (did you mean 'k_tran'?)")


def test_a_key_like_no_other_is_unknown_without_a_suggestion(tmp_path):
    f = tmp_path / "fig7.yaml"
    f.write_text(yaml.safe_dump({**base("scenario"), "zzzzqqqq": 1}))
    with pytest.raises(ConfigError) as caught:
        load_mission(f)
    assert caught.value.field == "zzzzqqqq" and caught.value.message == "unknown key"
