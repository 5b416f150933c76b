"""Reading a run's ``run.mcap`` back: messages per channel, and numpy columns of their fields.

The file is read linearly, record by record, so a log cut short by a SIGKILL (no summary, no footer,
a half-written last chunk) still yields every complete chunk; ``RunLog.complete`` tells the two apart.

Any file may be handed to it (``mamba-hil plot`` reads what a user names), so what it reads is bounded
before it is read, and a file it will not read raises :class:`UnreadableLog` with one line that says why:
a path that is not a regular file (a FIFO would block for ever; it is opened without blocking and
checked), a record above :data:`RECORD_MAX_BYTES`, a chunk that says it expands beyond
:data:`CHUNK_MAX_BYTES` (the chunk record says so before it is decompressed; it is decompressed with
that bound, a chunk that expands beyond what it said is corrupt), chunks that expand to more than
:data:`EXPANSION_MAX` times the file, kept messages beyond :data:`KEPT_COST_MAX_BYTES`, or a kept message
that does not fit its channel's schema (:func:`mamba_hil.run_log.log_channels.schema_error`).
"""

from __future__ import annotations

import io
import json
import os
import stat
import struct
import zlib
from collections.abc import Collection, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import lz4.frame
import numpy as np
import zstandard
from mcap.exceptions import InvalidMagic, McapError

from mamba_hil.run_log import log_channels

LOG_NAME = "run.mcap"

MAGIC = b"\x89MCAP0\r\n"
RECORD_MAX_BYTES = 64 << 20  # a record as stored (a compressed chunk, an attachment); ours: ~256 kB chunks
CHUNK_MAX_BYTES = 64 << 20  # a chunk's records once decompressed
EXPANSION_MAX = 64  # the chunks' records at most this many times the file (ours: ~4 times), plus a chunk
MESSAGE_MAX_BYTES = 4 << 20  # a kept message (a run's largest, /mission: a few kB)
# What the kept messages may cost decoded, estimated from their size (a decoded message costs at most
# ~8 bytes a byte of JSON, plus its dict; measured: ~3.4 for a run's): a real run's figure channels
# reach it after ~1 h. With one chunk in memory, a read stays well below 1 GB.
KEPT_COST_MAX_BYTES = 512 << 20
_COST_PER_BYTE, _COST_PER_MESSAGE = 8, 160

_OP_HEADER, _OP_FOOTER, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_METADATA = 0x01, 0x02, 0x04, 0x05, 0x06, 0x0C
_RECORD = struct.Struct("<BQ")
_MESSAGE = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time; then the data
_CHUNK = struct.Struct("<QQQII")  # start, end, uncompressed size, uncompressed crc, compression's length


class UnreadableLog(McapError):
    """A file that is not read (see the module's docstring); its text is one line naming the file."""


class _Corrupt(Exception):
    """A record that does not parse: reading stops there, as at a file cut short."""


@dataclass
class RunLog:
    """The messages of one run, per channel in the order they were written."""

    path: Path
    messages: dict[str, list[dict[str, Any]]]
    complete: bool  # the file was closed properly (footer present)
    undecodable: int = 0  # messages that were not valid JSON objects
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)  # the file's Metadata records, by name
    _columns: dict[tuple[str, str], np.ndarray] = field(default_factory=dict, repr=False)

    def channel(self, name: str) -> list[dict[str, Any]]:
        return self.messages.get(name, [])

    def count(self, name: str) -> int:
        return len(self.messages.get(name, ()))

    @property
    def counts(self) -> dict[str, int]:
        return {name: len(msgs) for name, msgs in self.messages.items()}

    @property
    def mission(self) -> dict[str, Any] | None:
        msgs = self.messages.get(log_channels.MISSION)
        return msgs[0] if msgs else None

    def column(self, channel: str, key: str) -> np.ndarray:
        """One field of every message on ``channel`` as an array (see :func:`to_array`)."""
        cached = self._columns.get((channel, key))
        if cached is None:
            cached = to_array([m.get(key) for m in self.channel(channel)])
            self._columns[(channel, key)] = cached
        return cached

    def columns(self, channel: str) -> dict[str, np.ndarray]:
        """Every field of ``channel`` (the union of the keys of its messages) as arrays."""
        keys: dict[str, None] = {}
        for message in self.channel(channel):
            keys.update(dict.fromkeys(message))
        return {key: self.column(channel, key) for key in keys}


