"""The run's CAN capture: every frame on the joint bus in can.log, on the log's clock, read by cantools and can.player."""

from __future__ import annotations

import asyncio
import shutil
import subprocess
import sys
import time
import uuid
from pathlib import Path

import can
import cantools
import numpy as np
import pytest
from mcap.reader import make_reader

from drivers.can_capture import FrameLog
from drivers.joint_bus import JointBus
from drivers.joint_protocol import DBC_PATH
from mamba_core.config import CONFIG_DIR, load_mission, load_robot
from mamba_core.driver_specs import MAX_NODES, joint_bus_spec
from mamba_hil.run_log import run_folder
from sim_plant.joint_modules import EmulatedModules

DB = cantools.database.load_file(str(DBC_PATH))
ROBOT = load_robot(CONFIG_DIR / "robot" / "mamba.yaml")


class StillPlant:  # test double: joints that stay where they are
    def set_reference(self, joint, angle_rad): ...
    def set_mode(self, joint, mode): ...
    def joint_angles(self):
        return np.zeros(ROBOT.n_joints)


FRAME_4_S, FRAME_7_S = 95e-6, 125e-6  # a reference and a status frame at 1 Mbit/s, worst-case stuffing


def _lines(path: Path) -> list[str]:
    return path.read_text().splitlines()


def _stamp(line: str) -> float:
    return float(line.split(")", 1)[0].lstrip("("))


def capture_traffic(tmp_path, handed_over: bool, log_offset: float) -> tuple[Path, int, int]:
    """50 ticks of references and status on an in-process bus, captured by a thread of this process or
    handed over to a FrameLog (what the run's log writer process does); (log, frames written, frames sent)."""
    now = {"t": 0.0}
    channel = f"capture-{uuid.uuid4().hex}"
    daemon_end = can.Bus(interface="inprocess", channel=channel, clock=lambda: now["t"])
    modules_end = can.Bus(interface="inprocess", channel=channel, clock=lambda: now["t"], txqueuelen=MAX_NODES)
    bus = JointBus(joint_bus_spec(ROBOT), bus=daemon_end, clock=lambda: now["t"])
    modules = EmulatedModules(ROBOT, StillPlant(), bus=modules_end)
    log = tmp_path / ("handed-over.log" if handed_over else "can.log")
    frame_log = FrameLog(log, bus.hand_over_capture(lambda: now["t"] + log_offset)) if handed_over else None
    try:
        assert frame_log is not None or bus.start_capture(log, lambda: now["t"] + log_offset)
        for k in range(50):
            now["t"] = 0.02 * k
            bus.poll()
            bus.send_references(np.zeros(ROBOT.n_joints))
            modules.tick(now["t"])
            if frame_log is not None:
                frame_log.write(bus.take_captured())
        modules_end.wait_idle(1.0)  # the last tick's status frames finish on the wire
        if frame_log is not None:
            frame_log.write(bus.take_captured())
        written = bus.stop_capture() if frame_log is None else frame_log.close()
    finally:
        bus.close()
        modules.close()
        daemon_end.shutdown()
        modules_end.shutdown()
    return log, written, bus.stats.tx + modules.stats.tx


def test_every_frame_of_both_ends_is_in_the_log_with_its_send_time_on_the_log_clock(tmp_path):
    log_offset = 1_500_000_000.0  # the log's clock reads this at bus time 0 (an epoch-based time base)
    log, written, sent = capture_traffic(tmp_path, handed_over=False, log_offset=log_offset)
    lines = _lines(log)
    assert written == len(lines) == sent == 50 * 2 * len(ROBOT.modules)
    stamps = [_stamp(line) for line in lines]
    assert stamps == sorted(stamps)
    # each frame stamped when its last bit is on the wire: the tick's time + the frames before it and its own
    assert stamps[0] == pytest.approx(log_offset + FRAME_4_S, abs=1e-6)
    assert log_offset + 0.98 < stamps[-1] < log_offset + 0.98 + 2 * len(ROBOT.modules) * FRAME_7_S
    ids = [int(line.split()[2].split("#")[0], 16) for line in lines]
    first_tick = ids[: 2 * len(ROBOT.modules)]
    assert first_tick == [DB.get_message_by_name(f"JointRef_{m.node_id:02d}").frame_id for m in ROBOT.modules] + [
        DB.get_message_by_name(f"JointStatus_{m.node_id:02d}").frame_id for m in ROBOT.modules]


