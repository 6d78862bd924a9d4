"""Randomised plants: per-episode draws from the seed, their ranges and validation, the nominal env
unchanged, the LeRobot env config; the privileged MPC's model; recording on randomised plants."""

import math

import gymnasium as gym
import numpy as np
import pytest

import lerobot_ilsrd  # noqa: F401  (registers the env)
from lerobot_ilsrd.envs import dynamics as dyn
from lerobot_ilsrd.envs import randomization
from lerobot_ilsrd.envs.docking_env import SpacecraftDockingEnv
from lerobot_ilsrd.envs.task import SENSOR_NOISE_STD

RANGES = {"mass_factor": (0.8, 1.2), "inertia_factor": (0.5, 2.0), "thrust_gain": (0.7, 1.0),
          "thrust_misalignment_deg": (0.0, 10.0), "noise_scale": (0.0, 3.0)}


def plants(env, seeds):
    return [env.reset(seed=s)[1]["plant"] for s in seeds]


def test_same_seed_same_plant_and_the_start_state_is_the_nominal_envs():
    env, nominal = SpacecraftDockingEnv(randomize=RANGES), SpacecraftDockingEnv()
    a, b, c = plants(env, [3, 4, 3])
    assert a == c != b
    for seed in (0, 1, 2):
        obs, info = env.reset(seed=seed)
        ref, _ = nominal.reset(seed=seed)
        assert np.array_equal(env.state, nominal.state)  # the draw comes after the start state
        assert env.true_params == env.plant_params(info["plant"]) != nominal.true_params
        assert np.array_equal(env.obs_noise_std, np.asarray(info["plant"]["obs_noise_std"]))


def test_nominal_env_draws_nothing_more():
    """Without randomisation reset draws the start state and nothing else: the stream after it is
    a fresh generator's after `sample_initial_state`, and the plant is the fixed kwargs'."""
    env = SpacecraftDockingEnv(mass_factor=1.2)
    for seed in (0, 7):
        _, info = env.reset(seed=seed)
        ref = np.random.default_rng(seed)
        assert np.array_equal(env.sample_initial_state(ref), env.state)
        assert env.np_random.random() == ref.random()
        assert info["plant"] == {**dyn.Mismatch(mass_factor=1.2).as_dict(), "obs_noise_std": [0.0] * 13}
    assert env.true_params == dyn.Mismatch(mass_factor=1.2).params(env.nominal_params)


def test_draws_lie_in_their_ranges_and_spread_over_seeds():
    env = SpacecraftDockingEnv(randomize=RANGES)
    drawn = plants(env, range(300))
    values = {k: np.array([p[k] for p in drawn]) for k in drawn[0]}
    for key in ("mass_factor", "inertia_factor", "thrust_gain", "thrust_misalignment_deg"):
        lo, hi = RANGES[key]
        v = values[key]
        assert lo <= v.min() and v.max() <= hi
        assert v.min() < lo + 0.05 * (hi - lo) and v.max() > hi - 0.05 * (hi - lo), key  # spread to both ends
    # per axis, independently
    assert abs(np.corrcoef(values["thrust_gain"][:, 0], values["thrust_gain"][:, 1])[0, 1]) < 0.2
    axes = values["thrust_misalignment_axis"]
    assert np.allclose(np.linalg.norm(axes, axis=1), 1) and np.linalg.norm(axes.mean(0)) < 0.15  # over the sphere
    scale = values["obs_noise_std"] / np.asarray(SENSOR_NOISE_STD)
    assert np.allclose(scale, scale[:, :1]) and 0 <= scale.min() and scale.max() <= 3 and scale.max() > 2.8
    # the drawn plant is what the env flies: a push from rest, at identity attitude
    _, info = env.reset(seed=11, options={"initial_state": np.r_[[20, 0, 0], [0, 0, 0], [1, 0, 0, 0], [0, 0, 0]]})
    p = info["plant"]
    env.step([0.1, 0, 0, 0, 0, 0])
    dv = env.state[3:6]
    assert np.isclose(np.linalg.norm(dv), 0.1 * 0.1 * p["thrust_gain"][0] / p["mass_factor"], rtol=1e-3)
    turned = math.degrees(math.acos(dv[0] / np.linalg.norm(dv)))  # about a random axis: by at most the angle
    assert 0.1 < turned <= p["thrust_misalignment_deg"] + 0.05


def test_a_changed_range_leaves_the_other_draws_alone_and_presets_are_ranges():
    only_mass = SpacecraftDockingEnv(randomize={"mass_factor": (0.8, 1.2)})
    both = SpacecraftDockingEnv(randomize={"mass_factor": (0.8, 1.2), "thrust_gain": (0.7, 1.0)})
    for seed in range(5):
        a, b = plants(only_mass, [seed])[0], plants(both, [seed])[0]
        assert a["mass_factor"] == b["mass_factor"] and a["thrust_gain"] == [1.0] * 3 != b["thrust_gain"]
    assert SpacecraftDockingEnv(randomize="wide").randomize == randomization.PRESETS["wide"]
    assert not SpacecraftDockingEnv(randomize={}).randomize


