"""The run-time assurance filter (`envs.safety`): the guarantee on constructed cases, the QP
against its closed form, untouched safe commands, counted backups, bad settings, the CLIs."""

import json
import math

import gymnasium as gym
import numpy as np
import pytest

import lerobot_ilsrd  # noqa: F401
from lerobot_ilsrd.benchmark import run as bench
from lerobot_ilsrd.benchmark.protocols import SENSOR_NOISE_STD
from lerobot_ilsrd.controllers.ram import RamController
from lerobot_ilsrd.dataset_tools import seeds
from lerobot_ilsrd.dataset_tools.mpc import MPCExpert
from lerobot_ilsrd.envs import dynamics as dyn
from lerobot_ilsrd.envs.checks import ConfigFieldError
from lerobot_ilsrd.envs.lerobot_env import SpacecraftDockingEnvConfig
from lerobot_ilsrd.envs.rollout import rollout
from lerobot_ilsrd.envs.safety import SafetyLimits, make_filter
from lerobot_ilsrd.envs.task import TASK

KEEP_OUT = TASK.keep_out_radius


def nominal_filter(**limits):
    return make_filter("asif", dyn.mean_motion(TASK.orbit_radius), KEEP_OUT, TASK.target_position, TASK.max_thrust,
                       limits)


def safe_starts(count, seed=0):
    """Start states 2-40 m out, moving at up to ~0.5 m/s, all inside the filter's safe set."""
    rng = np.random.default_rng(seed)
    f = nominal_filter()
    starts = []
    while len(starts) < count:
        direction = rng.standard_normal(3)
        p = rng.uniform(2.0, 40.0) * direction / np.linalg.norm(direction)
        q = rng.standard_normal(4)
        s = np.r_[p, 0.3 * rng.standard_normal(3), q / np.linalg.norm(q), rng.uniform(-0.2, 0.2, 3)]
        A, b = f.constraint_rows(s)
        if np.all(A @ np.zeros(3) <= b):  # zero thrust keeps both barriers from falling too fast
            starts.append(s)
    return starts


@pytest.mark.parametrize("noise_scale", [0.0, 1.0])
def test_a_controller_aimed_at_the_chief_never_enters_the_sphere_with_the_filter(noise_scale):
    """20 starts; without the filter every episode ends in the chief, with it none comes within
    the keep-out radius, under exact measurements and under the disturbed protocol's noise."""
    noise = [noise_scale * s for s in SENSOR_NOISE_STD]
    starts = safe_starts(20)
    for mode in ("none", "asif"):
        env = gym.make("SpacecraftDocking-v0", safety_filter=mode, obs_noise_std=noise, max_episode_steps=600)
        for k, s in enumerate(starts):
            traj = rollout(env, RamController(), seed=k, options={"initial_state": s})
            closest = np.linalg.norm(traj.states[:, :3], axis=1).min()
            if mode == "none":
                assert traj.status == "crashed", (k, traj.status)
            else:
                assert traj.status == "timeout" and closest > KEEP_OUT, (k, traj.status, closest)
                assert traj.filter_interventions > 0
                assert np.all(np.abs(traj.actions[:, :3]) <= 0.2 + 1e-12)  # within the actuator limits
                np.testing.assert_array_equal(traj.actions[:, 3:], np.tile([1.0, -1.0, 0.5], (len(traj.actions), 1)))


def test_mpc_docks_untouched_behind_the_filter():
    """The MPC's nominal episode passes through the filter without a single edit: the same
    trajectory, docked."""
    runs = {}
    for mode in ("none", "asif"):
        env = gym.make("SpacecraftDocking-v0", safety_filter=mode, terminate_on_dock=True)
        runs[mode] = rollout(env, MPCExpert.from_env(env), seed=seeds.first("validation"))
    assert runs["asif"].status == "docked" and runs["asif"].filter_interventions == 0
    np.testing.assert_array_equal(runs["asif"].states, runs["none"].states)


