"""The paper's PID baseline: a dual-loop, independent PID docking law (`Controller` protocol)."""

from __future__ import annotations

import math

import numpy as np

from ..dataset_tools.pd import aim_point
from ..envs import dynamics as dyn


class SecondOrderLowPass:
    """Critically damped discrete second-order low-pass filter, H(s) = ω_c² / (s + ω_c)².

    Two cascaded matched-pole first-order sections y ← y + (1 − e^(−ω_c·dt))·(x − y): unit DC
    gain, no overshoot, and the current sample enters the output without delay. `cutoff` ω_c
    (rad/s), `dt` (s); x of any fixed shape. The first sample after `reset` initialises both
    sections (no start-up transient).
    """

    def __init__(self, cutoff: float, dt: float):
        if not (cutoff > 0 and dt > 0):
            raise ValueError(f"cutoff and dt must be > 0, got {cutoff!r} and {dt!r}")
        self.alpha = 1.0 - math.exp(-cutoff * dt)
        self.reset()

    def reset(self) -> None:
        self._y1 = self._y2 = None

    def __call__(self, x) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        if self._y1 is None:
            self._y1, self._y2 = x.copy(), x.copy()
        else:
            self._y1 = self._y1 + self.alpha * (x - self._y1)
            self._y2 = self._y2 + self.alpha * (self._y1 - self._y2)
        return self._y2.copy()


class PILoop:
    """u = sat(u_ff + k_p·e + k_i·∫e dt) on a 3-vector error e, with anti-windup.

    Saturation: per axis to ±`limit` (``box``, an actuator) or of the vector norm to `limit`
    (a command cap that keeps the direction). Anti-windup by conditional integration: e is
    integrated only while ‖e‖ ≤ `integral_zone` (integral separation), and not on the axes whose
    output is saturated in the direction e pushes it (box; any saturation stops it for a norm
    cap); the integral term k_i·∫e is also bounded per axis by ±`integral_limit`. Units: e and
    u are the loop's; k_p is u per e, k_i u per (e·s).
    """

    def __init__(self, kp: float, ki: float, dt: float, limit, box: bool,
                 integral_limit: float = math.inf, integral_zone: float = math.inf):
        self.kp, self.ki, self.dt = float(kp), float(ki), float(dt)
        self.limit = np.asarray(limit, dtype=float)
        self.box = box
        self.integral_limit, self.integral_zone = integral_limit, integral_zone
        self.reset()

    def reset(self) -> None:
        self.integral = np.zeros(3)

    def saturate(self, u: np.ndarray) -> np.ndarray:
        if self.box:
            return np.clip(u, -self.limit, self.limit)
        norm = np.linalg.norm(u)
        return u * (self.limit / norm) if norm > self.limit else u

    def update(self, error: np.ndarray, feedforward=0.0) -> np.ndarray:
        raw = feedforward + self.kp * error + self.ki * self.integral
        u = self.saturate(raw)
        if self.ki > 0 and np.linalg.norm(error) <= self.integral_zone:
            saturated = raw != u
            winding = saturated & (np.sign(error) == np.sign(raw)) if self.box else np.full(3, saturated.any())
            bound = self.integral_limit / self.ki
            self.integral = np.clip(np.where(winding, self.integral, self.integral + error * self.dt), -bound, bound)
        return u


