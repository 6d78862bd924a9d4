"""The only statement of the deputy's 6-DOF relative dynamics (paper eq. 5-7).

Frame convention, used end to end (env, orbits, MPC, metrics):

* LVLH ("chief") frame, the paper's CW axes: **x along-track** (chief velocity direction),
  **y radial** (away from Earth), **z = x × y = −orbit normal**. It rotates with respect to
  ECI at ω_LVLH = (0, 0, −n) expressed in itself.
* State (13): r (m, LVLH), v (m/s, LVLH, relative to the rotating frame), q (scalar first,
  rotates deputy-body vectors into LVLH), ω (rad/s, deputy body rate relative to LVLH,
  body axes).
* Action (6): thrust acceleration f (N/kg, LVLH) and torque τ (N·m, deputy body).

Equations (n = mean motion of the circular chief orbit):

    ẍ + 2nẏ = u_x,   ÿ − 2nẋ − 3n²y = u_y,   z̈ + n²z = u_z                  (CW, eq. 5)
    q̇ = ½ q ⊗ (0, ω)                                                       (eq. 6)
    J ω̇ = τ − ω × Jω                                                       (eq. 7)

u = f on the nominal plant. A mismatched plant realises u = R(q) R(m) R(q)ᵀ (g ⊙ f): g the
per-axis thrust gain and m a body-fixed thruster misalignment (a unit quaternion; R(q)ᵀ takes
the LVLH command into the body, where the thrusters are). As the paper
does, the attitude equations treat LVLH as inertial (its rotation, n ≈ 1e-3 rad/s, is
neglected), so the body rate relative to the chief equals the deputy's body rate.

Every function here is written with element-wise arithmetic only, so the same code runs on
Python floats (the env's fast path), NumPy arrays (batches: each state component an array)
and CasADi SX/MX scalars (the MPC model). States and actions are sequences of components.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Sequence

import numpy as np

from . import checks

MU_EARTH = 3.986004418e14
"""Earth's gravitational parameter μ (m³/s²)."""

STATE_DIM = 13
ACTION_DIM = 6
STATE_NAMES = (
    "x", "y", "z", "vx", "vy", "vz", "qw", "qx", "qy", "qz", "wx", "wy", "wz",
)
ACTION_NAMES = ("fx", "fy", "fz", "tau_x", "tau_y", "tau_z")


def mean_motion(orbit_radius_m: float, mu: float = MU_EARTH) -> float:
    """Mean motion n = sqrt(μ / r³) (rad/s) of a circular orbit of radius r (m)."""
    if not orbit_radius_m > 0:
        raise ValueError(f"orbit_radius_m must be > 0, got {orbit_radius_m!r}")
    return math.sqrt(mu / orbit_radius_m**3)


def box_inertia(mass_kg: float, size_m: Sequence[float]) -> np.ndarray:
    """Principal inertia (kg·m², body frame) of a solid box of the given mass and edge lengths."""
    a, b, c = (float(s) for s in size_m)
    return np.diag([b * b + c * c, a * a + c * c, a * a + b * b]) * mass_kg / 12.0


