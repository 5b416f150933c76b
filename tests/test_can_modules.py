"""Emulated joint modules with the daemon's driver in lockstep on an in-process virtual bus."""

from __future__ import annotations

import can
import cantools
import numpy as np
import pytest

from drivers.joint_bus import JointBus
from drivers.joint_protocol import DBC_PATH
from mamba_core.config import CONFIG_DIR, load_robot
from mamba_core.driver_specs import joint_bus_spec
from mamba_vocabulary import FaultKind, SimFaultKind
from sim_plant.joint_modules import EmulatedModules, plant_command, watchdog_mode

DB = cantools.database.load_file(str(DBC_PATH))
ROBOT = load_robot(CONFIG_DIR / "robot" / "mamba.yaml")
WATCHDOG = ROBOT.module_watchdog
DT = 0.01  # lockstep tick


class FakePlant:
    """Test double of sim_plant.plant.Plant's joint interface: ideal servos, a log of mode changes."""

    def __init__(self, n_joints: int) -> None:
        self.phi = np.zeros(n_joints)
        self.reference = np.zeros(n_joints)
        self.mode = ["servo"] * n_joints
        self.mode_log: list[tuple[int, str]] = []

    def set_reference(self, joint: int, angle_rad: float) -> None:
        self.reference[joint - 1] = angle_rad

    def set_mode(self, joint: int, mode: str) -> None:
        self.mode[joint - 1] = mode
        self.mode_log.append((joint, mode))

    def step(self) -> None:
        servo = np.array([m == "servo" for m in self.mode])
        self.phi = np.where(servo, self.reference, self.phi)

    def joint_angles(self) -> np.ndarray:
        return self.phi.copy()


class Rig:
    def __init__(self, robot=ROBOT) -> None:
        channel = f"test_can_modules_{id(self)}"
        self.t = 0.0
        self._buses = [can.Bus(interface="virtual", channel=channel) for _ in range(3)]
        self.plant = FakePlant(robot.n_joints)
        self.daemon = JointBus(joint_bus_spec(robot), bus=self._buses[0], clock=lambda: self.t)
        self.modules = EmulatedModules(robot, self.plant, bus=self._buses[1])
        self.sniffer = self._buses[2]

    def run(self, seconds: float, phi=None, every: int = 2, enable: bool = True) -> None:
        """Advance in lockstep; send ``phi`` (if given) every ``every`` ticks."""
        for k in range(round(seconds / DT)):
            if phi is not None and k % every == 0:
                self.daemon.send_references(phi(self.t) if callable(phi) else phi, enable=enable)
            self.modules.tick(self.t)
            self.plant.step()
            self.daemon.poll()
            self.t = round(self.t + DT, 9)

    def sniffed(self) -> list[can.Message]:
        out = []
        while (msg := self.sniffer.recv(timeout=0)) is not None:
            out.append(msg)
        return out

    def close(self) -> None:
        self.daemon.close()
        self.modules.close()
        for bus in self._buses:
            bus.shutdown()


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


PHI = np.radians(np.linspace(-30, 30, ROBOT.n_joints))


def test_references_reach_the_plant_and_status_reports_them(rig):
    rig.run(0.5, PHI)
    assert np.allclose(rig.plant.reference, PHI, atol=1e-4)
    assert np.allclose(rig.daemon.joint_angles(), PHI, atol=1e-4)
    status = rig.daemon.status()
    assert sorted(status) == sorted(m.node_id for m in ROBOT.modules)
    for s in status.values():
        assert s.mode == "tracking" and s.enabled and not s.faults and s.reference_lag <= 1
        if s.axis == "vertical":
            assert s.angle == 0.0
    assert rig.daemon.stats.malformed == rig.daemon.stats.unknown_id == 0
    assert rig.modules.stats.rejected == 0


def test_status_rate_and_every_frame_decodes_with_cantools(rig):
    rig.run(1.0, PHI)
    per_id: dict[int, int] = {}
    for msg in rig.sniffed():
        DB.decode_message(msg.arbitration_id, msg.data)  # raises if anything is off
        per_id[msg.arbitration_id] = per_id.get(msg.arbitration_id, 0) + 1
    for module in ROBOT.modules:
        assert per_id[DB.get_message_by_name(f"JointStatus_{module.node_id:02d}").frame_id] == 50
        assert per_id[DB.get_message_by_name(f"JointRef_{module.node_id:02d}").frame_id] == 50


