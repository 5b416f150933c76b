"""The driver's UDP transport (``lab.qtm.transport: udp``): commands and events on TCP, frames as
datagrams to a socket the driver owns; loss, duplicates, reordering, a silent stream, and spoofers."""

from __future__ import annotations

import asyncio
import socket
import subprocess
import sys
from pathlib import Path

from drivers.qtm_mocap import QtmMocap
from mamba_core.config.scenario import MocapSim, QtmServerSim
from mamba_vocabulary.samples import PoseSample
from sim_plant.qtm_server import QtmServer
from support.asyncio_support import run, until
from test_qtm_mocap import ScriptedQtm, assert_matches, driver_spec, frame, lockstep, pose_at, spec


async def udp_stream(**changes) -> tuple[QtmServer, list[PoseSample], QtmMocap]:
    """An emulator (100 Hz capture) and the driver streaming from it over UDP, collecting what it delivers."""
    server = QtmServer(spec(), MocapSim(capture_rate_hz=100.0, server=QtmServerSim(discovery_port=None)))
    await server.start()
    samples: list[PoseSample] = []
    mocap = QtmMocap(driver_spec(server.port, transport="udp", **changes), samples.append)
    await mocap.start()
    return server, samples, mocap


def test_udp_stream_from_the_emulator_delivers_the_same_world_poses() -> None:
    async def scenario():
        server, samples, mocap = await udp_stream()
        assert mocap.connected and mocap.udp_port is not None
        await lockstep(server, samples, range(100))
        assert [s.frame for s in samples] == list(range(10, 101, 10))
        for sample in samples:
            assert_matches(sample, sample.frame - 1)
        (client,) = server._clients
        assert client.stream.udp_target == ("127.0.0.1", mocap.udp_port)  # frames went by UDP, not TCP
        stats = mocap.stats
        assert (stats.received, stats.rejected, stats.gaps) == (10, 0, 0)
        await mocap.stop()
        await server.stop()

    run(scenario())


def test_lost_duplicated_and_reordered_datagrams_are_handled_by_frame_number() -> None:
    async def scenario():
        fake = ScriptedQtm()
        samples: list[PoseSample] = []
        mocap = QtmMocap(driver_spec(await fake.start(), transport="udp"), samples.append)
        await mocap.start()
        assert mocap.connected and fake.udp_port == mocap.udp_port
        fake.current = frame(10)  # what QTM says on TCP its current frame is: the sender's stream is its
        sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sender.bind(("127.0.0.1", 0))
        stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        stranger.bind(("127.0.0.2", 0))  # not QTM's address: ignored
        stranger.sendto(frame(5), ("127.0.0.1", mocap.udp_port))
        # Frame step 10 (100 Hz capture, 10 Hz stream): 30 is lost, 20 comes twice, 40 before 50 ... 60.
        for number in (10, 20, 20, 50, 40, 60):
            sender.sendto(frame(number), ("127.0.0.1", mocap.udp_port))
        sender.sendto(b"\x08\x00\x00\x00\x03\x00\x00\x00", ("127.0.0.1", mocap.udp_port))  # a Data header, no body
        await until(lambda: len(samples) == 4 and mocap.stats.rejected == 3)
        sender.close()
        stranger.close()
        stats = mocap.stats
        await mocap.stop()
        await fake.stop()
        return [s.frame for s in samples], stats

    frames, stats = run(scenario())
    assert frames == [10, 20, 50, 60]
    assert (stats.duplicates, stats.late, stats.gaps, stats.rejected) == (1, 1, 2, 3)


def test_a_silent_udp_stream_makes_the_driver_reconnect() -> None:
    async def scenario():
        fake = ScriptedQtm()
        mocap = QtmMocap(driver_spec(await fake.start(), transport="udp"), lambda pose: None, stream_timeout_s=0.3)
        await mocap.start()
        await until(lambda: mocap.stats.reconnects >= 1 and fake.streaming >= 2)
        stats = mocap.stats
        await mocap.stop()
        await fake.stop()
        return stats

    stats = run(scenario())
    assert stats.stream_timeouts >= 1


