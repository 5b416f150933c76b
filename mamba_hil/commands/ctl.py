"""``mamba-hil ctl {arm,start,stop,abort,status,mission}``: command a running daemon over zenoh.

It connects to the daemon's zenoh listen endpoints from the lab file (they must name a fixed port)
with the lab's credentials. A command goes out as a zenoh query on ``<prefix>/cmd``; the daemon
answers whether its lifecycle took it. So ctl tells apart:

- accepted: the daemon's answer, exit 0 (``ExitCode.OK``);
- refused by the daemon (e.g. ``start`` while not armed), or dropped by its access control (the
  daemon is connected and serves commands, but no answer comes): exit 7 (``REFUSED``);
- no daemon: no zenoh session answers on the endpoints (not running, or our credentials were
  refused), or the one there serves no commands: exit 8 (``NO_DAEMON``).

``status`` prints the daemon's last status (its ``P/status`` queryable: during a run the latest 10 Hz
status, between the runs of a ``--persist`` daemon the state the last run ended in), or, from a daemon
that has not sent one yet, its next status telemetry.

``mission --path P.yaml --obstacles O.yaml`` (either or both) sends a new path (P.yaml's ``path`` section,
or the file itself as that section: ``waypoints: [...]``) and/or obstacle set (O.yaml's ``obstacles``
list, or the file itself as that list) as a query on ``<prefix>/mission`` under the same access control.
The daemon validates them as a scenario file (mamba_hil.mission_change) and answers at once: refused, with
the reason printed, exit 7; or accepted: it applies at the next safe point, never inside Mode 2, where it is
checked once more against where the robot and the obstacles are then (``/mission`` in run.mcap gets it
with the time it took effect). During a run ctl then waits (``--wait``, default 30 s) for that verdict in
the daemon's status and prints it: applied, exit 0; refused at its safe point, the reason printed, exit 7;
no safe point yet, one line saying so, exit 0.
"""

from __future__ import annotations

import argparse
import json
import socket
import sys
import threading
import time
import uuid
from pathlib import Path

import yaml

from mamba_core.config import load_lab, load_mission
from mamba_core.visible_text import visible
from mamba_hil.arguments import number
from mamba_hil.zenoh_session import check_lab
from mamba_vocabulary import Command, ExitCode, MissionVerdict, State

REPLY_TIMEOUT_S = 5.0
MAX_MISSION_FILE_BYTES = 48 * 1024  # a mission change's file: the wire takes at most 64 KiB of JSON
CONNECT_TIMEOUT_S = 10.0  # a loaded machine may take seconds to open the transport
VERDICT_WAIT_S = 30.0  # ctl mission: how long to wait for the verdict at the safe point by default
VERDICT_POLL_S = 0.2  # the daemon's status (10 Hz) asked this often meanwhile
IN_A_RUN = frozenset({State.WAIT, State.ARMED, State.RUNNING, State.STOPPING})  # a change waits for a safe point


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("ctl", help="send arm/start/stop/abort to a running daemon, or show its status",
                       description="Command a running daemon (mamba-hil run) over zenoh, on the lab file's "
                                   "zenoh.listen endpoints with its credentials, or show its status. "
                                   "Exit status: 0 accepted, 7 refused (by the daemon or its access control), "
                                   "2 config error, 8 no daemon reachable.")
    p.add_argument("action", choices=(*Command, "status", "mission"),
                   help="arm (a --persist daemon: the next run), start (an armed daemon), stop (in order: the gait "
                        "winds down), abort (zero references at once), status (print the daemon's last status), "
                        "mission (a new path and/or obstacles: --path, --obstacles)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--config", metavar="FILE", help="the daemon's scenario file (its lab file is used)")
    src.add_argument("--lab", metavar="FILE", help="the daemon's lab file")
    p.add_argument("--path", metavar="P.yaml", help="mission: the new path (a path section: waypoints)")
    p.add_argument("--obstacles", metavar="O.yaml", help="mission: the new obstacle set (an obstacles list)")
    p.add_argument("--wait", metavar="S", type=number(0.0, 3600.0, "s"), default=VERDICT_WAIT_S,
                   help="mission: wait up to S s for the verdict at the safe point (default %(default)g; 0: do not)")
    p.set_defaults(func=run)