def to_array(values: list[Any]) -> np.ndarray:
    """Numbers and nulls -> float (null = NaN); booleans -> bool; lists of numbers -> 2-D float;
    anything else (strings, mixed) -> object."""
    if not values:
        return np.zeros(0)
    if all(isinstance(v, bool) for v in values):
        return np.array(values, dtype=bool)
    if all(v is None or (isinstance(v, (int, float)) and not isinstance(v, bool)) for v in values):
        return np.array([np.nan if v is None else v for v in values], dtype=float)
    if all(isinstance(v, list) for v in values):
        try:
            return np.array(values, dtype=float)
        except (TypeError, ValueError):
            pass
    out = np.empty(len(values), dtype=object)
    out[:] = values
    return out


def log_path(run_dir_or_mcap: Path | str) -> Path:
    """The MCAP file of a run folder, or the path itself if it names a file."""
    path = Path(run_dir_or_mcap)
    return path / LOG_NAME if path.is_dir() else path


def load(run_dir_or_mcap: Path | str, channels: Collection[str] | None = None) -> RunLog:
    """Read a run log's own channels (:data:`mamba_hil.run_log.log_channels.CHANNELS`, or only ``channels``:
    the others, e.g. the Foxglove view, are not decoded) and its metadata. Raises FileNotFoundError (or
    another OSError), InvalidMagic if the file is not MCAP, or UnreadableLog (see the module's
    docstring), which is an McapError, as is a file without even an MCAP header (killed before its first
    flush)."""
    path = log_path(run_dir_or_mcap)
    reader = _Reader(path, log_channels.CHANNELS if channels is None else channels)
    with _open_regular(path) as stream:
        reader.read(stream)
    if not reader.started:
        raise McapError(f"{path}: no MCAP header (empty, or not an MCAP file)")
    return RunLog(path=path, messages=reader.messages, complete=reader.complete, undecodable=reader.undecodable,
                  metadata=reader.metadata)


def _open_regular(path: Path) -> BinaryIO:
    """``path`` opened for reading if it is a regular file: opening a FIFO without O_NONBLOCK waits for a
    writer for ever, a device has no end."""
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | getattr(os, "O_CLOEXEC", 0))
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            kind = "a directory" if stat.S_ISDIR(mode) else "a FIFO" if stat.S_ISFIFO(mode) else "a device or socket"
            raise UnreadableLog(f"{path}: not a regular file ({kind})")
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


