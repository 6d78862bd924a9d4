"""`ilsrd-record`: expert demonstrations of `SpacecraftDocking-v0` as a LeRobotDataset (v3).

Each episode (or group of short episodes) is recorded by a worker into its own small
LeRobotDataset under ``<root>.parts/<key>`` (e.g. ``seed-000007``; finalized, then renamed into
place: a part either exists whole or not at all), and the parts are merged into ``<root>`` with
LeRobot's `aggregate_datasets`. ``--resume`` merges what is there with what is still to record.
With ``--workers`` > 1 the parts are recorded by worker tasks (``--backend local``: processes
here; ``ray``: Ray tasks, `lerobot_ilsrd.parallel`), each in its own scratch directory, and come
back to the recorder as bytes: the workers need no filesystem shared with ``<root>``.

Per-episode metadata (seed, initial state, the expert that labelled it and the plant it flew,
solver failures, status, docking, CS, SEC, the settings digest, ...) is kept beside LeRobot's own
files in ``meta/ilsrd_episodes.jsonl``, one line per episode in episode-index order; the
recording settings (expert, ``randomize`` ranges, DART σ, ...) are in ``meta/ilsrd_recording.json``.

Randomised plants and DART. ``--randomize`` draws each episode's true plant and sensor
(`envs.randomization`, from the episode's seed); ``--expert mpc_privileged`` labels with the MPC
planning on that episode's true plant (`mpc.PrivilegedMPC`) where ``mpc`` plans on the nominal
model; ``--dart-sigma`` executes the expert's action plus Gaussian noise (std σ · the action
bound, clipped to the bounds) while the dataset records the clean expert action.

Reliability. A run holds an advisory lock on ``<root>.lock`` (released by the kernel when its
holder dies, so a stale lock file never blocks): a second recorder on the same root refuses to
start. One Ctrl-C stops scheduling, drops the episodes in flight, merges the finished parts and
exits with status 130, saying how many episodes are saved; a second Ctrl-C skips that merge and
exits at once (``<root>`` stays as it was, the finished parts wait in ``<root>.parts``). Workers
ignore Ctrl-C and die with the recorder, even when it is killed with kill -9. A kill at any
moment (kill -9, OOM, crash) loses at most the parts in flight: the merged dataset is built
beside ``<root>`` and swapped in by two renames, the previous one is deleted only after its
replacement is in place, and the next run finishes a swap that was cut short and discards the
parts that were already merged. On every run the root and the parts are checked (parquet files
readable, frame counts matching the episode metadata): a damaged root is an error naming the
file, a damaged part is discarded and recorded again, and a part recorded with other settings
is refused. Not covered: power loss (files are not fsynced).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import re
import shutil
import signal
import sys
import tempfile
import threading
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .. import parallel
from ..envs import dynamics as dyn
from ..envs import randomization
from . import seeds
from ..envs import metrics
from ..envs.docking_env import TASK_DESCRIPTION
from ..envs.rollout import rollout
from ..envs.task import EPISODE_STEPS, GYM_ID, TASK
from .provenance import CorruptFileError, read_jsonl, settings_digest

FPS = 10
# A part (the unit of loss on a kill) holds about this many frames: ~30 s of MPC recording
# against ~2 s to merge it (merging costs per part, not per frame).
PART_FRAMES = 10_000
_LEROBOT_EMBED_IMAGES = None  # LeRobot's own, kept for datasets with image features
EPISODES_FILE = "meta/ilsrd_episodes.jsonl"
SETTINGS_FILE = "meta/ilsrd_recording.json"
# Test hook: ILSRD_FAULT_AT=<point> kills the recorder there (os._exit(137), as kill -9 would); the
# points, in merge order: staging aggregated; merged copy complete (<root>.new); root moved to
# <root>.old; merged copy in place; <root>.old removed; first merged part removed.
FAULT_ENV = "ILSRD_FAULT_AT"
FAULT_POINTS = ("merge-aggregated", "merge-staged", "merge-root-moved", "merge-swapped", "merge-old-removed",
                "merge-part-removed")
TARGET_COVERAGE_RANGE = (0.02, 3.0)  # m from the docking port (target coverage starts)
TARGET_COVERAGE_SPEED = 0.05  # m/s, their top speed
# Approach coverage starts (`coverage_start`): default distance from the chief's centre (m,
# log-uniform; `RecordingSettings.approach_range`), aim point within this radius of the centre (m),
# and their top speed (m/s).
APPROACH_COVERAGE_RANGE = (2.5, 40.0)
APPROACH_AIM_RADIUS = 2.0
APPROACH_COVERAGE_SPEED = 1.6
# The controllers that label demonstrations: the paper's MPC (nominal model), the MPC planning on
# each episode's true plant, a fast PD reference.
EXPERTS = ("mpc", "mpc_privileged", "pd")
MAX_FLANK_MARGIN = 2.0  # m: an expert's flank margin beyond this would leave most coverage starts inside its berth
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
    episode_steps: int = EPISODE_STEPS
    obs_noise_std: float = 0.0
    action_noise_std: tuple[float, float] = (0.0, 0.0)  # executed-action noise: N/kg, N·m
    separation_range: tuple[float, float] = TASK.separation_range
    max_initial_rate: float = TASK.max_initial_rate
    env_kwargs: dict = field(default_factory=dict)
    # Coverage episodes (see `coverage_start`): their length, range (m from the chief) and top speed (m/s).
    coverage_steps: int = 300
    coverage_range: tuple[float, float] = (1.2, 125.0)
    max_initial_speed: float = 1.0
    # Fraction of coverage episodes that start near the docking port instead (`coverage_start`).
    target_coverage: float = 0.0
    # Fraction that start heading at the chief, fast but still able to stop, and their distance
    # from its centre (m, log-uniform) (`coverage_start`).
    approach_coverage: float = 0.0
    approach_range: tuple[float, float] = APPROACH_COVERAGE_RANGE
    # Per-episode plant and sensor ranges, the env's `randomize` ({key: [low, high]}; {}: none).
    randomize: dict = field(default_factory=dict)
    # DART: executed-action noise std as a fraction of the action bound (not with action_noise_std).
    dart_sigma: float = 0.0
    # The MPC expert's clearance (m) beyond the chief's keep-out sphere (None: `MPCConfig`'s 0.1 m):
    # a wider berth in the labels leaves room for the learner's path errors.
    expert_keep_out_margin: float | None = None
    # Its clearance (m) on the chief's flank, away from the approach corridor round the port
    # (None: the same as at the port; `MPCConfig.keep_out_flank_margin`).
    expert_keep_out_flank_margin: float | None = None
    # Its braking gate (N/kg; None: none): its planned closing speed towards the chief stays at what
    # braking this hard stops at the berth (`MPCConfig.approach_brake`), thrust kept in reserve.
    expert_approach_brake: float | None = None

    def __post_init__(self):
        for name in ("target_coverage", "approach_coverage"):
            if not 0 <= getattr(self, name) <= 1:  # also refuses nan
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)!r}")
        if self.target_coverage + self.approach_coverage > 1:
            raise ValueError(f"target_coverage + approach_coverage must be <= 1 (fractions of the coverage "
                             f"episodes), got {self.target_coverage!r} + {self.approach_coverage!r}")
        lo, hi = self.approach_range
        clear = self.coverage_clearance
        if not (math.isfinite(lo) and math.isfinite(hi) and clear < lo <= hi):
            raise ValueError(f"approach_range must satisfy {clear:g} < LO <= HI (m from the chief's centre: outside "
                             f"its keep-out sphere plus 10 cm), got {lo!r} {hi!r}")
        if self.dart_sigma and any(self.action_noise_std):
            raise ValueError(f"dart_sigma ({self.dart_sigma}) and action_noise_std ({self.action_noise_std}) both "
                             "set executed-action noise: pass one")
        if self.expert_keep_out_margin is not None:
            room = math.dist(TASK.target_position, (0, 0, 0)) - TASK.keep_out_radius  # the port's own clearance
            if not 0 <= self.expert_keep_out_margin < room:
                raise ValueError(f"expert_keep_out_margin must be in [0, {room:.3f}) m (the docking port is that far "
                                 f"outside the keep-out sphere), got {self.expert_keep_out_margin!r}")
        flank = self.expert_keep_out_flank_margin
        if flank is not None and not (math.isfinite(flank) and 0 <= flank <= MAX_FLANK_MARGIN):
            raise ValueError(f"expert_keep_out_flank_margin must be in [0, {MAX_FLANK_MARGIN}] m, got {flank!r}")
        brake = self.expert_approach_brake
        if brake is not None and not (math.isfinite(brake) and 0 < brake <= min(TASK.max_thrust)):
            raise ValueError(f"expert_approach_brake must be in (0, {min(TASK.max_thrust):g}] N/kg (the thrust "
                             f"bound), got {brake!r}")
        given = self.expert_options()
        if given and not self.expert.startswith("mpc"):
            raise ValueError(f"expert_{next(iter(given))} is an MPC expert's setting, the expert is {self.expert!r}")

    @property
    def coverage_clearance(self) -> float:
        """The closest a coverage start lies to the chief's centre (m): its keep-out sphere plus 10 cm."""
        return self.env_kwargs.get("keep_out_radius", TASK.keep_out_radius) + 0.1

    def expert_options(self) -> dict:
        """The options given for the expert (`MPCConfig` fields: keep_out_margin, keep_out_flank_margin,
        approach_brake)."""
        given = {"keep_out_margin": self.expert_keep_out_margin, "keep_out_flank_margin": self.expert_keep_out_flank_margin,
                 "approach_brake": self.expert_approach_brake}
        return {k: v for k, v in given.items() if v is not None}

    @property
    def digest(self) -> str:
        """What keys the parts recorded with these settings (`provenance.settings_digest`); a zero
        `target_coverage`, `approach_coverage` or `dart_sigma`, an empty `randomize`, the default
        `approach_range` and no expert options are left out, so parts recorded before those fields
        keep their key."""
        fields = asdict(self)
        if self.approach_range == APPROACH_COVERAGE_RANGE:
            del fields["approach_range"]
        for name in ("target_coverage", "approach_coverage", "randomize", "dart_sigma"):
            if not fields[name]:
                del fields[name]
        for name in ("expert_keep_out_margin", "expert_keep_out_flank_margin", "expert_approach_brake"):
            if fields[name] is None:
                del fields[name]
        return settings_digest(fields)

    def make_env(self):
        import gymnasium as gym

        return gym.make(GYM_ID, max_episode_steps=self.episode_steps,
                        obs_noise_std=self.obs_noise_std, separation_range=self.separation_range,
                        max_initial_rate=self.max_initial_rate,
                        **({"randomize": self.randomize} if self.randomize else {}), **self.env_kwargs)

    def execution_noise_std(self, action_high: np.ndarray) -> np.ndarray:
        """The executed-action noise std per action component (6: N/kg, N·m)."""
        return self.dart_sigma * np.asarray(action_high, dtype=float) if self.dart_sigma \
            else np.repeat(np.asarray(self.action_noise_std, dtype=float), 3)


