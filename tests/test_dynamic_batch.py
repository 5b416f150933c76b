"""The batched dynamic runner: robots stepped together on one BatchPlant, each in its own current and with
its own control loop, give exactly the results they give alone; a robot that fails fails alone."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from mamba_core.config import DEFAULT_SCENARIO, load_mission
from mamba_hil.runners.dynamic import DynamicBatch, run_closed_loop
from mamba_vocabulary import StopReason
from sim_plant.batch import BatchPlant
from sim_plant.params import PlantParams
from sim_plant.plant import Plant

FIG7 = load_mission(DEFAULT_SCENARIO)
# (r_m margin, obstacle offset, current, seed): each axis of the fig7-1000 sweep takes another value
VARIANTS = [(1.0, -0.3, (0.0, 0.0), 0), (2.0, 0.3, (0.02, 0.0), 1), (1.5, 0.0, (0.0, 0.02), 2), (1.0, 0.5, (-0.02, 0.01), 3)]


def variant(margin: float, offset: float, current: tuple[float, float], seed: int, duration_s: float = 40.0):
    s = FIG7.scenario
    return FIG7.with_scenario(s.model_copy(update={
        "guidance": s.guidance.model_copy(update={"r_m_margin": margin}),
        "obstacles": [s.obstacles[0].model_copy(update={"center": (8.0, offset)})],
        "sim": s.sim.model_copy(update={"current_m_s": current}),
        "seed": seed, "duration_s": duration_s}))


MISSIONS = [variant(*v) for v in VARIANTS]


@pytest.fixture(scope="module")
def alone() -> list[dict]:
    return [run_closed_loop(m)[0] for m in MISSIONS]


def test_robots_in_their_own_currents_step_exactly_like_single_plants():
    params = PlantParams.from_robot(FIG7.robot, step_s=0.01)
    currents = np.array([(0.0, 0.0), (0.05, -0.02), (-0.03, 0.04)])
    batch = BatchPlant(params, 3, currents=currents)
    singles = [Plant(replace(params, current=tuple(c))) for c in currents]
    refs = 0.5 * np.sin(np.arange(3)[:, None] + np.arange(params.n_joints)[None, :])
    batch.set_references(refs)
    for plant, row in zip(singles, refs, strict=True):
        for j, ref in enumerate(row, start=1):
            plant.set_reference(j, float(ref))
        plant.step(200)
    batch.step(200)
    for k, plant in enumerate(singles):
        assert np.array_equal(batch.y[k], plant._batch.y[0])
    assert not np.array_equal(batch.cm[0], batch.cm[1])  # the currents did act


def test_a_batch_gives_every_robot_the_summary_of_its_run_alone(alone):
    batch = DynamicBatch(MISSIONS)
    assert np.array_equal(batch.plant.currents, [m.scenario.sim.current_m_s for m in MISSIONS])  # see the test above
    runs = batch.run()
    assert [r.error for r in runs] == [None] * len(MISSIONS)
    assert [r.summary for r in runs] == alone
    assert len({str(s) for s in alone}) == len(alone) and any(s["mode_switches"] for s in alone)


def test_a_robot_whose_plant_goes_non_finite_fails_alone(alone):
    batch = DynamicBatch(MISSIONS)
    for _ in range(100):
        batch.step()
    batch.plant.y[1, 3] = np.nan  # as a blow-up of that robot's integration would leave it
    runs = batch.run()
    assert runs[1].summary["stop"]["reason"] == StopReason.PLANT_NON_FINITE
    assert runs[1].summary["outcome"]["exit_name"] == "fault" and runs[1].summary["sim_time_s"] == pytest.approx(2.02)
    assert [r.summary for i, r in enumerate(runs) if i != 1] == [s for i, s in enumerate(alone) if i != 1]


class BrokenSink:
    """A log sink that breaks at 5 s: the control loop writing to it raises."""

    def write(self, channel: str, message: dict, t: float) -> None:
        if t >= 5.0:
            raise OSError("disk full")


def test_a_robot_whose_control_raises_fails_alone(alone):
    runs = DynamicBatch(MISSIONS, [None, None, BrokenSink(), None]).run()
    assert isinstance(runs[2].error, OSError) and runs[2].summary is None
    assert [r.summary for i, r in enumerate(runs) if i != 2] == [s for i, s in enumerate(alone) if i != 2]
    with pytest.raises(OSError, match="disk full"):  # alone, the run raises as it always did
        run_closed_loop(MISSIONS[2], BrokenSink())


def test_missions_of_different_plants_are_not_batched():
    s = FIG7.scenario
    finer = FIG7.with_scenario(s.model_copy(update={"sim": s.sim.model_copy(update={"step_s": s.sim.step_s / 2})}))
    with pytest.raises(ValueError, match="one plant"):
        DynamicBatch([FIG7, finer])
