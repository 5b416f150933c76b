"""Plant simulator benchmark: real-time factor of one robot, batch throughput, integration error.

    python3 tools/bench/plant.py [--quick] [--json] [--step-sweep] [--compile]

Runs on one core (BLAS threads pinned to 1); rates are per CPU second of this process, since the
machine is shared (the wall-clock real-time factor is printed alongside). The robot is config/robot/mamba.yaml (N = 10) swimming
the lab gait (alpha 30, omega 90 deg/s, delta 50) with references held at the CAN rate; the step is
the configured sim.step_s. The error is the CM distance after 20 s to RK4 at a tenth of the step.
``--compile`` also times the numba compilation of the plant's kernels in fresh processes, with an
empty cache directory and then with the cache it left.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import numpy as np  # noqa: E402

from mamba_core.config import CONFIG_DIR, load_robot  # noqa: E402
from mamba_core.config.scenario import ControlSpec, SimSpec  # noqa: E402
from sim_plant import dynamics, kernel, newton_euler  # noqa: E402
from sim_plant.batch import BatchPlant  # noqa: E402
from sim_plant.gait_study import Gait  # noqa: E402
from sim_plant.params import PlantParams  # noqa: E402
from sim_plant.plant import Plant  # noqa: E402
from sim_plant.stability import stiffest_mode  # noqa: E402

GAIT = Gait(math.radians(30), math.radians(90), math.radians(50))


def swim_batch(params: PlantParams, count: int, seconds: float, reference_rate_hz: float) -> tuple[BatchPlant, float]:
    """Swim ``count`` robots for ``seconds``; the CPU time it took."""
    plant = BatchPlant(params, count)
    per_hold = max(1, int(round(1.0 / (reference_rate_hz * params.step_s))))
    phases = np.linspace(0.0, 1.0, count)[:, None]  # robots differ a little
    start = time.process_time()
    for _ in range(int(round(seconds * reference_rate_hz))):
        plant.set_references(GAIT.angles(plant.t, params.n_joints) + 0.01 * phases)
        plant.step(per_hold)
    return plant, time.process_time() - start


def single_rtf(params: PlantParams, seconds: float, reference_rate_hz: float) -> tuple[float, float]:
    """Real-time factor (per CPU second, per wall second) of the Plant object driven joint by joint,
    as the closed loop drives it."""
    plant = Plant(params)
    plant.reset()
    per_hold = max(1, int(round(1.0 / (reference_rate_hz * params.step_s))))
    start, cpu = time.perf_counter(), time.process_time()
    for _ in range(int(round(seconds * reference_rate_hz))):
        for j, ref in enumerate(GAIT.angles(plant.t, params.n_joints), start=1):
            plant.set_reference(j, float(ref))
        plant.step(per_hold)
        plant.head_marker_pose()
    return seconds / (time.process_time() - cpu), seconds / (time.perf_counter() - start)


def step_errors(params: PlantParams, rate: float, steps: tuple[float, ...]) -> dict[float, float]:
    """CM error after 20 s of gait at each step, against RK4 at 0.001 s."""
    ref, _ = swim_batch(replace(params, step_s=0.001), 1, 20.0, rate)
    return {h: float(np.linalg.norm(swim_batch(replace(params, step_s=h), 1, 20.0, rate)[0].cm[0] - ref.cm[0])) for h in steps}


def evaluation_cost(params: PlantParams, count: int) -> dict[str, float]:
    """CPU microseconds per right-hand-side evaluation for ``count`` robots, per formulation."""
    rng = np.random.default_rng(0)
    n = params.n_links
    args = (rng.normal(0, 1, (count, n)), rng.normal(0, 1, (count, n)), rng.normal(0, 0.2, (count, 2)),
            rng.normal(0, 1, (count, n - 1)))
    out = {}
    formulations = (("closed_form", dynamics.accelerations), ("newton_euler", newton_euler.accelerations),
                    ("compiled", kernel.accelerations))
    for name, f in formulations:
        repeats = max(20, 4000 // count)
        start = time.process_time()
        for _ in range(repeats):
            f(params, *args)
        out[name] = (time.process_time() - start) / repeats * 1e6
    return out


FIRST_PLANT = (
    "import time; t = time.perf_counter(); from sim_plant.batch import BatchPlant; from sim_plant.params import PlantParams; "
    "from mamba_core.config import CONFIG_DIR, load_robot; "
    "BatchPlant(PlantParams.from_robot(load_robot(CONFIG_DIR / 'robot' / 'mamba.yaml'))).step(); print(time.perf_counter() - t)"
)


def compile_cost() -> dict[str, float]:
    """Seconds (wall, and CPU of the child) from import to the first step of a fresh process: with an
    empty numba cache directory, then with the cache that run wrote."""
    out = {}
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
        for name in ("cold", "cached"):
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            wall = subprocess.run([sys.executable, "-c", FIRST_PLANT], env=env, check=True, capture_output=True, text=True).stdout
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            out[f"{name}_wall_s"] = float(wall)
            out[f"{name}_cpu_s"] = after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="shorter runs (noisier figures)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--step-sweep", action="store_true", help="also the error at 0.002, 0.005, 0.01, 0.02 s")
    ap.add_argument("--compile", action="store_true", help="also the kernels' compile time, cold and cached")
    args = ap.parse_args()
    robot = load_robot(CONFIG_DIR / "robot" / "mamba.yaml")
    rate = ControlSpec().rate_hz  # the daemon's default control rate: one reference per period
    params = PlantParams.from_robot(robot, step_s=SimSpec().step_s)
    scale = 0.25 if args.quick else 1.0

    fine = replace(params, step_s=params.step_s / 10)
    a, _ = swim_batch(params, 1, 20.0, rate)
    b, _ = swim_batch(fine, 1, 20.0, rate)
    error = float(np.linalg.norm(a.cm[0] - b.cm[0]))

    rtf_cpu, rtf_wall = single_rtf(params, 60.0 * scale, rate)
    result = {"step_s": params.step_s, "cm_error_after_20s_m": error, "single_rtf": rtf_cpu, "single_rtf_wall": rtf_wall}
    for count, seconds in ((1, 60.0), (100, 10.0), (1000, 2.0)):
        _, wall = swim_batch(params, count, seconds * scale, rate)
        result[f"batch_{count}_robot_s_per_s"] = count * seconds * scale / wall
    result["stiffest_mode_per_s"] = stiffest_mode(params)
    for count in (1, 1000):
        result[f"eval_us_{count}"] = evaluation_cost(params, count)
    if args.step_sweep:
        result["cm_error_after_20s_by_step_m"] = step_errors(params, rate, (0.002, 0.005, 0.01, 0.02))
    if args.compile:
        result["compile_s"] = compile_cost()
    if args.json:
        print(json.dumps(result))
    else:
        print(f"step {result['step_s']} s (RK4); CM error after 20 s of gait vs step/10: {error:.2e} m")
        lam = result["stiffest_mode_per_s"]
        print(f"stiffest mode (linearised at rest): |lambda| = {lam:.1f} 1/s, step * |lambda| = {lam * params.step_s:.2f}")
        print(
            f"one robot (Plant object), N = {params.n_links}: real-time factor {rtf_cpu:.1f}x per CPU second "
            f"({rtf_wall:.1f}x wall clock on this shared machine)"
        )
        for count in (1, 100, 1000):
            print(f"batch of {count:4d}: {result[f'batch_{count}_robot_s_per_s']:8.0f} robot-seconds per CPU second")
        for count in (1, 1000):
            cost = result[f"eval_us_{count}"]
            print(
                f"one evaluation, {count:4d} robots: closed form {cost['closed_form']:.0f} us, "
                f"Newton-Euler {cost['newton_euler']:.0f} us, compiled {cost['compiled']:.1f} us"
            )
        if args.compile:
            c = result["compile_s"]
            print(
                f"import to first step, fresh process: empty numba cache {c['cold_wall_s']:.1f} s wall "
                f"({c['cold_cpu_s']:.1f} s CPU), cached {c['cached_wall_s']:.2f} s wall ({c['cached_cpu_s']:.2f} s CPU)"
            )
        for h, err in result.get("cm_error_after_20s_by_step_m", {}).items():
            print(f"step {h} s: CM error after 20 s vs 0.001 s: {err:.2e} m")
    return 0


if __name__ == "__main__":
    sys.exit(main())