@dataclass(frozen=True)
class PlantParams:
    """Numerical parameters of one plant (nominal model or a mismatched truth).

    n: mean motion (rad/s); inertia: 3×3 body inertia J (kg·m²); thrust_gain: per-axis
    factor between commanded and realised thrust acceleration (1 = nominal);
    thrust_misalignment: unit quaternion (scalar first) rotating the realised thrust in the
    body frame, or None (aligned thrusters).
    """

    n: float
    inertia: tuple[tuple[float, float, float], ...]
    inertia_inv: tuple[tuple[float, float, float], ...]
    thrust_gain: tuple[float, float, float]
    thrust_misalignment: tuple[float, float, float, float] | None = None

    @classmethod
    def create(cls, n: float, inertia, thrust_gain=(1.0, 1.0, 1.0), thrust_misalignment=None) -> "PlantParams":
        J = np.asarray(inertia, dtype=float)
        if J.shape != (3, 3) or not np.allclose(J, J.T) or np.any(np.linalg.eigvalsh(J) <= 0):
            raise ValueError(f"inertia must be a symmetric positive-definite 3x3 matrix, got {J.tolist()}")
        g = np.asarray(thrust_gain, dtype=float).reshape(-1)
        if g.shape != (3,) or not np.all(np.isfinite(g)):
            raise ValueError(f"thrust_gain must be 3 finite numbers, got {thrust_gain!r}")
        if not (math.isfinite(n) and n >= 0):
            raise ValueError(f"mean motion n must be finite and >= 0, got {n!r}")
        m = None
        if thrust_misalignment is not None:
            m = np.asarray(thrust_misalignment, dtype=float).reshape(-1)
            if m.shape != (4,) or not np.all(np.isfinite(m)) or not math.isclose(np.linalg.norm(m), 1.0, abs_tol=1e-9):
                raise ValueError(f"thrust_misalignment must be a unit quaternion (4 numbers), got {thrust_misalignment!r}")
            m = tuple(m.tolist())
        as_tuples = lambda M: tuple(map(tuple, M.tolist()))  # noqa: E731
        return cls(float(n), as_tuples(J), as_tuples(np.linalg.inv(J)), tuple(g.tolist()), m)


@dataclass(frozen=True)
class Mismatch:
    """How a true plant differs from the nominal model: the one statement of a perturbed plant,
    used for the env's truth and a privileged controller's model (`params`). Validated and
    stored canonically (per-axis tuples); the defaults are the nominal plant.

    mass_factor: true / nominal mass (> 0): the realised thrust acceleration is ∝ 1 / it.
    inertia_factor: true / nominal principal moments (> 0, a scalar or 3, body axes).
    thrust_gain: realised / commanded thrust per LVLH axis (> 0, a scalar or 3).
    thrust_misalignment_deg: thruster misalignment angle (deg, in [−180, 180]) about
      thrust_misalignment_axis (3, body frame, any non-zero length).
    """

    mass_factor: float = 1.0
    inertia_factor: float | tuple[float, float, float] = 1.0
    thrust_gain: float | tuple[float, float, float] = 1.0
    thrust_misalignment_deg: float = 0.0
    thrust_misalignment_axis: tuple[float, float, float] = (1.0, 1.0, 1.0)

    def __post_init__(self):
        def put(name, value):
            object.__setattr__(self, name, value)

        for name in ("inertia_factor", "thrust_gain"):  # a zero or reversed gain is a broken thruster
            put(name, tuple(checks.numbers(name, getattr(self, name), 3, minimum=0, strict=True,
                                           broadcast=True).tolist()))
        put("mass_factor", checks.positive("mass_factor", self.mass_factor))
        put("thrust_misalignment_deg", checks.number("thrust_misalignment_deg", self.thrust_misalignment_deg,
                                                     minimum=-180, maximum=180))
        axis = checks.numbers("thrust_misalignment_axis", self.thrust_misalignment_axis, 3)
        if not np.linalg.norm(axis) > 0:
            raise ValueError(f"thrust_misalignment_axis must not be zero, got {list(self.thrust_misalignment_axis)}")
        put("thrust_misalignment_axis", tuple(axis.tolist()))

    def params(self, nominal: PlantParams) -> PlantParams:
        """The perturbed plant: J → S J S with S = diag(√inertia_factor) (the principal moments
        scaled, J kept SPD), per-axis gain thrust_gain / mass_factor, and the misalignment as the
        body-fixed unit quaternion (cos θ/2, sin θ/2 · axis / |axis|) (None at θ = 0)."""
        scale = np.sqrt(self.inertia_factor)
        inertia = np.asarray(nominal.inertia) * np.outer(scale, scale)
        gain = np.asarray(self.thrust_gain) / self.mass_factor
        angle = math.radians(self.thrust_misalignment_deg)
        axis = np.asarray(self.thrust_misalignment_axis)
        misalignment = None if angle == 0 else np.r_[math.cos(angle / 2), math.sin(angle / 2) * axis / np.linalg.norm(axis)]
        return PlantParams.create(nominal.n, inertia, gain, misalignment)

    def as_dict(self) -> dict:
        """The fields as JSON values (lists for the per-axis ones)."""
        return {f.name: list(v) if isinstance(v := getattr(self, f.name), tuple) else v for f in fields(self)}


