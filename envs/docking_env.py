"""`SpacecraftDocking-v0`: 6-DOF rendezvous and docking of a deputy with a chief (IL-SRD §3.1)."""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from . import checks
from . import dynamics as dyn
from . import randomization
from .orbits import sample_translation
from .safety import make_filter
from .task import GYM_ID, TASK, TaskDefinition

STATUSES = ("running", "docked", "crashed", "diverged", "timeout")
TASK_DESCRIPTION = "Dock the deputy spacecraft with the chief's docking port."


class SpacecraftDockingEnv(gym.Env):
    """Deputy spacecraft docking with a chief on a circular orbit, in full 6-DOF.

    Physics (see `lerobot_ilsrd.envs.dynamics` for the equations and the frame convention):
    linear Clohessy-Wiltshire translation in the chief's LVLH frame (x along-track, y radial,
    z = −orbit normal), scalar-first quaternion kinematics and Euler's rigid-body equation,
    integrated by RK4 in float64 at ``dt`` = 0.1 s with the action held over the step.

    ## Action Space
    ``Box(6, float32)``: out-of-range values are clipped (and counted in ``info``); NaN or inf,
    or a wrong shape, raise ``ValueError``.

    | Num | Action                               | Frame | Unit | Default limit |
    |-----|--------------------------------------|-------|------|---------------|
    | 0-2 | thrust acceleration f_x, f_y, f_z    | LVLH  | N/kg | ±0.2          |
    | 3-5 | torque τ_x, τ_y, τ_z                 | body  | N·m  | ±8            |

    ## Observation Space
    ``Dict(agent_pos=Box(13, float32))`` (LeRobot maps ``agent_pos`` to ``observation.state``):
    the true state plus optional Gaussian sensor noise (quaternion re-normalised).

    | Num   | Observation                            | Frame | Unit  |
    |-------|----------------------------------------|-------|-------|
    | 0-2   | relative position r = (x, y, z)        | LVLH  | m     |
    | 3-5   | relative velocity v                    | LVLH  | m/s   |
    | 6-9   | attitude q = (q_w, q_x, q_y, q_z)      | body→LVLH | - |
    | 10-12 | body angular rate ω                    | body  | rad/s |

    ## Rewards
    The paper's ESR integrand on the true state,
    ``−(‖r − r̂‖ + ‖v‖ + α(q, q̂)² + ‖ω‖)`` with ``α = 2 arccos|Re(q ⊗ q̂⁻¹)|``; its terms are in
    ``info["reward_terms"]``.

    ## Starting State
    Chief on a circular orbit (radius 7,500 km, inclination 45°, random node and argument of
    latitude); deputy on perturbed orbital elements with separation uniform in [75, 125] m,
    converted ECI → LVLH (paper eq. 1-2); attitude uniform on SO(3); ω uniform in [0, 1)³ rad/s.
    ``reset(options={"initial_state": s})`` starts from a given 13-vector instead.

    | Per episode | Drawn at reset (from ``np_random``, after the start state) | ``info["plant"]`` |
    |-------------|-------------------------------------------------------------|-------------------|
    | true plant: mass, inertia, thrust gain, misalignment | with ``randomize``: uniform in its ranges (`randomization`); else the fixed kwargs | the `dynamics.Mismatch` fields |
    | sensor noise std (13, the observation's units) | with ``randomize["noise_scale"]``: s · `task.SENSOR_NOISE_STD` | ``obs_noise_std`` |

    ``info["plant"]`` (also `plant`) is given at every reset; ``reset(options={"plant": p})``
    flies the plant and sensor p (that dict, or some of its keys) instead of drawing one.
    Without ``randomize`` nothing more is drawn: a seed's episode is what it was before.

    ## Episode End
    | Condition | Result |
    |-----------|--------|
    | ‖r‖ > 200 m, ‖v‖ > 9 m/s or ‖ω‖ > 20 rad/s | terminated, status ``diverged`` |
    | ‖r‖ < ``keep_out_radius`` (inside the chief, checked along each step's path) | terminated, ``crashed`` |
    | approach faster than the safe-speed limit, with ``terminate_on_unsafe_speed`` | terminated, ``crashed`` |
    | docked, with ``terminate_on_dock`` | terminated, status ``docked`` |
    | 2,500 steps (``max_episode_steps`` of the registration) | truncated |

    An episode flies one plant and sensor (drawn or fixed at reset, ``info["plant"]``) to its end.

    Docked means within 0.05 m, 0.01 m/s, 0.01 rad and 0.01 rad/s of the target
    (r̂ = (0.5, 1.26, 0.5) m, v̂ = 0, q̂ = (1, 0, 0, 0), ω̂ = 0); ``info["is_success"]`` is true
    while docked (with ``success_at_end``, only on the episode's last step, if docked then: the
    final-state reading) and ``info["docked_step"]`` is the first docked step (−1 before). ``info["status"]``
    is one of running / docked / crashed / diverged / timeout.
    The safe approach speed is ``v_max(d) = safe_speed + safe_speed_slope · n · d`` with
    d = ‖r − r̂‖ (as docking envs in the field, e.g. safe-autonomy-sims); violations are counted.

    ## Safety filter
    ``safety_filter="asif"`` puts run-time assurance between the action and the thrusters
    (`safety.ThrustSafetyFilter`): from the *observed* state and the nominal model it edits the
    clipped thrust as little as possible so that the deputy can always brake before the keep-out
    sphere (plus ``safety_limits["keep_out_margin"]``) and approaches the port no faster than
    √(v₀² + 2·a_s·d); torque passes through. ``info["filter_event"]`` is "pass", "edit" or
    "backup" for the step; ``filter_interventions`` and ``filter_backups`` count the episode's
    edited and backup steps. ``safety_limits`` (a dict) overrides `safety.SafetyLimits`' fields.
    ``"none"`` (the default) leaves actions as they are.

    ## Rendering
    ``render_mode="rgb_array"``: a ``render_size``² RGB frame of the approach (see `render`).

    ## Disturbances
    ``obs_noise_std``: std of Gaussian sensor noise, a scalar or 13 numbers (default 0).
    Plant mismatch: the truth's ``mass_factor``, ``inertia_factor`` (scalar or 3, scales the
    principal moments), ``thrust_gain`` (scalar or 3) and ``thrust_misalignment_deg`` differ from
    the nominal model that controllers are told about (``nominal_params``). A thrust acceleration a
    commanded for the nominal mass m yields ``thrust_gain · a / mass_factor`` on the true plant,
    turned by ``thrust_misalignment_deg`` about the body axis ``thrust_misalignment_axis``
    (default (1, 1, 1)/√3, which couples every axis): a thruster-alignment error, fixed in the
    body, so its effect in LVLH changes with the attitude (`dynamics.realised_thrust`). The truth
    is ``true_params`` (`dynamics.Mismatch.params`, the one statement of a perturbed plant).
    ``randomize``: these disturbances drawn anew every episode, {key: (low, high)} or a preset
    name ("mild", "wide"); keys ``mass_factor``, ``inertia_factor`` (per body axis),
    ``thrust_gain`` (per LVLH axis), ``thrust_misalignment_deg`` (range in [0, 180], with an axis
    uniform on the sphere) and ``noise_scale`` (sensor σ = s · `task.SENSOR_NOISE_STD`): see
    `randomization`. A randomised quantity's fixed kwarg must stay at its default. The safety
    filter's noise margins assume the largest σ the ranges allow.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}
    # Read by lerobot-eval (through vector envs' `call`) and written into recorded datasets.
    task = GYM_ID
    task_description = TASK_DESCRIPTION

    def __init__(
        self,
        render_mode: str | None = None,
        dt: float = TASK.dt,
        max_thrust: float | list[float] = TASK.max_thrust,
        max_torque: float | list[float] = TASK.max_torque,
        mass: float = TASK.mass,
        box_size: tuple[float, float, float] = TASK.box_size,
        inertia: list | None = None,
        orbit_radius: float = TASK.orbit_radius,
        inclination_deg: float = TASK.inclination_deg,
        separation_range: tuple[float, float] = TASK.separation_range,
        max_initial_rate: float = TASK.max_initial_rate,
        target_position: tuple[float, float, float] = TASK.target_position,
        target_quaternion: tuple[float, float, float, float] = TASK.target_quaternion,
        position_tol: float = TASK.position_tol,
        velocity_tol: float = TASK.velocity_tol,
        attitude_tol: float = TASK.attitude_tol,
        rate_tol: float = TASK.rate_tol,
        max_distance: float = TASK.max_distance,
        max_speed: float = TASK.max_speed,
        max_rate: float = TASK.max_rate,
        keep_out_radius: float = TASK.keep_out_radius,
        safe_speed: float = TASK.safe_speed,
        safe_speed_slope: float = TASK.safe_speed_slope,
        terminate_on_unsafe_speed: bool = False,
        terminate_on_dock: bool = False,
        success_at_end: bool = False,
        obs_noise_std: float | list[float] = 0.0,
        mass_factor: float = 1.0,
        inertia_factor: float | list[float] = 1.0,
        thrust_gain: float | list[float] = 1.0,
        thrust_misalignment_deg: float = 0.0,
        thrust_misalignment_axis: tuple[float, float, float] = (1.0, 1.0, 1.0),
        randomize: dict | str | None = None,
        safety_filter: str = "none",
        safety_limits: dict | None = None,
        render_size: int = 384,
    ):
        if render_mode is not None:
            checks.choice("render_mode", render_mode, self.metadata["render_modes"])
        self.render_mode = render_mode
        self.render_size = checks.integer("render_size (pixels)", render_size, minimum=64)
        kwargs = locals()  # the task's numbers are validated once, by the task definition
        task = TaskDefinition(**{name: kwargs[name] for name in TaskDefinition.field_names()})
        self.definition = task  # the validated task numbers (`task` is the gym id LeRobot reads)
        self.dt = task.dt
        self.max_thrust, self.max_torque = np.array(task.max_thrust), np.array(task.max_torque)
        self.mass = task.mass
        J = dyn.box_inertia(task.mass, task.box_size) if inertia is None else np.asarray(inertia, dtype=float)
        self.nominal_params = dyn.PlantParams.create(dyn.mean_motion(task.orbit_radius), J)
        self._fixed_plant = (dyn.Mismatch(mass_factor, inertia_factor, thrust_gain, thrust_misalignment_deg,
                                          thrust_misalignment_axis),
                             checks.numbers("obs_noise_std", obs_noise_std, dyn.STATE_DIM, minimum=0, broadcast=True))
        self.randomize = randomization.ranges(randomize)
        randomization.check_fixed(self.randomize, *self._fixed_plant)
        self._use_plant(*self._fixed_plant)

        self.orbit_radius = task.orbit_radius
        self.inclination = math.radians(task.inclination_deg)
        self.target_position = np.array(task.target_position)
        self.target_quaternion = qt = np.array(task.target_quaternion)
        self.tolerances = task.tolerances
        self.max_distance, self.max_speed, self.max_rate = task.max_distance, task.max_speed, task.max_rate
        self.keep_out_radius = task.keep_out_radius
        self.separation_range = task.separation_range
        self.max_initial_rate = task.max_initial_rate
        self.safe_speed, self.safe_speed_slope = task.safe_speed, task.safe_speed_slope
        self.terminate_on_unsafe_speed = checks.boolean("terminate_on_unsafe_speed", terminate_on_unsafe_speed)
        self.terminate_on_dock = checks.boolean("terminate_on_dock", terminate_on_dock)
        self.success_at_end = checks.boolean("success_at_end", success_at_end)
        self._filter = make_filter(safety_filter, self.nominal_params.n, task.keep_out_radius, task.target_position,
                                   task.max_thrust, safety_limits,
                                   randomization.largest_noise(self.randomize, self._fixed_plant[1]))

        limits = np.concatenate([self.max_thrust, self.max_torque])
        self.action_low, self.action_high = -limits, limits
        self.action_space = spaces.Box(-limits.astype(np.float32), limits.astype(np.float32), dtype=np.float32)
        self.observation_space = spaces.Dict(
            {"agent_pos": spaces.Box(-np.inf, np.inf, shape=(dyn.STATE_DIM,), dtype=np.float32)})

        # Hot-path constants as plain floats.
        self._rt = self.target_position.tolist()
        self._qt = qt.tolist()
        self._low, self._high = self.action_low.tolist(), self.action_high.tolist()
        self._state: np.ndarray | None = None
        self._terminal_status: str | None = None
        self._renderer = None

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = options or {}
        if options.get("initial_state") is not None:
            state = self.validate_state(options["initial_state"])
        else:
            state = self.sample_initial_state(self.np_random)
        if options.get("plant") is not None:
            self._use_plant(*self._read_plant(options["plant"]))
        elif self.randomize:
            self._use_plant(*randomization.draw(self.np_random, self.randomize, *self._fixed_plant))
        elif self._mismatch is not self._fixed_plant[0]:  # after an episode on a plant of its own
            self._use_plant(*self._fixed_plant)
        self._state = state
        self._steps = 0
        self._clipped_steps = 0
        self._unsafe_steps = 0
        self._docked_step: int | None = None
        self._terminal_status: str | None = None
        self._positions = [state[:3].copy()]  # the path, for render()
        if self._filter is not None:
            self._filter.reset()
        self._evaluate(state)
        info = self._info("docked" if self._docked else "running")
        info["plant"] = self.plant
        return self._observe(state), info

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        if self._terminal_status is not None:
            raise RuntimeError(f"the episode has ended (status {self._terminal_status!r}); call reset()")
        a = self._check_action(action)
        if self._filter is not None:  # from what the controller saw: the last observation
            a = self._filter.filter(self._measured, a)
        previous = self._state
        state = self._plant.step(previous, a)
        self._state = state
        self._steps += 1
        if self.render_mode is not None:
            self._positions.append(state[:3].copy())
        reward = self._evaluate(state)
        self._collided = self._collided or self._segment_enters_keep_out(previous, state)
        if self._unsafe:
            self._unsafe_steps += 1
        if self._docked and self._docked_step is None:
            self._docked_step = self._steps
        status = self._status()
        terminated = status in ("crashed", "diverged") or (status == "docked" and self.terminate_on_dock)
        if terminated:
            self._terminal_status = status
        info = self._info(status)
        info["applied_action"] = a
        return self._observe(state), reward, terminated, False, info

    # ------------------------------------------------------------------ helpers
    @property
    def state(self) -> np.ndarray:
        """The true (noise-free) float64 state."""
        return self._state.copy()

    @property
    def plant(self) -> dict:
        """This episode's true plant and sensor, as JSON values (what ``info["plant"]`` holds at reset
        and ``reset(options={"plant": ...})`` takes): the `dynamics.Mismatch` fields and
        ``obs_noise_std`` (13 stds, the observation's units)."""
        return {**self._mismatch.as_dict(), "obs_noise_std": self.obs_noise_std.tolist()}

    def plant_params(self, plant: dict) -> dyn.PlantParams:
        """The dynamics of a plant description (`plant`'s keys; those left out keep the fixed kwargs'
        values): a privileged controller's model."""
        return self._read_plant(plant)[0].params(self.nominal_params)

    def _read_plant(self, plant: dict) -> tuple[dyn.Mismatch, np.ndarray]:
        fixed, noise = self._fixed_plant
        if not isinstance(plant, dict):
            raise ValueError(f"plant must be a dict like info['plant'], got {plant!r}")
        keys = [checks.choice("plant key", k, (*fixed.as_dict(), "obs_noise_std")) for k in plant]
        if "obs_noise_std" in keys:
            noise = checks.numbers("plant['obs_noise_std']", plant["obs_noise_std"], dyn.STATE_DIM, minimum=0,
                                   broadcast=True)
        return dyn.Mismatch(**{**fixed.as_dict(), **{k: plant[k] for k in keys if k != "obs_noise_std"}}), noise

    def _use_plant(self, mismatch: dyn.Mismatch, obs_noise_std: np.ndarray) -> None:
        """Fly the true plant `mismatch` makes of the nominal one, seen through `obs_noise_std`."""
        self._mismatch = mismatch
        self.true_params = mismatch.params(self.nominal_params)
        self._plant = dyn.Plant(self.true_params, self.dt)
        self.obs_noise_std = obs_noise_std
        self._noisy = bool(np.any(obs_noise_std > 0))

    def validate_state(self, s) -> np.ndarray:
        """A 13-vector as float64, or ValueError naming the bad field."""
        arr = np.asarray(s, dtype=float)
        if arr.shape != (dyn.STATE_DIM,):
            raise ValueError(f"initial_state must have shape (13,), got {arr.shape}")
        bad = np.flatnonzero(~np.isfinite(arr))
        if bad.size:
            i = int(bad[0])
            raise ValueError(f"initial_state[{i}] ({dyn.STATE_NAMES[i]}) is not finite: {arr[i]!r}")
        qn = float(np.linalg.norm(arr[6:10]))
        if abs(qn - 1) > 1e-3:
            raise ValueError(f"initial_state quaternion (indices 6-9) must be unit, has norm {qn:.6g}")
        arr[6:10] /= qn
        return arr

    def sample_initial_state(self, rng: np.random.Generator) -> np.ndarray:
        """Draw a start state from the paper's distribution (see the class docstring)."""
        r, v = sample_translation(rng, self.orbit_radius, self.inclination, self.separation_range)
        q = rng.standard_normal(4)
        q /= np.linalg.norm(q)
        w = rng.uniform(0.0, self.max_initial_rate, 3)
        return np.concatenate([r, v, q, w])

    def _check_action(self, action) -> np.ndarray:
        a = action.tolist() if isinstance(action, np.ndarray) and action.shape == (dyn.ACTION_DIM,) \
            else np.asarray(action, dtype=float)
        if isinstance(a, np.ndarray):
            if a.shape != (dyn.ACTION_DIM,):
                raise ValueError(f"action must have shape (6,), got {a.shape}")
            a = a.tolist()
        if not math.isfinite(sum(a)):  # one sum is cheaper than six checks on the hot path
            for i, x in enumerate(a):
                if not math.isfinite(x):
                    raise ValueError(f"action[{i}] ({dyn.ACTION_NAMES[i]}) is not finite: {x!r}")
        clipped = [min(max(x, lo), hi) for x, lo, hi in zip(a, self._low, self._high)]
        if clipped != a:
            self._clipped_steps += 1
        return np.array(clipped)

    def _evaluate(self, s: np.ndarray) -> float:
        """Reward terms, docking, divergence and safety flags of the true state; returns reward."""
        x, y, z, vx, vy, vz, qw, qx, qy, qz, wx, wy, wz = s.tolist()
        rt, qt = self._rt, self._qt
        dist = math.sqrt((x - rt[0]) ** 2 + (y - rt[1]) ** 2 + (z - rt[2]) ** 2)
        speed = math.sqrt(vx * vx + vy * vy + vz * vz)
        alpha = 2.0 * math.acos(min(1.0, abs(qw * qt[0] + qx * qt[1] + qy * qt[2] + qz * qt[3])))
        rate = math.sqrt(wx * wx + wy * wy + wz * wz)
        self._terms = (dist, speed, alpha, rate)
        rn = math.sqrt(x * x + y * y + z * z)
        pt, vt, at, wt = self.tolerances
        self._docked = dist <= pt and speed <= vt and alpha <= at and rate <= wt
        self._diverged = rn > self.max_distance or speed > self.max_speed or rate > self.max_rate
        self._collided = rn < self.keep_out_radius
        self._unsafe = speed > self.safe_speed + self.safe_speed_slope * self.nominal_params.n * dist
        return -(dist + speed + alpha * alpha + rate)

    def _segment_enters_keep_out(self, a: np.ndarray, b: np.ndarray) -> bool:
        """Whether the straight path between two samples passes inside the keep-out sphere: at
        speed the deputy moves up to 0.9 m per step, which could skip the 1 m sphere."""
        ax, ay, az = a[:3].tolist()
        dx, dy, dz = (b[:3] - a[:3]).tolist()
        dd = dx * dx + dy * dy + dz * dz
        t = 0.0 if dd == 0.0 else min(1.0, max(0.0, -(ax * dx + ay * dy + az * dz) / dd))
        cx, cy, cz = ax + t * dx, ay + t * dy, az + t * dz
        return cx * cx + cy * cy + cz * cz < self.keep_out_radius ** 2

    def _status(self) -> str:
        if self._collided or (self._unsafe and self.terminate_on_unsafe_speed):
            return "crashed"
        if self._diverged:
            return "diverged"
        return "docked" if self._docked else "running"

    def _observe(self, s: np.ndarray) -> dict[str, np.ndarray]:
        if self._noisy:
            s = s + self.obs_noise_std * self.np_random.standard_normal(dyn.STATE_DIM)
            s[6:10] /= np.linalg.norm(s[6:10])
        observed = s.astype(np.float32)
        if self._filter is not None:
            self._measured = observed.astype(float)
        return {"agent_pos": observed}

    def _info(self, status: str) -> dict[str, Any]:
        dist, speed, alpha, rate = self._terms
        return {
            "is_success": self._docked,
            "status": status,
            "reward_terms": {"position": -dist, "velocity": -speed, "attitude": -alpha * alpha, "rate": -rate},
            "attitude_error": alpha,
            "unsafe_speed": self._unsafe,
            "unsafe_speed_steps": self._unsafe_steps,
            "clipped_action_steps": self._clipped_steps,
            # An int in every env (−1 until docked): vector envs stack info values per key.
            "docked_step": -1 if self._docked_step is None else self._docked_step,
            "filter_event": "pass" if self._filter is None else self._filter.last_event,
            "filter_interventions": 0 if self._filter is None else self._filter.interventions,
            "filter_backups": 0 if self._filter is None else self._filter.backups,
        }

    # ------------------------------------------------------------------ rendering
    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if self._renderer is None:
            from .render import ApproachRenderer

            self._renderer = ApproachRenderer(self.target_position, self.keep_out_radius, self.render_size)
        return self._renderer.draw(self._positions, self._state[6:10], self._steps * self.dt)

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


class EpisodeEndInfo(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """What only the end of an episode can say, applied outside gymnasium's ``TimeLimit`` by the
    registration (the inner env cannot see the horizon ``gym.make(max_episode_steps=...)`` sets):
    a truncated, still-running episode gets status ``timeout``; with the env's
    ``success_at_end``, ``info["is_success"]`` is false on every step but the last, so tools
    that count success at any step (lerobot-eval) judge the final state.
    """

    def __init__(self, env: gym.Env):
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.Wrapper.__init__(self, env)

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        if self.env.unwrapped.success_at_end:
            info["is_success"] = False
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if truncated and not terminated and info["status"] == "running":
            info["status"] = "timeout"
        if self.env.unwrapped.success_at_end and not (terminated or truncated):
            info["is_success"] = False
        return obs, reward, terminated, truncated, info
