"""`ilsrd-benchmark`: every controller, closed loop through the physics, under the paper's protocols.

Writes into ``--output-dir``: ``episodes.jsonl`` (one line per finished episode: its key,
controller, protocol, seed, initial state, all metrics), ``trajectories/<protocol>/<controller>/
s<seed>-<key>.npz``, ``results.json`` (this command's episodes plus per-controller summaries),
``report.md`` (tables in the paper's layout) and ``fig_<protocol>.png``. An episode's key is the
digest of everything that determines it (`episode_settings`), so a rerun into the same output
dir reuses exactly the episodes it would compute again — an interrupted run resumes — and
computes the rest; the report and results.json hold only the current command's episodes.

``--safety-filter none,asif`` runs every controller once per mode, side by side: with ``asif``
the env's run-time assurance (`lerobot_ilsrd.envs.safety`) sits between the controller and the
thrusters, and the row is labelled "<controller> + ASIF"; each episode records the filter's
interventions and backup steps, and every table counts collisions with the chief.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from .. import parallel
from ..output_dir import create_output_dir
from ..envs.task import EPISODE_STEPS
from ..dataset_tools.provenance import (CorruptFileError, append_jsonl, checkpoint_digest, read_jsonl, settings_digest,
                                       write_atomic)
from ..dataset_tools import seeds
from ..envs import metrics
from ..envs.rollout import Trajectory, rollout, rollout_batch
from ..envs.safety import SAFETY_FILTERS
from . import report
from ..controllers.registry import CONTROLLERS, make_controller, parse_checkpoints
from .protocols import HELDOUT_SEED, PROTOCOLS, Episode, Protocol, make_protocol, with_safety_filter

EPISODES_FILE = "episodes.jsonl"


def episode_settings(protocol: Protocol, episode: Episode, name: str, checkpoint: str | None,
                     episode_steps: int) -> dict:
    """Everything that determines an episode's outcome (`checkpoint`: the weights' digest)."""
    return {"protocol": protocol.name, "env_kwargs": protocol.env_kwargs, "seed": episode.seed,
            "initial_state": episode.initial_state, "episode_steps": episode_steps, "controller": name,
            "checkpoint": checkpoint}


def load_done(out: Path) -> dict[str, dict]:
    """The finished episodes in `out` by key (raises `CorruptFileError` for a corrupt line)."""
    done = {r["key"]: r for r in read_jsonl(out / EPISODES_FILE) if "key" in r}  # keyless: older format
    for r in done.values():  # rows written before the safety columns: no filter ran
        r["metrics"].setdefault("collided", r["status"] == "crashed")
        r["metrics"].setdefault("filter_interventions", 0)
        r["metrics"].setdefault("filter_backups", 0)
    return done


def save_episode(out: Path, key: str, settings: dict, traj: Trajectory, task) -> dict:
    path = out / "trajectories" / settings["protocol"] / settings["controller"] / f"s{settings['seed']}-{key}.npz"
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, states=traj.states, observations=traj.observations, actions=traj.actions)
    # initial_state: where it started (for the heldout protocol, drawn by the env from the seed)
    row = {"key": key, **settings, "initial_state": traj.states[0].tolist(), "status": traj.status,
           "trajectory": str(path.relative_to(out)),
           "metrics": {**metrics.episode_metrics(traj.states, traj.actions, task),
                       "collided": traj.status == "crashed", "filter_interventions": traj.filter_interventions,
                       "filter_backups": traj.filter_backups}}
    append_jsonl(out / EPISODES_FILE, row)
    return row


_WORKER_SETUP: dict = {}  # in a worker: (controller, checkpoint, protocol, steps) → (env, controller)


def _episodes_in_worker(name: str, checkpoint: Path | parallel.Shipped | None, protocol: Protocol,
                        episode_steps: int, episodes: list[Episode]) -> list[Trajectory]:
    """Episodes in a worker process, local or Ray: all in one batch for a learned policy (one
    forward pass per step), else one after another. Its env and controller are built once per
    worker; `checkpoint` is a path there or a folder shipped through Ray (`parallel.ship`)."""
    import lerobot_ilsrd  # noqa: F401  (registers the env in a spawned worker)

    checkpoint = parallel.local_copy(checkpoint)
    key = (name, str(checkpoint), protocol.name, json.dumps(protocol.env_kwargs, sort_keys=True), episode_steps)
    if key not in _WORKER_SETUP:
        env = protocol.make_env(episode_steps)
        _WORKER_SETUP[key] = env, make_controller(name, env, checkpoint)
    return _run_group(*_WORKER_SETUP[key], protocol, episode_steps, episodes)


def _run_group(env, controller, protocol: Protocol, episode_steps: int, episodes: list[Episode]) -> list[Trajectory]:
    """`episodes` in one batch for a learned policy (one forward pass per step), else one after another on `env`."""
    if hasattr(controller, "act_batch"):
        envs = [protocol.make_env(episode_steps) for _ in episodes]
        return rollout_batch(envs, controller, [e.reset_kwargs() for e in episodes])
    return [rollout(env, controller, **e.reset_kwargs()) for e in episodes]


def _rollouts(name: str, checkpoint: Path | None, digest: str | None, protocol: Protocol, episode_steps: int,
              episodes: list[Episode], env, batch_size: int, workers: int, backend: str, ray_address: str | None):
    """(episode, trajectory) as each finishes. A learned policy steps `batch_size` envs at once;
    here in this process on the local backend, else in tasks of `backend` (`parallel.run_tasks`,
    at most `workers` at a time: one batch or one episode a task, the checkpoint shipped to Ray's
    workers; on Ctrl-C or a failed task the finished episodes are saved, the rest dropped). `env`:
    the protocol's, for the controller built here."""
    controller = make_controller(name, env, checkpoint)
    group = batch_size if hasattr(controller, "act_batch") else 1
    groups = [episodes[i:i + group] for i in range(0, len(episodes), group)]
    if backend == "local" and (group > 1 or workers == 1):
        for g in groups:
            yield from zip(g, _run_group(env, controller, protocol, episode_steps, g))
        return
    if backend == "ray" and checkpoint is not None:
        parallel.connect_ray(ray_address, workers)
        checkpoint = parallel.ship(checkpoint, digest)
    tasks = [(name, checkpoint, protocol, episode_steps, g) for g in groups]
    for i, trajs in parallel.run_tasks(_episodes_in_worker, tasks, min(workers, len(tasks)), backend, ray_address):
        yield from zip(groups[i], trajs)


