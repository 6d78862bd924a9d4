"""lerobot-train of `ilsrd` under `accelerate launch` with 2 processes (DDP over gloo, on CPU)."""

import socket
import warnings

from conftest import BIN, REPO, CLITimeout, run
from lerobot_ilsrd.presets import preset_path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def launch(dataset, out, cwd):
    # --multi_gpu starts the processes (torchrun); on CPU, `--cpu` alone would start only one.
    return run([BIN / "accelerate", "launch", "--multi_gpu", "--num_processes", "2", "--num_machines", "1",
                "--mixed_precision", "no", "--dynamo_backend", "no", "--main_process_port", free_port(),
                BIN / "lerobot-train", f"--config_path={preset_path('ilsrd_cpu')}", f"--dataset.repo_id={REPO}",
                f"--dataset.root={dataset}", "--policy.device=cpu", "--steps=3", "--batch_size=4",
                "--save_freq=3", "--log_freq=1", f"--output_dir={out}"], cwd, timeout=240)


def test_accelerate_launch_trains_ilsrd_on_two_processes(tiny_dataset, tmp_path):
    # Alone this takes ~20 s; one CI run (2026-12-24) hung past 600 s after the processes had
    # started, which 21 runs here (20 beside CPU hogs) never did. A hang is retried once on a new port, with
    # the first try's stacks kept as a warning; a second hang, or any error, fails the test.
    out = tmp_path / "train"
    try:
        result = launch(tiny_dataset, out, tmp_path)
    except CLITimeout as hang:
        warnings.warn(f"accelerate launch hung; retried once. {hang}")
        out = tmp_path / "retry"
        result = launch(tiny_dataset, out, tmp_path)
    log = result.stdout + result.stderr
    assert "Effective batch size: 4 x 2 = 8" in log and "[rank1]" in log
    assert (out / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").is_file()
