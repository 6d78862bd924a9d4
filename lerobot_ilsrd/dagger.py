"""`ilsrd-dagger`: expert-in-the-loop aggregation (DAgger) for a LeRobot policy.

Each round: roll the current policy out in `SpacecraftDocking-v0`; from every
``--label-every``-th visited state let the expert continue for ``--segment-steps`` steps and
append those segments (the expert's own labels) to the dataset with the recorder; fine-tune the
policy on the grown dataset with `lerobot-train --policy.path=...`; measure the docking rate on
held-out seeds. The expert is an MPC, so it can be asked anywhere the learner goes.
"""

from __future__ import annotations

import argparse
import json
import subprocess
from pathlib import Path

import numpy as np

from .lerobot_cli import command, offline_env


def visited_states(checkpoint: Path, settings, seeds: list[int], steps: int, every: int) -> list[np.ndarray]:
    """True states every `every` steps along policy rollouts from `seeds`, all stepped together
    as lerobot-eval's vector envs (terminal states of crashes and divergences dropped)."""
    from .envs.rollout import rollout_batch
    from .policy_controller import PolicyController

    envs = [settings.make_env() for _ in seeds]
    trajs = rollout_batch(envs, PolicyController(checkpoint), [{"seed": s} for s in seeds], max_steps=steps)
    out = []
    for traj in trajs:
        keep = traj.states[::every]
        if traj.status in ("crashed", "diverged"):
            keep = keep[:-1]
        out.extend(keep)
    return out


def docking_rate(checkpoint: Path, seeds: list[int], steps: int) -> dict:
    """Closed-loop success over held-out seeds of the paper's start distribution (all episodes
    stepped together, as lerobot-eval's vector envs), with the paper's metrics."""
    import gymnasium as gym

    from .envs import metrics
    from .envs.rollout import rollout_batch
    from .policy_controller import PolicyController

    envs = [gym.make("SpacecraftDocking-v0", max_episode_steps=steps) for _ in seeds]
    task = metrics.DockingTask.from_env(envs[0])
    trajs = rollout_batch(envs, PolicyController(checkpoint), [{"seed": s} for s in seeds])
    results = [metrics.episode_metrics(t.states, t.actions, task) for t in trajs]
    return {"success_rate": float(np.mean([r["success"] for r in results])),
            "ttp": float(np.mean([r["ttp"] for r in results])), "trp": float(np.mean([r["trp"] for r in results]))}


def fine_tune(checkpoint: Path, repo_id: str, root: Path, out: Path, steps: int, batch_size: int, device: str,
              num_workers: int) -> Path:
    """`lerobot-train --policy.path=checkpoint` on the dataset; returns the new checkpoint."""
    cmd = command("lerobot-train", f"--policy.path={checkpoint}", f"--dataset.repo_id={repo_id}",
                  f"--dataset.root={root}", f"--steps={steps}", f"--batch_size={batch_size}", f"--save_freq={steps}",
                  f"--output_dir={out}", f"--policy.device={device}", "--policy.push_to_hub=false",
                  "--wandb.enable=false", f"--num_workers={num_workers}")
    subprocess.run(cmd, check=True, env=offline_env())
    return out / "checkpoints" / "last" / "pretrained_model"


def run(args: argparse.Namespace) -> list[dict]:
    from .dataset_tools import record as rec

    settings = rec.load_settings(args.dataset_root)
    checkpoint = args.policy_path
    eval_seeds = list(range(args.eval_seed, args.eval_seed + args.eval_episodes))
    history = []
    if args.eval_episodes:
        history.append({"round": 0, "checkpoint": str(checkpoint),
                        **docking_rate(checkpoint, eval_seeds, args.eval_steps)})
        print(f"round 0: docking rate {history[-1]['success_rate']:.0%}", flush=True)
    for r in range(1, args.rounds + 1):
        seeds = [args.seed + 1000 * r + i for i in range(args.rollouts)]
        states = visited_states(checkpoint, settings, seeds, args.rollout_steps, args.label_every)
        jobs = [rec.EpisodeJob(f"dagger-r{r:02d}-s{seeds[0]}-{k:05d}", seed=seeds[0] + k, initial_state=tuple(s.tolist()),
                               steps=args.segment_steps) for k, s in enumerate(states)]
        n = rec.run_jobs(args.repo_id, args.dataset_root, jobs, settings, args.workers,
                         group=max(1, len(jobs) // (2 * args.workers)))
        print(f"round {r}: {len(jobs)} expert segments added, dataset has {n} episodes", flush=True)
        checkpoint = fine_tune(checkpoint, args.repo_id, args.dataset_root, args.output_dir / f"round_{r:02d}",
                               args.train_steps, args.batch_size, args.device, args.num_workers)
        entry = {"round": r, "checkpoint": str(checkpoint), "segments": len(jobs)}
        if args.eval_episodes:
            entry.update(docking_rate(checkpoint, eval_seeds, args.eval_steps))
            print(f"round {r}: docking rate {entry['success_rate']:.0%}", flush=True)
        history.append(entry)
        (args.output_dir / "dagger.json").write_text(json.dumps(history, indent=2))
    return history


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="ilsrd-dagger", description=__doc__.split("\n\n")[0])
    p.add_argument("--dataset-root", type=Path, required=True, help="an ilsrd-record dataset (grown in place)")
    p.add_argument("--repo-id", default="local/spacecraft_docking_mpc")
    p.add_argument("--policy-path", type=Path, required=True, help="a pretrained_model folder to start from")
    p.add_argument("--output-dir", type=Path, default=Path("outputs/dagger"))
    p.add_argument("--rounds", type=int, default=1)
    p.add_argument("--rollouts", type=int, default=20, help="policy rollouts per round (stepped together)")
    p.add_argument("--rollout-steps", type=int, default=2500)
    p.add_argument("--label-every", type=int, default=20)
    p.add_argument("--segment-steps", type=int, default=100)
    p.add_argument("--train-steps", type=int, default=4000)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--eval-episodes", type=int, default=0, help="held-out episodes scored after each round")
    p.add_argument("--eval-seed", type=int, default=100_000, help="as ilsrd-benchmark's heldout protocol")
    p.add_argument("--eval-steps", type=int, default=2500)
    p.add_argument("--seed", type=int, default=500_000, help="rollout seeds, disjoint from recording seeds")
    p.add_argument("--workers", type=int, default=1, help="expert labelling processes")
    p.add_argument("--num-workers", type=int, default=1, help="lerobot-train data-loading workers")
    p.add_argument("--device", default="cpu")
    args = p.parse_args(argv)
    for name in ("rounds", "rollouts", "rollout_steps", "label_every", "segment_steps", "train_steps",
                 "batch_size", "workers", "eval_steps"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.eval_episodes < 0:
        p.error(f"--eval-episodes must be >= 0, got {args.eval_episodes}")
    if not (args.dataset_root / "meta" / "info.json").is_file():
        p.error(f"--dataset-root {args.dataset_root} is not a LeRobot dataset (no meta/info.json)")
    if not (args.policy_path / "config.json").is_file():
        p.error(f"--policy-path {args.policy_path} is not a pretrained_model folder (no config.json)")
    args.output_dir.mkdir(parents=True, exist_ok=True)
    run(args)


if __name__ == "__main__":
    main()
