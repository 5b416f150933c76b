"""The config schema as data: every field of the three file types, walked from the pydantic models'
JSON Schema (not from the fields the shipped YAML happens to use), and hypothesis strategies that
draw a value for each field from its declared type and bounds, hostile values included."""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

from hypothesis import strategies as st

from mamba_core.config.lab import LabConfig
from mamba_core.config.robot import RobotConfig
from mamba_core.config.scenario import ScenarioConfig

MODELS = {"scenario": ScenarioConfig, "robot": RobotConfig, "lab": LabConfig}
HOSTILE_NUMBERS = (math.nan, math.inf, -math.inf, 1e300, -1e300, 10**400, "1e300", True, None)


def _resolve(schema: dict, root: dict) -> dict:
    while "$ref" in schema:
        schema = root["$defs"][schema["$ref"].rsplit("/", 1)[-1]]
    return schema


def _nullable(schema: dict, root: dict) -> tuple[dict, bool]:
    if "anyOf" in schema:
        options = [_resolve(s, root) for s in schema["anyOf"]]
        real = [s for s in options if s.get("type") != "null"]
        return (real[0] if len(real) == 1 else {"anyOf": real}), len(real) < len(options)
    return _resolve(schema, root), False


def leaves(schema: dict, root: dict | None = None, prefix: tuple = ()) -> Iterator[tuple[tuple, dict]]:
    """(path, leaf schema) for every field; a list of objects contributes its item's fields at [0]."""
    root = root or schema
    node, _ = _nullable(schema, root)
    if node.get("type") == "object" and "properties" in node:
        for name, sub in node["properties"].items():
            yield from leaves(sub, root, prefix + (name,))
    elif node.get("type") == "array" and "items" in node and "properties" in _resolve(node["items"], root):
        yield from leaves(node["items"], root, prefix + (0,))
    else:
        yield prefix, node


def all_fields() -> dict[str, list[tuple[tuple, dict]]]:
    return {kind: list(leaves(model.model_json_schema())) for kind, model in MODELS.items()}


def numeric_bounds(leaf: dict) -> tuple[float | None, float | None]:
    low = leaf.get("minimum", leaf.get("exclusiveMinimum"))
    high = leaf.get("maximum", leaf.get("exclusiveMaximum"))
    return low, high


def _bounds_or_wide(leaf: dict) -> tuple[float, float]:
    """The bounds, or +-1e300 where one is missing (so that the strategies still build and the
    bounded-schema test is the one that names the field)."""
    low, high = numeric_bounds(leaf)
    return (-1e300 if low is None else low), (1e300 if high is None else high)


# ----- strategies -----------------------------------------------------------------------------------

def _number(leaf: dict) -> st.SearchStrategy:
    low, high = _bounds_or_wide(leaf)
    integer = leaf.get("type") == "integer"
    if integer:
        inside = st.integers(int(low), int(high))
        edges = [int(low), int(high), int(low) - 1, int(high) + 1]
    else:
        inside = st.floats(low, high, allow_nan=False, allow_infinity=False,
                           exclude_min="exclusiveMinimum" in leaf, exclude_max="exclusiveMaximum" in leaf)
        edges = [low, high, math.nextafter(low, -math.inf), math.nextafter(high, math.inf), low - 1.0, high * 10 + 1]
    return st.one_of(inside, inside, st.sampled_from(edges), st.sampled_from(HOSTILE_NUMBERS), st.text(max_size=6))


