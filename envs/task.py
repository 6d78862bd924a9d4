"""The docking task, defined once (IL-SRD §3.1 and its code's constants): the default numbers
of `SpacecraftDocking-v0` and their validation. The env, the policies' config defaults, the
recorder, the controllers and the metrics take their numbers from here (`TASK`); a test checks
that every copy agrees. Pure NumPy: importing this does not import torch or LeRobot.

Units: s, m, m/s, rad, rad/s; thrust as acceleration (N/kg, LVLH frame), torque in N·m (body).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from . import checks
from . import dynamics as dyn

GYM_ID = "SpacecraftDocking-v0"
EPISODE_STEPS = 2500  # 250 s at dt = 0.1 s: the paper's episodes
# A relative-navigation grade sensor's noise std per state component: 1 cm, 1 mm/s, 5e-4 per
# quaternion component (≈ 0.06°), 5e-4 rad/s (the paper gives no level); the unit of the
# benchmark's disturbed protocol, its noise sweep and the env's randomised `noise_scale`.
SENSOR_NOISE_STD = (0.01,) * 3 + (0.001,) * 3 + (5e-4,) * 4 + (5e-4,) * 3


@dataclass(frozen=True)
class TaskDefinition:
    """Every number that defines the task (not the disturbances a protocol adds), validated.

    Vector fields accept a scalar (broadcast) or one value per axis and are stored as tuples.
    """

    dt: float = 0.1  # s, control and integration step
    max_thrust: tuple[float, float, float] = (0.2, 0.2, 0.2)  # N/kg per LVLH axis
    max_torque: tuple[float, float, float] = (8.0, 8.0, 8.0)  # N·m per body axis
    mass: float = 100.0  # kg
    box_size: tuple[float, float, float] = (2.52, 1.26, 1.26)  # m, uniform box → principal inertia
    orbit_radius: float = 7.5e6  # m, the chief's circular orbit
    inclination_deg: float = 45.0
    separation_range: tuple[float, float] = (75.0, 125.0)  # m, paper's start distance
    max_initial_rate: float = 1.0  # rad/s, ω₀ uniform in [0, this)³
    target_position: tuple[float, float, float] = (0.5, 1.26, 0.5)  # m, docking port (LVLH)
    target_quaternion: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    position_tol: float = 0.05  # m
    velocity_tol: float = 0.01  # m/s
    attitude_tol: float = 0.01  # rad
    rate_tol: float = 0.01  # rad/s
    max_distance: float = 200.0  # m, diverged beyond
    max_speed: float = 9.0  # m/s, diverged beyond
    max_rate: float = 20.0  # rad/s, diverged beyond
    keep_out_radius: float = 1.0  # m, the chief's body
    safe_speed: float = 0.2  # m/s, safe approach speed at the port …
    safe_speed_slope: float = 2.0  # … plus this · n · distance

    def __post_init__(self):
        def put(name, value):
            object.__setattr__(self, name, value)

        put("dt", checks.positive("dt", self.dt))
        for name in ("max_thrust", "max_torque"):
            put(name, tuple(checks.numbers(name, getattr(self, name), 3, minimum=0, strict=True,
                                           broadcast=True).tolist()))
        put("mass", checks.positive("mass", self.mass))
        put("box_size", tuple(checks.numbers("box_size", self.box_size, 3, minimum=0, strict=True).tolist()))
        put("orbit_radius", checks.positive("orbit_radius", self.orbit_radius))
        put("inclination_deg", checks.number("inclination_deg", self.inclination_deg, minimum=-180, maximum=180))
        put("target_position", tuple(checks.numbers("target_position", self.target_position, 3).tolist()))
        put("target_quaternion", tuple(checks.unit_quaternion("target_quaternion", self.target_quaternion).tolist()))
        for name in ("position_tol", "velocity_tol", "attitude_tol", "rate_tol", "max_distance", "max_speed",
                     "max_rate"):
            put(name, checks.positive(name, getattr(self, name)))
        put("keep_out_radius", checks.number("keep_out_radius", self.keep_out_radius, minimum=0))
        if not self.keep_out_radius < math.dist(self.target_position, (0, 0, 0)):
            raise ValueError(f"keep_out_radius must be in [0, |target_position|), got {self.keep_out_radius!r}")
        lo, hi = checks.numbers("separation_range", self.separation_range, 2)
        if not self.keep_out_radius < lo <= hi < self.max_distance:
            raise ValueError(f"separation_range must satisfy keep_out_radius ({self.keep_out_radius:g}) < low <= "
                             f"high < max_distance ({self.max_distance:g}), got {self.separation_range!r}")
        put("separation_range", (float(lo), float(hi)))
        put("max_initial_rate", checks.number("max_initial_rate", self.max_initial_rate, minimum=0))
        if not self.max_initial_rate * math.sqrt(3) < self.max_rate:
            raise ValueError(f"max_initial_rate must keep |ω₀| below max_rate ({self.max_rate:g} rad/s), "
                             f"got {self.max_initial_rate!r}")
        for name in ("safe_speed", "safe_speed_slope"):
            put(name, checks.number(name, getattr(self, name), minimum=0))

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))

    @property
    def inertia(self) -> tuple[float, float, float]:
        """Principal moments (kg·m²) of the uniform box: 26.46, 66.15, 66.15 for the defaults."""
        return tuple(np.diag(dyn.box_inertia(self.mass, self.box_size)).tolist())

    @property
    def action_high(self) -> tuple[float, ...]:
        """Actuator limits (N/kg ×3, N·m ×3); the low limits are their negatives."""
        return self.max_thrust + self.max_torque

    @property
    def action_low(self) -> tuple[float, ...]:
        return tuple(-v for v in self.action_high)

    @property
    def tolerances(self) -> tuple[float, float, float, float]:
        """Docking tolerances (m, m/s, rad, rad/s)."""
        return self.position_tol, self.velocity_tol, self.attitude_tol, self.rate_tol


TASK = TaskDefinition()
