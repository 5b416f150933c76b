"""``run`` checks the CAN interface before it starts (issue 23 §3): state, bit rate, transmit queue against the
frames a tick sends, one line naming the fix; the systemd unit sets restart-ms and txqueuelen."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from mamba_core.config import CONFIG_DIR, load_mission
from mamba_hil.startup import SUGGESTED_TXQUEUELEN, CanLink, can_link_problem
from mamba_vocabulary import ExitCode
from support.run_support import free_port

ROOT = Path(__file__).resolve().parents[1]
UNIT = ROOT / "tools" / "systemd" / "mamba-hil.service"
MISSION = load_mission(CONFIG_DIR / "scenarios" / "fig7.yaml")
FRAMES = len(MISSION.robot.modules)


def ip_json(name="can0", kind="can", up=True, txqlen=10, state="ERROR-ACTIVE", bitrate=1_000_000, restart_ms=100):
    """What iproute2's ``ip -details -json link show dev NAME`` prints (the fields the check reads)."""
    link = {"ifindex": 4, "ifname": name, "flags": ["NOARP", "ECHO"] + (["UP", "LOWER_UP"] if up else []),
            "mtu": 16, "qdisc": "pfifo_fast", "operstate": "UP" if up else "DOWN", "txqlen": txqlen,
            "link_type": "can", "linkinfo": {"info_kind": kind}}
    if kind == "can":
        link["linkinfo"]["info_data"] = {"ctrlmode": [], "state": state, "berr_counter": {"tx": 0, "rx": 0},
                                         "restart_ms": restart_ms, "bittiming": {"bitrate": bitrate, "sample_point": "0.875"}}
    return json.dumps([link])


def problem(**fields) -> str | None:
    return can_link_problem(CanLink.from_ip_json(ip_json(**fields)), 1_000_000, FRAMES)


def test_a_ready_controller_passes_and_vcan_needs_only_to_be_up():
    assert problem(txqlen=SUGGESTED_TXQUEUELEN) is None
    assert problem(kind="vcan", txqlen=0, name="vcan0") is None  # no bit rate, no queue that fills
    assert problem(kind="vcan", up=False, name="vcan0") == "CAN interface vcan0 is down: sudo ip link set up vcan0"


@pytest.mark.parametrize("fields, says", [
    ({"txqlen": 10}, f"CAN interface can0 queues 10 frames, a tick sends {FRAMES}: sudo ip link set can0 txqueuelen 64"),
    ({"up": False, "txqlen": 64}, "CAN interface can0 is down: sudo ip link set can0 down && "
                                  "sudo ip link set can0 type can bitrate 1000000 restart-ms 100"),
    ({"state": "BUS-OFF", "txqlen": 64}, "CAN interface can0 is bus-off: restart it"),
    ({"bitrate": 500_000, "txqlen": 64}, "CAN interface can0 runs at 500000 bit/s, the lab file at 1000000"),
])
def test_each_interface_that_cannot_work_is_refused_with_its_fix(fields, says):
    line = problem(**fields)
    assert line is not None and line.startswith(says) and "\n" not in line


def test_output_that_is_not_ips_is_refused_as_such():
    with pytest.raises(ValueError, match="ip -details -json"):
        CanLink.from_ip_json("[]")


@pytest.fixture
def fake_ip(tmp_path):
    """An ``ip`` first on PATH that prints ``link.json``, as iproute2 would for the lab's interface."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "ip").write_text(f"#!/bin/sh\ncat {tmp_path / 'link.json'}\n")
    (bin_dir / "ip").chmod(0o755)

    def install(**fields) -> dict[str, str]:
        (tmp_path / "link.json").write_text(ip_json(name="vcan0", **fields))
        return {**os.environ, "PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}",
                "PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p)}
    return install


def test_run_refuses_a_short_transmit_queue_before_it_opens_anything(fake_ip, tmp_path):
    """The lab's channel (vcan0 in the loopback lab) reported as a controller with Linux's default queue."""
    runs = tmp_path / "runs"
    out = subprocess.run([sys.executable, "-m", "mamba_hil.cli", "run", "--config", str(CONFIG_DIR / "scenarios" / "fig7.yaml"),
                          "--qtm-port", str(free_port()), "--runs-dir", str(runs)],
                         env=fake_ip(txqlen=10), capture_output=True, text=True, timeout=120)
    lines = [line for line in out.stderr.splitlines() if " INFO " not in line]
    assert out.returncode == ExitCode.USAGE and len(lines) == 1 and "Traceback" not in out.stderr, out.stderr
    assert lines[0] == (f"mamba-hil run: CAN interface vcan0 queues 10 frames, a tick sends {FRAMES}: "
                        "sudo ip link set vcan0 txqueuelen 64")
    assert not runs.exists() or not any(runs.iterdir())


def test_the_systemd_unit_sets_restart_ms_and_a_queue_for_a_ticks_references():
    unit = UNIT.read_text()
    pre = [line.split("=", 1)[1] for line in unit.splitlines() if line.startswith("ExecStartPre=")]
    setup = " ".join(pre)
    assert re.search(r"type can bitrate 1000000 restart-ms (\d+)", setup)
    assert int(re.search(r"restart-ms (\d+)", setup).group(1)) > 0
    queue = int(re.search(r"txqueuelen (\d+)", setup).group(1))
    assert queue >= FRAMES and queue == SUGGESTED_TXQUEUELEN
    # the queue is set before the interface comes up, the bus is brought up last
    assert pre[-1].rstrip().endswith("up") and "down" in pre[0]
