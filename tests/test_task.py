"""One task definition: every copy of the task's numbers agrees with `envs.task.TASK`."""

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

import lerobot_ilsrd  # noqa: F401
from lerobot_ilsrd.policies.ilsrd.configuration_ilsrd import ILSRDConfig
from lerobot_ilsrd.policies.vanilla_bc.configuration_vanilla_bc import VanillaBCConfig
from lerobot_ilsrd.dataset_tools import record as rec
from lerobot_ilsrd.dataset_tools.mpc import MPCExpert
from lerobot_ilsrd.dataset_tools.pd import PDController
from lerobot_ilsrd.controllers.pid import PIDController
from lerobot_ilsrd.envs import dynamics as dyn
from lerobot_ilsrd.envs import metrics
from lerobot_ilsrd.envs.lerobot_env import SpacecraftDockingEnvConfig
from lerobot_ilsrd.envs.task import EPISODE_STEPS, GYM_ID, TASK, TaskDefinition


def test_env_defaults_are_the_task():
    env = gym.make(GYM_ID)
    e = env.unwrapped
    assert e.definition == TASK and env.spec.max_episode_steps == EPISODE_STEPS and e.task == GYM_ID
    np.testing.assert_array_equal(e.action_high, TASK.action_high)
    np.testing.assert_array_equal(e.action_low, TASK.action_low)
    np.testing.assert_allclose(np.diag(e.nominal_params.inertia), TASK.inertia, rtol=0, atol=0)
    assert np.diag(e.nominal_params.inertia) == pytest.approx([26.46, 66.15, 66.15])  # the paper's box
    assert e.nominal_params.n == dyn.mean_motion(TASK.orbit_radius) and e.dt == TASK.dt
    task = metrics.DockingTask.from_env(env)
    assert task.tolerances == TASK.tolerances and task.mass == TASK.mass
    np.testing.assert_array_equal(task.target_position, TASK.target_position)
    np.testing.assert_array_equal(task.target_quaternion, TASK.target_quaternion)


def test_policy_config_defaults_are_the_task():
    ilsrd = ILSRDConfig()
    assert ilsrd.target_position == list(TASK.target_position)
    assert ilsrd.target_quaternion == list(TASK.target_quaternion)
    assert ilsrd.tolerances == list(TASK.tolerances)
    assert ilsrd.action_low == list(TASK.action_low) and ilsrd.action_high == list(TASK.action_high)
    assert ilsrd.orbit_radius == TASK.orbit_radius and ilsrd.dt == TASK.dt
    assert ilsrd.inertia == list(TASK.inertia)
    bc = VanillaBCConfig()
    assert bc.action_low == list(TASK.action_low) and bc.action_high == list(TASK.action_high)
    env_cfg = SpacecraftDockingEnvConfig()
    assert env_cfg.task == GYM_ID and env_cfg.episode_length == EPISODE_STEPS


def test_recorder_defaults_are_the_task():
    settings = rec.RecordingSettings()
    assert settings.episode_steps == EPISODE_STEPS
    assert settings.separation_range == TASK.separation_range and settings.max_initial_rate == TASK.max_initial_rate
    args = rec.parse_args(["--root", "unused", "--num-episodes", "1"])
    assert args.episode_steps == EPISODE_STEPS and tuple(args.separation_range) == TASK.separation_range
    assert args.max_initial_rate == TASK.max_initial_rate


def test_controllers_take_the_env_task():
    env = gym.make(GYM_ID)
    for controller in (PDController.from_env(env), PIDController.from_env(env)):
        np.testing.assert_array_equal(controller.target_position, TASK.target_position)
        assert controller.target_quaternion == TASK.target_quaternion
    mpc = MPCExpert.from_env(env)
    np.testing.assert_array_equal(mpc.target_quaternion, TASK.target_quaternion)


@pytest.mark.parametrize("field,value", [("mass", -1.0), ("dt", float("nan")), ("max_thrust", [0.2, 0.0, 0.2]),
                                         ("separation_range", (100.0, 300.0)), ("target_quaternion", (1, 1, 0, 0)),
                                         ("max_initial_rate", 15.0), ("keep_out_radius", 2.0)])
def test_bad_task_numbers_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        TaskDefinition(**{field: value})
    with pytest.raises(ValueError, match=field):
        gym.make(GYM_ID, **{field: value})


def test_task_is_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        TASK.mass = 1.0


def test_attitude_error_hemisphere_numpy_and_torch():
    import torch

    rng = np.random.default_rng(0)
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    qt = (np.sqrt(0.5), 0.0, np.sqrt(0.5), 0.0)
    for sign in (1, -1):
        qe = np.stack(dyn.attitude_error(tuple((sign * q).T), qt), axis=-1)
        assert (qe[:, 0] >= 0).all()
        # the error is the rotation from the target: q = q̂ ⊗ q_e, up to the sign of q
        back = np.stack(dyn.quat_mul(qt, tuple(qe.T)), axis=-1)
        np.testing.assert_allclose(np.abs(np.sum(back * q, axis=1)), 1.0, atol=1e-12)
        np.testing.assert_allclose(2 * np.arccos(np.clip(qe[:, 0], 0, 1)), dyn.attitude_error_angle(q, qt),
                                   atol=1e-6)
    qe_t = torch.stack(dyn.attitude_error(torch.tensor(q).unbind(-1), qt), -1)
    np.testing.assert_allclose(qe_t.numpy(), np.stack(dyn.attitude_error(tuple(q.T), qt), -1), atol=1e-12)