@dataclass(frozen=True)
class EpisodeJob:
    """One episode to record: `key` names its part and its metadata line; it starts from
    `reset(seed)` or, if given, from `initial_state` (and on the plant `plant`, an
    ``info["plant"]`` dict, instead of the one the seed draws), and runs at most `steps` steps.
    `lead_in`: (observation, reward) of the steps a learner flew just before `initial_state`,
    oldest first (a DAgger segment of a policy with history): the expert labels them in turn
    without executing anything, and they are the episode's first frames, so that the history
    the segment's own frames see is the learner's (`ILSRDConfig.history_steps`)."""

    key: str
    seed: int
    initial_state: tuple[float, ...] | None = None
    steps: int | None = None
    plant: dict | None = None
    lead_in: tuple[tuple[tuple[float, ...], float], ...] = ()


def coverage_start(rng: np.random.Generator, settings: RecordingSettings) -> np.ndarray:
    """A start state spread over everything a learner may visit (coverage, not the paper's
    task): position in a uniform direction at a distance log-uniform in `coverage_range` from
    the chief, velocity in a uniform direction with a speed log-uniform in
    [1 mm/s, max_initial_speed), attitude uniform on SO(3), body rate uniform in
    [−max_initial_rate, max_initial_rate)³ rad/s. Log-uniform, because the last metres and the
    slow drifts, where docking needs centimetre precision, would otherwise be a few per cent of
    the starts.

    With probability `target_coverage` the start is near the docking port instead: at a
    distance log-uniform in `TARGET_COVERAGE_RANGE` from it (outside the chief's keep-out
    sphere plus 10 cm) and a speed log-uniform in [1 mm/s, `TARGET_COVERAGE_SPEED`): the
    still, off-by-decimetres states where a learner that stalls short of the port sits, which
    the expert, arriving with speed, never visits on its own.

    With probability `approach_coverage` the start heads at the chief instead: at a distance
    log-uniform in `approach_range` from its centre, the velocity aimed at a point uniform
    in the ball of `APPROACH_AIM_RADIUS` round the centre, at a speed uniform between 10 % and all
    of v_stop = √(2·a·(ρ − R − 0.1 m)) (capped at `APPROACH_COVERAGE_SPEED`), the speed from which the
    thrust bound a = min(max_thrust) still stops the deputy 10 cm outside the keep-out sphere R.
    These are the states a learner that comes in too fast reaches just before it collides, which
    the expert, braking early, never shows."""
    def direction() -> np.ndarray:
        u = rng.standard_normal(3)
        return u / np.linalg.norm(u)

    def log_uniform(lo: float, hi: float) -> float:
        return float(np.exp(rng.uniform(np.log(lo), np.log(hi)))) if hi > lo else lo

    # no draw when both fractions are 0: the same starts as before they existed
    kind = rng.uniform() if settings.target_coverage or settings.approach_coverage else 1.0
    clear = settings.coverage_clearance
    if kind < settings.target_coverage:
        target = np.asarray(settings.env_kwargs.get("target_position", TASK.target_position), dtype=float)
        while np.linalg.norm(r := target + log_uniform(*TARGET_COVERAGE_RANGE) * direction()) < clear:
            pass
        v = log_uniform(1e-3, TARGET_COVERAGE_SPEED) * direction()
    elif kind < settings.target_coverage + settings.approach_coverage:
        rho = log_uniform(*settings.approach_range)
        r = rho * direction()
        aim = APPROACH_AIM_RADIUS * rng.uniform() ** (1 / 3) * direction()
        brake = min(TASK.max_thrust)
        v_stop = min(APPROACH_COVERAGE_SPEED, math.sqrt(2.0 * brake * (rho - clear)))
        v = rng.uniform(0.1, 1.0) * v_stop * (aim - r) / np.linalg.norm(aim - r)
    else:
        r = log_uniform(*settings.coverage_range) * direction()
        v = (log_uniform(1e-3, settings.max_initial_speed) if settings.max_initial_speed > 1e-3 else 0.0) * direction()
    q = rng.standard_normal(4)
    w = rng.uniform(-settings.max_initial_rate, settings.max_initial_rate, 3)
    return np.concatenate([r, v, q / np.linalg.norm(q), w])


