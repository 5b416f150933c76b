"""The daemon's QTM driver against the emulator and against a scripted server that misbehaves."""

from __future__ import annotations

import asyncio
import math
import struct
from dataclasses import fields

import pytest
from scipy.spatial.transform import Rotation

from drivers.qtm_connect import components_fit
from drivers.qtm_mocap import QtmDriverSpec, QtmMocap, QtmTransformSpec
from mamba_core.config.lab import ObstacleBodiesSpec, ObstacleBodySpec, QtmSpec, QtmTransform
from mamba_core.config.scenario import MocapSim
from mamba_core.driver_specs import qtm_driver_spec
from mamba_vocabulary.angles import wrap
from mamba_vocabulary.samples import PoseSample
from sim_plant import qtm_codec as codec
from sim_plant.qtm_codec import BodyPose, Component, Event
from sim_plant.qtm_server import QtmServer
from support.asyncio_support import run, until

TRANSFORM = QtmTransform(translation_m=(-3.0, 1.5, 0.25), yaw_deg=135.0)


def spec(port: int = 0, **changes) -> QtmSpec:
    base = QtmSpec(world_from_qtm=TRANSFORM, stream_rate_hz=10.0, reconnect_s=0.05, **changes)
    return base.model_copy(update={"port": port})


def driver_spec(port: int = 0, **changes) -> QtmDriverSpec:
    """The driver's own spec, converted from the lab file's as the application does."""
    return qtm_driver_spec(spec(port, **changes))




def test_the_driver_spec_takes_every_setting_of_the_lab_file_the_driver_has():
    """``qtm_driver_spec`` names each field: a setting it forgot would stay at the driver's default, and every lab
    value here differs from that."""
    lab = QtmSpec(host="qtm.lab", port=22224, body="head", version="1.24", stream_rate_hz=50.0, components="6d",
                  transport="udp", udp_port=40000, world_from_qtm=TRANSFORM, reconnect_s=2.0,
                  obstacles=ObstacleBodiesSpec(bodies=[ObstacleBodySpec(name="buoy"), ObstacleBodySpec(name="wand")]))
    driver, default = qtm_driver_spec(lab), QtmDriverSpec()
    assert driver == QtmDriverSpec(host="qtm.lab", port=22224, body="head", version="1.24", stream_rate_hz=50.0,
                                   components="6d", transport="udp", udp_port=40000,
                                   world_from_qtm=QtmTransformSpec((-3.0, 1.5, 0.25), 135.0), reconnect_s=2.0,
                                   obstacle_bodies=("buoy", "wand"))
    assert [f.name for f in fields(driver) if getattr(driver, f.name) == getattr(default, f.name)] == []
    assert qtm_driver_spec(lab, port=40001).port == 40001


def pose_at(k: int) -> tuple[float, float, float, float]:
    return (0.5 + 0.02 * k, 2.0 - 0.01 * k, 0.1, wrap(-2.0 + 0.07 * k))


async def connected(mocap_sim: MocapSim, **server_options) -> tuple[QtmServer, list[PoseSample], QtmMocap]:
    """An emulator on a free port and the driver streaming from it, collecting what it delivers."""
    server = QtmServer(spec(), mocap_sim, **server_options)
    await server.start()
    samples: list[PoseSample] = []
    mocap = QtmMocap(driver_spec(server.port), samples.append)
    await mocap.start()
    return server, samples, mocap



async def lockstep(server: QtmServer, samples: list, frames: range, step: int = 10) -> None:
    """The demo's pattern: publish one capture frame, wait until the driver has delivered it."""
    for k in frames:
        server.publish(0.01 * k, pose_at(k))
        if (k + 1) % step == 0:
            count = len(samples)
            await until(lambda count=count: len(samples) > count)


def assert_matches(sample: PoseSample, k: int, tol: float = 1e-5) -> None:
    assert sample.valid
    assert sample.frame == k + 1
    assert sample.t == pytest.approx(0.01 * k, abs=1e-9)  # QTM's timestamp, not arrival time
    assert (sample.x, sample.y, sample.z) == pytest.approx(pose_at(k)[:3], abs=tol)
    assert abs(wrap(sample.heading - pose_at(k)[3])) < tol


