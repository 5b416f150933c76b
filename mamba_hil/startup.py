"""Why a command cannot start, as one line that names the thing and what to do (exit status 2).

The checks run before anything is opened (a run folder, a bus, a session), so a refused start
leaves nothing behind; the driver errors that only show when a bus or a port is opened are turned
into the same kind of line by the command (``can_unavailable``, ``port_unavailable``).
"""

from __future__ import annotations

import errno
import json
import shutil
import socket
import subprocess
import tempfile
from dataclasses import dataclass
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


# The transmit queue the unit file sets (tools/systemd/mamba-hil.service) and the check suggests: room for a
# tick's references several times over, so that the control loop never waits on the queue.
SUGGESTED_TXQUEUELEN = 64


@dataclass(frozen=True)
class CanLink:
    """What ``ip -details -json link show dev NAME`` says of a network interface (the facts ``run`` judges)."""

    name: str
    kind: str | None  # linkinfo.info_kind: "can" (a controller), "vcan", ... (None: not said)
    link_type: str | None  # "can" for every CAN interface, "loopback", "ether", ...
    up: bool
    txqueuelen: int | None
    state: str | None = None  # CAN controller state: ERROR-ACTIVE, ERROR-WARNING, ERROR-PASSIVE, BUS-OFF, STOPPED
    bitrate: int | None = None
    restart_ms: int | None = None

    @classmethod
    def from_ip_json(cls, text: str) -> CanLink:
        """ValueError when ``text`` is not what ip prints for one interface."""
        try:
            (link,) = json.loads(text)
            info = link.get("linkinfo") or {}
            data = info.get("info_data") or {}
            return cls(name=str(link["ifname"]), kind=info.get("info_kind"), link_type=link.get("link_type"),
                       up="UP" in link.get("flags", ()),
                       txqueuelen=link.get("txqlen"), state=data.get("state"),
                       bitrate=(data.get("bittiming") or {}).get("bitrate"), restart_ms=data.get("restart_ms"))
        except (ValueError, TypeError, KeyError, AttributeError) as exc:
            raise ValueError(f"unexpected output of ip -details -json link show: {exc}") from None


def read_can_link(name: str) -> CanLink | None:
    """The interface's facts from ``ip -details -json link show``; None where that cannot tell (no ``ip``, no such
    interface: opening the bus then says what is wrong)."""
    ip = shutil.which("ip") or next((p for p in ("/sbin/ip", "/usr/sbin/ip") if Path(p).exists()), None)
    if ip is None:
        return None
    try:
        done = subprocess.run([ip, "-details", "-json", "link", "show", "dev", name], capture_output=True,
                              text=True, timeout=10, check=False)
        return CanLink.from_ip_json(done.stdout) if done.returncode == 0 else None
    except (OSError, subprocess.TimeoutExpired, ValueError):
        return None


def can_link_problem(link: CanLink, bitrate: int, frames_per_tick: int) -> str | None:
    """Why the daemon cannot drive the robot over ``link`` (one line naming the fix), or None.

    A real controller (``can``) must be up and not bus-off or stopped, run at the lab's bit rate, and queue a
    tick's references at once: pacing them into a shorter queue takes sleeps of a frame's time in the control
    loop, which a loaded computer overshoots by milliseconds. vcan has no bit rate and no queue that fills
    (its transmit hands each frame straight back): only its being up counts.
    """
    name = link.name
    setup = f"sudo ip link set {name} down && sudo ip link set {name} type can bitrate {bitrate} restart-ms 100 && " \
            f"sudo ip link set {name} txqueuelen {max(SUGGESTED_TXQUEUELEN, frames_per_tick)} up"
    if link.link_type not in (None, "can"):
        return f"{name} is not a CAN interface (ip says {link.link_type}): choose the robot's with --can-channel"
    if not link.up:
        return f"CAN interface {name} is down: " + (f"sudo ip link set up {name}" if link.kind == "vcan" else setup)
    if link.kind != "can":
        return None
    if link.state in ("BUS-OFF", "STOPPED"):
        return f"CAN interface {name} is {link.state.lower()}: restart it ({setup})"
    if link.bitrate is not None and link.bitrate != bitrate:
        return f"CAN interface {name} runs at {link.bitrate} bit/s, the lab file at {bitrate}: {setup} (or fix can.bitrate)"
    if link.txqueuelen is not None and link.txqueuelen < frames_per_tick:
        return (f"CAN interface {name} queues {link.txqueuelen} frames, a tick sends {frames_per_tick}: "
                f"sudo ip link set {name} txqueuelen {max(SUGGESTED_TXQUEUELEN, frames_per_tick)}")
    return None


def check_can_interface(name: str, bitrate: int, frames_per_tick: int) -> list[str]:
    """Refuse (StartupError) an interface the daemon cannot work with; the warnings for one it can."""
    link = read_can_link(name)
    if link is None:
        return []
    problem = can_link_problem(link, bitrate, frames_per_tick)
    if problem is not None:
        raise StartupError(problem)
    if link.kind == "can" and link.restart_ms == 0:
        return [f"CAN interface {name} has restart-ms 0: after a bus-off it stays off until restarted by hand "
                f"(sudo ip link set {name} type can restart-ms 100)"]
    return []
