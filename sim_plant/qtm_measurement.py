"""The emulated QTM's measurement: what New, Close, Start, Stop, Trig, Load, Save and SetQTMEvent do.

A small state machine with QTM's reply texts and the events each command causes, in QTM's order
(the server sends them after the reply). Frames stream while a measurement is open (preview,
waiting for the trigger, capturing, or a file playing "RT from file"); a capture records the head
body's measured poses, and Save writes them, as JSON, inside ``sim.mocap.server.save_dir`` only
(default ``qtm-measurements`` under the working directory, beside ``runs/``).
Load accepts any name: the emulator plays its simulation as if from that file.
"""

from __future__ import annotations

import enum
import json
import os
from pathlib import Path

from drivers.qtm_wire import QRTEvent as Event
from mamba_core.config.scenario import QtmServerSim

FILE_FORMAT = "mamba-hil emulated QTM measurement 1"
CAPTURE_TIME_S = 3600.0  # General/Capture_Time: a capture records at most this long
MAX_LABEL = 64  # characters of a SetQTMEvent label


class State(enum.Enum):
    NONE = "no measurement open"
    PREVIEW = "real-time preview"
    WAITING_FOR_TRIGGER = "waiting for trigger"
    CAPTURING = "capturing"
    CAPTURED = "capture stopped"
    FILE = "file loaded"
    PLAYING = "RT from file"


STREAMING = {State.PREVIEW, State.WAITING_FOR_TRIGGER, State.CAPTURING, State.PLAYING}
RUNNING = {State.WAITING_FOR_TRIGGER, State.CAPTURING, State.PLAYING}


class CommandRefused(Exception):
    """QTM answers the command with an Error packet of this text."""


def _file_name(argument: str) -> str:
    name = argument.strip()
    if len(name) >= 2 and name[0] == name[-1] == '"':  # the C++ SDK quotes file names
        name = name[1:-1]
    if not name or any(ord(ch) < 32 for ch in name):
        raise CommandRefused("Parse error")
    return name


