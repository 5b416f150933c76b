"""The CAN side of a lockstep tick, alone: per-frame codec cost and per-tick bus cost.

    .venv/bin/python tools/bench/canbus.py codec --frames 20000
    .venv/bin/python tools/bench/canbus.py tick --ticks 2000 [--bus inprocess|virtual] [--capture can.log]
    tools/vcan-run -- .venv/bin/python tools/bench/canbus.py tick --ticks 300 --bus socketcan --channel vcan0

``tick`` runs what every lockstep tick does on the joint bus: the daemon sends 18 references, the
emulated modules receive them and send 18 status frames, the daemon reads those (``--capture``: with the
run's CAN capture into that file, its Notifier thread included in the cost). For instruction
counts (wall-clock figures mean little on a shared machine), run it under callgrind twice and take
the difference, which leaves out start-up and imports:

    valgrind --tool=callgrind --callgrind-out-file=/tmp/cg.%p .venv/bin/python tools/bench/canbus.py tick --ticks 100
    valgrind --tool=callgrind --callgrind-out-file=/tmp/cg.%p .venv/bin/python tools/bench/canbus.py tick --ticks 300
    (Ir of the second - Ir of the first) / 200 = instructions per tick

It imports the project from the venv (``pip install -e .``) or from ``PYTHONPATH``: the same script runs
on the code before the compiled codec and the in-process bus (``PYTHONPATH`` at a checkout of it; that
code has no ``inprocess`` interface, so give it ``--bus virtual``).
"""

from __future__ import annotations

import argparse
import inspect
import sys
import time
import uuid

import can
import numpy as np

from drivers.joint_bus import JointBus
from drivers.joint_protocol import JointProtocol, Status
from sim_plant.joint_modules import EmulatedModules

try:
    from mamba_core.config import CONFIG_DIR, load_robot
except ModuleNotFoundError:  # the code before the core package (issue 25)
    from mamba_hil.config import CONFIG_DIR, load_robot

ROBOT = load_robot(CONFIG_DIR / "robot" / "mamba.yaml")


def _joint_bus(bus: can.BusABC, clock) -> JointBus:
    if "robot" in inspect.signature(JointBus).parameters:  # the code before the drivers took their own spec
        return JointBus(ROBOT, bus=bus, clock=clock)
    try:
        from mamba_core.driver_specs import joint_bus_spec
    except ModuleNotFoundError:
        try:  # the code before the core package (issue 25)
            from mamba_hil.driver_specs import joint_bus_spec
        except ModuleNotFoundError:  # the code before the QTM driver's spec was built beside CAN's (mamba_hil/can_wiring.py)
            from mamba_hil.can_wiring import joint_bus_spec

    return JointBus(joint_bus_spec(ROBOT), bus=bus, clock=clock)


class _StillPlant:
    def set_reference(self, joint: int, angle_rad: float) -> None: ...
    def set_mode(self, joint: int, mode: str) -> None: ...
    def joint_angles(self) -> np.ndarray:
        return np.zeros(ROBOT.n_joints)


def _simulated_clock(interface: str, clock, txqueuelen: int) -> dict:
    """The in-process bus on the tick's clock, as in lockstep (its wire then keeps simulated time: without it
    the frames would take real time on the wire); older code had no clock and no transmit queue there."""
    if interface != "inprocess":
        return {}
    from drivers.inprocess_bus import InProcessBus

    return {"clock": clock, "txqueuelen": txqueuelen} if "clock" in inspect.signature(InProcessBus).parameters else {}


def codec(frames: int) -> float:
    """Seconds per frame: encode a reference and decode a status, ``frames`` times each."""
    protocol = JointProtocol()
    status = protocol.encode_status(Status(5, 0.1, 25.0, 7, True, "tracking", frozenset(), 3))
    started = time.perf_counter()
    for k in range(frames):
        protocol.encode_reference(5, 0.25, True, k)
        protocol.decode(status)
    return (time.perf_counter() - started) / (2 * frames)


def tick(ticks: int, interface: str, capture: str | None = None, channel: str | None = None) -> float:
    """Seconds per lockstep tick of the joint bus (36 frames), with the capture into ``capture`` if given;
    both ends on ``channel`` (default: a channel of their own, for the in-process and virtual buses)."""
    now = {"t": 0.0}
    channel = channel or f"bench-{uuid.uuid4().hex}"
    # the modules' end queues a frame per module (mamba_core.driver_specs.inprocess_pair), the daemon's the lab's 10
    ends = [can.Bus(interface=interface, channel=channel, **_simulated_clock(interface, lambda: now["t"], queue))
            for queue in (10, len(ROBOT.modules))]
    daemon = _joint_bus(ends[0], lambda: now["t"])
    modules = EmulatedModules(ROBOT, _StillPlant(), bus=ends[1])
    phi = np.radians(np.linspace(-20, 20, ROBOT.n_joints))
    if capture is not None:
        daemon.start_capture(capture, lambda: now["t"])
    try:
        started = time.perf_counter()
        for k in range(ticks + 1):  # as a lockstep tick: the status sent in the last one is read at this one
            now["t"] = 0.02 * k
            daemon.poll()
            if k < ticks:
                daemon.send_references(phi)
                modules.tick(now["t"])
        if capture is not None:
            daemon.stop_capture()
        elapsed = time.perf_counter() - started
        assert daemon.stats.status == ticks * len(ROBOT.modules), daemon.stats
        return elapsed / ticks if ticks else 0.0
    finally:
        for end in ends:
            end.shutdown()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="what", required=True)
    p = sub.add_parser("codec", help="encode + decode per frame")
    p.add_argument("--frames", type=int, default=20000)
    p = sub.add_parser("tick", help="the joint bus's share of one lockstep tick")
    p.add_argument("--ticks", type=int, default=2000)
    p.add_argument("--bus", default="inprocess", help="python-can interface (default inprocess)")
    p.add_argument("--capture", metavar="FILE", help="with the run's CAN capture into FILE (candump -L)")
    p.add_argument("--channel", help="both ends on this channel (socketcan: vcan0 inside tools/vcan-run)")
    args = parser.parse_args()
    if args.what == "codec":
        print(f"codec: {codec(args.frames) * 1e6:.2f} us per frame (encode or decode)")
    else:
        per_tick = tick(args.ticks, args.bus, args.capture, args.channel)
        print(f"tick ({args.bus}{', capture' if args.capture else ''}): {per_tick * 1e6:.1f} us per tick of 36 frames")
    return 0


if __name__ == "__main__":
    sys.exit(main())
