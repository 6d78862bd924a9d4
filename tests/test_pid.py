"""The PID baseline: docking with the keep-out detour, limits, q ≡ −q, filter, anti-windup."""

import math

import gymnasium as gym
import numpy as np
import pytest

import lerobot_ilsrd  # noqa: F401
from lerobot_ilsrd.controllers.pid import PIDController, PILoop, SecondOrderLowPass
from lerobot_ilsrd.envs.rollout import rollout

Q = np.array([0.3, -0.5, 0.6, 0.55]) / np.linalg.norm([0.3, -0.5, 0.6, 0.55])
STARTS = {  # 20 m out, tumbling or not; the far-side start must detour around the chief
    "far side": np.r_[-8.0, -17.0, -6.0, 0.05, 0.0, -0.05, Q, 0.6, -0.8, 0.4],
    "near side": np.r_[15.0, 12.0, 5.0, 0.0, -0.1, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    "cross-track": np.r_[0.0, 2.0, 20.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, -0.5, 0.3, 0.9],
}


@pytest.fixture(scope="module")
def env():
    return gym.make("SpacecraftDocking-v0", max_episode_steps=800, terminate_on_dock=True)


class Recording:
    """A controller wrapper keeping the raw (unclipped by the env) actions."""

    def __init__(self, controller):
        self.controller, self.actions = controller, []

    def reset(self):
        self.controller.reset()

    def act(self, s):
        a = self.controller.act(s)
        self.actions.append(a)
        return a


@pytest.mark.parametrize("name", STARTS)
def test_docks_from_fixed_starts_within_limits(env, name):
    controller = Recording(PIDController.from_env(env))
    traj = rollout(env, controller, options={"initial_state": STARTS[name]})
    assert traj.status == "docked" and traj.docked_step < 800
    assert np.linalg.norm(traj.states[:, :3], axis=1).min() > 1.2  # well clear of the chief (radius 1 m)
    raw = np.array(controller.actions)
    base = env.unwrapped
    assert np.all(raw >= base.action_low) and np.all(raw <= base.action_high)


def test_the_straight_line_from_the_far_side_crashes(env):
    traj = rollout(env, PIDController.from_env(env, clearance=1e-9), options={"initial_state": STARTS["far side"]})
    assert traj.status == "crashed"


def test_actions_stay_within_limits_on_extreme_states(env):
    controller = PIDController.from_env(env)
    rng = np.random.default_rng(0)
    base = env.unwrapped
    for _ in range(300):
        s = np.r_[rng.normal(0, 100, 3), rng.normal(0, 5, 3), rng.normal(size=4), rng.normal(0, 10, 3)]
        s[6:10] /= np.linalg.norm(s[6:10])
        a = controller.act(s)
        assert np.all(np.isfinite(a)) and np.all(a >= base.action_low) and np.all(a <= base.action_high)


def test_q_and_minus_q_give_identical_actions(env):
    s0 = STARTS["far side"]
    flipped = s0.copy()
    flipped[6:10] *= -1
    runs = []
    for start in (s0, flipped):
        controller = Recording(PIDController.from_env(env))
        rollout(env, controller, options={"initial_state": start}, max_steps=200)
        runs.append(np.array(controller.actions))
    assert runs[0].shape == (200, 6) and np.allclose(runs[0], runs[1], rtol=0, atol=1e-12)


def test_low_pass_step_response_is_the_critically_damped_one():
    cutoff, dt = 10.0, 0.1
    f = SecondOrderLowPass(cutoff, dt)
    f(np.zeros(3))
    y = np.array([f(np.ones(3))[0] for _ in range(100)])
    a, k = math.exp(-cutoff * dt), np.arange(1, 101)
    assert np.allclose(y, 1 - a**k - k * (1 - a) * a**k)  # two matched-pole sections in cascade
    assert np.all(np.diff(y) >= 0) and np.all(y <= 1) and abs(y[-1] - 1) < 1e-12  # no overshoot, DC gain 1
    assert np.argmax(y > 0.99) * dt < 7 / cutoff + dt  # 1 % settling of (s/ω_c + 1)⁻²: 6.64/ω_c
    f.reset()
    assert np.allclose(f(np.full(3, 2.5)), 2.5)  # the first sample initialises the filter


def test_box_integrator_does_not_wind_up_under_saturation():
    loop = PILoop(kp=1.0, ki=0.5, dt=0.1, limit=1.0, box=True, integral_limit=0.8)
    error = np.array([5.0, 0.1, -5.0])  # axes 0 and 2 saturate; axis 1 does not
    for _ in range(1000):
        u = loop.update(error)
    assert np.allclose(u[[0, 2]], [1.0, -1.0])
    assert loop.integral[0] == loop.integral[2] == 0.0  # conditional integration: frozen while saturated
    assert math.isclose(loop.ki * loop.integral[1], 0.8)  # unsaturated axis: clamped at the limit
    u = loop.update(np.array([-0.2, 0.0, 0.2]))
    assert np.allclose(u[[0, 2]], [-0.2, 0.2])  # leaves saturation at once when the error reverses


def test_controller_integrators_stay_bounded_far_from_the_target(env):
    controller = PIDController.from_env(env)
    s = np.r_[-80.0, 40.0, 30.0, 0.5, -0.5, 0.2, Q, 1.0, -1.0, 1.0]
    for _ in range(2000):
        controller.act(s)
    loops = controller.position, controller.velocity, controller.attitude, controller.rate
    assert not controller.position.integral.any()  # capped command and outside the integral zone
    for loop in loops:
        assert np.all(np.abs(loop.ki * loop.integral) <= loop.integral_limit + 1e-12)
