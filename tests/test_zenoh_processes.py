"""zenoh between processes: the link's messages, and who may command the daemon from where.

The peer process (``tests/support/zenoh_support.py echo``) echoes every pose and command it decodes as
telemetry, so what comes back is what the other process's link understood. The access tests run
``mamba-hil run`` and ``mamba-hil ctl`` as processes, the remote ones from a second network namespace.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from drivers.zenoh_link import CommandRequest, ZenohLink
from drivers.zenoh_settings import SessionSpec
from mamba_hil.run_log import log_reader
from mamba_vocabulary import ExitCode
from mamba_vocabulary.samples import PoseSample
from support.run_support import DAEMON_PROCESSES, cli, private_scenario, stop, wait_for_state
from support.zenoh_support import REPO, WAIT_S, Inbox, endpoint, free_port, pose_fields, wait_for

pytestmark = DAEMON_PROCESSES  # the second network namespace's fixed addresses (HOST_IP, REMOTE_IP): one at a time

SUPPORT = Path(__file__).parent / "support" / "zenoh_support.py"


def _pose_from_echo(data: dict) -> PoseSample:
    return PoseSample(**{k: math.nan if v is None else v for k, v in data.items()})


def test_poses_commands_and_telemetry_between_two_processes():
    port = free_port()
    with ZenohLink(SessionSpec(listen=[endpoint(port)])) as link:
        telemetry = Inbox()
        link.subscribe_telemetry(telemetry)
        peer = subprocess.Popen([sys.executable, str(SUPPORT), "echo", endpoint(port)],
                                env={**os.environ, "PYTHONPATH": str(REPO)},
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            topics = lambda name: [d for t, d in telemetry.items if t == name]  # noqa: E731
            wait_for(lambda: topics("hello"), "the peer process's hello")
            hello_zid = topics("hello")[0]["zid"]
            assert hello_zid in link.peers()

            # Until the peer's subscription is known here, poses may go nowhere: repeat the first.
            first = PoseSample(0.0, 0, 0.0, 0.0, 0.0, 0.0)
            wait_for(lambda: link.publish_pose(first) and topics("echo/pose"), "the first echoed pose")
            sent = [PoseSample(10.0 + k / 10, 1000 + k, 0.1 * k, -0.2 * k, 0.05, math.sin(k),
                               residual=0.5 * k) for k in range(10)]
            sent.append(PoseSample.invalid(11.0, 1010))
            for sample in sent:
                assert link.publish_pose(sample)
            echoed = lambda: [_pose_from_echo(d) for d in topics("echo/pose") if d["frame"] >= 1000]  # noqa: E731
            wait_for(lambda: len(echoed()) == len(sent), "all poses echoed")
            assert [pose_fields(p) for p in echoed()] == [pose_fields(p) for p in sent]

            assert link.publish_command(CommandRequest("start", id="c1", args={"scenario": "fig7"}))
            assert link.publish_command(CommandRequest("stop", id="c2"))
            wait_for(lambda: len(topics("echo/command")) == 2, "both commands echoed")
            peer.stdin.close()
            assert peer.wait(WAIT_S) == 0, peer.stderr.read()
            assert topics("echo/command") == [
                {"name": "start", "id": "c1", "args": {"scenario": "fig7"}},
                {"name": "stop", "id": "c2", "args": {}},
            ]
        finally:
            if peer.poll() is None:
                peer.kill()
            peer.wait()
            if not peer.stdin.closed:
                peer.stdin.close()
            peer.stdout.close()
            peer.stderr.close()


# --- access from another address: a network namespace joined to this one by a veth pair ---------
#
# The daemon (``mamba-hil run --with-sim``) runs in this test's namespace; the other sessions run
# in a second namespace with their own address, as a laptop on the lab network would. No stub: real
# processes, real zenoh transports over a real (virtual) Ethernet link.

HOST_IP, REMOTE_IP = "10.231.0.1", "10.231.0.2"
USERS = {"operator": "op-secret", "bridge": "bridge-secret"}


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=30)


NETNS_PREFIX = "mamba-remote-"  # and the pid of the test process that made it


def _remove_stale_namespaces() -> None:
    """The namespaces of test processes that are gone (killed before their teardown): their veth still holds
    HOST_IP, and a new one beside it would not be reached."""
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout.split()
    for name in listed:
        pid = name.removeprefix(NETNS_PREFIX)
        if name.startswith(NETNS_PREFIX) and pid.isdigit() and not Path(f"/proc/{pid}").exists():
            subprocess.run(["ip", "netns", "del", name], capture_output=True)


@pytest.fixture
def remote_netns():
    """A network namespace at REMOTE_IP that reaches this one at HOST_IP; its name."""
    if shutil.which("ip") is None or os.geteuid() != 0:
        pytest.skip("needs root and iproute2 (ip netns) to make a second network namespace")
    _remove_stale_namespaces()
    name = f"{NETNS_PREFIX}{os.getpid()}"
    host_end, remote_end = f"mh{os.getpid() % 100000}", f"mr{os.getpid() % 100000}"
    try:
        _ip("netns", "add", name)
    except subprocess.CalledProcessError as exc:
        pytest.skip(f"ip netns is not possible here: {exc.stderr.decode().strip()}")
    try:
        _ip("link", "add", host_end, "type", "veth", "peer", "name", remote_end, "netns", name)
        _ip("addr", "add", f"{HOST_IP}/24", "dev", host_end)
        _ip("link", "set", host_end, "up")
        for args in (("addr", "add", f"{REMOTE_IP}/24", "dev", remote_end), ("link", "set", remote_end, "up"),
                     ("link", "set", "lo", "up")):
            _ip("netns", "exec", name, "ip", *args)
        yield name
    finally:
        subprocess.run(["ip", "link", "del", host_end], capture_output=True)
        subprocess.run(["ip", "netns", "del", name], capture_output=True)


def _in_netns(netns: str, *argv: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", "netns", "exec", netns, sys.executable, *argv], capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, "PYTHONPATH": str(REPO)})


def _attack(netns: str, endpoint: str, *credentials: str) -> dict:
    out = _in_netns(netns, str(SUPPORT), "attack", endpoint, "mamba", *credentials)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def _daemon(lab: Path, runs: Path) -> subprocess.Popen:
    """``run --with-sim`` of fig7 on ``lab``, its emulator without discovery (its fixed UDP port may be taken)."""
    scenario = private_scenario(lab.parent, lab=lab, name=f"{lab.stem}-fig7.yaml")
    return cli("run", "--no-figures", "--config", str(scenario), "--with-sim", "--wait-for-start",
               "--runs-dir", str(runs), "--qtm-port", str(free_port()))


def _write(path: Path, data: dict) -> Path:
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.mark.parametrize("zenoh, field", [
    ({"extra": {"listen/endpoints": ["tcp/0.0.0.0:{port}"]}}, "zenoh.extra.listen/endpoints"),
    ({"listen": ["tcp/127.0.0.1:{port}"], "extra": {"listen": {"endpoints": [f"tcp/{HOST_IP}:{{port}}"]}}},
     "zenoh.extra.listen"),
    ({"listen": ["tcp/127.0.0.1:{port}"], "multicast_scouting": True}, "zenoh.multicast_scouting"),
], ids=["extra-any-address", "extra-nested-dict", "multicast"])
def test_an_unauthenticated_config_cannot_be_started_from_another_address(remote_netns, tmp_path, zenoh, field):
    port = free_port()
    zenoh = json.loads(json.dumps(zenoh).replace("{port}", str(port)))
    lab = _write(tmp_path / "lab.yaml", {"zenoh": zenoh})
    runs = tmp_path / "runs"
    daemon = _daemon(lab, runs)
    _, err = daemon.communicate(timeout=120)
    assert daemon.returncode == 2
    assert err.strip().count("\n") == 0 and f"lab.yaml: {field}:" in err and "access_control" in err, err
    attack = _attack(remote_netns, f"tcp/{HOST_IP}:{port}")
    assert attack == {"peers": 0, "replies": []}
    assert not runs.exists() or not any(runs.iterdir())  # no run was even created


@pytest.fixture
def protected_daemon(remote_netns, tmp_path):
    """A daemon listening on the veth address, with ACL and user/password auth: only ``operator``
    commands. Yields (netns, endpoint, runs dir, process, ctl lab for a user)."""
    (tmp_path / "users.txt").write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
    port = free_port()
    endpoint = f"tcp/{HOST_IP}:{port}"
    acl = {"enabled": True, "commanders": {"usernames": ["operator"]}, "pose_sources": {"usernames": ["bridge"]}}
    lab = _write(tmp_path / "daemon-lab.yaml", {"zenoh": {
        "listen": [endpoint], "access_control": acl, "auth": {"dictionary_file": str(tmp_path / "users.txt")}}})

    def ctl_lab(user: str) -> Path:
        (tmp_path / f"{user}.pw").write_text(USERS.get(user, "wrong"))
        return _write(tmp_path / f"{user}-lab.yaml", {"zenoh": {
            "listen": [endpoint], "access_control": {"enabled": True},
            "auth": {"user": user, "password_file": str(tmp_path / f"{user}.pw")}}})

    runs = tmp_path / "runs"
    daemon = _daemon(lab, runs)
    try:
        wait_for_state(runs, "armed", daemon)
        yield remote_netns, endpoint, runs, daemon, ctl_lab
    finally:
        stop(daemon)


def _states(runs: Path) -> list[str]:
    (run_dir,) = runs.glob("*/")
    return [m["state"] for m in log_reader.load(run_dir).channel("/state")]


def test_from_another_address_only_the_authenticated_commander_starts_the_run(protected_daemon):
    netns, endpoint, runs, daemon, ctl_lab = protected_daemon
    assert _attack(netns, endpoint) == {"peers": 0, "replies": []}  # no credentials: no transport at all
    assert _attack(netns, endpoint, "operator", "wrong")["peers"] == 0
    bridge = _attack(netns, endpoint, "bridge", USERS["bridge"])  # authenticated, but not a commander
    assert bridge == {"peers": 1, "replies": []}
    refused = _in_netns(netns, "-m", "mamba_hil.cli", "ctl", "start", "--lab", str(ctl_lab("bridge")))
    assert refused.returncode == ExitCode.REFUSED and "refused" in refused.stderr and refused.stderr.count("\n") == 1, refused
    time.sleep(1.0)
    assert "running" not in _states(runs)
    accepted = _in_netns(netns, "-m", "mamba_hil.cli", "ctl", "start", "--lab", str(ctl_lab("operator")))
    assert accepted.returncode == 0, accepted.stderr
    assert json.loads(accepted.stdout) | {"id": None} == {"name": "start", "accepted": True, "state": "running",
                                                          "id": None, "reason": None}
    wait_for_state(runs, "running", daemon)  # the fixture stops it (its outcome is not this test's matter)


def test_ctl_tells_a_missing_daemon_from_a_refused_command(tmp_path):
    lab = _write(tmp_path / "lab.yaml", {"zenoh": {"listen": [endpoint(free_port())]}})
    out = cli("ctl", "start", "--lab", str(lab))
    _, err = out.communicate(timeout=60)
    assert out.returncode == ExitCode.NO_DAEMON and "no daemon" in err and err.count("\n") == 1, err


def test_a_taken_zenoh_port_stops_the_daemon_before_it_starts(tmp_path):
    port = free_port()
    lab = _write(tmp_path / "lab.yaml", {"zenoh": {"listen": [endpoint(port)]}})
    with ZenohLink(SessionSpec(listen=[endpoint(port)])):  # another process's session on the port
        daemon = _daemon(lab, tmp_path / "runs")
        _, err = daemon.communicate(timeout=120)
    assert daemon.returncode == 2
    (line,) = [line for line in err.splitlines() if " INFO " not in line]  # one line besides the log
    assert f"zenoh cannot listen on {endpoint(port)}: the port is in use" in line and "zenoh.listen" in line, err
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())
