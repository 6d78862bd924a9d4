"""Metrics on hand-made trajectories with known answers, and against the env's own reward."""

import gymnasium as gym
import numpy as np
import pytest

import lerobot_ilsrd  # noqa: F401
from lerobot_ilsrd.envs import metrics
from lerobot_ilsrd.envs.rollout import rollout

ENV = gym.make("SpacecraftDocking-v0")
TASK = metrics.DockingTask.from_env(ENV)
TARGET = np.r_[TASK.target_position, [0, 0, 0], TASK.target_quaternion, [0, 0, 0]]


def run(initial_state, actions):
    ENV.reset(options={"initial_state": initial_state})
    states = [ENV.unwrapped.state]
    rewards = []
    for a in actions:
        _, r, *_ = ENV.step(a)
        states.append(ENV.unwrapped.state)
        rewards.append(r)
    return np.array(states), np.asarray(actions, float), np.array(rewards)


def test_trajectory_resting_at_target_is_perfect():
    states = np.tile(TARGET, (101, 1))
    m = metrics.episode_metrics(states, np.zeros((100, 6)), TASK)
    assert m["ttp"] == m["trp"] == m["esr"] == m["sec"] == m["sec_inverse_dynamics"] == 0
    assert m["success"] and m["dock_step"] == 0 and m["cs"] == 0 and m["time_to_dock_s"] == 0


def test_quaternion_sign_flips_are_not_error_nor_rotation():
    states = np.tile(TARGET, (60, 1))
    states[1::2, 6:10] *= -1
    m = metrics.episode_metrics(states, np.tile([0, 0, 0, 8, 8, 8], (59, 1)), TASK)
    assert m["trp"] == 0 and m["esr"] == 0 and m["success"] and m["cs"] == 0
    assert m["work_torque"] == 0  # no rotation happened, so torque did no work
    assert np.allclose(metrics.rotation_increments(states), 0)


def test_constant_thrust_arc_work_equals_force_times_distance():
    f, steps = 0.1, 300
    start = np.r_[[20.0, -10.0, 3.0], [0, 0, 0], [1, 0, 0, 0], [0, 0, 0]]
    states, actions, _ = run(start, np.tile([f, 0, 0, 0, 0, 0], (steps, 1)))
    m = metrics.episode_metrics(states, actions, TASK)
    t = steps * TASK.dt
    assert np.isclose(m["work_thrust"], TASK.mass * f * (states[-1, 0] - states[0, 0]), rtol=1e-12)
    assert np.isclose(m["work_thrust"], TASK.mass * f * (0.5 * f * t * t), rtol=1e-3)  # CW coupling is tiny here
    assert np.isclose(m["sec"], m["work_thrust"] / steps)
    # Inverse dynamics recovers the same thrust; it only misses the first step's work.
    first_step = TASK.mass * f * (states[1, 0] - states[0, 0])
    assert np.isclose(m["work_thrust_inverse_dynamics"], m["work_thrust"] - first_step, rtol=1e-4)


def test_constant_torque_work_equals_kinetic_energy():
    tau, steps = 5.0, 100
    start = np.r_[TARGET[:6], [1, 0, 0, 0], [0, 0, 0]]
    states, actions, _ = run(start, np.tile([0, 0, 0, 0, 0, tau], (steps, 1)))
    m = metrics.episode_metrics(states, actions, TASK)
    J = TASK.params.inertia[2][2]
    kinetic = 0.5 * J * states[-1, 12] ** 2
    assert np.isclose(m["work_torque"], kinetic, rtol=1e-6)
    assert np.isclose(m["work_torque"], tau * 0.5 * tau / J * (steps * TASK.dt) ** 2, rtol=1e-6)


