"""The live view: a Foxglove WebSocket server with the run's channels, checked by a protocol-level client
(tests/support/foxglove_ws_client.py) during ``run --with-sim`` and ``demo --realtime``."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import socket
import struct
import threading
import time

import pytest

from mamba_core.config import CONFIG_DIR, load_mission
from mamba_hil import live_view
from mamba_hil.foxglove_view import HEAD_POSE, LOG, SCENE, TF
from mamba_hil.live_view import LOOPBACK, EndpointError, parse_endpoint
from mamba_hil.processes import live_server
from mamba_hil.run_log import log_channels as ch
from mamba_hil.run_log import log_pipe
from mamba_hil.run_log.log_pipe import Op
from mamba_hil.run_log.recording import encode_json
from mamba_vocabulary import ExitCode
from support.foxglove_ws_client import Stream, collect, connect_when_up
from support.run_support import DAEMON_PROCESSES, cli, free_port, private_scenario
from support.scenario_support import short_scenario

pytestmark = DAEMON_PROCESSES

# what every run streams (faults only when there are some; the true CM only from a simulator)
RUN_TOPICS = {ch.MISSION, ch.STATE, ch.POSE, ch.CM, ch.GUIDANCE, ch.CONTROL, ch.JOINT_REFS, ch.MODULE_STATUS,
              ch.LOOP_TIMING, TF, SCENE, HEAD_POSE, LOG}


def test_the_endpoint_is_loopback_unless_another_host_is_allowed_explicitly():
    assert parse_endpoint("8765") == (LOOPBACK, 8765)
    assert parse_endpoint("localhost:9000") == ("localhost", 9000)
    assert parse_endpoint("[::1]:9000") == ("::1", 9000)
    with pytest.raises(EndpointError, match="--foxglove-any-host"):
        parse_endpoint("0.0.0.0:8765")
    assert parse_endpoint("0.0.0.0:8765", allow_any_host=True) == ("0.0.0.0", 8765)
    for bad in ("", "x", "host:", "70000", ":8765"):
        with pytest.raises(EndpointError):
            parse_endpoint(bad)


def every_topic_has_data(stream: Stream) -> bool:
    return RUN_TOPICS <= stream.topics() and all(stream.messages[t] for t in stream.topics())


FOXGLOVE, LICHTBLICK = ["foxglove.sdk.v1"], ["foxglove.websocket.v1"]  # the subprotocol each asks for


def watch(proc, port: int, stop_when_complete: bool, subprotocols=(FOXGLOVE,)) -> tuple[list[Stream], str]:
    """Connect a viewer per entry of ``subprotocols`` as soon as the server is up and take everything until
    the server goes away; then the process's end: (the streams, its stderr)."""
    streams = [Stream() for _ in subprotocols]
    uri = f"ws://127.0.0.1:{port}"

    stopped = []

    def until(_: Stream) -> bool:
        if stop_when_complete and not stopped and all(every_topic_has_data(s) for s in streams):
            proc.send_signal(signal.SIGTERM)  # one orderly stop: the end of the run is streamed too
            stopped.append(True)
        return False

    async def main() -> None:
        await connect_when_up(uri)
        await asyncio.wait_for(asyncio.gather(*(collect(uri, stream, until, offered)
                                                for stream, offered in zip(streams, subprotocols, strict=True))), timeout=240)

    try:
        asyncio.run(main())
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return streams, err


def check_stream(stream: Stream, topics: set[str], started_ns: int, subprotocol: str = FOXGLOVE[0], err: str = "") -> None:
    assert stream.server_info["op"] == "serverInfo" and stream.subprotocol == subprotocol
    assert topics <= stream.topics()
    for channel in stream.channels.values():  # every advertised channel: received and decoded
        assert stream.messages[channel["topic"]], channel["topic"]
    schemas = {c["topic"]: c["schemaName"] for c in stream.channels.values()}
    assert schemas[TF] == "foxglove.FrameTransform" and schemas[SCENE] == "foxglove.SceneUpdate"
    assert schemas[HEAD_POSE] == "foxglove.PoseInFrame" and schemas[LOG] == "foxglove.Log"
    for topic, entries in stream.messages.items():
        for stamp, _ in entries:  # Unix-epoch times of this run
            assert started_ns - 5e9 < stamp < time.time_ns() + 1e9, topic
    lines = [m.message for _, m in stream.messages[LOG]]
    assert any(line.startswith("run ended: stopped") for line in lines), (lines, err[-3000:])


