"""D4PG baseline (Barth-Maron et al. 2018) as a stable-baselines3 algorithm.

`D4PG` is SB3's `TD3` with policy_delay 1, no target policy smoothing and, in place of the twin
Q-critics, one categorical critic (`CategoricalCritic`):

* deterministic actor a = tanh(μ(o)) in the rescaled action box [−1, 1]⁶ (TD3's actor);
* Z(o, a): softmax over `num_atoms` atoms on the fixed support [v_min, v_max], trained by
  cross-entropy to the C51 projection (`categorical_projection`) of the n-step target
  R⁽ⁿ⁾ + γᵏ Z'(o', μ'(o')) from SB3's `NStepReplayBuffer`;
* actor loss −E[Z(o, μ(o))]; target networks by SB3's Polyak update;
* several actors: `num_envs` envs in one SB3 `DummyVecEnv`, each adding Gaussian exploration
  noise (`NormalActionNoise`), feeding one uniform replay buffer (no prioritisation).

Returns are in `wrappers.REWARD_SCALE` units: the per-step reward is ≈ −1 at 100 m and at
most ≈ −2.4 before the env declares divergence (200 m, 9 m/s, 20 rad/s), so with γ = 0.99 a
state's return lies in about [−240, 0]; the default support [−250, 0] covers it. A terminated
episode (crash, divergence) bootstraps zero; a truncated one bootstraps from its last
observation after k ≤ n steps, with γᵏ. Training, checkpoints and loading are `algos'`
(shared with SAC).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch as th
from stable_baselines3 import TD3
from stable_baselines3.common.buffers import NStepReplayBuffer
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.policies import BaseModel, BasePolicy
from stable_baselines3.common.preprocessing import get_action_dim
from stable_baselines3.common.torch_layers import create_mlp
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.utils import polyak_update, update_learning_rate
from stable_baselines3.td3.policies import TD3Policy
from torch import nn

from ..envs import checks
from ..envs.dynamics import ACTION_DIM
from .config import OffPolicyConfig


@dataclass
class D4PGConfig(OffPolicyConfig):
    """`OffPolicyConfig` plus D4PG's own settings; four actors by default."""

    num_envs: int = 4
    n_step: int = 5  # return horizon of the critic's target (env steps)
    v_min: float = -250.0  # support of the return distribution, REWARD_SCALE units
    v_max: float = 0.0
    num_atoms: int = 101
    hidden: tuple[int, ...] = (256, 256)  # hidden widths of the actor and of the critic
    actor_lr: float = 1e-4
    critic_lr: float = 3e-4
    exploration_std: float = 0.2  # Gaussian noise std in the rescaled action units ([−1, 1])

    def __post_init__(self) -> None:
        super().__post_init__()
        checks.integer(self._field("n_step"), self.n_step, minimum=1)
        checks.integer(self._field("num_atoms"), self.num_atoms, minimum=2)
        checks.number(self._field("v_min"), self.v_min)
        checks.number(self._field("v_max"), self.v_max, minimum=self.v_min, strict=True)
        for name in ("actor_lr", "critic_lr"):
            checks.positive(self._field(name), getattr(self, name))
        checks.number(self._field("exploration_std"), self.exploration_std, minimum=0.0)
        self._check_widths("hidden")

    def sb3_kwargs(self) -> dict:
        noise = None if self.exploration_std == 0 else NormalActionNoise(
            np.zeros(ACTION_DIM), np.full(ACTION_DIM, self.exploration_std))
        # SB3's `n_steps=` argument builds the same buffer, but then every load warns that it is ignored.
        return {**super().sb3_kwargs(), "learning_rate": self.critic_lr, "actor_learning_rate": self.actor_lr,
                "replay_buffer_class": NStepReplayBuffer,
                "replay_buffer_kwargs": {"n_steps": self.n_step, "gamma": self.gamma}, "action_noise": noise,
                "policy_kwargs": {"net_arch": list(self.hidden), "num_atoms": self.num_atoms, "v_min": self.v_min,
                                  "v_max": self.v_max}}


PRESETS = {  # the former hand-written trainer ran ~170 env steps/s on one shared core, i.e. ~20 min (cpu)
    # and ~3.5 h (long); not yet timed on SB3
    "cpu": D4PGConfig(total_steps=200_000, buffer_size=200_000, gradient_steps=2),
    "long": D4PGConfig(total_steps=2_000_000, num_envs=8, buffer_size=1_000_000, gradient_steps=4,
                       max_episode_steps=2500, checkpoint_every=100_000),
}


def categorical_projection(probs: th.Tensor, rewards: th.Tensor, discounts: th.Tensor,
                           support: th.Tensor) -> th.Tensor:
    """Project the distribution of r + d·Z, Z having `probs` (B, N) on `support` (N,) evenly
    spaced, back onto `support` (C51): each shifted atom r + d·z_j, clipped to [z_0, z_{N−1}],
    splits its mass between its two neighbouring atoms in proportion to closeness. `rewards`
    and `discounts` are (B,); d = 0 (terminal) puts all mass at r."""
    n = support.numel()
    v_min, v_max = support[0], support[-1]
    dz = (v_max - v_min) / (n - 1)
    tz = (rewards.unsqueeze(1) + discounts.unsqueeze(1) * support.unsqueeze(0)).clamp(v_min, v_max)
    b = ((tz - v_min) / dz).clamp(0, n - 1)
    lower = b.floor()
    upper_weight = b - lower  # 0 when b falls on an atom: all mass stays there
    lower = lower.long()
    upper = (lower + 1).clamp(max=n - 1)
    out = th.zeros_like(probs)
    out.scatter_add_(1, lower, probs * (1 - upper_weight))
    out.scatter_add_(1, upper, probs * upper_weight)
    return out


