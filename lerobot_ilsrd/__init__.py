"""lerobot-ilsrd: imitation-learned 6-DOF spacecraft rendezvous and docking, a LeRobot plugin.

Importing this package only registers: the gymnasium id `SpacecraftDocking-v0` at once
(gymnasium and the pure-NumPy task definition are all it imports), and LeRobot's env type
`spacecraft_docking`, policy types `ilsrd` and `vanilla_bc` and processor step
`ilsrd_clip_action` as soon as LeRobot's registries are loaded (see `_registration`), so
`import lerobot_ilsrd.envs.dynamics` imports neither torch nor LeRobot.
"""

import logging

import gymnasium as gym
from gymnasium.envs.registration import WrapperSpec

from . import _registration
from .envs.task import EPISODE_STEPS, GYM_ID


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

_registration.install()

__all__ = ["GYM_ID"]
