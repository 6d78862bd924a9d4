"""An ensemble of trained policies: its command is its members' mean, step by step in closed loop;
its folder is one checkpoint for the registry, the digest and ilsrd-benchmark; bad ones are refused."""

import json
import shutil

import gymnasium as gym
import numpy as np
import pytest
from safetensors.numpy import load_file, save_file

import lerobot_ilsrd  # noqa: F401
from lerobot_ilsrd.benchmark import run as bench
from lerobot_ilsrd.controllers import ensemble
from lerobot_ilsrd.controllers.policy import PolicyController
from lerobot_ilsrd.controllers.registry import checkpoint_type, make_controller, parse_checkpoints
from lerobot_ilsrd.dataset_tools.provenance import checkpoint_digest
from lerobot_ilsrd.envs.rollout import rollout_batch


@pytest.fixture(scope="module")
def two_members(checkpoint, tmp_path_factory):
    """The tiny checkpoint and a copy with every weight perturbed: two members that act differently."""
    other = tmp_path_factory.mktemp("member") / "pretrained_model"
    shutil.copytree(checkpoint, other)
    rng = np.random.default_rng(0)
    weights = load_file(other / "model.safetensors")
    save_file({k: (v + 0.05 * rng.standard_normal(v.shape)).astype(v.dtype) if v.dtype.kind == "f" else v
               for k, v in weights.items()}, other / "model.safetensors")
    return [checkpoint, other]


def test_ensemble_commands_its_members_mean_in_closed_loop(two_members, tmp_path):
    out = ensemble.write_ensemble(tmp_path / "ens", two_members)
    assert checkpoint_type(out) == "ilsrd_ensemble" and ensemble.members(out) == [out / "member_0", out / "member_1"]
    assert parse_checkpoints([f"ilsrd_ensemble={out}"], ["ilsrd_ensemble"]) == {"ilsrd_ensemble": out}
    env = gym.make("SpacecraftDocking-v0", max_episode_steps=40)
    controller = make_controller("ilsrd_ensemble", env, out)
    starts = [{"seed": 3, "options": None}, {"seed": 4, "options": None}]
    trajs = rollout_batch([gym.make("SpacecraftDocking-v0", max_episode_steps=40) for _ in starts], controller, starts)
    # Each member replayed alone on the observations the ensemble flew on (each keeps its own aggregation).
    observations = np.stack([t.observations[:40] for t in trajs], axis=1)  # (T, 2 envs, 13)
    replayed = []
    for member in two_members:
        c = PolicyController(member)
        c.reset()
        replayed.append(np.stack([c.act_batch(obs) for obs in observations]))
    member_actions = np.stack(replayed)  # (2 members, T, 2 envs, 6)
    flown = np.stack([t.actions for t in trajs], axis=1)
    assert np.abs(member_actions[0] - member_actions[1]).max() > 1e-3  # the members do differ
    np.testing.assert_allclose(flown, member_actions.mean(axis=0), atol=1e-6)


def test_ensemble_digest_follows_its_members_and_survives_a_copy(two_members, tmp_path):
    a = ensemble.write_ensemble(tmp_path / "a", two_members)
    b = ensemble.write_ensemble(tmp_path / "b", two_members[::-1])
    copy = tmp_path / "copy"
    shutil.copytree(a, copy)
    assert checkpoint_digest(a) == checkpoint_digest(copy) != checkpoint_digest(b)
    assert checkpoint_digest(a) not in {checkpoint_digest(m) for m in two_members}


def test_ilsrd_benchmark_flies_an_ensemble(two_members, tmp_path):
    out = ensemble.write_ensemble(tmp_path / "ens", two_members)
    bench.main(["--controllers", "ilsrd_ensemble", "--checkpoint", f"ilsrd_ensemble={out}", "--protocols", "heldout",
                "--episodes", "2", "--episode-steps", "30", "--output-dir", str(tmp_path / "bench")])
    assert "| IL-SRD (ensemble) |" in (tmp_path / "bench" / "report.md").read_text()
    rows = json.loads((tmp_path / "bench" / "results.json").read_text())["episodes"]
    assert len(rows) == 2 and all(len(np.load(tmp_path / "bench" / r["trajectory"])["actions"]) == 30 for r in rows)


def test_bad_ensembles_are_refused_naming_what_is_wrong(two_members, tmp_path, capsys):
    with pytest.raises(ValueError, match="at least 2 checkpoints, got 1"):
        ensemble.write_ensemble(tmp_path / "one", two_members[:1])
    (tmp_path / "taken").mkdir()
    with pytest.raises(ValueError, match="exists already"):
        ensemble.write_ensemble(tmp_path / "taken", two_members)
    with pytest.raises(ValueError, match="not a pretrained_model folder"):
        ensemble.write_ensemble(tmp_path / "e", [two_members[0], tmp_path / "nothing"])
    with pytest.raises(SystemExit, match="at least 2 checkpoints"):
        ensemble.main([str(tmp_path / "cli"), str(two_members[0])])
    assert not (tmp_path / "cli").exists() and not (tmp_path / "one").exists()

    mixed = ensemble.write_ensemble(tmp_path / "mixed", two_members)
    config = mixed / "member_1" / "config.json"
    config.write_text(json.dumps({**json.loads(config.read_text()), "type": "vanilla_bc"}))
    with pytest.raises(ValueError, match="must be one policy type"):
        checkpoint_type(mixed)
    (mixed / ensemble.ENSEMBLE_FILE).write_text(json.dumps({"members": ["member_0", "../outside"]}))
    with pytest.raises(ValueError, match="member '../outside' is not a folder inside"):
        checkpoint_type(mixed)
    (mixed / ensemble.ENSEMBLE_FILE).write_text("{not json")
    with pytest.raises(ValueError, match="is not an ensemble file"):
        checkpoint_type(mixed)
    (mixed / "member_0" / "model.safetensors").unlink()
    (mixed / ensemble.ENSEMBLE_FILE).write_text(json.dumps({"members": ["member_0", "member_1"]}))
    with pytest.raises(SystemExit):
        bench.parse_args(["--controllers", "ilsrd_ensemble", "--checkpoint", f"ilsrd_ensemble={mixed}"])
    assert "ilsrd_ensemble" in capsys.readouterr().err
