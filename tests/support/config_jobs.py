"""Work done inside the budget worker (tests/support/budget.py): load a config and, when it is valid, exercise
what every command builds from it; or run a command line."""

from __future__ import annotations

import math

import numpy as np

from mamba_core.config import ConfigError, load_lab, load_mission, load_robot
from mamba_hil.control_loop import ControlLoop, ModuleHealth
from mamba_vocabulary.samples import PoseSample

PREVIEW_S = 5.0  # the preview runs at most this long here; duration_s's own bound is tested apart


def load_any(kind: str, path: str) -> dict:
    """Load one robot or lab file (any YAML text): {"ok": True} or the ConfigError's parts."""
    try:
        (load_robot if kind == "robot" else load_lab)(path)
    except ConfigError as exc:
        return {"file": exc.file, "field": exc.field, "text": str(exc)}
    return {"ok": True}


def exercise_mission(path: str) -> dict:
    """load_mission; for a valid mission, the kinematic preview, the control loop and the plant."""
    try:
        mission = load_mission(path)
    except ConfigError as exc:
        return {"file": exc.file, "field": exc.field, "text": str(exc)}
    from mamba_hil.runners.kinematic_preview import run_kinematic
    from sim_plant.plant import Plant

    short = mission.with_scenario(mission.scenario.model_copy(
        update={"duration_s": min(mission.scenario.duration_s, PREVIEW_S)}))
    summary, _ = run_kinematic(short)
    loop = ControlLoop(mission)
    s = mission.scenario
    x, y = s.start.position
    heading = math.radians(s.start.heading_deg)
    for k in range(200):
        now = k / s.control.rate_hz
        if k % 5 == 0:
            loop.on_pose(PoseSample(now, k + 1, x, y, 0.0, heading), now)
        refs = loop.tick(now, ModuleHealth(np.zeros(mission.robot.n_joints))).horizontal
        assert np.all(np.abs(refs) <= mission.robot.joints.limit_rad + 1e-12)
    try:
        plant = Plant.for_mission(mission)
    except ConfigError as exc:  # sim.step_s beyond the robot's RK4 bound
        return {"file": exc.file, "field": exc.field, "text": str(exc), "loaded": True}
    plant.step(20)
    return {"ok": True, "plant_finite": plant.is_finite(), "preview_samples": summary["samples"]}


def cli(argv: list[str]) -> dict:
    """``mamba-hil ARGV`` in this process: its exit status and what it printed."""
    import contextlib
    import io

    from mamba_hil.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(argv)
        except SystemExit as exc:  # argparse's usage errors
            code = exc.code
    return {"code": code, "out": out.getvalue(), "err": err.getvalue()}