class _Reader:
    """One reading of a file: the records in order, each bounded before it is read."""

    def __init__(self, path: Path, channels: Collection[str]) -> None:
        self.path = path
        self.channels = channels
        self.topics: dict[int, str] = {}
        self.messages: dict[str, list[dict[str, Any]]] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self.complete = self.started = False
        self.undecodable = 0
        self._checks = {name: log_channels.VALIDATORS[name] for name in channels if name in log_channels.VALIDATORS}
        self._cost = 0
        self._expanded = 0
        self._expansion_max = 0

    def refuse(self, why: str) -> UnreadableLog:
        return UnreadableLog(f"{self.path}: {why}")

    def read(self, stream: BinaryIO) -> None:
        self._expansion_max = EXPANSION_MAX * os.fstat(stream.fileno()).st_size + CHUNK_MAX_BYTES
        magic = stream.read(len(MAGIC))
        if magic != MAGIC:
            if MAGIC.startswith(magic):  # empty, or cut inside the magic: a log killed before its first flush
                return
            raise InvalidMagic(magic)
        try:
            for opcode, body in self._records(stream):
                if opcode == _OP_HEADER:
                    self.started = True
                elif opcode == _OP_FOOTER:  # complete with the closing magic after it, as MCAP ends a file
                    self.complete = stream.read(len(MAGIC)) == MAGIC
                    return
                elif opcode == _OP_CHUNK:
                    for inner_op, inner in _inner_records(self._decompress(body)):
                        self._take(inner_op, inner)
                else:
                    self._take(opcode, body)
        except _Corrupt:  # a record cut short or damaged: what came before it is the log
            pass

    def _records(self, stream: BinaryIO) -> Iterator[tuple[int, memoryview]]:
        while True:
            head = stream.read(_RECORD.size)
            if len(head) < _RECORD.size:
                return  # the end of a file cut short
            opcode, length = _RECORD.unpack(head)
            if length > RECORD_MAX_BYTES:
                raise self.refuse(f"a record of {length} bytes (opcode {opcode:#x}), above the limit of "
                                  f"{RECORD_MAX_BYTES} bytes")
            body = stream.read(length)
            if len(body) < length:
                return
            yield opcode, memoryview(body)

    def _decompress(self, body: memoryview) -> memoryview:
        try:
            _, _, size, crc, name_length = _CHUNK.unpack_from(body)
            at = _CHUNK.size
            compression = bytes(body[at:at + name_length]).decode()
            at += name_length
            (data_length,) = struct.unpack_from("<Q", body, at)
            at += 8
        except (struct.error, UnicodeDecodeError):
            raise _Corrupt from None
        data = body[at:at + data_length]
        if len(data) != data_length:
            raise _Corrupt
        if size > CHUNK_MAX_BYTES:
            raise self.refuse(f"a chunk that says it expands to {size} bytes, above the limit of "
                              f"{CHUNK_MAX_BYTES} bytes")
        self._expanded += size
        if self._expanded > self._expansion_max:
            raise self.refuse(f"chunks that expand to more than {EXPANSION_MAX} times the file")
        try:
            if compression == "":
                records = bytes(data)
            elif compression == "lz4":
                records = lz4.frame.LZ4FrameDecompressor().decompress(data, max_length=size + 1)
            elif compression == "zstd":
                with zstandard.ZstdDecompressor().stream_reader(data, read_across_frames=True) as reader:
                    records = reader.read(size + 1)
            else:
                raise self.refuse(f"a chunk compressed with {compression!r} (not lz4, zstd or none)")
        except (RuntimeError, ValueError, zstandard.ZstdError):  # lz4's and zstd's errors: damaged data
            raise _Corrupt from None
        if len(records) != size or (crc != 0 and zlib.crc32(records) != crc):
            raise _Corrupt  # cut short, damaged, or not what it said
        return memoryview(records)

    def _take(self, opcode: int, body: memoryview) -> None:
        if opcode == _OP_MESSAGE:
            self._message(body)
        elif opcode == _OP_CHANNEL:
            try:
                channel_id, _, topic_length = struct.unpack_from("<HHI", body)
                self.topics[channel_id] = bytes(body[8:8 + topic_length]).decode()
            except (struct.error, UnicodeDecodeError):
                raise _Corrupt from None
        elif opcode == _OP_METADATA:
            self._metadata(body)

    def _message(self, body: memoryview) -> None:
        if len(body) < _MESSAGE.size:
            raise _Corrupt
        channel_id = _MESSAGE.unpack_from(body)[0]
        topic = self.topics.get(channel_id)
        if topic is None:
            self.undecodable += 1
            return
        if topic not in self.channels:
            return
        data = body[_MESSAGE.size:]
        if len(data) > MESSAGE_MAX_BYTES:
            raise self.refuse(f"a {topic} message of {len(data)} bytes, above the limit of {MESSAGE_MAX_BYTES} bytes")
        self._cost += _COST_PER_BYTE * len(data) + _COST_PER_MESSAGE
        if self._cost > KEPT_COST_MAX_BYTES:
            raise self.refuse(f"more messages than it reads at once (about {KEPT_COST_MAX_BYTES >> 20} MB of them "
                              f"decoded, ~1 h of a run's {', '.join(sorted(self.channels))})")
        try:
            message = json.loads(bytes(data))
        except (ValueError, UnicodeDecodeError, RecursionError):
            message = None
        if not isinstance(message, dict):
            self.undecodable += 1
            return
        validator = self._checks.get(topic)
        if validator is not None and (why := log_channels.schema_error(validator, message)) is not None:
            number = len(self.messages.get(topic, ())) + 1
            raise self.refuse(f"{topic} message {number} does not fit the channel's schema: {why}")
        self.messages.setdefault(topic, []).append(message)

    def _metadata(self, body: memoryview) -> None:
        stream = io.BytesIO(body)
        try:
            name = _string(stream)
            (length,) = struct.unpack("<I", _exactly(stream, 4))
            end = stream.tell() + length
            entries: dict[str, str] = {}
            while stream.tell() < end:
                key = _string(stream)
                entries[key] = _string(stream)
        except (struct.error, UnicodeDecodeError):
            raise _Corrupt from None
        self.metadata[name] = entries


def _exactly(stream: io.BytesIO, n: int) -> bytes:
    data = stream.read(n)
    if len(data) != n:
        raise _Corrupt
    return data


def _string(stream: io.BytesIO) -> str:
    (length,) = struct.unpack("<I", _exactly(stream, 4))
    return _exactly(stream, length).decode()


def _inner_records(records: memoryview) -> Iterator[tuple[int, memoryview]]:
    """The records of a decompressed chunk, one at a time."""
    at = 0
    while at < len(records):
        if len(records) - at < _RECORD.size:
            raise _Corrupt
        opcode, length = _RECORD.unpack_from(records, at)
        at += _RECORD.size
        if length > len(records) - at:
            raise _Corrupt
        yield opcode, records[at:at + length]
        at += length