class PIDController:
    """Dual-loop independent PID docking law on the nominal model (the paper's PID baseline).

    Translation and rotation are decoupled, each a cascade of two `PILoop` s.

    Translation (LVLH): the outer position loop v* = PI(p − r), norm-capped at
    ``max_approach_speed`` (m/s), aims at p = r̂, or, while the straight segment to r̂ passes
    too close to the chief, at the detour point of `dataset_tools.pd.aim_point`; the inner velocity
    loop f = PI(v* − v̂) − acc_G(s) (CW free acceleration cancelled), clipped to the thrust
    limits (N/kg).
    Rotation (body): with q_e = q̂⁻¹ ⊗ q in the hemisphere q_e,w ≥ 0 (so q ≡ −q), the outer
    attitude loop ω* = PI(−2 q_e,vec), norm-capped at ``max_rate_command`` (rad/s); the inner
    rate loop τ = PI(J (ω* − ω̂)) + ω × Jω − c_ad J ω̂ (gyroscopic torque cancelled; active
    damping: rate feedback that bypasses the capped rate command), clipped to the torque
    limits (N·m).
    Derivatives (v̂, ω̂) by composite differentiation: β · measured rate + (1 − β) · numerical
    derivative of the error over one step ((r_k − r_{k−1})/dt; 2 vec(q_{k−1}⁻¹ ⊗ q_k)/dt, sign
    corrected), through a `SecondOrderLowPass` of cutoff ``filter_cutoff`` (rad/s) at the env dt.

    Gains (the same on every axis): k_pr (1/s), k_ir (1/s²), with ``position_integral_zone`` (m) and
    ``position_integral_limit`` (m/s); k_pv (1/s), k_iv (1/s², zone ``velocity_integral_zone``
    m/s, limit ``velocity_integral_limit`` N/kg); k_pq (1/s), k_iq (1/s², zone ``attitude_integral_zone``,
    rad as 2‖q_e,vec‖, limit ``attitude_integral_limit`` rad/s); k_pw (1/s), k_iw (1/s², torque
    term limit ``rate_integral_limit`` N·m); c_ad (1/s); β ``blend`` (−). With the defaults it
    docks from `reset(seed=0…9)` of `SpacecraftDocking-v0` (75-125 m, tumbling) in 1,084-1,550 steps.
    """

    def __init__(self, params: dyn.PlantParams, target_position, target_quaternion, action_low, action_high,
                 dt: float, k_pr: float = 0.15, k_ir: float = 0.01, position_integral_zone: float = 0.05,
                 position_integral_limit: float = 0.005, max_approach_speed: float = 1.0, clearance: float = 3.0,
                 k_pv: float = 0.8, k_iv: float = 0.05, velocity_integral_zone: float = 0.05,
                 velocity_integral_limit: float = 0.02,
                 k_pq: float = 0.5, k_iq: float = 0.01, attitude_integral_zone: float = 0.2,
                 attitude_integral_limit: float = 0.02, max_rate_command: float = 0.5,
                 k_pw: float = 1.5, k_iw: float = 0.2, rate_integral_limit: float = 1.0, c_ad: float = 0.5,
                 blend: float = 0.9, filter_cutoff: float = 10.0):
        if not 0.0 <= blend <= 1.0:
            raise ValueError(f"blend must be in [0, 1], got {blend!r}")
        low, high = np.asarray(action_low, dtype=float), np.asarray(action_high, dtype=float)
        if not np.allclose(low, -high):
            raise ValueError(f"action limits must be symmetric, got {low.tolist()} and {high.tolist()}")
        self.params, self.dt, self.blend = params, float(dt), float(blend)
        self.target_quaternion = tuple(float(v) for v in target_quaternion)
        self.J = np.asarray(params.inertia)
        self.c_ad = float(c_ad)
        self.target_position, self.clearance = np.asarray(target_position, dtype=float), float(clearance)
        self.position = PILoop(k_pr, k_ir, dt, max_approach_speed, box=False,
                               integral_limit=position_integral_limit, integral_zone=position_integral_zone)
        self.velocity = PILoop(k_pv, k_iv, dt, high[:3], box=True, integral_limit=velocity_integral_limit,
                               integral_zone=velocity_integral_zone)
        self.attitude = PILoop(k_pq, k_iq, dt, max_rate_command, box=False,
                               integral_limit=attitude_integral_limit, integral_zone=attitude_integral_zone)
        self.rate = PILoop(k_pw, k_iw, dt, high[3:], box=True, integral_limit=rate_integral_limit)
        self.velocity_filter = SecondOrderLowPass(filter_cutoff, dt)
        self.rate_filter = SecondOrderLowPass(filter_cutoff, dt)
        self.reset()

    @classmethod
    def from_env(cls, env, **gains) -> "PIDController":
        e = env.unwrapped
        return cls(e.nominal_params, e.target_position, e.target_quaternion, e.action_low, e.action_high,
                   e.dt, **gains)

    def reset(self) -> None:
        for part in (self.position, self.velocity, self.attitude, self.rate, self.velocity_filter, self.rate_filter):
            part.reset()
        self._previous: np.ndarray | None = None

    def _composite_rates(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Filtered blends of measured and numerically differentiated v (m/s) and ω (rad/s)."""
        v, w = s[3:6], s[10:13]
        if self._previous is not None:
            prev = self._previous
            dq = np.asarray(dyn.quat_mul(dyn.quat_conj(tuple(prev[6:10])), tuple(s[6:10])))
            dq_vec = dq[1:] if dq[0] >= 0 else -dq[1:]
            v = self.blend * v + (1.0 - self.blend) * (s[:3] - prev[:3]) / self.dt
            w = self.blend * w + (1.0 - self.blend) * 2.0 * dq_vec / self.dt
        self._previous = s
        return self.velocity_filter(v), self.rate_filter(w)

    def act(self, s: np.ndarray) -> np.ndarray:
        s = np.array(s, dtype=float)  # a copy: kept for the next step's numerical derivatives
        v_hat, w_hat = self._composite_rates(s)

        v_cmd = self.position.update(aim_point(s[:3], self.target_position, self.clearance) - s[:3])
        cw = np.asarray(dyn.cw_free_acceleration(s, self.params.n))
        thrust = self.velocity.update(v_cmd - v_hat, feedforward=-cw)

        qe = np.asarray(dyn.attitude_error(s[6:10], self.target_quaternion))
        w_cmd = self.attitude.update(-2.0 * qe[1:])
        w = s[10:13]
        model = np.asarray(dyn.gyroscopic_torque(w, self.params.inertia)) - self.c_ad * self.J @ w_hat
        torque = self.rate.update(self.J @ (w_cmd - w_hat), feedforward=model)
        return np.concatenate([thrust, torque])
