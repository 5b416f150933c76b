"""The live view's front (mamba_hil.live_front): its limits, both subprotocols and the latched channels,
against the live server's process (its memory read from /proc) and, for the slow viewer, in this process
in front of a server that floods."""

from __future__ import annotations

import asyncio
import json
import logging
import socket
import struct
import time

import pytest
import websockets
from websockets.asyncio.server import serve

from mamba_core.config import CONFIG_DIR, load_mission
from mamba_hil import live_front, live_view
from mamba_hil.live_front import CONNECTIONS_MAX, HANDSHAKE_S, MESSAGE_MAX_BYTES, VIEWERS_MAX, Front
from mamba_hil.processes import live_server
from mamba_hil.run_log import log_channels as ch
from mamba_hil.run_log import log_pipe
from mamba_hil.run_log.log_pipe import Op
from mamba_hil.run_log.recording import encode_json
from support.foxglove_ws_client import Stream, collect
from support.run_support import DAEMON_PROCESSES

pytestmark = DAEMON_PROCESSES

MISSION = encode_json(ch.mission_message(load_mission(CONFIG_DIR / "scenarios" / "fig7.yaml")))
STATE = encode_json({"t": 0.5, "state": "armed", "previous": "wait", "reason": None})
START_NS = 1_700_000_000 * 10**9


def peak_rss_mb(pid: int) -> float:
    """The process's peak resident memory (VmHWM), MB."""
    with open(f"/proc/{pid}/status") as status:
        for line in status:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    raise AssertionError("no VmHWM")


@pytest.fixture
def view():
    view = live_view.LiveView(port=0)
    live_server.normal_priority(view._process.pid)  # what is under test is the stream, not the priority
    view.start_run(START_NS)
    view.send(log_pipe.frame([(Op.RECORD, ch.MISSION, MISSION, 0.0, True), (Op.RECORD, ch.STATE, STATE, 0.5, False)]))
    yield view
    view.close()


def uri(view: live_view.LiveView) -> str:
    return f"ws://127.0.0.1:{view.port}"


def watch_for(view: live_view.LiveView, seconds: float, subprotocols: list[str]) -> Stream:
    """What a viewer receives until it has the latched /mission and /state (within 30 s), and ``seconds`` more."""
    stream = Stream()

    async def main() -> None:
        loop = asyncio.get_running_loop()
        task = asyncio.create_task(collect(uri(view), stream, lambda s: False, subprotocols))
        deadline = loop.time() + 30
        while not (stream.messages[ch.MISSION] and stream.messages[ch.STATE]) and loop.time() < deadline:
            await asyncio.sleep(0.05)
        await asyncio.sleep(seconds)
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)

    asyncio.run(main())
    return stream


@pytest.mark.parametrize("subprotocol", ["foxglove.sdk.v1", "foxglove.websocket.v1"])
def test_a_late_viewer_gets_each_latched_message_once_with_its_own_time(view, subprotocol):
    """Both subprotocols are served; /mission and /state, logged before the viewer came, arrive once each
    (not again every 0.5 s), stamped when they were logged."""
    first = watch_for(view, 2.0, [subprotocol])
    second = watch_for(view, 2.0, [subprotocol])  # another subscriber later: it gets them too
    for stream in (first, second):
        assert stream.subprotocol == subprotocol
        assert stream.messages[ch.MISSION] == [(START_NS, json.loads(MISSION))]
        assert stream.messages[ch.STATE] == [(START_NS + 500_000_000, json.loads(STATE))]


def test_a_viewer_sees_a_latched_message_logged_after_it_subscribed_once_too(view):
    stream = Stream()

    async def main() -> None:
        def until(s: Stream) -> bool:
            if len(s.messages[ch.STATE]) == 1 and not sent:
                view.send(log_pipe.frame([(Op.RECORD, ch.STATE, STATE.replace(b"0.5", b"0.75"), 0.75, False)]))
                sent.append(time.monotonic())
            return len(s.messages[ch.STATE]) >= 2

        sent: list[float] = []
        try:
            await asyncio.wait_for(collect(uri(view), stream, until), 30)
        except TimeoutError:
            pass

    asyncio.run(main())
    assert [stamp for stamp, _ in stream.messages[ch.STATE]] == [START_NS + 500_000_000, START_NS + 750_000_000]


async def _send_unfinished(address: str, fragments: int) -> int | None:
    """A client that sends ``fragments`` MiB of one fragmented message, never finished; the close code
    it got (None: still open once it has sent them all)."""
    chunk = b"x" * (1 << 20)
    async with websockets.connect(address, subprotocols=["foxglove.sdk.v1"], max_size=None) as ws:
        async def unfinished():
            for _ in range(fragments):
                yield chunk
            await asyncio.sleep(30)  # never finished

        try:  # (a send of fragments may go on to its end after the close: the close code tells)
            await asyncio.wait_for(ws.send(unfinished()), 10)
        except (websockets.ConnectionClosed, TimeoutError):
            pass
        try:
            await asyncio.wait_for(ws.wait_closed(), 10)
        except TimeoutError:
            return None
        return ws.close_code


