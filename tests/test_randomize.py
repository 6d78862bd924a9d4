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
    from lerobot_ilsrd.benchmark.sweep import WIDE_LEVELS  # "authority" spans the widened sweep's plant levels

    authority = randomization.PRESETS["authority"]
    for sweep, key in (("mass", "mass_factor"), ("mass", "inertia_factor"), ("thrust_gain", "thrust_gain"),
                       ("misalignment", "thrust_misalignment_deg")):
        assert authority[key] == (min(WIDE_LEVELS[sweep]), max(WIDE_LEVELS[sweep]))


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
    ("extreme", r"randomize \(a preset name\) must be one of \('mild', 'wide', 'authority'\), got 'extreme'"),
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


# --------------------------------------------------------------------------- the privileged expert
def random_states(rng, n, still=False):
    q = rng.standard_normal((n, 4))
    w = np.zeros((n, 3)) if still else rng.uniform(-1, 1, (n, 3))
    return np.hstack([rng.uniform(-50, 50, (n, 3)), rng.uniform(-0.5, 0.5, (n, 3)),
                      q / np.linalg.norm(q, axis=1, keepdims=True), w])


def random_actions(rng, n, torque=True):
    a = rng.uniform(-1, 1, (n, 6)) * np.r_[[0.2] * 3, [8.0] * 3]
    a[:, 3:] *= torque
    return a


def test_privileged_model_is_the_true_plant_and_the_nominal_model_is_not():
    from lerobot_ilsrd.dataset_tools.mpc import MPCExpert

    rng = np.random.default_rng(0)
    env = SpacecraftDockingEnv(randomize={"mass_factor": (1.2, 1.3), "inertia_factor": (1.3, 1.5),
                                          "thrust_gain": (0.6, 0.8)})
    _, info = env.reset(seed=2)
    privileged = MPCExpert.from_env(env, plant=info["plant"], compile_residual=False)
    nominal = MPCExpert.from_env(env, compile_residual=False)
    truth = dyn.Plant(env.true_params, env.dt)
    assert privileged.params == env.true_params
    for s, a in zip(random_states(rng, 20), random_actions(rng, 20)):
        np.testing.assert_allclose(privileged.predict(s, a), truth.step(s, a), rtol=0, atol=1e-12)
        off = np.abs(nominal.predict(s, a) - truth.step(s, a))
        assert off[3:6].max() > 5e-4 and off[10:].max() > 1e-3  # m/s and rad/s after one step
        np.testing.assert_allclose(nominal.predict(s, a), dyn.Plant(env.nominal_params, env.dt).step(s, a),
                                   rtol=0, atol=1e-12)

    # A misalignment turns the thrust with the attitude: the model holds the measured attitude over
    # the step, so it is exact while the attitude holds still and close to it while it turns.
    env = SpacecraftDockingEnv(thrust_misalignment_deg=10.0, thrust_gain=0.8, mass_factor=1.2)
    privileged = MPCExpert.from_env(env, plant=env.plant, compile_residual=False)
    nominal = MPCExpert.from_env(env, compile_residual=False)
    truth = dyn.Plant(env.true_params, env.dt)
    for s, a in zip(random_states(rng, 10, still=True), random_actions(rng, 10, torque=False)):
        np.testing.assert_allclose(privileged.predict(s, a), truth.step(s, a), rtol=0, atol=1e-12)
    for s, a in zip(random_states(rng, 10), random_actions(rng, 10)):
        step = truth.step(s, a)
        np.testing.assert_allclose(privileged.predict(s, a)[6:], step[6:], rtol=0, atol=1e-12)
        assert np.abs(privileged.predict(s, a) - step)[3:6].max() < 0.1 * np.abs(nominal.predict(s, a) - step)[3:6].max()


