"""Access control: with the ACL on, only granted sessions can command the daemon or inject poses.

The daemon's link has zenoh's ACL (default deny) with user/password authentication, or mutual
TLS with certificate common names. Each refusal is checked the same way: the refused put and then
a marker the subject may send go out on one session at one priority, so once the marker has
arrived, the refused message would have arrived too.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from drivers.wire_json import encode_command, encode_pose
from drivers.zenoh_link import CommandReply, CommandRequest, ZenohLink
from mamba_core.config.lab import ZenohSpec
from mamba_hil.zenoh_session import session_spec
from mamba_vocabulary.samples import PoseSample
from support.zenoh_support import Inbox, endpoint, free_port, raw_session, wait_for

USERS = {"operator": "op-secret", "bridge": "bridge-secret"}
POSE = PoseSample(4.0, 12, 0.25, -0.5, 0.1, 1.0)


def _daemon(spec: dict) -> tuple[ZenohLink, Inbox, Inbox, Inbox]:
    link = ZenohLink(session_spec(ZenohSpec.model_validate(spec)))
    poses, commands, telemetry = Inbox(), Inbox(), Inbox()
    link.subscribe_poses(poses)
    link.subscribe_commands(commands)
    link.subscribe_telemetry(telemetry, "marker")
    return link, poses, commands, telemetry


def _refused(session: zenoh.Session, key: str, payload: bytes, daemon: ZenohLink,
             telemetry: Inbox, delivered: Inbox) -> bool:
    """Put ``payload`` on ``key`` (a subscriber there is known), then a telemetry marker of this
    call; True if the marker came through and the payload did not, even a moment later (zenoh runs two
    subscribers' callbacks on its own threads: the marker's may finish first)."""
    publisher = session.declare_publisher(key)
    wait_for(lambda: publisher.matching_status.matching, f"the daemon's subscriber on {key}")
    publisher.undeclare()
    before = len(delivered.items)
    nonce = next(_MARKERS)  # a late marker of an earlier call must not count for this one
    marker = json.dumps({"marker": nonce}).encode()
    arrived = lambda: ("marker", {"marker": nonce}) in telemetry.items  # noqa: E731
    options = {"priority": zenoh.Priority.DATA, "congestion_control": zenoh.CongestionControl.BLOCK}
    while not arrived():  # the marker may go out before its subscriber is known
        session.put(key, payload, **options)
        session.put(daemon.keys.telemetry("marker"), marker, **options)
        try:
            wait_for(arrived, "the marker", timeout=0.3)
        except AssertionError:
            continue
    try:
        wait_for(lambda: len(delivered.items) > before, "the payload", timeout=CALLBACK_GRACE_S)
    except AssertionError:
        return True
    return False


CALLBACK_GRACE_S = 0.5


_MARKERS = itertools.count()


def _password_daemon_spec(folder: Path, users: dict[str, str], grants: dict) -> tuple[dict, int]:
    """A daemon's zenoh section on a free port: ``users`` (user -> password) in a dictionary file in ``folder``,
    the access control on with ``grants``; and the port."""
    (folder / "users.txt").write_text("".join(f"{u}:{p}\n" for u, p in users.items()))
    port = free_port()
    return {"listen": [endpoint(port)], "auth": {"dictionary_file": str(folder / "users.txt")},
            "access_control": {"enabled": True, **grants}}, port


@pytest.fixture(scope="module")
def usrpwd_daemon(tmp_path_factory):
    spec, port = _password_daemon_spec(tmp_path_factory.mktemp("zenoh-users"), USERS, {
        "commanders": {"usernames": ["operator"]}, "pose_sources": {"usernames": ["bridge"]}})
    link, poses, commands, telemetry = _daemon(spec)
    yield link, endpoint(port), poses, commands, telemetry
    link.close()


def _as(user: str, password: str, ep: str) -> zenoh.Session:
    return raw_session(ep, **{"transport/auth/usrpwd": {"user": user, "password": password}})


def test_granted_users_command_and_inject_poses_and_everyone_reads_telemetry(usrpwd_daemon, tmp_path):
    daemon, ep, poses, commands, _ = usrpwd_daemon
    (tmp_path / "op").write_text(USERS["operator"])
    (tmp_path / "br").write_text(USERS["bridge"])
    operator = ZenohLink(session_spec(ZenohSpec.model_validate(
        {"listen": [], "connect": [ep], "auth": {"user": "operator", "password_file": str(tmp_path / "op")}})))
    bridge = ZenohLink(session_spec(ZenohSpec.model_validate(
        {"listen": [], "connect": [ep], "auth": {"user": "bridge", "password_file": str(tmp_path / "br")}})))
    try:
        wait_for(lambda: operator.publish_command(CommandRequest("arm", id="op")) and commands.items, "a command")
        assert commands.items[-1] == CommandRequest("arm", id="op")
        wait_for(lambda: bridge.publish_pose(POSE) and poses.items, "a pose")
        assert poses.items[-1] == POSE
        seen = Inbox()
        bridge.subscribe_telemetry(seen, "mode")
        wait_for(lambda: daemon.publish_telemetry("mode", {"mode": "armed"}) and seen.items, "telemetry")
        assert seen.items[-1] == ("mode", {"mode": "armed"})
    finally:
        operator.close()
        bridge.close()


def test_a_pose_source_cannot_command(usrpwd_daemon):
    daemon, ep, _, commands, telemetry = usrpwd_daemon
    session = _as("bridge", USERS["bridge"], ep)
    try:
        assert _refused(session, daemon.keys.cmd, encode_command(CommandRequest("start")), daemon,
                        telemetry, commands)
    finally:
        session.close()


def test_a_commander_cannot_inject_poses(usrpwd_daemon):
    daemon, ep, poses, _, telemetry = usrpwd_daemon
    session = _as("operator", USERS["operator"], ep)
    try:
        assert _refused(session, daemon.keys.pose, encode_pose(POSE), daemon, telemetry, poses)
    finally:
        session.close()


@pytest.mark.parametrize("credentials", [("operator", "wrong"), ("mallory", "x"), None],
                         ids=["wrong-password", "unknown-user", "no-credentials"])
def test_without_valid_credentials_a_session_never_reaches_the_daemon(usrpwd_daemon, credentials):
    daemon, ep, poses, commands, _ = usrpwd_daemon
    before = len(poses.items), len(commands.items)
    session = _as(*credentials, ep) if credentials else raw_session(ep)
    try:
        session.put(daemon.keys.cmd, encode_command(CommandRequest("start")))
        session.put(daemon.keys.pose, encode_pose(POSE))
        assert list(session.info.peers_zid()) == []
        assert str(session.info.zid()) not in daemon.peers()
    finally:
        session.close()
    assert (len(poses.items), len(commands.items)) == before


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="loopback is 'lo' on Linux")
@pytest.mark.parametrize("interface, granted", [("lo", True), ("eth-mamba-none", False)])
def test_commands_can_be_granted_to_the_loopback_interface_only(interface, granted):
    port = free_port()
    daemon, _, commands, telemetry = _daemon({
        "listen": [endpoint(port)],
        "access_control": {"enabled": True, "commanders": {"interfaces": [interface]}},
    })
    session = raw_session(endpoint(port))
    try:
        refused = _refused(session, daemon.keys.cmd, encode_command(CommandRequest("arm")), daemon,
                           telemetry, commands)
        assert refused is not granted
    finally:
        session.close()
        daemon.close()


# --- mutual TLS -------------------------------------------------------------------------------

def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def _make_pki(folder: Path, names: list[str]) -> None:
    """A throw-away CA and one certificate per name (CN = name, SAN 127.0.0.1)."""
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes"]
    _openssl("req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
             "-subj", "/CN=mamba-test-ca", cwd=folder)
    (folder / "san.cnf").write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\n")
    for name in names:
        _openssl("req", *ec, "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={name}",
                 cwd=folder)
        _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
                 "-CAcreateserial", "-out", f"{name}.pem", "-days", "2", "-extfile", "san.cnf", cwd=folder)


def _tls(folder: Path, name: str) -> dict:
    return {"root_ca_certificate": str(folder / "ca.pem"), "enable_mtls": True,
            "listen_certificate": str(folder / f"{name}.pem"),
            "listen_private_key": str(folder / f"{name}.key"),
            "connect_certificate": str(folder / f"{name}.pem"),
            "connect_private_key": str(folder / f"{name}.key")}


@pytest.fixture(scope="module")
def tls_daemon(tmp_path_factory):
    if shutil.which("openssl") is None:
        pytest.skip("needs the openssl command to make test certificates")
    pki = tmp_path_factory.mktemp("pki")
    _make_pki(pki, ["daemon", "operator", "intruder"])
    port = free_port()
    link, poses, commands, telemetry = _daemon({
        "listen": [endpoint(port, "tls")],
        "tls": _tls(pki, "daemon"),
        "access_control": {"enabled": True, "commanders": {"cert_common_names": ["operator"]}},
    })
    yield link, endpoint(port, "tls"), pki, commands, telemetry
    link.close()


def _tls_session(pki: Path, name: str, ep: str) -> zenoh.Session:
    return raw_session(ep, **{"transport/link/tls": _tls(pki, name)})


def test_over_mutual_tls_only_the_granted_certificate_commands(tls_daemon):
    daemon, ep, pki, commands, telemetry = tls_daemon
    intruder = _tls_session(pki, "intruder", ep)
    try:
        assert _refused(intruder, daemon.keys.cmd, encode_command(CommandRequest("start")), daemon,
                        telemetry, commands)
    finally:
        intruder.close()
    operator = _tls_session(pki, "operator", ep)
    try:
        assert not _refused(operator, daemon.keys.cmd, encode_command(CommandRequest("start")), daemon,
                            telemetry, commands)
        assert commands.items[-1] == CommandRequest("start")
    finally:
        operator.close()


def test_over_tls_a_plain_tcp_session_cannot_connect(tls_daemon):
    daemon, ep, _, commands, _ = tls_daemon
    before = len(commands.items)
    session = raw_session(ep.replace("tls/", "tcp/"))
    try:
        session.put(daemon.keys.cmd, encode_command(CommandRequest("abort")))
        assert list(session.info.peers_zid()) == []
    finally:
        session.close()
    assert len(commands.items) == before



# --- commands with an answer (queries on P/cmd) -------------------------------------------------

def test_only_a_commander_gets_an_answer_to_a_command_query(tmp_path):
    spec, port = _password_daemon_spec(tmp_path, USERS, {"commanders": {"usernames": ["operator"]}})
    daemon = ZenohLink(session_spec(ZenohSpec.model_validate(spec)))
    served = Inbox()

    def answer(command: CommandRequest) -> CommandReply:
        served(command)
        return CommandReply(command.name, True, "armed", command.id)

    daemon.serve_commands(answer)
    try:
        with _users_linked(tmp_path, port) as links:
            for user, link in links.items():
                wait_for(link.command_server_known, f"{user} sees the daemon's command queryable")
            assert links["bridge"].request_command(CommandRequest("start", id="b"), 1.0) is None  # dropped by the ACL
            assert served.items == []
            reply = links["operator"].request_command(CommandRequest("start", id="op"), 5.0)
            assert reply == CommandReply("start", True, "armed", "op")
            assert served.items == [CommandRequest("start", id="op")]
    finally:
        daemon.close()


@contextlib.contextmanager
def _users_linked(tmp_path: Path, port: int) -> Iterator[dict[str, ZenohLink]]:
    """A project link per USERS entry, each with its password file, connected to the daemon on ``port``."""
    links: dict[str, ZenohLink] = {}
    try:
        for user in USERS:
            (tmp_path / user).write_text(USERS[user])
            links[user] = ZenohLink(session_spec(ZenohSpec.model_validate(
                {"listen": [], "connect": [endpoint(port)],
                 "auth": {"user": user, "password_file": str(tmp_path / user)}})))
        yield links
    finally:
        for link in links.values():
            link.close()


def test_only_a_commander_can_change_the_mission(tmp_path):
    """``ctl mission``'s key, P/mission, is under the commanders' grant as P/cmd is: the bridge's mission
    change is dropped (no answer, the handler never sees it), the operator's is answered."""
    from drivers.zenoh_link import MissionRequest

    spec, port = _password_daemon_spec(tmp_path, USERS, {
        "commanders": {"usernames": ["operator"]}, "pose_sources": {"usernames": ["bridge"]}})
    daemon = ZenohLink(session_spec(ZenohSpec.model_validate(spec)))
    served = Inbox()

    def answer(request: MissionRequest) -> CommandReply:
        served(request)
        return CommandReply("mission", False, "running", request.id, "a reason")

    daemon.serve_missions(answer)
    request = MissionRequest({"waypoints": [[0, 0], [1, 0]]}, id="m")
    try:
        with _users_linked(tmp_path, port) as links:
            for user, link in links.items():
                wait_for(lambda link=link: bool(link.peers()), f"{user} connected")
            assert links["bridge"].request_mission(request, 1.0) is None and served.items == []  # dropped by the ACL
            reply = None
            for _ in range(20):  # the queryable may not be known yet
                reply = links["operator"].request_mission(request, 1.0)
                if reply is not None:
                    break
            assert reply == CommandReply("mission", False, "running", "m", "a reason") and served.items == [request]
    finally:
        daemon.close()


