"""qtm-rt's own example programs, written against its documented API and unmodified in substance,
run against ``mamba-hil sim`` (tests/support/qtm_sim_support.py): what a lab's existing QTM scripts do first.

The patterns are those of qtm-rt's examples (qualisys/qualisys_python_sdk, examples/):
control_example.py, stream_6dof_example.py, basic_example.py and asyncio_everything.py. Only the
host's port, the body name, and the sleeps (shortened) differ.
"""

from __future__ import annotations

import asyncio
import json
import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import qtm_rt

from support.asyncio_support import run
from support.qtm_sim_support import sim_qtm

QTM_FILE = "Demo.qtm"  # Load accepts any name: the emulator plays its simulation as if from that file


def create_body_index(xml_string):
    """Extract a name to index dictionary from 6dof settings xml (stream_6dof_example.py)."""
    xml = ET.fromstring(xml_string)
    body_to_index = {}
    for index, body in enumerate(xml.findall("*/Body/Name")):
        body_to_index[body.text.strip()] = index
    return body_to_index


def test_control_example_take_control_new_start_stop_save(tmp_path) -> None:
    async def setup(port: int):
        connection = await qtm_rt.connect("127.0.0.1", port)
        assert connection is not None
        async with qtm_rt.TakeControl(connection, "password"):
            state = await connection.get_state()
            if state != qtm_rt.QRTEvent.EventConnected:
                await connection.new()
                await connection.await_event(qtm_rt.QRTEvent.EventConnected, timeout=10)
            await connection.start()
            await connection.await_event(qtm_rt.QRTEvent.EventCaptureStarted, timeout=10)
            await asyncio.sleep(1.0)
            await connection.stop()
            await connection.await_event(qtm_rt.QRTEvent.EventCaptureStopped, timeout=10)
            await connection.save("Demo.qtm")
        connection.disconnect()

    with sim_qtm(tmp_path) as sim:
        run(setup(sim.port))
        saved = json.loads((sim.save_dir / "Demo.qtm").read_text())
    # About a second of 100 Hz capture frames, each a finite head pose (no noise or dropouts in fig7).
    assert 60 <= len(saved["frames"]) <= 200
    numbers = [f[0] for f in saved["frames"]]
    assert numbers == list(range(numbers[0], numbers[0] + len(numbers)))
    assert all(math.isfinite(v) for f in saved["frames"] for v in f[1:])


def test_stream_6dof_example_load_rtfromfile_and_body_lookup_by_name(tmp_path) -> None:
    async def main(port: int):
        connection = await qtm_rt.connect("127.0.0.1", port)
        assert connection is not None
        async with qtm_rt.TakeControl(connection, "password"):
            await connection.load(QTM_FILE)
            await connection.start(rtfromfile=True)
        xml_string = await connection.get_parameters(parameters=["6d"])
        body_index = create_body_index(xml_string)
        wanted_body = "mamba_head"
        seen = []

        def on_packet(packet):
            info, bodies = packet.get_6d()
            position, rotation = bodies[body_index[wanted_body]]
            seen.append((packet.framenumber, info.body_count, position, rotation.matrix))

        await connection.stream_frames(components=["6d"], on_packet=on_packet)
        await asyncio.sleep(1.0)
        await connection.stream_frames_stop()
        connection.disconnect()
        return body_index, seen

    with sim_qtm(tmp_path) as sim:
        body_index, seen = run(main(sim.port))
    assert body_index == {"mamba_head": 0}
    assert len(seen) >= 50  # all frames of ~1 s at 100 Hz
    for _, count, position, matrix in seen:
        assert count == 1 and all(math.isfinite(v) for v in (*position, *matrix))
        r = np.asarray(matrix).reshape(3, 3, order="F")
        assert np.allclose(r @ r.T, np.eye(3), atol=1e-5)


def test_basic_example_streams_3d_markers_of_the_head_body(tmp_path) -> None:
    frames = []

    def on_packet(packet):
        """Callback function that is called everytime a data packet arrives from QTM (basic_example.py)."""
        header, markers = packet.get_3d_markers()
        frames.append((packet.framenumber, header, markers))

    async def setup(port: int):
        connection = await qtm_rt.connect("127.0.0.1", port)
        assert connection is not None
        await connection.stream_frames(components=["3d"], on_packet=on_packet)
        await asyncio.sleep(0.5)
        labels = ET.fromstring(await connection.get_parameters(parameters=["3d"])).findall("The_3D/Label/Name")
        connection.disconnect()
        return [label.text for label in labels]

    layout = [(0.05, 0.0, 0.03), (-0.05, 0.03, 0.03), (-0.05, -0.03, 0.03), (0.0, 0.0, 0.06)]
    with sim_qtm(tmp_path, mocap={"markers_m": [list(m) for m in layout]}) as sim:
        labels = run(setup(sim.port))
    assert labels == [f"mamba_head - {k}" for k in (1, 2, 3, 4)]
    assert len(frames) >= 20
    expected = np.asarray(layout) * 1000.0
    for _, header, markers in frames:
        assert header.marker_count == 4
        points = np.array([(m.x, m.y, m.z) for m in markers])
        # A rigid body: the markers keep their layout's distances (mm, float32 on the wire).
        for i in range(4):
            for j in range(i):
                assert np.linalg.norm(points[i] - points[j]) == pytest.approx(
                    np.linalg.norm(expected[i] - expected[j]), abs=0.05)


