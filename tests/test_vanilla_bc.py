"""The vanilla_bc baseline: training signal, shapes, clip, save/load, errors, config file, real lerobot-train."""

import json

import gymnasium as gym
import numpy as np
import pytest
import torch
from lerobot.configs import FeatureType, PolicyFeature

import lerobot_ilsrd  # noqa: F401
from lerobot_ilsrd.policies.vanilla_bc.configuration_vanilla_bc import VanillaBCConfig
from lerobot_ilsrd.envs.checks import ConfigFieldError
from lerobot_ilsrd.policies.vanilla_bc.modeling_vanilla_bc import VanillaBCPolicy
from lerobot_ilsrd.presets import preset_path
from lerobot_ilsrd.policies.vanilla_bc.processor_vanilla_bc import make_vanilla_bc_pre_post_processors

from conftest import BIN, REPO, fit, run

FEATURES = dict(input_features={"observation.state": PolicyFeature(FeatureType.STATE, (13,))},
                output_features={"action": PolicyFeature(FeatureType.ACTION, (6,))}, device="cpu")
STATS = {"observation.state": {"mean": np.linspace(-1, 1, 13), "std": np.linspace(0.5, 2, 13)},
         "action": {"mean": np.array([0.01, 0, -0.01, 0.5, 0, -0.5]), "std": np.array([0.05] * 3 + [2.0] * 3)}}
LIMITS = torch.tensor([0.2, 0.2, 0.2, 8.0, 8.0, 8.0])


def config(**kw):
    return VanillaBCConfig(**{"hidden_dim": 64, **FEATURES, **kw})


def batch(b=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    state = torch.randn(b, 13, generator=g)
    return {"observation.state": state, "action": torch.tanh(state[:, :6] - state[:, 6:12]).unsqueeze(1)}


@pytest.mark.parametrize("loss", ["l1", "mse"])
def test_a_few_dozen_steps_reduce_the_loss(loss):
    torch.manual_seed(0)
    policy = VanillaBCPolicy(config(action_loss=loss, activation="gelu", dropout=0.1))
    data = batch()
    losses, info = fit(policy, data)
    assert np.isfinite(losses).all() and losses[-1] < 0.5 * losses[0] and f"{loss}_loss" in info
    policy.eval()  # no dropout: the two reductions see the same network
    per_sample, _ = policy.forward(data, reduction="none")
    assert per_sample.shape == (32,) and torch.allclose(per_sample.mean(), policy.forward(data)[0])


def test_the_network_is_a_five_layer_mlp_predicting_one_action():
    policy = VanillaBCPolicy(config())
    assert [m.out_features for m in policy.mlp if isinstance(m, torch.nn.Linear)] == [64, 64, 64, 64, 6]
    assert policy.config.action_delta_indices == [0] and policy.config.observation_delta_indices is None
    assert policy.predict_action_chunk({"observation.state": torch.randn(4, 13)}).shape == (4, 1, 6)


def test_select_action_is_one_step_and_the_postprocessor_clips_to_limits():
    cfg = config()
    policy = VanillaBCPolicy(cfg)
    pre, post = make_vanilla_bc_pre_post_processors(cfg, dataset_stats=STATS)
    policy.reset()
    a = post(policy.select_action(pre({"observation.state": torch.randn(13)})))
    assert a.shape == (1, 6) and torch.isfinite(a).all() and (a.abs() <= LIMITS).all()
    assert torch.allclose(post(torch.full((1, 6), 1e3)), LIMITS.unsqueeze(0))
    assert torch.allclose(post(torch.full((1, 6), -1e3)), -LIMITS.unsqueeze(0))


def test_save_and_load_give_identical_actions(tmp_path):
    from lerobot.policies.factory import make_pre_post_processors

    cfg = config()
    policy = VanillaBCPolicy(cfg)
    pre, post = make_vanilla_bc_pre_post_processors(cfg, dataset_stats=STATS)
    for part in (policy, pre, post):
        part.save_pretrained(tmp_path)
    loaded = VanillaBCPolicy.from_pretrained(tmp_path)
    pre2, post2 = make_pre_post_processors(loaded.config, pretrained_path=str(tmp_path))
    for s in torch.randn(5, 13) * 3:
        obs = {"observation.state": s}
        assert torch.equal(post(policy.select_action(pre(obs))), post2(loaded.select_action(pre2(obs))))


def test_missing_state_feature_fails_at_construction():
    cfg = VanillaBCConfig(input_features={"observation.environment_state": PolicyFeature(FeatureType.ENV, (13,))},
                          output_features=FEATURES["output_features"], device="cpu")
    with pytest.raises(ValueError, match="observation.state"):
        VanillaBCPolicy(cfg)


@pytest.mark.parametrize("kwargs, match", [
    ({"activation": "tanh"}, "activation"), ({"action_loss": "huber"}, "action_loss"),
    ({"n_layers": 1}, "n_layers"), ({"action_low": [0.0] * 6, "action_high": [0.0] * 6}, "action_low"),
])
def test_bad_configs_fail_at_construction(kwargs, match):
    with pytest.raises(ConfigFieldError, match=match):
        config(**kwargs)


def test_cpu_config_file_is_a_valid_vanilla_bc_config():
    policy = json.loads(preset_path("vanilla_bc_cpu").read_text())["policy"]
    assert policy.pop("type") == "vanilla_bc"
    cfg = VanillaBCConfig(**policy)
    assert cfg.n_layers == 5 and cfg.get_optimizer_preset().lr == policy["optimizer_lr"]


def test_lerobot_train_writes_a_checkpoint_that_runs_in_the_env(tiny_dataset, tmp_path):
    """Needs `lerobot_ilsrd/__init__.py` to import `configuration_vanilla_bc` (plugin registration)."""
    from lerobot_ilsrd.controllers.policy import PolicyController

    out_dir = tmp_path / "train"
    run([BIN / "lerobot-train", "--policy.type=vanilla_bc", f"--dataset.repo_id={REPO}", f"--dataset.root={tiny_dataset}",
         "--policy.device=cpu", "--policy.push_to_hub=false", "--wandb.enable=false", "--num_workers=0",
         "--steps=4", "--batch_size=4", "--save_freq=4", "--policy.hidden_dim=32", f"--output_dir={out_dir}"], tmp_path)
    checkpoint = out_dir / "checkpoints" / "last" / "pretrained_model"
    assert json.loads((checkpoint / "config.json").read_text())["type"] == "vanilla_bc"

    controller = PolicyController(checkpoint)
    env = gym.make("SpacecraftDocking-v0")
    obs, _ = env.reset(seed=3)
    controller.reset()
    base = env.unwrapped
    for _ in range(20):
        a = controller.act(obs["agent_pos"])
        assert a.shape == (6,) and np.all(np.isfinite(a))
        assert np.all(a >= base.action_low - 1e-6) and np.all(a <= base.action_high + 1e-6)  # float32 clip
        obs, *_ = env.step(a)
