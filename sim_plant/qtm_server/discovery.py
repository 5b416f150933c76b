"""QTM's UDP discovery: a Discover packet carrying a reply port gets this server's info and base port."""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable
from typing import Any

from drivers import qtm_wire as wire
from sim_plant import qtm_codec as codec
from sim_plant.qtm_codec import PacketType

LOG = logging.getLogger(__package__)  # the emulator's one logger, sim_plant.qtm_server


class _Responder(asyncio.DatagramProtocol):
    def __init__(self, reply: Callable[[], bytes], may_send: Callable[[str], bool]) -> None:
        self._reply = reply
        self._may_send = may_send
        self.transport: asyncio.DatagramTransport | None = None

    # narrower than BaseProtocol's, as typeshed's DatagramProtocol has it: a datagram endpoint's transport
    def connection_made(self, transport: asyncio.DatagramTransport) -> None:  # type: ignore[override]
        self.transport = transport

    def datagram_received(self, data: bytes, addr: tuple[Any, ...]) -> None:
        if len(data) != wire.HEADER.size + 2 or self.transport is None:
            return
        size, kind = wire.HEADER.unpack_from(data)
        if size != len(data) or kind != PacketType.PacketDiscover.value or not self._may_send(addr[0]):
            return
        reply_port = int.from_bytes(data[wire.HEADER.size:], "big")
        if reply_port:
            self.transport.sendto(self._reply(), (addr[0], reply_port))


class Discovery:
    """The responder on ``port`` (None: off); it answers only hosts that ``may_send`` allows, with
    ``cameras`` and the base port, one below the TCP port that ``tcp_port`` tells."""

    def __init__(self, host: str, port: int | None, cameras: int, tcp_port: Callable[[], int],
                 may_send: Callable[[str], bool]) -> None:
        self._host = host
        self._port = port
        self._cameras = cameras
        self._tcp_port = tcp_port
        self._may_send = may_send
        self._transport: asyncio.DatagramTransport | None = None

    @property
    def port(self) -> int | None:
        """The UDP port bound (None: discovery off or its port was taken)."""
        return None if self._transport is None else self._transport.get_extra_info("sockname")[1]

    async def open(self) -> None:
        if self._transport is not None or self._port is None:
            return
        try:
            self._transport, _ = await asyncio.get_running_loop().create_datagram_endpoint(
                lambda: _Responder(self._reply, self._may_send), local_addr=(self._host, self._port))
        except OSError as exc:
            LOG.warning("QTM emulator: no discovery on UDP port %d: %s", self._port, exc)

    def close(self) -> None:
        if self._transport is not None:
            self._transport.close()
        self._transport = None

    def _reply(self) -> bytes:
        return codec.discover_reply(f"mamba-hil emulated QTM, {self._cameras} cameras", max(0, self._tcp_port() - 1))