def _say(text: str) -> None:
    """One line on stderr; the daemon's reason comes over the network, so its control characters are escaped."""
    print(f"mamba-hil ctl: {visible(text)}", file=sys.stderr)


def _wait(predicate, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


def _nothing_listens(endpoints: list[str]) -> bool:
    """True if every TCP-based endpoint refuses a plain connection (no process owns the port)."""
    refused = []
    for endpoint in endpoints:
        proto, _, address = endpoint.partition("#")[0].partition("/")
        host, _, port = address.partition("?")[0].rpartition(":")
        if proto not in ("tcp", "tls") or not port.isdigit():
            return False
        try:
            socket.create_connection((host.strip("[]"), int(port)), timeout=2.0).close()
        except ConnectionRefusedError:
            refused.append(endpoint)
        except OSError:
            return False
    return len(refused) == len(endpoints)


def _section(file: str, key: str, kind: type):
    """The ``key`` section of a YAML file, or the file itself as that section (a ConfigError naming it)."""
    from mamba_core.config import ConfigError
    from mamba_core.config.loader import read_yaml

    path = Path(file)
    if kind is list:  # a file that is the list itself: read_yaml takes mappings only
        try:
            raw = path.read_bytes()[: MAX_MISSION_FILE_BYTES + 1]
        except OSError as exc:
            raise ConfigError(path, "", f"cannot read: {exc.strerror or exc}") from None
        if len(raw) > MAX_MISSION_FILE_BYTES:
            raise ConfigError(path, "", f"larger than {MAX_MISSION_FILE_BYTES} bytes")
        try:
            data = yaml.safe_load(raw)
        except yaml.YAMLError as exc:
            raise ConfigError(path, "", f"not YAML: {' '.join(str(exc).split())}") from None
        if isinstance(data, list):
            return data
        if not isinstance(data, dict):
            raise ConfigError(path, "", f"must be a mapping with {key!r} or a list")
    else:
        data = read_yaml(path)
    value = data.get(key, data if kind is dict else None)
    if not isinstance(value, kind):
        raise ConfigError(path, key, f"must be a {'mapping' if kind is dict else 'list'}")
    return value


def _mission(args: argparse.Namespace):
    """The mission change of ``--path`` and ``--obstacles`` as a wire request (its content judged by the daemon)."""
    from drivers.wire_json import MissionRequest

    path = _section(args.path, "path", dict) if args.path else None
    obstacles = _section(args.obstacles, "obstacles", list) if args.obstacles else None
    source = " + ".join(f for f in (args.path, args.obstacles) if f)
    return MissionRequest(path, obstacles, id=uuid.uuid4().hex[:8], source=source[:256])


def run(args: argparse.Namespace) -> int:
    from drivers.wire_json import CommandRequest
    from drivers.zenoh_link import ZenohLink, ZenohLinkError

    if args.action == "mission" and not (args.path or args.obstacles):
        _say("mission needs --path P.yaml, --obstacles O.yaml or both")
        return ExitCode.USAGE
    if args.action != "mission" and (args.path or args.obstacles):
        _say(f"--path and --obstacles are for 'mission', not {args.action!r}")
        return ExitCode.USAGE
    request = _mission(args) if args.action == "mission" else None
    if args.lab:
        lab, lab_file = load_lab(args.lab), args.lab
    else:
        mission = load_mission(args.config)
        lab, lab_file = mission.lab, mission.lab_path or mission.scenario_path
    endpoints = [e for e in lab.zenoh.listen if not e.rstrip("/").endswith(":0")]
    if not endpoints:
        _say("the lab file's zenoh.listen has no fixed port (':0' is random); "
             "set one, e.g. tcp/127.0.0.1:7447, for the daemon and for ctl")
        return ExitCode.USAGE
    where = ", ".join(endpoints)
    spec = check_lab(lab, lab_file, listen=(), connect=tuple(endpoints))
    if _nothing_listens(endpoints):
        _say(f"no daemon: nothing listens on {where} (is `mamba-hil run` running with this lab file?)")
        return ExitCode.NO_DAEMON
    try:
        link = ZenohLink(spec)
    except ZenohLinkError as exc:
        _say(str(exc))
        return ExitCode.NO_DAEMON
    try:
        if not _wait(link.peers, CONNECT_TIMEOUT_S):
            _say(f"no daemon: no zenoh session answers on {where} (is `mamba-hil run` running with this "
                 "lab file? are this lab file's credentials the daemon's?)")
            return ExitCode.NO_DAEMON
        if args.action == "status":
            return _status(link, where)
        if not _wait(link.command_server_known, CONNECT_TIMEOUT_S):
            _say(f"no daemon: the zenoh session on {where} serves no mamba-hil commands "
                 f"(another program on that port, or another key_prefix than {lab.zenoh.key_prefix!r})")
            return ExitCode.NO_DAEMON
        if request is None:
            command = link.request_command(CommandRequest(Command(args.action), id=uuid.uuid4().hex[:8]), REPLY_TIMEOUT_S)
            return _replied(command, args.action, where)
        reply = link.request_mission(request, REPLY_TIMEOUT_S)
        answer = _replied(reply, args.action, where)
        if answer != ExitCode.OK or args.wait <= 0 or isinstance(reply, str) or reply is None or reply.state not in IN_A_RUN:
            return answer  # between runs a change applies to the next run at once
        return _await_verdict(link, request.id, args.wait)
    finally:
        link.close()


def _replied(reply, action: str, where: str) -> int:
    """The daemon's answer (a CommandReply, the text of a request it could not read, or None) printed and judged."""
    if isinstance(reply, str):  # the daemon could not read it (too large, not JSON)
        _say(f"refused by the daemon: {reply}")
        return ExitCode.REFUSED
    if reply is None:
        _say(f"refused: the daemon on {where} did not answer {action!r} within {REPLY_TIMEOUT_S:g} s: "
             "its access control dropped it (see zenoh.access_control.commanders and this lab file's credentials)")
        return ExitCode.REFUSED
    print(json.dumps({"name": reply.name, "accepted": reply.accepted, "state": reply.state, "id": reply.id,
                      "reason": reply.reason}), flush=True)
    if not reply.accepted:
        _say(f"refused by the daemon: {reply.reason}")
        return ExitCode.REFUSED
    return ExitCode.OK


def _await_verdict(link, change_id: str | None, wait_s: float) -> int:
    """The verdict on mission change ``change_id`` at its safe point, from the daemon's status: printed as a JSON
    line; exit 7 if it was refused there."""
    deadline = time.monotonic() + wait_s
    while (left := deadline - time.monotonic()) > 0:
        status = link.query("status", min(REPLY_TIMEOUT_S, max(left, VERDICT_POLL_S))) or {}
        changes = status.get("mission_changes")
        for info in changes if isinstance(changes, list) else ():
            if isinstance(info, dict) and info.get("id") == change_id:
                verdict, detail = info.get("verdict"), str(info.get("detail"))
                print(json.dumps({"id": change_id, "verdict": verdict, "t": info.get("t"), "detail": detail}), flush=True)
                if verdict == MissionVerdict.APPLIED:
                    return ExitCode.OK
                _say(f"refused by the daemon: {detail}")
                return ExitCode.REFUSED
        time.sleep(VERDICT_POLL_S)
    _say(f"accepted; no safe point within {wait_s:g} s (a change waits for the avoidance under way to end): "
         "its verdict goes to /faults and summary.json")
    return ExitCode.OK


def _status(link, where: str) -> int:
    last = link.query("status", REPLY_TIMEOUT_S)
    if last is not None:
        print(json.dumps(last))
        return ExitCode.OK
    got = threading.Event()
    status: dict = {}

    def on_status(topic: str, payload: dict) -> None:
        if topic == "status" and not got.is_set():
            status.update(payload)
            got.set()

    link.subscribe_telemetry(on_status, topic="status")
    if not got.wait(REPLY_TIMEOUT_S):
        _say(f"the daemon on {where} sent no status within {REPLY_TIMEOUT_S:g} s (no run in progress?)")
        return ExitCode.NO_DAEMON
    print(json.dumps(status))
    return ExitCode.OK
