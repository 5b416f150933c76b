"""Hardware in the loop on a real SocketCAN bus: ``mamba-hil sim`` and ``mamba-hil run`` as two processes.

Real time, vcan0, QTM over loopback: what the lab does before a wet run. These need SocketCAN; where the
kernel has none they run inside tools/vcan-run (CI does that).
"""

import json
import math
import re
import signal
import subprocess
import time
from pathlib import Path

import can
import cantools
import numpy as np
import pytest
import yaml

from drivers.joint_protocol import DBC_PATH
from mamba_core.config import CONFIG_DIR, load_mission, load_robot
from mamba_hil.run_log import log_reader
from mamba_hil.run_log.log_writer import own_process_by_default
from mamba_vocabulary import ExitCode
from support import hil_support
from support.run_support import (
    cli,
    free_port,
    rearm_then_exit,
    run_start_unix_s,
    start_sim,
    stop,
    wait_for_state,
    wait_until_complete,
)

pytestmark = pytest.mark.vcan

@pytest.fixture
def scenario(tmp_path):
    """hil_short at the robot's rates (a fifth of them under user-mode Linux: see hil_support)."""
    return hil_support.scenario_file(tmp_path, CONFIG_DIR / "scenarios" / "hil_short.yaml")


def state_times(log) -> dict[str, float]:
    return {m["state"]: m["t"] for m in log.channel("/state")}


def test_sim_and_daemon_as_two_processes_run_the_scenario(tmp_path):
    """hil_short to 45 s: the avoidance (Mode 2 from about 13.5 s to 36 s) and the return to the path,
    then an honest "incomplete" at the duration, short of the path's end."""
    scenario = hil_support.scenario_file(tmp_path, CONFIG_DIR / "scenarios" / "hil_short.yaml", duration_s=45.0)
    mission = load_mission(scenario)
    port = free_port()
    sim = start_sim(scenario, port)
    try:
        daemon = cli("run", "--no-figures", "--config", str(scenario), "--qtm-port", str(port), "--can-channel", "vcan0",
                     "--runs-dir", str(tmp_path / "runs"))
        out, err = daemon.communicate(timeout=240)
    finally:
        stop(sim)
    run_dir = next((tmp_path / "runs").glob("*/"))
    summary = json.loads((run_dir / "summary.json").read_text())
    # At user-mode Linux's reduced rates the mission may run out of time before the path end: an honest
    # "incomplete" (5), not a fault; the exit status is always the summary's outcome.
    assert daemon.returncode in (ExitCode.OK, ExitCode.INCOMPLETE), (summary["stop_reason"], summary["loop_timing"])
    assert daemon.returncode == summary["outcome"]["exit_code"]
    log = log_reader.load(run_dir)
    assert log.complete
    assert [m["state"] for m in log.channel("/state")] == ["wait", "armed", "running", "stopping", "stopped"]
    ob = mission.obstacles[0]
    cm = np.column_stack((log.column("/cm", "x"), log.column("/cm", "y")))
    t_cm = log.column("/cm", "t")
    times = state_times(log)
    active = (t_cm >= times["running"]) & (t_cm <= times["stopped"])
    dist = np.hypot(*(cm[active] - np.array(ob.center)).T)
    assert dist.min() > ob.r_s  # the CM never enters r_s
    guidance = log.channel("/guidance")
    into2 = [g for g in guidance if g["switched"] and g["mode"] == 2]
    assert into2
    for g in into2:
        k = int(np.argmin(np.abs(t_cm - g["t"])))
        assert math.hypot(cm[k, 0] - ob.center[0], cm[k, 1] - ob.center[1]) < ob.r_m
    assert any(g["switched"] and g["mode"] == 1 and g["t"] > into2[-1]["t"] for g in guidance)  # back on the path
    timing = summary["loop_timing"]
    assert timing["overruns"] <= hil_support.OVERRUN_BOUND * timing["ticks"], timing
    assert summary["bus"]["malformed"] == 0 and summary["poses_rejected"] == 0


