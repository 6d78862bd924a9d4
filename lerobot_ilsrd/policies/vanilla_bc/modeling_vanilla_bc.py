"""The `vanilla_bc` policy: a 5-layer MLP from the normalised state to the normalised action of
the current step (the paper's Vanilla BC baseline), no chunking and no temporal aggregation."""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_STATE
from torch import Tensor, nn

from ..common import require_dataset_stats
from .configuration_vanilla_bc import VanillaBCConfig
from ...envs.dynamics import ACTION_DIM, STATE_DIM


class VanillaBCPolicy(PreTrainedPolicy):
    """Vanilla BC for LeRobot: `lerobot-train --policy.type=vanilla_bc`, `lerobot-eval --policy.path=...`.

    Inputs and outputs are normalised; the processors (`processor_vanilla_bc`) normalise the
    state and de-normalise and clip the action, exactly as for `ilsrd`.
    """

    config_class = VanillaBCConfig
    name = "vanilla_bc"

    def __init__(self, config: VanillaBCConfig, **kwargs):
        """`dataset_stats`, when passed (lerobot-train passes the training dataset's), must hold the
        state and action mean/std: the processors normalise with them."""
        super().__init__(config)
        config.validate_features()
        if "dataset_stats" in kwargs:
            require_dataset_stats(kwargs["dataset_stats"], "vanilla_bc")
        self.config = config
        activation = {"relu": nn.ReLU, "gelu": nn.GELU}[config.activation]
        dims = [STATE_DIM] + [config.hidden_dim] * (config.n_layers - 1) + [ACTION_DIM]
        layers: list[nn.Module] = []
        for d_in, d_out in zip(dims[:-2], dims[1:-1]):
            layers += [nn.Linear(d_in, d_out), activation()]
            if config.dropout > 0:
                layers.append(nn.Dropout(config.dropout))
        self.mlp = nn.Sequential(*layers, nn.Linear(dims[-2], dims[-1]))

    def get_optim_params(self) -> dict:
        return self.parameters()

    def reset(self):
        """Nothing to clear: every action is predicted from the current state alone."""

    def dense_chunk(self, state: Tensor) -> Tensor:
        """Normalised action of the current step as a chunk of one (B, 1, 6) from the normalised
        state (B, 13): what `ilsrd-export` exports."""
        return self.mlp(state).unsqueeze(1)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """`dense_chunk` of the batch's normalised state, (B, 1, 6)."""
        if self.training:  # eval() walks every module: a fifth of a batched step's cost
            self.eval()
        return self.dense_chunk(batch[OBS_STATE])

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """Normalised action (B, 6), de-normalised and clipped by the post-processor."""
        return self.predict_action_chunk(batch)[:, 0]

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        """Loss on the normalised action: state (B, 13), action (B, 1, 6) (offset 0, never padded).

        Returns the mean loss (reduction "mean") or the per-sample loss (B,) ("none"), and a log dict.
        """
        elementwise = F.l1_loss if self.config.action_loss == "l1" else F.mse_loss
        pred = self.mlp(batch[OBS_STATE])
        per_sample = elementwise(pred, batch[ACTION][:, 0], reduction="none").mean(-1)
        loss = per_sample.mean()
        info = {f"{self.config.action_loss}_loss": loss.item()}
        return (per_sample if reduction == "none" else loss), info
