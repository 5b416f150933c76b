"""The compiled right-hand side and stepper the simulator runs agree with the closed-form reference."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from mamba_core.config import CONFIG_DIR, load_robot
from sim_plant import dynamics, kernel
from sim_plant.batch import BatchPlant, Derivative, joint_torques, rk4_step, servo_derivative
from sim_plant.params import PlantParams

ROBOT = load_robot(CONFIG_DIR / "robot" / "mamba.yaml")
PARAMS = PlantParams.from_robot(ROBOT, step_s=0.01, current=(0.04, -0.03))


def random_states(rng: np.random.Generator, count: int, n: int) -> tuple[np.ndarray, ...]:
    theta = rng.uniform(-np.pi, np.pi, (count, 1)) + np.cumsum(rng.uniform(-1.0, 1.0, (count, n)), axis=1)
    return theta, rng.normal(0.0, 1.5, (count, n)), rng.normal(0.0, 0.3, (count, 2)), rng.normal(0.0, 1.0, (count, n - 1))


def reference_derivative(params: PlantParams, reference: np.ndarray, servo_on: np.ndarray, lock: np.ndarray) -> Derivative:
    """dy/dt from the closed form, as the simulator computed it before the kernel."""

    def f(_t: float, y: np.ndarray) -> np.ndarray:
        theta, _, dtheta, dp = dynamics.split_state(params, y)
        u = joint_torques(params, y, reference, servo_on)
        ddtheta, ddp = dynamics.accelerations(params, theta, dtheta, dp, u, lock)
        return np.concatenate((dtheta, dp, ddtheta, ddp), axis=-1)

    return f


def assert_close_relative(a: np.ndarray, b: np.ndarray, tol: float) -> None:
    assert np.max(np.abs(a - b)) / np.max(np.abs(b)) < tol


@pytest.mark.parametrize("n_links", [2, 3, 10])
@pytest.mark.parametrize("current", [(0.0, 0.0), (0.05, -0.03)])
def test_compiled_accelerations_match_the_closed_form(n_links, current):
    p = replace(PARAMS, n_links=n_links, current=current)
    theta, dtheta, dp, u = random_states(np.random.default_rng(n_links), 20, n_links)
    for k in range(20):
        one = (theta[k], dtheta[k], dp[k], u[k])
        assert_close_relative(np.concatenate(kernel.accelerations(p, *one)),
                              np.concatenate(dynamics.accelerations(p, *one)), 1e-10)
    batch, reference = kernel.accelerations(p, theta, dtheta, dp, u), dynamics.accelerations(p, theta, dtheta, dp, u)
    for got, want in zip(batch, reference, strict=True):
        assert_close_relative(got, want, 1e-10)


@pytest.mark.parametrize("n_links", [2, 3, 10])
def test_compiled_locks_follow_the_prescribed_joint_accelerations_as_the_closed_form(n_links):
    p = replace(PARAMS, n_links=n_links)
    rng = np.random.default_rng(100 + n_links)
    theta, dtheta, dp, u = random_states(rng, 30, n_links)
    lock = rng.random((30, n_links - 1)) < 0.5
    lock[0] = True  # every joint prescribed (the ideal-servo gait)
    target = rng.normal(0.0, 2.0, (30, n_links - 1))
    got = kernel.accelerations(p, theta, dtheta, dp, u, lock, target)
    want = dynamics.accelerations(p, theta, dtheta, dp, u, lock, target)
    for a, b in zip(got, want, strict=True):
        assert_close_relative(a, b, 1e-10)
    phi_ddot = got[0] @ dynamics.difference_matrix(n_links).T
    np.testing.assert_allclose(phi_ddot[lock], target[lock], atol=1e-9)


def mixed_modes(count: int, n_joints: int) -> tuple[np.ndarray, np.ndarray]:
    """servo_on and lock: the first robot has a stuck joint, the second two limp ones, the last two
    stuck ones, the others none."""
    servo_on = np.ones((count, n_joints), dtype=bool)
    lock = np.zeros((count, n_joints), dtype=bool)
    servo_on[0, 2], lock[0, 2] = False, True
    servo_on[1, [4, 7]] = False
    servo_on[-1, [0, 5]], lock[-1, [0, 5]] = False, True
    return servo_on, lock


def test_compiled_servo_derivative_matches_the_closed_form_with_stuck_and_limp_joints():
    rng = np.random.default_rng(3)
    n, nj = PARAMS.n_links, PARAMS.n_joints
    theta, dtheta, dp, _ = random_states(rng, 3, n)
    y = dynamics.pack_state(theta, rng.normal(0.0, 1.0, (3, 2)), dtheta, dp)
    reference = rng.uniform(-0.8, 0.8, (3, nj))
    servo_on, lock = mixed_modes(3, nj)
    got = servo_derivative(PARAMS, reference, servo_on, lock)(0.0, y)
    assert_close_relative(got, reference_derivative(PARAMS, reference, servo_on, lock)(0.0, y), 1e-10)


@pytest.mark.parametrize("count", [3, kernel.LANES + 3])
def test_batch_plant_steps_like_rk4_on_the_closed_form(count):
    """Robots in a current (some with stuck, some with limp joints; one block of lanes, or two),
    2 s of changing references: the compiled stepper against Python RK4 on the closed form."""
    nj = PARAMS.n_joints
    plant = BatchPlant(PARAMS, count)
    rng = np.random.default_rng(count)
    plant.reset(cm=rng.normal(0.0, 1.0, (count, 2)), heading=rng.uniform(-np.pi, np.pi, count))
    servo_on, lock = mixed_modes(count, nj)
    plant.set_modes("stuck", robots=0, joints=2)
    plant.set_modes("limp", robots=1, joints=[4, 7])
    plant.set_modes("stuck", robots=count - 1, joints=[0, 5])
    y = plant.y.copy()
    for k in range(40):
        reference = 0.5 * np.sin(0.3 * k + np.arange(count)[:, None] + np.arange(nj)[None, :])
        plant.set_references(reference)
        plant.step(5)
        f = reference_derivative(PARAMS, reference, servo_on, lock)
        for _ in range(5):
            y = rk4_step(f, 0.0, y, PARAMS.step_s)
    np.testing.assert_allclose(plant.y, y, rtol=0.0, atol=1e-10)
    assert np.abs(plant.cm_velocity).max() > 0.01  # they moved


def test_one_call_of_many_steps_equals_single_steps_with_delayed_references():
    delayed = replace(PARAMS, servo=replace(PARAMS.servo, delay_s=0.03))
    together, apart = BatchPlant(delayed, 2), BatchPlant(delayed, 2)
    for k in range(10):
        reference = 0.4 * np.sin(0.5 * k + np.arange(2)[:, None] + np.arange(PARAMS.n_joints)[None, :])
        for plant in (together, apart):
            plant.set_references(reference)
        together.step(7)
        for _ in range(7):
            apart.step()
    np.testing.assert_array_equal(together.y, apart.y)
    assert together.t == apart.t
