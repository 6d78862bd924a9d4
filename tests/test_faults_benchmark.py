"""ilsrd-benchmark reruns: rows are reused only where everything that determines them matches,
the outputs hold exactly the current command's rows, checkpoints must be of their controller's type."""

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from lerobot_ilsrd.benchmark import run as bench
from lerobot_ilsrd.dataset_tools.provenance import checkpoint_digest

from conftest import BIN, ENV, run

HELDOUT_PID = ["--controllers", "pid", "--protocols", "heldout", "--episodes", "2", "--episode-steps", "20"]


def benchmark(out: Path, *argv) -> dict:
    """The real CLI into `out`; returns its results.json."""
    run([BIN / "ilsrd-benchmark", "--output-dir", out, *argv], out.parent)
    return json.loads((out / "results.json").read_text())


def log_lines(out: Path) -> list[str]:
    return (out / "episodes.jsonl").read_text().splitlines()


def checkpoint_copy(src: Path, dst: Path, policy_type: str | None = None, weight_scale: float = 1.0) -> Path:
    """A copy of a pretrained_model folder, its config's type replaced and/or its weights scaled."""
    from safetensors.torch import load_file, save_file

    shutil.copytree(src, dst)
    if policy_type is not None:
        config = json.loads((dst / "config.json").read_text())
        (dst / "config.json").write_text(json.dumps({**config, "type": policy_type}))
    if weight_scale != 1.0:
        weights = load_file(dst / "model.safetensors")
        save_file({k: v * weight_scale if v.is_floating_point() else v for k, v in weights.items()},
                  dst / "model.safetensors")
    return dst


def test_rerun_with_other_settings_recomputes_and_reports_only_its_own_rows(tmp_path):
    out = tmp_path / "bench"
    first = benchmark(out, *HELDOUT_PID)
    assert [r["seed"] for r in first["episodes"]] == [300_000, 300_001]  # test seeds by default
    old_files = {r["trajectory"]: (out / r["trajectory"]).read_bytes() for r in first["episodes"]}

    second = benchmark(out, *HELDOUT_PID, "--episode-steps", "30", "--seed", "100007")
    assert [(r["seed"], r["episode_steps"]) for r in second["episodes"]] == [(100_007, 30), (100_008, 30)]
    assert all(len(np.load(out / r["trajectory"])["actions"]) == 30 for r in second["episodes"])
    assert len(log_lines(out)) == 4
    assert {f: (out / f).read_bytes() for f in old_files} == old_files  # the first run's rows still hold

    bench.main([*HELDOUT_PID, "--episodes", "1", "--output-dir", str(out)])  # a subset of the first run: reused
    assert len(log_lines(out)) == 4
    third = json.loads((out / "results.json").read_text())
    assert third["episodes"] == [{**first["episodes"][0], "index": 0}]
    report = (out / "report.md").read_text()
    assert "(1 episodes per controller" in report and "(1 ep.)" in report and "(2 ep.)" not in report


def test_rows_belong_to_the_checkpoint_weights_not_its_path(checkpoint, tmp_path):
    out = tmp_path / "bench"
    argv = ["--controllers", "ilsrd", "--protocols", "heldout", "--episodes", "1", "--episode-steps", "20",
            "--output-dir", str(out)]
    bench.main([*argv, "--checkpoint", f"ilsrd={checkpoint}"])
    moved = checkpoint_copy(checkpoint, tmp_path / "moved")
    bench.main([*argv, "--checkpoint", f"ilsrd={moved}"])  # the same weights elsewhere: reused
    assert len(log_lines(out)) == 1

    other = checkpoint_copy(checkpoint, tmp_path / "other", weight_scale=1.1)
    results = benchmark(out, *argv[:-2], "--checkpoint", f"ilsrd={other}")
    assert len(log_lines(out)) == 2
    [row] = results["episodes"]
    assert row["checkpoint"] == checkpoint_digest(other) != checkpoint_digest(checkpoint)
    assert results["settings"]["checkpoints"]["ilsrd"] == {"path": str(other), "digest": checkpoint_digest(other)}