def test_convergence_step_by_hand():
    states = np.tile(TARGET, (300, 1))
    states[:100, 0] += 100 - np.arange(100)  # error to the final state: 100, 99, ..., 1, then 0
    # window [99, 119) has mean 1/20 = 0.05 <= 0.05; window [98, 118) has 3/20.
    assert metrics.convergence_step(states) == 99
    assert metrics.convergence_step(states, tolerance=0.1) == 99
    assert metrics.convergence_step(states, tolerance=0.16) == 98
    assert metrics.convergence_step(states[:10]) is None
    # The paper's sentence read literally: the window of minimum mean error, here the first
    # of the exactly constant tail ...
    assert metrics.convergence_step_argmin(states) == 100
    # ... and, once the tail still moves at all, the last window (ending at the final state).
    states[100:, 0] += 1e-6 * (300 - np.arange(100, 300))
    assert metrics.convergence_step_argmin(states) == 300 - metrics.CS_WINDOW
    assert metrics.convergence_step_argmin(states[:10]) is None


def test_terminal_precisions_and_esr_match_the_env_reward():
    states, actions, rewards = run(np.r_[[3.5, 1.26, 0.5], [0.01, 0, 0], [0, 0, 0, 1], [0.1, 0, 0]],
                                   np.zeros((50, 6)))
    m = metrics.episode_metrics(states, actions, TASK)
    assert np.isclose(m["esr"], rewards.mean(), rtol=1e-12)
    f = states[-1]
    assert np.isclose(m["ttp"], np.linalg.norm(f[:3] - TARGET[:3]) + np.linalg.norm(f[3:6]))
    assert not m["success"] and m["dock_step"] is None


def test_rollout_metrics_agree_with_env_success():
    class Hold:
        def reset(self):
            pass

        def act(self, s):
            return np.zeros(6)

    traj = rollout(ENV, Hold(), options={"initial_state": TARGET}, max_steps=30)
    m = metrics.episode_metrics(traj.states, traj.actions, TASK)
    assert m["success"] and traj.docked_step == 1 and m["dock_step"] == 0
    summary = metrics.summarize([m, {**m, "success": False, "cs": None}])
    assert summary["success_rate"] == 0.5 and summary["cs"]["n"] == 1 and summary["ttp"]["mean"] < 1e-4


def test_bad_inputs_are_named():
    with pytest.raises(ValueError, match="states"):
        metrics.episode_metrics(np.zeros((5, 12)), None, TASK)
    with pytest.raises(ValueError, match="NaN"):
        metrics.episode_metrics(np.full((5, 13), np.nan), None, TASK)
    with pytest.raises(ValueError, match="actions"):
        metrics.episode_metrics(np.tile(TARGET, (5, 1)), np.zeros((3, 6)), TASK)


def test_wilson_interval_matches_published_values():
    """Wilson 95 % intervals (Newcombe 1998, Table I: 0/20 → 0-0.161, 10/20 → 0.299-0.701)."""
    from lerobot_ilsrd.envs.metrics import wilson_interval

    assert np.allclose(wilson_interval(0, 20), (0.0, 0.1611), atol=1e-4)
    assert np.allclose(wilson_interval(10, 20), (0.2993, 0.7007), atol=1e-4)
    assert np.allclose(wilson_interval(20, 20), (0.8389, 1.0), atol=1e-4)
    assert all(np.isnan(wilson_interval(0, 0)))


def test_mcnemar_is_the_exact_binomial_test_of_the_discordant_pairs():
    from scipy.stats import binomtest

    from lerobot_ilsrd.envs.metrics import mcnemar

    a = [True] * 18 + [False] * 3 + [True] * 5
    b = [False] * 18 + [True] * 3 + [True] * 5
    out = mcnemar(a, b)
    assert (out["better"], out["worse"]) == (3, 18)
    assert out["p"] == pytest.approx(binomtest(3, 21).pvalue)
    assert mcnemar([True, False], [False, True])["p"] == 1.0
    assert mcnemar([True] * 4, [True] * 4) == {"better": 0, "worse": 0, "p": 1.0}
    assert mcnemar([False] * 6, [True] * 6)["p"] == pytest.approx(2 / 2 ** 6)
    with pytest.raises(ValueError, match="same episodes"):
        mcnemar([True], [True, False])