def test_watchdog_holds_then_falls_back_to_zero_with_the_fault_bits(rig):
    rig.run(0.5, PHI)  # references at every even tick, the last one at t = 0.48
    timeline = []
    for _ in range(50):  # the daemon falls silent; one status period (two ticks) at a time
        rig.run(2 * DT)
        s = rig.daemon.status()[1]
        age = rig.t - 2 * DT - 0.48  # the status went out in the first tick of the pair
        timeline.append((age, s.mode, s.faults, rig.plant.reference[0]))
    timeout, hold = WATCHDOG.reference_timeout_s, WATCHDOG.hold_s
    for age, mode, faults, reference in timeline:
        if age <= timeout - 1e-9:
            assert mode == "tracking" and not faults and reference == pytest.approx(PHI[0], abs=1e-4)
        elif timeout + 1e-9 < age <= timeout + hold - 1e-9:
            assert mode == "hold" and faults == {"reference_timeout"}
            assert reference == pytest.approx(PHI[0], abs=1e-4)
        elif age > timeout + hold + 1e-9:
            assert mode == "zero" and faults == {"reference_timeout", "watchdog_fallback"}
            assert reference == 0.0 and rig.plant.mode[0] == "servo"
    modes = [m for _, m, _, _ in timeline]
    assert modes[0] == "tracking" and "hold" in modes and modes[-1] == "zero"
    rig.run(0.1, PHI)  # a valid reference again: back to tracking, faults cleared
    s = rig.daemon.status()[1]
    assert s.mode == "tracking" and not s.faults


def test_watchdog_falls_back_to_limp_when_configured():
    robot = ROBOT.model_copy(update={"module_watchdog": WATCHDOG.model_copy(update={"then": "limp"})})
    rig = Rig(robot)
    try:
        rig.run(0.5, PHI)
        rig.run(WATCHDOG.reference_timeout_s + WATCHDOG.hold_s + 0.1)
        s = rig.daemon.status()[3]
        assert s.mode == "limp" and "watchdog_fallback" in s.faults
        assert set(rig.plant.mode) == {"limp"}
    finally:
        rig.close()


def test_watchdog_mode_sequence():
    def mode(age):
        return watchdog_mode(reference_enabled=True, last_valid_t=10.0, now=10.0 + age,
                             watchdog=WATCHDOG)

    assert mode(0.0) == mode(WATCHDOG.reference_timeout_s) == "tracking"
    assert mode(WATCHDOG.reference_timeout_s + 0.01) == "hold"
    assert mode(WATCHDOG.reference_timeout_s + WATCHDOG.hold_s + 0.01) == WATCHDOG.then
    assert watchdog_mode(reference_enabled=True, last_valid_t=None, now=1.0,
                         watchdog=WATCHDOG) == "disabled"
    assert watchdog_mode(reference_enabled=False, last_valid_t=1.0, now=1.0, watchdog=WATCHDOG) == "disabled"
    assert plant_command("zero", 0.4, stuck=False) == ("servo", 0.0)
    assert plant_command("hold", 0.4, stuck=False) == ("servo", 0.4)
    assert plant_command("disabled", 0.4, stuck=False)[0] == "limp"
    assert plant_command("tracking", 0.4, stuck=True)[0] == "stuck"


def test_enable_bit_off_keeps_the_joints_limp_and_the_watchdog_fed(rig):
    rig.run(0.3, PHI)
    rig.run(1.0, PHI, enable=False)
    assert set(rig.plant.mode) == {"limp"}
    assert all(s.mode == "disabled" and not s.enabled and not s.faults for s in rig.daemon.status().values())
    rig.run(0.1, PHI)
    assert set(rig.plant.mode) == {"servo"}
    assert all(s.mode == "tracking" and s.enabled for s in rig.daemon.status().values())