def test_killing_the_sim_stops_the_daemon_in_order_and_it_can_be_rearmed(scenario, tmp_path):
    """The robot goes silent mid-run: the daemon stops in order on module silence within the module
    timeout and stays up; the robot comes back and an arm command over zenoh starts the next run."""
    control = load_mission(scenario).scenario.control
    tick_s = 1.0 / control.rate_hz
    status_period_s = 1.0 / load_robot(Path(yaml.safe_load(scenario.read_text())["robot"])).can.status_rate_hz
    port = free_port()
    lab = tmp_path / "lab.yaml"
    lab.write_text(yaml.safe_dump({"can": {"channel": "vcan0"}, "qtm": {"port": port},
                                   "zenoh": {"listen": [f"tcp/127.0.0.1:{free_port()}"]}}))
    runs = tmp_path / "runs"
    sim = start_sim(scenario, port)
    daemon = cli("run", "--no-figures", "--config", str(scenario), "--lab", str(lab), "--persist", "--runs-dir", str(runs))
    try:
        first = wait_for_state(runs, "running", daemon)
        time.sleep(4.0)
        killed_at = time.time() - run_start_unix_s(first)  # on the log's run-relative clock
        sim.kill()
        sim.communicate(timeout=30)
        wait_for_state(runs, "stopped", daemon)
        log = log_reader.load(first)
        states = log.channel("/state")
        assert [m["state"] for m in states][-2:] == ["stopping", "stopped"]
        stopping = states[-2]
        assert re.fullmatch(r"module \d+: module silent", stopping["reason"]), stopping["reason"]
        # The last status frames left at most a status period before the kill and were read within a
        # tick; the silence is seen at the first tick past the timeout. On top: whatever time the
        # daemon's own loop lost to late ticks meanwhile (its /loop_timing channel).
        periods = [m["period"] for m in log.channel("/loop_timing") if killed_at < m["t"] <= stopping["t"]]
        stalled_s = sum(max(0.0, period - tick_s) for period in periods)
        reaction_s = stopping["t"] - killed_at
        assert control.module_timeout_s - status_period_s - tick_s <= reaction_s, reaction_s
        assert reaction_s <= control.module_timeout_s + 2 * tick_s + stalled_s, (reaction_s, stalled_s)

        sim = start_sim(scenario, port)  # the robot is back
        second = rearm_then_exit(runs, first, lab, daemon)
    finally:
        stop(sim)
        stop(daemon)
    assert daemon.returncode == 0
    refs = np.array([m["horizontal"] for m in log_reader.load(first).channel("/joint_refs")])
    np.testing.assert_allclose(refs[-1], 0.0, atol=1e-12)
    summary = json.loads((second / "summary.json").read_text())
    assert summary["final_state"] == "stopped" and summary["stop_reason"] == "stop by SIGTERM"


def status_frames(bus: can.BusABC, seconds: float) -> list[tuple[float, dict]]:
    """(kernel receive time, decoded signals and node) of every JointStatus frame for ``seconds``, by cantools alone."""
    db = cantools.database.load_file(str(DBC_PATH))
    out = []
    deadline = time.monotonic() + seconds
    while (left := deadline - time.monotonic()) > 0:
        msg = bus.recv(timeout=left)
        if msg is None:
            continue
        frame = db.get_message_by_frame_id(msg.arbitration_id)
        if frame.name.startswith("JointStatus_"):
            out.append((msg.timestamp, {"node": int(frame.name.rsplit("_", 1)[1]), **frame.decode(msg.data)}))
    return out


def test_killing_the_daemon_leaves_the_robot_straight_and_a_new_daemon_takes_over(scenario, tmp_path):
    """SIGKILL of the daemon mid-run: the modules' watchdog fires after reference_timeout_s, holds for
    hold_s, then straightens the robot with the fault bits set (read off the bus with cantools); the
    killed run's log is readable; a new daemon on the same robot goes through its lifecycle again."""
    robot = load_robot(Path(yaml.safe_load(scenario.read_text())["robot"]))
    watchdog = robot.module_watchdog
    db = cantools.database.load_file(str(DBC_PATH))
    status_ids = [{"can_id": db.get_message_by_name(f"JointStatus_{m.node_id:02d}").frame_id, "can_mask": 0x7FF}
                  for m in robot.modules]
    port = free_port()
    runs, reruns = tmp_path / "runs", tmp_path / "reruns"
    args = ("run", "--config", str(scenario), "--qtm-port", str(port), "--can-channel", "vcan0", "--runs-dir")
    sim = start_sim(scenario, port)
    daemon = cli(*args, str(runs))
    restarted = witness = None
    try:
        first = wait_for_state(runs, "running", daemon)
        time.sleep(4.0)
        states = [m["state"] for m in log_reader.load(first).channel("/state")]
        assert states[-1] == "running" and daemon.poll() is None, states  # still swimming when killed
        witness = can.Bus(interface="socketcan", channel="vcan0", can_filters=status_ids)
        daemon.kill()
        killed = time.time()  # the clock of the kernel's frame timestamps
        daemon.communicate(timeout=30)
        frames = status_frames(witness, watchdog.reference_timeout_s + watchdog.hold_s + 3.0)
        restarted = cli(*args, str(reruns))
        second = wait_for_state(reruns, "running", restarted)
        restarted.send_signal(signal.SIGTERM)
        restarted.communicate(timeout=60)
    finally:
        if witness is not None:
            witness.shutdown()
        stop(sim)
        stop(daemon)
        if restarted is not None:
            stop(restarted)
    status_period = 1.0 / robot.can.status_rate_hz
    reference_period = 1.0 / load_mission(scenario).scenario.control.rate_hz  # one reference a control tick
    first_timeout = min(t for t, f in frames if f["ReferenceTimeout"]) - killed
    # The last reference arrived at most a reference period before the kill; the status that reports
    # the timeout leaves within a status period after it.
    assert watchdog.reference_timeout_s - reference_period - status_period <= first_timeout, first_timeout
    assert first_timeout <= watchdog.reference_timeout_s + 3 * status_period, first_timeout
    # Then each module holds for hold_s before it falls back (seen from its own status frames).
    for node in sorted({f["node"] for t, f in frames}):
        own = [(t, f) for t, f in frames if f["node"] == node]
        held = min(t for t, f in own if f["WatchdogFallback"]) - min(t for t, f in own if f["ReferenceTimeout"])
        assert abs(held - watchdog.hold_s) <= 2 * status_period, (node, held)
    last = {f["node"]: f for t, f in frames}  # the latest status of every module, seconds after the kill
    assert sorted(last) == sorted(m.node_id for m in robot.modules)
    assert all(f["WatchdogFallback"] and f["ReferenceTimeout"] for f in last.values())
    straight = [abs(f["Angle"]) for f in last.values()]
    assert max(straight) < math.radians(3.0), np.degrees(straight)  # then: zero (the robot file)
    # A log writer of its own completes the killed daemon's file; on one core (this guest) the daemon wrote
    # it itself: readable up to its last flush.
    own = own_process_by_default()
    killed_log = wait_until_complete(first) if own else log_reader.load(first)
    assert "running" in [m["state"] for m in killed_log.channel("/state")] and killed_log.complete == own
    assert restarted.returncode == 0
    summary = json.loads((second / "summary.json").read_text())
    assert summary["final_state"] == "stopped" and summary["stop_reason"] == "stop by SIGTERM"


