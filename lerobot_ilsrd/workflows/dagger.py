"""`ilsrd-dagger`: expert-in-the-loop aggregation (DAgger) for a LeRobot policy.

Each round: roll the current policy out in `SpacecraftDocking-v0`; from every
``--label-every``-th visited state let the expert continue for ``--segment-steps`` steps and
append those segments (the expert's own labels) to the dataset with the recorder (with
``--near-port RADIUS STEPS``, also every STEPS-th state of an approach's last RADIUS metres before
it docks; with ``--near-chief BRAKING STEPS``, every STEPS-th state from which stopping short of
the chief's keep-out sphere takes more than BRAKING N/kg); fine-tune the policy on the grown
dataset with `lerobot-train --policy.path=...`; measure the docking rate on held-out seeds. The expert is an MPC, so it can be asked anywhere the learner goes.

Resumable round by round: ``<output-dir>/dagger.json`` holds the settings and every finished
round (its starting and resulting checkpoints' digests, written atomically after each step), so
a rerun with the same settings skips the rounds already done (``--rounds 2`` after ``--rounds 1``
runs round 2 only), trains an interrupted round again from scratch, and refuses other settings.
The output dir can move, alone or with the dataset (checkpoints are recorded relative to it, the
dataset both absolutely and relative to it).
A segment's key names the policy rolled out, the settings that shape segments, the round, the
rollout seed and the step, so labelling resumes through the recorder and a new policy adds new
segments. For a policy with history (`history_steps` k), each segment begins with the k steps the
rollout flew before its state (the policy's observations, labelled by the expert in turn, not
flown again), so the segment's frames see the history the policy saw in closed loop rather than
the padded start of an episode; not for an authority estimate (`history_encoding`), which needs
the actions flown (`lead_in_steps`).

The dataset's recording settings decide the rollouts' env and the labelling, except where
``--expert`` (e.g. ``mpc_privileged``, the MPC planning on the true plant), ``--randomize``
(per-episode plants) or ``--dart-sigma`` (executed-action noise, clean labels) replace them;
each segment flies the plant of the rollout it continues (its ``info["plant"]``), and its
metadata names its expert and plant.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .. import parallel
from ..controllers.registry import check_checkpoint_files
from ..dataset_tools import seeds as seed_ranges
from ..dataset_tools.provenance import checkpoint_digest, settings_digest, write_atomic
from ..envs.task import EPISODE_STEPS, TASK
from ..lerobot_cli import FINAL_CHECKPOINT, lerobot_train, offline_env
from ..output_dir import create_output_dir

STATE_FILE = "dagger.json"
ROUND_SEED_STRIDE = 1000  # round r rolls the policy out from seeds seed + 1000·r + i
# What a rerun must share with the run in --output-dir (not --rounds, nor the process counts or
# backend; the dataset is judged by `dataset_location`).
RESUME_FLAGS = ("repo_id", "policy_path", "rollouts", "rollout_steps", "label_every", "segment_steps",
                "train_steps", "batch_size", "eval_episodes", "eval_seed", "eval_steps", "seed", "device", "decay_lr",
                "expert", "randomize", "dart_sigma", "near_port", "near_chief")


def final_checkpoint(output_dir: Path) -> Path:
    """The last trained round's checkpoint of the run in `output_dir`."""
    rounds = json.loads((output_dir / STATE_FILE).read_text())["rounds"]
    return output_dir / [e for e in rounds if e["round"] > 0][-1]["checkpoint"]


def dataset_location(dataset_root: Path, output_dir: Path) -> dict:
    """Where the dataset is, absolutely and relative to the output dir: a run is resumed with the
    dataset at either, so the output dir can move alone or together with the dataset."""
    root = dataset_root.resolve()
    return {"dataset_root": str(root), "dataset_from_output_dir": os.path.relpath(root, output_dir.resolve())}


def labelling_settings(recorded, args: argparse.Namespace):
    """The dataset's recording settings `recorded` with this run's ``--expert``, ``--randomize`` and
    ``--dart-sigma``, those given: what the rollouts fly and the segments are labelled with."""
    from ..dataset_tools import record as rec

    given = {"expert": args.expert, "dart_sigma": args.dart_sigma,
             "randomize": None if args.randomize is None else rec.parse_randomize(args.randomize)}
    return replace(recorded, **{k: v for k, v in given.items() if v is not None})


