"""DRL baselines: training env chain, C51 projection by hand, SB3's n-step targets through
D4PG's projection by hand, SAC / D4PG training through the one entry, checkpoints, resume,
loading, controllers and the CLI (tiny networks and a few hundred steps)."""

import csv
import dataclasses
import json
import re

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.buffers import NStepReplayBuffer, ReplayBuffer
from stable_baselines3.common.save_util import load_from_pkl

import lerobot_ilsrd  # noqa: F401  (registers the env)
from lerobot_ilsrd.controllers.registry import checkpoint_type, controller_for_checkpoint
from lerobot_ilsrd.envs.rollout import rollout
from lerobot_ilsrd.rl import ALGOS, algos, d4pg, load_controller, sac, train
from lerobot_ilsrd.rl.wrappers import OBS_SCALE, REWARD_SCALE, make_env

LOW = np.array([-0.2] * 3 + [-8.0] * 3)
HIGH = -LOW
TINY = {
    "sac": sac.SACConfig(total_steps=400, learning_starts=100, batch_size=32, net_arch=(32, 32), buffer_size=1000,
                         max_episode_steps=150, checkpoint_every=200),
    "d4pg": d4pg.D4PGConfig(total_steps=400, num_envs=2, learning_starts=100, batch_size=32, hidden=(32, 32),
                            buffer_size=1000, max_episode_steps=150, checkpoint_every=200),
}


@pytest.fixture(autouse=True)
def one_thread():
    torch.set_num_threads(1)


def observed_states(n=20):
    """Observations along a short random-action episode, in physical units."""
    env = make_env()
    rng = np.random.default_rng(0)
    env.reset(seed=3)
    out = []
    for _ in range(n):
        env.step(rng.uniform(-1, 1, 6).astype(np.float32))
        out.append(env.unwrapped.state)
    return np.array(out)


def assert_valid_controller(controller):
    """Finite, within the env's limits, deterministic; runs in the benchmark's rollout."""
    states = observed_states()
    actions = np.array([controller.act(s) for s in states])
    assert np.isfinite(actions).all() and (actions >= LOW).all() and (actions <= HIGH).all()
    assert np.array_equal(actions, np.array([controller.act(s) for s in states]))
    traj = rollout(gym.make("SpacecraftDocking-v0"), controller, seed=0, max_steps=30)
    assert traj.actions.shape == (30, 6) and np.isfinite(traj.states).all()
    return actions


@pytest.mark.filterwarnings("ignore:.*(infinity|different from the unwrapped).*:UserWarning")
def test_training_env_chain_scales_and_exposes_the_true_state():
    env = make_env(obs_noise_std=0.01, privileged=True)
    obs, _ = env.reset(seed=0)
    truth = env.unwrapped.state
    assert obs.shape == (26,) and obs.dtype == np.float32
    np.testing.assert_allclose(obs[13:], truth * OBS_SCALE, rtol=1e-6)
    assert not np.allclose(obs[:13], obs[13:], atol=1e-4)  # the actor's half is noisy
    obs, reward, *_, info = env.step(np.ones(6, dtype=np.float32))
    np.testing.assert_allclose(info["applied_action"], HIGH)
    assert reward == pytest.approx(REWARD_SCALE * sum(info["reward_terms"].values()))
    assert make_env().observation_space.shape == (13,)
    check_env(make_env(obs_noise_std=0.01, privileged=True), skip_render_check=True)


SUPPORT = torch.tensor([-2.0, -1.0, 0.0, 1.0, 2.0])
P = torch.tensor([0.1, 0.2, 0.3, 0.2, 0.2])


