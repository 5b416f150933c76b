"""``mamba-hil busload``: the joint bus's worst-case load, from the DBC and the rates a run uses.

The daemon sends one reference per module every control period (the scenario's ``control.rate_hz``);
the modules send their status at the robot's ``can.status_rate_hz``; the bit rate is the lab's.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict, dataclass

from drivers.can_wire import frame_bits_worst_case
from drivers.joint_protocol import JointProtocol
from mamba_core.config import load_mission
from mamba_core.config.robot import RobotConfig
from mamba_hil.arguments import integer, number

GOAL_PCT = 30.0
BITRATE = integer(10_000, 1_000_000, "bit/s")  # classic CAN; the lab file's can.bitrate has the same bounds


@dataclass(frozen=True)
class MessageLoad:
    message: str  # DBC name, with the node number as "nn"
    count: int  # frames of this kind per period (one per module)
    dlc: int
    bits_worst_case: int
    rate_hz: float
    bits_per_s: float


@dataclass(frozen=True)
class BusLoad:
    robot: str
    modules: int
    bitrate: int
    messages: tuple[MessageLoad, ...]
    frames_per_s: float
    bits_per_s: float
    load_pct: float
    goal_pct: float

    @property
    def within_goal(self) -> bool:
        return self.load_pct <= self.goal_pct


def compute_bus_load(robot: RobotConfig, reference_rate_hz: float, bitrate: int, protocol: JointProtocol,
                     goal_pct: float = GOAL_PCT) -> BusLoad:
    """Periodic traffic: one reference per module at ``reference_rate_hz`` (the daemon's control rate), one
    status per module at the robot's ``can.status_rate_hz``."""
    nodes = [m.node_id for m in robot.modules]
    kinds = (
        ("JointRef_nn", [protocol.reference_message(n) for n in nodes], reference_rate_hz),
        ("JointStatus_nn", [protocol.status_message(n) for n in nodes], robot.can.status_rate_hz),
    )
    rows = []
    for name, messages, rate in kinds:
        bits = [frame_bits_worst_case(m.length, m.is_extended_frame) for m in messages]
        rows.append(MessageLoad(name, len(messages), messages[0].length, max(bits), float(rate), float(sum(bits) * rate)))
    bits_per_s = sum(r.bits_per_s for r in rows)
    frames_per_s = sum(r.count * r.rate_hz for r in rows)
    return BusLoad(robot.name, len(nodes), bitrate, tuple(rows), frames_per_s, bits_per_s, 100.0 * bits_per_s / bitrate, goal_pct)


def render(load: BusLoad) -> str:
    lines = [
        f"CAN joint bus of robot {load.robot!r}: {load.modules} modules at {load.bitrate / 1000:g} kbit/s, "
        "worst-case bit stuffing",
        f"{'message':<16}{'frames':>7}{'DLC':>5}{'bits':>6}{'rate Hz':>9}{'kbit/s':>9}",
    ]
    for r in load.messages:
        lines.append(
            f"{r.message:<16}{r.count:>7}{r.dlc:>5}{r.bits_worst_case:>6}{r.rate_hz:>9.1f}{r.bits_per_s / 1000:>9.1f}"
        )
    verdict = "OK" if load.within_goal else "OVER THE GOAL"
    lines.append(
        f"total: {load.frames_per_s:.0f} frames/s, {load.bits_per_s / 1000:.1f} kbit/s = {load.load_pct:.2f} % "
        f"(goal <= {load.goal_pct:g} %): {verdict}"
    )
    return "\n".join(lines)


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("busload", help="worst-case CAN bus load of the joint bus", description=__doc__)
    parser.add_argument("--config", required=True, metavar="FILE",
                        help="scenario YAML: its control.rate_hz, its robot's modules and status rate, its lab's bit rate")
    parser.add_argument("--lab", metavar="FILE", help="lab YAML whose can.bitrate to use, instead of the scenario's")
    parser.add_argument("--bitrate", type=BITRATE, help="bit/s (classic CAN: 10000..1000000), overrides the lab's")
    parser.add_argument("--goal-pct", type=number(0.0, 100.0, "%", low_open=True), default=GOAL_PCT,
                        help="load limit in %% (default %(default)s)")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    mission = load_mission(args.config, lab_path=args.lab)
    bitrate = args.bitrate if args.bitrate is not None else mission.lab.can.bitrate
    load = compute_bus_load(mission.robot, mission.scenario.control.rate_hz, bitrate, JointProtocol(), args.goal_pct)
    if args.json:
        print(json.dumps({**asdict(load), "within_goal": load.within_goal}, indent=2))
    else:
        print(render(load))
    return 0 if load.within_goal else 1
