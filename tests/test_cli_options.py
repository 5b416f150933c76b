"""Every numeric command-line option has physical bounds; generated values are accepted within them
or refused in one line (exit 2), and the commands run on what they accept within a time and memory
budget (tests/support/budget.py), with a finite result or a non-zero exit that says why."""

from __future__ import annotations

import argparse
import json
import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mamba_core.config import CONFIG_DIR
from mamba_hil.cli import build_parser
from support.budget import Budget

ROBOT = str(CONFIG_DIR / "robot" / "mamba.yaml")
SCENARIO = str(CONFIG_DIR / "scenarios" / "fig7.yaml")
# What each command needs besides the option under test.
REQUIRED = {
    "gait": ["--alpha-deg", "30", "--omega-deg-s", "90", "--delta-deg", "50"],
    "busload": ["--config", SCENARIO],
    "run": ["--config", SCENARIO],
    "sim": ["--config", SCENARIO],
    "mocap-bridge": ["--config", str(CONFIG_DIR / "lab" / "loopback.yaml")],
    "ctl": ["mission", "--config", SCENARIO],
}


def _subparsers() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def _numeric_options() -> list[tuple[str, str, argparse.Action]]:
    out = []
    for command, sub in _subparsers().items():
        for action in sub._actions:
            if action.type in (float, int) or getattr(action.type, "__name__", "") in ("number", "integer"):
                out.append((command, action.option_strings[0], action))
    return out


OPTIONS = _numeric_options()


@pytest.fixture(scope="module")
def budget():
    yield from Budget(seconds=120.0, memory_bytes=2 << 30).fixture()


def test_every_numeric_option_has_bounds():
    assert {(c, o) for c, o, _ in OPTIONS} >= {("gait", "--step-s"), ("gait", "--duration-s"), ("busload", "--bitrate"),
                                              ("busload", "--goal-pct"), ("sim", "--duration-s"), ("run", "--qtm-port")}
    unbounded = [(c, o) for c, o, a in OPTIONS if a.type in (float, int)]
    assert not unbounded, unbounded


NUMBER_TEXTS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.floats(-1e4, 1e4).map(lambda v: f"{v:g}"),
    st.integers(-10**6, 10**7).map(str),
    st.sampled_from(["nan", "-nan", "inf", "-inf", "1e400", "-0", "0", "1e-7", "0x10", "10" * 200, "", " 5", "5 ", "1_0",
                     "abc", "1e9"]),
    st.text(max_size=6).filter(lambda t: t != "--"),  # argparse 3.11 turns "--opt=--" into [] without the type
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(option=st.sampled_from(OPTIONS), text=NUMBER_TEXTS)
def test_an_option_value_is_within_its_bounds_or_refused_in_one_line(capsys, option, text):
    command, flag, action = option
    try:
        args = _subparsers()[command].parse_args([*REQUIRED.get(command, []), f"{flag}={text}"])
    except SystemExit as exc:
        err = capsys.readouterr().err
        assert exc.code == 2 and err.strip().splitlines()[-1].startswith(f"mamba-hil {command}: error: argument {flag}")
        assert "Traceback" not in err
        return
    value = getattr(args, action.dest)
    assert math.isfinite(value), (flag, text, value)
    probe = action.type(repr(value) if isinstance(value, float) else str(value))
    assert probe == value


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(bitrate=st.one_of(st.none(), st.integers(10_000, 1_000_000)), goal=st.floats(1e-3, 100.0))
def test_busload_on_any_accepted_option_reports_in_json(budget, bitrate, goal):
    argv = ["busload", "--config", SCENARIO, "--json", "--goal-pct", repr(goal)]
    argv += ["--bitrate", str(bitrate)] if bitrate else []
    result = budget.call("support.config_jobs:cli", argv)
    assert result["code"] in (0, 1), result
    load = json.loads(result["out"])
    assert load["bitrate"] == (bitrate or 1_000_000) and math.isfinite(load["load_pct"])


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(step=st.sampled_from([1e-4, 0.002, 0.01, 0.017, 0.02, 0.05, 0.1]), duration=st.sampled_from([12.5, 30.0, 3600.0]))
def test_gait_on_any_accepted_option_gives_a_finite_result_or_says_why(budget, step, duration):
    argv = ["gait", "--alpha-deg", "30", "--omega-deg-s", "90", "--delta-deg", "50", "--json",
            "--step-s", repr(step), "--duration-s", repr(duration)]
    result = budget.call("support.config_jobs:cli", argv)
    if result["code"] == 0:
        out = json.loads(result["out"])  # strict JSON: no NaN
        assert all(math.isfinite(v) for v in out.values() if isinstance(v, float))
    else:
        assert result["code"] == 2 and result["err"].count("\n") == 1 and "Traceback" not in result["err"], result
        assert "steps" in result["err"] or "at most" in result["err"]


@pytest.mark.parametrize("argv", [
    ["busload", "--config", SCENARIO, "--bitrate", "0"],
    ["busload", "--config", SCENARIO, "--goal-pct", "nan"],
    ["sim", "--config", SCENARIO, "--duration-s", "nan"],
    ["gait", "--alpha-deg", "30", "--omega-deg-s", "90", "--delta-deg", "50", "--step-s", "1e-7"],
    ["gait", "--alpha-deg", "30", "--omega-deg-s", "90", "--delta-deg", "50", "--duration-s", "1e9"],
    ["run", "--config", SCENARIO, "--qtm-port", "70000"],
])
def test_the_reported_nonsense_is_refused(capsys, argv):
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(argv)
    assert exc.value.code == 2 and "error: argument" in capsys.readouterr().err
