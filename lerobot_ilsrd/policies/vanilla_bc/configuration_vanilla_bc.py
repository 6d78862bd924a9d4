"""Configuration of the `vanilla_bc` policy: the paper's Vanilla BC baseline (IL-SRD §4), a
5-layer MLP from the state to one action per step, for `SpacecraftDocking-v0`."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig

from ...envs import checks
from ...envs.checks import ConfigFieldError
from ...envs.task import TASK
from ..common import (ACTION_LOSSES, adamw_preset, decay_scheduler_preset, validate_decay, validate_plant_fields,
                      validate_state_action_features)

ACTIVATIONS = ("relu", "gelu")


@PreTrainedConfig.register_subclass("vanilla_bc")
@dataclass
class VanillaBCConfig(PreTrainedConfig):
    """Vanilla BC: "a 5-layer MLP network is used instead of a Transformer ... predicts only a
    single action at each timestep, and thus does not employ the temporal aggregation". It
    shares `ilsrd`'s normalisation, clip to the actuator limits and AdamW preset (`policy_common`),
    at a constant rate.

    Network: n_layers linear layers (13 → hidden_dim → … → 6; the paper's 5), each hidden one
        followed by `activation` ("relu"/"gelu") and, if dropout > 0, dropout.
    Loss: action_loss ("l1"/"mse") on the normalised action of the current step.
    Clip of the de-normalised output: action_low/high (thrust N/kg LVLH, torque N·m body).
    """

    n_obs_steps: int = 1
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {"STATE": NormalizationMode.MEAN_STD, "ACTION": NormalizationMode.MEAN_STD}
    )

    n_layers: int = 5
    hidden_dim: int = 256
    activation: str = "relu"
    dropout: float = 0.0
    action_loss: str = "l1"

    action_low: list[float] = field(default_factory=lambda: list(TASK.action_low))
    action_high: list[float] = field(default_factory=lambda: list(TASK.action_high))

    optimizer_lr: float = 3e-4
    optimizer_weight_decay: float = 5e-5
    optimizer_grad_clip_norm: float = 10.0
    scheduler_decay_lr: float | None = None  # as ilsrd's: a cosine decay to this over each run (DAgger)

    def __post_init__(self):
        super().__post_init__()
        try:
            self._validate()
        except ValueError as e:
            raise ConfigFieldError(f"vanilla_bc config: {e}") from None

    def _validate(self) -> None:
        checks.choice("activation", self.activation, ACTIVATIONS)
        checks.choice("action_loss", self.action_loss, ACTION_LOSSES)
        checks.integer("n_layers", self.n_layers, minimum=2)
        checks.integer("hidden_dim", self.hidden_dim, minimum=1)
        checks.number("dropout", self.dropout, minimum=0.0, maximum=0.99)
        if self.n_obs_steps != 1:
            raise ValueError(f"n_obs_steps must be 1, got {self.n_obs_steps}")
        validate_plant_fields(self)
        checks.positive("optimizer_lr", self.optimizer_lr)
        checks.number("optimizer_weight_decay", self.optimizer_weight_decay, minimum=0)
        checks.positive("optimizer_grad_clip_norm", self.optimizer_grad_clip_norm)
        validate_decay(self)

    def get_optimizer_preset(self):
        return adamw_preset(self)

    def get_scheduler_preset(self):
        return decay_scheduler_preset(self)

    def validate_features(self) -> None:
        validate_state_action_features(self, "vanilla_bc")

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> list[int]:
        """The current step's action only (a chunk of one)."""
        return [0]

    @property
    def reward_delta_indices(self) -> None:
        return None
