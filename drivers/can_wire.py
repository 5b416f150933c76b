"""Facts of the classic CAN wire and of SocketCAN that more than one driver needs: frame lengths, the
error-frame classes (``linux/can/error.h``) and the default transmit queue of a Linux CAN interface."""

from __future__ import annotations

import errno
import os

import can

# Linux's can_setup() (drivers/net/can/dev/dev.c) gives every CAN interface a transmit queue of 10 frames.
LINUX_CAN_TXQUEUELEN = 10

# linux/can/error.h: the class bits of an error frame's ID (python-can's ``arbitration_id`` of a message with
# ``is_error_frame``; the kernel sets CAN_ERR_FLAG, which python-can takes off).
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_LOSTARB = 0x002
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_TRX = 0x010
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100
ERROR_CLASSES = {
    CAN_ERR_TX_TIMEOUT: "tx timeout", CAN_ERR_LOSTARB: "lost arbitration", CAN_ERR_CRTL: "controller problem",
    CAN_ERR_PROT: "protocol violation", CAN_ERR_TRX: "transceiver status", CAN_ERR_ACK: "no ACK",
    CAN_ERR_BUSOFF: "bus off", CAN_ERR_BUSERROR: "bus error", CAN_ERR_RESTARTED: "restarted",
}


def error_classes(msg: can.Message) -> list[str]:
    """The error classes an error frame reports, by name (``linux/can/error.h``)."""
    return [name for bit, name in ERROR_CLASSES.items() if msg.arbitration_id & bit]


def transmit_queue_full() -> can.CanOperationError:
    """What python-can's socketcan raises when the interface's queue refuses a frame (``send`` -> ENOBUFS)."""
    return can.CanOperationError(f"Failed to transmit: {os.strerror(errno.ENOBUFS)}", errno.ENOBUFS)


def frame_bits_worst_case(dlc: int, extended: bool = False) -> int:
    """Bits on the wire of one classic CAN data frame with worst-case bit stuffing, the 3-bit intermission included.

    Davis et al. (2007): g + 8n + 13 + floor((g + 8n - 1) / 4), with g = 34 (11-bit ID) or 54
    (29-bit ID) stuffable header bits; the 13 are CRC delimiter, ACK, EOF and the 3-bit intermission.
    Without stuffing a standard 8-byte frame is g + 64 + 13 = 111 bits.
    """
    if not 0 <= dlc <= 8:
        raise ValueError(f"classic CAN carries 0..8 data bytes, not {dlc}")
    g = 54 if extended else 34
    return g + 8 * dlc + 13 + (g + 8 * dlc - 1) // 4