@pytest.mark.parametrize("components", ["6deuler", "6d"])
def test_driver_delivers_world_poses_in_lockstep(components: str) -> None:
    async def scenario():
        server = QtmServer(spec(), MocapSim(capture_rate_hz=100.0), other_bodies=("wand", "tank_corner"))
        await server.start()
        samples: list[PoseSample] = []
        mocap = QtmMocap(driver_spec(server.port, components=components), samples.append)
        await mocap.start()
        assert mocap.connected
        await lockstep(server, samples, range(100))
        assert len(samples) == 10  # 100 Hz capture, Frequency:10
        for sample in samples:
            assert_matches(sample, sample.frame - 1)
        stats = mocap.stats
        assert (stats.received, stats.invalid, stats.rejected, stats.gaps) == (10, 0, 0, 0)
        await mocap.stop()
        await server.stop()

    run(scenario())


def test_noisy_delayed_stream_keeps_capture_time_and_stays_within_noise() -> None:
    sigma_m, sigma_deg = 0.003, 0.4
    mocap_sim = MocapSim(capture_rate_hz=100.0, position_noise_m=sigma_m, heading_noise_deg=sigma_deg,
                         latency_s=0.05)

    async def scenario():
        server, samples, mocap = await connected(mocap_sim, seed=11)
        for k in range(200):
            server.publish(0.01 * k, pose_at(k))
        await until(lambda: len(samples) == 19)  # frames up to t = 1.99 - 0.05
        await mocap.stop()
        await server.stop()
        return samples

    for sample in run(scenario()):
        k = sample.frame - 1
        assert sample.t == pytest.approx(0.01 * k)
        assert math.dist((sample.x, sample.y, sample.z), pose_at(k)[:3]) < 6 * sigma_m * math.sqrt(3)
        assert abs(wrap(sample.heading - pose_at(k)[3])) < math.radians(6 * sigma_deg)
        assert sample.residual == pytest.approx(sigma_m, rel=1e-6)


def test_lost_body_gives_invalid_samples() -> None:
    async def scenario():
        server, samples, mocap = await connected(MocapSim(capture_rate_hz=10.0))
        for k, pose in enumerate([pose_at(0), None, None, pose_at(3)]):
            server.publish(0.1 * k, pose)
        await until(lambda: len(samples) == 4)
        assert [s.valid for s in samples] == [True, False, False, True]
        assert math.isnan(samples[1].x) and samples[1].frame == 2 and samples[1].t == pytest.approx(0.1)
        assert mocap.stats.invalid == 2
        await mocap.stop()
        await server.stop()

    run(scenario())


def test_driver_survives_the_emulator_restarting_mid_stream() -> None:
    async def scenario():
        server = QtmServer(spec(), MocapSim(capture_rate_hz=100.0))
        await server.start()
        port = server.port
        samples: list[PoseSample] = []
        mocap = QtmMocap(driver_spec(port), samples.append)
        await mocap.start()
        await lockstep(server, samples, range(50))
        await server.stop()  # QTM goes away ...
        await until(lambda: not mocap.connected)
        restarted = QtmServer(spec(port), MocapSim(capture_rate_hz=100.0))
        await restarted.start()  # ... and comes back on the same port, numbering frames afresh
        await until(lambda: mocap.connected)
        before = len(samples)
        await lockstep(restarted, samples, range(30))
        assert [s.frame for s in samples[before:]] == [10, 20, 30]
        assert all(s.valid for s in samples)
        stats = mocap.stats
        assert stats.reconnects == 1 and stats.rejected == 0
        await mocap.stop()
        await restarted.stop()

    run(scenario())


def test_driver_reconnects_when_the_server_drops_off_and_returns() -> None:
    async def scenario():
        server, samples, mocap = await connected(MocapSim(capture_rate_hz=100.0))
        await lockstep(server, samples, range(20))
        await server.set_available(False)
        await until(lambda: not mocap.connected)
        await server.set_available(True)
        await until(lambda: mocap.connected)
        await lockstep(server, samples, range(20, 40))
        frames = [s.frame for s in samples]
        assert frames == sorted(set(frames)) and frames[-1] == 40
        stats = mocap.stats
        assert stats.reconnects == 1
        assert stats.rejected == 1  # the repeat of frame 20 that a fresh stream starts with
        await mocap.stop()
        await server.stop()

    run(scenario())


