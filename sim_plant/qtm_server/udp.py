"""UDP streaming: the socket that frames leave by for a client's ``StreamFrames ... UDP:port``, and the
hosts it may send to."""

from __future__ import annotations

import asyncio
import ipaddress
from collections.abc import Iterable


class UdpSender:
    def __init__(self, host: str, allowed_hosts: Iterable[str]) -> None:
        self._host = host
        self._allowed = {ipaddress.IPv4Address(a) for a in allowed_hosts}
        self._transport: asyncio.DatagramTransport | None = None

    async def open(self) -> None:
        """Bind a free port on the server's host (once)."""
        if self._transport is None:
            self._transport, _ = await asyncio.get_running_loop().create_datagram_endpoint(
                asyncio.DatagramProtocol, local_addr=(self._host, 0)
            )

    def close(self) -> None:
        if self._transport is not None:
            self._transport.close()
        self._transport = None

    def may_send(self, host: str) -> bool:
        """UDP goes to loopback, or to an address ``sim.mocap.server.udp_allowed_hosts`` lists."""
        try:
            address = ipaddress.ip_address(host)
        except ValueError:
            return False
        return address.is_loopback or address in self._allowed

    def send(self, data: bytes, target: tuple[str, int]) -> None:
        """One datagram to ``target`` (none while closed)."""
        if self._transport is not None:
            self._transport.sendto(data, target)
