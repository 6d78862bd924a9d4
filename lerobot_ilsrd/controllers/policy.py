"""A trained LeRobot policy as a `Controller`, built exactly as `lerobot-eval` builds it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..envs.lerobot_env import SpacecraftDockingEnvConfig


class PolicyController:
    """Loads a checkpoint (`pretrained_model` folder) with `make_policy` and its saved
    pre/post-processors, and maps observed 13-states to clipped 6-actions — one env at a time
    (`act`) or a batch of envs stepped together (`act_batch`, as lerobot-eval's vector envs)."""

    def __init__(self, pretrained_path: str | Path, device: str = "cpu"):
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.envs.utils import preprocess_observation
        from lerobot.policies.factory import make_policy, make_pre_post_processors

        path = str(pretrained_path)
        cfg = PreTrainedConfig.from_pretrained(path)
        cfg.pretrained_path = path
        cfg.device = device
        self.policy = make_policy(cfg, env_cfg=SpacecraftDockingEnvConfig())
        self.policy.eval()
        if hasattr(self.policy, "trace_inference"):  # ilsrd: its network as a TorchScript trace (~40% of a step)
            self.policy.trace_inference()
        self.preprocessor, self.postprocessor = make_pre_post_processors(
            policy_cfg=cfg, pretrained_path=path, preprocessor_overrides={"device_processor": {"device": device}})
        self._to_batch = preprocess_observation

    def reset(self) -> None:
        self.policy.reset()

    @torch.no_grad()
    def act_batch(self, observed_states: np.ndarray) -> np.ndarray:
        obs = self._to_batch({"agent_pos": np.asarray(observed_states, dtype=np.float32)})
        action = self.postprocessor(self.policy.select_action(self.preprocessor(obs)))
        return action.numpy().astype(np.float64)

    def act(self, observed_state: np.ndarray) -> np.ndarray:
        return self.act_batch(np.asarray(observed_state)[None])[0]