def test_driver_waits_for_a_server_that_is_not_there_yet() -> None:
    async def scenario():
        probe = QtmServer(spec(), MocapSim())
        await probe.start()
        port = probe.port
        await probe.stop()
        samples: list[PoseSample] = []
        mocap = QtmMocap(driver_spec(port), samples.append)
        await mocap.start()
        assert not mocap.connected
        server = QtmServer(spec(port), MocapSim(capture_rate_hz=10.0))
        await server.start()
        await until(lambda: mocap.connected)
        server.publish(0.0, pose_at(0))
        await until(lambda: len(samples) == 1)
        await mocap.stop()
        await server.stop()

    run(scenario())


@pytest.mark.parametrize("changes", [{"body": "not_in_qtm"}, {"version": "1.30"}])
def test_unusable_server_leaves_the_driver_retrying(changes: dict) -> None:
    async def scenario():
        server = QtmServer(spec(), MocapSim())
        await server.start()
        mocap = QtmMocap(driver_spec(server.port, **changes), lambda sample: None)
        await mocap.start()
        assert not mocap.connected
        await asyncio.sleep(0.12)  # a few reconnect periods; nothing may raise meanwhile
        assert not mocap.connected and mocap.stats.reconnects == 0
        await mocap.stop()
        await server.stop()

    run(scenario())


# --- a scripted server that sends whatever the test wants ----------------------------------------

HEADER = struct.Struct("<II")


class ScriptedQtm:
    """Answers the handshake like QTM, then streams only what the test sends. The first
    ``refuse_versions`` handshakes get the version refused, as by a QTM that is still starting."""

    def __init__(self, refuse_versions: int = 0, refuse_udp: bool = False, refuse_after_s: float = 0.0) -> None:
        self.writers: list[asyncio.StreamWriter] = []
        self.streaming = 0
        self.handshakes = 0
        self.refuse_versions = refuse_versions
        self.refuse_udp = refuse_udp
        self.refuse_after_s = refuse_after_s  # how long a UDP stream request waits for its refusal
        self.udp_port: int | None = None  # where the last UDP stream request asked for frames
        self.current: bytes | None = None  # the reply to GetCurrentFrame (None: NoMoreData, no frame yet)
        self.server: asyncio.Server | None = None

    async def start(self) -> int:
        self.server = await asyncio.start_server(self._serve, "127.0.0.1", 0)
        return self.server.sockets[0].getsockname()[1]

    def send(self, raw: bytes) -> None:
        self.writers[-1].write(raw)

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.writers.append(writer)
        writer.write(codec.command(codec.WELCOME))
        try:
            while True:
                size, _ = HEADER.unpack(await reader.readexactly(HEADER.size))
                text = (await reader.readexactly(size - HEADER.size)).rstrip(b"\0").decode().lower()
                if text.startswith("version"):
                    self.handshakes += 1
                    if self.handshakes <= self.refuse_versions:
                        writer.write(codec.error("Version NOT supported"))
                    else:
                        writer.write(codec.command("Version set to 1.25"))
                elif text.startswith("getparameters"):
                    writer.write(codec.xml(codec.parameters_xml((1, 25), {"general", "6d"}, 100.0, ["mamba_head"])))
                elif text.startswith("getcurrentframe"):
                    writer.write(self.current or codec.no_more_data())
                elif text.startswith("byteorder"):
                    writer.write(codec.command("Byte order is little endian"))
                elif text.startswith("streamframes") and "udp:" in text and self.refuse_udp:
                    await asyncio.sleep(self.refuse_after_s)
                    writer.write(codec.error("UDP streaming to that address is not allowed"))
                elif text.startswith("streamframes") and "udp:" in text:
                    self.udp_port = int(text.split("udp:")[1].split()[0])
                    self.streaming += 1
                elif text.startswith("streamframes") and "stop" not in text:
                    writer.write(codec.no_more_data())
                    self.streaming += 1
        except (asyncio.IncompleteReadError, ConnectionError):
            pass

    async def stop(self) -> None:
        for writer in self.writers:
            writer.close()
        self.server.close()
        await self.server.wait_closed()


