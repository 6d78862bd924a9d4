"""ilsrd-dagger reruns: a killed run resumes round by round, finished rounds are reused, other
settings are refused, a moved output dir resumes, and a new policy's rollouts are labelled anew."""

import json
import os
import shutil
import signal
import subprocess
import time

import pytest

from lerobot_ilsrd.workflows import dagger
from lerobot_ilsrd.dataset_tools import record as rec
from lerobot_ilsrd.dataset_tools.provenance import checkpoint_digest

from conftest import BIN, ENV, REPO, run
from test_faults_benchmark import checkpoint_copy

TINY = ["--repo-id", REPO, "--rollouts", "1", "--rollout-steps", "40", "--label-every", "20", "--segment-steps", "10",
        "--train-steps", "2", "--batch-size", "4", "--num-workers", "0"]
EVAL = ["--eval-episodes", "1", "--eval-steps", "20"]


def argv(root, policy, out, *extra) -> list:
    return ["--dataset-root", root, "--policy-path", policy, "--output-dir", out, *TINY, *extra]


def rounds(out) -> list[dict]:
    return json.loads((out / "dagger.json").read_text())["rounds"]


def segment_keys(root, prefix: str) -> list[str]:
    return [e["key"] for e in rec.recorded_episodes(root) if e["key"].startswith(prefix)]


def kill_in_training(cmd: list[str], round_dir, cwd) -> None:
    """Start the CLI and SIGKILL it with its lerobot-train as soon as `round_dir` appears (the
    round's segments are labelled by then)."""
    proc = subprocess.Popen(cmd, env=ENV, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    while not round_dir.exists() and proc.poll() is None:
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert round_dir.exists(), f"the run ended (status {proc.returncode}) before training"


def refusal(args, capsys) -> str:
    with pytest.raises(SystemExit) as e:
        dagger.main([str(a) for a in args])
    assert e.value.code == 2
    return capsys.readouterr().err


@pytest.fixture(scope="module")
def finished(checkpoint, tiny_dataset, tmp_path_factory):
    """A finished `--rounds 1` run (its dataset, output dir and dagger.json rounds), which both
    tests continue (each asserts only what its own commands change)."""
    tmp = tmp_path_factory.mktemp("dagger")
    dataset, out = tmp / "ds", tmp / "dagger"
    shutil.copytree(tiny_dataset, dataset)
    run([BIN / "ilsrd-dagger", *argv(dataset, checkpoint, out, "--rounds", "1", *EVAL)], tmp)
    return dataset, out, rounds(out)


def test_rounds_resume_one_by_one_and_a_killed_round_is_trained_again(checkpoint, finished, tmp_path, capsys):
    dataset, out, done = finished
    assert [r["round"] for r in done] == [0, 1] and done[1]["start"] == checkpoint_digest(checkpoint)
    weights = out / "round_01" / dagger.FINAL_CHECKPOINT / "model.safetensors"
    mtime, round_1_keys = weights.stat().st_mtime_ns, segment_keys(dataset, "dagger-r01")

    two = [str(BIN / "ilsrd-dagger"), *map(str, argv(dataset, checkpoint, out, "--rounds", "2", *EVAL))]
    kill_in_training(two, out / "round_02", tmp_path)
    assert rounds(out) == done

    resumed = run(two, tmp_path).stdout
    assert "round 1: done before" in resumed and "round 2: removing" in resumed
    assert "round 2: 3 expert segments (0 new)" in resumed  # labelled before the kill
    assert rounds(out)[:2] == done and weights.stat().st_mtime_ns == mtime
    assert segment_keys(dataset, "dagger-r01") == round_1_keys
    assert [r["start"] for r in rounds(out)[2:]] == [done[1]["digest"]]
    round_2_keys = segment_keys(dataset, "dagger-r02")
    assert len(round_2_keys) == 3 and all(f"-p{done[1]['digest'][:8]}-" in k for k in round_2_keys)

    err = refusal([*two[1:], "--train-steps", "3"], capsys)
    assert "holds a run with other settings: --train-steps 3 (that run: 2)" in err


def test_a_new_policy_labels_new_segments(checkpoint, finished, tmp_path, capsys):
    dataset, out, _ = finished
    other = checkpoint_copy(checkpoint, tmp_path / "other", weight_scale=1.1)
    err = refusal(argv(dataset, other, out, "--rounds", "1", *EVAL), capsys)
    assert f"--policy-path {other} (that run: {checkpoint}, other weights)" in err

    before = len(rec.recorded_episodes(dataset))
    second = run([BIN / "ilsrd-dagger", *argv(dataset, other, tmp_path / "b")], tmp_path).stdout
    assert f"round 1: 3 expert segments (3 new), dataset has {before + 3} episodes" in second
    new = [k for k in segment_keys(dataset, "dagger-r01") if f"-p{checkpoint_digest(other)[:8]}-" in k]
    assert len(new) == 3


def test_the_output_dir_moves_alone_or_with_its_dataset_and_a_moved_dataset_alone_is_refused(
        checkpoint, finished, tmp_path, capsys):
    dataset, out, _ = finished
    both = tmp_path / "both"
    shutil.copytree(dataset, both / "ds")
    shutil.copytree(out, both / "dagger")
    again = [str(a) for a in argv(both / "ds", checkpoint, both / "dagger", "--rounds", "1", *EVAL)]
    dagger.main(again)  # moved together
    assert "round 1: done before" in capsys.readouterr().out
    final = dagger.final_checkpoint(both / "dagger")  # round 1's or, after the test above, round 2's
    assert final.is_relative_to(both / "dagger") and (final / "model.safetensors").is_file()
    alone = tmp_path / "alone"
    shutil.copytree(out, alone)
    dagger.main([str(a) for a in argv(dataset, checkpoint, alone, "--rounds", "1", *EVAL)])  # the dataset stayed
    assert "round 1: done before" in capsys.readouterr().out
    err = refusal(argv(both / "ds", checkpoint, alone, "--rounds", "1", *EVAL), capsys)
    assert f"other settings: --dataset-root {both / 'ds'} (that run: {dataset.resolve()})" in err


@pytest.mark.parametrize("flag, value, match", [
    ("--rounds", "0", "--rounds must be >= 1, got 0"), ("--seed", "-1", "--seed must be >= 0, got -1"),
    ("--num-workers", "-2", "--num-workers must be >= 0, got -2"),
    ("--policy-path", "/nonexistent", "--policy-path /nonexistent is not a pretrained_model folder"),
    ("--decay-lr", "nan", "--decay-lr must be finite and >= 0, got nan"),
    ("--dart-sigma", "2", "--dart-sigma must be in [0, 1] (a fraction of the action bound), got 2.0"),
    ("--randomize", "mass_factor=1.2:0.8", "--randomize: randomize['mass_factor'] must be a range (low, high)"),
    ("--expert", "privileged", "--expert: invalid choice: 'privileged'"),
])
def test_bad_arguments_are_clear_errors(flag, value, match, tiny_dataset, checkpoint, tmp_path, capsys):
    args = {"--dataset-root": tiny_dataset, "--policy-path": checkpoint, "--output-dir": tmp_path / "out", flag: value}
    assert match in refusal([x for kv in args.items() for x in kv], capsys)
    assert not (tmp_path / "out").exists()
