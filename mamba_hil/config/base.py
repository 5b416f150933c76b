"""Shared pieces of the configuration schema: strict models and bounded value types.

Every number in a config file has physical bounds (``tests/test_config_schema.py`` fails for a numeric
field without both): use :func:`bounded` for a field's own range, or one of the named types below
for the quantities several files share. NaN and infinities are refused by all of them. Every list
and string is bounded too (:data:`MAX_ITEMS`, :func:`text`), so no file makes the stack do unbounded work.
Names, hosts and paths are one line of visible text (:func:`line`): they reach the console, the logs and
Foxglove, where a newline or an ANSI escape in them would forge or hide what an operator reads.
"""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import AfterValidator, BaseModel, BeforeValidator, ConfigDict, Field

from mamba_hil.visible_text import first_hidden

MAX_DISTANCE_M = 100_000.0  # coordinates: a field site of 100 km around the origin (floats keep 0.1 nm there)
MAX_ITEMS = 64  # the default length limit of a list in a config file
MAX_NAME = 128  # names, identifiers, host names
MAX_PATH = 4096  # file paths (PATH_MAX)


class StrictModel(BaseModel):
    """A frozen model that rejects unknown keys and silent type coercion."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


def bounded(low: float, high: float, *, low_open: bool = False, high_open: bool = False) -> Any:
    """A finite float within [low, high] (``low_open``/``high_open``: the bound itself excluded)."""
    low_bound = {"gt": low} if low_open else {"ge": low}
    high_bound = {"lt": high} if high_open else {"le": high}
    return Annotated[float, Field(allow_inf_nan=False, **low_bound, **high_bound)]


def bounded_int(low: int, high: int) -> Any:
    """An integer within [low, high]."""
    return Annotated[int, Field(ge=low, le=high)]


def text(max_length: int = MAX_NAME) -> Any:
    """A string of at most ``max_length`` characters."""
    return Annotated[str, Field(max_length=max_length)]


def _one_line(value: str) -> str:
    at = first_hidden(value)
    if at is not None:
        raise ValueError(f"must be one line of visible text, but character {at + 1} is U+{ord(value[at]):04X} "
                         "(a control or format character)")
    return value


def line(max_length: int = MAX_NAME) -> Any:
    """A string of at most ``max_length`` characters without a control or format character (no newline,
    tab, ANSI escape or bidi override: :mod:`mamba_hil.visible_text`)."""
    return Annotated[str, Field(max_length=max_length), AfterValidator(_one_line)]


def _vector(n: int):
    names = "[x, y]" if n == 2 else "[x, y, z]"

    def check(value: Any) -> Any:
        if isinstance(value, (list, tuple)):
            if len(value) != n:
                raise ValueError(f"must be a list of {n} numbers {names}, got {len(value)} items")
            return tuple(value)
        return value

    return check


def vec2(low: float, high: float) -> Any:
    """[x, y], each within [low, high]."""
    item = bounded(low, high)
    return Annotated[tuple[item, item], BeforeValidator(_vector(2))]


def vec3(low: float, high: float) -> Any:
    """[x, y, z], each within [low, high]."""
    item = bounded(low, high)
    return Annotated[tuple[item, item, item], BeforeValidator(_vector(3))]


# Quantities several files share.
Coordinate = bounded(-MAX_DISTANCE_M, MAX_DISTANCE_M)  # m, world frame
Point = vec2(-MAX_DISTANCE_M, MAX_DISTANCE_M)  # [x, y] in m, world frame
AngleDeg = bounded(-360.0, 360.0)  # an angle or heading, degrees
Name = line(MAX_NAME)
FilePath = line(MAX_PATH)
Seed = bounded_int(0, 2**63 - 1)
TimeoutS = bounded(0.01, 3600.0)  # s: a watchdog, wait or reconnect time
RampS = bounded(0.0, 600.0)  # s: a ramp or filter time constant, 0 = none
Probability = bounded(0.0, 1.0)