@pytest.mark.parametrize("reward, discount, expected", [
    # r + d·z = (−0.5, 0, 0.5, 1, 1.5): −0.5 splits 0.1 as 0.05/0.05 onto −1/0, 0 keeps 0.2, 0.5 splits
    # 0.3 onto 0/1, 1 keeps 0.2, 1.5 splits 0.2 onto 1/2.
    (0.5, 0.5, [0.0, 0.05, 0.05 + 0.2 + 0.15, 0.15 + 0.2 + 0.1, 0.1]),
    # (−0.5, 0.5, 1.5, 2.5, 3.5) clipped at v_max = 2: the last two atoms land on 2 entirely.
    (1.5, 1.0, [0.0, 0.05, 0.05 + 0.1, 0.1 + 0.15, 0.15 + 0.2 + 0.2]),
    # (−5, −4, −3, −2, −1) clipped at v_min = −2: four atoms' mass on −2, the last stays on −1.
    (-3.0, 1.0, [0.1 + 0.2 + 0.3 + 0.2, 0.2, 0.0, 0.0, 0.0]),
    # terminal (d = 0): all mass at r = −0.7, 0.7 of it to −1 and 0.3 to 0.
    (-0.7, 0.0, [0.0, 0.7, 0.3, 0.0, 0.0]),
])
def test_categorical_projection_matches_hand_computation(reward, discount, expected):
    out = d4pg.categorical_projection(P[None], torch.tensor([reward]), torch.tensor([discount]), SUPPORT)
    torch.testing.assert_close(out[0], torch.tensor(expected), atol=1e-6, rtol=0)
    assert out.sum().item() == pytest.approx(1.0)


def test_categorical_projection_keeps_mass_and_mean_inside_the_support():
    g = torch.Generator().manual_seed(0)
    support = torch.linspace(-250, 0, 101)
    probs = torch.softmax(torch.randn(64, 101, generator=g), -1)
    rewards, discounts = -torch.rand(64, generator=g), 0.99 ** 5 * (torch.rand(64, generator=g) > 0.2)
    out = d4pg.categorical_projection(probs, rewards, discounts, support)
    assert (out >= 0).all()
    torch.testing.assert_close(out.sum(-1), torch.ones(64))
    # Every shifted atom stays within [−250, 0], so the projection preserves the mean exactly.
    torch.testing.assert_close(out @ support, rewards + discounts * (probs @ support), atol=1e-3, rtol=1e-5)


def test_n_step_targets_from_sb3s_buffer_match_hand_computation():
    """SB3's n-step buffer (n = 2, γ = 0.5) into D4PG's target, the target critic fixed to P on
    SUPPORT: each target is P shifted by the sample's (R⁽²⁾, d) and projected, by hand."""
    cfg = d4pg.D4PGConfig(1, n_step=2, gamma=0.5, buffer_size=10, hidden=(8,), num_atoms=5, v_min=-2.0, v_max=2.0)
    model = d4pg.D4PG("MlpPolicy", make_env(), seed=0, device="cpu", **cfg.sb3_kwargs())
    assert isinstance(model.replay_buffer, NStepReplayBuffer)
    with torch.no_grad():
        model.critic_target.q_net[-1].weight.zero_()
        model.critic_target.q_net[-1].bias.copy_(P.log())
    # (reward, terminated, truncated); observation i, next observation i + 1.
    steps = [(-0.5, False, False), (1.0, False, False), (0.5, True, False), (-1.0, False, True), (0.0, False, False)]
    for i, (reward, terminated, truncated) in enumerate(steps):
        model.replay_buffer.add(np.full((1, 13), i, np.float32), np.full((1, 13), i + 1, np.float32),
                                np.zeros((1, 6), np.float32), np.array([reward]), np.array([terminated or truncated]),
                                [{"TimeLimit.truncated": truncated}])
    data = model.replay_buffer._get_samples(np.arange(5))
    # 0: R = −0.5 + 0.5·1 = 0, d = γ² (from o2); 1: R = 1 + 0.5·0.5, then terminated; 2: terminated;
    # 3: truncated after one step, d = γ (from its own o4); 4: the newest step, cut there: d = γ.
    np.testing.assert_allclose(data.rewards[:, 0], [0.0, 1.25, 0.5, -1.0, 0.0])
    np.testing.assert_allclose(data.next_observations[:, 0], [2, 3, 3, 4, 5])
    expected = torch.tensor([
        [0.0, 0.1, 0.75, 0.15, 0.0],  # 0.25·z = (−0.5, −0.25, 0, 0.25, 0.5)
        [0.0, 0.0, 0.0, 0.75, 0.25],  # all mass at 1.25
        [0.0, 0.0, 0.5, 0.5, 0.0],  # all mass at 0.5
        [0.2, 0.5, 0.3, 0.0, 0.0],  # −1 + 0.5·z = (−2, −1.5, −1, −0.5, 0)
        [0.0, 0.2, 0.5, 0.3, 0.0],  # 0.5·z = (−1, −0.5, 0, 0.5, 1)
    ])
    torch.testing.assert_close(model.target_distribution(data), expected, atol=1e-6, rtol=0)