@pytest.mark.timeout(120)
def test_a_message_too_big_ends_its_connection_with_1009_and_costs_no_memory(view, caplog):
    """Eight clients each send 24 MiB of an unfinished fragmented message (foxglove-sdk alone takes up to
    64 MiB per message): each is closed with 1009 and the server's peak memory hardly moves."""
    before = peak_rss_mb(view._process.pid)

    async def main() -> list[int | None]:
        return await asyncio.gather(*(_send_unfinished(uri(view), 24) for _ in range(8)))

    codes = asyncio.run(main())
    grown = peak_rss_mb(view._process.pid) - before
    assert codes == [1009] * 8
    assert grown < 40, f"the server's peak memory grew by {grown:.0f} MB"
    assert MESSAGE_MAX_BYTES < 1 << 20


def _open_idle(port: int, count: int) -> list[socket.socket]:
    sockets = []
    for _ in range(count):
        s = socket.create_connection(("127.0.0.1", port))
        s.setblocking(False)
        sockets.append(s)
    return sockets


def _closed(s: socket.socket) -> bool:
    try:
        return s.recv(1) == b""
    except BlockingIOError:
        return False
    except OSError:  # reset
        return True


def _wait_until(condition, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    return True


@pytest.mark.timeout(120)
def test_idle_connections_are_capped_and_timed_out_and_viewers_beyond_the_cap_get_1013(view):
    idle = _open_idle(view.port, 200)
    try:
        # beyond CONNECTIONS_MAX closed as they are accepted; the others once HANDSHAKE_S has passed
        assert _wait_until(lambda: sum(map(_closed, idle)) >= 200 - CONNECTIONS_MAX, 30)
        assert _wait_until(lambda: all(map(_closed, idle)), HANDSHAKE_S + 30)
    finally:
        for s in idle:
            s.close()

    async def viewers() -> tuple[list, int | None, str]:
        connected = [await websockets.connect(uri(view), subprotocols=["foxglove.sdk.v1"], max_size=None)
                     for _ in range(VIEWERS_MAX)]
        try:
            for ws in connected:  # each is served: its serverInfo
                assert json.loads(await asyncio.wait_for(ws.recv(), 10))["op"] == "serverInfo"
            async with websockets.connect(uri(view), subprotocols=["foxglove.sdk.v1"]) as extra:
                await asyncio.wait_for(extra.wait_closed(), 10)
                return connected, extra.close_code, extra.close_reason
        finally:
            for ws in connected:
                await ws.close()

    _, code, reason = asyncio.run(viewers())
    assert code == 1013 and "try again later" in reason
    # the viewers gone, a new one is served again
    assert watch_for(view, 0.0, ["foxglove.sdk.v1"]).messages[ch.MISSION]


def test_a_viewer_that_takes_nothing_is_let_go_with_1008(monkeypatch, caplog):
    """In front of a server that floods: a viewer that reads nothing (a small receive buffer) is closed
    once it has taken nothing for SLOW_VIEWER_S (here 1 s); the front serves the next one."""
    monkeypatch.setattr(live_front, "SLOW_VIEWER_S", 1.0)
    blob = b"\x01" + bytes(13) + b"y" * (256 << 10)

    async def flood(connection) -> None:
        while True:
            await connection.send(blob)

    async def backend_main(ready: asyncio.Future, stop: asyncio.Event) -> None:
        async with serve(flood, "127.0.0.1", 0, subprotocols=["foxglove.sdk.v1"], compression=None) as server:
            ready.set_result(server.sockets[0].getsockname()[1])
            await stop.wait()

    loop = asyncio.new_event_loop()
    ready, stop = loop.create_future(), asyncio.Event()
    import threading

    thread = threading.Thread(target=loop.run_until_complete, args=(backend_main(ready, stop),), daemon=True)
    thread.start()
    while not ready.done():
        time.sleep(0.01)
    front = Front("127.0.0.1", 0, ready.result(), lambda channel_id: None)
    try:
        with caplog.at_level(logging.WARNING, logger="mamba_hil.live_view"):
            slow = socket.socket()
            slow.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            slow.connect(("127.0.0.1", front.port))
            slow.sendall(b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                         b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n"
                         b"Sec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n")
            assert _wait_until(lambda: "took nothing for 1 s; closed (1008)" in caplog.text, 30)
            slow.close()
        assert _wait_until(lambda: front._viewers == 0, 10)
    finally:
        front.stop()
        loop.call_soon_threadsafe(stop.set)
        thread.join(10)


def test_a_viewer_that_asks_for_no_foxglove_subprotocol_is_refused_by_the_front():
    async def main(port: int) -> None:
        with pytest.raises(websockets.InvalidHandshake):
            async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["ros.bridge"]):
                pass

    view = live_view.LiveView(port=0)
    try:
        asyncio.run(main(view.port))
    finally:
        view.close()


def test_message_data_is_the_protocols_layout():
    assert live_front._message_data(7, b"{}", 2**40) == struct.pack("<BIQ", 1, 7, 2**40) + b"{}"
