"""A run's log records on a pipe: the operations and their framing, one definition for both ends.

The run's process sends a tick's operations at a time, as one batch: its length, then the pickled list.
Two processes read them: the log writer's (:mod:`mamba_hil.run_log.log_writer`), which writes the run's files,
and the live view's (:mod:`mamba_hil.processes.live_server`), which streams the same records to Foxglove.
"""

from __future__ import annotations

import enum
import pickle
import struct
from typing import BinaryIO

_LENGTH = struct.Struct("<I")


class Op(enum.IntEnum):
    RECORD = 0  # (RECORD, channel, data, t, derive): one checked and encoded message (derive: its Foxglove view too)
    FLUSH = 1  # put the records so far on disk as complete chunks
    CLOSE = 2  # (CLOSE, figures_dir): the run's log is complete; its figures go into figures_dir (None: none)
    CAN_LOG = 3  # (CAN_LOG, path, channel): open the CAN capture's file
    CAN_FRAMES = 4  # (CAN_FRAMES, frames): (timestamp, id, extended, data) tuples into it
    START = 5  # (START, start_epoch_ns): a run starts; its log times count from start_epoch_ns


def frame(ops: list[tuple]) -> bytes:
    """One batch, ready for the pipe."""
    payload = pickle.dumps(ops, protocol=pickle.HIGHEST_PROTOCOL)
    return _LENGTH.pack(len(payload)) + payload


def read(source: BinaryIO) -> list[tuple] | None:
    """The next batch; None at the end of the pipe, or where the sender died in the middle of one."""
    header = source.read(_LENGTH.size)
    if len(header) < _LENGTH.size:
        return None
    (size,) = _LENGTH.unpack(header)
    payload = source.read(size)
    if len(payload) < size:
        return None
    return pickle.loads(payload)  # noqa: S301 - our own pipe, from the process that started the reader
