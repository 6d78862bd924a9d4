"""SpacecraftDocking-v0: API conformance, determinism, validation, robustness, LeRobot config."""

import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import lerobot_ilsrd  # noqa: F401  (registers the env)
from lerobot_ilsrd.envs.docking_env import SpacecraftDockingEnv
from lerobot_ilsrd.envs.lerobot_env import SpacecraftDockingEnvConfig

TARGET = np.array([0.5, 1.26, 0.5, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0], dtype=float)


def make(**kw):
    return gym.make("SpacecraftDocking-v0", **kw)


def test_registered_with_paper_horizon_and_passes_env_checker():
    env = make()
    assert env.spec.max_episode_steps == 2500
    assert env.unwrapped.dt == 0.1
    check_env(env.unwrapped)
    check_env(SpacecraftDockingEnv(obs_noise_std=0.01, render_mode="rgb_array"), skip_render_check=True)


def test_same_seed_same_episode_and_start_distribution():
    def episode(seed):
        env = make(obs_noise_std=0.01)
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        out = [obs["agent_pos"]]
        for _ in range(50):
            obs, *_ = env.step(env.action_space.sample() * 0 + rng.uniform(-1, 1, 6).astype(np.float32))
            out.append(obs["agent_pos"])
        return np.array(out)

    assert np.array_equal(episode(7), episode(7))
    assert not np.array_equal(episode(7), episode(8))
    env = make()
    for seed in range(50):
        obs, _ = env.reset(seed=seed)
        s = env.unwrapped.state
        assert obs["agent_pos"].dtype == np.float32
        assert 75 - 1e-6 <= np.linalg.norm(s[:3]) <= 125 + 1e-6
        assert np.isclose(np.linalg.norm(s[6:10]), 1)
        assert np.all((s[10:] >= 0) & (s[10:] < 1))
        assert np.linalg.norm(s[3:6]) < 1.0


def test_initial_state_option_and_its_validation():
    env = make()
    obs, info = env.reset(options={"initial_state": TARGET})
    assert np.allclose(obs["agent_pos"], TARGET) and info["is_success"] and info["status"] == "docked"
    for bad, match in [(np.ones(12), r"shape \(13,\)"),
                       (np.r_[TARGET[:4], np.nan, TARGET[5:]], r"initial_state\[4\] \(vy\)"),
                       (np.r_[TARGET[:6], [1, 1, 0, 0], TARGET[10:]], "unit")]:
        with pytest.raises(ValueError, match=match):
            env.reset(options={"initial_state": bad})


def test_bad_actions_raise_and_out_of_range_is_clipped():
    env = make()
    env.reset(seed=0)
    for bad, match in [(np.zeros(5), r"shape \(6,\)"), ([0, 0, np.inf, 0, 0, 0], r"action\[2\] \(fz\)"),
                       ([0, 0, 0, 0, np.nan, 0], r"action\[4\] \(tau_y\)")]:
        with pytest.raises(ValueError, match=match):
            env.step(bad)
    _, _, _, _, info = env.step([5, -5, 0, 100, 0, -100])
    assert np.allclose(info["applied_action"], [0.2, -0.2, 0, 8, 0, -8])
    assert info["clipped_action_steps"] == 1


def test_reward_is_the_esr_integrand_with_terms():
    env = make()
    env.reset(options={"initial_state": np.r_[[10.5, 1.26, 0.5], [0.3, 0, 0.4], [0, 1, 0, 0], [0, 0, 0.2]]})
    _, reward, _, _, info = env.step(np.zeros(6))
    terms = info["reward_terms"]
    assert np.isclose(reward, sum(terms.values()))
    s = env.unwrapped.state
    assert np.isclose(-terms["position"], np.linalg.norm(s[:3] - TARGET[:3]))
    assert np.isclose(-terms["attitude"], np.pi**2, rtol=1e-3)  # 180° about x, sign-invariant


def test_quaternion_sign_is_not_an_error():
    env = make()
    _, info_pos = env.reset(options={"initial_state": TARGET})
    flipped = TARGET.copy()
    flipped[6:10] *= -1
    _, info_neg = env.reset(options={"initial_state": flipped})
    assert info_neg["is_success"] and info_neg["attitude_error"] == info_pos["attitude_error"] == 0


