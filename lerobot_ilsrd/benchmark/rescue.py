"""Could the expert have saved the learner's collisions? From saved evaluation trajectories.

`python -m lerobot_ilsrd.benchmark.rescue FOLDER... --before 10 5 3`: for every episode in the
folders that collided with the chief, the MPC expert takes over from the learner's own true state
k seconds before the collision, on the episode's plant (its env settings; a randomised plant as
drawn for that episode), and flies on. Per k: how many it docks and how many it still crashes,
where the learner was (distance from the chief's centre, closing speed on it, the
`stopping_deceleration` it needed), and the hardest braking along r̂ (N/kg, away from the chief)
the learner commanded over its last k seconds against the expert's over its first k seconds. A
collision the expert saves from k s out was lost in the learner's last k seconds, not before.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import gymnasium as gym
import numpy as np

from ..envs.task import TASK
from .collisions import braking, closing_speed, stopping_deceleration
from .run import load_done

GYM_ID = "SpacecraftDocking-v0"


def take_over(row: dict, states: np.ndarray, step: int, expert: str, options: dict, max_steps: int):
    """The expert's rollout from `states[step]` of the episode `row`, on its plant."""
    from ..controllers.registry import make_controller
    from ..envs.rollout import rollout

    env = gym.make(GYM_ID, max_episode_steps=max_steps, **row["env_kwargs"])
    _, info = env.reset(seed=row["seed"])  # the episode's plant, as drawn from its seed
    controller = make_controller(expert, env, **options)
    return rollout(env, controller, seed=row["seed"], options={"initial_state": states[step], "plant": info["plant"]})


def rescues(folders: list[Path], before: list[float], expert: str = "mpc", options: dict | None = None,
            max_steps: int = 3000) -> list[dict]:
    """One dict per collided episode and lead time k (s): the learner's state there, its and the
    expert's peak braking, and the expert's outcome."""
    out = []
    for folder in folders:
        for row in load_done(folder).values():
            if not row["metrics"].get("collided"):
                continue
            trajectory = np.load(folder / row["trajectory"])
            states, actions = trajectory["states"], trajectory["actions"]
            end = len(states) - 1
            for k in before:
                lead = round(k / TASK.dt)  # steps
                step = max(0, end - lead)
                taken = take_over(row, states, step, expert, options or {}, max_steps)
                out.append({"folder": str(folder), "seed": row["seed"], "env_kwargs": row["env_kwargs"], "before_s": k,
                            "distance": float(np.linalg.norm(states[step, :3])),
                            "closing_speed": float(closing_speed(states[step:step + 1])[0]),
                            "needed": float(stopping_deceleration(states[step:step + 1])[0]),
                            "learner_braking": float(braking(states[step:end], actions[step:end]).max()),
                            "expert_braking": float(braking(taken.states[:lead], taken.actions[:lead]).max()),
                            "expert_status": taken.status,
                            "expert_closest": float(np.linalg.norm(taken.states[:, :3], axis=1).min())})
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m lerobot_ilsrd.benchmark.rescue", description=__doc__.split("\n\n")[0])
    p.add_argument("folders", type=Path, nargs="+", help="evaluation folders (each with an episodes.jsonl)")
    p.add_argument("--before", type=float, nargs="+", default=[10.0, 5.0, 3.0], metavar="SECONDS",
                   help="lead times before each collision at which the expert takes over")
    p.add_argument("--expert", choices=("mpc", "mpc_privileged"), default="mpc",
                   help="mpc: the MPC on the nominal model; mpc_privileged: on the episode's true plant")
    p.add_argument("--keep-out-margin", type=float, default=0.3, help="the expert's clearance beyond the sphere (m)")
    p.add_argument("--keep-out-flank-margin", type=float, default=1.0, help="its clearance on the chief's flank (m)")
    p.add_argument("--max-steps", type=int, default=3000, help="the expert's steps after taking over")
    args = p.parse_args(argv)
    for folder in args.folders:
        if not (folder / "episodes.jsonl").is_file():
            p.error(f"{folder} holds no episodes.jsonl")
    for k in args.before:
        if not (math.isfinite(k) and k > 0):
            p.error(f"--before must be finite and > 0 (s), got {k}")
    if args.max_steps < 1:
        p.error(f"--max-steps must be >= 1, got {args.max_steps}")
    rows = rescues(args.folders, args.before, args.expert,
                   {"keep_out_margin": args.keep_out_margin, "keep_out_flank_margin": args.keep_out_flank_margin},
                   args.max_steps)
    print("| taken over (s before the collision) | collisions | expert docks | expert crashes | distance from the "
          "chief's centre, median (m) | closing speed, median (m/s) | stopping deceleration needed, median (N/kg) | "
          "peak braking over those seconds, median/max (N/kg): learner; expert |")
    print("|---|---|---|---|---|---|---|---|")
    for k in args.before:
        r = [x for x in rows if x["before_s"] == k]
        if not r:
            continue
        med = lambda key: float(np.median([x[key] for x in r]))  # noqa: E731
        mx = lambda key: max(x[key] for x in r)  # noqa: E731
        print(f"| {k:g} | {len(r)} | {sum(x['expert_status'] == 'docked' for x in r)} | "
              f"{sum(x['expert_status'] == 'crashed' for x in r)} | {med('distance'):.2f} | {med('closing_speed'):.2f} | "
              f"{med('needed'):.3f} | {med('learner_braking'):.3f}, {mx('learner_braking'):.3f}; "
              f"{med('expert_braking'):.3f}, {mx('expert_braking'):.3f} |")


if __name__ == "__main__":
    main()
