"""Remote control as QTM has it: one master client at a time, the measurement's commands (New,
Close, Start, Stop, Trig, Load, Save, SetQTMEvent) and the events that follow their replies.

Events leave ``EVENT_DELAY_S`` after a command's reply, as QTM's do (qtm-rt's clients wait for them
only after the reply); every event goes to every client, and all but a few make the state GetState
reports.
"""

from __future__ import annotations

import asyncio

from sim_plant import qtm_codec as codec
from sim_plant.qtm_codec import Event
from sim_plant.qtm_measurement import CommandRefused, Measurement
from sim_plant.qtm_server.admission import Client
from sim_plant.qtm_server.capture import Capture

EVENT_DELAY_S = 0.02  # an event leaves this long after the reply of the command that caused it
CONTROL_COMMANDS = {"new", "close", "start", "stop", "load", "save", "trig", "event", "setqtmevent"}
NEED_CONTROL = "You must be master to issue this command"
# The events of a new measurement: the frames after them are numbered from 1, timestamps from 0.
NUMBERING_EVENTS = frozenset({Event.EventConnected, Event.EventCaptureStarted, Event.EventRTfromFileStarted})


class RemoteControl:
    """``master``: the client in control (None: no one); ``state``: the last event that set it."""

    def __init__(self, measurement: Measurement, capture: Capture, clients: set[Client], password: str | None) -> None:
        self._measurement = measurement
        self._capture = capture
        self._clients = clients
        self._password = password
        self.master: Client | None = None
        self.state = Event.EventConnected
        self._timers: set[asyncio.TimerHandle] = set()

    def take(self, client: Client, args: list[str]) -> None:
        """TakeControl [password]."""
        if self.master is client:
            client.send(codec.command("You are already master"))
        elif self.master is not None:
            client.send(codec.error("The client at {} is already master".format(self.master.host)))
        elif self._password is not None and (args[0] if args else "") != self._password:
            client.send(codec.error("Wrong or missing password"))
        else:
            self.master = client
            client.send(codec.command("You are now master"))

    def release(self, client: Client, args: list[str]) -> None:
        """ReleaseControl."""
        if self.master is client:
            self.master = None
            client.send(codec.command("You are now a regular client"))
        else:
            client.send(codec.command("You are already a regular client"))

    def forget(self, client: Client) -> None:
        """The client has gone: it is master no more."""
        if self.master is client:
            self.master = None

    def command(self, client: Client, name: str, argument: str) -> None:
        """A command that needs control: the measurement answers, its events follow the reply."""
        if self.master is not client:
            client.send(codec.error(NEED_CONTROL))
            return
        try:
            reply, events = self._measurement.command(name, argument, self._capture.frame_number)
        except CommandRefused as refused:
            client.send(codec.error(str(refused)))
            return
        client.send(codec.command(reply))
        self._follow(events)

    def new_measurement(self) -> None:
        """Stop (if running), New and Start without a client (see QtmServer.new_measurement)."""
        events: list[Event] = []
        for name in ("stop", "new", "start"):
            try:
                events += self._measurement.command(name, "", self._capture.frame_number)[1]
            except CommandRefused:  # Stop with nothing running, New in preview: QTM's answer, no event
                pass
        self._follow(events)

    def emit_event(self, value: Event) -> None:
        """A QTM state change (capture started/stopped, ...): sent to every client, kept for GetState."""
        if value not in (Event.EventQTMShuttingDown, Event.EventCaptureSaved, Event.EventCameraSettingsChanged):
            self.state = value
        packet = codec.event(value)
        for client in list(self._clients):
            client.send(packet)

    def cancel_events(self) -> None:
        """Drop the events still to follow their commands."""
        for timer in self._timers:
            timer.cancel()
        self._timers.clear()

    def _follow(self, events: list[Event]) -> None:
        """A command's events, EVENT_DELAY_S apart after its reply; a new measurement numbers frames afresh."""
        if NUMBERING_EVENTS.intersection(events):  # nothing captured before it is streamed after it
            self._capture.restart()
        loop = asyncio.get_running_loop()
        for k, value in enumerate(events, start=1):
            timer = loop.call_later(EVENT_DELAY_S * k, self._timed_event, value)
            self._timers.add(timer)

    def _timed_event(self, value: Event) -> None:
        self._timers = {t for t in self._timers if not t.cancelled() and t.when() > asyncio.get_running_loop().time()}
        self.emit_event(value)
