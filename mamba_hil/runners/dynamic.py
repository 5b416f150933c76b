"""The guidance core driving the dynamic plant directly, in one process and without wires.

Poses reach the control loop at the lab's mocap stream rate (with the scenario's mocap noise and
dropouts), the measured joint angles straight from the plant; the references go straight to the
servos. It is the dynamic sibling of the kinematic preview and the reference for the wired runs.

Many such runs can share one :class:`sim_plant.batch.BatchPlant` (:class:`DynamicBatch`, what a sweep
runs): the compiled stepper advances every robot at once, each in its own current, while each robot
keeps its own ControlLoop, mocap noise and summary, so a robot's run is the run it has alone. A run
alone (:func:`run_closed_loop`, ``mamba-hil dynamic``) is a batch of one. Missions can share a batch
when their plants differ at most in the current: the same robot, plant step, control and pose rates
(:func:`batch_key`).
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from mamba_core.config import Mission, Obstacle
from mamba_hil.control_loop import ControlLoop, ModuleHealth, Sink, run_time_limit_s
from mamba_hil.runners.run_loop import SimulatedClock, Tick, tick_until
from mamba_hil.runners.true_course import TrueCourse
from mamba_vocabulary.samples import ObstacleFrame, PoseSample
from sim_plant.batch import BatchPlant
from sim_plant.mocap_noise import MocapNoise
from sim_plant.params import PlantParams
from sim_plant.plant import Plant, mission_params


class MocapView:
    """What a mocap system would report of the plant's head body (:mod:`sim_plant.mocap_noise`),
    with frame numbers."""

    def __init__(self, mission: Mission) -> None:
        self.noise = MocapNoise(mission.scenario.sim.mocap, mission.scenario.seed)
        self.frame = 0

    def sample(self, t: float, plant: Plant) -> PoseSample:
        self.frame += 1
        seen = self.noise.observe(plant.head_marker_pose())
        if seen is None:
            return PoseSample.invalid(t, self.frame)
        x, y, z, heading = seen
        return PoseSample(t, self.frame, x, y, z, math.remainder(heading, 2 * math.pi))


def batch_key(mission: Mission) -> tuple[PlantParams, float, int, int]:
    """Missions with equal keys can run in one batch: the plant without its current, the control
    period, plant steps per tick and ticks per pose. A ConfigError if the plant step is unstable."""
    s = mission.scenario
    tick = 1.0 / s.control.rate_hz
    substeps = max(1, int(round(tick / s.sim.step_s)))
    pose_every = max(1, int(round(s.control.rate_hz / mission.lab.qtm.stream_rate_hz)))
    return replace(mission_params(mission), current=(0.0, 0.0)), tick, substeps, pose_every


@dataclass
class RobotRun:
    """One mission's closed loop on one robot of a batch; ``error``: what ended it if it raised."""

    mission: Mission
    plant: Plant  # the robot's view of the batch
    loop: ControlLoop
    limit_ticks: int
    ticks: int = 0
    summary: dict | None = None
    error: Exception | None = None

    # Where the cameras see an obstacle body at ``now`` (None: not tracked): the scenario's track, as the
    # emulated QTM serves it; a test may replace it (a body lost, one that teleports).
    obstacle_view: Callable[[Obstacle, float], tuple[float, float] | None] = lambda ob, now: ob.position(now)

    def __post_init__(self) -> None:
        self.mocap = MocapView(self.mission)
        self.truth = TrueCourse(self.loop)
        self._bind_bodies(self.mission)
        self.loop.mission_listeners.append(self._mission_changed)

    def _bind_bodies(self, mission: Mission) -> None:
        bodies = {ob.body: ob for ob in mission.obstacles if ob.body is not None}
        self._body_order = [bodies[b.name] for b in mission.lab.qtm.obstacles.bodies if b.name in bodies]

    def _mission_changed(self, mission: Mission, now: float) -> None:
        """A mission change took effect (``ctl mission``): the simulated world now holds its obstacles (a body's
        obstacle on its new track; the truth follows them itself)."""
        self._bind_bodies(mission)

    @property
    def running(self) -> bool:
        return self.error is None and not self.loop.lifecycle.finished and self.ticks < self.limit_ticks

    def control(self, now: float, pose_due: bool, joint_angles: np.ndarray) -> np.ndarray:
        """The references of this tick (after the pose of this tick, if one is due)."""
        if pose_due:
            if self._body_order:  # the frame's obstacle bodies first, as the QTM driver hands them over
                self.loop.on_obstacles(ObstacleFrame(now, self.ticks, tuple(
                    self.obstacle_view(ob, now) for ob in self._body_order)), now)
            self.loop.on_pose(self.mocap.sample(now, self.plant), now, source="sim")
        return self.loop.tick(now, ModuleHealth(joint_angles)).horizontal

    def observe(self, now: float, pose_due: bool, finite: bool, cm: np.ndarray) -> None:
        """The plant after this tick's steps: a non-finite state aborts, the true CM goes to the summary."""
        self.truth.check_finite(now, finite, self.plant.t)
        self.truth.add(now, cm, self.loop.last_step if pose_due else None)
        self.ticks += 1

    def finish(self, tick: float) -> None:
        loop = self.loop
        summary = {**self.truth.result(), **loop.ending(), "sim_time_s": round(self.ticks * tick, 3)}
        summary["outcome"] = loop.judge(summary).as_dict()
        self.summary = summary


