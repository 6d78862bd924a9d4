"""Run-time assurance: a control-barrier-function filter between any controller and the thrusters.

The filter (``asif``, an active-set invariance filter) sees only what flight software would:
the *measured* state and the *nominal* translational model (the CW equations of `dynamics`),
and edits the commanded thrust (LVLH, N/kg) as little as possible, in the least-squares
sense, so that two barrier functions stay non-negative. Torque passes through unchanged:
neither constraint depends on the attitude, since thrust is commanded in LVLH.

Barriers (p, v: measured relative position and velocity in LVLH; ρ = ‖p‖):

* **keep-out** (hard): h₁ = √(2·a_b·(ρ − R)) + ρ̇ − k·σ_v ≥ 0, with R the chief's keep-out
  radius plus ``keep_out_margin`` plus k·σ_p: the inward radial speed −ρ̇ never exceeds what a
  braking deceleration a_b (``braking_accel``) can stop before the sphere. a_b is the
  worst-case authority the barrier relies on: half the 0.2 N/kg per-axis limit by default.
  σ_p and σ_v are the sensor's position and velocity noise (its specification, the largest
  per-axis std; the env passes its own ``obs_noise_std``) and k = ``noise_sigmas``, so the
  barrier holds for the true state while the measurement is within k σ of it.
* **approach speed** (soft: relaxed only when both cannot hold): h₂ = v₀² + 2·a_s·d − ‖v‖² ≥ 0,
  d = ‖p − p̂‖ the distance to the port: the speed limit v_max(d) = √(v₀² + 2·a_s·d) shrinks
  to ``port_speed`` v₀ at the port, a braking profile at ``approach_accel`` a_s.

Each becomes one linear row in u through ḣ ≥ −γ·h on the nominal model, and the QP
min ‖u − u_cmd‖² subject to those rows and the thrust box is solved by DAQP (a dual active-set
solver for small QPs). A command that already satisfies both rows is returned untouched (no
QP is solved). When the keep-out row cannot be met within the box — or the measured state is
already inside the inflated sphere — the backup takes over: the largest purely radial outward
push the box allows. Every edit and every backup step is counted, never silent.

The port lies 0.44 m outside the 1 m keep-out sphere, so the safe set contains the port: the
keep-out barrier allows a 0.28 m/s radial approach there with the defaults and no noise, and
h₂ ≥ 0 holds at the port for any speed up to v₀. With very noisy sensors (σ_p ≳ 0.13 m at
k = 3) the inflated sphere swallows the port: the filter then keeps the deputy off the chief
and docking is impossible, as it is anyway when the position error exceeds the 5 cm tolerance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from . import checks
from . import dynamics as dyn

SAFETY_FILTERS = ("none", "asif")
# DAQP's exit flags: 1 optimal, 2 optimal with a soft constraint relaxed.
_SOLVED, _SOFT_RELAXED = 1, 2
_NO_BOUND = 1e30


@dataclass(frozen=True)
class SafetyLimits:
    """The filter's constraint parameters, validated (units: m, m/s, N/kg, 1/s)."""

    keep_out_margin: float = 0.05  # m added to the keep-out radius: 5σ of the disturbed protocol's 1 cm sensor noise
    # N/kg, a_b: the deceleration the keep-out barrier assumes is available. Chosen on validation seeds
    # 100000-100019: at 0.1 the MPC's 20 nominal episodes pass untouched; at 0.05 all 20 are edited.
    braking_accel: float = 0.1
    keep_out_gain: float = 1.0  # 1/s, γ₁
    port_speed: float = 0.05  # m/s, v₀: the speed limit at the port
    approach_accel: float = 0.1  # N/kg, a_s: v_max(d) = √(v₀² + 2·a_s·d)
    speed_gain: float = 1.0  # 1/s, γ₂
    noise_sigmas: float = 3.0  # k: the sensor-noise margin, in standard deviations

    def __post_init__(self):
        for f in fields(self):
            checks.number(f"safety_limits.{f.name}", getattr(self, f.name), minimum=0,
                          strict=f.name not in ("keep_out_margin", "noise_sigmas"))

    @classmethod
    def create(cls, options: dict | None) -> "SafetyLimits":
        """From a dict of field values (unknown keys refused, naming them)."""
        options = dict(options or {})
        unknown = sorted(set(options) - {f.name for f in fields(cls)})
        if unknown:
            raise ValueError(f"safety_limits: unknown field(s) {unknown}; known: {[f.name for f in fields(cls)]}")
        return cls(**options)


