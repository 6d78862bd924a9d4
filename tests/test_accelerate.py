"""lerobot-train of `ilsrd` under `accelerate launch` with 2 processes (DDP over gloo, on CPU)."""

import socket

from conftest import BIN, REPO, run
from lerobot_ilsrd.presets import preset_path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_accelerate_launch_trains_ilsrd_on_two_processes(tiny_dataset, tmp_path):
    out = tmp_path / "train"
    # --multi_gpu starts the processes (torchrun); on CPU, `--cpu` alone would start only one.
    result = run([BIN / "accelerate", "launch", "--multi_gpu", "--num_processes", "2", "--num_machines", "1",
                  "--mixed_precision", "no", "--dynamo_backend", "no", "--main_process_port", free_port(),
                  BIN / "lerobot-train", f"--config_path={preset_path('ilsrd_cpu')}", f"--dataset.repo_id={REPO}",
                  f"--dataset.root={tiny_dataset}", "--policy.device=cpu", "--steps=3", "--batch_size=4",
                  "--save_freq=3", "--log_freq=1", f"--output_dir={out}"], tmp_path)
    log = result.stdout + result.stderr
    assert "Effective batch size: 4 x 2 = 8" in log and "[rank1]" in log
    assert (out / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").is_file()
