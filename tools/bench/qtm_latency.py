"""Pose arrival latency over QTM's TCP and UDP streaming, side by side in one run.

    python3 tools/bench/qtm_latency.py [--seconds 30] [--rate-hz 100] [--stream-hz 100] [--json]

The emulated QTM runs in a process of its own (``--serve``), capturing at ``--rate-hz`` on the
wall clock and stamping each frame with the monotonic time it was published (CLOCK_MONOTONIC is
shared by all processes of the machine). This process runs the daemon's driver twice at once, one
over TCP and one over UDP, both at ``--stream-hz``; a pose's latency is its arrival in the
driver's ``on_pose`` minus its publish time: packing, the socket, qtm-rt's parsing, the driver's
checks. Loopback only. Run it on a quiet machine: on a shared one the figures measure the
neighbours.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import numpy as np  # noqa: E402

from drivers.qtm_mocap import QtmDriverSpec, QtmMocap  # noqa: E402
from mamba_core.config.lab import QtmSpec  # noqa: E402
from mamba_core.config.scenario import MocapSim, QtmServerSim  # noqa: E402
from mamba_hil.precise_sleep import sleep_until  # noqa: E402
from sim_plant.qtm_server import QtmServer  # noqa: E402


async def serve(rate_hz: float, seconds: float) -> None:
    """The QTM side: prints its port, then captures a frame every period until ``seconds`` pass."""
    server = QtmServer(QtmSpec(host="127.0.0.1").model_copy(update={"port": 0}),
                       MocapSim(capture_rate_hz=rate_hz, server=QtmServerSim(discovery_port=None)))
    await server.start()
    print(server.port, flush=True)
    await asyncio.sleep(1.0)  # the drivers connect
    period, start = 1.0 / rate_hz, time.monotonic()
    k = 0
    while time.monotonic() - start < seconds:
        k += 1
        await sleep_until(start + k * period, 0.0012)
        server.publish(time.monotonic(), (0.01 * k, 0.0, 0.0, 0.0))  # t: the publish time itself
    await server.stop()


async def measure(port: int, stream_hz: float, seconds: float) -> dict[str, list[float]]:
    arrivals: dict[str, list[float]] = {"tcp": [], "udp": []}
    drivers = []
    for transport, delays in arrivals.items():
        spec = QtmDriverSpec(port=port, transport=transport, stream_rate_hz=stream_hz)
        drivers.append(QtmMocap(spec, lambda pose, d=delays: d.append(time.monotonic() - pose.t)))
    for driver in drivers:
        await driver.start()
    await asyncio.sleep(seconds + 1.5)
    for driver in drivers:
        await driver.stop()
    return arrivals


def summary(delays: list[float]) -> dict:
    if not delays:
        return {"poses": 0}
    ms = np.asarray(delays[5:] or delays) * 1e3  # the first poses include the stream's start
    return {"poses": len(delays), "median_ms": round(float(np.median(ms)), 4),
            "p90_ms": round(float(np.percentile(ms, 90)), 4), "p99_ms": round(float(np.percentile(ms, 99)), 4),
            "max_ms": round(float(ms.max()), 4)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=30.0)
    p.add_argument("--rate-hz", type=float, default=100.0, help="capture rate of the emulated QTM")
    p.add_argument("--stream-hz", type=float, default=100.0, help="Frequency:n the drivers stream at")
    p.add_argument("--json", action="store_true")
    p.add_argument("--serve", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    logging.basicConfig(level=logging.ERROR)  # the drivers' reconnect warnings when the server ends first
    if args.serve:
        asyncio.run(serve(args.rate_hz, args.seconds))
        return
    server = subprocess.Popen([sys.executable, __file__, "--serve", "--seconds", str(args.seconds),
                               "--rate-hz", str(args.rate_hz)], stdout=subprocess.PIPE, text=True)
    try:
        port = int(server.stdout.readline())
        result = {t: summary(d) for t, d in asyncio.run(measure(port, args.stream_hz, args.seconds)).items()}
    finally:
        server.wait(timeout=60)
    if args.json:
        print(json.dumps(result))
        return
    print(f"pose arrival latency, {args.seconds:g} s at {args.rate_hz:g} Hz capture, {args.stream_hz:g} Hz stream:")
    for transport, s in result.items():
        print(f"  {transport.upper()}: {s}")


if __name__ == "__main__":
    main()