def test_asyncio_everything_example_with_trigger_and_qtm_events(tmp_path) -> None:
    events: list = []

    async def packet_receiver(queue):
        frames = []
        while True:
            packet = await queue.get()
            if packet is None:
                break
            frames.append(packet.framenumber)
        return frames

    async def main(port: int):
        connection = await qtm_rt.connect("127.0.0.1", port, version="1.18", on_event=events.append)
        assert connection is not None
        await connection.get_state()
        await connection.byte_order()
        async with qtm_rt.TakeControl(connection, "password"):
            result = await connection.close()
            if result == b"Closing connection":
                await connection.await_event(qtm_rt.QRTEvent.EventConnectionClosed)
            await connection.load(QTM_FILE)
            await connection.start(rtfromfile=True)
            _, markers = (await connection.get_current_frame(components=["3d"])).get_3d_markers()
            assert len(markers) == 3
            queue = asyncio.Queue()
            receiver = asyncio.ensure_future(packet_receiver(queue))
            with pytest.raises(qtm_rt.QRTCommandException):
                await connection.stream_frames(components=["incorrect"], on_packet=queue.put_nowait)
            await connection.stream_frames(components=["3d"], on_packet=queue.put_nowait)
            await asyncio.sleep(0.5)
            await connection.byte_order()
            await asyncio.sleep(0.5)
            await connection.stream_frames_stop()
            queue.put_nowait(None)
            streamed = await receiver
            await connection.get_parameters(parameters=["3d"])
            await connection.stop()
            await connection.await_event()
            await connection.new()
            await connection.await_event(qtm_rt.QRTEvent.EventConnected)
            await connection.start()
            await connection.await_event(qtm_rt.QRTEvent.EventWaitingForTrigger)
            await connection.trig()
            await connection.await_event(qtm_rt.QRTEvent.EventCaptureStarted)
            await asyncio.sleep(0.5)
            await connection.set_qtm_event()
            await asyncio.sleep(0.001)
            await connection.set_qtm_event("with_label")
            await asyncio.sleep(0.5)
            await connection.stop()
            await connection.await_event(qtm_rt.QRTEvent.EventCaptureStopped)
            await connection.save(r"measurement.qtm")
            await asyncio.sleep(0.1)
            await connection.close()
        await asyncio.sleep(0.1)  # the last event
        connection.disconnect()
        return streamed

    with sim_qtm(tmp_path, server={"password": "password", "start_on_trigger": True}) as sim:
        streamed = run(main(sim.port))
        saved = json.loads((sim.save_dir / "measurement.qtm").read_text())
    E = qtm_rt.QRTEvent
    assert events == [  # in QTM's order, each after the reply of the command that caused it
        E.EventConnected,  # GetState
        E.EventConnectionClosed, E.EventRTfromFileStarted, E.EventRTfromFileStopped, E.EventConnected,
        E.EventWaitingForTrigger, E.EventCaptureStarted, E.EventCaptureStopped, E.EventCaptureSaved,
        E.EventConnectionClosed,
    ]
    assert len(streamed) >= 50 and streamed == sorted(streamed)
    assert [e["label"] for e in saved["events"]] == ["Manual event", "with_label"]
    assert 60 <= len(saved["frames"]) <= 200


def test_control_needs_control_and_the_password(tmp_path) -> None:
    async def main(port: int):
        first = await qtm_rt.connect("127.0.0.1", port)
        second = await qtm_rt.connect("127.0.0.1", port)
        replies = {}
        for name, call in (("start", first.start()), ("new", first.new()), ("save", first.save("x.qtm")),
                           ("event", first.set_qtm_event("label"))):
            with pytest.raises(qtm_rt.QRTCommandException) as refused:
                await call
            replies[name] = str(refused.value)
        with pytest.raises(qtm_rt.QRTCommandException, match="Wrong or missing password"):
            await first.take_control("guess")
        await first.take_control("secret")
        with pytest.raises(qtm_rt.QRTCommandException, match="already master"):
            await second.take_control("secret")
        await first.start()
        await first.await_event(qtm_rt.QRTEvent.EventCaptureStarted, timeout=5)
        await first.stop()
        outside = []
        for name in ("../escape.qtm", str(tmp_path / "escape.qtm"), "sub/../../escape.qtm"):
            with pytest.raises(qtm_rt.QRTCommandException) as refused:
                await first.save(name)
            outside.append(str(refused.value))
        assert (await first.save("sub/inside.qtm")).startswith(b"Measurement saved")
        assert (await first.save("sub/inside.qtm")) == b"Measurement saved as 'inside (2).qtm'"
        await first.release_control()
        await second.take_control("secret")  # control is free again
        first.disconnect()
        second.disconnect()
        return replies, outside

    with sim_qtm(tmp_path, server={"password": "secret"}) as sim:
        replies, outside = run(main(sim.port))
        assert (sim.save_dir / "sub" / "inside.qtm").is_file() and (sim.save_dir / "sub" / "inside (2).qtm").is_file()
    assert set(replies.values()) == {"b'You must be master to issue this command'"}
    assert all("outside" in text for text in outside)
    assert not (tmp_path / "escape.qtm").exists()


def test_save_works_out_of_the_box_beside_the_run_folders_and_stays_contained(tmp_path, monkeypatch):
    """qtm-rt's control example saves its capture: with no save_dir in the scenario the emulator saves
    under the directory it runs in (beside runs/), and still nowhere outside it."""
    from mamba_core.config.scenario import QtmServerSim
    from sim_plant.qtm_measurement import CommandRefused, Measurement

    monkeypatch.chdir(tmp_path)
    measurement = Measurement(QtmServerSim(), capture_rate_hz=100.0)
    for name in ("start", "stop"):
        measurement.command(name, "", 0)
    assert measurement.command("save", "Demo.qtm", 0)[0] == "Measurement saved"
    assert (tmp_path / "qtm-measurements" / "Demo.qtm").is_file()
    with pytest.raises(CommandRefused, match="outside"):
        measurement.command("save", "../escaped.qtm", 0)
    assert not (tmp_path / "escaped.qtm").exists()
