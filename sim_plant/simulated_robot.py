"""The simulated robot as one block: the plant, the emulated joint modules on the CAN bus, the emulated
QTM server and the scenario's rehearsed faults (``sim.faults``, :mod:`sim_plant.faults`).

Whatever clock drives it (the lockstep field run's simulated one, ``mamba-hil sim`` and
``mamba-hil run --with-sim`` on the wall clock, the modules-only HIL rig), the robot moves on in one
:meth:`SimulatedRobot.step` a moment, advanced by the one run loop (:mod:`mamba_hil.runners.run_loop`):
the faults due at ``t`` are applied to the modules (or the bus), the modules read what the bus brought,
command their servos and send status, then the plant integrates on, each camera capture falling due on
the way taken (with the mocap faults applied) and queued. :meth:`SimulatedRobot.publish` hands the
queued captures to the QTM emulator: at once in lockstep, at the capture's moment in real time.

So stepping, capturing, fault injection and the ``/truth`` message exist once, here.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import can

from drivers.can_endpoint import open_bus
from drivers.inprocess_bus import InProcessBus, inject_bus_off
from mamba_core.config import Mission
from mamba_core.config.lab import QtmSpec
from mamba_core.config.scenario import MocapSim, SimFault
from mamba_core.driver_specs import can_channel
from mamba_vocabulary import SimFaultKind
from sim_plant.faults import Capture, FaultSchedule, loses_frames
from sim_plant.joint_modules import EmulatedModules
from sim_plant.lossy_bus import LossyBus
from sim_plant.plant import Plant
from sim_plant.qtm_server import QtmServer

STEP_TOLERANCE_S = 1e-9  # float slack when the plant's time is compared with a capture's or a step's end


def _stream_divisor(capture_rate_hz: float, stream_rate_hz: float) -> int:
    """Every how many capture frames the daemon's stream carries one: its driver asks for
    ``frequency:<whole Hz>``, which the emulator (as QTM) turns into a divisor of the capture rate."""
    return max(1, round(capture_rate_hz / max(1, round(stream_rate_hz))))


class UnsupportedFault(ValueError):
    """A scheduled fault that this robot's bus or cameras cannot produce (one line, naming it)."""


