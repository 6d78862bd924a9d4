"""Pre/post-processors of the `vanilla_bc` policy: those of `ilsrd` (the paper: "both approaches
use the same normalization and post-processing techniques")."""

from __future__ import annotations

import torch
from lerobot.processor import PolicyProcessorPipeline

from .configuration_vanilla_bc import VanillaBCConfig
from ..ilsrd.processor_ilsrd import make_ilsrd_pre_post_processors


def make_vanilla_bc_pre_post_processors(
    config: VanillaBCConfig, dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None
) -> tuple[PolicyProcessorPipeline, PolicyProcessorPipeline]:
    """Rename → batch → device → normalise; and unnormalise → clip to action_low/high
    (`ClipActionProcessorStep`) → cpu: `make_ilsrd_pre_post_processors` on this config."""
    return make_ilsrd_pre_post_processors(config, dataset_stats)
