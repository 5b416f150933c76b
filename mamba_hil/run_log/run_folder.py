"""The run folder: one timestamped directory per run, with the resolved config and the summary.

A folder holds ``config.yaml`` (everything the run used, every default filled in), ``run.mcap``
(:mod:`mamba_hil.run_log.recording`), ``can.log`` (every frame on the joint bus, candump -L format),
``summary.json`` and the plots (:mod:`mamba_hil.plots`).

A disk that fills during a run still gets the run's summary: :func:`reserve_summary` takes room for it at
the run's start (``summary.json.reserved``), which :func:`write_summary` then writes over.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import re
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from mamba_core.config import Mission
from mamba_hil.run_log.log_reader import LOG_NAME

CONFIG_NAME = "config.yaml"
CAN_LOG_NAME = "can.log"
SUMMARY_NAME = "summary.json"
SUMMARY_RESERVE_BYTES = 64 * 1024  # a summary is a few KiB; a long run's list of mode switches adds ~0.2 KiB each
__all__ = ["CAN_LOG_NAME", "CONFIG_NAME", "LOG_NAME", "SUMMARY_NAME", "create", "reserve_summary", "resolved_config",
           "write_config", "write_summary"]


def add_figures_argument(parser: argparse.ArgumentParser) -> None:
    """``--no-figures``, for the commands that leave run folders."""
    parser.add_argument("--no-figures", action="store_true",
                        help="draw no figures at the end of a run (mamba-hil plot RUN_DIR draws them from run.mcap)")


def _safe_name(name: str) -> str:
    cleaned = re.sub(r"[^A-Za-z0-9._-]+", "-", name).strip("-.")
    return cleaned[:64] or "run"


def create(runs_dir: Path | str, scenario_name: str, now: datetime | None = None) -> Path:
    """Make ``runs_dir/<YYYY-MM-DDTHH-MM-SS>_<scenario>`` (``_2``, ``_3``, ... if it exists)."""
    runs = Path(runs_dir)
    runs.mkdir(parents=True, exist_ok=True)
    stamp = (now or datetime.now()).strftime("%Y-%m-%dT%H-%M-%S")
    base = f"{stamp}_{_safe_name(scenario_name)}"
    for k in range(1, 10_000):
        folder = runs / (base if k == 1 else f"{base}_{k}")
        try:
            folder.mkdir()  # atomic: two runs starting together never share a folder
        except FileExistsError:
            continue
        return folder
    raise FileExistsError(f"no free run folder name for {base} in {runs}")


def resolved_config(mission: Mission) -> dict[str, Any]:
    """The whole configuration of a mission as plain data: scenario, robot and lab with defaults,
    the resolved obstacles and the files they came from."""
    return {
        "files": {
            "scenario": str(mission.scenario_path),
            "robot": str(mission.robot_path),
            "lab": str(mission.lab_path) if mission.lab_path else None,
        },
        "scenario": mission.scenario.model_dump(mode="json"),
        "robot": mission.robot.model_dump(mode="json"),
        "lab": mission.lab.model_dump(mode="json"),
        "obstacles": [
            {**dataclasses.asdict(o), "center": list(o.center)} for o in mission.obstacles
        ],
    }


def write_config(folder: Path | str, mission: Mission) -> Path:
    """``folder/config.yaml``: :func:`resolved_config` of the mission."""
    text = yaml.safe_dump(resolved_config(mission), sort_keys=False, default_flow_style=None)
    return _write_atomically(Path(folder) / CONFIG_NAME, text)


def _reservation(folder: Path | str) -> Path:
    return Path(folder) / (SUMMARY_NAME + ".reserved")


def reserve_summary(folder: Path | str) -> None:
    """Take ``SUMMARY_RESERVE_BYTES`` on the disk for the folder's summary (allocated blocks, which
    :func:`write_summary` writes over): the summary of a run whose disk filled is still written. Nothing if
    the disk is already too full."""
    path = _reservation(folder)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            os.posix_fallocate(fd, 0, SUMMARY_RESERVE_BYTES)
        finally:
            os.close(fd)
    except OSError:
        with contextlib.suppress(OSError):
            path.unlink()


def write_summary(folder: Path | str, summary: dict[str, Any]) -> Path:
    """``folder/summary.json``, into the room :func:`reserve_summary` took, if it did. NaN and infinities
    become null, numpy values plain numbers. OSError if it cannot be written (nothing is left behind)."""
    text = json.dumps(_plain(summary), indent=2, allow_nan=False) + "\n"
    reserved = _reservation(folder)
    return _write_atomically(Path(folder) / SUMMARY_NAME, text, reserved if reserved.exists() else None)


def _plain(value: Any) -> Any:
    """JSON-ready copy: numpy to Python, non-finite floats to None, tuples and sets to lists."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, set, frozenset)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, np.generic):
        return _plain(value.item())
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Path):
        return str(value)
    if value is None or isinstance(value, (bool, int, str)):
        return value
    return str(value)


def _write_atomically(path: Path, text: str, tmp: Path | None = None) -> Path:
    """``text`` into ``tmp`` (default: ``path`` + ``.tmp``), renamed to ``path``; a ``tmp`` that exists is written
    over (a reservation's blocks: no new room needed). Nothing is left behind where that fails."""
    tmp = tmp or path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "r+b" if tmp.exists() else "wb") as f:
            f.write(text.encode("utf-8"))
            f.truncate()
        os.replace(tmp, path)
    except OSError:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    return path