def test_the_bus_going_down_mid_run_is_an_orderly_stop_and_nothing_crashes(scenario, tmp_path):
    """vcan0 taken down under both processes (a cut cable, a bus-off controller), then brought back:
    the daemon counts the failed sends, finds every module's references missed, stops in order and exits with
    the code of a fault stop (1)."""
    port = free_port()
    runs = tmp_path / "runs"
    sim = start_sim(scenario, port)
    daemon = cli("run", "--no-figures", "--config", str(scenario), "--qtm-port", str(port), "--can-channel", "vcan0",
                 "--runs-dir", str(runs))
    try:
        run_dir = wait_for_state(runs, "running", daemon)
        time.sleep(3.0)
        subprocess.run(["ip", "link", "set", "vcan0", "down"], check=True)
        time.sleep(2.0 * load_mission(scenario).scenario.control.module_timeout_s)
        subprocess.run(["ip", "link", "set", "vcan0", "up"], check=True)
        out, err = daemon.communicate(timeout=120)
    finally:
        subprocess.run(["ip", "link", "set", "vcan0", "up"], check=False)
        stop(sim)
        stop(daemon)
    assert daemon.returncode == 1, err[-3000:]  # a run ended by a fault: exit 1, not a crash
    summary = json.loads((run_dir / "summary.json").read_text())
    # the references the interface refused for the modules' watchdog timeout (0.2 s) are missed before the
    # modules count as silent (0.3 s): the earlier of the two stops the run
    assert summary["final_state"] == "stopped" and "references missed" in summary["stop_reason"], summary["stop_reason"]
    assert summary["bus"]["tx_errors"] > 0  # the sends that found the interface down were counted, not fatal
    assert summary["bus"]["refused_references"] > 0
    log = log_reader.load(run_dir)
    assert log.complete and [m["state"] for m in log.channel("/state")][-2:] == ["stopping", "stopped"]


def test_a_flood_of_unknown_ids_is_ignored_and_the_loop_keeps_time(scenario, tmp_path):
    """cangen (can-utils) floods vcan0 with an ID the DBC does not define while the robot swims."""
    gap_ms = hil_support.FLOOD_GAP_MS
    count = int(8000 / gap_ms)  # about 8 s of flood
    port = free_port()
    sim = start_sim(scenario, port)
    daemon = cli("run", "--no-figures", "--config", str(scenario), "--qtm-port", str(port), "--can-channel", "vcan0",
                 "--runs-dir", str(tmp_path / "runs"))
    try:
        wait_for_state(tmp_path / "runs", "running", daemon)
        time.sleep(2.0)
        flooder = subprocess.run(["cangen", "vcan0", "-I", "7F0", "-L", "8", "-D", "i", "-g", str(gap_ms),
                                  "-n", str(count)], capture_output=True, text=True, timeout=120)
        assert flooder.returncode == 0, flooder.stderr
        time.sleep(2.0)
        daemon.send_signal(signal.SIGTERM)
        out, err = daemon.communicate(timeout=60)
    finally:
        stop(sim)
        stop(daemon)
    summary = json.loads((next((tmp_path / "runs").glob("*/")) / "summary.json").read_text())
    assert daemon.returncode == 0, (summary["stop_reason"], summary["loop_timing"])
    assert summary["bus"]["unknown_id"] > 0.5 * count  # seen and counted (a few may overflow the socket)
    assert summary["bus"]["malformed"] == 0
    assert summary["final_state"] == "stopped" and summary["stop_reason"] == "stop by SIGTERM"
    timing = summary["loop_timing"]
    assert timing["overruns"] <= hil_support.FLOOD_OVERRUN_FRACTION * timing["ticks"], timing
    assert timing["jitter_ms_max"] < hil_support.FLOOD_MAX_LATE_PERIODS * timing["period_ms_p50"], timing