@pytest.mark.timeout(300)
def test_run_with_sim_streams_every_channel_to_foxglove_and_lichtblick_clients(tmp_path):
    """Two protocol-level viewers at once: one asks for Foxglove's subprotocol, one for Lichtblick's
    (``foxglove.websocket.v1``, the one older Foxglove spoke too)."""
    port = free_port()
    runs = tmp_path / "runs"
    started = time.time_ns()
    proc = cli("run", "--no-figures", "--with-sim", "--config", str(private_scenario(tmp_path)), "--runs-dir", str(runs),
               "--qtm-port", str(free_port()), "--foxglove", str(port))
    (foxglove, lichtblick), err = watch(proc, port, stop_when_complete=True, subprotocols=(FOXGLOVE, LICHTBLICK))
    # stopped in order by the signal; on a loaded machine the real-time run may stop on a fault first
    assert proc.returncode in (ExitCode.OK, ExitCode.FAULT), err[-3000:]
    check_stream(foxglove, RUN_TOPICS, started, FOXGLOVE[0], err)
    check_stream(lichtblick, RUN_TOPICS, started, LICHTBLICK[0], err)
    assert "handshake failed" not in err
    assert f"ws://127.0.0.1:{port}" in err  # the endpoint is logged at start
    summary = json.loads(next(runs.glob("*/summary.json")).read_text())
    wall = (time.time_ns() - started) / 1e9
    assert 0 < summary["duration_s"] < wall  # run-relative time, not the monotonic clock's seconds
    assert all(s["t"] < wall for s in summary["mode_switches"])


@pytest.mark.timeout(300)
def test_demo_realtime_streams_the_true_cm_too(tmp_path):
    port = free_port()
    started = time.time_ns()
    proc = cli("demo", "--no-figures", "--realtime", "--quiet", "--scenario", str(short_scenario(tmp_path, 10.0)),
               "--out", str(tmp_path / "runs"), "--foxglove", str(port))
    (stream,), err = watch(proc, port, stop_when_complete=False)
    assert proc.returncode == ExitCode.INCOMPLETE, err[-3000:]  # a 10 s run does not reach the path end
    check_stream(stream, RUN_TOPICS | {ch.TRUTH}, started)
    children = {m.child_frame_id for _, m in stream.messages[TF]}
    assert children == {"head_marker", "cm_estimate", "cm_true"}


@pytest.mark.timeout(300)
def test_sim_streams_the_truth_and_the_mocap_bridge_the_poses(tmp_path):
    """``sim --foxglove`` (the plant: mission, true CM and links) with ``mocap-bridge --foxglove`` on its QTM
    emulator (every pose): two processes, two live views."""
    qtm_port, sim_view, bridge_view = free_port(), free_port(), free_port()
    lab = tmp_path / "lab.yaml"
    lab.write_text((CONFIG_DIR / "lab" / "loopback.yaml").read_text()
                   .replace("port: 22223", f"port: {qtm_port}").replace("127.0.0.1:7447", "127.0.0.1:0"))
    sim = cli("sim", "--config", str(private_scenario(tmp_path, lab=lab)), "--can-interface", "virtual",
              "--qtm-port", str(qtm_port), "--duration-s", "120", "--foxglove", str(sim_view))
    bridge = None
    from_sim, from_bridge = Stream(), Stream()

    async def main() -> None:
        nonlocal bridge
        await connect_when_up(f"ws://127.0.0.1:{sim_view}")
        sim_task = asyncio.create_task(collect(f"ws://127.0.0.1:{sim_view}", from_sim, lambda s: False))
        bridge = cli("mocap-bridge", "--config", str(lab), "--duration", "3", "--foxglove", f"localhost:{bridge_view}")
        await connect_when_up(f"ws://127.0.0.1:{bridge_view}")
        await asyncio.wait_for(collect(f"ws://127.0.0.1:{bridge_view}", from_bridge, lambda s: False), 120)
        sim.send_signal(signal.SIGTERM)  # the bridge is done: end the sim (its live view closes)
        await asyncio.wait_for(sim_task, 120)

    try:
        asyncio.run(main())
        assert bridge.wait(timeout=60) == 0 and sim.wait(timeout=60) == 0
    finally:
        for proc in (sim, bridge):
            if proc is not None and proc.poll() is None:
                proc.kill()
            if proc is not None:
                proc.communicate()
    assert {ch.POSE, HEAD_POSE, TF} <= from_bridge.topics()
    assert len(from_bridge.messages[HEAD_POSE]) >= 10  # 10 Hz for 3 s, less the connection's start
    assert {ch.MISSION, ch.TRUTH, TF, SCENE} <= from_sim.topics()
    entities = {e.id for _, update in from_sim.messages[SCENE] for e in update.entities}
    assert {"path", "obstacle/obstacle", "links/cm_true"} <= entities


