"""An adversary for the safety filter: full thrust towards a straight 2 m/s approach at the chief's centre."""

from __future__ import annotations

import numpy as np


class RamController:
    """Thrust (LVLH, N/kg) saturated on its largest axis along (−2 m/s · r̂ − v): it nulls the
    sideways velocity and closes on the chief's centre, so every episode ends inside the keep-out
    sphere unless something stops it. The torque is a constant (N·m, body)."""

    def __init__(self, max_thrust: float = 0.2, speed: float = 2.0, torque=(1.0, -1.0, 0.5)):
        self.max_thrust, self.speed, self.torque = float(max_thrust), float(speed), np.asarray(torque, dtype=float)

    @classmethod
    def from_env(cls, env) -> "RamController":
        return cls(max_thrust=float(np.min(env.unwrapped.max_thrust)))

    def reset(self) -> None:
        pass

    def act(self, observed_state: np.ndarray) -> np.ndarray:
        p, v = observed_state[:3], observed_state[3:6]
        w = -self.speed * p / np.linalg.norm(p) - v
        return np.r_[self.max_thrust * w / np.abs(w).max(), self.torque]
