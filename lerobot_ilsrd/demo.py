"""`make demo`: the main job end to end on CPU, offline, with a small embedded default.

1. record MPC demonstrations with `ilsrd-record` (LeRobotDataset v3, 2 workers): episodes from
   the paper's starts plus short coverage episodes;
2. train `ilsrd` and `vanilla_bc` with `lerobot-train` side by side (configs/ilsrd_cpu.json,
   vanilla_bc_cpu.json);
3. evaluate the ilsrd checkpoint with `lerobot-eval --env.type=spacecraft_docking`;
4. benchmark MPC, PID, Vanilla BC and IL-SRD on the paper protocol with `ilsrd-benchmark`;
5. write ``<output-dir>/report.md`` with the table, the lerobot-eval result and the figures.

Every stage is skipped when its output already exists, so an interrupted demo resumes.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from .lerobot_cli import command, offline_env

REPO_ID = "local/spacecraft_docking_demo"
CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def _start(cmd: list, log: Path) -> tuple[subprocess.Popen, Path]:
    """Start a CLI stage with its output in `log`."""
    env = offline_env(HF_HUB_OFFLINE="1", OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"))
    print(f"$ {' '.join(str(c) for c in cmd)}   (log: {log})", flush=True)
    with open(log, "w") as f:
        return subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=env), log


def _wait(*stages: tuple[subprocess.Popen, Path]) -> None:
    """Wait for stages; on a failure show its log's tail and stop."""
    for proc, log in stages:
        if proc.wait():
            sys.exit(f"demo: stage failed ({proc.returncode}); last lines of {log}:\n"
                     + "\n".join(log.read_text().splitlines()[-30:]))


def _run(cmd: list, log: Path) -> None:
    _wait(_start(cmd, log))


def start_training(name: str, config: Path, dataset: Path, out: Path, steps: int):
    """Start `lerobot-train` unless its checkpoint exists; returns (checkpoint, stage or None)."""
    checkpoint = out / "checkpoints" / "last" / "pretrained_model"
    if (checkpoint / "model.safetensors").is_file():
        return checkpoint, None
    stage = _start(command("lerobot-train", f"--config_path={config}", f"--dataset.repo_id={REPO_ID}",
                           f"--dataset.root={dataset}", f"--steps={steps}", f"--save_freq={steps}",
                           f"--output_dir={out}", f"--job_name=demo_{name}"), out.parent / f"train_{name}.log")
    return checkpoint, stage


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="demo", description=__doc__.split("\n\n")[0])
    p.add_argument("--output-dir", type=Path, default=Path("outputs/demo"))
    p.add_argument("--episodes", type=int, default=16, help="MPC demonstrations to record")
    p.add_argument("--coverage-episodes", type=int, default=100, help="short coverage episodes to record")
    p.add_argument("--expert", choices=("mpc", "pd"), default="mpc")
    p.add_argument("--ilsrd-steps", type=int, default=3000)
    p.add_argument("--bc-steps", type=int, default=3000)
    p.add_argument("--runs", type=int, default=1, help="paper protocol runs per start state (deterministic: 1)")
    p.add_argument("--workers", type=int, default=2)
    args = p.parse_args(argv)
    if args.coverage_episodes < 0:
        p.error(f"--coverage-episodes must be >= 0, got {args.coverage_episodes}")
    for name in ("episodes", "ilsrd_steps", "bc_steps", "runs", "workers"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    out = args.output_dir.resolve()
    out.mkdir(parents=True, exist_ok=True)
    timings = {}

    t0 = time.perf_counter()
    dataset = out / "dataset"
    if not (dataset / "meta" / "ilsrd_episodes.jsonl").is_file() or \
            len((dataset / "meta" / "ilsrd_episodes.jsonl").read_text().splitlines()) < \
            args.episodes + args.coverage_episodes:
        _run(command("ilsrd-record", "--repo-id", REPO_ID, "--root", dataset, "--num-episodes", args.episodes,
                     "--coverage-episodes", args.coverage_episodes, "--workers", args.workers, "--expert", args.expert,
                     *(["--resume"] if dataset.exists() else [])), out / "record.log")
    timings["record"] = time.perf_counter() - t0

    t0 = time.perf_counter()  # the two trainings run side by side, one core each
    ilsrd, ilsrd_stage = start_training("ilsrd", CONFIGS / "ilsrd_cpu.json", dataset, out / "train_ilsrd",
                                        args.ilsrd_steps)
    bc, bc_stage = start_training("vanilla_bc", CONFIGS / "vanilla_bc_cpu.json", dataset, out / "train_vanilla_bc",
                                  args.bc_steps)
    _wait(*[stage for stage in (ilsrd_stage, bc_stage) if stage is not None])
    timings["train_ilsrd_and_vanilla_bc"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    eval_dir = out / "lerobot_eval"
    if not (eval_dir / "eval_info.json").is_file():
        _run(command("lerobot-eval", f"--policy.path={ilsrd}", "--env.type=spacecraft_docking",
                     "--eval.n_episodes=2", "--eval.batch_size=2", "--policy.device=cpu", f"--output_dir={eval_dir}"),
             out / "lerobot_eval.log")
    timings["lerobot_eval"] = time.perf_counter() - t0
    overall = json.loads((eval_dir / "eval_info.json").read_text())["overall"]

    t0 = time.perf_counter()
    bench = out / "benchmark"
    _run(command("ilsrd-benchmark", "--controllers", "mpc,pid,bc,ilsrd", "--checkpoint", f"bc={bc}",
                 "--checkpoint", f"ilsrd={ilsrd}", "--protocols", "paper", "--runs", args.runs, "--output-dir", bench),
         out / "benchmark.log")
    timings["benchmark"] = time.perf_counter() - t0

    body = (bench / "report.md").read_text().replace("](fig_", "](benchmark/fig_")
    header = (f"# lerobot-ilsrd demo\n\n{args.episodes} {args.expert.upper()} demonstrations "
              f"from the paper's starts and {args.coverage_episodes} coverage episodes, ilsrd trained {args.ilsrd_steps} steps and vanilla_bc {args.bc_steps} steps "
              f"with lerobot-train on CPU.\n\n"
              f"lerobot-eval (ilsrd, {overall['n_episodes']} episodes): success {overall['pc_success']:.0f} %, "
              f"mean sum of rewards {overall['avg_sum_reward']:.1f}; videos in `lerobot_eval/videos/`.\n\n"
              "Stage wall times: " + ", ".join(f"{k} {v / 60:.1f} min" for k, v in timings.items()) + ".\n\n")
    (out / "report.md").write_text(header + body.split("\n", 1)[1])
    print((out / "report.md").read_text())


if __name__ == "__main__":
    main()
