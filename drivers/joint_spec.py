"""What the joint-bus drivers need to know: the CAN channel and the robot's joint modules.

Small specs of the drivers' own, so that ``drivers/`` works without the daemon; the application
layer converts the robot and lab files into them (:mod:`mamba_core.driver_specs`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True)
class CanChannel:
    """A python-can bus to open: ``can.Bus(interface=..., channel=..., bitrate=...)``."""

    interface: str = "socketcan"
    channel: str = "vcan0"
    bitrate: int = 1_000_000


@dataclass(frozen=True)
class JointModule:
    node_id: int  # 1..31: the module's DBC messages
    axis: Literal["horizontal", "vertical"]
    joint: int  # i of phi_i (horizontal modules drive the planar joints 1..n_joints)


@dataclass(frozen=True)
class JointBusSpec:
    """The robot as the daemon's end of the joint bus sees it."""

    modules: tuple[JointModule, ...]
    n_joints: int  # phi_1..phi_n_joints, each driven by one horizontal module
    limit_rad: float  # every reference sent is within +-limit_rad
    # A module whose references the interface refuses this long has missed them (its own watchdog holds by then)
    reference_timeout_s: float = 0.2

    def horizontal_modules(self) -> tuple[JointModule, ...]:
        return tuple(m for m in self.modules if m.axis == "horizontal")
