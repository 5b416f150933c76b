"""The plant's equations of motion: two formulations agree, conservation laws, dissipation, locks."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from mamba_core.config import CONFIG_DIR, load_robot
from sim_plant import dynamics, newton_euler
from sim_plant.batch import rk4_step, servo_derivative
from sim_plant.params import PlantParams

ROBOT = load_robot(CONFIG_DIR / "robot" / "mamba.yaml")


@pytest.fixture(scope="module")
def params() -> PlantParams:
    return PlantParams.from_robot(ROBOT, step_s=0.01)


def random_state(rng: np.random.Generator, n: int):
    theta = rng.uniform(-np.pi, np.pi) + np.cumsum(rng.uniform(-1.0, 1.0, n))
    return theta, rng.normal(0.0, 1.5, n), rng.normal(0.0, 0.3, 2), rng.normal(0.0, 1.0, n - 1)


def test_coefficients_follow_the_published_example(params):
    f = params.fluid
    assert f.c_t == pytest.approx(0.2639, abs=1e-4)
    assert f.c_n == pytest.approx(8.4)
    assert f.mu_n == pytest.approx(0.3958, abs=1e-4)
    assert f.lambda_1 == pytest.approx(2.2988e-7, rel=1e-4)
    assert f.lambda_2 == pytest.approx(4.3103e-4, rel=1e-4)
    assert f.lambda_3 == pytest.approx(2.2629e-5, rel=1e-4)
    assert params.link_inertia == pytest.approx(0.6597 * 0.14**2 / 12)


def test_config_overrides_replace_computed_coefficients():
    data = ROBOT.model_dump()
    data["fluid"]["overrides"] = {"c_n": 3.0, "lambda_2": 0.0}
    p = PlantParams.from_robot(type(ROBOT).model_validate(data))
    assert p.fluid.c_n == 3.0 and p.fluid.lambda_2 == 0.0
    assert p.fluid.c_t == pytest.approx(0.2639, abs=1e-4)


@pytest.mark.parametrize("n_links", [2, 3, 10])
@pytest.mark.parametrize("current", [(0.0, 0.0), (0.05, -0.03)])
def test_closed_form_and_newton_euler_give_the_same_accelerations(params, n_links, current):
    p = replace(params, n_links=n_links, current=current)
    rng = np.random.default_rng(n_links)
    for _ in range(20):
        theta, dtheta, dp, u = random_state(rng, n_links)
        a = np.concatenate(dynamics.accelerations(p, theta, dtheta, dp, u))
        b = np.concatenate(newton_euler.accelerations(p, theta, dtheta, dp, u))
        assert np.max(np.abs(a - b)) / np.max(np.abs(b)) < 1e-8


def test_batched_evaluation_matches_one_robot_at_a_time(params):
    rng = np.random.default_rng(7)
    states = [random_state(rng, params.n_links) for _ in range(5)]
    batch = dynamics.accelerations(params, *(np.stack(x) for x in zip(*states, strict=True)))
    for k, s in enumerate(states):
        one = dynamics.accelerations(params, *s)
        np.testing.assert_allclose(batch[0][k], one[0], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(batch[1][k], one[1], rtol=1e-12, atol=1e-12)


def test_without_fluid_the_cm_does_not_accelerate(params):
    vacuum = params.without_fluid()
    rng = np.random.default_rng(3)
    for _ in range(10):
        theta, dtheta, dp, u = random_state(rng, vacuum.n_links)
        assert np.abs(dynamics.accelerations(vacuum, theta, dtheta, dp, u)[1]).max() < 1e-12
        assert np.abs(newton_euler.accelerations(vacuum, theta, dtheta, dp, u)[1]).max() < 1e-9


def test_without_fluid_energy_changes_only_by_the_joint_work(params):
    vacuum = params.without_fluid()
    n = vacuum.n_links
    reference = np.deg2rad(np.linspace(-40, 40, n - 1))
    f = servo_derivative(vacuum, reference[None], np.ones((1, n - 1), dtype=bool))
    d = dynamics.difference_matrix(n)

    def with_work(t, z):
        y = z[None, :-1]
        theta, _, dtheta, _ = dynamics.split_state(vacuum, y)
        u = np.clip(vacuum.servo.kp * (reference - theta @ d.T) - vacuum.servo.kd * (dtheta @ d.T),
                    -vacuum.servo.torque_limit, vacuum.servo.torque_limit)
        return np.append(f(t, y)[0], np.sum(u * (dtheta @ d.T)))

    y0 = dynamics.pack_state(np.zeros(n), np.zeros(2), np.zeros(n), np.array([0.1, -0.05]))
    sol = solve_ivp(with_work, (0, 3.0), np.append(y0, 0.0), method="DOP853", rtol=1e-11, atol=1e-12)
    end = sol.y[:-1, -1]
    theta, p, dtheta, dp = dynamics.split_state(vacuum, end)
    energy = dynamics.kinetic_energy(vacuum, theta, dtheta, dp)
    theta0, _, dtheta0, dp0 = dynamics.split_state(vacuum, y0)
    energy0 = dynamics.kinetic_energy(vacuum, theta0, dtheta0, dp0)
    work = sol.y[-1, -1]
    assert work > 0.01  # the servos really did work on the body
    assert energy - energy0 == pytest.approx(work, rel=1e-7)
    np.testing.assert_allclose(dp, [0.1, -0.05], atol=1e-10)  # momentum conserved
    np.testing.assert_allclose(p, [0.3, -0.15], atol=1e-9)


def test_passive_robot_in_still_water_loses_kinetic_energy_monotonically(params):
    rng = np.random.default_rng(11)
    n = params.n_links
    limp = np.zeros((4, n - 1), dtype=bool)
    f = servo_derivative(params, np.zeros((4, n - 1)), limp)
    theta = np.cumsum(rng.uniform(-0.4, 0.4, (4, n)), axis=1)
    y = dynamics.pack_state(theta, np.zeros((4, 2)), rng.normal(0, 2.0, (4, n)), rng.normal(0, 0.3, (4, 2)))
    def energy(y):
        th, _, dth, dp = dynamics.split_state(params, y)
        return dynamics.kinetic_energy(params, th, dth, dp)

    energies = [energy(y)]
    for k in range(500):
        y = rk4_step(f, k * 0.005, y, 0.005)
        energies.append(energy(y))
    e = np.array(energies)
    assert np.all(np.diff(e, axis=0) <= 1e-12 * e[0])
    assert np.all(e[-1] < 0.05 * e[0])


def test_lock_impulse_stops_the_joint_and_keeps_momentum(params):
    rng = np.random.default_rng(5)
    theta, dtheta, dp, _ = random_state(rng, params.n_links)
    lock = np.zeros(params.n_joints, dtype=bool)
    lock[[2, 6]] = True
    dtheta2, dp2 = dynamics.lock_velocities(params, theta, dtheta, dp, lock)
    dphi = dynamics.difference_matrix(params.n_links) @ dtheta2
    assert np.abs(dphi[lock]).max() < 1e-12
    # Momentum of body plus added mass along the generalised coordinates: M q' changes only in G^T.
    mass = dynamics.mass_matrix(params, theta)
    jump = mass @ np.concatenate((dtheta2 - dtheta, dp2 - dp))
    assert np.abs(jump[params.n_links :]).max() < 1e-12  # linear momentum (p rows) unchanged
    assert abs(jump[: params.n_links].sum()) < 1e-12  # angular: sum of theta rows unchanged


def test_head_center_is_the_last_link_centre(params):
    rng = np.random.default_rng(7)
    for _ in range(50):
        theta = rng.uniform(-np.pi, np.pi, params.n_links)
        p = rng.normal(size=2)
        np.testing.assert_allclose(dynamics.head_center(params, theta.tolist(), p.tolist()),
                                   dynamics.link_centers(params, theta, p)[-1], atol=1e-12)
