"""The in-process python-can interface: a real controller on a real wire (transmit queue, serialisation at the bit
rate, arbitration, bus-off), registered with python-can, deterministic on a simulated clock, thread-safe."""

from __future__ import annotations

import errno
import inspect
import os
import threading
import time
import uuid

import can
import pytest
from can.interfaces.socketcan import socketcan
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.can_wire import CAN_ERR_BUSOFF, CAN_ERR_RESTARTED, frame_bits_worst_case
from drivers.inprocess_bus import InProcessBus, inject_bus_off

FRAME_4_S = 95e-6  # a 4-byte standard frame at 1 Mbit/s, worst-case stuffing


def _frame(i: int, arbitration_id: int | None = None) -> can.Message:
    return can.Message(arbitration_id=0x100 + i % 0x100 if arbitration_id is None else arbitration_id,
                       is_extended_id=False, data=[i % 256, 0, 0, 0])


class SimClock:
    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def channel():
    return f"test-{uuid.uuid4().hex}"


@pytest.fixture
def ends(channel):
    opened: list[InProcessBus] = []

    def open_end(**kwargs) -> InProcessBus:
        opened.append(InProcessBus(channel, **kwargs))
        return opened[-1]

    yield open_end
    for end in opened:
        end.shutdown()


def _drain(end: can.BusABC) -> list[can.Message]:
    return list(iter(lambda: end.recv(timeout=0), None))


def test_python_can_opens_it_by_its_interface_name(channel):
    bus = can.Bus(interface="inprocess", channel=channel, bitrate=500_000, txqueuelen=4)
    try:
        assert isinstance(bus, InProcessBus) and bus.bitrate == 500_000 and bus.txqueuelen == 4
    finally:
        bus.shutdown()


def test_receiving_goes_through_python_cans_own_recv():
    """BusABC owns the loop, the timeouts and the logging of recv; the interface implements _recv_internal."""
    assert "recv" not in InProcessBus.__dict__ and "_recv_internal" in InProcessBus.__dict__


def test_a_full_transmit_queue_refuses_as_socketcan_does(ends):
    """10 frames queued besides the one on the wire; the 12th of a burst gets socketcan's own error."""
    clock = SimClock()
    sender, receiver = ends(clock=clock), ends(clock=clock)
    for i in range(11):
        sender.send(_frame(i))
    with pytest.raises(can.CanOperationError) as refused:
        sender.send(_frame(11))
    assert refused.value.error_code == errno.ENOBUFS
    # python-can's socketcan words it so: the errno's text after "Failed to transmit: "
    assert str(refused.value) == f"Failed to transmit: {os.strerror(errno.ENOBUFS)} [Error Code {errno.ENOBUFS}]"
    assert "Failed to transmit: {error.strerror}" in inspect.getsource(socketcan.SocketcanBus._send_once)
    clock.t += FRAME_4_S  # the first frame is on the wire: room for one more
    sender.send(_frame(11))
    assert receiver.wait_idle(1.0)
    assert [m.data[0] for m in _drain(receiver)] == list(range(12))


def test_frames_take_their_bits_at_the_bit_rate_and_arrive_when_the_last_bit_is_on(ends):
    clock = SimClock()
    sender, receiver = ends(clock=clock, bitrate=500_000), ends(clock=clock, bitrate=500_000)
    sender.send(_frame(0))
    sender.send(can.Message(arbitration_id=0x7, is_extended_id=False, data=bytes(8)))
    assert _drain(receiver) == []  # nothing is on the receivers before its last bit
    clock.t += 1.0
    got = _drain(receiver)
    four, eight = frame_bits_worst_case(4) / 500e3, frame_bits_worst_case(8) / 500e3
    assert [m.timestamp - 100.0 for m in got] == pytest.approx([four, four + eight], abs=1e-12)
    assert frame_bits_worst_case(8) == 135 and frame_bits_worst_case(4) == 95  # 111 bits before stuffing


def test_the_lowest_id_among_the_controllers_wins_the_wire(ends):
    clock = SimClock()
    a, b, c, listener = ends(clock=clock), ends(clock=clock), ends(clock=clock), ends(clock=clock)
    a.send(_frame(0, 0x300))  # takes the free wire at once
    a.send(_frame(1, 0x301))
    b.send(_frame(2, 0x200))
    c.send(can.Message(arbitration_id=0x200 << 18, is_extended_id=True, data=[3]))  # same base ID, 29-bit: loses
    c.send(_frame(4, 0x100))  # behind c's own head: a controller sends its queue in order
    clock.t += 1.0
    assert [m.data[0] for m in _drain(listener)] == [0, 2, 3, 4, 1]


