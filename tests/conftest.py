"""Shared fixtures: a tiny PD-recorded dataset and an ilsrd checkpoint trained on it by lerobot-train."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from lerobot_ilsrd.dataset_tools import record as rec

BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
REPO = "local/tiny_docking"


def fit(policy, batch, steps=40, lr=3e-3):
    """A few AdamW steps of `policy.forward` on one batch; returns the losses."""
    import torch

    opt = torch.optim.AdamW(policy.parameters(), lr=lr)
    losses = []
    for _ in range(steps):
        policy.train()
        loss, info = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    return losses, info


def run(cmd, cwd):
    """Run a CLI with the test environment; fail with its output's tail if it fails."""
    out = subprocess.run([str(c) for c in cmd], cwd=cwd, env=ENV, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    return out


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "ds"
    rec.record(REPO, root, num_episodes=2, seed=0, settings=rec.RecordingSettings(expert="pd", episode_steps=150))
    return root


@pytest.fixture(scope="session")
def checkpoint(tiny_dataset, tmp_path_factory):
    train_dir = tmp_path_factory.mktemp("train") / "out"
    run([BIN / "lerobot-train", "--policy.type=ilsrd", f"--dataset.repo_id={REPO}", f"--dataset.root={tiny_dataset}",
         "--policy.device=cpu", "--policy.push_to_hub=false", "--wandb.enable=false", "--num_workers=0",
         "--steps=4", "--batch_size=4", "--save_freq=4", "--policy.chunk_size=6", "--policy.chunk_stride=2",
         f"--output_dir={train_dir}"], train_dir.parent)
    return train_dir / "checkpoints" / "last" / "pretrained_model"


def pids_where(cmdline_matches) -> list[int]:
    """Pids of the processes whose command line (bytes) `cmdline_matches`."""
    pids = []
    for proc in Path("/proc").iterdir():
        try:
            if proc.name.isdigit() and cmdline_matches((proc / "cmdline").read_bytes()):
                pids.append(int(proc.name))
        except OSError:
            continue
    return pids


def running(task: str) -> list[int]:
    """Pids of the Ray workers whose process title says they run `task` now."""
    return pids_where(lambda cmdline: cmdline.startswith(f"ray::{task}".encode()))
