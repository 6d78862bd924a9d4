"""`ilsrd-record`: expert demonstrations of `SpacecraftDocking-v0` as a LeRobotDataset (v3).

Each episode (or group of short episodes) is recorded by a worker into its own small
LeRobotDataset under ``<root>.parts/<key>`` (e.g. ``seed-000007``; finalized, then renamed into
place: a part either exists whole or not at all), and the parts are merged into ``<root>`` with
LeRobot's `aggregate_datasets`.
So Ctrl-C or a killed worker loses at most the episodes in flight, ``<root>`` is always a
loadable dataset, and ``--resume`` merges what is there with what is still to record.

Per-episode metadata (seed, initial state, solver failures, status, docking, CS, SEC, ...)
is kept beside LeRobot's own files in ``meta/ilsrd_episodes.jsonl``, one line per episode in
episode-index order; the recording settings are in ``meta/ilsrd_recording.json``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import shutil
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..envs import dynamics as dyn
from ..envs import metrics
from ..envs.docking_env import TASK_DESCRIPTION

FPS = 10
EPISODES_FILE = "meta/ilsrd_episodes.jsonl"
SETTINGS_FILE = "meta/ilsrd_recording.json"
REPO_ID_PATTERN = re.compile(r"^[A-Za-z0-9][\w.-]*/[A-Za-z0-9][\w.-]*$")
FEATURES = {
    "observation.state": {"dtype": "float32", "shape": (dyn.STATE_DIM,), "names": list(dyn.STATE_NAMES)},
    "action": {"dtype": "float32", "shape": (dyn.ACTION_DIM,), "names": list(dyn.ACTION_NAMES)},
    "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
    "next.done": {"dtype": "bool", "shape": (1,), "names": None},
}


@dataclass(frozen=True)
class RecordingSettings:
    """What determines an episode besides its seed (must match when resuming)."""

    expert: str = "mpc"
    episode_steps: int = 2500
    obs_noise_std: float = 0.0
    action_noise_std: tuple[float, float] = (0.0, 0.0)  # executed-action noise: N/kg, N·m
    separation_range: tuple[float, float] = (75.0, 125.0)
    max_initial_rate: float = 1.0
    env_kwargs: dict = field(default_factory=dict)
    # Coverage episodes (see `coverage_start`): their length, range (m from the chief) and top speed (m/s).
    coverage_steps: int = 300
    coverage_range: tuple[float, float] = (1.2, 125.0)
    max_initial_speed: float = 1.0

    def make_env(self):
        import gymnasium as gym

        return gym.make("SpacecraftDocking-v0", max_episode_steps=self.episode_steps,
                        obs_noise_std=self.obs_noise_std, separation_range=self.separation_range,
                        max_initial_rate=self.max_initial_rate, **self.env_kwargs)


@dataclass(frozen=True)
class EpisodeJob:
    """One episode to record: `key` names its part and its metadata line; it starts from
    `reset(seed)` or, if given, from `initial_state`, and runs at most `steps` steps."""

    key: str
    seed: int
    initial_state: tuple[float, ...] | None = None
    steps: int | None = None


def coverage_start(rng: np.random.Generator, settings: RecordingSettings) -> np.ndarray:
    """A start state spread over everything a learner may visit (coverage, not the paper's
    task): position in a uniform direction at a distance log-uniform in `coverage_range` from
    the chief, velocity in a uniform direction with a speed log-uniform in
    [1 mm/s, max_initial_speed), attitude uniform on SO(3), body rate uniform in
    [−max_initial_rate, max_initial_rate)³ rad/s. Log-uniform, because the last metres and the
    slow drifts, where docking needs centimetre precision, would otherwise be a few per cent of
    the starts."""
    def direction() -> np.ndarray:
        u = rng.standard_normal(3)
        return u / np.linalg.norm(u)

    def log_uniform(lo: float, hi: float) -> float:
        return float(np.exp(rng.uniform(np.log(lo), np.log(hi)))) if hi > lo else lo

    r = log_uniform(*settings.coverage_range) * direction()
    v = (log_uniform(1e-3, settings.max_initial_speed) if settings.max_initial_speed > 1e-3 else 0.0) * direction()
    q = rng.standard_normal(4)
    w = rng.uniform(-settings.max_initial_rate, settings.max_initial_rate, 3)
    return np.concatenate([r, v, q / np.linalg.norm(q), w])


def seed_jobs(seed: int, num_episodes: int) -> list[EpisodeJob]:
    return [EpisodeJob(f"seed-{s:06d}", s) for s in range(seed, seed + num_episodes)]


def coverage_jobs(seed: int, num_episodes: int, settings: RecordingSettings) -> list[EpisodeJob]:
    """Short episodes from `coverage_start` states (drawn from the seed, so resumable)."""
    return [EpisodeJob(f"coverage-{s:06d}", s, tuple(coverage_start(np.random.default_rng([s, 2]), settings).tolist()),
                       settings.coverage_steps) for s in range(seed, seed + num_episodes)]


def make_expert(name: str, env):
    """The expert controller by name: ``mpc`` (the paper's expert) or ``pd`` (fast reference)."""
    if name == "mpc":
        from .mpc import MPCExpert

        return MPCExpert.from_env(env)
    if name == "pd":
        from .pd import PDController

        return PDController.from_env(env)
    raise ValueError(f"expert must be 'mpc' or 'pd', got {name!r}")


def record_part(jobs: list[EpisodeJob], settings: RecordingSettings, part_dir: Path, repo_id: str,
                position: int = 0) -> list[dict]:
    """Record `jobs` as the episodes of one LeRobotDataset at `part_dir` (written under a
    ``.tmp`` name and renamed when finalized); returns their metadata."""
    import datasets
    import lerobot_ilsrd  # noqa: F401  (registers the env in spawned workers)
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    datasets.disable_progress_bars()
    # State-only datasets never decode video: the video-backend warning is noise here.
    logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)

    env = settings.make_env()
    expert = make_expert(settings.expert, env)
    tmp = part_dir.with_name(part_dir.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    ds = LeRobotDataset.create(repo_id=repo_id, fps=FPS, features=FEATURES, root=tmp, use_videos=False)
    metas = [_record_episode(ds, env, expert, job, settings, position) for job in jobs]
    ds.finalize()
    (tmp / EPISODES_FILE).write_text("".join(json.dumps(m) + "\n" for m in metas))
    os.replace(tmp, part_dir)
    return metas


def _record_episode(ds, env, expert, job: EpisodeJob, settings: RecordingSettings, position: int) -> dict:
    """Run the expert for one episode, adding its frames to `ds`; returns the episode's metadata."""
    from tqdm import tqdm

    rng = np.random.default_rng([job.seed, 1])  # executed-action noise, independent of the env's stream
    noise = np.repeat(np.asarray(settings.action_noise_std, dtype=float), 3)
    options = None if job.initial_state is None else {"initial_state": np.asarray(job.initial_state)}
    obs, info = env.reset(seed=job.seed, options=options)
    expert.reset()
    base = env.unwrapped
    states, actions = [base.state], []
    steps = settings.episode_steps if job.steps is None else job.steps
    for _ in tqdm(range(steps), desc=job.key, unit="step", leave=False,
                  position=position, mininterval=1.0, disable=None):
        label = expert.act(obs["agent_pos"])
        executed = label + noise * rng.standard_normal(6) if noise.any() else label
        next_obs, reward, terminated, truncated, info = env.step(executed)
        done = terminated or truncated
        ds.add_frame({"observation.state": obs["agent_pos"],
                      "action": np.clip(label, base.action_low, base.action_high).astype(np.float32),
                      "next.reward": np.array([reward], np.float32), "next.done": np.array([done]),
                      "task": TASK_DESCRIPTION})
        states.append(base.state)
        actions.append(info["applied_action"])
        obs = next_obs
        if done:
            break
    ds.save_episode()
    m = metrics.episode_metrics(np.asarray(states), np.asarray(actions), metrics.DockingTask.from_env(env))
    return {"key": job.key, "seed": job.seed, "length": len(actions), "initial_state": states[0].tolist(),
            "status": info["status"], "docked": m["success"], "dock_step": m["dock_step"], "cs": m["cs"],
            "sec": m["sec"], "ttp": m["ttp"], "trp": m["trp"], "esr": m["esr"],
            "solver_failures": int(getattr(expert, "solver_failures", 0))}


# --------------------------------------------------------------------------- bookkeeping
def parts_dir(root: Path) -> Path:
    return root.with_name(root.name + ".parts")


def completed_parts(root: Path) -> dict[str, Path]:
    """Finished parts (half-written ``.tmp`` ones are not listed) by name, in name order."""
    pdir = parts_dir(root)
    if not pdir.is_dir():
        return {}
    return {p.name: p for p in sorted(pdir.iterdir()) if p.is_dir() and not p.name.endswith(".tmp")}


def part_episodes(part: Path) -> list[dict]:
    return [json.loads(line) for line in (part / EPISODES_FILE).read_text().splitlines() if line.strip()]


def completed_keys(root: Path) -> set[str]:
    """Job keys already recorded, merged into `root` or waiting in its finished parts."""
    return {e["key"] for e in recorded_episodes(root)} | {
        e["key"] for part in completed_parts(root).values() for e in part_episodes(part)}


def recorded_episodes(root: Path) -> list[dict]:
    path = root / EPISODES_FILE
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def merge(root: Path, repo_id: str) -> int:
    """Merge ``<root>`` (if any) and all finished parts into ``<root>``; returns episode count."""
    from lerobot.datasets.aggregate import aggregate_datasets

    parts = completed_parts(root)
    if not parts:
        return len(recorded_episodes(root))
    existing = recorded_episodes(root)
    sources = ([root] if existing else []) + list(parts.values())
    episodes = existing + [e for part in parts.values() for e in part_episodes(part)]
    staging = root.with_name(root.name + ".merging")
    shutil.rmtree(staging, ignore_errors=True)
    aggregate_datasets(repo_ids=[repo_id] * len(sources), aggr_repo_id=repo_id, roots=sources, aggr_root=staging)
    (staging / EPISODES_FILE).write_text("".join(json.dumps(e) + "\n" for e in episodes))
    shutil.copy(root / SETTINGS_FILE, staging / SETTINGS_FILE)
    write_card(staging, repo_id, episodes)
    # Swap in the merged dataset; the old one is removed only once the new one is complete.
    old = root.with_name(root.name + ".old")
    shutil.rmtree(old, ignore_errors=True)
    os.replace(root, old)
    os.replace(staging, root)
    shutil.rmtree(old)
    for p in parts.values():
        shutil.rmtree(p)
    return len(episodes)


def write_card(root: Path, repo_id: str, episodes: list[dict]) -> None:
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.utils import create_lerobot_dataset_card

    settings = json.loads((root / SETTINGS_FILE).read_text())
    docked = sum(e["docked"] for e in episodes)
    text = (f"Expert demonstrations of 6-DOF spacecraft rendezvous and docking (`SpacecraftDocking-v0`, "
            f"lerobot-ilsrd), recorded by the `{settings['expert']}` expert at {FPS} fps: {len(episodes)} episodes, "
            f"{docked} docked. `observation.state` = relative position (m, LVLH), velocity (m/s), attitude "
            f"quaternion (scalar first), body rate (rad/s); `action` = thrust acceleration (N/kg, LVLH) and "
            f"torque (N·m, body). Settings: `{json.dumps(settings)}`. Per-episode metadata: `{EPISODES_FILE}`.")
    info = LeRobotDatasetMetadata(repo_id, root=root).info
    card = create_lerobot_dataset_card(tags=["spacecraft", "docking", "mpc", "lerobot-ilsrd"], dataset_info=info,
                                       repo_id=repo_id, dataset_description=text, license="apache-2.0")
    card.save(str(root / "README.md"))


def create_root(root: Path, repo_id: str, settings: RecordingSettings) -> None:
    """An empty LeRobotDataset at `root` with the recording settings, so merges have a base."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset.create(repo_id=repo_id, fps=FPS, features=FEATURES, root=root, use_videos=False)
    ds.finalize()
    (root / SETTINGS_FILE).write_text(json.dumps(asdict(settings)))


def load_settings(root: Path) -> RecordingSettings:
    saved = json.loads((root / SETTINGS_FILE).read_text())
    return RecordingSettings(**{k: tuple(v) if isinstance(v, list) else v for k, v in saved.items()})


# --------------------------------------------------------------------------- orchestration
def record(repo_id: str, root: Path, num_episodes: int, seed: int, settings: RecordingSettings,
           workers: int = 1, resume: bool = False, coverage_episodes: int = 0) -> int:
    """Record until the episodes for seeds seed … seed+num_episodes−1 (the paper's starts) and
    `coverage_episodes` coverage episodes (seeds from `seed` too) all exist; returns the
    dataset's episode count."""
    if root.exists() and not resume:
        raise FileExistsError(f"--root {root} already exists: pass --resume to continue it, or choose another root")
    if resume and root.exists():
        if load_settings(root) != settings:
            raise ValueError(f"--resume with different settings: dataset has {load_settings(root)}, asked for {settings}")
    else:
        create_root(root, repo_id, settings)
    n = run_jobs(repo_id, root, seed_jobs(seed, num_episodes), settings, workers)
    if coverage_episodes:
        # Short episodes are grouped: a part then holds about one full episode's frames.
        n = run_jobs(repo_id, root, coverage_jobs(seed, coverage_episodes, settings), settings, workers,
                     group=max(1, settings.episode_steps // settings.coverage_steps))
    return n


def run_jobs(repo_id: str, root: Path, jobs: list[EpisodeJob], settings: RecordingSettings,
             workers: int = 1, group: int = 1) -> int:
    """Record the jobs not yet in `root` (or its parts), `group` episodes per part, and merge;
    returns the episode count. Parts are the unit of loss on a kill and of merge cost (about
    a second each), so short episodes (expert relabelling) are best grouped."""
    from tqdm import tqdm

    parts_dir(root).mkdir(parents=True, exist_ok=True)
    done = completed_keys(root)
    todo = [j for j in jobs if j.key not in done]
    groups = [todo[i:i + group] for i in range(0, len(todo), group)]
    overall = tqdm(total=len(jobs), initial=len(jobs) - len(todo), desc="episodes", unit="ep")
    try:
        if workers == 1:
            for g in groups:
                metas = record_part(g, settings, parts_dir(root) / g[0].key, repo_id)
                overall.update(len(metas))
                overall.set_postfix(docked=metas[-1]["docked"])
        else:
            _record_in_pool(groups, settings, root, repo_id, workers, overall)
    except KeyboardInterrupt:
        overall.close()
        n = merge(root, repo_id)
        print(f"\ninterrupted: {n} episodes saved in {root}; rerun with --resume to continue", file=sys.stderr)
        raise
    overall.close()
    n = merge(root, repo_id)
    shutil.rmtree(parts_dir(root), ignore_errors=True)
    return n


def _record_in_pool(groups, settings, root, repo_id, workers, overall) -> None:
    """Parts in `workers` processes; a pool broken by a killed worker is restarted once per
    lost part (the parts in flight are recorded again from their seeds)."""
    import multiprocessing as mp

    remaining = list(groups)
    retries = {g[0].key: 1 for g in groups}
    while remaining:
        with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
            futures = {pool.submit(record_part, g, settings, parts_dir(root) / g[0].key, repo_id,
                                   1 + i % workers): g for i, g in enumerate(remaining)}
            try:
                for fut in as_completed(futures):
                    metas = fut.result()
                    remaining.remove(futures[fut])
                    overall.update(len(metas))
                    overall.set_postfix(docked=metas[-1]["docked"])
            except BrokenProcessPool:
                lost = [g for g in remaining if g[0].key not in completed_parts(root)]
                for g in lost:
                    retries[g[0].key] -= 1
                    if retries[g[0].key] < 0:
                        raise RuntimeError(f"part {g[0].key} killed its worker twice; giving up") from None
                remaining = lost
                tqdm_write(f"a worker died; re-recording {len(lost)} part(s) in flight")


def tqdm_write(msg: str) -> None:
    from tqdm import tqdm

    tqdm.write(msg, file=sys.stderr)


# --------------------------------------------------------------------------- CLI
def default_root(repo_id: str) -> Path:
    from lerobot.utils.constants import HF_LEROBOT_HOME

    return HF_LEROBOT_HOME / repo_id


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="ilsrd-record", description="Record expert docking demonstrations "
                                "as a LeRobotDataset (v3).")
    p.add_argument("--repo-id", default="local/spacecraft_docking_mpc")
    p.add_argument("--root", type=Path, default=None, help="dataset directory (default: LeRobot's hub cache "
                   "dir for the repo id, $HF_LEROBOT_HOME/<repo-id>)")
    p.add_argument("--num-episodes", type=int, default=50)
    p.add_argument("--episode-steps", type=int, default=2500)
    p.add_argument("--seed", type=int, default=0, help="episode i uses env seed seed+i")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--expert", choices=("mpc", "pd"), default="mpc")
    p.add_argument("--obs-noise-std", type=float, default=0.0, help="sensor noise std on every state component")
    p.add_argument("--action-noise-std", type=float, nargs=2, default=(0.0, 0.0), metavar=("THRUST", "TORQUE"),
                   help="Gaussian noise on the EXECUTED action (N/kg, N·m); the clean expert action is recorded")
    p.add_argument("--separation-range", type=float, nargs=2, default=(75.0, 125.0), metavar=("LO", "HI"),
                   help="start separation range (m); e.g. 2 125 covers transients at every range")
    p.add_argument("--max-initial-rate", type=float, default=1.0,
                   help="ω₀ uniform in [0, this)³ rad/s (coverage starts: in [−this, this)³)")
    p.add_argument("--coverage-episodes", type=int, default=0,
                   help="also record this many short episodes from states spread over everything a learner "
                        "visits (log-uniform range and speed, any attitude and rate): coverage for imitation")
    p.add_argument("--coverage-steps", type=int, default=300, help="length of each coverage episode")
    p.add_argument("--coverage-range", type=float, nargs=2, default=(1.2, 125.0), metavar=("LO", "HI"),
                   help="coverage starts: distance from the chief (m), log-uniform")
    p.add_argument("--max-initial-speed", type=float, default=1.0,
                   help="coverage starts: speed log-uniform in [1 mm/s, this) m/s")
    p.add_argument("--resume", action="store_true", help="continue an existing root to --num-episodes")
    p.add_argument("--push-to-hub", action="store_true", help="push with LeRobot's push_to_hub when done")
    args = p.parse_args(argv)
    for name in ("episode_steps", "workers", "coverage_steps"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    for name in ("obs_noise_std", "max_initial_rate", "max_initial_speed"):
        if not getattr(args, name) >= 0:
            p.error(f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
    if min(args.action_noise_std) < 0:
        p.error(f"--action-noise-std must be >= 0, got {args.action_noise_std}")
    lo, hi = args.separation_range
    if not 0 < lo <= hi:
        p.error(f"--separation-range must satisfy 0 < LO <= HI, got {lo} {hi}")
    if args.num_episodes < 0 or args.coverage_episodes < 0 or args.num_episodes + args.coverage_episodes < 1:
        p.error(f"--num-episodes and --coverage-episodes must be >= 0 and not both 0, got {args.num_episodes} "
                f"and {args.coverage_episodes}")
    lo, hi = args.coverage_range
    if not 1.0 < lo <= hi:
        p.error(f"--coverage-range must satisfy 1 < LO <= HI (outside the chief's 1 m keep-out sphere), got {lo} {hi}")
    if not REPO_ID_PATTERN.match(args.repo_id):
        p.error(f"--repo-id must look like 'namespace/name' (letters, digits, '-', '_', '.'), got {args.repo_id!r}")
    args.root = (args.root or default_root(args.repo_id)).expanduser().resolve()
    parent = next(p_ for p_ in [args.root, *args.root.parents] if p_.exists())
    if not (parent.is_dir() and os.access(parent, os.W_OK | os.X_OK)):
        p.error(f"--root {args.root} is not writable ({parent} is not a writable directory)")
    return args


def main(argv=None) -> None:
    args = parse_args(argv)
    settings = RecordingSettings(expert=args.expert, episode_steps=args.episode_steps,
                                 obs_noise_std=args.obs_noise_std, action_noise_std=tuple(args.action_noise_std),
                                 separation_range=tuple(args.separation_range),
                                 max_initial_rate=args.max_initial_rate, coverage_steps=args.coverage_steps,
                                 coverage_range=tuple(args.coverage_range), max_initial_speed=args.max_initial_speed)
    try:
        n = record(args.repo_id, args.root, args.num_episodes, args.seed, settings, args.workers, args.resume,
                   args.coverage_episodes)
    except (FileExistsError, ValueError) as e:
        sys.exit(f"ilsrd-record: error: {e}")
    except KeyboardInterrupt:
        sys.exit(130)
    episodes = recorded_episodes(args.root)
    print(f"{n} episodes in {args.root} ({sum(e['docked'] for e in episodes)} docked, "
          f"{sum(e['solver_failures'] for e in episodes)} solver failures)")
    if args.push_to_hub:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        LeRobotDataset(args.repo_id, root=args.root).push_to_hub()


if __name__ == "__main__":
    main()
