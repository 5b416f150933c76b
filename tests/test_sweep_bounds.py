"""A sweep spec is counted and checked before it is expanded (issue 24 §1): a huge one is refused in
one line at once, whatever the count's spelling; a value the results table cannot hold is refused at
load; and hostile specs over the whole spec schema (hypothesis) cost bounded memory and end either in a
spec whose points hold or in one ConfigError line."""

import math
import resource
import subprocess
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mamba_core.config import CONFIG_DIR, ConfigError, ScenarioConfig
from mamba_core.config.loader import validate
from mamba_hil.sweep.results import schema
from mamba_hil.sweep.spec import MAX_POINTS, MAX_POINTS_CONFIRMED, expand_values, load_spec

FIG7 = CONFIG_DIR / "scenarios" / "fig7.yaml"
MEMORY_LIMIT = 1024**3  # the bound for any input


def write_spec(folder: Path, axes, **extra) -> Path:
    path = folder / "spec.yaml"
    path.write_text(yaml.safe_dump({"base": str(FIG7), "runner": "kinematic", "axes": axes, **extra}, sort_keys=False))
    return path


def _limit_memory() -> None:  # the child's address space: an expansion fails fast instead of taking the machine
    resource.setrlimit(resource.RLIMIT_AS, (2 * MEMORY_LIMIT, 2 * MEMORY_LIMIT))


@pytest.mark.parametrize("axes, says", [
    ({"guidance.r_m_margin": {"linspace": [0.5, 1.5, 2000000000]}}, "2000000000 values"),
    ({"sim.current_m_s": {"random": {"low": [0, 0], "high": [0.1, 0.1], "n": 3e9, "seed": 1}}}, "3000000000 values"),
    ({"guidance.r_m_margin": {"random": {"low": 0.5, "high": 1.5, "n": 3000000000, "seed": 1}}}, "3000000000 values"),
    ({"seed": {"range": [0, 1e12]}}, "1000000000000 values"),
    ({"seed": {"range": [0, 100000]}, "guidance.r_m_margin": {"linspace": [0.5, 1.5, 1000]}}, "1e+08 points"),
])
def test_a_huge_spec_is_refused_in_one_line_before_it_is_expanded(tmp_path, axes, says):
    spec = write_spec(tmp_path, axes)
    out = subprocess.run([sys.executable, "-m", "mamba_hil.cli", "sweep", str(spec), "--out", str(tmp_path / "out"), "--yes"],
                         capture_output=True, text=True, timeout=120, preexec_fn=_limit_memory)
    assert out.returncode == 2 and out.stdout == "", out.stderr[-2000:]
    assert out.stderr.count("\n") == 1 and says in out.stderr and "more than" in out.stderr
    assert not (tmp_path / "out").exists()


def test_beyond_the_plain_limit_yes_confirms_up_to_its_own_bound(tmp_path):
    axes = {"seed": {"range": [0, MAX_POINTS + 1]}}
    with pytest.raises(ConfigError, match="confirm with --yes"):
        load_spec(write_spec(tmp_path, axes))
    assert load_spec(tmp_path / "spec.yaml", allow_huge=True).size() == MAX_POINTS + 1
    write_spec(tmp_path, {"seed": {"range": [0, MAX_POINTS_CONFIRMED + 1]}})
    with pytest.raises(ConfigError, match="more than"):
        load_spec(tmp_path / "spec.yaml", allow_huge=True)


