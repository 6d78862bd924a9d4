"""lerobot-ilsrd: imitation-learned 6-DOF spacecraft rendezvous and docking, a LeRobot plugin.

Importing this package registers the gymnasium id `SpacecraftDocking-v0`, LeRobot's env type
`spacecraft_docking` and the policy types `ilsrd` and `vanilla_bc`.
"""

import logging

import gymnasium as gym
from gymnasium.envs.registration import WrapperSpec

from .policies.ilsrd.configuration_ilsrd import ILSRDConfig
from .policies.vanilla_bc.configuration_vanilla_bc import VanillaBCConfig  # registers the policy type `vanilla_bc`
from .envs.lerobot_env import EPISODE_STEPS, GYM_ID, SpacecraftDockingEnvConfig
from .policies.ilsrd.processor_ilsrd import ClipActionProcessorStep  # registers the step for pipeline loading



def _shorten_torchcodec_warning(record: logging.LogRecord) -> bool:
    """LeRobot logs a ~40-line loader traceback when torchcodec finds no FFmpeg libraries and it
    falls back to pyav (harmless for state-only data); keep its one-line conclusion only."""
    if "'torchcodec' is installed but cannot be loaded" in str(record.msg):
        record.msg, record.args = "torchcodec cannot be loaded (no FFmpeg libraries?); using pyav for video", ()
    return True


logging.getLogger("lerobot.utils.import_utils").addFilter(_shorten_torchcodec_warning)

if GYM_ID not in gym.registry:
    gym.register(
        id=GYM_ID,
        entry_point="lerobot_ilsrd.envs.docking_env:SpacecraftDockingEnv",
        max_episode_steps=EPISODE_STEPS,
        additional_wrappers=(
            WrapperSpec("EpisodeEndInfo", "lerobot_ilsrd.envs.docking_env:EpisodeEndInfo", {}),),
    )

__all__ = ["GYM_ID", "ClipActionProcessorStep", "ILSRDConfig", "SpacecraftDockingEnvConfig", "VanillaBCConfig"]
