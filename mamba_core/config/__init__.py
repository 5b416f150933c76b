"""Configuration: YAML files validated at load into frozen, typed objects."""

from mamba_core.config.errors import ConfigError
from mamba_core.config.lab import LabConfig
from mamba_core.config.loader import (
    CONFIG_DIR,
    DEFAULT_SCENARIO,
    Mission,
    Obstacle,
    load_lab,
    load_mission,
    load_robot,
)
from mamba_core.config.robot import RobotConfig
from mamba_core.config.scenario import ScenarioConfig

__all__ = [
    "CONFIG_DIR",
    "DEFAULT_SCENARIO",
    "ConfigError",
    "LabConfig",
    "Mission",
    "Obstacle",
    "RobotConfig",
    "ScenarioConfig",
    "load_lab",
    "load_mission",
    "load_robot",
]
