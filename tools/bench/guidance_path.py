#!/usr/bin/env python3
"""CPU time of one guidance update against the path's waypoint count (bounded work per update).

    python3 tools/bench/guidance_path.py [--updates N]

fig7's straight line as 2, 3 001 and 100 001 collinear waypoints; prints microseconds of CPU per update.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from mamba_core.config import CONFIG_DIR, load_mission  # noqa: E402
from mamba_hil.guidance_controller import GuidanceController  # noqa: E402
from mamba_hil.path import PolylinePath  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--updates", type=int, default=3000, choices=range(10, 1_000_001), metavar="N")
    n_updates = ap.parse_args().updates
    mission = load_mission(CONFIG_DIR / "scenarios" / "fig7.yaml")
    s = mission.scenario
    for n in (2, 3001, 100001):
        waypoints = np.column_stack((np.linspace(0.0, 30.0, n), np.zeros(n)))
        controller = GuidanceController(PolylinePath(waypoints), mission.obstacles, s.guidance, s.heading)
        start = time.process_time()
        for k in range(n_updates):  # along the line at 0.1 m/s, swaying like the gait
            controller.update(0.1 * k, np.array([0.01 * k, 0.05 * np.sin(0.1 * k)]), 0.0)
        print(f"{n:7d} waypoints: {(time.process_time() - start) / n_updates * 1e6:6.0f} us CPU per update")


if __name__ == "__main__":
    main()