@pytest.mark.parametrize("axis, values, says", [
    ("seed", [1e26], "beyond a 64-bit integer"),
    ("seed", [2**63], "beyond a 64-bit integer"),
    ("seed", {"range": [0, 10**23, 10**22]}, "beyond a 64-bit integer"),
    ("seed", {"range": [0, 1e23, 1e22]}, "beyond a 64-bit integer"),
    ("seed", [0.5], "not an integer"),
    ("seed", {"linspace": [0, 10, 11]}, "holds integers"),
    ("guidance.r_m_margin", [float("nan")], "not a finite number"),
    ("guidance.r_m_margin", [float("inf")], "not a finite number"),
    ("guidance.r_m_margin", [10**400], "beyond a float"),
    ("guidance.r_m_margin", {"linspace": [-1e308, 1e308, 3]}, "beyond a float"),
    ("guidance.r_m_margin", {"random": {"low": -1e308, "high": 1e308, "n": 3, "seed": 1}}, "beyond a float"),
    ("guidance.r_m_margin", {"random": {"low": 0.5, "high": 1.0, "n": 3, "seed": 10**40}}, "seed must be"),
    ("guidance.r_m_margin", {"range": [0, 10**400, 10**399]}, "beyond a float"),
    ("guidance.r_m_margin", {"linspace": [0.5, 1.5, -1]}, "must not be negative"),
    ("guidance.r_m_margin", {"linspace": [0.5, 1.5, 2.5]}, "must be an integer"),
])
def test_a_value_the_table_cannot_hold_is_refused_at_load(tmp_path, axis, values, says):
    with pytest.raises(ConfigError) as info:
        load_spec(write_spec(tmp_path, {axis: values}), allow_huge=True)
    assert info.value.field == f"axes.{axis}" and says in info.value.message and "\n" not in str(info.value)


def test_a_float_field_takes_range_integers_as_floats_and_an_integer_field_integral_floats(tmp_path):
    spec = load_spec(write_spec(tmp_path, {"guidance.r_m_margin": {"range": [1, 3]}, "seed": [1e3, 7]}))
    assert [p.params for p in spec.points()] == [{"guidance.r_m_margin": m, "seed": s} for m in (1.0, 2.0) for s in (1000, 7)]
    assert all(type(p.params["seed"]) is int for p in spec.points())


@pytest.mark.parametrize("n", [1, 2, 4095, 4096, 4097, 9001])
def test_generated_values_are_numpys_across_blocks(n):
    low, high = [-0.05, 0.0], [0.05, 0.2]
    assert list(expand_values({"random": {"low": low, "high": high, "n": n, "seed": 7}}, 2)) == \
        [tuple(v) for v in np.random.default_rng(7).uniform(low, high, size=(n, 2)).tolist()]
    assert list(expand_values({"random": {"low": 0.5, "high": 1.5, "n": n, "seed": 3}}, None)) == \
        np.random.default_rng(3).uniform(0.5, 1.5, size=n).tolist()
    assert list(expand_values({"linspace": [[8.0, -1.0], [9.0, 1.0], n]}, 2)) == \
        [tuple(v) for v in np.linspace([8.0, -1.0], [9.0, 1.0], n).tolist()]
    values = expand_values({"linspace": [0.0, 5e-324, n]}, None)  # a step of 0: numpy's denormal branch
    assert list(values) == np.linspace(0.0, 5e-324, n).tolist() and values[n - 1] == (5e-324 if n > 1 else 0.0)


def test_a_point_is_made_on_demand_in_product_order(tmp_path):
    axes = {"seed": {"range": [0, 1000]}, "guidance.r_m_margin": {"linspace": [0.5, 1.5, 1000]},
            "sim.current_m_s": {"random": {"low": [0, 0], "high": [0.1, 0.1], "n": 10, "seed": 1}}}
    tracemalloc.start()
    spec = load_spec(write_spec(tmp_path, axes), allow_huge=True)
    last = spec.point(spec.size() - 1)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert spec.size() == 10**7 and peak < 20 * 2**20
    current = np.random.default_rng(1).uniform([0, 0], [0.1, 0.1], size=(10, 2))[-1].tolist()
    assert last.params == {"seed": 999, "guidance.r_m_margin": 1.5, "sim.current_m_s": current}
    assert spec.point(1234).params["seed"] == 0 and spec.point(12345).params["seed"] == 1