class Visit(NamedTuple):
    """A state a policy rollout visited: its seed and step, the true state, the rollout's plant,
    and the (observation, reward) of the `history_steps` steps before it (fewer near the start)."""

    seed: int
    step: int
    state: np.ndarray
    plant: dict
    lead_in: tuple = ()


def lead_in_steps(checkpoint: Path) -> int:
    """The rollout steps a segment for the checkpoint's policy begins with: the past steps it
    conditions on (`ILSRDConfig.history_steps`; 0 for other policies), except for an authority
    estimate (`history_encoding`), which needs the actions flown, not the expert's labels."""
    config = json.loads((checkpoint / "config.json").read_text())
    return int(config.get("history_steps", 0)) if config.get("history_encoding", "steps") == "steps" else 0


def labelled_steps(traj, port: np.ndarray, every: int, near_port: tuple[float, int] | None = None,
                   near_chief: tuple[float, int] | None = None, keep_out_radius: float = TASK.keep_out_radius
                   ) -> list[int]:
    """The steps of a rollout `traj` whose states the expert labels: every `every`-th; with
    `near_port` (radius m, steps) every `steps`-th while the deputy is within the radius of the
    port, where a learner arriving too fast has seconds left to brake; with `near_chief` (braking
    N/kg, steps) every `steps`-th from which stopping short of the keep-out sphere takes more than
    that braking (`stopping_deceleration`): the rare fast approaches a learner collides from, which
    rollouts labelled every k-th step almost never reach. Both only until docked; the terminal
    state of a crash or divergence is left out."""
    from ..benchmark.collisions import stopping_deceleration

    steps = set(range(0, len(traj.states), every))
    arrived = len(traj.states) if traj.docked_step is None else traj.docked_step
    if near_port is not None:
        radius, near_every = near_port
        near = np.linalg.norm(traj.states[:arrived, :3] - port, axis=1) < radius
        steps.update(t for t in np.flatnonzero(near).tolist() if t % near_every == 0)
    if near_chief is not None:
        braking, near_every = near_chief
        fast = stopping_deceleration(traj.states[:arrived], keep_out_radius) > braking
        steps.update(t for t in np.flatnonzero(fast).tolist() if t % near_every == 0)
    if traj.status in ("crashed", "diverged"):
        steps.discard(len(traj.states) - 1)
    return sorted(steps)


def visited_states(checkpoint: Path, settings, seeds: list[int], steps: int, every: int, lead_in: int = 0,
                   near_port: tuple[float, int] | None = None,
                   near_chief: tuple[float, int] | None = None) -> list[Visit]:
    """The states `labelled_steps` picks along policy rollouts from `seeds`, all stepped together as
    lerobot-eval's vector envs, each with the `lead_in` steps before it."""
    from ..envs.rollout import rollout_batch
    from ..controllers.policy import PolicyController

    envs = [settings.make_env() for _ in seeds]
    trajs = rollout_batch(envs, PolicyController(checkpoint), [{"seed": s} for s in seeds], max_steps=steps)
    out = []
    for seed, traj, env in zip(seeds, trajs, envs):
        out.extend(Visit(seed, t, traj.states[t], env.unwrapped.plant,
                         tuple((tuple(traj.observations[i].tolist()), float(traj.rewards[i]))
                               for i in range(max(0, t - lead_in), t)))
                   for t in labelled_steps(traj, env.unwrapped.target_position, every, near_port, near_chief,
                                           env.unwrapped.keep_out_radius))
    return out


