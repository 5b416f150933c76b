"""Real-time rates for the SocketCAN tests, by kernel.

On a real Linux kernel with vcan the hardware-in-the-loop tests run the robot's own rates (50 Hz
references and status for 18 modules: 1800 frames/s). Inside the user-mode Linux kernel that
tools/vcan-run boots where the host has no SocketCAN, every system call is a ptrace round trip
(measured here: ~90 us for getppid, ~500 us for a CAN send), so two Python processes cannot carry
1800 frames/s in real time on its one virtual CPU; there the tests run the same code at a fifth of
the rates, with the timeouts stretched to match. Everything else (protocol, lifecycle, watchdog
outcomes, assertions) is the same.
"""

from __future__ import annotations

from pathlib import Path

import yaml

from mamba_core.config import CONFIG_DIR
from support.run_support import private_scenario

ROBOT_FILE = CONFIG_DIR / "robot" / "mamba.yaml"


def in_user_mode_linux() -> bool:
    try:
        return "User Mode Linux" in Path("/proc/cpuinfo").read_text()
    except OSError:
        return False


RATE_SCALE = 0.2 if in_user_mode_linux() else 1.0
# A run at these rates: at most this share of the ticks start late by more than a tenth of a period. On a
# real kernel 2 %. Inside user-mode Linux the share follows the host's speed as much as the code: 19 of 622
# ticks (3 %) on a VM 2.5 times slower than the one where the 2 % held (2026-12-24; tools/bench/daemon.py's
# calibration 1.1-1.5 s against 0.43-0.53 s), so there 10 %: a loop that stalls still fails it.
OVERRUN_BOUND = 0.1 if in_user_mode_linux() else 0.02
# Gap between flood frames: 5000 frames/s on a real kernel (2.8 times the robot's own 1800), 100 frames/s
# inside user-mode Linux, where each flood frame costs ~1.7 ms of the one CPU (sent once, read twice).
FLOOD_GAP_MS = 10.0 if in_user_mode_linux() else 0.2
# Loop timing under that flood. On a real kernel: at most 5 % of the ticks late by more than a tenth
# of a period, none by a whole period. Inside user-mode Linux the cost of a system call itself varies
# from run to run (ticks of 6 to 15 ms median measured in the same test), so only gross stalls count:
# at most 20 % of the ticks late, none by five periods.
FLOOD_OVERRUN_FRACTION, FLOOD_MAX_LATE_PERIODS = (0.2, 5.0) if in_user_mode_linux() else (0.05, 1.0)


def robot_file(tmp_path: Path) -> Path:
    """The robot file, with bus rates and module watchdog scaled for this kernel."""
    if RATE_SCALE == 1.0:
        return ROBOT_FILE
    data = yaml.safe_load(ROBOT_FILE.read_text())
    data["can"] = {k: v * RATE_SCALE for k, v in data["can"].items()}
    data["module_watchdog"]["reference_timeout_s"] /= RATE_SCALE
    out = tmp_path / "robot.yaml"
    out.write_text(yaml.safe_dump(data))
    return out


def scenario_file(tmp_path: Path, scenario: Path, duration_s: float | None = None) -> Path:
    """``scenario`` with the robot of :func:`robot_file` and the loop rate and timeouts scaled to match, on a
    lab of free ports and without the QTM emulator's discovery (``run_support.private_scenario``); its
    mission cut to ``duration_s`` when given."""
    data = yaml.safe_load(private_scenario(tmp_path, scenario, name=f"private-{scenario.name}").read_text())
    data["robot"] = str(robot_file(tmp_path))
    if duration_s is not None:
        data["duration_s"] = duration_s
    if RATE_SCALE != 1.0:
        control = data.setdefault("control", {})
        control["rate_hz"] = 50.0 * RATE_SCALE
        control["module_timeout_s"] = 0.3 / RATE_SCALE
        data.setdefault("sim", {}).setdefault("mocap", {})["capture_rate_hz"] = 20.0
    out = tmp_path / scenario.name
    out.write_text(yaml.safe_dump(data))
    return out