@pytest.mark.parametrize("algo, asymmetric", [("sac", False), ("sac", True), ("d4pg", False)])
def test_training_checkpoints_resumes_and_round_trips(tmp_path, algo, asymmetric):
    cfg, n = TINY[algo], TINY[algo].num_envs
    final = algos.train(algo, cfg, tmp_path, seed=0, obs_noise_std=0.01, asymmetric=asymmetric)
    ckpts = tmp_path / "checkpoints"
    assert {p.name for p in ckpts.iterdir()} == {f"{algo}_000000200.zip", f"{algo}_000000400.zip", "replay_buffer.pkl"}
    with open(tmp_path / "episodes.csv") as f:
        episodes = list(csv.DictReader(f))
    assert len(episodes) >= 2 and all(0 < int(e["length"]) <= 150 for e in episodes)  # ≥ 1 episode per env
    with open(tmp_path / "sb3" / "from_000000000" / "progress.csv") as f:
        losses = [(row["train/critic_loss"], row["train/actor_loss"]) for row in csv.DictReader(f)
                  if row.get("train/critic_loss")]  # rows from before learning_starts have none
    assert losses and np.isfinite(np.array(losses, dtype=float)).all()

    model = ALGOS[algo].cls.load(final)
    assert model.num_timesteps == 400 and model.ilsrd_meta["algo"] == algo
    assert model.ilsrd_meta["privileged"] == asymmetric
    np.testing.assert_allclose(model.ilsrd_meta["action_high"], HIGH)
    if asymmetric:
        policy = model.policy
        assert isinstance(policy, sac.PrivilegedSACPolicy) and policy.observation_space.shape == (26,)
        assert (policy.actor.features_extractor.start, policy.actor.features_extractor.stop) == (0, 13)
        for critic in (policy.critic, policy.critic_target):
            assert (critic.features_extractor.start, critic.features_extractor.stop) == (13, 26)
    if algo == "d4pg":  # the distributional critic and both learning rates survive save/load
        assert isinstance(model.policy, d4pg.D4PGPolicy)
        assert model.replay_buffer_kwargs == {"n_steps": cfg.n_step, "gamma": cfg.gamma}
        torch.testing.assert_close(model.critic_target.support, torch.linspace(cfg.v_min, cfg.v_max, cfg.num_atoms))
        assert model.critic(torch.zeros(3, 13), torch.zeros(3, 6)).shape == (3, cfg.num_atoms)
        assert model.actor.optimizer.param_groups[0]["lr"] == cfg.actor_lr
        assert model.critic.optimizer.param_groups[0]["lr"] == cfg.critic_lr
    assert checkpoint_type(final) == controller_for_checkpoint(ckpts / f"{algo}_000000200.zip") == algo
    assert_valid_controller(load_controller(final))
    assert_valid_controller(load_controller(ckpts / f"{algo}_000000200.zip"))

    with pytest.raises(FileExistsError, match="--resume"):
        algos.train(algo, cfg, tmp_path, seed=0, asymmetric=asymmetric)
    saved = load_from_pkl(ckpts / "replay_buffer.pkl")
    assert saved.pos == 400 // n - 1  # a checkpoint precedes storing its own step's transitions
    algos.train(algo, dataclasses.replace(cfg, total_steps=600), tmp_path, seed=0, obs_noise_std=0.01,
                asymmetric=asymmetric, resume=True)
    assert ALGOS[algo].cls.load(final).num_timesteps == 600
    assert (ckpts / f"{algo}_000000600.zip").is_file() and (tmp_path / "sb3" / "from_000000400").is_dir()
    resumed = load_from_pkl(ckpts / "replay_buffer.pkl")  # the restored buffer, extended by the resumed run
    assert type(resumed) is (NStepReplayBuffer if algo == "d4pg" else ReplayBuffer)
    assert resumed.pos == saved.pos + 200 // n - 1
    np.testing.assert_array_equal(resumed.observations[:saved.pos], saved.observations[:saved.pos])
    assert (np.maximum(resumed.timeouts, resumed.dones)[saved.pos - 1] == 1).all()  # interrupted episodes end there