# --------------------------------------------------------------------------- quaternion algebra
def quat_mul(a, b):
    """Hamilton product a ⊗ b of scalar-first quaternions."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def quat_conj(q):
    """Conjugate (= inverse for unit quaternions)."""
    w, x, y, z = q
    return (w, -x, -y, -z)


def attitude_error(q, q_target):
    """q_e = q̂⁻¹ ⊗ q in the hemisphere q_e,w ≥ 0 (q and −q are one attitude): the rotation from
    the target attitude to q, as 4 components of whatever q's are (floats, NumPy or torch)."""
    qe = quat_mul(quat_conj(q_target), q)
    sign = 1 - 2 * (qe[0] < 0)
    return tuple(sign * c for c in qe)


def quat_rotate(q, v):
    """Rotate vector v by unit quaternion q: returns R(q) v (body → LVLH for the state's q)."""
    w, x, y, z = q
    vx, vy, vz = v
    # t = 2 (q_vec × v); v' = v + w t + q_vec × t
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return (
        vx + w * tx + (y * tz - z * ty),
        vy + w * ty + (z * tx - x * tz),
        vz + w * tz + (x * ty - y * tx),
    )


def _matvec(M, v):
    (a, b, c), (d, e, f), (g, h, i) = M
    x, y, z = v
    return (a * x + b * y + c * z, d * x + e * y + f * z, g * x + h * y + i * z)


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


# --------------------------------------------------------------------------- equations of motion
def cw_free_acceleration(s, n):
    """Acceleration (m/s², LVLH) of the unforced CW equations: the paper's acc_G."""
    return (-2.0 * n * s[4], 2.0 * n * s[3] + 3.0 * n * n * s[1], -n * n * s[2])


def gyroscopic_torque(w, inertia):
    """ω × Jω (N·m, body)."""
    return _cross(w, _matvec(inertia, w))


def realised_thrust(q, f, p: PlantParams):
    """Thrust acceleration (LVLH) that command f (LVLH) yields at attitude q on plant p."""
    g = p.thrust_gain
    f = (g[0] * f[0], g[1] * f[1], g[2] * f[2])
    if p.thrust_misalignment is None:
        return f
    return quat_rotate(q, quat_rotate(p.thrust_misalignment, quat_rotate(quat_conj(q), f)))


def commanded_thrust(q, u, p: PlantParams):
    """The inverse of `realised_thrust`: the command (LVLH) that yields u at attitude q."""
    if p.thrust_misalignment is not None:
        u = quat_rotate(q, quat_rotate(quat_conj(p.thrust_misalignment), quat_rotate(quat_conj(q), u)))
    g = p.thrust_gain
    return (u[0] / g[0], u[1] / g[1], u[2] / g[2])


def state_derivative(s, u, p: PlantParams):
    """ds/dt for state s (13 components) under action u (6 components) on plant p."""
    ax, ay, az = cw_free_acceleration(s, p.n)
    q = s[6:10]
    w = s[10:13]
    fx, fy, fz = realised_thrust(q, u[0:3], p)
    dq = quat_mul(q, (0.0, w[0], w[1], w[2]))
    gyro = gyroscopic_torque(w, p.inertia)
    dw = _matvec(p.inertia_inv, (u[3] - gyro[0], u[4] - gyro[1], u[5] - gyro[2]))
    return (
        s[3], s[4], s[5],
        ax + fx, ay + fy, az + fz,
        0.5 * dq[0], 0.5 * dq[1], 0.5 * dq[2], 0.5 * dq[3],
        dw[0], dw[1], dw[2],
    )