def test_a_plant_replays_through_reset_options():
    env = SpacecraftDockingEnv(randomize="wide")
    _, info = env.reset(seed=5)
    replay = SpacecraftDockingEnv()
    _, again = replay.reset(seed=5, options={"plant": info["plant"]})
    assert again["plant"] == info["plant"] and replay.true_params == env.true_params
    _, back = replay.reset(seed=5)  # the next episode without one flies the fixed plant again
    assert back["plant"] == SpacecraftDockingEnv().plant
    _, part = replay.reset(options={"plant": {"mass_factor": 2.0}})
    assert part["plant"]["mass_factor"] == 2.0 and part["plant"]["thrust_gain"] == [1.0] * 3
    with pytest.raises(ValueError, match="plant key must be one of"):
        replay.reset(options={"plant": {"mass": 2.0}})


@pytest.mark.parametrize("randomize, match", [
    ({"mass_factor": (1.2, 0.8)}, r"randomize\['mass_factor'\] must be a range \(low, high\).*got \(1.2, 0.8\)"),
    ({"thrust_gain": (0.0, 1.0)}, r"randomize\['thrust_gain'\].*each > 0.*got \(0.0, 1.0\)"),
    ({"inertia_factor": (-1, 1)}, r"randomize\['inertia_factor'\]"),
    ({"mass_factor": (0.8, float("nan"))}, r"randomize\['mass_factor'\].*nan"),
    ({"noise_scale": (-1, 2)}, r"randomize\['noise_scale'\].*>= 0"),
    ({"thrust_misalignment_deg": (0, 200)}, r"randomize\['thrust_misalignment_deg'\].*<= 180"),
    ({"mass_factor": 1.1}, r"randomize\['mass_factor'\].*got 1.1"),
    ({"mass": (0.8, 1.2)}, r"randomize key must be one of .*got 'mass'"),
    ("extreme", r"randomize \(a preset name\) must be one of \('mild', 'wide'\), got 'extreme'"),
    (3, "randomize must be a dict of ranges or a preset name"),
])
def test_bad_ranges_are_refused_naming_the_field(randomize, match):
    with pytest.raises(ValueError, match=match) as e:
        SpacecraftDockingEnv(randomize=randomize)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("kwargs, match", [
    ({"mass_factor": 1.2, "randomize": {"mass_factor": (0.8, 1.2)}}, r"randomize\['mass_factor'\] draws what "
                                                                      "mass_factor fixes.*pass one"),
    ({"obs_noise_std": 0.01, "randomize": "mild"}, "obs_noise_std is set too"),
    ({"thrust_misalignment_axis": (0, 0, 1), "randomize": {"thrust_misalignment_deg": (0, 5)}}, "thrust_misalignment"),
])
def test_a_fixed_kwarg_and_its_randomisation_are_not_both_taken(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SpacecraftDockingEnv(**kwargs)


def test_safety_filter_margins_assume_the_largest_noise():
    noisy = SpacecraftDockingEnv(safety_filter="asif", obs_noise_std=[3 * s for s in SENSOR_NOISE_STD])
    drawn = SpacecraftDockingEnv(safety_filter="asif", randomize={"noise_scale": (0, 3)})
    assert drawn._filter.radius == noisy._filter.radius > SpacecraftDockingEnv(safety_filter="asif")._filter.radius


def test_lerobot_env_config_randomises_its_vector_envs():
    import draccus
    from lerobot.envs.factory import make_env_config

    from lerobot_ilsrd.envs.checks import ConfigFieldError
    from lerobot_ilsrd.envs.lerobot_env import SpacecraftDockingEnvConfig

    cfg = draccus.parse(SpacecraftDockingEnvConfig, args=["--randomize={mass_factor: [0.8, 1.2], noise_scale: [0, 3]}",
                                                          "--episode_length=5", "--render_mode=null"])
    assert cfg.gym_kwargs["randomize"] == {"mass_factor": [0.8, 1.2], "noise_scale": [0, 3]}
    vec = cfg.create_envs(n_envs=2)["spacecraft_docking"][0]
    _, info = vec.reset(seed=[0, 1])
    masses = info["plant"]["mass_factor"]
    assert masses[0] != masses[1] and all(0.8 <= m <= 1.2 for m in masses)
    assert info["plant"]["thrust_gain"][0] == [1.0] * 3
    vec.close()
    assert make_env_config("spacecraft_docking", randomize="wide").gym_kwargs["randomize"] == "wide"
    with pytest.raises(ConfigFieldError, match=r"env \(spacecraft_docking\): randomize\['mass_factor'\]"):
        make_env_config("spacecraft_docking", randomize={"mass_factor": [1.2, 0.8]})
