"""``mamba-hil mocap-bridge`` end to end: emulated QTM -> bridge process -> zenoh -> the daemon's link.

The same QTM frames also reach a QtmMocap in this process directly; every pose that arrives over
zenoh must be exactly the sample the direct connection made of the same frame.
"""

from __future__ import annotations

import asyncio
import math
import os
import signal
import sys
from pathlib import Path

import pytest
import yaml

from drivers.qtm_mocap import QtmMocap
from drivers.zenoh_link import ZenohLink
from drivers.zenoh_settings import SessionSpec
from mamba_core.config.lab import QtmSpec
from mamba_core.config.scenario import MocapSim
from mamba_core.driver_specs import qtm_driver_spec
from mamba_hil import cli
from mamba_hil.stop_signals import STOP_SIGNALS
from sim_plant.qtm_server import QtmServer
from support.zenoh_support import WAIT_S, Inbox, endpoint, free_port, pose_fields

REPO = Path(__file__).resolve().parents[1]
NOISE_M, NOISE_DEG = 0.002, 0.5
MOCAP = MocapSim(capture_rate_hz=100.0, position_noise_m=NOISE_M, heading_noise_deg=NOISE_DEG,
                 dropout_probability=0.2)


def plant_pose(t: float) -> tuple[float, float, float, float]:
    return 1.0 + 0.1 * t, -0.5 + 0.05 * t, -0.2, 0.3 + 0.2 * math.sin(t)


async def _until(predicate, what: str) -> None:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + WAIT_S
    while not predicate():
        if loop.time() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.005)


async def _run_bridge(tmp_path: Path) -> tuple[list, list, list[str], int | None, str]:
    server = QtmServer(QtmSpec(host="127.0.0.1").model_copy(update={"port": 0}), MOCAP, seed=7)  # 0: free port
    await server.start()
    port = free_port()
    lab = {"name": "bridge-test",
           "qtm": {"host": "127.0.0.1", "port": server.port, "stream_rate_hz": 10},
           "zenoh": {"listen": [], "connect": [endpoint(port)]}}
    (tmp_path / "lab.yaml").write_text(yaml.safe_dump(lab))
    qtm_spec = QtmSpec(host="127.0.0.1", port=server.port, stream_rate_hz=10)
    via_zenoh, direct = Inbox(), Inbox()
    link = ZenohLink(SessionSpec(listen=[endpoint(port)]))
    link.subscribe_poses(via_zenoh)
    mocap = QtmMocap(qtm_driver_spec(qtm_spec), on_pose=direct)
    bridge = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "mamba_hil.cli", "mocap-bridge", "--config", str(tmp_path / "lab.yaml"),
        cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)},
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
    t, step = 0.0, 1.0 / MOCAP.capture_rate_hz

    async def capture(frames: int) -> None:
        nonlocal t
        for k in range(frames):
            t += step
            server.publish(t, plant_pose(t))
            # One streamed frame per 10 captures: let each leave before the next, as QTM paces them.
            await asyncio.sleep(0.001 if k % 10 == 9 else 0)
        await server.drain()

    try:
        await mocap.start()
        ready = await asyncio.wait_for(bridge.stdout.readline(), WAIT_S)
        assert b"(streaming)" in ready, ready
        # Capture until poses come through zenoh (the bridge's subscription match takes a moment),
        # then a known stretch of 4 s of frames.
        while not via_zenoh.items:
            await capture(10)
            await asyncio.sleep(0.02)
        first = via_zenoh.items[0].frame
        await capture(400)
        last = server.frames_published
        await _until(lambda: any(p.frame == last for p in via_zenoh.items)
                     and any(p.frame == last for p in direct.items), "the last frame on both routes")
        bridge.send_signal(signal.SIGTERM)
        out, err = await asyncio.wait_for(bridge.communicate(), WAIT_S)
        return ([p for p in via_zenoh.items if p.frame >= first], [p for p in direct.items if p.frame >= first],
                out.decode().splitlines(), bridge.returncode, err.decode())
    finally:
        if bridge.returncode is None:
            bridge.kill()
            await bridge.wait()
        await mocap.stop()
        link.close()
        await server.stop()


def test_a_pose_over_zenoh_is_the_sample_qtm_gives_directly(tmp_path):
    via_zenoh, direct, out, returncode, err = asyncio.run(_run_bridge(tmp_path))
    assert returncode == 0, err
    assert [pose_fields(p) for p in via_zenoh] == [pose_fields(p) for p in direct]
    assert len(via_zenoh) >= 40  # 4 s at 10 Hz, plus the frames before
    lost = [p for p in via_zenoh if not p.valid]
    assert lost and all(math.isnan(p.x) for p in lost)  # dropouts travel as invalid samples
    for sample in via_zenoh:
        if sample.valid:
            x, y, _, heading = plant_pose(sample.t)
            assert math.hypot(sample.x - x, sample.y - y) < 6 * NOISE_M * math.sqrt(2)
            assert abs(math.remainder(sample.heading - heading, math.tau)) < 6 * math.radians(NOISE_DEG)
    assert "forwarded" in out[-1] and "zenoh publish errors 0" in out[-1]


def test_the_bridge_refuses_a_remote_endpoint_without_access_control(tmp_path, capsys):
    (tmp_path / "lab.yaml").write_text("zenoh:\n  listen: ['tcp/0.0.0.0:7447']\n")
    assert cli.main(["mocap-bridge", "--config", str(tmp_path / "lab.yaml")]) == 2
    err = capsys.readouterr().err
    assert "zenoh.listen: tcp/0.0.0.0:7447" in err and "access_control" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("sig", STOP_SIGNALS, ids=lambda s: s.name)
def test_every_stop_signal_ends_the_bridge_in_order_with_its_summary(tmp_path, sig):
    """A dropped ssh session (SIGHUP) stops the bridge as Ctrl-C and a service stop do: exit 0, summary."""
    lab = {"name": "bridge-test", "qtm": {"host": "127.0.0.1", "port": free_port()},  # no QTM there
           "zenoh": {"listen": [endpoint(free_port())]}}
    (tmp_path / "lab.yaml").write_text(yaml.safe_dump(lab))

    async def run() -> tuple[int | None, list[str], str]:
        bridge = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "mamba_hil.cli", "mocap-bridge", "--config", str(tmp_path / "lab.yaml"),
            cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)},
            stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
        try:
            first = await asyncio.wait_for(bridge.stdout.readline(), WAIT_S)
            assert b"not reachable yet" in first, first
            bridge.send_signal(sig)
            out, err = await asyncio.wait_for(bridge.communicate(), WAIT_S)
            return bridge.returncode, [first.decode(), *out.decode().splitlines()], err.decode()
        finally:
            if bridge.returncode is None:
                bridge.kill()
                await bridge.wait()

    returncode, out, err = asyncio.run(run())
    assert returncode == 0, err
    assert out[-1].startswith("mocap-bridge: forwarded 0 poses"), out