def seed_jobs(seed: int, num_episodes: int) -> list[EpisodeJob]:
    """Episodes from the paper's start distribution, env seeds seed … (the `record` range)."""
    return [EpisodeJob(f"seed-{s:06d}", s) for s in range(seed, seed + num_episodes)]


def coverage_jobs(seed: int, num_episodes: int, settings: RecordingSettings) -> list[EpisodeJob]:
    """Short episodes from `coverage_start` states, drawn from env seeds first("coverage") + seed …
    (their own range, so no coverage start shares a seed with a paper-start episode; resumable)."""
    first = seeds.first("coverage") + seed
    return [EpisodeJob(f"coverage-{s:07d}", s, tuple(coverage_start(np.random.default_rng([s, 2]), settings).tolist()),
                       settings.coverage_steps) for s in range(first, first + num_episodes)]


def _embed_images_if_any(dataset):
    """LeRobot's `embed_images` is a per-row `datasets.map` (≈1 ms a frame, as long as the MPC
    solve) that only image features need; state-only episodes are saved as they are."""
    import datasets

    if any(isinstance(f, datasets.Image) for f in dataset.features.values()):
        return _LEROBOT_EMBED_IMAGES(dataset)
    return dataset


def parse_randomize(items: list[str]) -> dict:
    """``--randomize`` items as the env's ranges {key: [low, high]}: preset names (their ranges;
    `randomization.PRESETS`) and KEY=LO:HI items, later items overriding earlier ones, checked as
    the env checks them; ValueError naming the bad item."""
    spans = {}
    for item in items:
        key, sep, span = item.partition("=")
        low, colon, high = span.partition(":")
        if not sep:
            spans.update(randomization.ranges(item))
            continue
        try:
            spans[key] = (float(low), float(high)) if colon else None
        except ValueError:
            spans[key] = None
        if spans[key] is None:
            raise ValueError(f"items must be a preset name {tuple(randomization.PRESETS)} or KEY=LO:HI, got {item!r}")
    return {key: list(span) for key, span in randomization.ranges(spans).items()}


def make_expert(name: str, env, **options):
    """The expert controller by name (one of `EXPERTS`), from the controller registry, with
    `options` (`RecordingSettings.expert_options`: an MPC's keep-out margins, m)."""
    from ..controllers.registry import make_controller

    if name not in EXPERTS:
        raise ValueError(f"expert must be one of {EXPERTS}, got {name!r}")
    return make_controller(name, env, **options)