class DynamicBatch:
    """Missions of one :func:`batch_key` on one BatchPlant, ticked together; each robot's run ends when
    its own lifecycle (or time limit) ends it, or when its control raises (``error``: the others go on)."""

    def __init__(self, missions: Sequence[Mission], sinks: Sequence[Sink | None] | None = None) -> None:
        keys = {batch_key(m) for m in missions}
        if len(keys) != 1:
            raise ValueError(f"a batch needs missions of one plant, control and pose rate; got {len(keys)} kinds")
        params, self.tick, self.substeps, self.pose_every = keys.pop()
        self.plant = BatchPlant(params, len(missions), currents=[m.scenario.sim.current_m_s for m in missions])
        self.plant.reset(cm=np.array([m.scenario.start.position for m in missions], dtype=float),
                         heading=np.array([math.radians(m.scenario.start.heading_deg) for m in missions]))
        sinks = sinks or [None] * len(missions)
        self.runs = [RobotRun(m, Plant.view(self.plant, i), ControlLoop(m, sink), int(run_time_limit_s(m.scenario) / self.tick))
                     for i, (m, sink) in enumerate(zip(missions, sinks, strict=True))]
        self._references = np.zeros((len(missions), params.n_joints))
        self._running = list(range(len(self.runs)))
        self.ticks = 0
        self._retire()

    def _retire(self) -> None:
        """Finish the runs that ended and drop them from the ticking."""
        still = [i for i in self._running if self.runs[i].running]
        if len(still) != len(self._running):
            for i in sorted(set(self._running) - set(still)):
                if self.runs[i].error is None:
                    self.runs[i].finish(self.tick)
            self._running = still

    def step(self) -> bool:
        """One control tick of every robot still running and the plant steps after it; False once none is."""
        runs, running = self.runs, self._running
        if not running:
            return False
        now = self.ticks * self.tick
        pose_due = self.ticks % self.pose_every == 0
        angles = self.plant.joint_angles()
        for i in running:
            try:
                self._references[i] = runs[i].control(now, pose_due, angles[i])
            except Exception as exc:  # one robot's failure is its result, never the batch's
                runs[i].error = exc
        self.plant.set_references(self._references)
        self.plant.step(self.substeps)
        finite = np.isfinite(self.plant.y).all(axis=1)
        cm = self.plant.cm
        for i in running:
            if runs[i].error is None:
                try:
                    runs[i].observe(now, pose_due, bool(finite[i]), cm[i])
                except Exception as exc:  # likewise
                    runs[i].error = exc
        self.ticks += 1
        self._retire()
        return True

    def run(self) -> list[RobotRun]:
        """Every robot's run to its end, in the missions' order: the run loop ticks the batch on simulated time."""
        clock = SimulatedClock(self.tick, ticks=self.ticks)
        asyncio.run(tick_until(clock, self._tick, lambda: not self._running))
        return self.runs

    def _tick(self, tick: Tick) -> None:
        self.step()


def run_closed_loop(mission: Mission, sink: Sink | None = None) -> tuple[dict, ControlLoop]:
    """Run the scenario to its end; the summary uses the plant's true CM."""
    (run,) = DynamicBatch([mission], [sink]).run()
    if run.error is not None:
        raise run.error
    assert run.summary is not None  # run() finishes every run that did not raise
    return run.summary, run.loop
