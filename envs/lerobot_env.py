"""LeRobot `EnvConfig` for `SpacecraftDocking-v0`: `lerobot-eval --env.type=spacecraft_docking`."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_STATE

from .checks import ConfigFieldError
from .task import EPISODE_STEPS, GYM_ID


@EnvConfig.register_subclass("spacecraft_docking")
@dataclass
class SpacecraftDockingEnvConfig(EnvConfig):
    """State-only docking env: `agent_pos` (13) → `observation.state`, `action` (6).

    The fields mirror the env's most used `gym.make` kwargs; `extra_kwargs` passes any other.
    """

    task: str | None = GYM_ID
    fps: int = 10
    episode_length: int = EPISODE_STEPS
    render_mode: str | None = "rgb_array"
    # lerobot-eval keeps every frame of the episodes it films in memory: at 2,500 steps a
    # 384² frame costs 1.1 GB per episode, a 128² one 0.12 GB.
    visualization_size: int = 128
    obs_noise_std: float = 0.0
    mass_factor: float = 1.0
    inertia_factor: float = 1.0
    # Per-episode plant and sensor randomisation (the env's `randomize`, see `randomization`): a
    # preset name, `--env.randomize=wide`, or ranges, `--env.randomize='{mass_factor: [0.8, 1.2],
    # thrust_gain: [0.7, 1.0], thrust_misalignment_deg: [0, 10], noise_scale: [0, 3]}'`.
    randomize: dict | str | None = None
    terminate_on_dock: bool = False
    # lerobot-eval counts an episode a success if `is_success` was true at any step; true here
    # makes it the final state's (see the env's `success_at_end`).
    success_at_end: bool = False
    # Run-time assurance between the policy and the thrusters (`safety`): "none" or "asif". On the
    # env side, so it guards every policy type with the same code and needs no change to a
    # checkpoint's processors, and it sees the observation the policy was given.
    safety_filter: str = "none"
    extra_kwargs: dict = field(default_factory=dict)
    features: dict[str, PolicyFeature] = field(
        default_factory=lambda: {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(6,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(13,)),
        }
    )
    features_map: dict[str, str] = field(default_factory=lambda: {ACTION: ACTION, "agent_pos": OBS_STATE})

    def __post_init__(self):
        from .docking_env import SpacecraftDockingEnv

        if not (isinstance(self.episode_length, int) and self.episode_length >= 1):
            raise ConfigFieldError(f"env.episode_length must be an integer >= 1, got {self.episode_length!r}")
        kwargs = {k: v for k, v in self.gym_kwargs.items() if k != "max_episode_steps"}
        try:  # the env's own checks, before lerobot-eval builds its vector envs
            SpacecraftDockingEnv(**kwargs).close()
        except (TypeError, ValueError) as e:
            raise ConfigFieldError(f"env (spacecraft_docking): {e}") from None

    @property
    def package_name(self) -> str:
        return "lerobot_ilsrd"

    @property
    def gym_id(self) -> str:
        return self.task

    @property
    def gym_kwargs(self) -> dict:
        return {
            "max_episode_steps": self.episode_length,
            "render_mode": self.render_mode,
            "render_size": self.visualization_size,
            "obs_noise_std": self.obs_noise_std,
            "mass_factor": self.mass_factor,
            "inertia_factor": self.inertia_factor,
            "randomize": self.randomize,
            "terminate_on_dock": self.terminate_on_dock,
            "success_at_end": self.success_at_end,
            "safety_filter": self.safety_filter,
            **self.extra_kwargs,
        }