def test_a_checkpoint_of_another_policy_type_is_refused(checkpoint, tmp_path):
    bc_typed = checkpoint_copy(checkpoint, tmp_path / "bc", policy_type="vanilla_bc")
    out = subprocess.run([str(BIN / "ilsrd-benchmark"), "--controllers", "ilsrd", "--checkpoint", f"ilsrd={bc_typed}",
                          "--output-dir", str(tmp_path / "bench")], env=ENV, capture_output=True, text=True)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert f"--checkpoint ilsrd={bc_typed}: a 'vanilla_bc' checkpoint, but ilsrd (IL-SRD) needs type 'ilsrd'" \
        in out.stderr
    assert not (tmp_path / "bench").exists()


@pytest.fixture
def rl_checkpoints(tmp_path):
    """Tiny real checkpoints: stable-baselines3 archives of SAC and of rl.d4pg's D4PG."""
    import gymnasium as gym
    from stable_baselines3 import SAC

    from lerobot_ilsrd.rl import d4pg

    sac, d4pg_file = tmp_path / "sac.zip", tmp_path / "d4pg.zip"
    SAC("MlpPolicy", gym.make("Pendulum-v1"), buffer_size=10, policy_kwargs={"net_arch": [4]}).save(sac)
    model = d4pg.D4PG("MlpPolicy", gym.make("Pendulum-v1"), buffer_size=10,
                      policy_kwargs={"net_arch": [4], "num_atoms": 3})
    model.ilsrd_meta = {"algo": "d4pg"}
    model.save(d4pg_file)
    return sac, d4pg_file


@pytest.mark.parametrize("name, which, found", [
    ("bc", "lerobot", "'ilsrd'"), ("sac", "lerobot", "'ilsrd'"), ("d4pg", "sac", "'sac'"), ("sac", "d4pg", "'d4pg'"),
])
def test_every_learned_controller_checks_its_checkpoint_type(name, which, found, checkpoint, rl_checkpoints, capsys):
    path = {"lerobot": checkpoint, "sac": rl_checkpoints[0], "d4pg": rl_checkpoints[1]}[which]
    with pytest.raises(SystemExit):
        bench.parse_args(["--controllers", name, "--checkpoint", f"{name}={path}"])
    assert f"a {found} checkpoint, but {name} " in capsys.readouterr().err


def test_rl_checkpoints_of_the_right_type_are_accepted(rl_checkpoints):
    args = bench.parse_args(["--controllers", "sac,d4pg", "--checkpoint", f"sac={rl_checkpoints[0]}",
                             "--checkpoint", f"d4pg={rl_checkpoints[1]}"])
    assert args.checkpoints == {"sac": rl_checkpoints[0], "d4pg": rl_checkpoints[1]}


def test_a_corrupt_episode_log_is_a_clear_error_and_a_partial_last_line_is_dropped(tmp_path, capsys):
    out = tmp_path / "bench"
    argv = [*HELDOUT_PID, "--output-dir", str(out)]
    bench.main(argv)
    lines = log_lines(out)
    (out / "episodes.jsonl").write_text("\n".join(lines[:1]) + '\n{"key": "trunc')  # killed mid-write
    bench.main(argv)
    assert "dropping an incomplete last line" in capsys.readouterr().err
    assert log_lines(out) == lines  # the partial line cut off, the lost episode run again

    (out / "episodes.jsonl").write_text("not json\n" + "\n".join(lines) + "\n")
    failed = subprocess.run([str(BIN / "ilsrd-benchmark"), *argv], env=ENV, capture_output=True, text=True)
    assert failed.returncode == 1 and "Traceback" not in failed.stderr
    assert f"ilsrd-benchmark: error: {out / 'episodes.jsonl'}, line 1: not valid JSON" in failed.stderr