def test_privileged_expert_takes_each_episodes_plant():
    """`PrivilegedMPC` swaps its model at every reset (no rebuild): the same actions as an expert
    built for that episode's plant; a nominal expert refuses a plant."""
    from lerobot_ilsrd.dataset_tools.mpc import MPCExpert, PrivilegedMPC
    from lerobot_ilsrd.envs.rollout import rollout

    env = gym.make("SpacecraftDocking-v0", randomize="wide")
    expert = PrivilegedMPC(env, compile_residual=False)
    params = []
    for seed in (0, 1):
        traj = rollout(env, expert, seed=seed, max_steps=60)
        params.append(expert.params)
        assert expert.params == env.unwrapped.true_params and expert.solver_failures == 0
        assert np.isfinite(traj.actions).all() and traj.status == "running"
    assert params[0] != params[1]
    built = MPCExpert.from_env(env, plant=env.unwrapped.plant, compile_residual=False)
    obs, _ = env.reset(seed=1)
    expert.reset()
    for _ in range(5):
        a = expert.act(obs["agent_pos"])
        np.testing.assert_allclose(a, built.act(obs["agent_pos"]), rtol=1e-9, atol=1e-12)
        obs, *_ = env.step(a)
    with pytest.raises(RuntimeError, match="plant_input"):
        MPCExpert.from_env(env, compile_residual=False).set_plant(env.unwrapped.true_params)


# --------------------------------------------------------------------------- recording and DAgger
REPO = "local/test_randomize"


def test_record_on_randomised_plants_with_the_privileged_expert_and_dart(tmp_path):
    """ilsrd-record --randomize --expert mpc_privileged --dart-sigma: the metadata names the expert
    and each episode's plant (the seed's draw); the labels are the expert's clean actions (a fresh
    expert fed the recorded observations gives them), the executed ones had the DART noise (the
    true plant flown with them reproduces the recorded states)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_ilsrd.dataset_tools import record as rec

    root = tmp_path / "ds"
    rec.main(["--root", str(root), "--repo-id", REPO, "--num-episodes", "2", "--episode-steps", "25", "--randomize",
              "wide", "noise_scale=0:0", "--expert", "mpc_privileged", "--dart-sigma", "0.1"])
    settings = rec.load_settings(root)
    assert (settings.expert, settings.dart_sigma) == ("mpc_privileged", 0.1)
    assert settings.randomize == {**{k: list(v) for k, v in randomization.PRESETS["wide"].items()},
                                  "noise_scale": [0.0, 0.0]}
    assert "`mpc_privileged` (2)" in (root / "README.md").read_text()
    data = LeRobotDataset(REPO, root=root).hf_dataset.with_format("numpy")
    episode, states, labels = (np.stack(data[k]) for k in ("episode_index", "observation.state", "action"))
    env = settings.make_env()
    base = env.unwrapped
    episodes = rec.recorded_episodes(root)
    assert episodes[0]["plant"] != episodes[1]["plant"]
    for i, meta in enumerate(episodes):
        _, info = env.reset(seed=meta["seed"])
        assert meta["expert"] == "mpc_privileged" and meta["plant"] == info["plant"]
        assert meta["plant"]["obs_noise_std"] == [0.0] * 13
        expert = rec.make_expert("mpc_privileged", env)
        expert.reset()
        obs, recorded = states[episode == i], labels[episode == i]
        clean = np.array([expert.act(o) for o in obs])
        np.testing.assert_array_equal(clean.astype(np.float32), recorded)
        noise = np.random.default_rng([meta["seed"], 1])
        plant = dyn.Plant(base.true_params, base.dt)
        s = np.asarray(meta["initial_state"])
        for t in range(len(obs) - 1):
            executed = np.clip(clean[t] + 0.1 * base.action_high * noise.standard_normal(6), base.action_low,
                               base.action_high)
            assert not np.array_equal(plant.step(s, clean[t]).astype(np.float32), obs[t + 1])
            s = plant.step(s, executed)
            np.testing.assert_array_equal(s.astype(np.float32), obs[t + 1])


@pytest.mark.parametrize("argv, match", [
    (["--randomize", "extreme"], "--randomize: randomize (a preset name) must be one of ('mild', 'wide', 'authority')"),
    (["--randomize", "mass_factor=1.2:0.8"], "--randomize: randomize['mass_factor'] must be a range"),
    (["--randomize", "thrust_gain=0:1"], "--randomize: randomize['thrust_gain'] must be a range (low, high) of "
                                         "finite numbers with low <= high, each > 0, got (0.0, 1.0)"),
    (["--randomize", "mass_factor=1"], "--randomize: items must be a preset name ('mild', 'wide', 'authority') or KEY=LO:HI"),
    (["--randomize", "gain=0.7:1"], "--randomize: randomize key must be one of"),
    (["--randomize", "noise_scale=0:3", "--obs-noise-std", "0.01"], "obs_noise_std is set too"),
    (["--dart-sigma", "1.5"], "--dart-sigma must be in [0, 1] (a fraction of the action bound), got 1.5"),
    (["--dart-sigma", "nan"], "--dart-sigma must be in [0, 1]"),
    (["--dart-sigma", "0.1", "--action-noise-std", "0.01", "0"], "--dart-sigma and --action-noise-std both"),
    (["--expert", "privileged"], "--expert: invalid choice: 'privileged'"),
])
def test_bad_record_flags_are_one_line_errors(argv, match, capsys, tmp_path):
    from lerobot_ilsrd.dataset_tools import record as rec

    with pytest.raises(SystemExit):
        rec.parse_args(["--root", str(tmp_path / "ds"), *argv])
    err = capsys.readouterr().err
    assert match in err and err.strip().splitlines()[-1].startswith("ilsrd-record: error: ")
    assert not (tmp_path / "ds").exists()


def test_dagger_labels_segments_on_their_rollouts_plants(tmp_path):
    """DAgger's --expert/--randomize/--dart-sigma replace the dataset's settings for the new
    segments, which fly the plants of the rollouts they continue and are keyed apart from the
    dataset's own labelling."""
    import argparse

    from lerobot_ilsrd.dataset_tools import record as rec
    from lerobot_ilsrd.workflows import dagger

    recorded = rec.RecordingSettings(expert="pd", episode_steps=20)
    root = tmp_path / "ds"
    rec.create_root(root, REPO, recorded)
    args = argparse.Namespace(expert="mpc_privileged", randomize=["mild"], dart_sigma=0.05, rollout_steps=20,
                              label_every=10, segment_steps=8)
    settings = dagger.labelling_settings(recorded, args)
    assert (settings.expert, settings.dart_sigma, settings.episode_steps) == ("mpc_privileged", 0.05, 20)
    assert dagger.labelling_settings(recorded, argparse.Namespace(expert=None, randomize=None,
                                                                  dart_sigma=None)) == recorded
    env = settings.make_env()
    visited = []
    for seed in (500_000, 500_001):  # as `visited_states` gives them: a rollout's states and its plant
        _, info = env.reset(seed=seed)
        visited.append(dagger.Visit(seed, 10, env.unwrapped.state, info["plant"]))
    jobs = dagger.segment_jobs(visited, 1, "0" * 16, args, settings.digest)
    assert jobs[0].key != dagger.segment_jobs(visited, 1, "0" * 16, args)[0].key
    assert rec.run_jobs(REPO, root, jobs, settings) == 2
    for meta, visit in zip(rec.recorded_episodes(root), visited):
        assert meta["expert"] == "mpc_privileged" and meta["plant"] == visit.plant and meta["length"] == 8
        assert np.allclose(meta["initial_state"], visit.state) and "lead_in" not in meta


