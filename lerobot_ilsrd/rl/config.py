"""Training settings shared by the off-policy baselines (SAC, D4PG), checked field by field."""

from __future__ import annotations

from dataclasses import dataclass

from ..envs import checks


@dataclass
class OffPolicyConfig:
    """Steps count env transitions over all `num_envs` envs (one stable-baselines3 `DummyVecEnv`);
    every vector step (one transition per env) is followed by `gradient_steps` updates on
    `batch_size` samples. Returns and rewards are in `wrappers.REWARD_SCALE` units."""

    total_steps: int
    num_envs: int = 1
    learning_starts: int = 5_000  # env steps of uniform random actions before the first update
    buffer_size: int = 300_000  # transitions, over all envs
    batch_size: int = 256
    gamma: float = 0.99
    tau: float = 0.005  # Polyak coefficient of the target networks
    gradient_steps: int = 1
    max_episode_steps: int = 1000  # training horizon (the env's own is 2,500); truncation bootstraps
    checkpoint_every: int = 25_000  # env steps

    def __post_init__(self) -> None:
        for name in ("total_steps", "num_envs", "buffer_size", "batch_size", "gradient_steps", "max_episode_steps",
                     "checkpoint_every"):
            checks.integer(self._field(name), getattr(self, name), minimum=1)
        checks.integer(self._field("learning_starts"), self.learning_starts, minimum=0)
        for name in ("gamma", "tau"):
            checks.number(self._field(name), getattr(self, name), minimum=0.0, maximum=1.0, strict=True)

    def _field(self, name: str) -> str:
        return f"{type(self).__name__}.{name}"

    def _check_widths(self, name: str) -> None:
        widths = getattr(self, name)
        if not isinstance(widths, (tuple, list)) or not widths:
            raise ValueError(f"{self._field(name)} must be a non-empty tuple of layer widths, got {widths!r}")
        for width in widths:
            checks.integer(f"{self._field(name)} (each width)", width, minimum=1)

    def sb3_kwargs(self) -> dict:
        """Keyword arguments of the stable-baselines3 algorithm (all but policy, env, seed, device)."""
        return {"buffer_size": self.buffer_size, "learning_starts": self.learning_starts,
                "batch_size": self.batch_size, "tau": self.tau, "gamma": self.gamma, "train_freq": 1,
                "gradient_steps": self.gradient_steps}
