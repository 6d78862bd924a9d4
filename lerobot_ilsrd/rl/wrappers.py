"""`SpacecraftDocking-v0` as the flat, scaled task the DRL baselines train on, and its inverse.

Training chain (inner to outer), gymnasium's own wrappers except `PrivilegedState`::

    gym.make(SpacecraftDocking-v0)      Dict obs, physical action, reward −(‖r−r̂‖+‖v‖+α²+‖ω‖)
    → RecordEpisodeStatistics            info["episode"]: return in the paper's (unscaled) units
    → FlattenObservation                 Box(13)
    → TransformObservation(OBS_SCALE)    r in units of 100 m; v, q, ω unchanged
    → PrivilegedState (asymmetric only)  Box(26): noisy observation ++ scaled true state
    → RescaleAction(−1, 1)               a ∈ [−1, 1]⁶ ↦ [low, high] (thrust N/kg, torque N·m)
    → TransformReward(REWARD_SCALE)      about −1 per step at 100 m

`ActorController` undoes the chain for the benchmark: raw 13-state in, physical action out.
"""

from __future__ import annotations

import csv
from collections import deque
from pathlib import Path
from typing import Callable

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.wrappers import (FlattenObservation, RecordEpisodeStatistics, RescaleAction,
                                TransformObservation, TransformReward)

from ..envs.dynamics import STATE_DIM
from ..envs.task import GYM_ID
OBS_SCALE = np.array([0.01] * 3 + [1.0] * 10, dtype=np.float32)
"""Per-component observation scale: positions ×0.01 (≈ 1 at the start), the rest ×1."""
REWARD_SCALE = 0.01
"""Reward multiplier: the per-step reward ≈ −100 at 100 m becomes ≈ −1 (returns ≈ −1/(1−γ) there)."""


def scale_observation(state: np.ndarray) -> np.ndarray:
    """A 13-state (physical units) as the float32 network input."""
    return np.asarray(state, dtype=np.float32) * OBS_SCALE


def scale_reward(reward: float) -> float:
    return REWARD_SCALE * reward


class PrivilegedState(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """Appends the scaled noise-free state (`env.unwrapped.state`) to the scaled observation:
    Box(26) = [observation (13) | true state (13)]. For asymmetric actor-critic only: the actor
    must read the first half, the critic may read the second."""

    def __init__(self, env: gym.Env):
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.ObservationWrapper.__init__(self, env)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(2 * STATE_DIM,), dtype=np.float32)

    def observation(self, observation: np.ndarray) -> np.ndarray:
        return np.concatenate([observation, scale_observation(self.env.unwrapped.state)])


def make_env(obs_noise_std: float | list[float] = 0.0, privileged: bool = False, max_episode_steps: int | None = None,
             **env_kwargs) -> gym.Env:
    """The training env (see the module docstring); `env_kwargs` go to `gym.make`."""
    if max_episode_steps is not None:
        env_kwargs["max_episode_steps"] = max_episode_steps
    env = RecordEpisodeStatistics(gym.make(GYM_ID, obs_noise_std=obs_noise_std, **env_kwargs))
    env = FlattenObservation(env)
    env = TransformObservation(env, scale_observation, env.observation_space)
    if privileged:
        env = PrivilegedState(env)
    env = RescaleAction(env, np.float32(-1.0), np.float32(1.0))
    return TransformReward(env, scale_reward)


def action_limits(env: gym.Env) -> tuple[list[float], list[float]]:
    """The physical action bounds (thrust N/kg ×3, torque N·m ×3) of the unwrapped env."""
    base = env.unwrapped
    return base.action_low.tolist(), base.action_high.tolist()


class ActorController:
    """A trained actor as a benchmark `Controller`: observed 13-state (physical units) → scaled
    input (zero-padded to 26 for an asymmetric agent, whose actor ignores that half) → actor's
    action in [−1, 1] → physical action, the inverse of `RescaleAction`."""

    def __init__(self, actor: Callable[[np.ndarray], np.ndarray], action_low, action_high, privileged: bool):
        self._actor = actor
        self._low = np.asarray(action_low, dtype=np.float64)
        self._high = np.asarray(action_high, dtype=np.float64)
        self._pad = np.zeros(STATE_DIM if privileged else 0, dtype=np.float32)

    def reset(self) -> None:
        """Stateless: nothing to reset."""

    def act(self, observed_state: np.ndarray) -> np.ndarray:
        obs = np.concatenate([scale_observation(observed_state), self._pad])
        a = np.clip(np.asarray(self._actor(obs), dtype=np.float64), -1.0, 1.0)
        return self._low + (a + 1.0) * 0.5 * (self._high - self._low)


class EpisodeLog:
    """Finished training episodes: appended to a CSV (env step, return in the paper's units,
    length in steps, final status) and summarised over the last `window` for a progress bar."""

    FIELDS = ("step", "return", "length", "status")

    def __init__(self, path: Path, window: int = 20):
        new = not path.exists()
        self._file = open(path, "a", newline="")
        self._csv = csv.writer(self._file)
        if new:
            self._csv.writerow(self.FIELDS)
        self._recent: deque[tuple[float, int, str]] = deque(maxlen=window)

    def add(self, step: int, episode_return: float, length: int, status: str) -> None:
        self._csv.writerow((step, f"{episode_return:.6g}", length, status))
        self._file.flush()
        self._recent.append((episode_return, length, status))

    def summary(self) -> dict[str, str]:
        """Mean return and length, and the share docked at the end, over recent episodes."""
        if not self._recent:
            return {}
        ret, length, status = zip(*self._recent)
        return {"ret": f"{np.mean(ret):.4g}", "len": f"{np.mean(length):.0f}",
                "docked": f"{np.mean([s == 'docked' for s in status]):.0%}"}

    def close(self) -> None:
        self._file.close()
