"""Sweep specs: a base scenario, a runner and axes over scenario fields, expanded into points.

A spec is validated like a config file: every error is one line naming the spec file and the axis
(``ConfigError``). Its size is counted from the spec (a linspace's count, a random's n, a range's
length, the product of the axes) before anything is expanded, and the values are computed on demand:
a spec of millions of points costs the memory of a few. Every value is one the results table can hold
(a 64-bit integer for an integer field, a finite float otherwise). The points' scenarios themselves
are validated by the config loader when they run, so the schema's bounds apply to every point.
"""

from __future__ import annotations

import copy
import functools
import hashlib
import json
import math
import types
import typing
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel

from mamba_core.config import ConfigError, ScenarioConfig
from mamba_core.config.loader import read_yaml

MAX_POINTS = 10_000  # a larger sweep is refused unless confirmed (--yes)
MAX_POINTS_CONFIRMED = 10_000_000  # --yes's own bound: the largest sweep run at all
SPEC_KEYS = ("base", "runner", "axes", "combine")
_INT64 = 2**63
_BLOCK = 4096  # generated values computed (and cached) this many at a time


class Runner(StrEnum):
    KINEMATIC = "kinematic"  # the `mamba-hil kinematic` preview
    DYNAMIC = "dynamic"  # the `mamba-hil dynamic` closed loop on the plant
    LOCKSTEP = "lockstep"  # the full demo stack (drivers, QTM emulator, CAN modules) in lockstep


class Combine(StrEnum):
    PRODUCT = "product"
    ZIP = "zip"


@dataclass(frozen=True)
class Field:
    """What an axis's scenario field holds: a number, or a vector of ``width`` numbers; integers or floats."""

    width: int | None
    integer: bool


class Values(Sequence):
    """An axis's values, each a number or a tuple of numbers, computed on demand in blocks."""

    def __init__(self, count: int) -> None:
        self.length = count  # not "count": that is Sequence's count(value)
        self._block: tuple[int, list] = (-1, [])

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, i: int) -> Any:  # type: ignore[override]  # an index only: an axis is never sliced
        if not 0 <= i < self.length:
            raise IndexError(i)
        b = i // _BLOCK
        if self._block[0] != b:
            self._block = (b, self._compute(b * _BLOCK, min(self.length, (b + 1) * _BLOCK)))
        return self._block[1][i - b * _BLOCK]

    def __iter__(self) -> Iterator[Any]:
        return (self[i] for i in range(self.length))

    def _compute(self, lo: int, hi: int) -> list:
        raise NotImplementedError

    def resolved(self) -> Any:
        """The values as DIR/spec.yaml holds them: a list, or the generator with its normalized arguments."""
        raise NotImplementedError


def _as_values(block: np.ndarray, field: Field) -> list:
    return [tuple(float(x) for x in row) if field.width is not None else float(row) for row in block]


class Listed(Values):
    def __init__(self, items: tuple) -> None:
        super().__init__(len(items))
        self.items = items

    def __getitem__(self, i: int) -> Any:  # type: ignore[override]  # as Values
        return self.items[i]

    def __iter__(self) -> Iterator[Any]:
        return iter(self.items)

    def resolved(self) -> Any:
        return [_plain(v) for v in self.items]


class Linspace(Values):
    """numpy.linspace(start, stop, count), item by item as numpy computes it."""

    def __init__(self, start: Any, stop: Any, count: int, field: Field) -> None:
        super().__init__(count)
        self.args, self.field = (start, stop), field
        self.start, self.stop = np.asarray(start, dtype=float), np.asarray(stop, dtype=float)

    def _compute(self, lo: int, hi: int) -> list:
        div, delta = self.length - 1, self.stop - self.start
        y = np.arange(lo, hi, dtype=float).reshape((-1,) + (1,) * delta.ndim)
        if div > 0:
            step = delta / div
            y = y / div * delta if np.any(step == 0) else y * step  # numpy's own handling of a denormal step
        else:
            y = y * delta
        y = y + self.start
        if div > 0 and hi == self.length:
            y[-1, ...] = self.stop
        return _as_values(y, self.field)

    def resolved(self) -> Any:
        return {"linspace": [_plain(self.args[0]), _plain(self.args[1]), self.length]}


