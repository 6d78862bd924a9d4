"""Shared fixtures: a tiny PD-recorded dataset, an ilsrd checkpoint trained on it by lerobot-train,
and one tiny ablation run through ilsrd-ablation (its output read by the benchmark and Ray tests)."""

import atexit
import os
import shutil
import signal
import subprocess
import sys
import tempfile
from pathlib import Path
from types import SimpleNamespace

# Every LeRobotDataset load converts its parquet files into an Arrow copy in the `datasets` cache
# (~/.cache/huggingface/datasets by default) and never removes it: a test run's loads go to a
# directory of their own, set before `datasets` is imported, made by the first process that imports
# this file (pytest, or xdist's controller) and removed when it ends; the processes it starts
# (xdist workers, CLIs, Ray workers) inherit it.
if "ILSRD_TESTS_DATASETS_CACHE" not in os.environ:
    os.environ["ILSRD_TESTS_DATASETS_CACHE"] = tempfile.mkdtemp(prefix="ilsrd-tests-hf-datasets-")
    atexit.register(shutil.rmtree, os.environ["ILSRD_TESTS_DATASETS_CACHE"], ignore_errors=True)
os.environ["HF_DATASETS_CACHE"] = os.environ["ILSRD_TESTS_DATASETS_CACHE"]

import pytest  # noqa: E402

from lerobot_ilsrd.dataset_tools import record as rec  # noqa: E402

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


class CLITimeout(AssertionError):
    """A CLI ran past its time limit; the message ends with the Python stacks its processes dumped."""


def run(cmd, cwd, timeout=600):
    """Run a CLI with the test environment; fail with its output's tail if it fails.

    The CLI runs in a process group of its own, so that on a time-out every process it started
    (torchrun's workers, Ray's) first dumps its Python stacks (faulthandler, on SIGABRT) and is then
    killed, instead of being left running; the dump is in the raised `CLITimeout`."""
    proc = subprocess.Popen([str(c) for c in cmd], cwd=cwd, env={**ENV, "PYTHONFAULTHANDLER": "1"}, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    try:
        stdout, stderr = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        _signal_group(proc.pid, signal.SIGABRT)
        try:
            stdout, stderr = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            _signal_group(proc.pid, signal.SIGKILL)
            stdout, stderr = proc.communicate()
        raise CLITimeout(f"{cmd[0]} ran past {timeout} s:\n{stdout[-3000:]}{stderr[-6000:]}") from None
    finally:
        _signal_group(proc.pid, signal.SIGKILL)
    out = subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    return out


def _signal_group(pgid, sig):
    try:
        os.killpg(pgid, sig)
    except ProcessLookupError:
        pass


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


# The tiny ablation's settings: every training run is lerobot-train for 2 steps and one DAgger round.
TINY_ABLATION = ["--repo-id", REPO, "--steps", "2", "--dagger-rounds", "1", "--dagger-rollouts", "1",
                 "--label-every", "20", "--segment-steps", "5", "--dagger-train-steps", "2", "--batch-size", "4",
                 "--episodes", "2", "--episode-steps", "30", "--workers", "1"]


@pytest.fixture(scope="session")
def tiny_ablation(tiny_dataset, tmp_path_factory):
    """`ilsrd-ablation` run once from outside the checkout, two runs at a time: the base (IL-SRD
    (ours), trained and its DAgger round) and the zero target side by side for seed 7, then the
    inference-time variant on the base; all three scored on 2 episodes. Its argv, output dir,
    stdout and the dataset's digest before the run; tests only read the output dir (or move it
    and put it back)."""
    from lerobot_ilsrd.dataset_tools.provenance import dataset_digest

    cwd = tmp_path_factory.mktemp("ablation")
    out = cwd / "abl"
    argv = [BIN / "ilsrd-ablation", "--dataset-root", tiny_dataset, *TINY_ABLATION, "--variants",
            "IL-SRD (ours),Zero Initial Target,w/o temporal aggregation", "--seeds", "7", "--output-dir", out]
    before = dataset_digest(tiny_dataset)
    log = run(argv + ["--jobs", "2"], cwd=cwd).stdout
    return SimpleNamespace(argv=argv, out=out, log=log, dataset_digest=before)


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
