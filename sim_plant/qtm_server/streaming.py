"""Streaming: capture frames to the clients whose StreamFrames rate selects them, over their TCP
connection or by UDP, and GetCurrentFrame's answer."""

from __future__ import annotations

from dataclasses import dataclass

from sim_plant import qtm_codec as codec
from sim_plant.qtm_codec import Component, StreamRequest
from sim_plant.qtm_measurement import Measurement
from sim_plant.qtm_server.admission import Client
from sim_plant.qtm_server.capture import Capture, Frame
from sim_plant.qtm_server.udp import UdpSender

MAX_AWAITING_CURRENT = 8  # GetCurrentFrame requests of one client held for a new measurement's first frame


@dataclass
class Stream:
    divisor: int
    components: tuple[Component, ...]
    udp_target: tuple[str, int] | None


class Streaming:
    """``packets_streamed`` counts the data packets handed to a TCP connection or the UDP socket."""

    def __init__(self, capture: Capture, measurement: Measurement, clients: set[Client], udp: UdpSender,
                 capture_rate_hz: float) -> None:
        self._capture = capture
        self._measurement = measurement
        self._clients = clients
        self._udp = udp
        self._capture_rate_hz = capture_rate_hz
        self.packets_streamed = 0
        # GetCurrentFrame asked while a new measurement has no frame yet: answered with its first, as QTM does
        self._awaiting_current: list[tuple[Client, tuple[Component, ...]]] = []

    def release(self, frame: Frame) -> None:
        """A frame has left the capture: to the clients waiting for it and those whose rate selects it."""
        if not self._measurement.streams:
            return
        awaiting, self._awaiting_current = self._awaiting_current, []
        for client, components in awaiting:
            if client in self._clients:
                client.send(frame.packet(components))
        for client in list(self._clients):
            stream = client.stream
            if stream is not None and frame.number % stream.divisor == 0:
                self._send(client, stream, frame.packet(stream.components))

    def current_frame(self, client: Client, components: tuple[Component, ...]) -> None:
        latest = self._capture.latest
        if not self._measurement.streams:
            client.send(codec.no_more_data())
        elif latest is None and self._capture.renumber and (
                sum(c is client for c, _ in self._awaiting_current) < MAX_AWAITING_CURRENT):
            self._awaiting_current.append((client, components))  # a measurement just begun: its first frame
        elif latest is None:
            client.send(codec.no_more_data())
        else:
            client.send(latest.packet(components))

    def start(self, client: Client, request: StreamRequest) -> None:
        """StreamFrames: the client's stream from now on (refused for a UDP target not allowed)."""
        target = None
        if request.udp_port is not None:
            target = (request.udp_host or client.host, request.udp_port)
            if not self._udp.may_send(target[0]):
                client.send(codec.error(f"UDP streaming to {target[0]} is not allowed: loopback only, or an address"
                                        " listed in sim.mocap.server.udp_allowed_hosts"))
                return
        stream = Stream(self._divisor(request), request.components, target)
        client.stream = stream
        # A live QTM sends the next frame within one capture period; without a clock of its own the
        # emulator answers at once with the latest frame, or NoMoreData before the first one.
        latest = self._capture.latest
        if latest is None or not self._measurement.streams:
            self._send(client, stream, codec.no_more_data())
        else:
            self._send(client, stream, latest.packet(stream.components))

    def _send(self, client: Client, stream: Stream, data: bytes) -> None:
        self.packets_streamed += 1
        if stream.udp_target is None:
            client.send(data)
        else:
            self._udp.send(data, stream.udp_target)

    def _divisor(self, request: StreamRequest) -> int:
        if request.divisor is not None:
            return request.divisor
        assert request.frequency_hz is not None
        return max(1, round(self._capture_rate_hz / request.frequency_hz))
