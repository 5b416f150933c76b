"""The run recorder: every message of a run into one MCAP file: the project's channels (JSON messages,
JSON Schemas) and their Foxglove view (:mod:`mamba_hil.foxglove_view`: foxglove-sdk's well-known
schemas, protobuf).

The file stays readable if the process is killed: :meth:`RunRecorder.flush_if_due` closes the chunk
in progress and hands it to the OS at least every ``flush_interval_s`` of wall time, so a SIGKILL
loses at most that much. A message that does not fit its channel's schema is not written; a
``/faults`` entry says why instead, so bad data never stops a run.
"""

from __future__ import annotations

import contextlib
import json
import math
import threading
from pathlib import Path
from typing import Any

import numpy as np
import orjson
from mcap.writer import CompressionType, Writer

from mamba_hil import foxglove_view
from mamba_hil.run_log import log_channels
from mamba_hil.run_log.log_channels import FAULTS
from mamba_hil.timebase import LOCKSTEP_START_EPOCH_NS, epoch_ns
from mamba_vocabulary import FaultKind

# Chunks are closed by the flush timer in real time; this bounds them in lockstep runs.
CHUNK_SIZE_BYTES = 256 * 1024
FLUSH_INTERVAL_S = 0.5


def _to_json(value: Any) -> Any:
    """JSON fallback for numpy values."""
    if isinstance(value, (np.ndarray, np.generic)):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


_encode = json.JSONEncoder(allow_nan=False, separators=(",", ":"), default=_to_json).encode
_ORJSON_OPTIONS = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_PASSTHROUGH_DATACLASS | orjson.OPT_PASSTHROUGH_DATETIME


def encode_json(message: dict[str, Any]) -> bytes:
    """A message as the log stores it: compact JSON, numpy values as plain numbers and lists.

    ValueError for NaN or an infinity, TypeError for a value JSON cannot hold. orjson encodes (the
    standard library's encoder costs ten times as much); it writes NaN as null, so output with a null
    in it is checked by the standard encoder, which also takes what orjson refuses (e.g. huge integers).
    """
    try:
        data = orjson.dumps(message, default=_to_json, option=_ORJSON_OPTIONS)
    except TypeError:
        return _encode(message).encode()
    if b"null" in data:
        _encode(message)  # ValueError for a non-finite number; a plain None passes
    return data


class CheckedChannels:
    """The checking half of a recorder: each message against its channel's schema, then encoded; a
    refused one becomes a ``/faults`` entry saying why. Subclasses store the records (:meth:`_add`).

    ``rejected`` counts the refused messages. Safe to call from several threads; never call it from a
    signal handler (set a flag there instead: a handler that interrupts a write and waits for the
    recorder would deadlock).
    """

    def __init__(self) -> None:
        self._checks = {name: log_channels.compile_checks(schema) for name, schema in log_channels.SCHEMAS.items()}
        self.rejected = 0
        self._last_t = 0.0
        self._closed = False
        self._lock = threading.Lock()

    def write(self, channel: str, message: dict[str, Any], t: float) -> bool:
        """Record ``message`` on ``channel`` at control time ``t`` (s). False if it was refused."""
        with self._lock:
            return self._write(channel, message, t)

    def _write(self, channel: str, message: dict[str, Any], t: float) -> bool:
        if self._closed:
            return False
        checks = self._checks.get(channel)
        if checks is None:
            return self._reject(channel, f"unknown channel {channel!r}")
        try:
            t = float(t)
        except (TypeError, ValueError):
            t = math.nan
        if not math.isfinite(t) or t < 0.0:
            return self._reject(channel, "bad time t (must be finite and >= 0)")
        problem = log_channels.check_message(checks, message)
        if problem is None:
            try:
                data = encode_json(message)
            except (TypeError, ValueError) as exc:  # NaN/inf, or a value JSON cannot hold
                problem = str(exc)
        if problem is not None:
            return self._reject(channel, problem, t)
        self._add(channel, data, t)
        self._last_t = max(self._last_t, t)
        return True

    def _reject(self, channel: str, problem: str, t: float | None = None) -> bool:
        self.rejected += 1
        when = self._last_t if t is None else t
        fault = {
            "t": when,
            "kind": FaultKind.LOG_REJECTED,
            "severity": "warning",
            "node_id": None,
            "message": f"{channel}: {problem}"[:500],
        }
        self._add(FAULTS, encode_json(fault), when, derive=False)
        self._last_t = max(self._last_t, when)
        return False

    def _add(self, channel: str, data: bytes, t: float, derive: bool = True) -> None:
        """Store one checked record; ``derive``: whether its Foxglove view is derived (not for the
        ``/faults`` entry of a refused message)."""
        raise NotImplementedError


