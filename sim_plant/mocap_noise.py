"""The simulated mocap's measurement model: what the cameras make of the head body's true pose.

One model for every simulated pose source (the emulated QTM server and the wire-free closed loop):
Gaussian noise on the position (``position_noise_m`` per axis) and on the heading
(``heading_noise_deg``), and dropouts (``dropout_probability``: the body is not tracked in that
frame), from a seeded RNG. Every frame draws the same numbers whatever happens, so the noise
sequence of a seed does not depend on dropouts or on poses the plant could not give.
"""

from __future__ import annotations

import math

import numpy as np

from mamba_core.config.scenario import MocapSim

WorldPose = tuple[float, float, float, float]  # x, y, z (m), heading (rad)


class MocapNoise:
    def __init__(self, mocap_sim: MocapSim, seed: int) -> None:
        self._sim = mocap_sim
        self._rng = np.random.default_rng(seed)
        self._heading_noise_rad = math.radians(mocap_sim.heading_noise_deg)

    @property
    def residual_m(self) -> float:
        """What QTM would report as the body's residual: the configured position noise."""
        return self._sim.position_noise_m

    def observe(self, pose: WorldPose | None) -> WorldPose | None:
        """The measured pose of one frame, or None when the body is lost (dropout or no pose).
        The heading is not wrapped: each consumer puts it in its own range."""
        dropped = self._rng.random() < self._sim.dropout_probability
        n = self._rng.normal(size=4)
        if pose is None or dropped:
            return None
        x, y, z, heading = pose
        sigma = self._sim.position_noise_m
        return x + sigma * n[0], y + sigma * n[1], z + sigma * n[2], heading + self._heading_noise_rad * n[3]
