"""A new QTM measurement numbers frames afresh, as a real QTM does (issue 23 §1): the emulator through
qtm-rt (New, Start from a client; QtmServer.new_measurement from the simulator), and the driver
re-baselining on it without a reconnect."""

from __future__ import annotations

import asyncio
from collections.abc import Callable

import qtm_rt
from qtm_rt.packet import QRTEvent, QRTPacket

from drivers.qtm_mocap import QtmMocap, QtmStats
from mamba_core.config.scenario import MocapSim, QtmServerSim
from mamba_vocabulary.samples import PoseSample
from sim_plant.qtm_server import QtmServer
from support.asyncio_support import run, until
from test_qtm_mocap import driver_spec, pose_at, spec

MOCAP = MocapSim(capture_rate_hz=100.0, server=QtmServerSim(discovery_port=None))


async def _streaming(server: QtmServer) -> tuple[qtm_rt.QRTConnection, list[QRTPacket], list[QRTEvent]]:
    events: list[QRTEvent] = []
    conn = await qtm_rt.connect("127.0.0.1", port=server.port, on_event=events.append)
    packets: list[QRTPacket] = []
    await conn.stream_frames(components=["6d"], on_packet=packets.append)
    return conn, packets, events


async def _publish(server: QtmServer, packets: list, t0: float, n: int) -> None:
    before = len(packets)
    for k in range(n):
        server.publish(t0 + 0.01 * k, pose_at(k))
    await until(lambda: len(packets) >= before + n)


def test_new_and_start_from_a_lab_script_number_frames_afresh() -> None:
    async def scenario():
        server = QtmServer(spec(), MOCAP)
        await server.start()
        conn, packets, events = await _streaming(server)
        await _publish(server, packets, 0.0, 50)
        assert [p.framenumber for p in packets[-2:]] == [49, 50]
        lab = await qtm_rt.connect("127.0.0.1", port=server.port)
        await lab.take_control("")
        await lab.new()  # preview already: "Already connected"
        await lab.start()
        await until(lambda: QRTEvent.EventCaptureStarted in events)
        packets.clear()
        await _publish(server, packets, 0.5, 20)  # 0.5 s into the run, the capture's first frames
        lab.disconnect()
        conn.disconnect()
        await server.stop()
        return packets

    packets = run(scenario())
    assert [p.framenumber for p in packets] == list(range(1, 21))
    assert [p.timestamp for p in packets] == [10_000 * k for k in range(20)]


def test_new_measurement_does_what_new_and_start_do() -> None:
    async def scenario():
        server = QtmServer(spec(), MOCAP)
        await server.start()
        conn, packets, events = await _streaming(server)
        await _publish(server, packets, 0.0, 30)
        server.new_measurement()  # from preview: Start's capture
        await until(lambda: QRTEvent.EventCaptureStarted in events)
        await _publish(server, packets, 0.3, 10)
        first = [p.framenumber for p in packets[30:]]
        server.new_measurement()  # while capturing: Stop, New, Start
        await until(lambda: events.count(QRTEvent.EventCaptureStarted) == 2)
        await _publish(server, packets, 0.4, 10)
        second = [(p.framenumber, p.timestamp) for p in packets[40:]]
        conn.disconnect()
        await server.stop()
        return first, second, events

    first, second, events = run(scenario())
    assert first == list(range(1, 11))
    assert second == [(k + 1, 10_000 * k) for k in range(10)]
    assert events == [QRTEvent.EventCaptureStarted, QRTEvent.EventCaptureStopped, QRTEvent.EventConnected,
                      QRTEvent.EventCaptureStarted]


async def _across_a_new_measurement(transport: str, before: int, after: int, events_s: float,
                                    heard: Callable[[list[PoseSample]], bool]) -> tuple[list[PoseSample], QtmStats]:
    """The driver on the emulator's stream: ``before`` captures (until one sample came), a new measurement,
    ``events_s`` for its events to come (0: its frames first), ``after`` captures more, until ``heard``."""
    server = QtmServer(spec(), MOCAP)
    await server.start()
    samples: list[PoseSample] = []
    mocap = QtmMocap(driver_spec(server.port, transport=transport), samples.append)
    await mocap.start()
    for k in range(before):
        server.publish(0.01 * k, pose_at(k))
    await until(lambda: len(samples) >= before // 10)
    server.new_measurement()
    await asyncio.sleep(events_s)
    for k in range(before, before + after):
        server.publish(0.01 * k, pose_at(k))
    await until(lambda: heard(samples))
    stats = mocap.stats
    await mocap.stop()
    await server.stop()
    return samples, stats


def test_the_driver_follows_a_new_measurement_without_reconnecting() -> None:
    """Frames of the new measurement may come before its event (UDP, or a simulation faster than real
    time): the numbering going back to 1 is enough."""
    for transport in ("tcp", "udp"):
        # 3 s of capture, then 1 s more at once, before the events leave (20 ms later)
        samples, stats = run(_across_a_new_measurement(transport, 300, 100, 0.0, lambda got: len(got) >= 40))
        assert [s.frame for s in samples[30:40]] == list(range(10, 101, 10)), transport
        assert samples[30].t == 0.09 and stats.restarts == 1 and stats.reconnects == 0, (transport, stats)
        assert all(s.valid for s in samples)


def test_a_new_measurement_just_after_the_stream_began_repeats_no_refusal() -> None:
    """A measurement started as soon as the stream began (the daemon's own QTM capture at the start of a
    run): its first streamed frame has the number and the timestamp of the last one delivered before it,
    and is a new frame all the same once QTM said a capture started (before, it was refused as a duplicate:
    test_qtm_daemon's run over UDP with a capture lost one frame in two runs of five)."""
    for transport in ("tcp", "udp"):
        samples, stats = run(_across_a_new_measurement(transport, 10, 20, 0.2,
                                                       lambda got: any(s.frame == 20 for s in got)))
        assert [(s.frame, s.t) for s in samples[:3]] == [(10, 0.09), (10, 0.09), (20, 0.19)], transport
        assert stats.rejected == stats.duplicates == 0, (transport, stats)
