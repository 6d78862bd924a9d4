"""Which visited states DAgger labels: every k-th, plus (``--near-port``) the last metres of an
approach before it docks and (``--near-chief``) fast approaches on the chief, and how
ilsrd-ablation passes the first on."""

import argparse

import numpy as np
import pytest

from lerobot_ilsrd.benchmark import ablation, collisions
from lerobot_ilsrd.envs.docking_env import SpacecraftDockingEnv
from lerobot_ilsrd.envs.dynamics import Plant
from lerobot_ilsrd.envs.rollout import Trajectory
from lerobot_ilsrd.workflows import dagger

PORT = np.array([0.5, 1.26, 0.5])


def approach(speed: float, start: float, steps: int, status: str = "truncated", docked_step=None) -> Trajectory:
    """A straight-line approach along +x towards the port at `speed` m/step from `start` m away."""
    d = np.maximum(start - speed * np.arange(steps + 1), 0.0)
    states = np.zeros((steps + 1, 13))
    states[:, :3] = PORT + d[:, None] * np.array([1.0, 0.0, 0.0])
    return Trajectory(states, states, np.zeros((steps, 6)), np.zeros(steps), status, docked_step)


def test_every_kth_state_and_nothing_more_without_near_port():
    assert dagger.labelled_steps(approach(0.1, 20.0, 100), PORT, 25) == [0, 25, 50, 75, 100]


def test_near_port_labels_densely_inside_the_radius_until_docked():
    # 0.1 m/step from 20 m: inside 4.95 m from step 151; docked at step 190.
    steps = dagger.labelled_steps(approach(0.1, 20.0, 300, docked_step=190), PORT, 100, (4.95, 10))
    assert steps == [0, 100, 160, 170, 180, 200, 300]


def test_the_terminal_state_of_a_crash_is_not_labelled():
    crash = approach(0.1, 3.0, 30, status="crashed")  # the last state (d = 0) inside the radius, on a multiple
    assert dagger.labelled_steps(crash, PORT, 10, (5.0, 5)) == [0, 5, 10, 15, 20, 25]


def head_on(closing: float, start: float, steps: int, status: str = "truncated", docked_step=None) -> Trajectory:
    """A straight run along +x at the chief's centre: `closing` m/s, 0.1 s steps, from `start` m."""
    states = np.zeros((steps + 1, 13))
    states[:, 0] = start - closing * 0.1 * np.arange(steps + 1)
    states[:, 3] = -closing
    states[:, 6] = 1.0
    return Trajectory(states, states, np.zeros((steps, 6)), np.zeros(steps), status, docked_step)


def test_stopping_deceleration_stops_the_real_plant_at_the_keep_out_sphere():
    # Oracle: the env's own RK4 plant braking at that constant deceleration along r̂ comes to rest
    # at the sphere (the CW terms over these 10 s move it by millimetres).
    start = head_on(1.0, 6.0, 0).states[0]
    need = collisions.stopping_deceleration(start[None], keep_out_radius=1.0)[0]
    assert need == pytest.approx(1.0 / (2 * 5.0))
    plant = Plant(SpacecraftDockingEnv().nominal_params, 0.1)
    s, closest = start, np.inf
    while s[3] < 0:
        s = plant.step(s, np.array([need, 0, 0, 0, 0, 0]))
        closest = min(closest, np.linalg.norm(s[:3]))
    assert closest == pytest.approx(1.0, abs=0.02)
    assert collisions.stopping_deceleration(head_on(-1.0, 6.0, 0).states)[0] == 0.0  # opening: nothing to stop


def test_near_chief_labels_the_fast_approach_until_docked():
    # 1 m/s from 20 m: stopping short of R = 1 m takes > 0.1 N/kg once within 6 m, from step 141.
    fast = head_on(1.0, 20.0, 180)
    assert dagger.labelled_steps(fast, PORT, 100, near_chief=(0.1, 10), keep_out_radius=1.0) == \
        [0, 100, 150, 160, 170, 180]
    docked = head_on(1.0, 20.0, 180, docked_step=165)
    assert dagger.labelled_steps(docked, PORT, 100, near_chief=(0.1, 10), keep_out_radius=1.0) == \
        [0, 100, 150, 160]
    slow = head_on(0.3, 20.0, 600)  # 0.09 m/s² at the sphere's 0.5 m: never more than 0.1
    assert dagger.labelled_steps(slow, PORT, 100, near_chief=(0.1, 10), keep_out_radius=1.0) == list(range(0, 601, 100))


@pytest.mark.parametrize("option", [{"near_port": [5.0, 10]}, {"near_chief": [0.08, 10]}])
def test_extra_labels_take_their_own_segment_keys(option):
    visits = [dagger.Visit(500_000, 0, np.zeros(13), None)]
    base = argparse.Namespace(rollout_steps=40, label_every=20, segment_steps=10)
    extra = argparse.Namespace(**vars(base), **option)
    assert dagger.segment_jobs(visits, 1, "0" * 16, extra)[0].key != dagger.segment_jobs(visits, 1, "0" * 16, base)[0].key


@pytest.mark.parametrize("flag, value, match", [
    ("--near-port", ["0", "10"], "--near-port RADIUS must be finite and > 0 (m), got 0.0"),
    ("--near-port", ["nan", "10"], "--near-port RADIUS must be finite and > 0 (m), got nan"),
    ("--near-port", ["5", "2.5"], "--near-port STEPS must be an integer >= 1, got 2.5"),
    ("--near-port", ["5", "0"], "--near-port STEPS must be an integer >= 1, got 0.0"),
    ("--near-chief", ["-0.1", "10"], "--near-chief BRAKING must be finite and > 0 (N/kg), got -0.1"),
    ("--near-chief", ["inf", "10"], "--near-chief BRAKING must be finite and > 0 (N/kg), got inf"),
    ("--near-chief", ["0.08", "0"], "--near-chief STEPS must be an integer >= 1, got 0.0"),
])
def test_bad_extra_labels_are_refused_naming_them(flag, value, match, tiny_dataset, checkpoint, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        dagger.main(["--dataset-root", str(tiny_dataset), "--policy-path", str(checkpoint),
                     "--output-dir", str(tmp_path / "out"), flag, *value])
    assert e.value.code == 2 and match in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_ablation_passes_near_port_to_its_dagger_runs_and_keeps_older_settings(tiny_dataset, tmp_path, capsys):
    base = ["--dataset-root", str(tiny_dataset), "--output-dir", str(tmp_path / "abl")]
    plain = ablation.parse_args(base)
    assert "near_port" not in plain.recipe  # runs from before the flag resume with the same settings
    assert "--near-port" not in ablation.dagger_command(tmp_path / "ds", tmp_path / "ck", tmp_path / "d", plain)
    near = ablation.parse_args([*base, "--dagger-near-port", "5", "10"])
    assert near.recipe["near_port"] == [5.0, 10]
    cmd = ablation.dagger_command(tmp_path / "ds", tmp_path / "ck", tmp_path / "d", near)
    assert cmd[cmd.index("--near-port") + 1:][:2] == ["5.0", "10"]
    with pytest.raises(SystemExit):
        ablation.parse_args([*base, "--dagger-near-port", "-1", "10"])
    assert "--dagger-near-port needs RADIUS > 0 (m) and an integer STEPS >= 1, got -1.0 10.0" in capsys.readouterr().err