def record_part(jobs: list[EpisodeJob], settings: RecordingSettings, part_dir: Path, repo_id: str,
                position: int = 0) -> list[dict]:
    """Record `jobs` as the episodes of one LeRobotDataset at `part_dir` (written under a
    ``.tmp`` name and renamed when finalized); returns their metadata."""
    import datasets
    import lerobot_ilsrd  # noqa: F401  (registers the env in spawned workers)
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    import lerobot.datasets.dataset_writer as writer

    global _LEROBOT_EMBED_IMAGES
    if writer.embed_images is not _embed_images_if_any:
        _LEROBOT_EMBED_IMAGES, writer.embed_images = writer.embed_images, _embed_images_if_any
    datasets.disable_progress_bars()
    # State-only datasets never decode video: the video-backend warning is noise here.
    logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)

    env = settings.make_env()
    expert = make_expert(settings.expert, env, **settings.expert_options())
    tmp = part_dir.with_name(part_dir.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    ds = LeRobotDataset.create(repo_id=repo_id, fps=FPS, features=FEATURES, root=tmp, use_videos=False)
    metas = [{**_record_episode(ds, env, expert, job, settings, position), "settings_digest": settings.digest}
             for job in jobs]
    ds.finalize()
    (tmp / EPISODES_FILE).write_text("".join(json.dumps(m) + "\n" for m in metas))
    os.replace(tmp, part_dir)
    return metas


def record_part_files(jobs: list[EpisodeJob], settings: RecordingSettings, repo_id: str, position: int = 0,
                      scratch: str | None = None) -> tuple[list[dict], bytes]:
    """`record_part` in a scratch directory of the worker's own, removed after: a ``.tmp`` one in
    `scratch` (the recorder's ``<root>.parts``: a run that finishes removes it, with whatever a
    killed worker left there) if this machine has that directory, else in its temp dir.
    Returns the episodes' metadata and the part's files as an uncompressed tar, for `store_part`."""
    where = scratch if scratch and os.path.isdir(scratch) else None
    with tempfile.TemporaryDirectory(prefix=f"{jobs[0].key}.", suffix=".tmp", dir=where) as tmp:
        part = Path(tmp) / jobs[0].key
        metas = record_part(jobs, settings, part, repo_id, position)
        return metas, parallel.pack_dir(part)


def store_part(files: bytes, part_dir: Path) -> None:
    """Unpack a part from `record_part_files` at `part_dir` (under a ``.tmp`` name, renamed once whole)."""
    parallel.unpack_dir(files, part_dir)


class _ExecutionNoise:
    """The expert with Gaussian noise on the executed action (std per action component, 6),
    clipped to the action bounds; `label` keeps what the expert asked for, which is what the
    dataset records."""

    def __init__(self, expert, noise_std, rng: np.random.Generator, low, high):
        self.expert, self.noise, self.rng, self.low, self.high = expert, noise_std, rng, low, high
        self.label = None

    def reset(self) -> None:
        self.expert.reset()

    def label_only(self, observed_state: np.ndarray) -> np.ndarray:
        """The expert's label for a state it does not fly from (a lead-in step); nothing executed."""
        self.label = self.expert.act(observed_state)
        return self.label

    def act(self, observed_state: np.ndarray) -> np.ndarray:
        self.label_only(observed_state)
        if not self.noise.any():
            return self.label
        return np.clip(self.label + self.noise * self.rng.standard_normal(6), self.low, self.high)


class _LeadIn:
    """`controller` (an `_ExecutionNoise`) that, at its first step after `reset`, first labels
    the lead-in observations in turn (each written by `write` as a frame, the reward the learner
    got there with it) and then acts: the expert's plan is warm from the learner's path."""

    def __init__(self, controller: _ExecutionNoise, lead_in, write):
        self.controller, self.lead_in, self.write, self.pending = controller, lead_in, write, True

    def reset(self) -> None:
        self.controller.reset()
        self.pending = True

    def act(self, observed_state: np.ndarray) -> np.ndarray:
        if self.pending:
            self.pending = False
            for i, (observation, reward) in enumerate(self.lead_in):
                observation = np.asarray(observation, np.float32)  # as the env gave it
                self.controller.label_only(observation)
                self.write(i, observation, None, reward, False, False, {})
        return self.controller.act(observed_state)


def _record_episode(ds, env, expert, job: EpisodeJob, settings: RecordingSettings, position: int) -> dict:
    """Run the expert for one episode (`envs.rollout`), adding its frames to `ds`; returns the
    episode's metadata."""
    from tqdm import tqdm

    base = env.unwrapped
    # executed-action noise from its own stream, independent of the env's
    controller = _ExecutionNoise(expert, settings.execution_noise_std(base.action_high),
                                 np.random.default_rng([job.seed, 1]), base.action_low, base.action_high)
    steps = settings.episode_steps if job.steps is None else job.steps
    bar = tqdm(total=len(job.lead_in) + steps, desc=job.key, unit="step", leave=False, position=position,
               mininterval=1.0, disable=None)

    def write_frame(i, observation, action, reward, terminated, truncated, info) -> None:
        ds.add_frame({"observation.state": observation,
                      "action": np.clip(controller.label, base.action_low, base.action_high).astype(np.float32),
                      "next.reward": np.array([reward], np.float32), "next.done": np.array([terminated or truncated]),
                      "task": TASK_DESCRIPTION})
        bar.update()

    options = {"initial_state": None if job.initial_state is None else np.asarray(job.initial_state),
               "plant": job.plant}
    traj = rollout(env, _LeadIn(controller, job.lead_in, write_frame) if job.lead_in else controller,
                   seed=job.seed, options=options, max_steps=steps, on_step=write_frame)
    bar.close()
    ds.save_episode()
    m = metrics.episode_metrics(traj.states, traj.actions, metrics.DockingTask.from_env(env))
    lead_in = {"lead_in": len(job.lead_in)} if job.lead_in else {}
    return {"key": job.key, "seed": job.seed, "length": len(job.lead_in) + len(traj.actions), **lead_in,
            "initial_state": traj.states[0].tolist(),
            "expert": settings.expert, "plant": base.plant, "status": traj.status, "docked": m["success"], "dock_step": m["dock_step"], "cs": m["cs"],
            "sec": m["sec"], "ttp": m["ttp"], "trp": m["trp"], "esr": m["esr"],
            "solver_failures": int(getattr(expert, "solver_failures", 0))}


# --------------------------------------------------------------------------- bookkeeping
def parts_dir(root: Path) -> Path:
    return _sibling(root, ".parts")


def _sibling(root: Path, suffix: str) -> Path:
    return root.with_name(root.name + suffix)


def completed_parts(root: Path) -> dict[str, Path]:
    """Finished parts (half-written or half-deleted ``.tmp`` ones are not listed) by name, in name order."""
    pdir = parts_dir(root)
    if not pdir.is_dir():
        return {}
    return {p.name: p for p in sorted(pdir.iterdir()) if p.is_dir() and not p.name.endswith(".tmp")}


def part_episodes(part: Path) -> list[dict]:
    return read_jsonl(part / EPISODES_FILE)


def completed_keys(root: Path) -> set[str]:
    """Job keys already recorded, merged into `root` or waiting in its finished parts."""
    return {e["key"] for e in recorded_episodes(root)} | {
        e["key"] for part in completed_parts(root).values() for e in part_episodes(part)}


def recorded_episodes(root: Path) -> list[dict]:
    return read_jsonl(root / EPISODES_FILE)


def recorded_frames(root: Path, columns: list[str]) -> dict[str, np.ndarray]:
    """`columns` of every frame of the LeRobotDataset at `root`, in episode order, as NumPy arrays."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset("local/frames", root=root).hf_dataset.with_format("numpy", columns=list(columns))[:]


def _fault_point(name: str) -> None:
    if os.environ.get(FAULT_ENV) == name:
        os._exit(137)


def _discard(part: Path) -> None:
    """Delete a part so that a kill midway cannot leave a half-deleted part that looks finished."""
    trash = part.with_name(part.name + ".tmp")
    shutil.rmtree(trash, ignore_errors=True)
    os.replace(part, trash)
    shutil.rmtree(trash)


@contextlib.contextmanager
def _sigint_deferred():
    """Hold back Ctrl-C for a few system calls (it is raised right after them)."""
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


class _CtrlCCounter(contextlib.AbstractContextManager):
    """Counts Ctrl-C presses while open; each still raises KeyboardInterrupt. The count tells a
    second press apart from the first even when it lands while the first is still unwinding
    (a Ctrl-C pressed twice during a merge). Counts nothing (stays 0) off the main thread or
    where Ctrl-C was not Python's default (ignored, or handled by the caller)."""

    def __init__(self):
        self.count = 0
        self._previous = None

    def __enter__(self):
        if (threading.current_thread() is threading.main_thread()
                and signal.getsignal(signal.SIGINT) is signal.default_int_handler):
            self._previous = signal.signal(signal.SIGINT, self._press)
        return self

    def _press(self, signum, frame):
        self.count += 1
        signal.default_int_handler(signum, frame)

    def __exit__(self, *exc):
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)