def test_episode_end_statuses():
    env = make(max_episode_steps=5)
    env.reset(options={"initial_state": np.r_[[20, 0, 0], [0, 0, 0], [1, 0, 0, 0], [0, 0, 0]]})
    for _ in range(5):
        _, _, terminated, truncated, info = env.step(np.zeros(6))
    assert truncated and not terminated and info["status"] == "timeout" and not info["is_success"]

    env = make()
    env.reset(options={"initial_state": np.r_[[199.9, 0, 0], [5, 0, 0], [1, 0, 0, 0], [0, 0, 0]]})
    _, _, terminated, _, info = env.step(np.zeros(6))
    assert terminated and info["status"] == "diverged"
    with pytest.raises(RuntimeError, match="diverged"):
        env.step(np.zeros(6))  # no integrating past the end into overflow

    env.reset(options={"initial_state": np.r_[[1.1, 0, 0], [-2, 0, 0], [1, 0, 0, 0], [0, 0, 0]]})
    _, _, terminated, _, info = env.step(np.zeros(6))
    assert terminated and info["status"] == "crashed"

    # 8 m/s through the chief: both samples are outside the sphere, the path between them is not.
    env.reset(options={"initial_state": np.r_[[0.45, 0.95, 0], [-8.9, 0, 0], [1, 0, 0, 0], [0, 0, 0]]})
    _, _, terminated, _, info = env.step(np.zeros(6))
    assert np.linalg.norm(env.unwrapped.state[:3]) > 1 and terminated and info["status"] == "crashed"

    env = make(terminate_on_dock=True)
    env.reset(options={"initial_state": TARGET})
    _, _, terminated, _, info = env.step(np.zeros(6))
    assert terminated and info["status"] == "docked" and info["is_success"] and info["docked_step"] == 1

    env = make()
    env.reset(options={"initial_state": TARGET})
    _, _, terminated, _, info = env.step(np.zeros(6))
    assert not terminated and info["status"] == "docked"


def test_unsafe_approach_speed_is_counted_or_terminal():
    fast = np.r_[[5.5, 1.26, 0.5], [-1.0, 0, 0], [1, 0, 0, 0], [0, 0, 0]]
    env = make()
    env.reset(options={"initial_state": fast})
    _, _, terminated, _, info = env.step(np.zeros(6))
    assert info["unsafe_speed"] and info["unsafe_speed_steps"] == 1 and not terminated
    env = make(terminate_on_unsafe_speed=True)
    env.reset(options={"initial_state": fast})
    _, _, terminated, _, info = env.step(np.zeros(6))
    assert terminated and info["status"] == "crashed"


def test_sensor_noise_and_plant_mismatch():
    noisy = make(obs_noise_std=[0.1] * 3 + [0.01] * 3 + [0.01] * 4 + [0.01] * 3)
    obs, _ = noisy.reset(seed=1)
    err = obs["agent_pos"] - noisy.unwrapped.state
    assert 0 < np.abs(err[:3]).max() < 1 and np.isclose(np.linalg.norm(obs["agent_pos"][6:10]), 1, atol=1e-6)

    start = np.r_[[20, 0, 0], [0, 0, 0], [1, 0, 0, 0], [0, 0, 0]]
    push = [0.1, 0, 0, 4, 0, 0]
    finals = {}
    for factor in (1.0, 2.0):
        env = make(mass_factor=factor, inertia_factor=factor)
        env.reset(options={"initial_state": start})
        env.step(push)
        finals[factor] = env.unwrapped.state
        assert env.unwrapped.nominal_params.inertia == make().unwrapped.nominal_params.inertia
    dv = finals[2.0][3] / finals[1.0][3]
    dw = finals[2.0][10] / finals[1.0][10]
    assert np.isclose(dv, 0.5, rtol=1e-3) and np.isclose(dw, 0.5, rtol=1e-9)

    # A 10° misalignment about body z at identity attitude turns an along-track push by 10°
    # in the x-y plane; the nominal model the controllers see is unchanged.
    env = make(thrust_misalignment_deg=10.0, thrust_misalignment_axis=(0, 0, 2))
    env.reset(options={"initial_state": start})
    env.step([0.1, 0, 0, 0, 0, 0])
    v = env.unwrapped.state[3:6]  # from rest; CW coupling over one step is ~1e-6 of it
    assert np.isclose(math.degrees(math.atan2(v[1], v[0])), 10.0, atol=0.05) and abs(v[2]) < 1e-12
    assert env.unwrapped.nominal_params == make().unwrapped.nominal_params


