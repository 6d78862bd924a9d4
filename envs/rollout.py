"""The closed-loop episode loop shared by the recorder, DAgger, the benchmark and the tests."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import gymnasium as gym
import numpy as np


class Controller(Protocol):
    """Anything that maps an observed 13-state to a 6-action (LVLH thrust N/kg, body torque N·m)."""

    def reset(self) -> None: ...

    def act(self, observed_state: np.ndarray) -> np.ndarray: ...


class BatchController(Protocol):
    """A controller that steps several envs at once (one row per env, its own history each)."""

    def reset(self) -> None: ...

    def act_batch(self, observed_states: np.ndarray) -> np.ndarray: ...


@dataclass
class Trajectory:
    """One episode: true states (T+1, 13), observed states (T+1, 13), applied actions (T, 6)."""

    states: np.ndarray
    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    status: str
    docked_step: int | None
    filter_interventions: int = 0  # steps whose thrust the env's safety filter edited
    filter_backups: int = 0  # of those, steps its backup flew


def _docked_step(info: dict) -> int | None:
    """The env's first docked step (its info holds −1 until then)."""
    return None if info["docked_step"] < 0 else int(info["docked_step"])


class StepHook(Protocol):
    """Called after each step of env `i`: the observation the action was chosen from, the
    controller's action, and what `env.step` returned."""

    def __call__(self, i: int, observation: np.ndarray, action: np.ndarray, reward: float, terminated: bool,
                 truncated: bool, info: dict) -> None: ...


class _OneEnv:
    """A `Controller` as a `BatchController` over a batch of one env."""

    def __init__(self, controller: Controller):
        self.controller = controller

    def reset(self) -> None:
        self.controller.reset()

    def act_batch(self, observed_states: np.ndarray) -> np.ndarray:
        return np.asarray(self.controller.act(observed_states[0].copy()))[None]  # a row it may keep


def rollout(env: gym.Env, controller: Controller, seed: int | None = None, options: dict | None = None,
            max_steps: int | None = None, on_step: StepHook | None = None) -> Trajectory:
    """Run `controller` in `env` from `reset(seed, options)` until the episode ends (the batch
    loop below with one env)."""
    return rollout_batch([env], _OneEnv(controller), [{"seed": seed, "options": options}], max_steps, on_step)[0]


def rollout_batch(envs: list[gym.Env], controller: BatchController, starts: list[dict],
                  max_steps: int | None = None, on_step: StepHook | None = None) -> list[Trajectory]:
    """Run one episode in each env together; `starts[i]` holds `reset` kwargs (seed, options);
    `on_step` sees every step of every env (the recorder writes its frames there). The one
    closed-loop episode loop of the recorder, DAgger and the benchmark.

    An env whose episode ended is no longer stepped; its row keeps its last observation so
    the batch keeps its shape (its actions are discarded)."""
    first = [env.reset(**start) for env, start in zip(envs, starts)]
    controller.reset()
    obs = np.stack([o["agent_pos"] for o, _ in first])
    logs = [([env.unwrapped.state], [o["agent_pos"]], [], [], info) for env, (o, info) in zip(envs, first)]
    live = np.ones(len(envs), dtype=bool)
    horizon = max_steps if max_steps is not None else (envs[0].spec.max_episode_steps if envs[0].spec else None)
    t = 0
    while live.any() and (horizon is None or t < horizon):
        actions = controller.act_batch(obs)
        for i in np.flatnonzero(live):
            o, reward, terminated, truncated, info = envs[i].step(actions[i])
            if on_step is not None:
                on_step(i, obs[i].copy(), actions[i], reward, terminated, truncated, info)
            states, observations, applied, rewards, _ = logs[i]
            states.append(envs[i].unwrapped.state)
            observations.append(o["agent_pos"])
            applied.append(info["applied_action"])
            rewards.append(reward)
            logs[i] = (states, observations, applied, rewards, info)
            obs[i] = o["agent_pos"]
            live[i] = not (terminated or truncated)
        t += 1
    return [Trajectory(np.asarray(s), np.asarray(o), np.asarray(a).reshape(-1, 6), np.asarray(r),
                       info["status"], _docked_step(info), info.get("filter_interventions", 0),
                       info.get("filter_backups", 0)) for s, o, a, r, info in logs]