def _swap(root: Path, new: Path, old: Path) -> None:
    """Put the complete dataset `new` in place of `root`, which is kept as `old`."""
    with _sigint_deferred():
        if root.exists():
            os.replace(root, old)
            _fault_point("merge-root-moved")
        os.replace(new, root)


def recover(root: Path) -> None:
    """Finish a merge (or `create_root`) cut short: drop its incomplete staging copy, complete its
    swap, and delete the previous root only once the merged one is in place."""
    staging, new, old = (_sibling(root, s) for s in (".staging", ".new", ".old"))
    shutil.rmtree(staging, ignore_errors=True)
    if new.exists():
        _swap(root, new, old)
    elif old.exists() and not root.exists():  # left by recorders before <root>.new, killed between renames
        os.replace(old, root)
    shutil.rmtree(old, ignore_errors=True)


def merge(root: Path, repo_id: str) -> int:
    """Merge ``<root>`` (if any) and all finished parts into ``<root>``; returns episode count.

    Crash-safe at every point: the merged copy is built in ``<root>.staging``, renamed to
    ``<root>.new`` once complete and swapped in; only then are the previous root (kept as
    ``<root>.old``) and the merged parts deleted. A merge cut short is finished by `recover`, and
    parts already in the root (a merge killed before deleting them) are discarded, not merged again.
    """
    from lerobot.datasets.aggregate import aggregate_datasets

    recover(root)
    existing = recorded_episodes(root)
    merged = {e["key"] for e in existing}
    parts = {}
    for part in completed_parts(root).values():
        episodes = part_episodes(part)
        if merged.isdisjoint(e["key"] for e in episodes):
            parts[part] = episodes
        else:
            tqdm_write(f"{part}: already merged into {root}; removing it")
            _discard(part)
    if not parts:
        return len(existing)
    sources = ([root] if existing else []) + list(parts)
    episodes = existing + [e for eps in parts.values() for e in eps]
    staging, new, old = (_sibling(root, s) for s in (".staging", ".new", ".old"))
    aggregate_datasets(repo_ids=[repo_id] * len(sources), aggr_repo_id=repo_id, roots=sources, aggr_root=staging)
    _fault_point("merge-aggregated")
    (staging / EPISODES_FILE).write_text("".join(json.dumps(e) + "\n" for e in episodes))
    shutil.copy(root / SETTINGS_FILE, staging / SETTINGS_FILE)
    write_card(staging, repo_id, episodes)
    os.replace(staging, new)
    _fault_point("merge-staged")
    _swap(root, new, old)
    _fault_point("merge-swapped")
    shutil.rmtree(old)
    _fault_point("merge-old-removed")
    for part in parts:
        _discard(part)
        _fault_point("merge-part-removed")
    return len(episodes)


def check_dataset(path: Path) -> list[dict]:
    """The episode metadata of the recorder's dataset at `path`, once every parquet file in it
    has been read and LeRobot's episode and frame counts match the metadata and the data files;
    `CorruptFileError` naming the file otherwise."""
    import pyarrow.parquet as pq

    episodes = read_jsonl(path / EPISODES_FILE)
    info_file = path / "meta" / "info.json"
    try:
        info = json.loads(info_file.read_text())
        counts = info["total_episodes"], info["total_frames"]
    except (OSError, ValueError, KeyError) as e:
        raise CorruptFileError(f"{info_file}: unreadable LeRobot metadata ({e!r})") from None
    frames = 0
    for file in sorted(path.rglob("*.parquet")):
        try:
            rows = pq.read_table(file).num_rows
        except (OSError, ValueError) as e:  # pyarrow's errors subclass these
            raise CorruptFileError(f"{file}: unreadable parquet file ({e})") from None
        frames += rows if file.is_relative_to(path / "data") else 0
    expected = len(episodes), sum(e["length"] for e in episodes)
    if counts != expected or frames != expected[1]:
        raise CorruptFileError(f"{info_file} lists {counts[0]} episodes of {counts[1]} frames, {path / EPISODES_FILE} "
                               f"{expected[0]} of {expected[1]} frames, and the data files hold {frames} frames")
    return episodes