class Ranged(Values):
    """Python's range(start, stop, step), as integers or (for a float field) floats."""

    def __init__(self, start: int, stop: int, step: int, field: Field) -> None:
        super().__init__(max(0, -((start - stop) // step)))
        self.start, self.stop, self.step, self.field = start, stop, step, field

    def __getitem__(self, i: int) -> Any:  # type: ignore[override]  # as Values
        if not 0 <= i < self.length:
            raise IndexError(i)
        v = self.start + i * self.step
        return v if self.field.integer else float(v)

    def resolved(self) -> Any:
        return {"range": [self.start, self.stop, self.step]}


class Uniform(Values):
    """numpy.random.default_rng(seed).uniform(low, high, (n[, width])), a block at a time (the generator
    advanced to the block's first draw)."""

    def __init__(self, low: Any, high: Any, count: int, seed: int, field: Field) -> None:
        super().__init__(count)
        self.low, self.high, self.seed, self.field = low, high, seed, field

    def _compute(self, lo: int, hi: int) -> list:
        bits = np.random.PCG64(self.seed)
        bits.advance(lo * (self.field.width or 1))
        shape = (hi - lo,) if self.field.width is None else (hi - lo, self.field.width)
        return _as_values(np.random.Generator(bits).uniform(self.low, self.high, size=shape), self.field)

    def resolved(self) -> Any:
        return {"random": {"low": _plain(self.low), "high": _plain(self.high), "n": self.length, "seed": self.seed}}


@dataclass(frozen=True)
class Axis:
    path: str  # dotted scenario path, list indices as numbers: obstacles.0.center
    values: Values  # each a number, or a tuple of numbers for a vector field
    width: int | None  # None: a scalar field; n: a vector of n numbers
    integer: bool = False  # the field holds integers (a seed)


@dataclass(frozen=True)
class Point:
    index: int
    params: dict[str, Any]  # axis path -> value
    key: str  # stable over runs of the same spec: the resume key


@dataclass(frozen=True)
class SweepSpec:
    path: Path
    base: Path
    runner: Runner
    combine: Combine
    axes: tuple[Axis, ...]
    base_data: dict  # the base scenario file's mapping

    def size(self) -> int:
        lengths = [len(a.values) for a in self.axes]
        return math.prod(lengths) if self.combine is Combine.PRODUCT else lengths[0]

    def point(self, index: int) -> Point:
        """The point at ``index`` (in itertools.product's order: the last axis varies fastest; or zip's)."""
        if not 0 <= index < self.size():
            raise IndexError(index)
        digits = [index] * len(self.axes)
        if self.combine is Combine.PRODUCT:
            rest = index
            for k in range(len(self.axes) - 1, -1, -1):
                rest, digits[k] = divmod(rest, len(self.axes[k].values))
        params = {a.path: _plain(a.values[d]) for a, d in zip(self.axes, digits, strict=True)}
        key = hashlib.sha256((self._base_key + _canonical(params)).encode()).hexdigest()[:16]
        return Point(index, params, key)

    @functools.cached_property
    def _base_key(self) -> str:
        return _canonical({"runner": self.runner.value, "base": self.base_data})

    def points(self) -> Iterator[Point]:
        """Every point in order, one at a time."""
        return (self.point(i) for i in range(self.size()))

    def scenario_data(self, point: Point) -> dict:
        """The base scenario's mapping with the point's values set at their paths."""
        data = copy.deepcopy(self.base_data)
        for path, value in point.params.items():
            set_path(data, path, value)
        return data

    def resolved(self) -> dict:
        """The spec with the base made absolute and every axis as its values: a list as a list, a generator
        as its arguments (DIR/spec.yaml)."""
        return {"base": str(self.base), "runner": self.runner.value, "combine": self.combine.value,
                "axes": {a.path: a.values.resolved() for a in self.axes}, "points": self.size()}


def _canonical(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"))


def _plain(value: Any) -> Any:
    """A YAML/JSON-friendly value: tuples as lists, numpy scalars as Python numbers."""
    if isinstance(value, (tuple, list, np.ndarray)):
        return [_plain(v) for v in value]
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    return value


def _strip(annotation: Any) -> Any:
    """The type inside Annotated[...] and Optional[...]."""
    while True:
        origin = typing.get_origin(annotation)
        if origin is typing.Annotated:
            annotation = typing.get_args(annotation)[0]
        elif origin in (typing.Union, types.UnionType):
            args = [a for a in typing.get_args(annotation) if a is not type(None)]
            if len(args) != 1:
                return annotation
            annotation = args[0]
        else:
            return annotation


def _number_kind(annotation: Any) -> bool | None:
    """True for an integer, False for a float, None for anything else."""
    return {int: True, float: False}.get(annotation)


def field_kind(path: str) -> Field:
    """What the scenario field at ``path`` holds, or a ValueError saying why it cannot be an axis."""
    annotation: Any = ScenarioConfig
    parts = path.split(".")
    for k, part in enumerate(parts):
        annotation = _strip(annotation)
        where = ".".join(parts[:k]) or "the scenario"
        if isinstance(annotation, type) and issubclass(annotation, BaseModel):
            if part not in annotation.model_fields:
                raise ValueError(f"unknown path: {where} has no field {part!r}")
            annotation = annotation.model_fields[part].annotation
            continue
        origin, args = typing.get_origin(annotation), typing.get_args(annotation)
        if origin in (list, tuple) and part.isascii() and part.isdigit():
            if origin is tuple and int(part) >= len(args):
                raise ValueError(f"unknown path: {where} has {len(args)} items, no index {part}")
            annotation = args[0] if origin is list else args[int(part)]
            continue
        raise ValueError(f"unknown path: {where} has no field {part!r}")
    annotation = _strip(annotation)
    if (integer := _number_kind(annotation)) is not None:
        return Field(None, integer)
    kinds = [_number_kind(_strip(a)) for a in typing.get_args(annotation)]
    if typing.get_origin(annotation) is tuple and kinds and None not in kinds:
        return Field(len(kinds), all(kinds))
    raise ValueError("not a numeric field (a number or a vector of numbers)")


def field_shape(path: str) -> tuple[str, int | None]:
    """("number", None) or ("vector", n) for the scenario field at ``path`` (a ValueError if neither)."""
    field = field_kind(path)
    return ("number", None) if field.width is None else ("vector", field.width)


def set_path(data: dict, path: str, value: Any) -> None:
    """Set ``value`` at a dotted path of a scenario mapping (missing sections are created; a list index
    must exist in the base)."""
    parts = path.split(".")
    node: Any = data
    for k, part in enumerate(parts):
        last = k == len(parts) - 1
        if isinstance(node, list):
            i = int(part)
            if i >= len(node):
                raise ValueError(f"{'.'.join(parts[:k])} has {len(node)} items in the base, no index {i}")
            if last:
                node[i] = value
            else:
                node = node[i]
        elif isinstance(node, dict):
            if last:
                node[part] = value
            else:
                node = node.setdefault(part, {})
        else:
            raise ValueError(f"{'.'.join(parts[:k])} is not a mapping or list in the base")


def _count(x: Any, what: str) -> int:
    """A count or a range bound: an integer, or a float with an integral value (``1e6``)."""
    if isinstance(x, float) and math.isfinite(x) and x.is_integer():
        x = int(x)
    if isinstance(x, bool) or not isinstance(x, int):
        raise ValueError(f"{what} must be an integer, not {x!r}")
    return x


def _scalar(x: Any, integer: bool, what: str) -> int | float:
    """One number as its field holds it: a 64-bit integer, or a finite float."""
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise ValueError(f"{what}: {x!r} is not a number")
    if integer:
        if isinstance(x, float) and not (math.isfinite(x) and x.is_integer()):
            raise ValueError(f"{what}: {x!r} is not an integer (the field holds integers)")
        if not -_INT64 <= int(x) < _INT64:
            raise ValueError(f"{what}: {_magnitude(x)} is beyond a 64-bit integer")
        return int(x)
    if isinstance(x, int) and abs(x) > 1.7e308:
        raise ValueError(f"{what}: {_magnitude(x)} is beyond a float")
    if not math.isfinite(x):
        raise ValueError(f"{what}: {x!r} is not a finite number")
    return float(x)


def _numbers(raw: Any, field: Field, what: str) -> Any:
    """``raw`` as one axis value: a number, or a list of ``width`` numbers."""
    if field.width is None:
        return _scalar(raw, field.integer, what)
    if not isinstance(raw, (list, tuple)) or len(raw) != field.width:
        raise ValueError(f"{what}: {_short(raw)} must be a list of {field.width} numbers")
    return tuple(_scalar(x, field.integer, what) for x in raw)


def _magnitude(x: int | float) -> str:
    try:
        return f"{x:.6g}"
    except OverflowError:  # an integer beyond a float
        return f"an integer of {len(str(abs(x)))} digits"


def _short(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."


def _finite_span(a: Any, b: Any, what: str) -> None:
    with np.errstate(over="ignore", invalid="ignore"):
        span = np.subtract(np.asarray(b, dtype=float), np.asarray(a, dtype=float))
    if not np.all(np.isfinite(span)):
        raise ValueError(f"{what}: the span from {_short(a)} to {_short(b)} is beyond a float")


def _generator(kind: str, arg: Any, field: Field, limit: int) -> Values:
    """{linspace: [a, b, n]}, {range: [start, stop(, step)]} or {random: {low, high, n, seed}}, counted and
    checked, not expanded."""
    def count(x: Any, what: str) -> int:
        n = _count(x, what)
        if n < 0:
            raise ValueError(f"{what} must not be negative")
        if n > limit:
            raise ValueError(f"{n} values, more than {limit}")
        return n

    if kind == "linspace":
        if not (isinstance(arg, list) and len(arg) == 3):
            raise ValueError("linspace takes [start, stop, count]")
        if field.integer:
            raise ValueError("linspace makes fractions and the field holds integers: use a list or range")
        a, b = _numbers(arg[0], field, "linspace start"), _numbers(arg[1], field, "linspace stop")
        n = count(arg[2], "linspace count")
        _finite_span(a, b, "linspace")
        return Linspace(a, b, n, field)
    if kind == "range":
        if field.width is not None:
            raise ValueError("range makes numbers, the field is a vector")
        if not (isinstance(arg, list) and 2 <= len(arg) <= 3):
            raise ValueError("range takes [start, stop] or [start, stop, step] as integers")
        try:
            start, stop, step = (_count(x, "range takes integers:") for x in [*arg, 1][:3])
        except ValueError:
            raise ValueError("range takes [start, stop] or [start, stop, step] as integers") from None
        if step == 0:
            raise ValueError("range step must not be 0")
        values = Ranged(start, stop, step, field)
        if len(values) > limit:
            raise ValueError(f"{len(values)} values, more than {limit}")
        if len(values):  # the first and the last bound every value between them
            for i in (0, len(values) - 1):
                _scalar(start + i * step, field.integer, "range")
        return values
    if kind == "random":
        if not isinstance(arg, dict) or set(arg) != {"low", "high", "n", "seed"}:
            raise ValueError("random takes {low, high, n, seed}")
        if field.integer:
            raise ValueError("random makes fractions and the field holds integers: use a list or range")
        low, high = _numbers(arg["low"], field, "random low"), _numbers(arg["high"], field, "random high")
        n = count(arg["n"], "random n")
        seed = _count(arg["seed"], "random seed")
        if not 0 <= seed < 2**128:
            raise ValueError("random seed must be an integer from 0 to 2**128 - 1")
        if np.any(np.asarray(high) < np.asarray(low)):
            raise ValueError("random high must not be below low")
        _finite_span(low, high, "random")
        return Uniform(low, high, n, seed, field)
    raise ValueError(f"unknown generator {_short(kind)} (a list, linspace, range or random)")


def expand_values(raw: Any, width: int | None, integer: bool = False, limit: int = MAX_POINTS_CONFIRMED) -> Values:
    """An axis's values from its spec entry: a list, {linspace: [a, b, n]}, {range: [start, stop(, step)]}
    or {random: {low, high, n, seed}} (uniform; low/high vectors for a vector field), at most ``limit``."""
    field = Field(width, integer)
    if isinstance(raw, list):
        if len(raw) > limit:
            raise ValueError(f"{len(raw)} values, more than {limit}")
        values: Values = Listed(tuple(_numbers(v, field, f"item {i}") for i, v in enumerate(raw)))
    elif isinstance(raw, dict) and len(raw) == 1:
        (kind, arg), = raw.items()
        values = _generator(kind, arg, field, limit)
    else:
        raise ValueError("values must be a list, {linspace: ...}, {range: ...} or {random: ...}")
    if not len(values):
        raise ValueError("empty axis: no values")
    return values


def load_spec(path: Path | str, allow_huge: bool = False) -> SweepSpec:
    path = Path(path).resolve()
    data = read_yaml(path)
    for key in data:
        if key not in SPEC_KEYS:
            raise ConfigError(path, str(key), f"unknown key (a spec has {', '.join(SPEC_KEYS)})")
    if not isinstance(data.get("base"), str):
        raise ConfigError(path, "base", "required: the base scenario file, relative to the spec")
    base = (path.parent / Path(data["base"]).expanduser()).resolve()
    try:
        base_data = read_yaml(base)
    except ConfigError as exc:
        raise ConfigError(path, "base", str(exc)) from None
    try:
        runner = Runner(data.get("runner", Runner.KINEMATIC))
    except ValueError:
        raise ConfigError(path, "runner", f"must be one of {', '.join(r.value for r in Runner)}") from None
    try:
        combine = Combine(data.get("combine", Combine.PRODUCT))
    except ValueError:
        raise ConfigError(path, "combine", f"must be one of {', '.join(c.value for c in Combine)}") from None
    raw_axes = data.get("axes")
    if not isinstance(raw_axes, dict) or not raw_axes:
        raise ConfigError(path, "axes", "required: a mapping of scenario paths to values")
    axes = []
    for name, raw in raw_axes.items():
        field = f"axes.{name if isinstance(name, str) and name.isprintable() else repr(name)}"
        try:
            if not isinstance(name, str):
                raise ValueError("an axis is a dotted scenario path")
            kind = field_kind(name)
            set_path(copy.deepcopy(base_data), name, None)  # list indices must exist in the base
            axes.append(Axis(name, expand_values(raw, kind.width, kind.integer), kind.width, kind.integer))
        except ValueError as exc:
            raise ConfigError(path, field, str(exc)) from None
    spec = SweepSpec(path, base, runner, combine, tuple(axes), base_data)
    if combine is Combine.ZIP:
        for a in axes[1:]:
            if len(a.values) != len(axes[0].values):
                raise ConfigError(path, f"axes.{a.path}", f"zip needs equal lengths: {len(a.values)} values, "
                                  f"{axes[0].path} has {len(axes[0].values)}")
    if spec.size() > MAX_POINTS_CONFIRMED:
        raise ConfigError(path, "axes", f"{spec.size():.4g} points, more than {MAX_POINTS_CONFIRMED} (even with --yes): "
                          "split the sweep")
    if spec.size() > MAX_POINTS and not allow_huge:
        raise ConfigError(path, "axes", f"{spec.size()} points, more than {MAX_POINTS}: confirm with --yes")
    return spec
