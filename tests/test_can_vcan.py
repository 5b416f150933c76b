"""The joint bus on SocketCAN vcan0, in real time: driver and emulated modules in separate processes,
candump (can-utils) as the independent witness of what crosses the wire."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import cantools
import numpy as np
import pytest

from drivers.joint_protocol import DBC_PATH
from mamba_core.config import CONFIG_DIR, load_mission
from mamba_core.config.lab import CanBusSpec
from support import hil_support

pytestmark = pytest.mark.vcan

ROOT = Path(__file__).resolve().parents[1]
CHANNEL = "vcan0"
DURATION_S = 6.0 / hil_support.RATE_SCALE
RATE_SPAN_FRAMES = 50  # about one second at 50 Hz
# The capture's stamps are the kernel's, as candump's, moved by its log clock (here time.time) minus the
# kernel's, read back to back: a syscall each inside user-mode Linux (~0.1 ms). Before the two were read
# around the tap's opening, every frame was 2-6 ms early there.
STAMP_TOLERANCE_S = 1e-3
WITNESS_BUFFER_BYTES = 8 << 20  # candump -r: its socket's buffer, seconds of the bus

# The daemon side as its own process: one cycle (poll status, send references) on a fixed 50 Hz grid.
DRIVER = """
import json, resource, sys, time
import numpy as np
from drivers.joint_bus import JointBus
from drivers.joint_spec import CanChannel
from mamba_core.driver_specs import joint_bus_spec
from mamba_core.config import load_mission
mission = load_mission(sys.argv[1])
robot = mission.robot
bus = JointBus(joint_bus_spec(robot), CanChannel("socketcan", sys.argv[2]))
if len(sys.argv) > 4:  # a capture of the bus into this file, on the kernel's clock (as candump stamps)
    assert bus.start_capture(sys.argv[4], time.time)
period, duration = 1.0 / mission.scenario.control.rate_hz, float(sys.argv[3])
phi = np.radians(np.linspace(-20.0, 20.0, robot.n_joints))
t0 = time.monotonic()
k = 0
while k * period < duration:  # one control cycle per period, like the daemon
    time.sleep(max(0.0, t0 + k * period - time.monotonic()))
    bus.poll()
    bus.send_references(phi * np.sin(2.0 * (time.monotonic() - t0)))
    k += 1
deadline = time.monotonic() + 2.0  # until every module reports the last reference applied
while time.monotonic() < deadline:
    time.sleep(0.01)
    bus.poll()
    latest = bus.status()
    if len(latest) == len(robot.modules) and all(s.reference_lag == 0 for s in latest.values()):
        break
stats = vars(bus.stats)
status = {n: {"mode": s.mode, "faults": sorted(s.faults), "lag": s.reference_lag} for n, s in bus.status().items()}
cpu = resource.getrusage(resource.RUSAGE_SELF)
print(json.dumps({"stats": stats, "status": status, "silent": bus.silent_modules(1.0),
                  "cpu_s": cpu.ru_utime + cpu.ru_stime, "wall_s": time.monotonic() - t0}))