def check(root: Path, settings: RecordingSettings) -> None:
    """Before recording into `root`: check it (`check_dataset`) and its finished parts; a damaged
    part is discarded (its episodes are recorded again), one recorded with other settings refused."""
    check_dataset(root)
    digest = settings.digest
    for part in completed_parts(root).values():
        try:
            episodes = check_dataset(part)
        except CorruptFileError as e:
            tqdm_write(f"warning: discarding the damaged part {part} (recorded again): {e}")
            _discard(part)
            continue
        other = {e.get("settings_digest") for e in episodes} - {digest}
        if other:
            raise ValueError(f"part {part} was recorded with other settings (digest {', '.join(map(str, other))}; "
                             f"these settings: {digest}): delete it to record its episodes again with these settings")


@contextlib.contextmanager
def root_lock(root: Path):
    """Hold the advisory lock ``<root>.lock`` for the block, or fail at once if another process
    holds it (the kernel drops a lock when its holder dies: a leftover lock file never blocks)."""
    import fcntl

    lock = _sibling(root, ".lock")
    lock.parent.mkdir(parents=True, exist_ok=True)
    with open(lock, "a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            raise RuntimeError(f"--root {root} is being recorded by another process (pid {f.read().strip() or '?'}, "
                               f"lock {lock}); wait for it to finish or stop it") from None
        f.truncate(0)
        f.write(str(os.getpid()))
        f.flush()
        yield


def write_card(root: Path, repo_id: str, episodes: list[dict]) -> None:
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.utils import create_lerobot_dataset_card

    settings = json.loads((root / SETTINGS_FILE).read_text())
    docked = sum(e["docked"] for e in episodes)
    experts = Counter(e.get("expert", settings["expert"]) for e in episodes)  # DAgger may label with another
    by = ", ".join(f"`{name}` ({count})" for name, count in experts.items())
    text = (f"Expert demonstrations of 6-DOF spacecraft rendezvous and docking (`SpacecraftDocking-v0`, "
            f"lerobot-ilsrd), labelled at {FPS} fps by the experts (episodes): {by}; {len(episodes)} episodes, "
            f"{docked} docked. Each episode's expert and true plant are in its metadata. `observation.state` = relative position (m, LVLH), velocity (m/s), attitude "
            f"quaternion (scalar first), body rate (rad/s); `action` = thrust acceleration (N/kg, LVLH) and "
            f"torque (N·m, body). Settings: `{json.dumps(settings)}`. Per-episode metadata: `{EPISODES_FILE}`.")
    info = LeRobotDatasetMetadata(repo_id, root=root).info
    card = create_lerobot_dataset_card(tags=["spacecraft", "docking", "mpc", "lerobot-ilsrd"], dataset_info=info,
                                       repo_id=repo_id, dataset_description=text, license="apache-2.0")
    card.save(str(root / "README.md"))


def create_root(root: Path, repo_id: str, settings: RecordingSettings) -> None:
    """An empty LeRobotDataset at `root` with the recording settings, so merges have a base
    (built aside and renamed into place: a kill leaves no half-made root)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    staging = _sibling(root, ".staging")
    shutil.rmtree(staging, ignore_errors=True)
    ds = LeRobotDataset.create(repo_id=repo_id, fps=FPS, features=FEATURES, root=staging, use_videos=False)
    ds.finalize()
    (staging / SETTINGS_FILE).write_text(json.dumps(asdict(settings)))
    os.replace(staging, root)


def load_settings(root: Path) -> RecordingSettings:
    path = root / SETTINGS_FILE
    try:
        saved = json.loads(path.read_text())
    except FileNotFoundError:
        raise CorruptFileError(f"{root} is not an ilsrd-record dataset: it has no {SETTINGS_FILE}") from None
    except ValueError as e:
        raise CorruptFileError(f"{path}: not valid JSON ({e})") from None
    return RecordingSettings(**{k: tuple(v) if isinstance(v, list) else v for k, v in saved.items()})


# --------------------------------------------------------------------------- orchestration
def record(repo_id: str, root: Path, num_episodes: int, seed: int, settings: RecordingSettings,
           workers: int = 1, resume: bool = False, coverage_episodes: int = 0, part_frames: int = PART_FRAMES,
           backend: str = "local", ray_address: str | None = None) -> int:
    """Record until the episodes for seeds seed … seed+num_episodes−1 (the paper's starts) and
    `coverage_episodes` coverage episodes (seeds from `seed` too) all exist; returns the
    dataset's episode count. `backend`, `ray_address`: where the workers run (`lerobot_ilsrd.parallel`)."""
    with root_lock(root):
        recover(root)
        if root.exists() and not resume:
            raise FileExistsError(f"--root {root} already exists: pass --resume to continue it, or choose another root")
        if resume and root.exists():
            if load_settings(root) != settings:
                raise ValueError(f"--resume with different settings: dataset has {load_settings(root)}, "
                                 f"asked for {settings}")
        else:
            create_root(root, repo_id, settings)
        check(root, settings)
        # Episodes are grouped into parts of about `part_frames` frames: merging costs ~2 s a part.
        n = _run_jobs(repo_id, root, seed_jobs(seed, num_episodes), settings, workers,
                      max(1, part_frames // settings.episode_steps), backend, ray_address)
        if coverage_episodes:
            n = _run_jobs(repo_id, root, coverage_jobs(seed, coverage_episodes, settings), settings, workers,
                          max(1, part_frames // settings.coverage_steps), backend, ray_address)
    return n


def run_jobs(repo_id: str, root: Path, jobs: list[EpisodeJob], settings: RecordingSettings,
             workers: int = 1, group: int = 1, backend: str = "local", ray_address: str | None = None) -> int:
    """Record the jobs not yet in `root` (or its parts), `group` episodes per part, and merge;
    returns the episode count. Parts are the unit of loss on a kill and of merge cost (about
    a second each), so short episodes (expert relabelling) are best grouped."""
    with root_lock(root):
        recover(root)
        check(root, settings)
        return _run_jobs(repo_id, root, jobs, settings, workers, group, backend, ray_address)


class _EpisodeBar:
    """The recorder's progress bar: episodes done, and how many of this run's docked."""

    def __init__(self, bar):
        self.bar, self.docked, self.recorded = bar, 0, 0

    def add(self, metas: list[dict]) -> None:
        self.docked += sum(bool(m["docked"]) for m in metas)
        self.recorded += len(metas)
        self.bar.update(len(metas))
        self.bar.set_postfix(docked=f"{self.docked}/{self.recorded}")

    def close(self) -> None:
        self.bar.close()


def _run_jobs(repo_id: str, root: Path, jobs: list[EpisodeJob], settings: RecordingSettings,
              workers: int = 1, group: int = 1, backend: str = "local", ray_address: str | None = None) -> int:
    """`run_jobs` once the lock is held and the root checked."""
    from tqdm import tqdm

    parts_dir(root).mkdir(parents=True, exist_ok=True)
    done = completed_keys(root)
    todo = [j for j in jobs if j.key not in done]
    groups = [todo[i:i + group] for i in range(0, len(todo), group)]
    overall = _EpisodeBar(tqdm(total=len(jobs), initial=len(jobs) - len(todo), desc="episodes", unit="ep"))
    with _CtrlCCounter() as presses:
        try:
            if workers == 1 and backend == "local":
                for g in groups:
                    overall.add(record_part(g, settings, parts_dir(root) / g[0].key, repo_id))
            else:
                _record_in_workers(groups, settings, root, repo_id, workers, overall, backend, ray_address)
            overall.close()
            n = merge(root, repo_id)
        except KeyboardInterrupt:
            _after_interrupt(root, repo_id, overall, presses)
            raise
    shutil.rmtree(parts_dir(root), ignore_errors=True)
    return n


def _after_interrupt(root: Path, repo_id: str, overall, presses: _CtrlCCounter) -> None:
    """Ctrl-C: merge the finished parts, unless Ctrl-C is pressed again (before or during that
    merge); then the root stays as it was and --resume merges them."""
    merged = False
    with contextlib.suppress(KeyboardInterrupt):
        overall.close()
        if presses.count <= 1:
            tqdm_write("\ninterrupted: merging the finished parts (Ctrl-C again to skip)")
            merge(root, repo_id)
            merged = True
    if not merged:
        tqdm_write("\ninterrupted again: merge skipped")
    waiting = f" (and {parts_dir(root)})" if completed_parts(root) else ""
    tqdm_write(f"interrupted: {len(completed_keys(root))} episodes saved in {root}{waiting}; "
               "rerun with --resume to continue")


def _record_in_workers(groups, settings, root, repo_id, workers, overall, backend, ray_address) -> None:
    """Parts recorded by `workers` tasks (`parallel.run_tasks`), each stored in ``<root>.parts``
    as it arrives; when a worker dies, the parts in flight are recorded again from their seeds
    (once each). Ctrl-C drops the parts in flight and the queue at once."""
    remaining = list(groups)
    retries = {g[0].key: 1 for g in groups}
    while remaining:
        batch = remaining
        tasks = [(g, settings, repo_id, 1 + i % workers, str(parts_dir(root))) for i, g in enumerate(batch)]
        try:
            for i, (metas, files) in parallel.run_tasks(record_part_files, tasks, workers, backend, ray_address):
                store_part(files, parts_dir(root) / batch[i][0].key)
                overall.add(metas)
            remaining = []
        except parallel.WorkerLost:
            remaining = [g for g in batch if g[0].key not in completed_parts(root)]
            for g in remaining:
                retries[g[0].key] -= 1
                if retries[g[0].key] < 0:
                    raise RuntimeError(f"part {g[0].key} killed its worker twice; giving up") from None
            tqdm_write(f"a worker died; re-recording {len(remaining)} part(s) in flight")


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
    p.add_argument("--episode-steps", type=int, default=EPISODE_STEPS)
    p.add_argument("--seed", type=int, default=0, help="episode i uses env seed seed+i (coverage episode i: "
                   "1,000,000+seed+i; see lerobot_ilsrd.dataset_tools.seeds)")
    p.add_argument("--workers", type=int, default=1, help="episodes (parts) recorded at a time")
    parallel.add_arguments(p, "the parts are recorded")
    p.add_argument("--expert", choices=EXPERTS, default="mpc",
                   help="the labeller: mpc (the MPC planning on the nominal model), mpc_privileged (the MPC "
                        "planning on each episode's true plant: mass, inertia, thrust gain, misalignment), pd")
    p.add_argument("--randomize", nargs="+", default=None, metavar="PRESET|KEY=LO:HI",
                   help="draw each episode's true plant and sensor from these uniform ranges (from its seed): a "
                        f"preset ({', '.join(randomization.PRESETS)}) and/or KEY=LO:HI with KEY one of "
                        f"{', '.join(randomization.RANGES)} (e.g. mass_factor=0.8:1.2 thrust_gain=0.7:1 "
                        "noise_scale=0:3); see lerobot_ilsrd.envs.randomization")
    p.add_argument("--expert-keep-out-margin", type=float, default=None, metavar="M",
                   help="the MPC expert plans to stay M m beyond the chief's keep-out sphere (default: its own "
                        "0.1 m); below the port's own clearance")
    p.add_argument("--expert-keep-out-flank-margin", type=float, default=None, metavar="M",
                   help="the MPC expert's margin on the chief's flank, more than 60° from the port's direction (it "
                        "goes linearly from --expert-keep-out-margin at 30°); default: the same as at the port")
    p.add_argument("--expert-approach-brake", type=float, default=None, metavar="A",
                   help="the MPC expert's braking gate: its planned closing speed towards the chief stays at what "
                        "braking at A N/kg stops at its berth (plus 5 cm/s), thrust in reserve; default: no gate")
    p.add_argument("--obs-noise-std", type=float, default=0.0, help="sensor noise std on every state component")
    p.add_argument("--action-noise-std", type=float, nargs=2, default=(0.0, 0.0), metavar=("THRUST", "TORQUE"),
                   help="Gaussian noise on the EXECUTED action (N/kg, N·m); the clean expert action is recorded")
    p.add_argument("--dart-sigma", type=float, default=0.0, metavar="FRACTION",
                   help="DART: the EXECUTED action is the expert's plus Gaussian noise of std FRACTION × the action "
                        "bound per component (e.g. 0.1: 0.02 N/kg, 0.8 N·m), clipped to the bounds; the recorded label "
                        "is the expert's clean action (not with --action-noise-std)")
    p.add_argument("--separation-range", type=float, nargs=2, default=TASK.separation_range, metavar=("LO", "HI"),
                   help="start separation range (m); e.g. 2 125 covers transients at every range")
    p.add_argument("--max-initial-rate", type=float, default=TASK.max_initial_rate,
                   help="ω₀ uniform in [0, this)³ rad/s (coverage starts: in [−this, this)³)")
    p.add_argument("--coverage-episodes", type=int, default=0,
                   help="also record this many short episodes from states spread over everything a learner "
                        "visits (log-uniform range and speed, any attitude and rate): coverage for imitation")
    p.add_argument("--coverage-steps", type=int, default=300, help="length of each coverage episode")
    p.add_argument("--coverage-range", type=float, nargs=2, default=(1.2, 125.0), metavar=("LO", "HI"),
                   help="coverage starts: distance from the chief (m), log-uniform")
    p.add_argument("--max-initial-speed", type=float, default=1.0,
                   help="coverage starts: speed log-uniform in [1 mm/s, this) m/s")
    p.add_argument("--target-coverage", type=float, default=0.0,
                   help="fraction of coverage episodes that start near the docking port, nearly still (0-1)")
    p.add_argument("--approach-coverage", type=float, default=0.0,
                   help="fraction of coverage episodes that start heading at the chief (--approach-range), as fast "
                        "as the thrust bound can still stop (0-1; with --target-coverage at most 1)")
    p.add_argument("--approach-range", type=float, nargs=2, default=APPROACH_COVERAGE_RANGE, metavar=("LO", "HI"),
                   help="approach coverage starts: distance from the chief's centre (m), log-uniform")
    p.add_argument("--part-frames", type=int, default=PART_FRAMES,
                   help="episodes are recorded in parts of about this many frames: the unit lost on a kill and "
                        "of merge cost (~2 s a part); 1 = one part per episode")
    p.add_argument("--resume", action="store_true", help="continue an existing root to --num-episodes")
    p.add_argument("--push-to-hub", action="store_true", help="push with LeRobot's push_to_hub when done")
    args = p.parse_args(argv)
    parallel.check_arguments(p, args)
    for name in ("obs_noise_std", "action_noise_std", "separation_range", "max_initial_rate", "coverage_range",
                 "max_initial_speed"):
        if not np.isfinite(getattr(args, name)).all():
            p.error(f"--{name.replace('_', '-')} must be finite, got {getattr(args, name)}")
    for name in ("episode_steps", "workers", "coverage_steps", "part_frames"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    for name in ("seed", "obs_noise_std", "max_initial_rate", "max_initial_speed"):
        if not getattr(args, name) >= 0:
            p.error(f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
    try:
        seeds.check("record", args.seed, args.num_episodes)
        seeds.check("coverage", seeds.first("coverage") + args.seed, args.coverage_episodes,
                    f"--seed {args.seed} (coverage seeds {seeds.first('coverage')} + seed …):")
    except ValueError as e:
        p.error(str(e))
    if min(args.action_noise_std) < 0:
        p.error(f"--action-noise-std must be >= 0, got {args.action_noise_std}")
    if not 0 <= args.dart_sigma <= 1:  # also refuses nan
        p.error(f"--dart-sigma must be in [0, 1] (a fraction of the action bound), got {args.dart_sigma}")
    if args.dart_sigma and any(args.action_noise_std):
        p.error("--dart-sigma and --action-noise-std both add executed-action noise: pass one")
    try:
        randomize = parse_randomize(args.randomize or [])
    except ValueError as e:
        p.error(f"--randomize: {e}")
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
    try:
        args.settings = RecordingSettings(
            expert=args.expert, episode_steps=args.episode_steps, obs_noise_std=args.obs_noise_std,
            action_noise_std=tuple(args.action_noise_std), separation_range=tuple(args.separation_range),
            max_initial_rate=args.max_initial_rate, coverage_steps=args.coverage_steps,
            coverage_range=tuple(args.coverage_range), max_initial_speed=args.max_initial_speed,
            target_coverage=args.target_coverage, approach_coverage=args.approach_coverage,
            approach_range=tuple(args.approach_range), randomize=randomize,
            dart_sigma=args.dart_sigma, expert_keep_out_margin=args.expert_keep_out_margin,
            expert_keep_out_flank_margin=args.expert_keep_out_flank_margin,
            expert_approach_brake=args.expert_approach_brake)
    except ValueError as e:
        field_ = next((f for f in ("target_coverage", "approach_coverage", "approach_range", "expert_keep_out_flank_margin",
                                   "expert_approach_brake") if f in str(e)), "expert_keep_out_margin")
        p.error(f"--{field_.replace('_', '-')}: {e}")
    try:
        env = args.settings.make_env().unwrapped
    except ValueError as e:
        p.error(f"the env rejects these settings: {e}")
    # Coverage starts (which the env does not draw) beyond its limits would end at their first step.
    for name, value, limit, what in (("coverage_range", args.coverage_range[1], env.max_distance, "max_distance"),
                                     ("max_initial_speed", args.max_initial_speed, env.max_speed, "max_speed")):
        if not value < limit:
            p.error(f"--{name.replace('_', '-')} must stay below the env's {what} ({limit:g}), "
                    f"got {getattr(args, name)}")
    env.close()
    return args


def main(argv=None) -> None:
    args = parse_args(argv)
    try:
        n = record(args.repo_id, args.root, args.num_episodes, args.seed, args.settings, args.workers, args.resume,
                   args.coverage_episodes, args.part_frames, args.backend, args.ray_address)
    except (OSError, ValueError, RuntimeError) as e:  # bad root, damaged file, locked root, worker crash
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