# Hostile specs over the whole schema: the top-level keys, every axis path kind, every generator, and
# numbers from the tame to the absurd in every place a number goes.
NUMBERS = st.one_of(st.integers(-10, 10), st.integers(), st.floats(), st.floats(-2, 2),
                    st.sampled_from([1e26, 3e9, 2**63, -2**63, 2**64, 10**30, 1e308, 5e-324, 0.0, -0.0]))
COUNTS = st.one_of(st.integers(-2, 12), st.sampled_from([2e9, 3e9, 1e12, 10**30, 1e300, 0.5, 2**31, 10**7]), NUMBERS)
JUNK = st.one_of(st.none(), st.booleans(), st.text(max_size=8), st.lists(st.integers(), max_size=3),
                 st.dictionaries(st.text(max_size=4), st.integers(), max_size=2))
VECTOR = st.lists(NUMBERS, min_size=0, max_size=3)
VALUE = st.one_of(NUMBERS, VECTOR, JUNK)
GENERATOR = st.one_of(
    st.lists(VALUE, max_size=6),
    st.builds(lambda a, b, n: {"linspace": [a, b, n]}, st.one_of(NUMBERS, VECTOR), st.one_of(NUMBERS, VECTOR), COUNTS),
    st.builds(lambda a: {"range": a}, st.lists(st.one_of(COUNTS, JUNK), min_size=1, max_size=4)),
    st.builds(lambda lo, hi, n, seed: {"random": {"low": lo, "high": hi, "n": n, "seed": seed}},
              st.one_of(NUMBERS, VECTOR), st.one_of(NUMBERS, VECTOR), COUNTS, COUNTS),
    st.dictionaries(st.sampled_from(["linspace", "range", "random", "grid"]), JUNK, max_size=2),
    JUNK,
)
PATHS = st.one_of(
    st.sampled_from(["seed", "guidance.r_m_margin", "guidance.mode1.k_tran", "obstacles.0.center", "obstacles.0.center.1",
                     "obstacles.0.r_s", "sim.current_m_s", "duration_s", "path.waypoints.1", "path.waypoints.1.0",
                     "obstacles.9.center", "start.position.2", "name", "guidance", "obstacles.-1.center",
                     "obstacles.\u00b2.center", "obstacles.\u0661.center", "a..b", ""]),
    st.text(max_size=12),
)
SPECS = st.fixed_dictionaries(
    {"axes": st.one_of(st.dictionaries(PATHS, GENERATOR, min_size=1, max_size=4), JUNK)},
    optional={"runner": st.one_of(st.sampled_from(["kinematic", "dynamic", "lockstep"]), JUNK),
              "combine": st.one_of(st.sampled_from(["product", "zip"]), JUNK),
              "base": st.one_of(st.just(str(FIG7)), JUNK), "extra": JUNK},
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(data=SPECS, yes=st.booleans())
def test_any_spec_costs_bounded_memory_and_ends_in_points_that_hold_or_one_line(tmp_path, data, yes):
    data.setdefault("base", str(FIG7))
    path = tmp_path / "spec.yaml"
    path.write_text(yaml.safe_dump(data, allow_unicode=True))
    tracemalloc.start()
    try:
        spec = load_spec(path, allow_huge=yes)
    except ConfigError as exc:
        text = str(exc)
        assert "\n" not in text and text.startswith(f"{path}: ")
        return
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    assert peak < 20 * 2**20
    assert 1 <= spec.size() <= (MAX_POINTS_CONFIRMED if yes else MAX_POINTS)
    table_schema = schema(spec.axes)
    for index in {0, spec.size() // 2, spec.size() - 1}:
        point = spec.point(index)
        # every value fits its column (no OverflowError once the point has run) and is finite
        pa.Table.from_pylist([{"point_key": point.key, "point_index": index, **point.params}], schema=table_schema)
        assert all(math.isfinite(x) for v in point.params.values() for x in (v if isinstance(v, list) else [v]))
        try:  # the point's scenario: the loader's verdict, a failed row at worst
            validate(ScenarioConfig, spec.scenario_data(point), spec.path)
        except ConfigError as exc:
            assert "\n" not in str(exc)
