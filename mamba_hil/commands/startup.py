"""Why a command cannot start, as one line that names the thing and what to do (exit status 2).

The checks run before anything is opened (a run folder, a bus, a session), so a refused start
leaves nothing behind; the driver errors that only show when a bus or a port is opened are turned
into the same kind of line by the command (``can_unavailable``, ``port_unavailable``).
"""

from __future__ import annotations

import errno
import socket
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from drivers.can_endpoint import CanBusError


class StartupError(Exception):
    """A command cannot start; ``str()`` is one line for the user (``mamba_hil.cli`` prints it, exit 2)."""


def check_writable_dir(path: Path, what: str, option: str) -> None:
    """``path`` exists as a directory (created if need be) in which this process can create files."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as exc:
        raise StartupError(f"cannot write {what} to {path}: {exc.strerror or exc}: "
                           f"choose another {option} or fix its permissions") from None


def check_resolvable(host: str, what: str, option: str) -> None:
    """``host`` is an address or a name this machine can resolve."""
    try:
        socket.getaddrinfo(host, None)
    except (socket.gaierror, UnicodeError) as exc:
        reason = exc.strerror if isinstance(exc, socket.gaierror) else str(exc)
        raise StartupError(f"{what} {host!r} cannot be resolved ({reason}): check {option}") from None


def can_unavailable(exc: CanBusError) -> StartupError:
    """The line for a CAN bus that cannot start: what to do about a missing interface, else the driver's line."""
    from drivers.can_endpoint import CanInterfaceMissing  # python-can: only for the commands that open a bus

    if not isinstance(exc, CanInterfaceMissing):
        return StartupError(str(exc))
    channel, interface = exc.channel.channel, exc.channel.interface
    return StartupError(
        f"CAN interface {channel} ({interface}) cannot be opened ({exc.reason}): bring it up "
        f"(a virtual one: sudo ip link add dev {channel} type vcan && sudo ip link set up {channel}), "
        "choose another with --can-channel, or run the simulated robot in-process with run --with-sim")


def port_unavailable(what: str, where: str, exc: BaseException, option: str) -> StartupError:
    in_use = isinstance(exc, OSError) and exc.errno == errno.EADDRINUSE or "in use" in str(exc)
    reason = "the port is in use by another process" if in_use else " ".join(str(exc).split())[:200]
    return StartupError(f"{what} cannot listen on {where}: {reason}: stop that process or choose another {option}")
