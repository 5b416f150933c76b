"""Sweep specs: values generators, combination, stable point keys, and one-line errors naming the spec
and the axis for every bad spec."""

import itertools
import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from mamba_core.config import CONFIG_DIR, ConfigError, ScenarioConfig
from mamba_core.config.loader import validate
from mamba_hil.sweep.spec import MAX_POINTS, expand_values, field_shape, load_spec

FIG7 = CONFIG_DIR / "scenarios" / "fig7.yaml"


def write_spec(tmp_path: Path, axes: dict, **extra) -> Path:
    path = tmp_path / "spec.yaml"
    path.write_text(yaml.safe_dump({"base": str(FIG7), "runner": "kinematic", "axes": axes, **extra}, sort_keys=False))
    return path


def spec_error(tmp_path: Path, axes: dict, **extra) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        load_spec(write_spec(tmp_path, axes, **extra))
    text = str(info.value)
    assert "\n" not in text and text.startswith(str(tmp_path / "spec.yaml") + ": ")
    return info.value


def test_the_issue_example_expands_to_its_product(tmp_path):
    axes = {
        "guidance.r_m_margin": [0.5, 1.0, 1.5],
        "guidance.mode1.k_tran": {"linspace": [0.01, 0.04, 4]},
        "obstacles.0.center": [[8.0, 0.0], [8.0, 0.5]],
        "sim.current_m_s": {"random": {"low": [-0.05, -0.05], "high": [0.05, 0.05], "n": 20, "seed": 1}},
        "seed": {"range": [0, 10]},
    }
    spec = load_spec(write_spec(tmp_path, axes))
    assert spec.size() == 3 * 4 * 2 * 20 * 10
    points = list(spec.points())
    assert len(points) == spec.size() and len({p.key for p in points}) == len(points)
    assert points[0].params == {"guidance.r_m_margin": 0.5, "guidance.mode1.k_tran": 0.01, "obstacles.0.center": [8.0, 0.0],
                                "sim.current_m_s": points[0].params["sim.current_m_s"], "seed": 0}
    # every point's scenario passes the config loader with the value at its path
    for p in points[:: len(points) // 17]:
        scenario = validate(ScenarioConfig, spec.scenario_data(p), spec.path)
        assert scenario.guidance.r_m_margin == p.params["guidance.r_m_margin"]
        assert scenario.obstacles[0].center == tuple(p.params["obstacles.0.center"])
        assert scenario.sim.current_m_s == tuple(p.params["sim.current_m_s"])  # a section absent from fig7.yaml
        assert scenario.seed == p.params["seed"]


def test_point_keys_are_stable_and_depend_on_runner_and_base(tmp_path):
    axes = {"guidance.r_m_margin": [1.0, 1.5]}
    keys = [p.key for p in load_spec(write_spec(tmp_path, axes)).points()]
    assert keys == [p.key for p in load_spec(write_spec(tmp_path, axes)).points()]
    assert keys != [p.key for p in load_spec(write_spec(tmp_path, axes, runner="dynamic")).points()]
    other = tmp_path / "fig7b.yaml"
    other.write_text(FIG7.read_text().replace("duration_s: 240", "duration_s: 200"))
    assert keys != [p.key for p in load_spec(write_spec(tmp_path, axes | {}, base=str(other))).points()]


def test_base_is_relative_to_the_spec_file(tmp_path):
    spec = load_spec(CONFIG_DIR / "sweeps" / "fig7-small.yaml")
    assert spec.base == FIG7


def test_zip_pairs_axes_and_needs_equal_lengths(tmp_path):
    spec = load_spec(write_spec(tmp_path, {"guidance.r_m_margin": [1.0, 1.5], "seed": [3, 4]}, combine="zip"))
    assert [p.params for p in spec.points()] == [{"guidance.r_m_margin": 1.0, "seed": 3}, {"guidance.r_m_margin": 1.5, "seed": 4}]
    err = spec_error(tmp_path, {"guidance.r_m_margin": [1.0, 1.5], "seed": [3]}, combine="zip")
    assert err.field == "axes.seed"


@pytest.mark.parametrize("axis, values, says", [
    ("guidance.r_m_marginn", [1.0], "unknown path"),
    ("nosuch", [1.0], "unknown path"),
    ("obstacles.x.center", [[8.0, 0.0]], "unknown path"),
    ("start.position.2", [1.0], "no index 2"),
    ("obstacles.3.center", [[8.0, 0.0]], "no index 3"),  # fig7 has one obstacle
    ("name", [1.0], "not a numeric field"),
    ("guidance.smoothing", [1.0], "not a numeric field"),
    ("guidance.mode1", [1.0], "not a numeric field"),
    ("guidance.r_m_margin", [], "empty axis"),
    ("guidance.r_m_margin", {"linspace": [0.0, 1.0, 0]}, "empty axis"),
    ("seed", {"range": [5, 5]}, "empty axis"),
    ("guidance.r_m_margin", ["a"], "not a number"),
    ("guidance.r_m_margin", [True], "not a number"),
    ("obstacles.0.center", [8.0], "list of 2 numbers"),
    ("guidance.r_m_margin", {"linspace": [0.0, 1.0]}, "linspace takes"),
    ("guidance.r_m_margin", {"range": [0, 3]}, None),  # integers for a float field: fine
    ("seed", {"range": [0.5, 3]}, "range takes"),
    ("guidance.r_m_margin", {"random": {"low": 1.0, "high": 0.5, "n": 3, "seed": 1}}, "below low"),
    ("guidance.r_m_margin", {"random": {"low": 0.5, "high": 1.0, "n": 3}}, "random takes"),
    ("guidance.r_m_margin", {"grid": [1, 2]}, "unknown generator"),
    ("guidance.r_m_margin", 1.5, "values must be"),
])
def test_a_bad_axis_is_one_line_naming_spec_and_axis(tmp_path, axis, values, says):
    if says is None:
        load_spec(write_spec(tmp_path, {axis: values}))
        return
    err = spec_error(tmp_path, {axis: values})
    assert err.field == f"axes.{axis}" and says in err.message


def test_bad_top_level_keys(tmp_path):
    assert spec_error(tmp_path, {"seed": [1]}, runner="fast").field == "runner"
    assert spec_error(tmp_path, {"seed": [1]}, combine="cross").field == "combine"
    assert spec_error(tmp_path, {"seed": [1]}, sweeps=3).field == "sweeps"
    assert spec_error(tmp_path, {}).field == "axes"
    assert spec_error(tmp_path, {"seed": [1]}, base="nosuch.yaml").field == "base"


def test_a_huge_product_is_refused_unless_confirmed(tmp_path):
    axes = {"seed": {"range": [0, 1000]}, "guidance.r_m_margin": {"linspace": [0.5, 2.0, MAX_POINTS // 1000 + 1]}}
    err = spec_error(tmp_path, axes)
    assert err.field == "axes" and "--yes" in err.message
    assert load_spec(tmp_path / "spec.yaml", allow_huge=True).size() > MAX_POINTS


@pytest.mark.parametrize("path, shape", [
    ("guidance.r_m_margin", ("number", None)), ("seed", ("number", None)), ("obstacles.0.center", ("vector", 2)),
    ("obstacles.0.center.1", ("number", None)), ("path.waypoints.1", ("vector", 2)), ("obstacles.0.r_s", ("number", None)),
])
def test_field_shapes_follow_the_schema(path, shape):
    assert field_shape(path) == shape


@settings(max_examples=200, deadline=None)
@given(a=st.floats(-1e3, 1e3), b=st.floats(-1e3, 1e3), n=st.integers(1, 50))
def test_linspace_is_numpys(a, b, n):
    assert list(expand_values({"linspace": [a, b, n]}, None)) == list(np.linspace(a, b, n))


@settings(max_examples=200, deadline=None)
@given(start=st.integers(-50, 50), stop=st.integers(-50, 50), step=st.integers(-7, 7).filter(bool))
def test_range_is_pythons(start, stop, step):
    expected = list(range(start, stop, step))
    if not expected:
        with pytest.raises(ValueError, match="empty axis"):
            expand_values({"range": [start, stop, step]}, None)
    else:
        assert list(expand_values({"range": [start, stop, step]}, None)) == expected


@settings(max_examples=100, deadline=None)
@given(low=st.lists(st.floats(-10, 10), min_size=2, max_size=2), span=st.lists(st.floats(0, 5), min_size=2, max_size=2),
       n=st.integers(1, 30), seed=st.integers(0, 2**32))
def test_random_is_seeded_and_within_bounds(low, span, n, seed):
    high = [lo + s for lo, s in zip(low, span, strict=True)]
    values = expand_values({"random": {"low": low, "high": high, "n": n, "seed": seed}}, 2)
    again = expand_values({"random": {"low": low, "high": high, "n": n, "seed": seed}}, 2)
    assert len(values) == n and list(values) == list(again)
    assert all(lo <= v <= hi for point in values for v, lo, hi in zip(point, low, high, strict=True))


@settings(max_examples=50, deadline=None)
@given(lengths=st.lists(st.integers(1, 4), min_size=1, max_size=3))
def test_product_holds_every_combination_once(tmp_path_factory, lengths):
    tmp = tmp_path_factory.mktemp("spec")
    names = ["guidance.r_m_margin", "guidance.mode1.k_tran", "heading.kp"][: len(lengths)]
    axes = {name: [0.1 * (k + 1) for k in range(n)] for name, n in zip(names, lengths, strict=True)}
    spec = load_spec(write_spec(tmp, axes))
    combos = [tuple(p.params[n] for n in names) for p in spec.points()]
    assert combos == list(itertools.product(*axes.values())) and spec.size() == math.prod(lengths)