def frame(number: int, position=(100.0, 200.0, 50.0), yaw_deg: float = 30.0, timestamp: int | None = None,
          kind: Component = Component.Component6dEulerRes, residual_mm: float = 1.0) -> bytes:
    rotation = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
    body = BodyPose(position, rotation, residual_mm=residual_mm)
    ts = 10_000 * number if timestamp is None else timestamp
    return codec.data(ts, number, [codec.sixd_component(kind, [body])])


def raw_packet(kind: int, payload: bytes) -> bytes:
    return HEADER.pack(HEADER.size + len(payload), kind) + payload


def test_gaps_in_frame_numbers_are_counted() -> None:
    async def scenario():
        fake = ScriptedQtm()
        port = await fake.start()
        samples: list[PoseSample] = []
        mocap = QtmMocap(driver_spec(port), samples.append)
        await mocap.start()
        for number in (10, 20, 50, 60):  # Frequency:10 of 100 Hz: a step of 10; 30 and 40 are missing
            fake.send(frame(number))
        await until(lambda: len(samples) == 4)
        assert mocap.stats.gaps == 2
        await mocap.stop()
        await fake.stop()

    run(scenario())


def _truncated(n: int) -> bytes:
    raw = bytearray(frame(n))
    struct.pack_into("<I", raw, 0, len(raw) - 20)  # the packet ends inside its component
    return bytes(raw[: len(raw) - 20])


# Each item: a packet built for frame number n, and whether the driver must reject it.
GARBAGE = [
    (_truncated, True),
    (lambda n: codec.data(10_000 * n, n, [struct.pack("<II", 8, 99)]), True),  # no such component
    (lambda n: codec.data(10_000 * n, n, [struct.pack("<IIihh", 16, Component.Component6dEulerRes.value, 0, 0, 0)]), True),
    # 2**32 - 1 components of size 0: qtm-rt alone re-reads the same 8 bytes for hours (found by atheris)
    (lambda n: raw_packet(3, struct.pack("<qII", 10_000 * n, n, 2**32 - 1) + struct.pack("<II", 0, 12)), True),
    (lambda n: frame(n, kind=Component.Component6d), True),  # not the component that was asked for
    (lambda n: frame(n, timestamp=-5), True),
    (lambda n: raw_packet(6, b"\x01\x02"), True),  # event packets carry one byte
    (lambda n: raw_packet(6, bytes([200])), True),  # no such event
    (lambda n: codec.error("unsolicited"), False),
    (lambda n: codec.command("unsolicited"), False),
    (lambda n: raw_packet(5, b"c3d?"), False),  # a packet type the driver has no use for
    (lambda n: codec.event(Event.EventCaptureStopped), False),
]
# Frames with a sane header but an unusable pose: rejected, and delivered as invalid samples.
BAD_POSES = [
    lambda n: frame(n, position=(math.inf, 0.0, 0.0)),
    lambda n: frame(n, position=(3e7, 0.0, 0.0)),  # 30 km away
    lambda n: frame(n, residual_mm=math.inf),
    lambda n: frame(n, residual_mm=-1.0),  # a residual is a distance
]


def test_garbage_from_a_server_never_crashes_the_driver() -> None:
    async def scenario():
        fake = ScriptedQtm()
        port = await fake.start()
        samples: list[PoseSample] = []
        mocap = QtmMocap(driver_spec(port), samples.append)
        await mocap.start()
        n = 1
        for make, _ in GARBAGE:
            fake.send(make(n))
            fake.send(frame(n + 1))
            await until(lambda n=n: samples and samples[-1].frame == n + 1)
            assert samples[-1].valid
            n += 2
        for make in BAD_POSES:
            fake.send(make(n))
            await until(lambda n=n: samples[-1].frame == n)
            assert not samples[-1].valid
            n += 1
        assert mocap.connected and mocap.stats.reconnects == 0
        fake.send(frame(n - 5))  # going back in frame numbers
        fake.send(frame(n, timestamp=1))  # a timestamp going back
        for _ in range(3):
            fake.send(frame(n + 1))  # the same frame again and again
        fake.send(frame(n + 2))
        await until(lambda: samples[-1].frame == n + 2)
        assert [s.frame for s in samples[-2:]] == [n + 1, n + 2]
        stats = mocap.stats
        assert stats.rejected == sum(rejected for _, rejected in GARBAGE) + len(BAD_POSES) + 2 + 2

        fake.send(HEADER.pack(0, 1))  # a size of 0 makes qtm-rt's own receiver spin forever
        await until(lambda: fake.streaming == 2)  # the driver hung up and came back
        fake.send(frame(1))  # a new connection may number frames afresh
        await until(lambda: samples[-1].frame == 1)
        fake.send(HEADER.pack(0xFFFFFFF0, 3))  # a size qtm-rt would wait and buffer for
        await until(lambda: mocap.stats.reconnects == 2)  # counted once the new stream is set up
        assert fake.streaming == 3
        assert mocap.stats.rejected == stats.rejected + 2
        await mocap.stop()
        await fake.stop()

    run(scenario())