def test_a_udp_stream_the_server_refuses_leaves_the_driver_retrying() -> None:
    """Never connected, not even while a stream request waits for its refusal (a slow QTM, a loaded machine)."""
    async def scenario():
        fake = ScriptedQtm(refuse_udp=True, refuse_after_s=0.2)
        mocap = QtmMocap(driver_spec(await fake.start(), transport="udp"), lambda pose: None)
        await mocap.start()
        assert not mocap.connected
        await until(lambda: fake.handshakes >= 3)  # retried every reconnect_s, nothing raised meanwhile
        assert not mocap.connected and mocap.stats.reconnects == 0
        await mocap.stop()
        await fake.stop()

    run(scenario())


# --- spoofing (issue 23 §1): another process on QTM's host sends Data packets to the driver's port ---

SPOOFER = """
import socket, sys, time
import numpy as np
from sim_plant import qtm_codec as codec
from sim_plant.qtm_codec import BodyPose, Component
port, first = int(sys.argv[1]), int(sys.argv[2])
sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
sock.bind(("127.0.0.1", 0))
body = BodyPose((5000.0, -3000.0, 100.0), np.eye(3), residual_mm=0.5)  # a fixed pose, 6 m from the robot
n = first
print("spoofing", flush=True)
while True:
    sock.sendto(codec.data(10_000 * n, n, [codec.sixd_component(Component.Component6dEulerRes, [body])]),
                ("127.0.0.1", port))
    n += 10
    time.sleep(0.002)
"""


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def test_a_spoofing_process_on_the_same_host_changes_nothing() -> None:
    """A second process sends 500 Data packets a second (the project's one wire definition, from 5e7 on,
    a fixed pose) to the driver's UDP port from before the driver starts: every frame delivered is the
    emulator's, exactly as without it."""
    port = _free_udp_port()
    spoofer = subprocess.Popen([sys.executable, "-c", SPOOFER, str(port), str(50_000_000)],
                               stdout=subprocess.PIPE, cwd=Path(__file__).resolve().parents[1])
    try:
        assert spoofer.stdout.readline() == b"spoofing\n"

        async def scenario():
            server, samples, mocap = await udp_stream(udp_port=port)
            await asyncio.sleep(0.2)  # the spoofer's datagrams race the stream's first
            await lockstep(server, samples, range(200))
            stats = mocap.stats
            await mocap.stop()
            await server.stop()
            return samples, stats

        samples, stats = run(scenario())
    finally:
        spoofer.kill()
        spoofer.wait()
    assert [s.frame for s in samples] == list(range(10, 201, 10))
    for sample in samples:
        assert_matches(sample, sample.frame - 1)
    assert stats.foreign > 50 and stats.rejected == 0 and stats.reconnects == 0, stats


def test_a_second_source_with_qtms_own_frame_numbers_ends_the_stream() -> None:
    """A spoofer that knows QTM's frame numbers (it could ask QTM itself) and sends them with another pose:
    either source may be the impostor, so the driver delivers nothing more (the daemon's pose timeouts then
    stop the run): never a stream that may be someone else's."""
    async def scenario():
        server, samples, mocap = await udp_stream()
        await lockstep(server, samples, range(50))
        spoofer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        spoofer.bind(("127.0.0.1", 0))
        genuine, port = len(samples), mocap.udp_port
        for k in range(50, 150):
            server.publish(0.01 * k, pose_at(k))
            if (k + 1) % 10 == 0:
                spoofer.sendto(frame(k + 1, position=(5000.0, -3000.0, 100.0)), ("127.0.0.1", port))
                await asyncio.sleep(0.01)
        stats = mocap.stats
        await mocap.stop()
        await server.stop()
        spoofer.close()
        return samples, genuine, stats

    samples, genuine, stats = run(scenario())
    assert stats.contested >= 1
    assert len(samples) <= genuine + 1  # at most the frame the first spoofed one raced
    for sample in samples:
        assert_matches(sample, sample.frame - 1)  # none of the spoofer's poses