def test_only_an_obstacle_source_can_put_sensed_obstacles(tmp_path):
    """``P/obstacles/sensed`` is under ``access_control.obstacle_sources``: the commander's put of sensed obstacles
    is dropped, the granted sonar's is delivered."""
    from drivers.wire_json import encode_sensed
    from mamba_vocabulary.samples import SensedObstacle, SensedObstacles

    users = {**USERS, "sonar": "sonar-secret"}
    spec, port = _password_daemon_spec(tmp_path, users, {
        "commanders": {"usernames": ["operator"]}, "obstacle_sources": {"usernames": ["sonar"]}})
    daemon = ZenohLink(session_spec(ZenohSpec.model_validate(spec)))
    sensed, telemetry = Inbox(), Inbox()
    daemon.subscribe_sensed_obstacles(sensed)
    daemon.subscribe_telemetry(telemetry, "marker")
    payload = encode_sensed(SensedObstacles(1.0, "sonar", (SensedObstacle("diver", 20.0, 0.0, 0.5, 0.1),)))
    operator, sonar = _as("operator", users["operator"], endpoint(port)), _as("sonar", users["sonar"], endpoint(port))
    try:
        assert _refused(operator, daemon.keys.sensed_obstacles, payload, daemon, telemetry, sensed)
        assert not _refused(sonar, daemon.keys.sensed_obstacles, payload, daemon, telemetry, sensed)
        assert sensed.items and all(m.source == "sonar" for m in sensed.items)
    finally:
        operator.close()
        sonar.close()
        daemon.close()