class ThrustSafetyFilter:
    """The ``asif`` filter for one deputy; `filter(measured_state, action)` → the safe action.

    ``interventions`` counts the steps whose thrust was edited (backup steps included),
    ``backups`` those where the backup took over; ``last_event`` is "pass", "edit" or "backup".
    """

    def __init__(self, n: float, keep_out_radius: float, target_position, max_thrust, limits: SafetyLimits,
                 position_std: float = 0.0, velocity_std: float = 0.0):
        import daqp  # the QP solver; imported here so that the env without a filter never needs it

        self._solve = daqp.solve
        self.n = float(n)
        self.limits = limits
        if not math.dist(target_position, (0, 0, 0)) > keep_out_radius + limits.keep_out_margin:
            raise ValueError(f"safety_limits.keep_out_margin ({limits.keep_out_margin:g} m) puts the port "
                             f"inside the inflated keep-out sphere ({keep_out_radius + limits.keep_out_margin:g} m)")
        self.radius = float(keep_out_radius) + limits.keep_out_margin + limits.noise_sigmas * position_std
        self.speed_margin = limits.noise_sigmas * velocity_std
        self.target = np.asarray(target_position, dtype=float)
        self.u_max = np.asarray(max_thrust, dtype=float)
        self._H = np.eye(3)
        self._lower = np.r_[-self.u_max, -_NO_BOUND, -_NO_BOUND]
        self._sense = np.array([0, 0, 0, 0, 8], dtype=np.int32)  # 8: DAQP's soft constraint (the speed row)
        self.reset()

    def reset(self) -> None:
        self.interventions = self.backups = 0
        self.last_event = "pass"

    def constraint_rows(self, measured_state: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Rows (A, b) of A·u ≤ b (keep-out, then approach speed) at this state, or None where the
        keep-out barrier is undefined (inside the inflated sphere)."""
        rows = self._rows(measured_state.tolist())
        return None if rows is None else (np.array([rows[0], rows[2]]), np.array([rows[1], rows[3]]))

    def _rows(self, s: list) -> tuple | None:
        """`constraint_rows` in plain floats (the hot path): (a₁, b₁, a₂, b₂)."""
        lim = self.limits
        x, y, z, vx, vy, vz = s[0:6]
        rho = math.sqrt(x * x + y * y + z * z)
        if rho <= self.radius:
            return None
        fx, fy, fz = dyn.cw_free_acceleration(s, self.n)
        px, py, pz = x / rho, y / rho, z / rho
        rho_dot = px * vx + py * vy + pz * vz
        vv = vx * vx + vy * vy + vz * vz
        root = math.sqrt(2.0 * lim.braking_accel * (rho - self.radius))
        h1 = root + rho_dot - self.speed_margin
        # ḣ₁ = a_b·ρ̇/root + ρ̈,  ρ̈ = (‖v‖² − ρ̇²)/ρ + p̂·(f + u);  ḣ₁ ≥ −γ₁h₁  ⇔  −p̂·u ≤ b₁
        b1 = lim.keep_out_gain * h1 + lim.braking_accel * rho_dot / max(root, 1e-12) + (vv - rho_dot ** 2) / rho \
            + px * fx + py * fy + pz * fz
        ex, ey, ez = x - self.target[0], y - self.target[1], z - self.target[2]
        d = math.sqrt(ex * ex + ey * ey + ez * ez)
        d_dot = (ex * vx + ey * vy + ez * vz) / d if d > 1e-9 else -math.sqrt(vv)
        h2 = lim.port_speed ** 2 + 2.0 * lim.approach_accel * d - vv
        # ḣ₂ = 2·a_s·ḋ − 2·v·(f + u);  ḣ₂ ≥ −γ₂h₂  ⇔  v·u ≤ b₂
        b2 = lim.approach_accel * d_dot - (vx * fx + vy * fy + vz * fz) + 0.5 * lim.speed_gain * h2
        return (-px, -py, -pz), b1, (vx, vy, vz), b2

    def backup(self, measured_state: np.ndarray) -> np.ndarray:
        """The largest purely radial outward thrust within the box (N/kg, LVLH)."""
        p = measured_state[0:3]
        direction = p / np.linalg.norm(p) if np.any(p) else np.array([0.0, 1.0, 0.0])
        return direction * np.min(self.u_max / np.maximum(np.abs(direction), 1e-12))

    def filter(self, measured_state: np.ndarray, action: np.ndarray) -> np.ndarray:
        """The action with its thrust made safe (`action` must already lie within the limits)."""
        rows = self._rows(measured_state.tolist())
        if rows is not None:
            ux, uy, uz = action[:3].tolist()
            a1, b1, a2, b2 = rows
            if a1[0] * ux + a1[1] * uy + a1[2] * uz <= b1 and a2[0] * ux + a2[1] * uy + a2[2] * uz <= b2:
                self.last_event = "pass"
                return action
            safe, _, flag, _ = self._solve(self._H, -action[:3], np.array([a1, a2]), np.r_[self.u_max, b1, b2],
                                           self._lower, self._sense)
            solved = flag in (_SOLVED, _SOFT_RELAXED)
        else:
            solved = False
        self.interventions += 1
        if solved:
            self.last_event = "edit"
            safe = np.clip(safe, -self.u_max, self.u_max)  # DAQP meets bounds to its tolerance only
        else:
            self.backups += 1
            self.last_event = "backup"
            safe = self.backup(measured_state)
        out = np.array(action, dtype=float)
        out[:3] = safe
        return out


def make_filter(mode: str, n: float, keep_out_radius: float, target_position, max_thrust,
                limits: dict | None = None, sensor_std=None) -> ThrustSafetyFilter | None:
    """The filter named by `mode` (one of `SAFETY_FILTERS`; None for "none"); `sensor_std`: the
    13 per-component noise stds of the measured state (None: exact measurements)."""
    checks.choice("safety_filter", mode, SAFETY_FILTERS)
    limits = SafetyLimits.create(limits)
    if mode == "none":
        return None
    std = np.zeros(dyn.STATE_DIM) if sensor_std is None else np.asarray(sensor_std, dtype=float)
    return ThrustSafetyFilter(n, keep_out_radius, target_position, max_thrust, limits,
                              position_std=float(std[0:3].max()), velocity_std=float(std[3:6].max()))
