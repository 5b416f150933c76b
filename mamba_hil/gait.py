"""Lateral undulation (1) and the joint-limit clamp that every reference passes through."""

from __future__ import annotations

import numpy as np


def lateral_undulation(
    t: float, alpha: float, omega: float, delta: float, phi0: float, n_joints: int, amplitude_scale: float = 1.0
) -> np.ndarray:
    """phi_i = s*alpha*sin(omega t + (i-1) delta) + phi0 for i = 1..n_joints (rad).

    ``amplitude_scale`` in [0, 1] lets the daemon wind the gait down to a straight robot.
    """
    i = np.arange(n_joints)
    return amplitude_scale * alpha * np.sin(omega * t + i * delta) + phi0


def clamp_references(phi: np.ndarray, limit: float) -> np.ndarray:
    """References inside +-limit; anything non-finite becomes 0 (straight)."""
    phi = np.asarray(phi, dtype=float)
    return np.minimum(np.maximum(np.where(np.isfinite(phi), phi, 0.0), -limit), limit)  # np.clip: the same, slower