def segment_jobs(visits: list[Visit], round_: int, policy_digest: str, args, labelling: str | None = None,
                 lead_in: int = 0) -> list:
    """The expert segments from visited states, each on its rollout's plant and after its lead-in,
    keyed by the policy rolled out, the settings that shape the segments (with `labelling`, the
    digest of labelling settings other than the dataset's; `lead_in`, the policy's history steps),
    the round, the rollout seed and the step."""
    from ..dataset_tools.record import EpisodeJob

    near_port, near_chief = getattr(args, "near_port", None), getattr(args, "near_chief", None)
    shape = settings_digest({"rollout_steps": args.rollout_steps, "label_every": args.label_every,
                             "segment_steps": args.segment_steps, **({"labelling": labelling} if labelling else {}),
                             **({"lead_in": lead_in} if lead_in else {}),
                             **({"near_port": near_port} if near_port else {}),
                             **({"near_chief": near_chief} if near_chief else {})})[:6]
    return [EpisodeJob(f"dagger-r{round_:02d}-p{policy_digest[:8]}-{shape}-s{v.seed}-t{v.step:05d}",
                       seed=int(np.random.SeedSequence([v.seed, v.step]).generate_state(1)[0]),
                       initial_state=tuple(v.state.tolist()), steps=args.segment_steps, plant=v.plant,
                       lead_in=v.lead_in)
            for v in visits]


def validation_score(checkpoint: Path, first_seed: int, episodes: int, steps: int, out: Path,
                     randomize: dict | None = None) -> dict:
    """Closed-loop docking (final state) and collisions with the chief of the checkpoint on
    `episodes` held-out seeds from `first_seed`, through the benchmark's heldout protocol, on
    plants drawn from `randomize` if given (the rollouts' ranges; all episodes stepped together;
    rows and trajectories kept in `out`, keyed by the checkpoint's digest, so a rerun reuses them)."""
    from ..controllers.registry import controller_for_checkpoint
    from ..benchmark.protocols import make_protocol, with_randomized_plants
    from ..benchmark.run import evaluate, load_done
    from ..envs import metrics

    protocol = with_randomized_plants(make_protocol("heldout", episodes=episodes, seed=first_seed), randomize)
    out.mkdir(parents=True, exist_ok=True)
    rows = evaluate(controller_for_checkpoint(checkpoint), checkpoint, protocol, out, steps, episodes, load_done(out))
    summary = metrics.summarize([r["metrics"] for r in rows])
    return {"success_rate": summary["success_rate"], "collisions": sum(bool(r["metrics"].get("collided")) for r in rows),
            "ttp": summary["ttp"]["mean"], "trp": summary["trp"]["mean"]}


def fine_tune(checkpoint: Path, repo_id: str, root: Path, out: Path, steps: int, batch_size: int, device: str,
              num_workers: int, decay_lr: float | None = None) -> Path:
    """`lerobot-train --policy.path=checkpoint` on the dataset (with a cosine decay of the learning
    rate to `decay_lr` over the fine-tune if given, an `ilsrd` option); returns the new checkpoint."""
    cmd = lerobot_train(repo_id, root, out, policy_path=checkpoint, options={
        "steps": steps, "batch_size": batch_size, "save_freq": steps, "policy.device": device,
        "policy.push_to_hub": False, "wandb.enable": False, "num_workers": num_workers,
        **({} if decay_lr is None else {"policy.scheduler_decay_lr": decay_lr})})
    subprocess.run(cmd, check=True, env=offline_env())
    return out / FINAL_CHECKPOINT


def complete(checkpoint: Path, digest: str) -> bool:
    """Whether `checkpoint` is a whole pretrained_model with the recorded digest."""
    return (checkpoint / "config.json").is_file() and (checkpoint / "model.safetensors").is_file() \
        and checkpoint_digest(checkpoint) == digest