def _axpy(a, x, y):
    return [yi + a * xi for xi, yi in zip(x, y)]


def rk4_step(s, u, p: PlantParams, dt: float, normalize: bool = True):
    """One classical RK4 step of length dt (s) with u held constant; renormalises q."""
    k1 = state_derivative(s, u, p)
    k2 = state_derivative(_axpy(0.5 * dt, k1, s), u, p)
    k3 = state_derivative(_axpy(0.5 * dt, k2, s), u, p)
    k4 = state_derivative(_axpy(dt, k3, s), u, p)
    c = dt / 6.0
    out = [si + c * (a + 2.0 * b + 2.0 * cc + d) for si, a, b, cc, d in zip(s, k1, k2, k3, k4)]
    if normalize:
        qw, qx, qy, qz = out[6:10]
        inv = (qw * qw + qx * qx + qy * qy + qz * qz) ** -0.5
        out[6:10] = qw * inv, qx * inv, qy * inv, qz * inv
    return tuple(out)


class Plant:
    """Fast numerical propagation of one plant: float64 in, float64 out."""

    def __init__(self, params: PlantParams, dt: float):
        if not dt > 0:
            raise ValueError(f"dt must be > 0, got {dt!r}")
        self.params = params
        self.dt = float(dt)

    def step(self, state: np.ndarray, action: np.ndarray) -> np.ndarray:
        return np.array(rk4_step(state.tolist(), action.tolist(), self.params, self.dt))

    def step_batch(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Propagate a batch: states (B, 13), actions (B, 6) → (B, 13)."""
        out = rk4_step(tuple(states.T), tuple(actions.T), self.params, self.dt)
        return np.stack(out, axis=-1)


# --------------------------------------------------------------------------- inverse dynamics
def inverse_dynamics(states: np.ndarray, dt: float, p: PlantParams):
    """Wrench that explains a state trajectory, by central differences (paper §4.1).

    states: (T, 13). Returns (thrust_acc (T-2, 3) N/kg LVLH, torque (T-2, 3) N·m body) at the
    interior samples t = 1 … T-2: acc_thr = (v_{t+1} − v_{t−1}) / 2dt − acc_G(s_t) and
    τ = J (ω_{t+1} − ω_{t−1}) / 2dt + ω_t × Jω_t.
    """
    s = np.asarray(states, dtype=float)
    if s.ndim != 2 or s.shape[1] != STATE_DIM or len(s) < 3:
        raise ValueError(f"states must have shape (T>=3, 13), got {s.shape}")
    mid = s[1:-1]
    dv = (s[2:, 3:6] - s[:-2, 3:6]) / (2 * dt)
    dw = (s[2:, 10:13] - s[:-2, 10:13]) / (2 * dt)
    acc_g = np.stack(cw_free_acceleration(tuple(mid.T), p.n), axis=-1)
    thrust = np.stack(commanded_thrust(tuple(mid[:, 6:10].T), tuple((dv - acc_g).T), p), axis=-1)
    J = np.asarray(p.inertia)
    w = mid[:, 10:13]
    torque = dw @ J.T + np.cross(w, w @ J.T)
    return thrust, torque


def attitude_error_angle(q, q_target) -> np.ndarray:
    """Sign-invariant rotation angle α = 2·arccos|Re(q ⊗ q̂⁻¹)| (rad) between attitudes.

    q, q_target: (..., 4) scalar-first; broadcasting allowed.
    """
    q = np.asarray(q, dtype=float)
    qt = np.asarray(q_target, dtype=float)
    # Re(q ⊗ q̂⁻¹) is the 4-D dot product of q and q̂.
    re = np.abs(np.sum(q * qt, axis=-1))
    return 2.0 * np.arccos(np.clip(re, 0.0, 1.0))
