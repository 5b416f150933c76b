"""atheris target: YAML text into the config loader (``load_mission``), as files on disk.

One input is a selector byte (mod 3: scenario, robot, lab) and the text of that file; the other two
are the shipped ``config/robot/mamba.yaml`` and ``config/lab/loopback.yaml``, and the scenario
names both (``../robot/robot.yaml``, ``../lab/lab.yaml``). Guarantee checked on every input: the
loader gives a Mission (obstacles with r_m > r_s > 0, a robot with joints) or a ``ConfigError``
whose text is one line ``<file>: <field>: <what>``; never any other exception.
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

import atheris

with atheris.instrument_imports(include=["mamba_core.config", "yaml"]):
    from mamba_core.config import CONFIG_DIR, ConfigError, Mission, load_mission

from harness import main

ROOT = Path(tempfile.mkdtemp(prefix="mamba-fuzz-config-"))
FILES = (ROOT / "scenarios" / "scenario.yaml", ROOT / "robot" / "robot.yaml", ROOT / "lab" / "lab.yaml")
ROBOT_REF, LAB_REF = "../robot/robot.yaml", "../lab/lab.yaml"


def _scenario(path: Path) -> bytes:
    """A shipped scenario naming the fuzzed robot and lab files."""
    text = path.read_text().replace("../robot/mamba.yaml", ROBOT_REF)
    return f"{text}\nlab: {LAB_REF}\n".encode()


SHIPPED = (
    _scenario(CONFIG_DIR / "scenarios" / "fig7.yaml"),
    (CONFIG_DIR / "robot" / "mamba.yaml").read_bytes(),
    (CONFIG_DIR / "lab" / "loopback.yaml").read_bytes(),
)
for _file in FILES:
    _file.parent.mkdir(parents=True, exist_ok=True)


def check_mission(mission: Mission) -> None:
    assert mission.scenario_path == FILES[0]
    assert mission.robot.n_joints >= 1
    for obstacle in mission.obstacles:
        assert 0 < obstacle.r_s < obstacle.r_m and all(math.isfinite(c) for c in obstacle.center), obstacle


def test_one_input(data: bytes) -> None:
    if not data:
        return
    which, text = data[0] % 3, data[1:]
    for k, (path, shipped) in enumerate(zip(FILES, SHIPPED, strict=True)):
        path.write_bytes(text if k == which else shipped)
    try:
        mission = load_mission(FILES[0])
    except ConfigError as exc:
        line = str(exc)
        assert "\n" not in line and "\r" not in line, line
        assert line.startswith(f"{exc.file}: {exc.field or '<top level>'}: "), line
        return
    check_mission(mission)


def seeds() -> list[bytes]:
    """Every shipped config file, each in its place."""
    scenarios = [bytes([0]) + _scenario(path) for path in sorted((CONFIG_DIR / "scenarios").glob("*.yaml"))]
    labs = [bytes([2]) + path.read_bytes() for path in sorted((CONFIG_DIR / "lab").glob("*.yaml"))]
    return [*scenarios, bytes([1]) + SHIPPED[1], *labs]


if __name__ == "__main__":
    main(test_one_input, seeds())
