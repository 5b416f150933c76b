"""The emulated QTM against independent clients: the real qtm-rt package and a raw socket doing
the C++ SDK's handshake. Everything on 127.0.0.1 with a free port."""

from __future__ import annotations

import asyncio
import math
import socket
import struct
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import qtm_rt
from qtm_rt.packet import QRTEvent, QRTPacket

from mamba_core.config.lab import QtmSpec, QtmTransform
from mamba_core.config.scenario import MocapSim, QtmServerSim
from mamba_vocabulary.angles import wrap
from sim_plant import qtm_codec as codec
from sim_plant.qtm_codec import Event
from sim_plant.qtm_server import QtmServer
from support.asyncio_support import run

HEADER = struct.Struct("<II")
ERROR, COMMAND, XML, DATA, NO_MORE_DATA, EVENT = 0, 1, 2, 3, 4, 6
TRANSFORM = QtmTransform(translation_m=(2.0, -1.0, 0.4), yaw_deg=-60.0)


def spec(**changes) -> QtmSpec:
    return QtmSpec(world_from_qtm=TRANSFORM, **changes).model_copy(update={"port": 0})


def pose_at(k: int) -> tuple[float, float, float, float]:
    """A head pose that changes every frame, in the world frame."""
    return (1.0 + 0.01 * k, -0.5 + 0.02 * k, 0.15, wrap(0.3 + 0.1 * k))


