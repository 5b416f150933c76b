"""The plant's own record of a simulated run, judged as the daemon judges its estimate.

Where a run has a simulated plant (lockstep, the dynamic runner), its ``summary.json`` is decided by the
plant's true CM, not by what the daemon estimated: :class:`TrueCourse` keeps it while the run is active,
follows a mission change (``ctl mission``) to the new path and obstacles, and stops the run, named, when the
plant's state is no longer finite (a step too long for the stiffest mode).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from mamba_core.config import Mission
from mamba_hil.summary import RunSummary
from mamba_vocabulary import Stop, StopReason

if TYPE_CHECKING:
    from mamba_hil.control_loop import ControlLoop
    from mamba_hil.guidance_controller import ControlStep


class TrueCourse:
    """The true CM's summary of the run of ``loop`` (its :meth:`result` replaces the estimate's)."""

    def __init__(self, loop: ControlLoop) -> None:
        self.loop = loop
        self.summary = RunSummary.for_mission(loop.mission, loop.guidance.path)
        loop.mission_listeners.append(self._mission_changed)

    def _mission_changed(self, mission: Mission, now: float) -> None:
        self.summary.change(self.loop.guidance.path, mission.obstacles)

    def check_finite(self, now: float, finite: bool, plant_t: float) -> None:
        """A plant state that is not finite (at plant time ``plant_t``) aborts the run."""
        if not finite:
            self.loop.fail(now, Stop(StopReason.PLANT_NON_FINITE, f"after {plant_t:.3f} s"))

    def add(self, now: float, cm: np.ndarray, step: ControlStep | None) -> None:
        """The true CM at ``now`` (and the guidance step of this tick, if any), while the run is active."""
        if self.loop.lifecycle.active:
            self.summary.add(now, cm, step)

    def result(self) -> dict:
        return self.summary.result()