class SimulatedRobot:
    """``plant`` with ``modules`` on it, seen by ``server`` (None: no cameras) at ``capture_rate_hz``,
    with ``faults`` applied. ``stream_divisor``: the daemon's stream carries every that many frames
    (a glitch hits one it gets). ``bus_channel``: the in-process CAN channel of the modules (bus-off).

    Use :meth:`for_mission` to build one from a mission; the robot owns what it was given and
    :meth:`close` releases it (the QTM server is started and stopped by its caller, being async).
    """

    def __init__(self, plant: Plant, modules: EmulatedModules, server: QtmServer | None = None, *,
                 capture_rate_hz: float = 100.0, stream_divisor: int = 1, faults: Sequence[SimFault] = (), seed: int = 0,
                 bus_channel: str | None = None, lossy: LossyBus | None = None, owned_bus: can.BusABC | None = None) -> None:
        self.plant, self.modules, self.server = plant, modules, server
        self.schedule = FaultSchedule(faults, seed)
        mocap = [f.kind for f in faults if f.kind.target == "mocap"]
        if mocap and server is None:
            raise UnsupportedFault(f"sim.faults: {mocap[0]} needs the QTM emulator, which this simulated robot has not")
        if SimFaultKind.BUS_OFF in self.schedule.kinds:
            if bus_channel is None:
                raise UnsupportedFault("sim.faults: bus_off needs the in-process CAN bus (lockstep, run --with-sim): "
                                       "a SocketCAN interface does not go bus-off on request")
        if loses_frames(faults):
            if lossy is None:
                raise UnsupportedFault("sim.faults: CAN frame loss needs the modules' end of the bus to be a LossyBus")
            lossy.lose = lambda way: self.schedule.lose_frame(self.plant.t)
        self._bus_channel = bus_channel
        self._lossy, self._owned_bus = lossy, owned_bus
        self._capture_period = 1.0 / capture_rate_hz
        self._next_capture = 0.0
        self._stream_divisor = stream_divisor
        self._frame = 0  # the QTM frame number of the last capture (as the emulator numbers them)
        self._queued: list[Capture] = []

    @classmethod
    def for_mission(cls, mission: Mission, *, bus: can.BusABC | None = None, qtm_spec: QtmSpec | None = None,
                    mocap_sim: MocapSim | None = None) -> "SimulatedRobot":
        """The mission's robot on ``bus`` (default: the lab's CAN interface, opened here), served by a
        QTM emulator of ``qtm_spec`` and ``mocap_sim`` (default: the lab's and the scenario's)."""
        s = mission.scenario
        mocap_sim = mocap_sim or s.sim.mocap
        qtm_spec = qtm_spec or mission.lab.qtm
        plant = Plant.for_mission(mission)
        owned = None
        if bus is None:
            bus = owned = open_bus(can_channel(mission.lab.can))
        lossy = LossyBus(bus, lambda way: False, owns_bus=False) if loses_frames(s.sim.faults) else None
        try:
            modules = EmulatedModules(mission.robot, plant, bus=lossy or bus)
            # The lab's obstacle bodies are the scenario's obstacles of those names, on their tracks (issue 26).
            bodies = [(ob.body, ob.position) for ob in mission.obstacles if ob.body is not None]
            server = QtmServer(qtm_spec, mocap_sim, seed=s.seed, obstacle_bodies=bodies)
            return cls(plant, modules, server, capture_rate_hz=mocap_sim.capture_rate_hz,
                       stream_divisor=_stream_divisor(mocap_sim.capture_rate_hz, qtm_spec.stream_rate_hz),
                       faults=s.sim.faults,
                       seed=s.seed, bus_channel=bus.channel_id if isinstance(bus, InProcessBus) else None,
                       lossy=lossy, owned_bus=owned)
        except BaseException:
            for end in (lossy, owned):
                if end is not None:
                    end.shutdown()
            raise

    def step(self, t: float, until: float, budget_s: float | None = None) -> None:
        """The robot's moment at ``t``: the faults due at ``t``, the modules' tick (references in, servo
        commands, status out), then the plant on to ``until``, each capture due on the way queued for
        :meth:`publish`. ``budget_s``: the plant stops after that much wall time even if short of ``until``
        (a rig whose plant cannot keep up still keeps its modules' status schedule: it catches up later)."""
        for fault in self.schedule.due(t):
            # SimFault holds a node for the module kinds and a value for the kinds with a unit (validated);
            # a bus-off is refused at construction without the channel
            if fault.kind is SimFaultKind.BUS_OFF:
                assert self._bus_channel is not None and fault.value is not None
                inject_bus_off(self._bus_channel, fault.value)
            elif fault.kind is SimFaultKind.ANGLE_OFFSET:
                assert fault.node is not None and fault.value is not None
                self.modules.offset_angle(fault.node, fault.value)
            else:
                assert fault.node is not None
                self.modules.inject(fault.node, fault.kind)
        self.modules.tick(t)
        plant = self.plant
        last_start = until - plant.params.step_s + STEP_TOLERANCE_S  # a step that starts by then ends by until
        give_up = None if budget_s is None else time.monotonic() + budget_s
        self._capture()  # one due where the plant stands (its first, at t = 0, unless publish took it)
        while plant.t <= last_start:
            plant.step()
            self._capture()
            if give_up is not None and time.monotonic() >= give_up:
                break

    def _capture(self) -> None:
        """Queue every capture due at the plant's time (none without cameras)."""
        if self.server is None:
            return
        plant = self.plant
        while plant.t + STEP_TOLERANCE_S >= self._next_capture:
            frame = self.schedule.capture(plant.t, plant.head_marker_pose(),
                                          streamed=(self._frame + 1) % self._stream_divisor == 0)
            if frame.new_measurement:  # numbered afresh from this frame on: a glitch due with it waits
                self._frame = 0
            self._frame += 1
            self._queued.append(frame)
            self._next_capture += self._capture_period

    def publish(self) -> int:
        """Hand the captures due so far (the first, at the plant's start, included) to the QTM emulator, in
        capture order; how many."""
        self._capture()
        queued, self._queued = self._queued, []
        server = self.server
        if server is None:  # no cameras: nothing was captured
            return 0
        for frame in queued:
            if frame.new_measurement:
                server.new_measurement()
            server.publish(frame.t, frame.pose, frame.extra_latency_s)
        return len(queued)

    def truth(self, t: float) -> dict:
        """The ``/truth`` message at ``t``: the plant's true CM, heading and joint angles."""
        plant = self.plant
        return {"t": t, "cm_x": float(plant.cm[0]), "cm_y": float(plant.cm[1]), "heading": float(plant.heading),
                "joint_angles": plant.joint_angles().tolist()}

    def stats(self) -> dict:
        """The modules' counters, and the CAN frames the faults lost (``tx``: the modules', ``rx``: to them)."""
        return {"modules": vars(self.modules.stats),
                **({"can_frames_lost": dict(self._lossy.lost)} if self._lossy is not None else {})}

    @property
    def bus_description(self) -> str:
        """The CAN bus the modules are on, as python-can names it (``socketcan channel 'vcan0'``,
        ``in-process channel '…'``): what the robot uses, whatever the lab file says."""
        return str(self.modules.bus.channel_info)

    def close(self) -> None:
        self.modules.close()
        for end in (self._lossy, self._owned_bus):
            if end is not None:
                end.shutdown()