def world_from_qtm_in_test(position_mm, heading_deg) -> np.ndarray:
    """The lab transform written out independently of the driver: p_w = Rz(yaw) p_q + t."""
    yaw = math.radians(TRANSFORM.yaw_deg)
    p = np.asarray(position_mm, dtype=float) / 1000.0
    rz = np.array([[math.cos(yaw), -math.sin(yaw), 0.0], [math.sin(yaw), math.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    xyz = rz @ p + np.asarray(TRANSFORM.translation_m)
    return np.append(xyz, wrap(math.radians(heading_deg) + yaw))


class RawClient:
    """A plain socket client that speaks the protocol the way the C++ SDK does."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader, self.writer = reader, writer

    @classmethod
    async def connect(cls, port: int) -> "RawClient":
        return cls(*await asyncio.open_connection("127.0.0.1", port))

    def send(self, text: str) -> None:
        payload = text.encode() + b"\0"
        self.writer.write(HEADER.pack(HEADER.size + len(payload), COMMAND) + payload)

    async def read(self) -> tuple[int, bytes]:
        size, kind = HEADER.unpack(await self.reader.readexactly(HEADER.size))
        return kind, await self.reader.readexactly(size - HEADER.size)

    async def command(self, text: str) -> tuple[int, bytes]:
        self.send(text)
        return await self.read()

    async def packets_until_state(self) -> list[tuple[int, bytes]]:
        """Everything the server sent before it answers GetState (replies come in order)."""
        self.send("GetState")
        packets = []
        while True:
            kind, payload = await self.read()
            if kind == EVENT:
                return packets
            packets.append((kind, payload))

    def close(self) -> None:
        self.writer.close()


async def served(mocap_sim: MocapSim | None = None) -> tuple[QtmServer, RawClient]:
    """An emulator on a free port (no discovery) and a raw client past the welcome."""
    server = QtmServer(spec(), mocap_sim or MocapSim(server=QtmServerSim(discovery_port=None)))
    await server.start()
    client = await RawClient.connect(server.port)
    await client.read()
    return server, client


def data_frames(packets: list[tuple[int, bytes]]) -> list[int]:
    return [QRTPacket(p).framenumber for kind, p in packets if kind == DATA]


def test_qtm_rt_reads_parameters_state_and_byte_order() -> None:
    async def scenario():
        server = QtmServer(spec(), MocapSim(capture_rate_hz=100.0), other_bodies=("wand",))
        await server.start()
        conn = await qtm_rt.connect("127.0.0.1", port=server.port, version="1.25")
        assert conn is not None
        root = ET.fromstring(await conn.get_parameters(["6d"]))
        assert [n.text for n in root.findall("The_6D/Body/Name")] == ["wand", "mamba_head"]
        general = ET.fromstring(await conn.get_parameters(["general"]))
        assert general.findtext("General/Frequency") == "100"
        assert await conn.get_state() == QRTEvent.EventConnected
        assert await conn.byte_order() == b"Byte order is little endian"
        conn.disconnect()
        await server.stop()

    run(scenario())


@pytest.mark.parametrize("component", ["6deuler", "6d"])
def test_qtm_rt_streams_the_published_pose_exactly_without_noise(component: str) -> None:
    async def scenario():
        server = QtmServer(spec(), MocapSim(capture_rate_hz=100.0), other_bodies=("wand",))
        await server.start()
        conn = await qtm_rt.connect("127.0.0.1", port=server.port)
        packets: list[QRTPacket] = []
        await conn.stream_frames(components=[component], on_packet=packets.append)
        for k in range(20):
            server.publish(0.01 * k, pose_at(k))
        while len(packets) < 20:
            await asyncio.sleep(0.005)
        for k, packet in enumerate(packets):
            assert packet.framenumber == k + 1
            assert packet.timestamp == 10_000 * k
            if component == "6deuler":
                _, bodies = packet.get_6d_euler()
                position, (roll, pitch, yaw) = bodies[1]
                assert (roll, pitch) == pytest.approx((0.0, 0.0), abs=1e-4)
            else:
                _, bodies = packet.get_6d()
                position, rotation = bodies[1]
                yaw = math.degrees(math.atan2(rotation.matrix[1], rotation.matrix[0]))  # column-major
            assert all(math.isnan(v) for v in bodies[0][0])  # the other body is not tracked
            got = world_from_qtm_in_test(position, yaw)
            assert got[:3] == pytest.approx(pose_at(k)[:3], abs=1e-5)  # float32 on the wire
            assert abs(wrap(got[3] - pose_at(k)[3])) < 1e-5
        conn.disconnect()
        await server.stop()

    run(scenario())


def test_qtm_rt_pose_error_matches_the_configured_noise() -> None:
    sigma_m, sigma_deg, n = 0.002, 0.5, 400
    mocap = MocapSim(capture_rate_hz=100.0, position_noise_m=sigma_m, heading_noise_deg=sigma_deg)

    async def scenario():
        server = QtmServer(spec(), mocap, seed=3)
        await server.start()
        conn = await qtm_rt.connect("127.0.0.1", port=server.port)
        packets: list[QRTPacket] = []
        await conn.stream_frames(components=["6deuler"], on_packet=packets.append)
        for k in range(n):
            server.publish(0.01 * k, pose_at(k))
        while len(packets) < n:
            await asyncio.sleep(0.005)
        errors = []
        for k, packet in enumerate(packets):
            position, euler = packet.get_6d_euler()[1][0]
            got = world_from_qtm_in_test(position, euler.a3)
            errors.append([*(got[:3] - pose_at(k)[:3]), wrap(got[3] - pose_at(k)[3])])
        conn.disconnect()
        await server.stop()
        return np.array(errors)

    errors = run(scenario())
    std = errors.std(axis=0)
    assert std[:3] == pytest.approx([sigma_m] * 3, rel=0.2)
    assert std[3] == pytest.approx(math.radians(sigma_deg), rel=0.2)
    assert np.abs(errors.mean(axis=0)[:3]).max() < 4 * sigma_m / math.sqrt(n)
    assert np.abs(errors[:, :3]).max() < 6 * sigma_m


def test_same_seed_same_noise() -> None:
    mocap = MocapSim(position_noise_m=0.01, heading_noise_deg=1.0, dropout_probability=0.3)

    async def frames(seed: int) -> list[bytes]:
        server = QtmServer(spec(), mocap, seed=seed)
        await server.start()
        client = await RawClient.connect(server.port)
        await client.read()
        await client.command("StreamFrames AllFrames 6DEuler")  # NoMoreData: nothing published yet
        for k in range(30):
            server.publish(0.01 * k, pose_at(k))
        packets = await client.packets_until_state()
        client.close()
        await server.stop()
        return [p for _, p in packets]

    assert run(frames(5)) == run(frames(5))
    assert run(frames(5)) != run(frames(6))


def test_cpp_sdk_handshake_and_version_limits() -> None:
    async def scenario():
        server = QtmServer(spec(), MocapSim())
        await server.start()
        client = await RawClient.connect(server.port)
        assert await client.read() == (COMMAND, b"QTM RT Interface connected\0")
        assert await client.command("Version 1.28") == (COMMAND, b"Version set to 1.28\0")
        assert await client.command("Version 1.8") == (COMMAND, b"Version set to 1.8\0")
        for bad in ("Version 1.29", "Version 1.7", "Version 2.0", "Version one"):
            kind, _ = await client.command(bad)
            assert kind == ERROR
        assert await client.command("Version") == (COMMAND, b"Version is 1.8\0")  # refusals kept 1.8
        assert await client.command("ByteOrder") == (COMMAND, b"Byte order is little endian\0")
        assert await client.command("GetState") == (EVENT, bytes([Event.EventConnected.value]))
        kind, payload = await client.command("GetParameters General 6D")
        assert kind == XML and payload.endswith(b"\0")
        root = ET.fromstring(payload[:-1])
        assert root.tag == "QTM_Parameters_Ver_1.8" and root.findtext("The_6D/Body/Name") == "mamba_head"
        assert (await client.command("GetParameters Nonsense"))[0] == ERROR
        assert (await client.command("Calibrate"))[0] == ERROR
        client.close()
        await server.stop()

    run(scenario())


def test_frame_rates_per_client_and_stream_stop() -> None:
    async def scenario():
        server = QtmServer(spec(), MocapSim(capture_rate_hz=100.0))
        await server.start()
        clients = {}
        for name, rate in (("all", "AllFrames"), ("div4", "FrequencyDivisor:4"), ("f20", "Frequency:20")):
            client = await RawClient.connect(server.port)
            await client.read()
            assert await client.command(f"StreamFrames {rate} 6D") == (NO_MORE_DATA, b"")
            clients[name] = client
        for k in range(100):
            server.publish(0.01 * k, pose_at(k))
        got = {name: data_frames(await c.packets_until_state()) for name, c in clients.items()}
        assert got["all"] == list(range(1, 101))
        assert got["div4"] == list(range(4, 101, 4))
        assert got["f20"] == list(range(5, 101, 5))  # 100 Hz / 20 Hz: every 5th frame

        clients["all"].send("StreamFrames Stop")
        await clients["all"].packets_until_state()  # the server has handled Stop
        for k in range(100, 110):
            server.publish(0.01 * k, pose_at(k))
        assert data_frames(await clients["all"].packets_until_state()) == []
        assert data_frames(await clients["div4"].packets_until_state()) == [104, 108]
        for c in clients.values():
            c.close()
        await server.stop()

    run(scenario())


def test_stream_start_sends_the_latest_frame_and_get_current_frame() -> None:
    async def scenario():
        server = QtmServer(spec(), MocapSim())
        await server.start()
        client = await RawClient.connect(server.port)
        await client.read()
        assert await client.command("GetCurrentFrame 6DEuler") == (NO_MORE_DATA, b"")
        for k in range(3):
            server.publish(0.01 * k, pose_at(k))
        kind, payload = await client.command("GetCurrentFrame 6DEuler")
        assert kind == DATA and QRTPacket(payload).framenumber == 3
        kind, payload = await client.command("StreamFrames AllFrames 6DEulerRes")
        assert kind == DATA and QRTPacket(payload).framenumber == 3
        client.close()
        await server.stop()

    run(scenario())


@pytest.mark.parametrize("with_address", [False, True])
def test_udp_streaming_reaches_a_loopback_socket(with_address: bool) -> None:
    async def scenario():
        server = QtmServer(spec(), MocapSim())
        await server.start()
        sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sink.bind(("127.0.0.1", 0))
        sink.setblocking(False)
        port = sink.getsockname()[1]
        client = await RawClient.connect(server.port)
        await client.read()
        target = f"UDP:127.0.0.1:{port}" if with_address else f"UDP:{port}"
        client.send(f"StreamFrames AllFrames {target} 6DEuler")
        await client.packets_until_state()  # the server has handled StreamFrames
        for k in range(5):
            server.publish(0.01 * k, pose_at(k))
        assert data_frames(await client.packets_until_state()) == []  # nothing over TCP
        loop = asyncio.get_running_loop()
        datagrams = []
        while len(datagrams) < 6:
            datagrams.append(await asyncio.wait_for(loop.sock_recv(sink, 65536), timeout=5))
        kinds = [HEADER.unpack_from(d)[1] for d in datagrams]
        assert kinds == [NO_MORE_DATA] + [DATA] * 5
        assert [QRTPacket(d[HEADER.size:]).framenumber for d in datagrams[1:]] == [1, 2, 3, 4, 5]
        sink.close()
        client.close()
        await server.stop()

    run(scenario())


def test_latency_holds_frames_back_in_simulated_time() -> None:
    async def scenario():
        server = QtmServer(spec(), MocapSim(capture_rate_hz=100.0, latency_s=0.03))
        await server.start()
        client = await RawClient.connect(server.port)
        await client.read()
        await client.command("StreamFrames AllFrames 6DEuler")
        seen = []
        for k in range(6):
            server.publish(0.01 * k, pose_at(k))
            seen.append(data_frames(await client.packets_until_state()))
        # Captured at t = 0.00, 0.01, ...; each leaves when t >= t_capture + 0.03.
        assert seen == [[], [], [], [1], [2], [3]]
        client.close()
        await server.stop()

    run(scenario())


def test_lost_body_and_bad_poses_are_sent_as_nan() -> None:
    async def scenario():
        server = QtmServer(spec(), MocapSim())
        await server.start()
        conn = await qtm_rt.connect("127.0.0.1", port=server.port)
        packets: list[QRTPacket] = []
        await conn.stream_frames(components=["6d"], on_packet=packets.append)
        server.publish(0.0, None)
        server.publish(0.01, (math.nan, 0.0, 0.0, 0.0))  # a bad pose from the plant is a lost body too
        server.publish(0.02, (1.0, 2.0, 3.0))  # type: ignore[arg-type]
        server.publish(0.03, ("x", 0.0, 0.0, 0.0))  # type: ignore[arg-type]
        server.publish(math.nan, pose_at(0))  # no frame at all
        server.publish(0.04, pose_at(0))
        while len(packets) < 5:
            await asyncio.sleep(0.005)
        assert [p.framenumber for p in packets] == [1, 2, 3, 4, 5]
        for packet in packets[:4]:
            position, rotation = packet.get_6d()[1][0]
            assert all(math.isnan(v) for v in (*position, *rotation.matrix))
        assert not any(math.isnan(v) for v in packets[4].get_6d()[1][0][0])
        conn.disconnect()
        await server.stop()

    run(scenario())


def test_dropouts_at_the_configured_probability() -> None:
    async def scenario():
        server = QtmServer(spec(), MocapSim(dropout_probability=0.3), seed=1)
        await server.start()
        client = await RawClient.connect(server.port)
        await client.read()
        await client.command("StreamFrames AllFrames 6DEuler")
        for k in range(1000):
            server.publish(0.01 * k, pose_at(k))
        packets = [QRTPacket(p) for kind, p in await client.packets_until_state() if kind == DATA]
        client.close()
        await server.stop()
        return [math.isnan(p.get_6d_euler()[1][0][0].x) for p in packets]

    lost = run(scenario())
    assert len(lost) == 1000
    assert sum(lost) / 1000 == pytest.approx(0.3, abs=0.05)  # binomial sd 0.0145


def test_events_reach_every_client_and_set_the_state() -> None:
    async def scenario():
        server = QtmServer(spec(), MocapSim())
        await server.start()
        events: list[list[QRTEvent]] = [[], []]
        conns = [await qtm_rt.connect("127.0.0.1", port=server.port, on_event=e.append) for e in events]
        server.emit_event(Event.EventCaptureStarted)
        assert await conns[0].await_event(timeout=5) == QRTEvent.EventCaptureStarted
        assert await conns[1].get_state() == QRTEvent.EventCaptureStarted
        await server.stop()
        while any(QRTEvent.EventQTMShuttingDown not in e for e in events):
            await asyncio.sleep(0.005)
        assert events[0] == [QRTEvent.EventCaptureStarted, QRTEvent.EventQTMShuttingDown]

    run(scenario())


def test_garbage_from_a_client_drops_only_that_client() -> None:
    async def scenario():
        server = QtmServer(spec(), MocapSim())
        await server.start()
        good = await RawClient.connect(server.port)
        await good.read()
        bad = await RawClient.connect(server.port)
        await bad.read()
        bad.writer.write(HEADER.pack(3, 1) + b"xyz")  # size smaller than the header
        assert (await bad.read())[0] == ERROR  # told why,
        assert await bad.reader.read() == b""  # then closed by the server
        assert await good.command("Version 1.25") == (COMMAND, b"Version set to 1.25\0")
        good.close()
        await server.stop()

    run(scenario())


def test_stop_leaves_no_connection_handler_running() -> None:
    """Clients still connected at stop(): their handlers end with it, none is left for the event
    loop's shutdown to cancel (which Python 3.11's streams report with a traceback)."""
    async def scenario():
        server = QtmServer(spec(), MocapSim())
        await server.start()
        clients = [await RawClient.connect(server.port) for _ in range(3)]
        for client in clients:
            await client.read()  # the welcome: the server's handler is running
        await server.stop()
        assert [t for t in asyncio.all_tasks() if t is not asyncio.current_task()] == []
        for client in clients:  # each client got QTM's goodbye, then the end of the stream
            assert await client.reader.read() == codec.event(Event.EventQTMShuttingDown)
            assert client.reader.at_eof()
            client.close()

    run(scenario())
