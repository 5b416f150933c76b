"""What SocketCAN's vcan does with a transmit queue (issue 23 §3), and the daemon's start check on a real vcan."""

from __future__ import annotations

import json
import shutil
import subprocess

import can
import pytest

from mamba_hil.startup import CanLink, can_link_problem, read_can_link

pytestmark = pytest.mark.vcan
CHANNEL = "vcan0"


def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([shutil.which("ip") or "/sbin/ip", *args], capture_output=True, text=True, timeout=10)


@pytest.fixture
def vcan_txqueuelen():
    """Set vcan0's txqueuelen (root, as inside tools/vcan-run), put the old one back afterwards."""
    before = read_can_link(CHANNEL)
    assert before is not None

    def set_to(frames: int) -> None:
        done = _ip("link", "set", CHANNEL, "txqueuelen", str(frames))
        if done.returncode != 0:
            pytest.skip(f"cannot set {CHANNEL}'s txqueuelen here (needs CAP_NET_ADMIN): {done.stderr.strip()}")

    yield set_to
    _ip("link", "set", CHANNEL, "txqueuelen", str(before.txqueuelen or 0))


def test_vcan_takes_a_burst_of_18_whatever_its_txqueuelen(vcan_txqueuelen):
    """vcan's transmit hands every frame straight back (no controller, no wire): a queue of 10 never fills, so a
    burst of 18 goes out whole. Only a real controller (or the in-process bus) refuses the 12th."""
    vcan_txqueuelen(10)
    link = read_can_link(CHANNEL)
    assert link.kind == "vcan" and link.txqueuelen == 10
    sender = can.Bus(interface="socketcan", channel=CHANNEL)
    witness = can.Bus(interface="socketcan", channel=CHANNEL)
    try:
        refused = 0
        for i in range(18):
            try:
                sender.send(can.Message(arbitration_id=0x201 + i, is_extended_id=False, data=[0, 0, 1, 1]), timeout=0)
            except can.CanOperationError:
                refused += 1
        heard = [witness.recv(timeout=1.0) for _ in range(18)]
        assert refused == 0 and [m.arbitration_id for m in heard] == [0x201 + i for i in range(18)]
    finally:
        sender.shutdown()
        witness.shutdown()


def test_the_start_check_reads_a_real_vcan_and_lets_it_pass():
    link = read_can_link(CHANNEL)
    assert link is not None and link.kind == "vcan" and link.up and link.link_type == "can"
    assert can_link_problem(link, 1_000_000, 18) is None
    # what ip really prints is what the check parses
    assert CanLink.from_ip_json(_ip("-details", "-json", "link", "show", "dev", CHANNEL).stdout) == link
    assert json.loads(_ip("-details", "-json", "link", "show", "dev", CHANNEL).stdout)[0]["ifname"] == CHANNEL