def train_round(r: int, checkpoint: Path, digest: str, settings, args, labelling: str | None = None) -> dict:
    """Label the current policy's visited states (resumable through the recorder's keys) and
    fine-tune it into ``round_<r>``; returns the round's record (without evaluation)."""
    from ..dataset_tools import record as rec

    seeds = [args.seed + ROUND_SEED_STRIDE * r + i for i in range(args.rollouts)]
    k = lead_in_steps(checkpoint)
    jobs = segment_jobs(visited_states(checkpoint, settings, seeds, args.rollout_steps, args.label_every, k,
                                       args.near_port, args.near_chief), r, digest, args, labelling, k)
    new = len({j.key for j in jobs} - rec.completed_keys(args.dataset_root))
    n = rec.run_jobs(args.repo_id, args.dataset_root, jobs, settings, args.workers,
                     max(1, len(jobs) // (2 * args.workers)), args.backend, args.ray_address)
    print(f"round {r}: {len(jobs)} expert segments ({new} new), dataset has {n} episodes", flush=True)
    round_dir = args.output_dir / f"round_{r:02d}"
    if round_dir.exists():  # an interrupted fine-tune (or one from a replaced round): lerobot-train needs it gone
        print(f"round {r}: removing {round_dir} (not a finished round of this run) to train it again", flush=True)
        shutil.rmtree(round_dir)
    print(f"round {r}: fine-tuning for {args.train_steps} steps", flush=True)
    out = fine_tune(checkpoint, args.repo_id, args.dataset_root, round_dir, args.train_steps, args.batch_size,
                    args.device, args.num_workers, args.decay_lr)
    return {"round": r, "start": digest, "checkpoint": str(out.relative_to(args.output_dir)),
            "digest": checkpoint_digest(out), "segments": len(jobs), "new_segments": new, "episodes": n}


def run(args: argparse.Namespace, state: dict) -> list[dict]:
    """The rounds up to ``--rounds`` (round 0: the starting policy's evaluation), reusing those
    in `state` (dagger.json) that are finished and follow on from the current starting checkpoint."""
    from ..dataset_tools import record as rec

    recorded = rec.load_settings(args.dataset_root)
    settings = labelling_settings(recorded, args)
    labelling = None if settings == recorded else settings.digest
    rounds = {e["round"]: e for e in state["rounds"]}

    def save() -> None:
        write_atomic(args.output_dir / STATE_FILE,
                     json.dumps({**state, "rounds": [rounds[k] for k in sorted(rounds)]}, indent=2))

    def evaluate(entry: dict, checkpoint: Path) -> None:
        if args.eval_episodes and "collisions" not in entry:  # (scores written before collisions were counted: again)
            entry.update(validation_score(checkpoint, args.eval_seed, args.eval_episodes, args.eval_steps,
                                          args.output_dir / "validation", settings.randomize))
            save()
        if args.eval_episodes:
            plants = "randomised plants" if settings.randomize else "nominal plant"
            print(f"round {entry['round']}: docking rate {entry['success_rate']:.0%}, {entry['collisions']} of "
                  f"{args.eval_episodes} collided with the chief (validation, {plants})", flush=True)

    save()  # first thing: a killed run's round folders are then always explained by its dagger.json
    checkpoint, digest = args.policy_path, state["settings"]["policy_path"]
    if args.eval_episodes:
        rounds.setdefault(0, {"round": 0, "checkpoint": str(checkpoint), "digest": digest})
        evaluate(rounds[0], checkpoint)
    for r in range(1, args.rounds + 1):
        final = args.output_dir / f"round_{r:02d}" / FINAL_CHECKPOINT
        entry = rounds.get(r)
        if entry is not None and entry["start"] == digest and complete(final, entry["digest"]):
            print(f"round {r}: done before, reusing {final}", flush=True)
        else:
            entry = train_round(r, checkpoint, digest, settings, args, labelling)
            # Later rounds, if any, were trained from what this round was before.
            rounds = {k: e for k, e in rounds.items() if k < r} | {r: entry}
            save()
        evaluate(entry, final)
        checkpoint, digest = final, entry["digest"]
    return [rounds[k] for k in sorted(rounds) if k <= args.rounds]


def resume_state(args: argparse.Namespace) -> tuple[dict | None, str | None]:
    """The run state for ``--output-dir`` (dagger.json's, or a new one), or None and why the
    output dir cannot be resumed with these arguments."""
    current = {name: getattr(args, name) for name in RESUME_FLAGS}
    current["policy_path"] = checkpoint_digest(args.policy_path)  # its weights, wherever they are
    location = dataset_location(args.dataset_root, args.output_dir)
    path = args.output_dir / STATE_FILE
    if not path.is_file():
        if any(args.output_dir.glob("round_*")):
            return None, f"--output-dir {args.output_dir} holds round_* folders but no {STATE_FILE}; choose another"
        return {"settings": current | location, "policy_path": str(args.policy_path), "rounds": []}, None
    try:
        state = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        return None, f"{path}: not valid JSON ({e.msg}, line {e.lineno}); repair it or choose another --output-dir"
    if not isinstance(state, dict) or "settings" not in state:
        return None, f"{path} was not written by this ilsrd-dagger (no settings); choose another --output-dir"
    saved = state["settings"]
    that_run = {**saved, "policy_path": f"{state['policy_path']}, other weights"}
    differ = [f"--{k.replace('_', '-')} {getattr(args, k)} (that run: {that_run.get(k)})"
              for k in RESUME_FLAGS if saved.get(k) != current[k]]
    if not any(saved.get(k) == v for k, v in location.items()):
        differ.insert(0, f"--dataset-root {args.dataset_root} (that run: {saved.get('dataset_root')})")
    if differ:
        return None, (f"--output-dir {args.output_dir} holds a run with other settings: {', '.join(differ)}; "
                      "rerun with that run's settings to resume it, or choose another --output-dir")
    state["settings"] = saved | location  # where it is now, so the next move is judged from here
    return state, None


def main(argv=None) -> None:
    from ..dataset_tools import record as rec

    p = argparse.ArgumentParser(prog="ilsrd-dagger", description=__doc__.split("\n\n")[0])
    p.add_argument("--dataset-root", type=Path, required=True, help="an ilsrd-record dataset (grown in place)")
    p.add_argument("--repo-id", default="local/spacecraft_docking_mpc")
    p.add_argument("--policy-path", type=Path, required=True, help="a pretrained_model folder to start from")
    p.add_argument("--output-dir", type=Path, default=Path("outputs/dagger"))
    p.add_argument("--rounds", type=int, default=1)
    p.add_argument("--rollouts", type=int, default=20, help="policy rollouts per round (stepped together)")
    p.add_argument("--rollout-steps", type=int, default=EPISODE_STEPS)
    p.add_argument("--label-every", type=int, default=20)
    p.add_argument("--segment-steps", type=int, default=100)
    p.add_argument("--near-port", type=float, nargs=2, default=None, metavar=("RADIUS", "STEPS"),
                   help="also label every STEPS-th state while the rollout is within RADIUS m of the docking port "
                        "and not yet docked (the last metres, where a learner arriving too fast must brake)")
    p.add_argument("--near-chief", type=float, nargs=2, default=None, metavar=("BRAKING", "STEPS"),
                   help="also label every STEPS-th state from which stopping short of the chief's keep-out sphere "
                        "takes more than BRAKING N/kg (closing speed² / 2·gap), until docked: the fast approaches "
                        "a learner collides from")
    p.add_argument("--train-steps", type=int, default=4000)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--eval-episodes", type=int, default=0, help="held-out episodes scored after each round")
    p.add_argument("--eval-seed", type=int, default=seed_ranges.first("validation"),
                   help="first validation seed of the per-round score (the validation range)")
    p.add_argument("--eval-steps", type=int, default=EPISODE_STEPS)
    p.add_argument("--seed", type=int, default=seed_ranges.first("dagger"),
                   help="first rollout seed (the dagger range, disjoint from every other role's)")
    p.add_argument("--workers", type=int, default=1, help="expert labelling processes")
    parallel.add_arguments(p, "the expert labels segments (the policy rollouts are batched in this process)")
    p.add_argument("--num-workers", type=int, default=0, help="lerobot-train data-loading workers (0: in-process)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--decay-lr", type=float, default=None,
                   help="fine-tunes decay the learning rate along a cosine to this (ilsrd's scheduler_decay_lr); "
                        "default: the checkpoint's own schedule")
    p.add_argument("--expert", choices=rec.EXPERTS, default=None,
                   help="the labeller of the new segments: mpc (the MPC planning on the nominal model), mpc_privileged "
                        "(the MPC planning on the segment's true plant), pd; default: the dataset's")
    p.add_argument("--randomize", nargs="+", default=None, metavar="PRESET|KEY=LO:HI",
                   help="roll out and label on per-episode plants drawn from these ranges (as ilsrd-record's "
                        "--randomize; each segment flies its rollout's plant); default: the dataset's")
    p.add_argument("--dart-sigma", type=float, default=None, metavar="FRACTION",
                   help="DART while labelling: the EXECUTED action is the expert's plus Gaussian noise of std "
                        "FRACTION × the action bound, clipped to the bounds; the recorded label is the expert's "
                        "clean action; default: the dataset's")
    args = p.parse_args(argv)
    parallel.check_arguments(p, args)
    if args.dart_sigma is not None and not 0 <= args.dart_sigma <= 1:  # also refuses nan
        p.error(f"--dart-sigma must be in [0, 1] (a fraction of the action bound), got {args.dart_sigma}")
    try:
        rec.parse_randomize(args.randomize or [])
    except ValueError as e:
        p.error(f"--randomize: {e}")
    for name in ("rounds", "rollouts", "rollout_steps", "label_every", "segment_steps", "train_steps",
                 "batch_size", "workers", "eval_steps"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    for name in ("eval_episodes", "eval_seed", "seed", "num_workers"):
        if getattr(args, name) < 0:
            p.error(f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
    if args.decay_lr is not None and not (math.isfinite(args.decay_lr) and args.decay_lr >= 0):
        p.error(f"--decay-lr must be finite and >= 0, got {args.decay_lr}")
    for name, threshold, unit in (("near_port", "RADIUS", "m"), ("near_chief", "BRAKING", "N/kg")):
        if getattr(args, name) is None:
            continue
        flag, (value, every) = f"--{name.replace('_', '-')}", getattr(args, name)
        if not (math.isfinite(value) and value > 0):
            p.error(f"{flag} {threshold} must be finite and > 0 ({unit}), got {value}")
        if not (every >= 1 and every == int(every)):
            p.error(f"{flag} STEPS must be an integer >= 1, got {every}")
        setattr(args, name, [value, int(every)])
    if args.rollouts > ROUND_SEED_STRIDE:
        p.error(f"--rollouts must be <= {ROUND_SEED_STRIDE} (round r rolls out seeds seed+{ROUND_SEED_STRIDE}·r+i), "
                f"got {args.rollouts}")
    try:  # rollouts in the dagger range; per-round scores on validation seeds, never on test seeds
        seed_ranges.check("dagger", args.seed, ROUND_SEED_STRIDE * args.rounds + args.rollouts)
        seed_ranges.check("validation", args.eval_seed, args.eval_episodes, "--eval-seed")
    except ValueError as e:
        p.error(str(e))
    if not (args.dataset_root / "meta" / "info.json").is_file():
        p.error(f"--dataset-root {args.dataset_root} is not a LeRobot dataset (no meta/info.json)")
    try:
        recorded = rec.load_settings(args.dataset_root)
    except ValueError as e:
        p.error(f"--dataset-root: {e}")
    try:
        labelling_settings(recorded, args).make_env().close()
    except ValueError as e:  # e.g. a noise range over a dataset recorded with fixed noise
        p.error(f"--expert/--randomize/--dart-sigma on this dataset's settings: {e}")
    if not (args.policy_path / "config.json").is_file() or not (args.policy_path / "model.safetensors").is_file():
        p.error(f"--policy-path {args.policy_path} is not a pretrained_model folder (no config.json/model.safetensors)")
    try:
        check_checkpoint_files(args.policy_path)
    except ValueError as e:
        p.error(f"--policy-path: {e}")
    state, why_not = resume_state(args)
    if state is None:
        p.error(why_not)
    create_output_dir(args.output_dir, "ilsrd-dagger")
    try:
        run(args, state)
    except subprocess.CalledProcessError as e:
        sys.exit(f"ilsrd-dagger: error: {Path(e.cmd[0]).name} exited with status {e.returncode} (its output is above); "
                 "rerun the same command to resume")
    except (parallel.WorkerLost, parallel.BackendUnavailable) as e:
        sys.exit(f"ilsrd-dagger: error: {e}; the labelled segments are saved, rerun the same command to resume")


if __name__ == "__main__":
    main()
