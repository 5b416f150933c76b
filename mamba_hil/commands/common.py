"""Command-line options shared by the commands that load a run configuration."""

from __future__ import annotations

import argparse
from dataclasses import replace

from mamba_core.config import LabConfig, Mission, load_mission
from mamba_core.config.loader import validate
from mamba_hil.arguments import PORT
from mamba_hil.zenoh_session import check_lab


def add_config_arguments(p: argparse.ArgumentParser, default: str | None = None) -> None:
    p.add_argument("--config", default=default, required=default is None, metavar="FILE",
                   help="scenario YAML (it names its robot and lab files)" + (" (default: fig7)" if default else ""))
    p.add_argument("--lab", default=None, metavar="FILE", help="lab YAML, instead of the scenario's")
    p.add_argument("--can-interface", choices=("socketcan", "virtual"), default=None,
                   help="the joint bus: socketcan (a kernel interface, see --can-channel) or virtual (a bus inside "
                        "this process, nobody else on it); overrides the lab's can.interface")
    p.add_argument("--can-channel", default=None, metavar="NAME",
                   help="the SocketCAN interface, e.g. can0, vcan0; overrides the lab's can.channel")
    p.add_argument("--qtm-host", default=None, metavar="HOST",
                   help="the QTM computer's name or address; overrides the lab's qtm.host")
    p.add_argument("--qtm-port", type=PORT, default=None, metavar="PORT",
                   help="QTM's real-time TCP port (the emulator's, for sim and run --with-sim); overrides the "
                        "lab's qtm.port (default 22223)")


def mission_from_args(args: argparse.Namespace) -> Mission:
    """Load the mission and apply the command-line overrides, validated like the files."""
    mission = load_mission(args.config, lab_path=args.lab)
    check_lab(mission.lab, mission.lab_path or mission.scenario_path)
    data = mission.lab.model_dump()
    overrides = {
        ("can", "interface"): args.can_interface,
        ("can", "channel"): args.can_channel,
        ("qtm", "host"): args.qtm_host,
        ("qtm", "port"): args.qtm_port,
    }
    changed = False
    for (section, key), value in overrides.items():
        if value is not None:
            data[section][key] = value
            changed = True
    if not changed:
        return mission
    lab = validate(LabConfig, data, mission.lab_path or mission.scenario_path)
    return replace(mission, lab=lab)
