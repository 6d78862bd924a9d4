"""A decoupled PD docking law: the simple, fast reference controller (`Controller` protocol)."""

from __future__ import annotations

import numpy as np

from ..envs import dynamics as dyn


def aim_point(r: np.ndarray, target: np.ndarray, clearance: float) -> np.ndarray:
    """Where to head from r (m, LVLH): the target, or — while the straight segment r → target
    passes closer to the chief (the origin) than min(clearance, 0.95·|target|) — a detour
    point that pushes the segment's closest point out to 2·clearance. The bound by |target|
    keeps the final approach (which ends |target| from the chief) free of detours."""
    path = target - r
    frac = np.clip(-(r @ path) / max(path @ path, 1e-12), 0.0, 1.0)
    closest = r + frac * path
    dist = np.linalg.norm(closest)
    if dist >= min(clearance, 0.95 * np.linalg.norm(target)) or frac in (0.0, 1.0):
        return target
    if dist < 1e-9:  # heading straight through the chief: any perpendicular will do
        closest = np.cross(path, np.eye(3)[np.argmin(np.abs(path))])
        dist = np.linalg.norm(closest)
    return closest / dist * 2.0 * clearance


class PDController:
    """Decoupled PD docking law on the nominal model: a simple, transparent reference.

    Translation: velocity command v* = −k_r (r − p), capped at ``max_approach_speed`` (m/s),
    towards p = `aim_point` (r̂, or a detour point while the straight segment to r̂ passes
    too close to the chief, ``clearance`` in m);
    thrust = k_v (v* − v) − acc_G(s) (the CW free acceleration is cancelled), clipped.
    Attitude: with q_e = q̂⁻¹ ⊗ q in the hemisphere q_e,w ≥ 0 (q ≡ −q),
    τ = −2 J ω_n² q_e,vec − 2 ζ ω_n J ω + ω × Jω, clipped.
    """

    def __init__(self, params: dyn.PlantParams, target_position, target_quaternion, action_low, action_high,
                 k_r: float = 0.1, k_v: float = 0.5, max_approach_speed: float = 1.0,
                 clearance: float = 3.0, omega_n: float = 0.4, zeta: float = 1.0):
        self.params = params
        self.target_position = np.asarray(target_position, dtype=float)
        self.target_quaternion = tuple(float(v) for v in target_quaternion)
        self.low, self.high = np.asarray(action_low, dtype=float), np.asarray(action_high, dtype=float)
        self.k_r, self.k_v, self.v_max, self.clearance = k_r, k_v, max_approach_speed, clearance
        J = np.asarray(params.inertia)
        self.J = J
        self.kp = 2.0 * omega_n**2 * J
        self.kd = 2.0 * zeta * omega_n * J

    @classmethod
    def from_env(cls, env, **kwargs) -> "PDController":
        e = env.unwrapped
        return cls(e.nominal_params, e.target_position, e.target_quaternion, e.action_low, e.action_high, **kwargs)

    def reset(self) -> None:
        pass

    def act(self, s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=float)
        v_cmd = -self.k_r * (s[:3] - aim_point(s[:3], self.target_position, self.clearance))
        speed = np.linalg.norm(v_cmd)
        if speed > self.v_max:
            v_cmd *= self.v_max / speed
        thrust = self.k_v * (v_cmd - s[3:6]) - np.asarray(dyn.cw_free_acceleration(s, self.params.n))
        qe = np.asarray(dyn.attitude_error(s[6:10], self.target_quaternion))
        w = s[10:13]
        torque = -self.kp @ qe[1:] - self.kd @ w + np.asarray(dyn.gyroscopic_torque(w, self.params.inertia))
        return np.clip(np.concatenate([thrust, torque]), self.low, self.high)
