"""Bad values are refused up front, naming the field and value: env kwargs, LeRobot env and policy
configs (through the real lerobot-train / lerobot-eval, where draccus would hide a ValueError),
and training data without normalisation stats."""

import math
import shutil
import subprocess

import gymnasium as gym
import pytest
import torch

import lerobot_ilsrd  # noqa: F401
from lerobot_ilsrd.policies.ilsrd.configuration_ilsrd import MAX_AGGREGATION_EXPONENT, ILSRDConfig
from lerobot_ilsrd.policies.vanilla_bc.configuration_vanilla_bc import VanillaBCConfig
from lerobot_ilsrd.envs.checks import ConfigFieldError
from lerobot_ilsrd.envs.lerobot_env import SpacecraftDockingEnvConfig
from lerobot_ilsrd.policies.ilsrd.modeling_ilsrd import ILSRDPolicy

from conftest import BIN, ENV, REPO
from test_policy import FEATURES, STATS


@pytest.mark.parametrize("kwargs, match", [
    ({"terminate_on_dock": "no"}, "terminate_on_dock must be true or false"),
    ({"terminate_on_unsafe_speed": 1}, "terminate_on_unsafe_speed"),
    ({"thrust_gain": 0}, "thrust_gain"),
    ({"thrust_gain": [1, -1, 1]}, "thrust_gain"),
    ({"separation_range": (300, 400)}, r"separation_range .*max_distance \(200\)"),
    ({"separation_range": (0.5, 2)}, r"keep_out_radius \(1\) < low"),
    ({"max_initial_rate": math.inf}, "max_initial_rate"),
    ({"max_initial_rate": 30.0}, "max_rate"),
    ({"obs_noise_std": math.nan}, "obs_noise_std"),
    ({"mass": math.nan}, "mass"),
    ({"mass_factor": 0}, "mass_factor"),
    ({"inclination_deg": math.inf}, "inclination_deg"),
    ({"safe_speed": -1}, "safe_speed"),
    ({"render_size": 100.0}, "render_size"),
    ({"max_thrust": "big"}, "max_thrust"),
])
def test_env_kwargs_are_checked_at_make(kwargs, match):
    with pytest.raises(ValueError, match=match):
        gym.make("SpacecraftDocking-v0", **kwargs)


def test_lerobot_env_config_names_the_bad_field():
    with pytest.raises(ConfigFieldError, match="obs_noise_std"):
        SpacecraftDockingEnvConfig(obs_noise_std=math.nan)
    with pytest.raises(ConfigFieldError, match="terminate_on_dock"):
        SpacecraftDockingEnvConfig(extra_kwargs={"terminate_on_dock": "no"})
    with pytest.raises(ConfigFieldError, match="episode_length"):
        SpacecraftDockingEnvConfig(episode_length=0)


def ilsrd_config(**kwargs):
    return ILSRDConfig(**FEATURES, **kwargs)


@pytest.mark.parametrize("kwargs, match", [
    ({"aggregation_coeff": math.nan}, "aggregation_coeff"),
    ({"aggregation_coeff": -2.0}, "aggregation_coeff"),
    ({"aggregation_coeff": math.inf}, "aggregation_coeff"),
    ({"temporal_aggregation": "no"}, "temporal_aggregation"),
    ({"chunk_size": 2.5}, "chunk_size"),
    ({"dropout": 1.0}, "dropout"),
    ({"optimizer_lr": math.nan}, "optimizer_lr"),
    ({"kl_weight": -1.0}, "kl_weight"),
    ({"action_loss_weights": [0.0] * 6}, "action_loss_weights"),
    ({"tolerances": [0.05, 0.01, 0.0, 0.01]}, "tolerances"),
    ({"target_quaternion": [1.0, 1.0, 0.0, 0.0]}, "target_quaternion"),
    ({"inertia": [26.46, -1.0, 66.15]}, "inertia"),
    ({"action_high": [0.2] * 5 + [math.nan]}, "action_high"),
])
def test_ilsrd_config_fields_are_checked(kwargs, match):
    with pytest.raises(ConfigFieldError, match=match):
        ilsrd_config(**kwargs)


@pytest.mark.parametrize("kwargs, match", [
    ({"optimizer_lr": -1.0}, "optimizer_lr"), ({"dropout": math.nan}, "dropout"),
    ({"hidden_dim": 0}, "hidden_dim"), ({"action_low": [-0.2] * 5}, "action_low"),
])
def test_vanilla_bc_config_fields_are_checked(kwargs, match):
    with pytest.raises(ConfigFieldError, match=match):
        VanillaBCConfig(**FEATURES, **kwargs)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_aggregation_coeff_at_its_bound_still_gives_finite_actions(sign):
    """At |κ| = bound the float32 weights exp(−κ·i) stay finite over whole horizons of
    aggregated steps (past e^88 they overflow and the actions become NaN)."""
    cfg = ilsrd_config(chunk_size=6, chunk_stride=2)
    bound = MAX_AGGREGATION_EXPONENT / (cfg.horizon - 1)
    policy = ILSRDPolicy(ilsrd_config(chunk_size=6, chunk_stride=2, aggregation_coeff=sign * bound),
                         dataset_stats=STATS)
    policy.eval()
    state = {"observation.state": torch.randn(2, 13)}
    actions = torch.stack([policy.select_action(state) for _ in range(2 * cfg.horizon)])
    assert torch.isfinite(actions).all()


def cli(*args, cwd):
    return subprocess.run([str(a) for a in args], cwd=cwd, env=ENV, capture_output=True, text=True, timeout=300)


def test_lerobot_train_shows_the_config_error_not_a_generic_one(tmp_path):
    out = cli(BIN / "lerobot-train", "--policy.type=ilsrd", "--policy.aggregation_coeff=nan",
              f"--dataset.repo_id={REPO}", f"--dataset.root={tmp_path / 'none'}", "--policy.push_to_hub=false",
              "--wandb.enable=false", cwd=tmp_path)
    assert out.returncode != 0 and "aggregation_coeff must be a finite number" in out.stderr + out.stdout


def test_lerobot_eval_shows_the_env_config_error(checkpoint, tmp_path):
    out = cli(BIN / "lerobot-eval", f"--policy.path={checkpoint}", "--env.type=spacecraft_docking",
              "--env.obs_noise_std=nan", "--policy.device=cpu", f"--output_dir={tmp_path / 'eval'}", cwd=tmp_path)
    assert out.returncode != 0 and "obs_noise_std must be" in out.stderr + out.stdout


def test_training_on_a_dataset_without_stats_is_refused(tiny_dataset, tmp_path):
    root = tmp_path / "ds"
    shutil.copytree(tiny_dataset, root)
    (root / "meta" / "stats.json").unlink()
    out = cli(BIN / "lerobot-train", "--policy.type=ilsrd", f"--dataset.repo_id={REPO}", f"--dataset.root={root}",
              "--policy.device=cpu", "--policy.push_to_hub=false", "--wandb.enable=false", "--num_workers=0",
              "--steps=2", "--batch_size=2", f"--output_dir={tmp_path / 'train'}", cwd=tmp_path)
    assert out.returncode != 0 and "no normalisation stats" in out.stderr + out.stdout
    assert not (tmp_path / "train" / "checkpoints").exists()
