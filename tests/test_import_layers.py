"""The import layers of .importlinter hold (the application above the simulator above the core above the
drivers above the vocabulary; wiring only in the application layer; the commands above the runners),
checked by import-linter on the source tree; and a contract that is broken is caught (an import injected
into a copy of the tree)."""

import configparser
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("mamba_hil", "sim_plant", "mamba_core", "drivers", "mamba_vocabulary")
LAYERS = "the layers, top to bottom"


def lint_imports(root: Path) -> subprocess.CompletedProcess:
    lint = Path(sys.executable).with_name("lint-imports")
    return subprocess.run([str(lint), "--no-cache"], cwd=root, capture_output=True, text=True, timeout=300)


def test_the_import_contracts_are_kept():
    proc = lint_imports(ROOT)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    assert "0 broken" in proc.stdout


def test_every_module_of_the_project_is_in_a_layer():
    """The layers contract is an allow-list only while no package of the project stands outside it."""
    packages = {p.parent.name for p in ROOT.glob("*/__init__.py")} - {"tests"}
    assert packages == set(PACKAGES)
    config = configparser.ConfigParser()
    config.read(ROOT / ".importlinter")
    assert config["importlinter"]["root_packages"].split() == list(PACKAGES)
    assert config["importlinter:contract:layers"]["layers"].split() == list(PACKAGES)


@pytest.fixture
def tree_copy(tmp_path) -> Path:
    """The five packages and .importlinter, copied (lint-imports reads the packages from its working directory)."""
    for package in PACKAGES:
        shutil.copytree(ROOT / package, tmp_path / package, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / ".importlinter", tmp_path)
    return tmp_path


def broken_contracts(tree_copy: Path, module: str, imported: str) -> str:
    path = tree_copy / module
    path.write_text(path.read_text() + f"\nimport {imported}  # injected\n")
    proc = lint_imports(tree_copy)
    assert proc.returncode != 0 and "BROKEN" in proc.stdout, proc.stdout[-3000:]
    return re.sub(r"\s+", " ", proc.stdout[proc.stdout.index("Broken contracts"):])  # unwrapped


@pytest.mark.parametrize("module, imported", [
    ("sim_plant/plant.py", "mamba_hil.heading_control"),  # the daemon's logic in the simulator
    ("sim_plant/simulated_robot.py", "mamba_hil.summary"),
    ("sim_plant/qtm_server/server.py", "mamba_hil.control_loop"),
    ("mamba_core/config/robot.py", "sim_plant.plant"),  # the core above the simulator
    ("mamba_core/body_geometry.py", "mamba_hil.guidance"),
    ("drivers/qtm_mocap.py", "mamba_core.config"),  # the drivers take their own specs
    ("mamba_vocabulary/angles.py", "drivers.joint_spec"),  # the vocabulary imports nothing of the project
])
def test_an_import_running_up_the_layers_is_caught(tree_copy, module, imported):
    """Each layer imports only the layers below it: whatever it imports from above breaks the one layers
    contract (before it, the simulator's allow-list of core modules and the deny-lists of the drivers and
    the vocabulary each said a part of it)."""
    broken = broken_contracts(tree_copy, module, imported)
    assert LAYERS in broken and imported in broken, broken[-3000:]


@pytest.mark.parametrize("module, imported, contract", [
    ("mamba_hil/runners/daemon.py", "mamba_hil.commands.run", "the commands import the runners"),
    ("mamba_hil/guidance.py", "drivers.joint_bus", "only the application layer"),
    ("mamba_core/config/lab.py", "drivers.zenoh_settings", "only the application layer"),
    ("mamba_hil/summary.py", "mamba_hil.runners.lockstep", "below the application layer"),
])
def test_an_import_against_the_application_layers_rules_is_caught(tree_copy, module, imported, contract):
    """Inside mamba_hil: only the application layer wires drivers and the simulator (and, of the core,
    driver_specs the drivers), nothing below it imports it, and the runners never import the commands."""
    broken = broken_contracts(tree_copy, module, imported)
    assert contract in broken and imported in broken, broken[-3000:]