def test_a_send_with_a_timeout_waits_for_room_on_the_buses_own_time(ends):
    """On a simulated clock the wait moves the channel's time on, by exactly the frames that had to go first."""
    clock = SimClock()
    sender, receiver = ends(clock=clock, txqueuelen=2), ends(clock=clock)
    for i in range(3):
        sender.send(_frame(i))
    sender.send(_frame(3), timeout=0.01)
    assert sender.now() - 100.0 == pytest.approx(FRAME_4_S)
    with pytest.raises(can.CanOperationError):
        sender.send(_frame(4), timeout=FRAME_4_S / 2)  # room comes later than that
    assert clock.t == 100.0  # the run's clock is the run's
    assert receiver.wait_idle(1.0) and len(_drain(receiver)) == 4


def test_a_send_with_a_timeout_waits_in_real_time_on_the_real_clock(ends):
    sender, receiver = ends(txqueuelen=1, bitrate=10_000), ends(bitrate=10_000)  # 9.5 ms a frame
    sender.send(_frame(0))
    sender.send(_frame(1))
    started = time.monotonic()
    sender.send(_frame(2), timeout=1.0)
    assert time.monotonic() - started >= 0.009
    assert receiver.recv(timeout=1.0).data[0] == 0


def test_bus_off_refuses_once_the_queue_is_full_reports_it_and_restarts(ends, channel):
    clock = SimClock()
    sender = ends(clock=clock)
    hears_errors, deaf = ends(clock=clock), ends(clock=clock, ignore_rx_error_frames=True)
    sender.send(_frame(0))  # on the wire when the bus goes off: lost
    inject_bus_off(channel, 0.5)
    assert sender.state == can.BusState.ERROR
    for i in range(10):
        sender.send(_frame(1 + i))  # the queue takes them, nothing drains it
    with pytest.raises(can.CanOperationError) as refused:
        sender.send(_frame(11))
    assert refused.value.error_code == errno.ENOBUFS
    clock.t += 0.4
    off = _drain(hears_errors)
    assert [(m.is_error_frame, m.arbitration_id) for m in off] == [(True, CAN_ERR_BUSOFF)] and _drain(deaf) == []
    clock.t += 0.2  # restarted at 0.5 s; the queued frames go out
    after = _drain(hears_errors)
    assert (after[0].is_error_frame, after[0].arbitration_id) == (True, CAN_ERR_RESTARTED)
    assert after[0].timestamp == pytest.approx(100.5)
    assert [m.data[0] for m in after[1:]] == list(range(1, 11)) and sender.state == can.BusState.ACTIVE
    assert [m.data[0] for m in _drain(deaf)] == list(range(1, 11))


def test_bus_off_needs_an_open_channel_and_a_duration(channel):
    with pytest.raises(ValueError, match="no in-process CAN channel"):
        inject_bus_off(channel, 1.0)
    end = InProcessBus(channel)
    try:
        with pytest.raises(ValueError):
            inject_bus_off(channel, -1.0)
    finally:
        end.shutdown()


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 2), st.integers(0, 0x7FF)), max_size=10),
       st.integers(1, 3))
def test_on_a_simulated_clock_the_wire_is_deterministic_and_in_arbitration_order(sends, gap_frames):
    """A model: every frame reaches every other end once; frames queued at the same moment go in ID order
    (each controller's own in its order); a second run of the same sends gives the same stamps."""
    def run() -> list[list[tuple[float, int]]]:
        channel = f"test-{uuid.uuid4().hex}"
        clock = SimClock(0.0)
        ends = [InProcessBus(channel, clock=clock) for _ in range(3)]
        try:
            for k, (who, arbitration_id) in enumerate(sends):
                ends[who].send(_frame(k, arbitration_id))
            clock.t += gap_frames * 1.0
            return [[(m.timestamp, m.arbitration_id) for m in _drain(end)] for end in ends]
        finally:
            for end in ends:
                end.shutdown()

    first = run()
    assert first == run()
    for who, heard in enumerate(first):
        assert sorted(i for i, _ in heard) == [i for i, _ in heard]  # stamps rise: one frame at a time
        assert len(heard) == sum(1 for sender, _ in sends if sender != who)