def evaluate(name: str, checkpoint: Path | None, protocol: Protocol, out: Path, episode_steps: int,
             batch_size: int, done: dict, workers: int = 1, backend: str = "local",
             ray_address: str | None = None) -> list[dict]:
    """Run the protocol's episodes for one controller that are not in `done` (`_rollouts`: batched
    when it can, over `workers` tasks of `backend`; `done` is updated); returns all its rows in
    protocol order, with their `index` in it."""
    from tqdm import tqdm

    digest = None if checkpoint is None else checkpoint_digest(checkpoint)
    settings = {e.index: episode_settings(protocol, e, name, digest, episode_steps) for e in protocol.episodes}
    keys = {i: settings_digest(s) for i, s in settings.items()}
    todo = [e for e in protocol.episodes if keys[e.index] not in done]
    if todo:
        env = protocol.make_env(episode_steps)
        task = metrics.DockingTask.from_env(env)
        bar = tqdm(total=len(protocol.episodes), initial=len(protocol.episodes) - len(todo),
                   desc=f"{protocol.name}: {row_label(name, protocol.env_kwargs.get('safety_filter', 'none'))}",
                   unit="ep")
        finished = _rollouts(name, checkpoint, digest, protocol, episode_steps, todo, env, batch_size, workers,
                             backend, ray_address)
        for episode, traj in finished:
            key = keys[episode.index]
            done[key] = save_episode(out, key, settings[episode.index], traj, task)
            bar.update()
        bar.close()
    return [{**done[keys[e.index]], "index": e.index} for e in protocol.episodes]


def row_label(name: str, safety_filter: str) -> str:
    """A table row's label: the controller's, with the safety filter it flew behind."""
    label = CONTROLLERS[name].label
    return label if safety_filter == "none" else f"{label} + {safety_filter.upper()}"


