"""The command protocol: a client's packets parsed and answered, queries here, streaming and remote
control by the parts that own them."""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from functools import lru_cache
from typing import TypeVar

from mamba_core.config.scenario import MocapSim
from sim_plant import qtm_codec as codec
from sim_plant.qtm_codec import PacketType
from sim_plant.qtm_server.admission import Client
from sim_plant.qtm_server.capture import Capture
from sim_plant.qtm_server.control import CONTROL_COMMANDS, RemoteControl
from sim_plant.qtm_server.streaming import Streaming

LOG = logging.getLogger(__package__)  # the emulator's one logger, sim_plant.qtm_server

PARAMETER_SECTIONS = {
    "all", "general", "3d", "6d", "analog", "force", "gazevector", "eyetracker", "image",
    "skeleton", "skeleton:global", "calibration",
}
QTM_VERSION_REPLY = "QTM Version is 2.17 (build 4000), mamba-hil emulator"

_T = TypeVar("_T")


@lru_cache(maxsize=64)
def _parameters_packet(version: tuple[int, int], sections: frozenset[str], rate_hz: float,
                       bodies: tuple[str, ...], markers_mm: tuple[tuple[float, float, float], ...],
                       cameras: tuple[codec.Camera, ...], start_on_trigger: bool) -> bytes:
    """GetParameters replies are the same until a setting changes: built once (a flood of them is cheap)."""
    return codec.xml(codec.parameters_xml(version, set(sections), rate_hz, list(bodies), marker_layout_mm=markers_mm,
                                          cameras=cameras, start_on_trigger=start_on_trigger))


def _parsed(client: Client, parse: Callable[[list[str]], _T], args: list[str]) -> _T | None:
    """The command's arguments parsed; None when they are not valid (the client has got the error)."""
    try:
        return parse(args)
    except ValueError as exc:
        client.send(codec.error(str(exc)))
        return None


class Commands:
    def __init__(self, mocap_sim: MocapSim, capture: Capture, streaming: Streaming, control: RemoteControl) -> None:
        self._sim = mocap_sim
        self._limits = mocap_sim.server
        self._capture = capture
        self._streaming = streaming
        self._control = control
        self._cameras = tuple(
            codec.Camera(40_000 + k, (3000.0 * math.cos(2 * math.pi * k / self._limits.cameras),
                                      3000.0 * math.sin(2 * math.pi * k / self._limits.cameras), 2500.0))
            for k in range(self._limits.cameras))
        self._handlers: dict[str, Callable[[Client, list[str]], None]] = {
            "version": self._version,
            "byteorder": self._byte_order,
            "getstate": self._get_state,
            "qtmversion": self._qtm_version,
            "getparameters": self._get_parameters,
            "getcurrentframe": self._get_current_frame,
            "streamframes": self._stream_frames,
            "takecontrol": control.take,
            "releasecontrol": control.release,
        }

    def answer(self, client: Client, kind: int, text: str) -> None:
        """A packet of type ``kind`` from the client (``text``: a command's)."""
        if kind == PacketType.PacketCommand.value:
            self._command(client, text)
        elif kind == PacketType.PacketXML.value:
            client.send(codec.error("Setting parameters failed: the emulator's settings are fixed"))
        else:
            client.send(codec.error(f"Unexpected packet type {kind}"))

    def _command(self, client: Client, text: str) -> None:
        words = text.split()
        if not words:
            client.send(codec.error("Parse error"))
            return
        name, args = words[0].lower(), words[1:]
        handler = self._handlers.get(name)
        try:
            if handler is not None:
                handler(client, args)
            elif name in CONTROL_COMMANDS:
                self._control.command(client, name, text.split(None, 1)[1] if len(words) > 1 else "")
            else:
                client.send(codec.error(f"Command not supported by the emulator: {words[0][:40]}"))
        except Exception as exc:  # noqa: BLE001 - a command the emulator trips over is that client's error
            LOG.warning("QTM emulator: command %r failed: %r", text[:80], exc)
            client.send(codec.error("Internal error in the emulator"))

    def _version(self, client: Client, args: list[str]) -> None:
        if not args:
            client.send(codec.command("Version is {}.{}".format(*client.version)))
            return
        version = codec.parse_version(args[0])
        if version is None:
            client.send(codec.error("Parse error"))
        elif not codec.version_supported(version):
            lo, hi = codec.OLDEST_VERSION, codec.NEWEST_VERSION
            client.send(codec.error(f"Version NOT supported: use {lo[0]}.{lo[1]} to {hi[0]}.{hi[1]}"))
        else:
            client.version = version
            client.send(codec.command("Version set to {}.{}".format(*version)))

    def _byte_order(self, client: Client, args: list[str]) -> None:
        if args and args[0].lower() == "bigendian":
            client.send(codec.error("The emulator speaks little endian only"))
        else:
            client.send(codec.command("Byte order is little endian"))

    def _get_state(self, client: Client, args: list[str]) -> None:
        client.send(codec.event(self._control.state))

    def _qtm_version(self, client: Client, args: list[str]) -> None:
        client.send(codec.command(QTM_VERSION_REPLY))

    def _get_parameters(self, client: Client, args: list[str]) -> None:
        sections = {a.lower() for a in args}
        if not sections or not sections <= PARAMETER_SECTIONS:
            client.send(codec.error("Parse error"))
            return
        if "all" in sections:
            sections |= {"general", "3d", "6d"}
        client.send(_parameters_packet(client.version, frozenset(sections & {"general", "3d", "6d"}),
                                       self._sim.capture_rate_hz, self._capture.body_names, self._capture.markers_mm,
                                       self._cameras, self._limits.start_on_trigger))

    def _get_current_frame(self, client: Client, args: list[str]) -> None:
        components = _parsed(client, codec.parse_components, args)
        if components is not None:
            self._streaming.current_frame(client, components)

    def _stream_frames(self, client: Client, args: list[str]) -> None:
        if args and args[0].lower() == "stop":
            client.stream = None
            return
        request = _parsed(client, codec.parse_stream_frames, args)
        if request is not None:
            self._streaming.start(client, request)
