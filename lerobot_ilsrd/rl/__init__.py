"""The IL-SRD paper's DRL baselines, trained from scratch on stable-baselines3: SAC with an
optional privileged critic (`sac`) and D4PG (`d4pg`); `algos` is their table, training entry
and loader, `train` their CLI and `wrappers` the env they train on."""

from __future__ import annotations

from .algos import ALGOS, load_controller
from .wrappers import ActorController

__all__ = ["ALGOS", "ActorController", "load_controller"]