def write_outputs(out: Path, protocols: list[Protocol], rows: dict[str, dict[str, list[dict]]],
                  args_record: dict) -> str:
    """report.md, results.json and the figures from `rows[protocol][row label]` (this command's)."""
    sections = [f"# lerobot-ilsrd benchmark\n\nGenerated {datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC. "
                f"Command settings: `{json.dumps(args_record)}`.\n"]
    summaries = {}
    for protocol in protocols:
        by_label = rows[protocol.name]
        per_label = {label: [r["metrics"] for r in eps] for label, eps in by_label.items()}
        summaries[protocol.name] = {label: metrics.summarize(m) for label, m in per_label.items()}
        sections.append(f"## Protocol `{protocol.name}` ({len(protocol.episodes)} episodes per controller, "
                        f"env kwargs {protocol.env_kwargs or 'nominal'})\n\n{report.table(per_label)}\n")
        first = {label: np.load(out / eps[0]["trajectory"])["states"] for label, eps in by_label.items()}
        fig = out / f"fig_{protocol.name}.png"
        env = protocol.make_env(10)
        target = np.r_[env.unwrapped.target_position, np.zeros(3), env.unwrapped.target_quaternion, np.zeros(3)]
        report.plot_errors(first, target, env.unwrapped.dt, fig,
                           f"{protocol.name}: errors from start state 1 (episode {protocol.episodes[0].index})")
        sections.append(f"![{protocol.name}]({fig.name})\n")
    sections.append("## The paper's numbers, for comparison\n\n" + report.paper_table() + "\n\n"
                    "SEC is the stepwise work of the applied wrench (J per step); `SEC inv. dyn.` recovers the "
                    "wrench from the states by central differences, as the paper does for state-predicting "
                    "policies. CS is the first step of a 20-step window whose mean error to the final state is "
                    "<= 0.05 (NA where an episode never settles: `metrics.convergence_step`); `CS argmin` reads the "
                    "paper's sentence literally, the window of minimum mean error, which is the last one (T - 19) "
                    "on any trajectory still moving at its end.\n")
    text = "\n".join(sections)
    write_atomic(out / "report.md", text)
    episodes = [r for by_name in rows.values() for eps in by_name.values() for r in eps]
    write_atomic(out / "results.json", json.dumps({"settings": args_record, "summaries": summaries,
                                                   "episodes": episodes}, indent=1))
    return text


def add_controller_arguments(p: argparse.ArgumentParser) -> None:
    """``--controllers`` and ``--checkpoint`` (read back by `resolve_controllers`)."""
    p.add_argument("--controllers", default="mpc,pid", help=f"comma list of {','.join(CONTROLLERS)}")
    p.add_argument("--checkpoint", action="append", default=[], metavar="NAME=PATH",
                   help="checkpoint of a learned controller, e.g. "
                        "ilsrd=outputs/dagger/round_03/checkpoints/last/pretrained_model")
    p.add_argument("--safety-filter", default="none",
                   help=f"comma list of {','.join(SAFETY_FILTERS)}: every controller flies once behind each "
                        "(asif: the env's run-time assurance, lerobot_ilsrd.envs.safety)")


def comma_list(p: argparse.ArgumentParser, value: str, kind: str, known, flag: str | None = None) -> list[str]:
    """The names of a comma list given to `flag` (default ``--<kind>s``), each one of `known`
    (else a parser error)."""
    flag = flag or f"--{kind}s"
    names = [c.strip() for c in value.split(",") if c.strip()]
    if not names:
        p.error(f"{flag}: no {kind} given; choose from {','.join(known)}")
    for c in names:
        if c not in known:
            p.error(f"{flag}: unknown {kind} {c!r}; choose from {','.join(known)}")
    return names