def test_the_capture_reads_its_clocks_once_the_tap_is_open(tmp_path, monkeypatch):
    """A tap that is slow to open (milliseconds inside user-mode Linux) does not shift the captured times:
    a frame on the virtual bus (stamped with time.time()) keeps its stamp in a log on time.time()."""
    from drivers import can_capture

    def slow_tap(bus):
        tap = open_tap(bus)
        time.sleep(0.05)
        return tap

    open_tap = can_capture.open_tap
    monkeypatch.setattr(can_capture, "open_tap", slow_tap)
    channel = f"slow-tap-{uuid.uuid4().hex}"
    daemon_end, modules_end = (can.Bus(interface="virtual", channel=channel) for _ in range(2))
    bus = JointBus(joint_bus_spec(ROBOT), bus=daemon_end)
    try:
        assert bus.start_capture(tmp_path / "can.log", time.time)
        bus.send_references(np.zeros(ROBOT.n_joints))
        sent = [modules_end.recv(timeout=1.0) for _ in ROBOT.modules]
        assert bus.stop_capture() == len(ROBOT.modules)
    finally:
        bus.close()
        daemon_end.shutdown()
        modules_end.shutdown()
    stamps = [_stamp(line) for line in _lines(tmp_path / "can.log")]
    assert stamps == pytest.approx([m.timestamp for m in sent], abs=2e-3)  # 50 ms off on the earlier code


def test_frames_handed_over_to_another_writer_make_the_same_file(tmp_path):
    """The in-process bus's frames handed over (to the log writer's process in a run) give the file
    that the capture thread writes, line for line."""
    threaded, _, _ = capture_traffic(tmp_path, handed_over=False, log_offset=1_500_000_000.0)
    handed, written, sent = capture_traffic(tmp_path, handed_over=True, log_offset=1_500_000_000.0)
    assert written == sent == 50 * 2 * len(ROBOT.modules)
    channel = lambda line: line.split()[1]  # noqa: E731 - each traffic run has its own channel name
    assert [line.replace(channel(line), "") for line in _lines(handed)] == [
        line.replace(channel(line), "") for line in _lines(threaded)]


def test_a_bus_that_cannot_be_tapped_runs_without_a_capture(tmp_path, caplog):
    class PlainBus(can.BusABC):  # an interface open_tap does not know
        def __init__(self) -> None:
            super().__init__(channel="plain")

        def send(self, msg, timeout=None): ...

        def _recv_internal(self, timeout):
            return None, False

    plain = PlainBus()
    bus = JointBus(joint_bus_spec(ROBOT), bus=plain)
    try:
        assert not bus.start_capture(tmp_path / "can.log", time.time)
        assert "no CAN capture" in caplog.text and bus.stop_capture() is None
        bus.send_references(np.zeros(ROBOT.n_joints))
        assert bus.stats.tx == len(ROBOT.modules)
    finally:
        plain.shutdown()


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory) -> Path:
    """A short lockstep field run (the demo's code path): its run folder."""
    from mamba_hil.runners.lockstep import field_run

    mission = load_mission(CONFIG_DIR / "scenarios" / "hil_short.yaml")
    mission = mission.with_scenario(mission.scenario.model_copy(update={"duration_s": 4.0}))
    return asyncio.run(field_run(mission, tmp_path_factory.mktemp("runs"), figures=False)).run_dir


def test_the_run_folder_holds_every_frame_on_the_mcap_clock(demo_run):
    import json

    summary = json.loads((demo_run / "summary.json").read_text())
    lines = _lines(demo_run / run_folder.CAN_LOG_NAME)
    sent = summary["bus"]["tx"] + summary["modules"]["tx"]
    # every frame that was on the wire when the run ended: the last tick's status may still have been queued
    assert len(lines) == summary["can_log_frames"] and 0 <= sent - len(lines) <= len(ROBOT.modules)
    # The references of each tick reach the wire one after the other from the tick's time, which the MCAP's
    # /joint_refs records: the k-th of a tick is stamped k frame times after it (its last bit on the wire).
    ref_ids = {DB.get_message_by_name(f"JointRef_{n:02d}").frame_id for n in range(1, 32)}
    ref_times = [_stamp(line) for line in lines if int(line.split()[2].split("#")[0], 16) in ref_ids]
    with (demo_run / "run.mcap").open("rb") as f:
        mcap_times = [message.log_time * 1e-9 for _, _, message in make_reader(f).iter_messages(topics=["/joint_refs"])]
    n = len(ROBOT.modules)
    assert len(ref_times) == n * len(mcap_times)
    expected = [t + (k + 1) * FRAME_4_S for t in mcap_times for k in range(n)]
    assert ref_times == pytest.approx(expected, abs=3e-6)  # the log's microseconds, of a Unix time


