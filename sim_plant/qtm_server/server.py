"""QtmServer: the emulator's parts put together, and what the simulator and the run loops call."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Sequence

from mamba_core.config.lab import QtmSpec
from mamba_core.config.scenario import MocapSim
from sim_plant.qtm_codec import Event
from sim_plant.qtm_measurement import Measurement
from sim_plant.qtm_server.admission import Admission, Client
from sim_plant.qtm_server.capture import Capture, ObstacleTrack
from sim_plant.qtm_server.commands import Commands
from sim_plant.qtm_server.control import RemoteControl
from sim_plant.qtm_server.discovery import Discovery
from sim_plant.qtm_server.streaming import Streaming
from sim_plant.qtm_server.udp import UdpSender


class QtmServer:
    """Emulated QTM. ``qtm_spec``: lab ``qtm`` section; ``mocap_sim``: scenario ``sim.mocap``.

    ``other_bodies`` are further rigid bodies of the QTM project, listed before the head body and
    never tracked (sent as NaN), so that clients must select the head body by name. ``obstacle_bodies`` are
    (name, where) pairs listed after it: bodies tracked at ``where(t)`` (world x, y in m at simulated time t;
    None: not tracked in that frame), level on the floor (z = 0, no rotation), without noise: the scenario's
    obstacles, served when the lab file names them as obstacle bodies (issue 26).
    """

    def __init__(
        self,
        qtm_spec: QtmSpec,
        mocap_sim: MocapSim,
        seed: int = 0,
        *,
        other_bodies: Sequence[str] = (),
        obstacle_bodies: Sequence[tuple[str, ObstacleTrack]] = (),
    ) -> None:
        limits = mocap_sim.server
        self._host = qtm_spec.host
        self._measurement = Measurement(limits, capture_rate_hz=mocap_sim.capture_rate_hz)
        self._capture = Capture(qtm_spec, mocap_sim, seed, self._measurement,
                                other_bodies=other_bodies, obstacle_bodies=obstacle_bodies)
        self._clients: set[Client] = set()
        self._udp = UdpSender(qtm_spec.host, limits.udp_allowed_hosts)
        self._streaming = Streaming(self._capture, self._measurement, self._clients, self._udp,
                                    mocap_sim.capture_rate_hz)
        self._control = RemoteControl(self._measurement, self._capture, self._clients, limits.password)
        commands = Commands(mocap_sim, self._capture, self._streaming, self._control)
        self._admission = Admission(limits, self._clients, qtm_spec.port, commands.answer, self._control.forget)
        self._discovery = Discovery(qtm_spec.host, limits.discovery_port, limits.cameras, lambda: self.port,
                                    self._udp.may_send)

    @property
    def port(self) -> int:
        """The TCP port; the one actually bound once started (qtm_spec.port 0 picks a free one)."""
        return self._admission.port

    @property
    def discovery_port(self) -> int | None:
        """The UDP discovery port once started (None: discovery off or its port was taken)."""
        return self._discovery.port

    @property
    def frames_published(self) -> int:
        """The number of the last frame captured (frames of the current measurement)."""
        return self._capture.frame_number

    @property
    def packets_streamed(self) -> int:
        """Data packets handed to a TCP connection or the UDP socket."""
        return self._streaming.packets_streamed

    @property
    def connections(self) -> int:
        return len(self._clients)

    @property
    def measurement(self) -> Measurement:
        return self._measurement

    async def start(self) -> None:
        await self._udp.open()
        await self._discovery.open()
        await self._admission.listen(self._host)

    async def set_available(self, available: bool) -> None:
        """Take the server off the network (listener and all connections closed) or bring it back
        on the same port; frame numbering and the RNG carry on, as for a QTM restart seen by clients."""
        if available:
            await self._admission.listen(self._host)
        else:
            await self._admission.close()

    async def stop(self) -> None:
        """Say goodbye as QTM does (event QTM shutting down), then close everything."""
        self._control.cancel_events()
        self.emit_event(Event.EventQTMShuttingDown)
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(1.0):
                await self.drain()
        await self.set_available(False)
        self._udp.close()
        self._discovery.close()

    def emit_event(self, value: Event) -> None:
        """A QTM state change (capture started/stopped, ...): sent to every client, kept for GetState."""
        self._control.emit_event(value)

    def publish(self, t: float, pose: tuple[float, float, float, float] | None, extra_latency_s: float = 0.0) -> None:
        """One capture frame at simulated time t (s): the head body's world pose, or None if lost.

        Frames leave once publish() has been called with t >= t_capture + latency (the scenario's,
        plus ``extra_latency_s`` for this frame: a latency spike); each goes to every streaming client
        whose rate selects its frame number. Frames leave in capture order: a frame is never overtaken.
        While no measurement is open (after Close, or a file loaded but not playing) nothing is streamed.
        """
        for frame in self._capture.capture(t, pose, extra_latency_s):
            self._streaming.release(frame)

    async def drain(self) -> None:
        """Wait until everything sent so far has been handed to the sockets."""
        await self._admission.drain()

    def new_measurement(self) -> None:
        """What a lab's New + Start (after a Stop, if one is running) does: the capture restarts, its frames
        are numbered from 1 and stamped from 0, and every client gets the events QTM sends for it
        (CaptureStopped, Connected, CaptureStarted or WaitingForTrigger). Call it in the event loop."""
        self._control.new_measurement()