def resolve_controllers(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """args.controllers as a checked list, args.checkpoints as {name: path} and args.safety_filters
    as a checked list."""
    args.controllers = comma_list(p, args.controllers, "controller", CONTROLLERS)
    args.safety_filters = comma_list(p, args.safety_filter, "safety filter", SAFETY_FILTERS, "--safety-filter")
    try:
        args.checkpoints = parse_checkpoints(args.checkpoint, args.controllers)
    except ValueError as e:
        p.error(str(e))


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="ilsrd-benchmark", description=__doc__.split("\n\n")[0])
    add_controller_arguments(p)
    p.add_argument("--protocols", default="paper", help=f"comma list of {','.join(PROTOCOLS)}")
    p.add_argument("--initial-states", type=int, default=5, help="paper protocol: fixed start states")
    p.add_argument("--runs", type=int, default=5, help="paper protocol: runs per start state")
    p.add_argument("--episodes", type=int, default=20, help="heldout protocol: episodes")
    p.add_argument("--seed", type=int, default=HELDOUT_SEED,
                   help="heldout protocol: first seed (test range by default; the validation range for choices)")
    p.add_argument("--noise-scale", type=float, default=1.0,
                   help="disturbed: multiple of the default sensor noise (protocols.SENSOR_NOISE_STD)")
    p.add_argument("--mass-factor", type=float, default=1.2, help="mismatch: true mass / nominal")
    p.add_argument("--inertia-factor", type=float, default=1.2, help="mismatch: true inertia / nominal")
    p.add_argument("--episode-steps", type=int, default=EPISODE_STEPS)
    p.add_argument("--batch-size", type=int, default=25, help="envs stepped together for learned policies")
    p.add_argument("--workers", type=int, default=1,
                   help="processes for controllers that act on one env at a time (MPC, PID, PD, SAC, D4PG)")
    parallel.add_arguments(p, "the episodes of those controllers")
    p.add_argument("--output-dir", type=Path, default=Path("outputs/benchmark"))
    args = p.parse_args(argv)
    parallel.check_arguments(p, args)
    resolve_controllers(p, args)
    args.protocols = comma_list(p, args.protocols, "protocol", PROTOCOLS)
    for name in ("initial_states", "runs", "episodes", "episode_steps", "batch_size", "workers"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    role = seeds.role_of(args.seed)
    if "heldout" in args.protocols and (role not in ("validation", "test")
                                        or seeds.role_of(args.seed + args.episodes - 1) != role):
        p.error(f"--seed {args.seed} with --episodes {args.episodes}: heldout seeds must lie in the validation or "
                f"test seed range ({seeds.SEED_RANGES['validation']}, {seeds.SEED_RANGES['test']})")
    if not (math.isfinite(args.noise_scale) and args.noise_scale >= 0):
        p.error(f"--noise-scale must be finite and >= 0, got {args.noise_scale}")
    for name in ("mass_factor", "inertia_factor"):
        if not (math.isfinite(getattr(args, name)) and getattr(args, name) > 0):
            p.error(f"--{name.replace('_', '-')} must be finite and > 0, got {getattr(args, name)}")
    return args


def main(argv=None) -> None:
    import torch

    import lerobot_ilsrd  # noqa: F401

    torch.set_num_threads(1)  # batch-1 inference gains nothing from threads and suffers from contention
    args = parse_args(argv)
    create_output_dir(args.output_dir, "ilsrd-benchmark")
    try:
        done = load_done(args.output_dir)
    except CorruptFileError as e:
        sys.exit(f"ilsrd-benchmark: error: {e}")
    protocols = [make_protocol(name, initial_states=args.initial_states, runs=args.runs, episodes=args.episodes,
                               seed=args.seed, noise_scale=args.noise_scale, mass_factor=args.mass_factor,
                               inertia_factor=args.inertia_factor) for name in args.protocols]
    try:
        rows = {protocol.name: {row_label(name, mode): evaluate(
                    name, args.checkpoints.get(name), with_safety_filter(protocol, mode), args.output_dir,
                    args.episode_steps, args.batch_size, done, args.workers, args.backend, args.ray_address)
                    for mode in args.safety_filters for name in args.controllers} for protocol in protocols}
    except (parallel.WorkerLost, parallel.BackendUnavailable) as e:
        sys.exit(f"ilsrd-benchmark: error: {e}; the finished episodes are saved, rerun the same command to resume")
    record = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items() if k != "checkpoints"}
    record["checkpoints"] = {k: {"path": str(v), "digest": checkpoint_digest(v)} for k, v in args.checkpoints.items()}
    print(write_outputs(args.output_dir, protocols, rows, record))
    print(f"\nwritten: {args.output_dir / 'report.md'}", file=sys.stderr)


if __name__ == "__main__":
    main()
