"""The README a newcomer reads: its first two commands are the ones CI runs, byte for byte; the picture
it shows exists; the troubleshooting quotes what the code prints; its index names every document."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from mamba_core.config import CONFIG_DIR, ConfigError, load_mission

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
INSTALL_AND_DEMO = "python3 -m venv .venv && .venv/bin/pip install -q -e . && .venv/bin/mamba-hil demo"
INSTALL_AND_TEST = ("python3 -m venv .venv && .venv/bin/pip install -q -e '.[test]' && "
                    ".venv/bin/ruff check . && .venv/bin/lint-imports && .venv/bin/mypy && "
                    ".venv/bin/python -m pytest -p no:cacheprovider")


def test_the_first_two_commands_are_the_quick_start_and_ci_s():
    blocks = re.findall(r"^```(\w*)\n(.*?)^```$", README, re.S | re.M)
    assert blocks[:2] == [("sh", INSTALL_AND_DEMO + "\n"), ("sh", INSTALL_AND_TEST + "\n")]
    ci = (ROOT / ".ci" / "run").read_text()
    assert f"\n{INSTALL_AND_TEST} --junitxml=.ci-report.xml\n" in ci  # the same command, with its report


def test_the_picture_is_the_demo_s_trajectory_and_its_command_is_named():
    first_screen = README[:README.index("## When something goes wrong")]
    (image,) = re.findall(r"!\[[^]]+\]\(([^)]+)\)", first_screen)
    assert image == "docs/images/trajectory.png"
    assert (ROOT / image).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    after = first_screen[first_screen.index(image):]
    assert "`trajectory.png`" in after and "`.venv/bin/mamba-hil demo`" in after and "run folder" in after


def test_the_misspelt_key_it_quotes_is_what_the_loader_says(tmp_path):
    quoted = re.search(r"`mamba-hil demo: config error: (\S+): (guidance\.mode1\.k_trans: [^`]+)`", README)
    assert quoted, "the troubleshooting table quotes the misspelt key's line"
    text = (CONFIG_DIR / "scenarios" / "fig7.yaml").read_text().replace("k_tran:", "k_trans:")
    f = tmp_path / Path(quoted.group(1)).name
    f.write_text(text.replace("robot: ../robot/mamba.yaml", f"robot: {CONFIG_DIR / 'robot' / 'mamba.yaml'}"))
    with pytest.raises(ConfigError) as caught:
        load_mission(f)
    assert str(caught.value) == f"{f}: {quoted.group(2)}"


def test_the_index_names_every_document_and_only_existing_ones():
    index = README[README.index("## Documentation"):]
    index = index[:index.index("\n## ", 1)]
    named = set(re.findall(r"^\| `(docs/[^`]+)` \|", index, re.M))
    assert all((ROOT / name).exists() for name in named), named
    docs = {f"docs/{p.name}" for p in (ROOT / "docs").glob("*.md")} | {"docs/history/"}
    assert docs <= named, docs - named