class RunRecorder(CheckedChannels):
    """Writes the channels of :mod:`mamba_hil.run_log.log_channels` into ``path``, in this process.

    Messages carry the run's control time ``t`` (s); each record's ``log_time`` is the Unix time
    ``start_epoch_ns + t`` (:class:`mamba_hil.timebase.TimeBase`), so Foxglove shows the run's date.
    ``counts`` holds the number of messages written per channel.
    """

    def __init__(
        self,
        path: Path | str,
        flush_interval_s: float = FLUSH_INTERVAL_S,
        chunk_size: int = CHUNK_SIZE_BYTES,
        start_epoch_ns: int = LOCKSTEP_START_EPOCH_NS,
    ) -> None:
        super().__init__()
        self.path = Path(path)
        self.start_epoch_ns = start_epoch_ns
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.LZ4)
        self._writer.start(profile="", library="mamba-hil")
        self._channel_ids: dict[str, int] = {}
        for name, schema in log_channels.SCHEMAS.items():
            schema_id = self._writer.register_schema(
                name=schema["title"], encoding="jsonschema", data=json.dumps(schema).encode()
            )
            self._channel_ids[name] = self._writer.register_channel(
                topic=name, message_encoding="json", schema_id=schema_id
            )
        for topic, message_type in foxglove_view.SCHEMAS.items():
            fox = message_type.get_schema()
            schema_id = self._writer.register_schema(name=fox.name, encoding=fox.encoding, data=fox.data)
            self._channel_ids[topic] = self._writer.register_channel(
                topic=topic, message_encoding=fox.encoding, schema_id=schema_id
            )
        self.counts: dict[str, int] = dict.fromkeys(self._channel_ids, 0)
        self._flush_interval_s = flush_interval_s
        self._last_flush = -math.inf  # the first flush_if_due flushes and starts the timer

    def write_checked(self, channel: str, data: bytes, t: float) -> None:
        """Record a message that a :class:`CheckedChannels` has already checked and encoded."""
        with self._lock:
            if not self._closed:
                self._add(channel, data, t)
                self._last_t = max(self._last_t, t)

    def write_foxglove(self, topic: str, message: Any, t: float) -> None:
        """Record a message of :data:`mamba_hil.foxglove_view.SCHEMAS` (derived by the view from
        messages already checked here) at control time ``t``."""
        data = message.encode()
        with self._lock:
            if not self._closed:
                self._add(topic, data, t)

    def add_metadata(self, name: str, entries: dict[str, str]) -> None:
        """A Metadata record (name, key-value strings): what the file alone tells about the run."""
        with self._lock:
            if not self._closed:
                self._writer.add_metadata(name, entries)

    def add_attachment(self, name: str, media_type: str, data: bytes, create_time_ns: int = 0) -> None:
        """An Attachment record (a file carried in the log, e.g. the run's configuration)."""
        with self._lock:
            if not self._closed:
                self._writer.add_attachment(create_time=create_time_ns, log_time=self.start_epoch_ns, name=name,
                                            media_type=media_type, data=data)

    def flush_if_due(self, wall_now: float) -> None:
        """Put everything recorded so far on disk as complete chunks, if the last flush is old enough."""
        with self._lock:
            if not self._closed and wall_now - self._last_flush >= self._flush_interval_s:
                self._writer.flush()
                self._last_flush = wall_now

    def flush(self) -> None:
        """Put everything recorded so far on disk as complete chunks, now."""
        with self._lock:
            if not self._closed:
                self._writer.flush()

    def close(self) -> None:
        """Write the last chunk, the index and the summary; the file is then complete."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._writer.finish()
            finally:
                self._file.close()

    def abandon(self) -> None:
        """After a write failed (a full disk): stop writing and let go of the file as it is on disk, readable
        up to its last complete chunk."""
        with self._lock:
            self._closed = True
            with contextlib.suppress(OSError):  # the buffered rest cannot be written either
                self._file.close()

    def __enter__(self) -> "RunRecorder":
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _add(self, channel: str, data: bytes, t: float, derive: bool = True) -> None:
        stamp = epoch_ns(self.start_epoch_ns, t)
        sequence = self.counts[channel]
        self._writer.add_message(self._channel_ids[channel], stamp, data, stamp, sequence)
        self.counts[channel] = sequence + 1