class CategoricalCritic(BaseModel):
    """(observation, action) → logits (B, num_atoms) of the return distribution on `support`:
    `num_atoms` evenly spaced returns from v_min to v_max (REWARD_SCALE units)."""

    def __init__(self, observation_space, action_space, net_arch: list[int], features_extractor: nn.Module,
                 features_dim: int, num_atoms: int, v_min: float, v_max: float,
                 activation_fn: type[nn.Module] = nn.ReLU, normalize_images: bool = True):
        super().__init__(observation_space, action_space, features_extractor=features_extractor,
                         normalize_images=normalize_images)
        self.q_net = nn.Sequential(*create_mlp(features_dim + get_action_dim(action_space), num_atoms, net_arch,
                                               activation_fn))
        self.register_buffer("support", th.linspace(v_min, v_max, num_atoms), persistent=False)

    def forward(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        features = self.extract_features(obs, self.features_extractor)
        return self.q_net(th.cat([features, actions], dim=1))


class D4PGPolicy(TD3Policy):
    """`TD3Policy` (actor tanh(μ(o)) and its target) with one `CategoricalCritic` and its target
    in place of the twin Q-critics; `net_arch` sizes both."""

    critic: CategoricalCritic
    critic_target: CategoricalCritic

    def __init__(self, observation_space, action_space, lr_schedule, num_atoms: int = 101, v_min: float = -250.0,
                 v_max: float = 0.0, **kwargs):
        self.num_atoms, self.v_min, self.v_max = num_atoms, v_min, v_max  # before super(): its _build makes the critic
        super().__init__(observation_space, action_space, lr_schedule, n_critics=1, **kwargs)

    def make_critic(self, features_extractor=None) -> CategoricalCritic:
        kwargs = self._update_features_extractor(self.critic_kwargs, features_extractor)
        del kwargs["n_critics"], kwargs["share_features_extractor"]
        return CategoricalCritic(**kwargs, num_atoms=self.num_atoms, v_min=self.v_min, v_max=self.v_max).to(self.device)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        del data["n_critics"]
        return {**data, "num_atoms": self.num_atoms, "v_min": self.v_min, "v_max": self.v_max}


class D4PG(TD3):
    """D4PG on SB3's off-policy machinery (see the module docstring). `learning_rate` is the
    critic's (a float or an SB3 schedule), `actor_learning_rate` the actor's (constant); pass
    `replay_buffer_class=NStepReplayBuffer` with `replay_buffer_kwargs={"n_steps": n, "gamma": γ}`
    for the n-step return and `action_noise` for exploration. `train` logs
    `train/critic_loss` (cross-entropy, nats) and `train/actor_loss` (−E[Z], REWARD_SCALE units)."""

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": D4PGPolicy}
    policy: D4PGPolicy
    critic: CategoricalCritic
    critic_target: CategoricalCritic

    def __init__(self, policy, env, learning_rate=3e-4, actor_learning_rate: float = 1e-4, **kwargs):
        super().__init__(policy, env, learning_rate, policy_delay=1, target_policy_noise=0.0, target_noise_clip=0.0,
                         **kwargs)
        self.actor_learning_rate = actor_learning_rate

    def target_distribution(self, data: ReplayBufferSamples) -> th.Tensor:
        """The critic's target (B, num_atoms): the projection of R + d·Z'(o', μ'(o')), R the
        sample's (n-step) discounted reward, d its bootstrap discount (γᵏ for k ≤ n steps to o';
        γ from a 1-step buffer), 0 after a termination."""
        discounts = data.discounts if data.discounts is not None else th.full_like(data.rewards, self.gamma)
        with th.no_grad():
            next_logits = self.critic_target(data.next_observations, self.actor_target(data.next_observations))
            return categorical_projection(th.softmax(next_logits, -1), data.rewards.squeeze(1),
                                          (discounts * (1 - data.dones)).squeeze(1), self.critic.support)

    def train(self, gradient_steps: int, batch_size: int = 256) -> None:
        """`gradient_steps` × (critic step, actor step, Polyak update of both targets)."""
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.critic.optimizer)
        update_learning_rate(self.actor.optimizer, self.actor_learning_rate)
        critic_losses, actor_losses = [], []
        for _ in range(gradient_steps):
            self._n_updates += 1
            data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)
            target = self.target_distribution(data)
            logits = self.critic(data.observations, data.actions)
            critic_loss = -(target * th.log_softmax(logits, -1)).sum(-1).mean()
            self.critic.optimizer.zero_grad()
            critic_loss.backward()
            self.critic.optimizer.step()

            probs = th.softmax(self.critic(data.observations, self.actor(data.observations)), -1)
            actor_loss = -(probs @ self.critic.support).mean()
            self.actor.optimizer.zero_grad()  # the critic's gradients from this loss are zeroed before its next step
            actor_loss.backward()
            self.actor.optimizer.step()

            polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
            polyak_update(self.actor.parameters(), self.actor_target.parameters(), self.tau)
            critic_losses.append(critic_loss.item())
            actor_losses.append(actor_loss.item())
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/critic_loss", np.mean(critic_losses))
        self.logger.record("train/actor_loss", np.mean(actor_losses))