bus.close()
"""


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH", "")) if p)
    return env


def parse_candump_log(text: str) -> list[tuple[float, str, int, bytes]]:
    """(time, interface, ID, data) of each ``candump -L`` line: ``(1702.123456) vcan0 201#88130100``
    (python-can's writer adds `` R`` or `` T``, received or sent by this host, as ``candump -x`` does)."""
    frames = []
    for line in text.splitlines():
        stamp, interface, frame = line.split()[:3]
        ident, data = frame.split("#")
        frames.append((float(stamp.strip("()")), interface, int(ident, 16), bytes.fromhex(data)))
    return frames


@pytest.fixture
def processes():
    started: list[subprocess.Popen] = []

    def start(args, stdout=subprocess.PIPE) -> subprocess.Popen:
        proc = subprocess.Popen(args, cwd=ROOT, env=_env(), stdout=stdout, stderr=subprocess.PIPE, text=True)
        started.append(proc)
        return proc

    yield start
    for proc in started:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_driver_and_modules_in_separate_processes_interoperate_on_vcan(processes, tmp_path):
    if shutil.which("candump") is None:
        pytest.fail("candump (Debian package can-utils) is needed for this test")
    # the robot's rates, or a fifth of them under user-mode Linux
    scenario_file = hil_support.scenario_file(tmp_path, CONFIG_DIR / "scenarios" / "hil_short.yaml")
    mission = load_mission(scenario_file)
    robot, robot_file = mission.robot, mission.robot_path
    db = cantools.database.load_file(str(DBC_PATH))

    dump_file = tmp_path / "candump.log"
    with dump_file.open("w") as sink:  # a file, not a pipe: ~1800 lines/s would fill a pipe within a second
        dump = processes(["candump", "-L", CHANNEL], stdout=sink)
    load_file = tmp_path / "canbusload.log"
    with load_file.open("w") as sink:  # one line a second, worst-case bit stuffing (its default)
        load = processes(["stdbuf", "-oL", "canbusload", f"{CHANNEL}@{CanBusSpec().bitrate}"], stdout=sink)
    modules = processes([sys.executable, "-m", "mamba_hil.runners.modules_rig", "--robot", str(robot_file),
                         "--channel", CHANNEL, "--plant-share", "0.1"])  # leave the CPU to the bus
    assert modules.stdout.readline().strip() == "joint modules running", modules.stderr.read()
    driver = processes([sys.executable, "-c", DRIVER, str(scenario_file), CHANNEL, str(DURATION_S)])
    out, err = driver.communicate(timeout=DURATION_S + 60)
    assert driver.returncode == 0, err
    time.sleep(0.2)
    modules.send_signal(signal.SIGTERM)
    modules_out, modules_err = modules.communicate(timeout=30)
    assert modules.returncode == 0, modules_err
    dump.send_signal(signal.SIGINT)
    _, dump_err = dump.communicate(timeout=30)
    assert dump.returncode == 0, dump_err
    load.send_signal(signal.SIGINT)
    load.communicate(timeout=30)
    log = dump_file.read_text()
    if os.environ.get("MAMBA_HIL_KEEP_CANDUMP"):
        Path(os.environ["MAMBA_HIL_KEEP_CANDUMP"]).write_text(log)

    # the daemon's view: every module heard, tracking, nothing dropped as unknown or malformed
    report = json.loads(out.strip().splitlines()[-1])
    assert report["stats"]["unknown_id"] == report["stats"]["malformed"] == 0
    assert report["silent"] == []
    assert sorted(int(n) for n in report["status"]) == sorted(m.node_id for m in robot.modules)
    assert all(s["mode"] == "tracking" and not s["faults"] and s["lag"] == 0 for s in report["status"].values()), report

    # the witness: every captured frame is a frame of the DBC and decodes with cantools alone
    frames = parse_candump_log(log)
    assert frames, "candump captured nothing"
    times = defaultdict(list)
    for stamp, interface, ident, data in frames:
        assert interface == CHANNEL
        message = db.get_message_by_frame_id(ident)
        assert len(data) == message.length
        db.decode_message(ident, data)
        times[ident].append(stamp)

    expected = {}
    for module in robot.modules:
        expected[db.get_message_by_name(f"JointRef_{module.node_id:02d}").frame_id] = mission.scenario.control.rate_hz
        expected[db.get_message_by_name(f"JointStatus_{module.node_id:02d}").frame_id] = robot.can.status_rate_hz
    assert set(times) == set(expected)
    # Per-ID rates: the median time of RATE_SPAN_FRAMES consecutive periods. Both senders keep fixed
    # schedules and make up for late ticks, so a process stalled by a busy (or emulated) CPU shifts a few
    # spans but not the median, while a wrong rate shifts them all.
    for ident, rate in expected.items():
        ts = np.array(times[ident])
        assert ts[-1] - ts[0] > DURATION_S / 2
        measured = RATE_SPAN_FRAMES / float(np.median(ts[RATE_SPAN_FRAMES:] - ts[:-RATE_SPAN_FRAMES]))
        assert measured == pytest.approx(rate, rel=0.05), (
            f"ID 0x{ident:03X}: {measured:.2f} Hz, configured {rate} Hz; driver {report}; {modules_out}"
        )

    # canbusload (can-utils) measures the load on the wire; mamba-hil busload computes it from the DBC
    # and the configured rates. Both count worst-case bit stuffing; canbusload sums whole seconds, so
    # compare the median of its full seconds while both senders ran.
    computed = json.loads(subprocess.run(
        [sys.executable, "-m", "mamba_hil.cli", "busload", "--config", str(scenario_file), "--json"],
        cwd=ROOT, env=_env(), capture_output=True, text=True, check=True).stdout)
    seconds = [int(line.split()[2]) for line in load_file.read_text().splitlines()
               if line.strip().startswith(f"{CHANNEL}@")]
    busy = [bits for bits in seconds if bits > 0.5 * computed["bits_per_s"]]
    assert len(busy) >= 3, seconds
    assert float(np.median(busy)) == pytest.approx(computed["bits_per_s"], rel=0.06), (seconds, computed)


def test_the_drivers_capture_holds_what_candump_sees_on_the_wire(processes, tmp_path):
    """The run folder's can.log machinery (a second socket read by python-can's Notifier into its Logger)
    against candump: the same frames in the same order, with the kernel's time stamps."""
    scenario_file = hil_support.scenario_file(tmp_path, CONFIG_DIR / "scenarios" / "hil_short.yaml")
    mission = load_mission(scenario_file)
    dump_file = tmp_path / "candump.log"
    with dump_file.open("w") as sink:  # the witness with seconds of socket buffer: on a loaded machine it kept ~half
        dump = processes(["candump", "-L", "-r", str(WITNESS_BUFFER_BYTES), CHANNEL], stdout=sink)
    modules = processes([sys.executable, "-m", "mamba_hil.runners.modules_rig", "--robot", str(mission.robot_path),
                         "--channel", CHANNEL, "--plant-share", "0.1"])
    assert modules.stdout.readline().strip() == "joint modules running", modules.stderr.read()
    capture_file = tmp_path / "can.log"
    seconds = DURATION_S / 3
    driver = processes([sys.executable, "-c", DRIVER, str(scenario_file), CHANNEL, str(seconds), str(capture_file)])
    _, err = driver.communicate(timeout=seconds + 60)
    assert driver.returncode == 0, err
    modules.send_signal(signal.SIGTERM)
    modules.communicate(timeout=30)
    dump.send_signal(signal.SIGINT)
    dump.communicate(timeout=30)
    frames = parse_candump_log(dump_file.read_text())
    captured = parse_candump_log(capture_file.read_text())
    references = len(mission.robot.modules) * seconds * mission.scenario.control.rate_hz
    assert len(captured) > 1.5 * references  # both directions
    # candump ran before and after the capture: take its frames from the capture's first (found by its content
    # at the nearest time: the two round the kernel's nanosecond stamp to microseconds differently, and the
    # capture's stamps are moved by its clock offset) to a tolerance before the capture's last. Not up to the
    # last one's time plus the tolerance: frames of that millisecond after the capture's end are not the
    # capture's (that raced the bus: "candump saw 281#...; the capture has not"). Every frame candump saw is in
    # the capture, in the same order and at the same time; under load candump's own socket may drop some, so
    # the capture may hold more.
    start = min((k for k, f in enumerate(frames) if f[2:] == captured[0][2:]), key=lambda k: abs(frames[k][0] - captured[0][0]))
    witnessed = [f for f in frames[start:] if f[0] < captured[-1][0] - STAMP_TOLERANCE_S]
    # A frame candump dropped is passed over by its time, never matched to a later frame of the same
    # content (the counters in the frames wrap after 256).
    k = 0
    for stamp, _, ident, data in witnessed:
        while k < len(captured) and (captured[k][2:] != (ident, data) or captured[k][0] < stamp - STAMP_TOLERANCE_S):
            k += 1
        assert k < len(captured), f"candump saw {ident:03X}#{data.hex()} at {stamp}; the capture has not"
        assert abs(captured[k][0] - stamp) <= STAMP_TOLERANCE_S, (ident, data.hex(), stamp, captured[k][0])
        k += 1
    assert len(witnessed) >= 0.9 * len(captured)