def test_stop_ends_the_driver_even_when_wait_for_swallows_the_cancellation() -> None:
    """Python 3.11's ``wait_for`` (qtm-rt wraps every command in one) returns its result instead of
    raising when a cancellation lands with the reply. The driver must stop all the same."""
    async def scenario():
        fake = ScriptedQtm()
        mocap = QtmMocap(driver_spec(await fake.start()), lambda sample: None)
        await mocap.start()
        replies: list[asyncio.Future] = []

        async def open_session() -> bool:  # a reconnection whose reply is awaited as qtm-rt does
            replies.append(asyncio.get_running_loop().create_future())
            return await asyncio.wait_for(replies[-1], timeout=3600)

        mocap._open_session = open_session
        fake.writers[-1].transport.abort()  # the connection drops; the supervisor reconnects
        await until(lambda: replies)
        replies[-1].set_result(True)  # the reply lands ...
        async with asyncio.timeout(5):
            await mocap.stop()  # ... in the same loop step as stop()'s cancellation
        assert len(replies) == 1 and mocap.stats.reconnects == 1  # the swallow did happen
        await fake.stop()

    run(scenario())


@pytest.mark.parametrize("packet, fits", [
    (frame(1), True),
    (frame(1, kind=Component.Component6d), True),
    (codec.data(0, 1, []), True),
    (raw_packet(3, struct.pack("<qII", 0, 1, 2**32 - 1) + struct.pack("<II", 0, 12)), False),  # size 0
    (raw_packet(3, struct.pack("<qII", 0, 1, 1) + struct.pack("<II", 9, 12)), False),  # past the end
    (raw_packet(3, struct.pack("<qII", 0, 1, 2) + struct.pack("<II", 8, 12)), False),  # fewer than counted
    (raw_packet(3, struct.pack("<qI", 0, 1)), False),  # no component count
], ids=["6deulerres", "6d", "no-components", "size-0", "past-the-end", "fewer-than-counted", "no-count"])
def test_components_must_lie_inside_their_data_packet(packet: bytes, fits: bool) -> None:
    assert components_fit(packet) is fits


def test_an_implausible_frame_jump_is_refused_counted_and_logged(caplog) -> None:
    """Frame numbers 5e7 ahead (more capture than the time received allows), or a timestamp 1000 s ahead
    of its frame number at the capture rate: refused, counted, logged; the stream goes on from the last
    good frame (issue 23 §1)."""
    async def scenario():
        fake = ScriptedQtm()
        samples: list[PoseSample] = []
        mocap = QtmMocap(driver_spec(await fake.start()), samples.append)
        await mocap.start()
        fake.send(frame(10))
        fake.send(frame(20))
        fake.send(frame(50_000_000))  # its timestamp matches its number: the jump itself is implausible
        fake.send(frame(30))
        fake.send(frame(40, timestamp=10_000 * 40 + 1_000_000_000))  # +1000 s
        fake.send(frame(50))
        await until(lambda: samples and samples[-1].frame == 50)
        stats = mocap.stats
        await mocap.stop()
        await fake.stop()
        return [s.frame for s in samples], stats

    with caplog.at_level("WARNING", logger="drivers.qtm_mocap"):
        frames, stats = run(scenario())
    assert frames == [10, 20, 30, 50]
    assert (stats.implausible, stats.rejected, stats.reconnects) == (2, 2, 0)
    assert "frame number jumped" in caplog.text
