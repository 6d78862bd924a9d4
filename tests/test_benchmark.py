"""ilsrd-benchmark on a tiny run: table, JSON and figures, metrics equal to the metrics module's."""

import json
import subprocess

import gymnasium as gym
import numpy as np
import pytest

import lerobot_ilsrd  # noqa: F401
from lerobot_ilsrd.benchmark import run as bench
from lerobot_ilsrd.benchmark.protocols import make_protocol
from lerobot_ilsrd.envs import metrics
from lerobot_ilsrd.envs.rollout import rollout, rollout_batch
from lerobot_ilsrd.controllers.policy import PolicyController


def test_tiny_benchmark_writes_table_json_figures_and_resumes(checkpoint, tmp_path, capsys):
    out = tmp_path / "bench"
    argv = ["--controllers", "pd,ilsrd", "--checkpoint", f"ilsrd={checkpoint}", "--protocols", "paper,disturbed",
            "--initial-states", "1", "--runs", "1", "--episode-steps", "60", "--output-dir", str(out)]
    bench.main(argv)
    report = (out / "report.md").read_text()
    assert "| PD |" in report and "| IL-SRD |" in report and "ATTP" in report
    assert (out / "fig_paper.png").stat().st_size > 10_000 and (out / "fig_disturbed.png").is_file()
    results = json.loads((out / "results.json").read_text())
    assert len(results["episodes"]) == 4
    task = metrics.DockingTask.from_env(gym.make("SpacecraftDocking-v0"))
    for row in results["episodes"]:
        traj = np.load(out / row["trajectory"])
        assert len(traj["actions"]) == 60
        expected = metrics.episode_metrics(traj["states"], traj["actions"], task)
        assert row["metrics"] == json.loads(json.dumps(expected))
    paper = make_protocol("paper", initial_states=1, runs=1)
    assert results["episodes"][0]["initial_state"] == list(paper.episodes[0].initial_state)
    lines = (out / "episodes.jsonl").read_text().count("\n")
    bench.main(argv)  # resumed: nothing is run again
    assert (out / "episodes.jsonl").read_text().count("\n") == lines


def test_batched_policy_rollout_equals_one_env_at_a_time(checkpoint):
    controller = PolicyController(checkpoint)
    starts = [{"seed": 3, "options": None}, {"seed": 4, "options": None}]
    envs = [gym.make("SpacecraftDocking-v0", max_episode_steps=30) for _ in starts]
    batched = rollout_batch(envs, controller, starts)
    for start, traj in zip(starts, batched):
        single = rollout(gym.make("SpacecraftDocking-v0", max_episode_steps=30), controller, **start)
        assert np.allclose(single.actions, traj.actions, atol=1e-5) and single.status == traj.status


def test_workers_give_the_same_episodes_as_one_process(tmp_path):
    """MPC episodes over 2 spawned workers: the same rows (metrics, status, trajectories) as in one process."""
    common = ["--controllers", "mpc,pd", "--protocols", "heldout", "--episodes", "3", "--episode-steps", "40"]
    bench.main([*common, "--output-dir", str(tmp_path / "one")])
    bench.main([*common, "--workers", "2", "--output-dir", str(tmp_path / "two")])
    one, two = (json.loads((tmp_path / d / "results.json").read_text())["episodes"] for d in ("one", "two"))
    assert [r["key"] for r in one] == [r["key"] for r in two] and len(one) == 6
    for a, b in zip(one, two):
        assert a["metrics"] == b["metrics"] and a["status"] == b["status"]
        np.testing.assert_array_equal(np.load(tmp_path / "one" / a["trajectory"])["actions"],
                                      np.load(tmp_path / "two" / b["trajectory"])["actions"])


@pytest.mark.parametrize("argv, match", [
    (["--controllers", "mpc,foo"], "unknown controller 'foo'"),
    (["--controllers", "ilsrd"], "needs --checkpoint ilsrd=PATH"),
    (["--protocols", "lunar"], "unknown protocol 'lunar'"),
    (["--checkpoint", "ilsrd=/nonexistent"], "does not exist"),
    (["--runs", "0"], "--runs must be >= 1"),
    (["--workers", "0"], "--workers must be >= 1"),
])
def test_bad_arguments_are_clear_errors(argv, match, capsys):
    with pytest.raises(SystemExit):
        bench.parse_args(argv)
    assert match in capsys.readouterr().err


def test_ablation_trains_and_scores_a_variant(tiny_dataset, tmp_path):
    from conftest import BIN, ENV, REPO, run

    out = tmp_path / "abl"
    run([BIN / "ilsrd-ablation", "--dataset-root", tiny_dataset, "--repo-id", REPO, "--variants",
         "Zero Initial Target", "--steps", "2", "--initial-states", "1", "--episode-steps", "30",
         "--output-dir", out], cwd=tmp_path)  # the default config is found outside the checkout
    text = (out / "ablation.md").read_text()
    assert "| Zero Initial Target |" in text
    cfg = json.loads((out / "zero_initial_target" / "train" / "checkpoints" / "last" / "pretrained_model"
                      / "config.json").read_text())
    assert cfg["decoder_target"] == "zero"
    argv = [BIN / "ilsrd-ablation", "--dataset-root", tiny_dataset, "--repo-id", REPO, "--variants",
            "Zero Initial Target", "--steps", "3", "--initial-states", "1", "--episode-steps", "30", "--output-dir", out]
    again = subprocess.run([str(a) for a in argv], cwd=tmp_path, env=ENV, capture_output=True,
                           text=True, timeout=300)
    assert again.returncode != 0 and "trained with other steps" in again.stderr  # never mixed with the 2-step one
