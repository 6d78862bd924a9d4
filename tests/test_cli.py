"""The real LeRobot CLIs on tiny data: lerobot-train --policy.type=ilsrd, lerobot-eval, ilsrd-dagger."""

import json
import shutil

from lerobot_ilsrd.dataset_tools import record as rec
from lerobot_ilsrd.workflows import dagger

from conftest import BIN, REPO, run


def test_lerobot_train_writes_an_ilsrd_checkpoint(checkpoint):
    assert (checkpoint / "model.safetensors").is_file() and (checkpoint / "policy_postprocessor.json").is_file()
    assert json.loads((checkpoint / "config.json").read_text())["type"] == "ilsrd"


def test_lerobot_eval_runs_the_checkpoint_in_the_env_behind_the_safety_filter(checkpoint, tmp_path):
    run([BIN / "lerobot-eval", f"--policy.path={checkpoint}", "--env.type=spacecraft_docking",
         "--env.safety_filter=asif", "--env.episode_length=20", "--eval.n_episodes=2", "--eval.batch_size=2", "--policy.device=cpu",
         f"--output_dir={tmp_path / 'eval'}"], tmp_path)
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 2 and list((tmp_path / "eval" / "videos").rglob("*.mp4"))


def test_dagger_round_labels_visited_states_and_fine_tunes(checkpoint, tiny_dataset, tmp_path):
    root = tmp_path / "ds"
    shutil.copytree(tiny_dataset, root)
    run([BIN / "ilsrd-dagger", "--dataset-root", root, "--repo-id", REPO, "--policy-path", checkpoint,
         "--rounds", "1", "--rollouts", "1", "--rollout-steps", "40", "--label-every", "20", "--segment-steps", "10",
         "--train-steps", "2", "--batch-size", "4", "--eval-episodes", "1", "--eval-steps", "20", "--decay-lr", "1e-5",
         "--output-dir", tmp_path / "dagger"], tmp_path)
    history = json.loads((tmp_path / "dagger" / "dagger.json").read_text())["rounds"]
    final = dagger.final_checkpoint(tmp_path / "dagger")
    assert final == tmp_path / "dagger" / "round_01" / "checkpoints" / "last" / "pretrained_model"
    config = json.loads((final / "config.json").read_text())
    assert config["scheduler_decay_lr"] == 1e-5  # the fine-tune decayed its rate
    assert [h["round"] for h in history] == [0, 1] and history[1]["segments"] == 3  # states 0, 20, 40
    episodes = rec.recorded_episodes(root)
    assert len(episodes) == 5 and episodes[-1]["key"].startswith("dagger-r01") and episodes[-1]["length"] == 10
    assert (final / "model.safetensors").is_file()
