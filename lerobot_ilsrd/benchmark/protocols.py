"""Evaluation protocols: which start states, how many runs, and which disturbances.

* ``paper``: the paper's "5 experiments with 5 same initial states": K fixed start states
  (drawn once from the env's distribution with fixed seeds) × R runs each, 2,500 steps.
  Runs differ only in the env's noise stream, so without noise they repeat exactly.
* ``heldout``: N episodes from the start distribution, by default from the test seeds
  (`dataset_tools.seeds`: disjoint from recording, coverage, DAgger rollouts and the
  validation seeds that choices are made on).
* ``disturbed``: the paper's starts with Gaussian sensor noise on the observed state (Table 3;
  the paper gives no level): by default `SENSOR_NOISE_STD` — 1 cm, 1 mm/s, 5e-4 per quaternion
  component (≈ 0.06°), 5e-4 rad/s, a relative-navigation grade sensor — times ``noise_scale``.
* ``mismatch``: the paper's starts on a plant whose true mass and inertia differ from the
  nominal model the controllers know.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import gymnasium as gym

from ..dataset_tools import seeds
from ..envs.task import GYM_ID, SENSOR_NOISE_STD

PAPER_SEEDS = (20251, 20252, 20253, 20254, 20255)
HELDOUT_SEED = seeds.first("test")  # reported numbers; choices use the validation range
PROTOCOLS = ("paper", "heldout", "disturbed", "mismatch")


@dataclass(frozen=True)
class Episode:
    """One evaluation episode: an id within its protocol and the env reset kwargs."""

    index: int
    seed: int
    initial_state: tuple[float, ...] | None = None

    def reset_kwargs(self) -> dict:
        options = None if self.initial_state is None else {"initial_state": list(self.initial_state)}
        return {"seed": self.seed, "options": options}


@dataclass(frozen=True)
class Protocol:
    name: str
    episodes: tuple[Episode, ...]
    env_kwargs: dict = field(default_factory=dict)

    def make_env(self, episode_steps: int) -> gym.Env:
        return gym.make(GYM_ID, max_episode_steps=episode_steps, **self.env_kwargs)


def with_safety_filter(protocol: Protocol, safety_filter: str) -> Protocol:
    """The protocol flown behind the env's safety filter (`envs.safety`; "none": unchanged, so its
    episodes keep their keys)."""
    if safety_filter == "none":
        return protocol
    return replace(protocol, env_kwargs={**protocol.env_kwargs, "safety_filter": safety_filter})


def with_randomized_plants(protocol: Protocol, randomize: dict | None) -> Protocol:
    """The protocol with each episode's plant drawn from `randomize` (the env's ranges; None or
    empty: unchanged, so its episodes keep their keys)."""
    if not randomize:
        return protocol
    return replace(protocol, env_kwargs={**protocol.env_kwargs, "randomize": randomize})


def paper_starts(count: int = 5) -> list[tuple[float, ...]]:
    """The fixed start states of the paper protocol (from the env's own distribution)."""
    env = gym.make(GYM_ID)
    out = []
    for seed in PAPER_SEEDS[:count]:
        env.reset(seed=seed)
        out.append(tuple(env.unwrapped.state.tolist()))
    return out


def make_protocol(name: str, *, initial_states: int = 5, runs: int = 5, episodes: int = 20,
                  seed: int = HELDOUT_SEED, noise_scale: float = 1.0, mass_factor: float = 1.2,
                  inertia_factor: float = 1.2) -> Protocol:
    if name not in PROTOCOLS:
        raise ValueError(f"unknown protocol {name!r}; choose from {PROTOCOLS}")
    if name == "heldout":
        return Protocol(name, tuple(Episode(i, seed + i) for i in range(episodes)))
    if initial_states > len(PAPER_SEEDS):
        raise ValueError(f"initial_states must be <= {len(PAPER_SEEDS)}, got {initial_states}")
    starts = paper_starts(initial_states)
    eps = tuple(Episode(k * runs + r, PAPER_SEEDS[k] * 100 + r, s) for k, s in enumerate(starts) for r in range(runs))
    kwargs = {"disturbed": {"obs_noise_std": [noise_scale * x for x in SENSOR_NOISE_STD]},
              "mismatch": {"mass_factor": mass_factor, "inertia_factor": inertia_factor}}.get(name, {})
    return Protocol(name, eps, kwargs)