@pytest.mark.parametrize("algo, with_algo", [("sac", True), ("sac", False), ("d4pg", True)])
def test_controller_is_the_deterministic_policy_in_physical_units(tmp_path, algo, with_algo):
    model = ALGOS[algo].cls("MlpPolicy", make_env(), buffer_size=10, policy_kwargs={"net_arch": [16]}, seed=0,
                            device="cpu")
    model.ilsrd_meta = {"action_low": LOW.tolist(), "action_high": HIGH.tolist(), "privileged": False}
    if with_algo:  # without: a SAC archive saved before ilsrd_meta named its algorithm
        model.ilsrd_meta["algo"] = algo
    model.save(tmp_path / "m.zip")
    s = observed_states(5)
    obs = torch.as_tensor(s * OBS_SCALE, dtype=torch.float32)
    with torch.no_grad():  # D4PG's actor is tanh(μ(o)); SAC's deterministic action tanh of its mean
        a = (model.actor(obs) if algo == "d4pg" else model.actor(obs, deterministic=True)).double().numpy()
    controller = load_controller(tmp_path / "m.zip")
    assert checkpoint_type(tmp_path / "m.zip") == algo
    np.testing.assert_allclose(np.array([controller.act(x) for x in s]), a * HIGH, rtol=1e-5, atol=1e-6)


def test_old_d4pg_pt_checkpoints_are_refused_with_what_to_do(tmp_path):
    old = tmp_path / "final_model.pt"
    torch.save({"config": {}, "meta": {}, "step": 0, "agent": {"actor": {}}}, old)
    for load in (checkpoint_type, load_controller):
        with pytest.raises(ValueError, match=re.escape(f"{old} is a D4PG checkpoint of the former hand-written "
                                                       "trainer (.pt), which can no longer be loaded: retrain with "
                                                       "`ilsrd-train-rl --algo d4pg`")):
            load(old)


def test_bad_settings_are_refused_by_name(tmp_path):
    with pytest.raises(ValueError, match=r"D4PGConfig\.v_max must be a finite number > -250, got -300"):
        d4pg.D4PGConfig(10, v_max=-300.0)
    with pytest.raises(ValueError, match=r"SACConfig\.net_arch \(each width\) must be an integer >= 1, got 0"):
        sac.SACConfig(10, net_arch=(32, 0))
    with pytest.raises(ValueError, match=r"D4PGConfig\.gamma must be .*got 1\.5"):
        dataclasses.replace(TINY["d4pg"], gamma=1.5)
    with pytest.raises(ValueError, match=r"algo must be one of \['d4pg', 'sac'\], got 'td3'"):
        algos.train("td3", TINY["sac"], tmp_path, seed=0)
    with pytest.raises(TypeError, match="cfg for 'd4pg' must be a D4PGConfig, got SACConfig"):
        algos.train("d4pg", TINY["sac"], tmp_path, seed=0)
    with pytest.raises(ValueError, match="d4pg has no privileged critic"):
        algos.train("d4pg", TINY["d4pg"], tmp_path, seed=0, asymmetric=True)
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize("algo, extra", [("sac", ["--asymmetric", "--obs-noise-std", "0.02"]), ("d4pg", [])])
def test_cli_writes_a_model_and_its_config(tmp_path, algo, extra):
    train.main(["--algo", algo, "--total-steps", "40", "--seed", "3", "--output-dir", str(tmp_path), *extra])
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["algo"] == algo and config["seed"] == 3 and config["config"]["total_steps"] == 40
    assert config["asymmetric"] == (algo == "sac")
    preset = dataclasses.replace(ALGOS[algo].presets["cpu"], total_steps=40)
    assert config["config"] == json.loads(json.dumps(dataclasses.asdict(preset)))
    assert_valid_controller(load_controller(tmp_path / "final_model.zip"))


def test_cli_rejects_asymmetric_d4pg(tmp_path):
    with pytest.raises(SystemExit):
        train.main(["--algo", "d4pg", "--asymmetric", "--output-dir", str(tmp_path)])