def test_cantools_decodes_every_line_of_the_capture(demo_run):
    log = demo_run / run_folder.CAN_LOG_NAME
    with log.open() as stdin:
        out = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line", str(DBC_PATH)],
                             stdin=stdin, capture_output=True, text=True, timeout=300, check=True).stdout
    decoded = out.splitlines()
    assert len(decoded) == len(_lines(log))
    assert all("JointRef_" in line or "JointStatus_" in line for line in decoded), decoded[:3]
    assert not any("Unknown frame id" in line or "error" in line.lower() for line in decoded)


def test_can_player_replays_the_capture_frame_for_frame(demo_run, tmp_path):
    """python-can's player sends the log onto a bus; python-can's logger on that bus writes it back."""
    log = demo_run / run_folder.CAN_LOG_NAME
    out = subprocess.run([sys.executable, "-m", "can.player", "-v", "--ignore-timestamps", "-i", "virtual",
                          "-c", "replay", str(log)], capture_output=True, text=True, timeout=300, check=True).stdout
    replayed = [line for line in out.splitlines() if "ID:" in line]
    assert len(replayed) == len(_lines(log))
    original = list(can.LogReader(log))
    assert [f"{m.arbitration_id:03x}" for m in original] == [line.split("ID:")[1].split()[0] for line in replayed]


def test_the_capture_names_the_labs_channel_and_marks_the_daemons_frames_sent(demo_run):
    """Issue 24 §5: the channel a user knows (the lab's can.channel, not the in-process channel's own name),
    the daemon's references Tx and the modules' status Rx."""
    lab_channel = load_mission(CONFIG_DIR / "scenarios" / "hil_short.yaml").lab.can.channel
    ref_ids = {DB.get_message_by_name(f"JointRef_{n:02d}").frame_id for n in range(1, 32)}
    frames = list(can.LogReader(demo_run / run_folder.CAN_LOG_NAME))
    assert {m.channel for m in frames} == {lab_channel}
    assert {(m.arbitration_id in ref_ids, m.is_rx) for m in frames} == {(True, False), (False, True)}


def _asc_directions(asc: str) -> set[tuple[str, str, str]]:
    """(ASC channel, ID, direction) of every frame line of a Vector ASC file."""
    rows = [line.split() for line in asc.splitlines()]
    return {(r[1], r[2], r[3]) for r in rows if len(r) > 4 and r[3] in ("Tx", "Rx")}


def _by_kind(rows: set[tuple[str, str, str]]) -> set[tuple[str, bool, str]]:
    return {(channel, 0x201 <= int(frame_id, 16) <= 0x21F, direction) for channel, frame_id, direction in rows}


def test_python_cans_logconvert_writes_an_asc_file_that_keeps_the_directions_apart(demo_run, tmp_path):
    asc = tmp_path / "can.asc"
    subprocess.run([sys.executable, "-m", "can.logconvert", str(demo_run / run_folder.CAN_LOG_NAME), str(asc)],
                   check=True, timeout=300, capture_output=True)
    # ASC channel 1 (vcan0 -> 0 -> 1); the earlier channel name gave ASC the in-process name's trailing digits
    assert _by_kind(_asc_directions(asc.read_text())) == {("1", True, "Tx"), ("1", False, "Rx")}


@pytest.mark.skipif(shutil.which("log2asc") is None, reason="can-utils' log2asc is not installed (apt-get install can-utils)")
def test_can_utils_log2asc_keeps_the_directions_apart(demo_run):
    lab_channel = load_mission(CONFIG_DIR / "scenarios" / "hil_short.yaml").lab.can.channel
    out = subprocess.run(["log2asc", "-I", str(demo_run / run_folder.CAN_LOG_NAME), lab_channel],
                         check=True, timeout=300, capture_output=True, text=True).stdout
    assert _by_kind(_asc_directions(out)) == {("1", True, "Tx"), ("1", False, "Rx")}