@pytest.mark.parametrize("kwargs, match", [
    ({"max_thrust": -1}, "max_thrust"), ({"dt": 0}, "dt"), ({"obs_noise_std": [1, 2]}, "obs_noise_std"),
    ({"keep_out_radius": 5}, "keep_out_radius"), ({"target_quaternion": (1, 1, 0, 0)}, "target_quaternion"),
    ({"render_mode": "human"}, "render_mode"), ({"separation_range": (10, 5)}, "separation_range"),
    ({"render_size": 10}, "render_size"),
    ({"thrust_misalignment_deg": 200}, "thrust_misalignment_deg"),
    ({"thrust_misalignment_axis": (0, 0, 0)}, "thrust_misalignment_axis"),
])
def test_bad_configuration_names_the_field(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SpacecraftDockingEnv(**kwargs)


def test_random_and_extreme_actions_never_produce_nan():
    env = make()
    rng = np.random.default_rng(0)
    extremes = np.array([[s * 1e6] * 6 for s in (-1, 1)] + [[0.2, 0.2, 0.2, 8, 8, 8]])
    steps = 0
    obs, _ = env.reset(seed=0)
    while steps < 100_000:
        if steps % 3 == 0:
            action = extremes[rng.integers(len(extremes))] * rng.choice([-1, 1], 6)
        else:
            action = rng.uniform(-1e3, 1e3, 6)
        obs, reward, terminated, truncated, info = env.step(action)
        steps += 1
        assert np.isfinite(reward)
        if terminated or truncated:
            assert info["status"] in ("diverged", "crashed", "timeout", "docked")
            obs, _ = env.reset(seed=steps)
    assert np.all(np.isfinite(obs["agent_pos"]))


def test_render_draws_a_frame():
    env = make(render_mode="rgb_array")
    env.reset(seed=0)
    for _ in range(3):
        env.step(np.zeros(6))
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3 and frame.std() > 0
    env.close()


def test_incremental_frames_equal_frames_drawn_from_scratch():
    """The renderer's cached path layer gives the frame a fresh renderer draws from the whole path,
    through a zoom-out (the deputy leaves the view's extent) and a new, shorter episode."""
    from lerobot_ilsrd.envs.render import ApproachRenderer

    rng = np.random.default_rng(0)
    paths = [np.cumsum(rng.normal(0, 0.5, (60, 3)), axis=0) + 5.0, rng.normal(0, 2.0, (12, 3))]
    paths[0][40:] *= 4.0  # the view's scale changes mid-episode
    cached = ApproachRenderer(np.array([0.5, 1.26, 0.5]), 2.0, size_px=128)
    q = np.array([0.9, 0.1, -0.3, 0.3]) / np.linalg.norm([0.9, 0.1, -0.3, 0.3])
    for path in paths:
        for t in range(1, len(path) + 1):
            fresh = ApproachRenderer(np.array([0.5, 1.26, 0.5]), 2.0, size_px=128)
            assert np.array_equal(cached.draw(list(path[:t]), q, 0.1 * t), fresh.draw(list(path[:t]), q, 0.1 * t)), t


def test_lerobot_env_config_builds_and_steps_a_vector_env():
    from lerobot.envs.configs import EnvConfig
    from lerobot.envs.factory import make_env_config
    from lerobot.envs.utils import preprocess_observation

    cfg = make_env_config("spacecraft_docking", episode_length=20, render_mode=None)
    assert isinstance(cfg, EnvConfig) and cfg.type == "spacecraft_docking"
    assert cfg.features["agent_pos"].shape == (13,) and cfg.features["action"].shape == (6,)
    envs = cfg.create_envs(n_envs=2)
    vec = envs["spacecraft_docking"][0]
    obs, _ = vec.reset(seed=[0, 1])
    assert vec.call("_max_episode_steps")[0] == 20
    batch = preprocess_observation(obs)
    assert tuple(batch["observation.state"].shape) == (2, 13)
    for _ in range(20):
        obs, reward, terminated, truncated, info = vec.step(np.zeros((2, 6), np.float32))
    assert truncated.all() and reward.shape == (2,)
    vec.close()


def test_vector_env_steps_when_one_env_docks_and_another_does_not():
    """Info values keep one type per key (gymnasium stacks them across envs; lerobot-eval died
    on a None beside an int)."""
    envs = gym.vector.SyncVectorEnv([lambda: gym.make("SpacecraftDocking-v0") for _ in range(2)])
    envs.reset(seed=[0, 1])
    envs.envs[0].reset(options={"initial_state": TARGET})
    for _ in range(2):
        _, _, _, _, info = envs.step(np.zeros((2, 6)))
    assert list(info["docked_step"]) == [1, -1] and list(info["is_success"]) == [True, False]
    envs.close()


def test_success_at_end_reports_only_the_final_state():
    """lerobot-eval counts success at any step; with success_at_end only the last step says."""
    for at_end, expected in ((False, [True] * 5), (True, [False] * 4 + [True])):
        env = gym.make("SpacecraftDocking-v0", max_episode_steps=5, success_at_end=at_end)
        _, info = env.reset(options={"initial_state": TARGET})
        assert info["is_success"] == (not at_end)
        seen = [env.step(np.zeros(6))[4]["is_success"] for _ in range(5)]
        assert seen == expected
    assert SpacecraftDockingEnvConfig(success_at_end=True).gym_kwargs["success_at_end"] is True
