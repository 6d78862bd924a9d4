"""What the project's LeRobot policies (`ilsrd`, `vanilla_bc`) share: the state → action
feature contract of `SpacecraftDocking-v0`, the normalisation-stats check, the actuator-limit
fields, the AdamW preset and the optional cosine decay of the learning rate."""

from __future__ import annotations

from lerobot.configs import FeatureType, PreTrainedConfig
from lerobot.optim import AdamWConfig
from lerobot.optim.schedulers import CosineDecayWithWarmupSchedulerConfig
from lerobot.utils.constants import ACTION, OBS_STATE

from ..envs import checks
from ..envs.dynamics import ACTION_DIM, STATE_DIM

ACTION_LOSSES = ("l1", "mse")
RUN_LENGTH_DECAY = 10**9  # "decay over the whole run": LeRobot scales a longer decay down to --steps


def validate_state_action_features(config: PreTrainedConfig, policy: str) -> None:
    """Raise a ValueError naming the feature unless the config maps `observation.state` (13)
    to `action` (6), as recorded by `ilsrd-record` and served by `spacecraft_docking`."""
    state = config.input_features.get(OBS_STATE) if config.input_features else None
    if state is None or state.type is not FeatureType.STATE or tuple(state.shape) != (STATE_DIM,):
        raise ValueError(f"{policy} needs input feature '{OBS_STATE}' of type STATE and shape ({STATE_DIM},), "
                         f"got input_features={config.input_features}")
    action = config.output_features.get(ACTION) if config.output_features else None
    if action is None or tuple(action.shape) != (ACTION_DIM,):
        raise ValueError(f"{policy} needs output feature '{ACTION}' of shape ({ACTION_DIM},), "
                         f"got output_features={config.output_features}")


def require_dataset_stats(dataset_stats: dict | None, policy: str) -> dict:
    """The training dataset's stats, or a ValueError if they lack the mean/std of
    `observation.state` or `action` (a dataset without meta/stats.json would train unnormalised)."""
    missing = [f"{key}.{stat}" for key in (OBS_STATE, ACTION) for stat in ("mean", "std")
               if stat not in ((dataset_stats or {}).get(key) or {})]
    if missing:
        raise ValueError(f"{policy}: the training dataset has no normalisation stats ({', '.join(missing)} missing; "
                         "is meta/stats.json there?): refusing to train unnormalised. Re-record the dataset or "
                         "recompute its stats (lerobot.datasets.compute_stats).")
    return dataset_stats


def validate_plant_fields(config: PreTrainedConfig) -> None:
    """`action_low`/`action_high`: 6 finite numbers each, low < high (thrust N/kg, torque N·m)."""
    low = checks.numbers("action_low", config.action_low, ACTION_DIM)
    high = checks.numbers("action_high", config.action_high, ACTION_DIM)
    if not (low < high).all():
        raise ValueError(f"action_low must be < action_high, got {config.action_low} and {config.action_high}")


def adamw_preset(config: PreTrainedConfig) -> AdamWConfig:
    """AdamW from the config's optimizer_lr, optimizer_weight_decay and optimizer_grad_clip_norm."""
    return AdamWConfig(lr=config.optimizer_lr, weight_decay=config.optimizer_weight_decay,
                       grad_clip_norm=config.optimizer_grad_clip_norm)


def decay_scheduler_preset(config: PreTrainedConfig) -> CosineDecayWithWarmupSchedulerConfig | None:
    """`scheduler_decay_lr`: None keeps the rate constant; a number decays it along a cosine from
    optimizer_lr to that value over each lerobot-train run's --steps (each DAgger fine-tune is a
    run of its own)."""
    if config.scheduler_decay_lr is None:
        return None
    # LeRobot shortens a decay longer than the run to the run's --steps (and the warm-up with it).
    return CosineDecayWithWarmupSchedulerConfig(num_warmup_steps=0, num_decay_steps=RUN_LENGTH_DECAY,
                                                peak_lr=config.optimizer_lr, decay_lr=config.scheduler_decay_lr)


def validate_decay(config: PreTrainedConfig) -> None:
    if config.scheduler_decay_lr is not None:
        checks.number("scheduler_decay_lr", config.scheduler_decay_lr, minimum=0, maximum=config.optimizer_lr)
