"""Pre/post-processors of the `ilsrd` policy: LeRobot's defaults plus a clip to the actuator limits."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch
from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.processor import PolicyAction, PolicyProcessorPipeline, ProcessorStepRegistry
from lerobot.processor.factory import make_default_policy_processor_steps, make_policy_processor_pipelines
from lerobot.processor.pipeline import PolicyActionProcessorStep

from .configuration_ilsrd import ILSRDConfig


@dataclass
@ProcessorStepRegistry.register(name="ilsrd_clip_action")
class ClipActionProcessorStep(PolicyActionProcessorStep):
    """Clip de-normalised actions to the actuator limits (thrust N/kg LVLH, torque N·m body)."""

    low: list[float] = field(default_factory=list)
    high: list[float] = field(default_factory=list)

    def __post_init__(self):
        self._bounds: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}  # per (dtype, device), built once

    def action(self, action: PolicyAction) -> PolicyAction:
        key = (action.dtype, action.device)
        if key not in self._bounds:
            self._bounds[key] = tuple(torch.as_tensor(b, dtype=action.dtype, device=action.device)
                                      for b in (self.low, self.high))
        return torch.clamp(action, *self._bounds[key])

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features

    def get_config(self) -> dict[str, Any]:
        return {"low": list(self.low), "high": list(self.high)}


def make_ilsrd_pre_post_processors(
    config: ILSRDConfig, dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None
) -> tuple[PolicyProcessorPipeline, PolicyProcessorPipeline]:
    """Rename → batch → device → normalise; and unnormalise → clip to limits → cpu."""
    s = make_default_policy_processor_steps(config, dataset_stats)
    clip = ClipActionProcessorStep(low=list(config.action_low), high=list(config.action_high))
    return make_policy_processor_pipelines(
        input_steps=[s.rename_observations, s.add_batch_dim, s.to_device, s.normalize],
        output_steps=[s.unnormalize, clip, s.to_cpu],
    )