class Measurement:
    def __init__(self, settings: QtmServerSim, *, capture_rate_hz: float) -> None:
        self._settings = settings
        self._max_frames = int(CAPTURE_TIME_S * capture_rate_hz)
        self._capture_rate_hz = capture_rate_hz
        self.state = State.PREVIEW
        self.loaded: str | None = None
        self.saved: list[Path] = []
        self._frames: list[list] = []
        self._events: list[dict] = []

    @property
    def streams(self) -> bool:
        return self.state in STREAMING

    def record(self, frame: int, pose: tuple[float, float, float, float] | None) -> None:
        """One capture frame's measured world pose (None: not tracked), kept while capturing."""
        if self.state is State.CAPTURING and len(self._frames) < self._max_frames:
            self._frames.append([frame, *(pose if pose is not None else (None,) * 4)])

    def command(self, name: str, argument: str, frame: int) -> tuple[str, list[Event]]:
        """The reply text and the events that follow, or CommandRefused with QTM's error text."""
        if name in ("event", "setqtmevent"):
            return self._event(argument, frame)
        return getattr(self, f"_{name}")(argument)

    def _new(self, argument: str) -> tuple[str, list[Event]]:
        if self.state is State.PREVIEW:
            return "Already connected", []
        if self.state in RUNNING:
            raise CommandRefused("Measurement is already running")
        self.state, self.loaded = State.PREVIEW, None
        return "Creating new connection", [Event.EventConnected]

    def _close(self, argument: str) -> tuple[str, list[Event]]:
        if self.state is State.NONE:
            return "No connection to close", []
        if self.state in RUNNING:
            raise CommandRefused("Measurement is running: stop it first")
        reply = "Closing connection" if self.state is State.PREVIEW else "Closing file"
        self.state, self.loaded = State.NONE, None
        return reply, [Event.EventConnectionClosed]

    def _start(self, argument: str) -> tuple[str, list[Event]]:
        if argument.strip().lower() == "rtfromfile":
            if self.state is State.PLAYING:
                raise CommandRefused("RT from file already running")
            if self.state is not State.FILE:
                raise CommandRefused("No file loaded: RT from file needs a measurement loaded with Load")
            self.state = State.PLAYING
            return "Starting RT from file", [Event.EventRTfromFileStarted]
        if argument.strip():
            raise CommandRefused("Parse error")
        if self.state in RUNNING:
            raise CommandRefused("Measurement is already running")
        if self.state is not State.PREVIEW:
            raise CommandRefused("No connection: start a new measurement with New first")
        self._frames, self._events = [], []
        if self._settings.start_on_trigger:
            self.state = State.WAITING_FOR_TRIGGER
            return "Starting measurement", [Event.EventWaitingForTrigger]
        self.state = State.CAPTURING
        return "Starting measurement", [Event.EventCaptureStarted]

    def _trig(self, argument: str) -> tuple[str, list[Event]]:
        if self.state is State.WAITING_FOR_TRIGGER:
            self.state = State.CAPTURING
            return "Trig ok", [Event.EventCaptureStarted]
        return "Trig ok", []

    def _stop(self, argument: str) -> tuple[str, list[Event]]:
        if self.state is State.PLAYING:
            self.state = State.FILE
            return "Stopping measurement", [Event.EventRTfromFileStopped]
        if self.state in (State.CAPTURING, State.WAITING_FOR_TRIGGER):
            self.state = State.CAPTURED
            return "Stopping measurement", [Event.EventCaptureStopped]
        raise CommandRefused("No measurement is running")

    def _load(self, argument: str) -> tuple[str, list[Event]]:
        name = _file_name(argument)
        if self.state in RUNNING:
            raise CommandRefused("Measurement is running: stop it first")
        events = [Event.EventConnectionClosed] if self.state is not State.NONE else []
        self.state, self.loaded = State.FILE, name
        return "Measurement loaded", events

    def _save(self, argument: str) -> tuple[str, list[Event]]:
        text = argument.strip()
        overwrite = text.lower().endswith(" overwrite")
        if overwrite:
            text = text[: -len(" overwrite")]
        if self.state is not State.CAPTURED:
            raise CommandRefused("No captured measurement to save")
        target = self._save_path(_file_name(text))
        renamed = not overwrite and target.exists()
        if renamed:
            target = _free_name(target)
        target.parent.mkdir(parents=True, exist_ok=True)
        temporary = target.with_name(target.name + ".part")
        temporary.write_text(json.dumps({
            "format": FILE_FORMAT, "capture_rate_hz": self._capture_rate_hz,
            "columns": ["frame", "x_m", "y_m", "z_m", "heading_rad"], "frames": self._frames,
            "events": self._events,
        }))
        os.replace(temporary, target)
        self.saved.append(target)
        reply = f"Measurement saved as '{target.name}'" if renamed else "Measurement saved"
        return reply, [Event.EventCaptureSaved]

    def _event(self, argument: str, frame: int) -> tuple[str, list[Event]]:
        label = argument.strip() or "Manual event"
        if len(label) > MAX_LABEL:
            raise CommandRefused("Event label too long")
        if self.state is not State.CAPTURING:
            raise CommandRefused("Events can only be set while capturing")
        self._events.append({"frame": frame, "label": label})
        return "Event set", []

    def _save_path(self, name: str) -> Path:
        """``name`` inside the configured directory; anything that resolves outside it is refused."""
        if self._settings.save_dir is None:
            raise CommandRefused("Saving is off in the emulator (sim.mocap.server.save_dir: null)")
        root = Path(self._settings.save_dir).resolve()
        target = (root / name).resolve()
        if target == root or not target.is_relative_to(root):
            raise CommandRefused("Save path outside the emulator's save directory")
        return target


def _free_name(path: Path) -> Path:
    for k in range(2, 10_000):
        candidate = path.with_name(f"{path.stem} ({k}){path.suffix}")
        if not candidate.exists():
            return candidate
    raise CommandRefused("No free file name")