def test_own_frames_only_when_asked_and_filters_apply(ends):
    clock = SimClock()
    own = ends(clock=clock, receive_own_messages=True)
    filtered = ends(clock=clock, can_filters=[{"can_id": 0x101, "can_mask": 0x7FF}])
    for i in range(3):
        own.send(_frame(i))
    clock.t += 1.0
    mine = _drain(own)
    assert [m.arbitration_id for m in mine] == [0x100, 0x101, 0x102] and not any(m.is_rx for m in mine)
    assert [m.arbitration_id for m in _drain(filtered)] == [0x101]


def test_a_tap_on_the_senders_host_hears_its_frames_as_sent(ends):
    """As SocketCAN marks frames from the local host (MSG_DONTROUTE: python-can's is_rx=False)."""
    clock = SimClock()
    daemon, module = ends(clock=clock), ends(clock=clock)
    tap = ends(clock=clock, local_to=daemon)
    daemon.send(_frame(0))
    module.send(_frame(1, 0x281))
    clock.t += 1.0
    assert [(m.arbitration_id, m.is_rx) for m in tap.take_all()] == [(0x100, False), (0x281, True)]
    assert [m.is_rx for m in _drain(module)] == [True]


def test_a_bounded_queue_keeps_the_newest_frames(ends):
    clock = SimClock()
    a, b = ends(clock=clock), ends(clock=clock, rx_queue_size=2)
    for i in range(5):
        a.send(_frame(i))
    clock.t += 1.0
    assert [m.data[0] for m in _drain(b)] == [3, 4]


def test_a_blocking_recv_times_out_wakes_on_a_frame_and_on_shutdown(ends):
    a, b = ends(), ends()
    started = time.monotonic()
    assert b.recv(timeout=0.05) is None and time.monotonic() - started >= 0.05
    threading.Timer(0.05, a.send, [_frame(7)]).start()
    started = time.monotonic()
    assert b.recv(timeout=5).data[0] == 7 and time.monotonic() - started < 4  # woken, not timed out
    threading.Timer(0.05, b.shutdown).start()
    started = time.monotonic()
    with pytest.raises(can.CanOperationError):  # as a socket closed under a reader
        b.recv(timeout=5)
    assert time.monotonic() - started < 4


def test_an_end_not_woken_by_senders_reads_what_queued_when_its_wait_ends(ends):
    a, b = ends(), ends(wake_on_send=False)
    threading.Timer(0.02, a.send, [_frame(3)]).start()
    started = time.monotonic()
    assert b.recv(timeout=0.3).data[0] == 3 and time.monotonic() - started >= 0.3  # slept it out


@pytest.mark.parametrize("wake_on_send", [True, False])
def test_a_notifier_thread_hears_every_frame_from_another_thread(ends, wake_on_send):
    """python-can's Notifier (a thread blocking in recv) against a sender in this thread, on the real clock."""
    sender, tap = ends(txqueuelen=1000), ends(wake_on_send=wake_on_send)
    reader = can.BufferedReader()
    notifier = can.Notifier(tap, [reader], timeout=0.05)
    try:
        for i in range(2000):
            sender.send(_frame(i), timeout=1.0)
            if i % 100 == 0:
                time.sleep(0.001)  # let the notifier wait, so that senders have to wake it
        deadline = time.monotonic() + 10
        got = []
        while len(got) < 2000 and time.monotonic() < deadline:
            msg = reader.get_message(timeout=0.1)
            if msg is not None:
                got.append(msg.data[0])
        assert got == [i % 256 for i in range(2000)]
    finally:
        notifier.stop()


def test_a_shut_down_end_refuses_and_leaves_the_channel(channel):
    a, b = InProcessBus(channel), InProcessBus(channel)
    b.shutdown()
    a.send(_frame(0))  # nobody else on the channel: the frame goes nowhere
    with pytest.raises(can.CanOperationError):
        b.send(_frame(0))
    with pytest.raises(can.CanOperationError):
        b.recv(0)
    a.shutdown()


def test_a_channel_has_one_bit_rate(ends):
    ends(bitrate=500_000)
    with pytest.raises(ValueError, match="500000 bit/s"):
        ends(bitrate=250_000)
