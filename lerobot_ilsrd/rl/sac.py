"""SAC baseline (stable-baselines3), optionally with the paper's privileged (asymmetric) critic.

The IL-SRD paper's SAC baseline is its authors' earlier "SAC with privileged learning": the
critics see the noise-free state while the actor sees the noisy observation. Here that is
`PrivilegedSACPolicy`, an SB3 `SACPolicy` whose actor and critics read different halves of the
26-vector built by `wrappers.PrivilegedState`. Everything else is SB3's SAC unchanged
(twin critics, automatic entropy tuning, target critics with Polyak averaging). Training,
checkpoints and loading are `algos`' (shared with D4PG).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.sac.policies import SACPolicy

from ..envs import checks
from .config import OffPolicyConfig
from .wrappers import STATE_DIM


@dataclass
class SACConfig(OffPolicyConfig):
    """`OffPolicyConfig` plus SAC's learning rate and network widths."""

    learning_rate: float = 3e-4  # actor, critics and entropy coefficient
    net_arch: tuple[int, ...] = (256, 256)  # hidden widths of the actor and of each critic

    def __post_init__(self) -> None:
        super().__post_init__()
        checks.positive(self._field("learning_rate"), self.learning_rate)
        self._check_widths("net_arch")

    def sb3_kwargs(self) -> dict:
        return {**super().sb3_kwargs(), "learning_rate": self.learning_rate,
                "policy_kwargs": {"net_arch": list(self.net_arch)}}


PRESETS = {  # measured on one shared core: ~55 env steps/s, i.e. ~30 min (cpu) and ~5 h (long)
    "cpu": SACConfig(total_steps=100_000, buffer_size=100_000),
    "long": SACConfig(total_steps=1_000_000, buffer_size=1_000_000, max_episode_steps=2500, checkpoint_every=100_000),
}


class ColumnSlice(BaseFeaturesExtractor):
    """Features = observation columns [start, stop); no parameters."""

    def __init__(self, observation_space: spaces.Box, start: int, stop: int):
        super().__init__(observation_space, features_dim=stop - start)
        self.start, self.stop = start, stop

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return observations[:, self.start:self.stop]


class PrivilegedSACPolicy(SACPolicy):
    """SAC policy for the 26-vector [observation | true state]: the actor reads columns 0-12
    (what a deployed controller sees), the critics and their targets read columns 13-25 (the
    noise-free state, available in simulation only). The extractors have no weights, so
    `share_features_extractor` makes no difference."""

    def make_actor(self, features_extractor=None):
        return super().make_actor(ColumnSlice(self.observation_space, 0, STATE_DIM))

    def make_critic(self, features_extractor=None):
        return super().make_critic(ColumnSlice(self.observation_space, STATE_DIM, 2 * STATE_DIM))