def test_out_of_range_and_repeated_references_are_rejected(rig):
    rig.run(0.2, PHI)
    message = DB.get_message_by_name("JointRef_01")
    too_far = message.encode({"AngleRef": ROBOT.joints.limit_rad + 0.1, "Enable": 1, "Counter": 77})
    sender = rig.sniffer
    sender.send(can.Message(arbitration_id=message.frame_id, is_extended_id=False, data=too_far))
    rig.run(2 * DT)
    assert rig.plant.reference[0] == pytest.approx(PHI[0], abs=1e-4)
    assert "reference_rejected" in rig.daemon.status()[1].faults
    ok = message.encode({"AngleRef": 0.1, "Enable": 1, "Counter": 78})
    for _ in range(2):  # the second copy repeats the counter: rejected
        sender.send(can.Message(arbitration_id=message.frame_id, is_extended_id=False, data=ok))
    rig.run(2 * DT)  # one status period
    assert rig.plant.reference[0] == pytest.approx(0.1, abs=1e-4)
    assert rig.modules.stats.rejected == 2
    assert rig.daemon.status()[1].applied_counter == 78


@pytest.mark.parametrize("fault, node, check", [
    ("leak", 5, lambda s: s.leak and "leak" in s.faults),
    ("over_temperature", 6, lambda s: "over_temperature" in s.faults and s.temperature_c > 70),
])
def test_injected_faults_show_in_the_daemons_status(rig, fault, node, check):
    rig.run(0.2, PHI)
    rig.modules.inject(node, fault)
    rig.run(0.1, PHI)
    status = rig.daemon.status()
    assert check(status[node])
    assert all(not s.faults for n, s in status.items() if n != node)
    rig.modules.clear(node)
    rig.run(0.1, PHI)
    assert not rig.daemon.status()[node].faults


def test_injected_silence_makes_the_module_silent(rig):
    rig.run(0.2, PHI)
    rig.modules.inject(9, SimFaultKind.SILENT)
    rig.run(0.5, PHI)
    assert rig.daemon.silent_modules(0.3) == [9]
    assert rig.plant.reference[4] == pytest.approx(PHI[4], abs=1e-4)  # it still listens
    rig.modules.clear(9)
    rig.run(0.1, PHI)
    assert rig.daemon.silent_modules(0.3) == []


def test_injected_stuck_joint_stops_following(rig):
    rig.run(0.2, PHI)
    rig.modules.inject(3, SimFaultKind.STUCK)  # node 3 drives joint 2
    rig.run(0.3, -PHI)
    angles = rig.daemon.joint_angles()
    assert rig.plant.mode[1] == "stuck"
    assert angles[1] == pytest.approx(PHI[1], abs=1e-4)
    assert np.delete(angles, 1) == pytest.approx(np.delete(-PHI, 1), abs=1e-4)


def test_an_angle_offset_shifts_the_reported_angle_not_the_joint(rig):
    rig.run(0.2, PHI)
    rig.modules.offset_angle(3, -1.2)  # node 3 drives joint 2
    rig.run(0.1, PHI)
    angles = rig.daemon.joint_angles()
    assert angles[1] == pytest.approx(PHI[1] - 1.2, abs=1e-3)
    assert rig.plant.joint_angles()[1] == pytest.approx(PHI[1], abs=1e-3)  # the servo tracks on
    assert np.delete(angles, 1) == pytest.approx(np.delete(PHI, 1), abs=1e-3)
    rig.modules.clear(3)
    rig.run(0.1, PHI)
    assert rig.daemon.joint_angles()[1] == pytest.approx(PHI[1], abs=1e-3)


def test_inject_rejects_unknown_faults(rig):
    for unknown in ("fire", "silence", FaultKind.POSE_TIMEOUT, FaultKind.MODULE_SILENT, SimFaultKind.ANGLE_OFFSET):
        with pytest.raises(ValueError):
            rig.modules.inject(1, unknown)


def test_lockstep_runs_are_deterministic():
    def trace():
        r = Rig()
        try:
            r.run(1.0, lambda t: PHI * np.sin(3 * t), every=2)
            r.run(0.8)
            return [(m.arbitration_id, bytes(m.data)) for m in r.sniffed()]
        finally:
            r.close()

    first, second = trace(), trace()
    assert first == second and len(first) > 1000


def test_modules_ignore_garbage(rig):
    rig.sniffer.send(can.Message(arbitration_id=0x201, is_extended_id=False, data=b"\x01"))
    rig.sniffer.send(can.Message(arbitration_id=0x555, is_extended_id=False, data=b"\x01" * 8))
    rig.sniffer.send(can.Message(arbitration_id=0x201, is_extended_id=True, data=b"\0" * 4))
    rig.run(0.1, PHI)
    assert (rig.modules.stats.malformed, rig.modules.stats.unknown_id) == (1, 2)
    assert np.allclose(rig.plant.reference, PHI, atol=1e-4)
