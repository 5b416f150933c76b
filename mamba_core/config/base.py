"""Shared pieces of the configuration schema: strict models and bounded value types.

Every number in a config file has physical bounds (``tests/test_config_schema.py`` fails for a numeric
field without both): ``Annotated[float, bounded(low, high)]`` for a field's own range, or one of the named
types below for the quantities several files share. NaN and infinities are refused by all of them. Every
list and string is bounded too (:data:`MAX_ITEMS`, ``Annotated[str, text(n)]``), so no file makes the stack
do unbounded work. Names, hosts and paths are one line of visible text (``Annotated[str, text(n), ONE_LINE]``):
they reach the console, the logs and Foxglove, where a newline or an ANSI escape in them would forge or hide
what an operator reads.

:func:`bounded`, :func:`bounded_int` and :func:`text` give the metadata of an ``Annotated`` type, not a type:
so a type checker reads every field as the float, int or str it is, and pydantic validates it as before.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Annotated, Any, TypeVar

from pydantic import AfterValidator, BaseModel, BeforeValidator, ConfigDict, Field
from pydantic.fields import FieldInfo

from mamba_core.visible_text import first_hidden

MAX_DISTANCE_M = 100_000.0  # coordinates: a field site of 100 km around the origin (floats keep 0.1 nm there)
MAX_ITEMS = 64  # the default length limit of a list in a config file
MAX_NAME = 128  # names, identifiers, host names
MAX_PATH = 4096  # file paths (PATH_MAX)


class StrictModel(BaseModel):
    """A frozen model that rejects unknown keys and silent type coercion."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


def bounded(low: float, high: float, *, low_open: bool = False, high_open: bool = False) -> FieldInfo:
    """A finite float within [low, high] (``low_open``/``high_open``: the bound itself excluded), as the
    metadata of ``Annotated[float, bounded(low, high)]``."""
    low_bound: dict[str, Any] = {"gt": low} if low_open else {"ge": low}
    high_bound: dict[str, Any] = {"lt": high} if high_open else {"le": high}
    field: FieldInfo = Field(allow_inf_nan=False, **low_bound, **high_bound)
    return field


def bounded_int(low: int, high: int) -> FieldInfo:
    """An integer within [low, high]: ``Annotated[int, bounded_int(low, high)]``."""
    field: FieldInfo = Field(ge=low, le=high)
    return field


def text(max_length: int = MAX_NAME) -> FieldInfo:
    """A string of at most ``max_length`` characters: ``Annotated[str, text(max_length)]``."""
    field: FieldInfo = Field(max_length=max_length)
    return field


def _one_line(value: str) -> str:
    at = first_hidden(value)
    if at is not None:
        raise ValueError(f"must be one line of visible text, but character {at + 1} is U+{ord(value[at]):04X} "
                         "(a control or format character)")
    return value


# After text(n): a string without a control or format character (no newline, tab, ANSI escape or bidi
# override: mamba_core.visible_text), ``Annotated[str, text(n), ONE_LINE]``.
ONE_LINE = AfterValidator(_one_line)


def _vector(n: int) -> Callable[[Any], Any]:
    names = "[x, y]" if n == 2 else "[x, y, z]"

    def check(value: Any) -> Any:
        if isinstance(value, (list, tuple)):
            if len(value) != n:
                raise ValueError(f"must be a list of {n} numbers {names}, got {len(value)} items")
            return tuple(value)
        return value

    return check


_Item = TypeVar("_Item")
# [x, y] and [x, y, z] of an item type: Vec2[Annotated[float, bounded(low, high)]].
Vec2 = Annotated[tuple[_Item, _Item], BeforeValidator(_vector(2))]
Vec3 = Annotated[tuple[_Item, _Item, _Item], BeforeValidator(_vector(3))]

# Quantities several files share.
Coordinate = Annotated[float, bounded(-MAX_DISTANCE_M, MAX_DISTANCE_M)]  # m, world frame
Point = Vec2[Coordinate]  # [x, y] in m, world frame
AngleDeg = Annotated[float, bounded(-360.0, 360.0)]  # an angle or heading, degrees
Name = Annotated[str, text(MAX_NAME), ONE_LINE]
FilePath = Annotated[str, text(MAX_PATH), ONE_LINE]
Seed = Annotated[int, bounded_int(0, 2**63 - 1)]
TimeoutS = Annotated[float, bounded(0.01, 3600.0)]  # s: a watchdog, wait or reconnect time
RampS = Annotated[float, bounded(0.0, 600.0)]  # s: a ramp or filter time constant, 0 = none
Probability = Annotated[float, bounded(0.0, 1.0)]
