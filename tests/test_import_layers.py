"""The import layers of .importlinter hold (drivers standalone, wiring only in the application layer,
the simulator below the daemon's logic), checked by import-linter on the source tree; and a contract
that is broken is caught (an import injected into a copy of the tree)."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("mamba_hil", "mamba_vocabulary", "drivers", "sim_plant")


def lint_imports(root: Path) -> subprocess.CompletedProcess:
    lint = Path(sys.executable).with_name("lint-imports")
    return subprocess.run([str(lint), "--no-cache"], cwd=root, capture_output=True, text=True, timeout=300)


def test_the_import_contracts_are_kept():
    proc = lint_imports(ROOT)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    assert "0 broken" in proc.stdout


@pytest.fixture
def tree_copy(tmp_path) -> Path:
    """The four packages and .importlinter, copied (lint-imports reads the packages from its working directory)."""
    for package in PACKAGES:
        shutil.copytree(ROOT / package, tmp_path / package, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / ".importlinter", tmp_path)
    return tmp_path


@pytest.mark.parametrize("module, imported", [
    ("sim_plant/plant.py", "mamba_hil.heading_control"),  # daemon logic outside the three named before
    ("sim_plant/realtime.py", "mamba_hil.summary"),
    ("sim_plant/qtm_server/server.py", "mamba_hil.control_logic"),
])
def test_a_simulator_import_outside_its_allow_list_is_caught(tree_copy, module, imported):
    """sim_plant/ may import the vocabulary, the drivers and a named list of core modules; anything else of the
    core breaks the contract (before: only control_logic, guidance_chain and recording were forbidden, so the
    PD heading law imported into the plant passed)."""
    path = tree_copy / module
    path.write_text(path.read_text() + f"\nimport {imported}  # injected\n")
    proc = lint_imports(tree_copy)
    assert proc.returncode != 0 and "BROKEN" in proc.stdout, proc.stdout[-3000:]
    broken = proc.stdout[proc.stdout.index("Broken contracts"):]
    assert "sim_plant/ is the robot's stand-in" in broken and imported in broken, broken[-3000:]