def test_an_edit_is_the_least_squares_projection_onto_the_violated_row():
    """Inward at 0.45 m/s, 3 m from the chief on the side away from the port, thrusting inwards:
    the keep-out row alone binds, so the safe thrust is the command's projection onto its
    half-space (the closed form), and with it ḣ₁ = −γh₁ on the nominal model."""
    f = nominal_filter()
    s = np.r_[0.0, -3.0, 0.0, 0.0, 0.45, 0.0, 1, 0, 0, 0, 0, 0, 0]
    command = np.r_[0.01, 0.15, 0.02, 0.3, 0.0, -0.1]
    (a1, a2), (b1, b2) = f.constraint_rows(s)
    assert a1 @ command[:3] > b1 and a2 @ command[:3] <= b2
    projected = command[:3] - (a1 @ command[:3] - b1) / (a1 @ a1) * a1
    out = f.filter(s, command)
    np.testing.assert_allclose(out[:3], projected, atol=1e-9)
    np.testing.assert_array_equal(out[3:], command[3:])
    assert f.last_event == "edit" and f.interventions == 1 and f.backups == 0
    # ḣ₁ on the nominal model with that thrust, against −γ·h₁, by finite differences of h₁ along the flow
    lim = f.limits
    n = dyn.mean_motion(TASK.orbit_radius)

    def h1(state):
        rho = np.linalg.norm(state[:3])
        return math.sqrt(2 * lim.braking_accel * (rho - f.radius)) + state[:3] @ state[3:6] / rho

    eps = 1e-6
    ds = np.array(dyn.state_derivative(s, np.r_[out[:3], 0, 0, 0], dyn.PlantParams.create(n, np.eye(3))))
    h_dot = (h1(s + eps * ds) - h1(s - eps * ds)) / (2 * eps)
    assert h_dot == pytest.approx(-lim.keep_out_gain * h1(s), abs=1e-6)


def test_a_safe_command_is_returned_untouched():
    f = nominal_filter()
    s = np.r_[30.0, 20.0, -5.0, -0.1, -0.05, 0.02, 1, 0, 0, 0, 0.1, 0, 0]
    command = np.r_[0.05, -0.02, 0.0, 1.0, 2.0, 3.0]
    assert f.filter(s, command) is command and f.last_event == "pass" and f.interventions == 0


@pytest.mark.parametrize("state, why", [
    (np.r_[0.0, 1.3, 0.0, 0.0, -1.0, 0.0, 1, 0, 0, 0, 0, 0, 0], "too fast to brake within the box"),
    (np.r_[0.0, 1.02, 0.0, 0.0, 0.0, 0.0, 1, 0, 0, 0, 0, 0, 0], "inside the inflated sphere"),
])
def test_an_unsolvable_step_flies_the_backup_and_is_counted(state, why):
    env = gym.make("SpacecraftDocking-v0", safety_filter="asif")
    env.reset(seed=0, options={"initial_state": state})
    _, _, _, _, info = env.step(np.zeros(6, dtype=np.float32))
    assert info["filter_event"] == "backup" and info["filter_backups"] == 1 and info["filter_interventions"] == 1, why
    np.testing.assert_allclose(info["applied_action"][:3], [0.0, 0.2, 0.0])  # full radial push, outwards


def test_sensor_noise_inflates_the_margins():
    plain = nominal_filter()
    noisy = make_filter("asif", plain.n, KEEP_OUT, TASK.target_position, TASK.max_thrust,
                        sensor_std=[0.01] * 3 + [0.001] * 3 + [0] * 7)
    k = SafetyLimits().noise_sigmas
    assert noisy.radius == pytest.approx(plain.radius + k * 0.01) and noisy.speed_margin == pytest.approx(k * 0.001)


@pytest.mark.parametrize("kwargs, match", [
    ({"safety_filter": "simplexx"}, "safety_filter must be one of"),
    ({"safety_filter": "asif", "safety_limits": {"braking_accel": -1.0}}, "safety_limits.braking_accel"),
    ({"safety_filter": "asif", "safety_limits": {"braking_accel": math.nan}}, "safety_limits.braking_accel"),
    ({"safety_filter": "asif", "safety_limits": {"brake": 0.1}}, r"unknown field\(s\) \['brake'\]"),
    ({"safety_filter": "asif", "safety_limits": {"keep_out_margin": 0.5}}, "puts the port inside"),
])
def test_bad_filter_settings_are_named(kwargs, match):
    with pytest.raises(ValueError, match=match):
        gym.make("SpacecraftDocking-v0", **kwargs)


def test_lerobot_env_config_passes_and_checks_the_filter():
    assert SpacecraftDockingEnvConfig(safety_filter="asif").gym_kwargs["safety_filter"] == "asif"
    with pytest.raises(ConfigFieldError, match="safety_filter"):
        SpacecraftDockingEnvConfig(safety_filter="on")


def test_benchmark_runs_each_controller_with_and_without_the_filter(tmp_path):
    out = tmp_path / "bench"
    bench.main(["--controllers", "pd", "--protocols", "heldout", "--episodes", "2", "--episode-steps", "30",
                "--safety-filter", "none,asif", "--output-dir", str(out)])
    report = (out / "report.md").read_text()
    assert "| PD |" in report and "| PD + ASIF |" in report and "| collisions |" in report
    rows = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert sorted(r["env_kwargs"].get("safety_filter", "none") for r in rows) == ["asif", "asif", "none", "none"]
    for r in rows:
        assert {"collided", "filter_interventions", "filter_backups"} <= set(r["metrics"])