def test_a_non_loopback_view_without_permission_is_a_usage_error(tmp_path):
    proc = cli("run", "--no-figures", "--with-sim", "--config", str(CONFIG_DIR / "scenarios" / "fig7.yaml"),
               "--runs-dir", str(tmp_path), "--foxglove", "0.0.0.0:8765")
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == ExitCode.USAGE
    assert "--foxglove: 0.0.0.0 is not loopback" in err and "--foxglove-any-host" in err
    assert not any(tmp_path.iterdir())  # nothing ran


MISSION = ch.mission_message(load_mission(CONFIG_DIR / "scenarios" / "fig7.yaml"))


def mission_batch(t: float = 0.0) -> bytes:
    return log_pipe.frame([(Op.RECORD, ch.MISSION, encode_json(MISSION), t, True)])


def receive(view: live_view.LiveView, until, timeout_s: float = 60.0) -> Stream:
    stream = Stream()
    asyncio.run(asyncio.wait_for(collect(f"ws://127.0.0.1:{view.port}", stream, until), timeout_s))
    return stream


def mission_stamps(stream: Stream) -> set[int]:
    return {stamp for stamp, _ in stream.messages[ch.MISSION]}


def test_the_server_and_its_viewers_outlive_a_run():
    """A --persist daemon's runs one after the other: one viewer, connected throughout, sees each run's
    mission on that run's clock."""
    first, second = 1_700_000_000 * 10**9, 1_800_000_000 * 10**9
    view = live_view.LiveView(port=0)
    assert os.sched_getscheduler(view._process.pid) == os.SCHED_IDLE  # never in the control loop's way
    try:
        view.start_run(first)
        view.send(mission_batch())

        def next_run_when_the_first_is_seen(stream: Stream) -> bool:
            if mission_stamps(stream) == {first}:
                view.start_run(second)
                view.send(mission_batch())
            return second in mission_stamps(stream)

        stream = receive(view, next_run_when_the_first_is_seen)
    finally:
        view.close()
    assert mission_stamps(stream) == {first, second}
    assert stream.messages[ch.MISSION][-1][1] == json.loads(encode_json(MISSION))


@pytest.mark.timeout(120)
def test_a_stalled_server_never_holds_up_the_run():
    """The server's process stopped (SIGSTOP): handing batches over returns at once, what does not fit
    in the pipe and the backlog is dropped and counted; once it runs again, the stream goes on whole
    (a batch cut short by a full pipe was finished first)."""
    view = live_view.LiveView(port=0)
    timing = encode_json({"t": 0.0, "period": 0.02, "compute": 0.0001, "overruns": 0})
    big = log_pipe.frame([(Op.RECORD, ch.LOOP_TIMING, timing, 0.0, False)] * 2000)  # ~100 kB
    try:
        view.start_run(time.time_ns())
        os.kill(view._process.pid, signal.SIGSTOP)
        try:
            for _ in range(2 * (live_view.PIPE_BYTES + live_view.BACKLOG_BYTES) // len(big)):
                view.send(big)
            assert view.dropped > 0 and len(view._backlog) <= live_view.BACKLOG_BYTES
        finally:
            os.kill(view._process.pid, signal.SIGCONT)
        # What is under test is the hand-over, not the priority: on a machine the rest of the suite keeps busy
        # a SCHED_IDLE server would get no CPU to catch up on the 2 MB it was sent.
        live_server.normal_priority(view._process.pid)
        ticking = threading.Event()

        def tick() -> None:  # the run goes on: a batch a tick
            while not ticking.wait(0.02):
                view.send(mission_batch())

        ticks = threading.Thread(target=tick)
        ticks.start()
        try:
            stream = receive(view, lambda s: bool(s.messages[ch.MISSION]))
        finally:
            ticking.set()
            ticks.join()
    finally:
        view.close()
    assert stream.messages[ch.MISSION][0][1] == json.loads(encode_json(MISSION))
    assert not view.failed and view._process.returncode == 0


def test_a_taken_port_is_refused_in_one_line(tmp_path):
    with socket.socket() as taken:
        taken.bind((LOOPBACK, 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(EndpointError, match=f"cannot listen on 127.0.0.1:{port}: .*in use"):
            live_view.LiveView(port=port)
        proc = cli("demo", "--no-figures", "--realtime", "--out", str(tmp_path), "--foxglove", str(port))
        _, err = proc.communicate(timeout=120)
    assert proc.returncode == ExitCode.USAGE, err
    assert err.strip().count("\n") == 0 and "--foxglove" in err and "Traceback" not in err


def test_an_undecodable_batch_ends_the_server_and_the_run_goes_on_without_it():
    view = live_view.LiveView(port=0)
    try:
        view.send(struct.pack("<I", 7) + b"garbage")  # framed, but no pickle
        view._process.wait(timeout=30)  # it ends instead of waiting for input forever
        for _ in range(3):
            view.send(mission_batch())  # never raises
        assert view.failed
    finally:
        view.close()