def test_dagger_validation_flies_the_rollouts_plants_and_counts_collisions(checkpoint, tmp_path):
    """With randomised labelling, DAgger's per-round score draws each validation episode's plant
    from the same ranges (its rows keyed apart from the nominal score's), and counts collisions."""
    from lerobot_ilsrd.benchmark.run import load_done
    from lerobot_ilsrd.workflows import dagger

    ranges = {"mass_factor": [1.5, 1.6]}
    nominal = dagger.validation_score(checkpoint, 100_000, 2, 20, tmp_path / "nominal")
    randomised = dagger.validation_score(checkpoint, 100_000, 2, 20, tmp_path / "randomised", ranges)
    assert set(nominal) == set(randomised) == {"success_rate", "collisions", "ttp", "trp"}
    assert 0 <= randomised["collisions"] <= 2
    rows = list(load_done(tmp_path / "randomised").values())
    assert len(rows) == 2 and all(r["env_kwargs"] == {"randomize": ranges} for r in rows)
    assert not set(load_done(tmp_path / "nominal")) & set(load_done(tmp_path / "randomised"))
    by_seed = {r["seed"]: r["metrics"]["ttp"] for r in load_done(tmp_path / "nominal").values()}
    assert all(r["metrics"]["ttp"] != by_seed[r["seed"]] for r in rows)  # same starts, other plants
