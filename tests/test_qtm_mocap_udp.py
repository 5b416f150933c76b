"""The driver's UDP transport (``lab.qtm.transport: udp``): commands and events on TCP, frames as
datagrams to a socket the driver owns; loss, duplicates, reordering and a silent stream."""

from __future__ import annotations

import socket

from asyncio_support import run, until
from drivers.qtm_mocap import QtmMocap
from mamba_vocabulary.samples import PoseSample
from mamba_hil.config.scenario import MocapSim, QtmServerSim
from sim_plant.qtm_server import QtmServer
from test_qtm_mocap import ScriptedQtm, assert_matches, driver_spec, frame, lockstep, spec


def test_udp_stream_from_the_emulator_delivers_the_same_world_poses() -> None:
    async def scenario():
        server = QtmServer(spec(), MocapSim(capture_rate_hz=100.0, server=QtmServerSim(discovery_port=None)))
        await server.start()
        samples: list[PoseSample] = []
        mocap = QtmMocap(driver_spec(server.port, transport="udp"), samples.append)
        await mocap.start()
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