def value_for(leaf: dict, root: dict) -> st.SearchStrategy:
    """A value for one leaf field: mostly valid, often on or just beyond a bound, sometimes hostile."""
    leaf, nullable = _nullable(leaf, root)
    if "anyOf" in leaf:
        base = st.one_of([value_for(s, root) for s in leaf["anyOf"]])
    elif "enum" in leaf or "const" in leaf:
        choices = leaf.get("enum", [leaf.get("const")])
        base = st.one_of(st.sampled_from(choices), st.sampled_from(["", "STOP", 1, None]))
    else:
        kind = leaf.get("type")
        if kind in ("number", "integer"):
            base = _number(leaf)
        elif kind == "boolean":
            base = st.one_of(st.booleans(), st.booleans(), st.sampled_from(["yes", "on", 1, None]))
        elif kind == "string":
            limit = leaf.get("maxLength", 64)
            base = st.one_of(st.text(max_size=min(limit, 20)), st.just("x" * (limit + 1)), st.integers())
        elif kind == "array" and "prefixItems" in leaf:  # a vector [x, y(, z)]
            items = [value_for(s, root) for s in leaf["prefixItems"]]
            base = st.one_of(st.tuples(*items).map(list), st.lists(st.floats(-1, 1), max_size=4))
        elif kind == "array":
            item = leaf.get("items", {})
            high = leaf.get("maxItems", 8)
            base = st.one_of(st.lists(value_for(item, root), min_size=leaf.get("minItems", 0), max_size=min(high, 4)),
                             st.just(["x"] * (high + 1)))
        elif kind == "object":  # a free-form mapping (zenoh.extra)
            base = st.dictionaries(st.text(min_size=1, max_size=8), st.integers(), max_size=3)
        else:
            base = st.none()
    return st.one_of(base, st.none()) if nullable else base


def document(model: type, root: dict | None = None, schema: dict | None = None, missing: bool = True) -> st.SearchStrategy:
    """A whole file: every field of ``model`` drawn by :func:`value_for`, objects nested, lists of
    objects of 0..3 items; ``missing`` sometimes leaves a field out (required ones included)."""
    root = root or model.model_json_schema()
    node, _ = _nullable(schema or root, root)
    fields = {}
    for name, sub in node.get("properties", {}).items():
        inner, nullable = _nullable(sub, root)
        if inner.get("type") == "object" and "properties" in inner:
            strategy = document(model, root, inner, missing)
        elif inner.get("type") == "array" and "properties" in _resolve(inner.get("items", {}), root):
            strategy = st.lists(document(model, root, inner["items"], missing),
                                min_size=inner.get("minItems", 0), max_size=min(inner.get("maxItems", 3), 3))
        else:
            strategy = value_for(sub, root)
        fields[name] = st.one_of(strategy, st.none()) if nullable and inner.get("type") == "object" else strategy
    drop = st.frozensets(st.sampled_from(sorted(fields)), max_size=2) if missing and fields else st.just(frozenset())
    return st.tuples(st.fixed_dictionaries(fields), drop).map(lambda fd: {k: v for k, v in fd[0].items() if k not in fd[1]})


def field_names(kind: str) -> set[str]:
    """Every dotted field path of a file type (list items as [0]), for checking what an error names."""
    out = set()
    for path, _ in leaves(MODELS[kind].model_json_schema()):
        text = ""
        for p in path:
            text += f"[{p}]" if isinstance(p, int) else ("." if text else "") + p
        out.add(text)
    return out


def dump_value(value: Any) -> Any:
    """Values YAML can write (a tuple becomes a list)."""
    if isinstance(value, dict):
        return {k: dump_value(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [dump_value(v) for v in value]
    return value


def inside(leaf: dict) -> st.SearchStrategy:
    """A valid value for a numeric or boolean leaf: anywhere within its bounds, its edges included."""
    leaf = leaf if "anyOf" not in leaf else next(s for s in leaf["anyOf"] if s.get("type") != "null")
    if leaf.get("type") == "boolean":
        return st.booleans()
    if "enum" in leaf or "const" in leaf:
        return st.sampled_from(leaf.get("enum", [leaf.get("const")]))
    low, high = _bounds_or_wide(leaf)
    if leaf.get("type") == "integer":
        return st.one_of(st.integers(int(low), int(high)), st.sampled_from([int(low), int(high)]))
    low = math.nextafter(low, math.inf) if "exclusiveMinimum" in leaf else low
    high = math.nextafter(high, -math.inf) if "exclusiveMaximum" in leaf else high
    return st.one_of(st.floats(low, high), st.sampled_from([low, high]))
