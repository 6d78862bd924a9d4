"""How well the `ilsrd` authority estimate sees the true plant of each recorded episode.

`python -m lerobot_ilsrd.benchmark.authority DATASET_ROOT [--window K] [--at start|near]`: for every
episode long enough, `ILSRDPolicy.authority_estimate` over one K-step window of its recorded
observations and actions, either its first K steps or the K steps before the deputy first comes
within `NEAR_RANGE` of the port. Each estimate is set against the plant in the episode's metadata:
g·cos θ / m per LVLH velocity axis (thrust gain, misalignment angle, mass factor; exact without a
misalignment) and 1/f per body rate (inertia factor). It prints, per group, the episodes used, the
correlation with the truth, the median error and the range of true values.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from ..dataset_tools import record as rec
from ..envs.task import GYM_ID, TASK

NEAR_RANGE = 5.0  # m from the docking port
GROUPS = (("velocity", slice(0, 3)), ("body rate", slice(3, 6)))


def true_authority(env, plant: dict) -> np.ndarray:
    """What the estimate should find on an episode's plant (its metadata's `plant`), from the
    plant's dynamics as `env` (the unwrapped `SpacecraftDocking-v0`) builds them: (6,)."""
    true, nominal = env.plant_params(plant), env.nominal_params
    along = np.cos(np.radians(plant["thrust_misalignment_deg"]))
    return np.r_[np.asarray(true.thrust_gain) * along, np.diag(nominal.inertia) / np.diag(true.inertia)]


def window_end(states: np.ndarray, window: int, at: str) -> int | None:
    """The step the window ends at (its estimate is the policy's input there), or None if the
    episode has no such window."""
    if at == "start":
        end = window
    else:
        near = np.flatnonzero(np.linalg.norm(states[:, :3] - np.asarray(TASK.target_position), axis=1) < NEAR_RANGE)
        end = int(near[0]) if len(near) else -1
    return end if window <= end < len(states) else None


def estimates(root: Path, window: int, at: str) -> tuple[np.ndarray, np.ndarray]:
    """(estimated ĝ, true) per usable episode of the dataset at `root`, each (N, 6)."""
    import gymnasium as gym
    import torch
    from lerobot.configs.types import FeatureType, PolicyFeature

    from ..policies.ilsrd.configuration_ilsrd import ILSRDConfig
    from ..policies.ilsrd.modeling_ilsrd import ILSRDPolicy

    config = ILSRDConfig(history_steps=window, history_encoding="authority", device="cpu",
                         input_features={"observation.state": PolicyFeature(FeatureType.STATE, (13,))},
                         output_features={"action": PolicyFeature(FeatureType.ACTION, (6,))})
    policy = ILSRDPolicy(config)  # no stats: normalised values are the physical ones
    env = gym.make(GYM_ID).unwrapped
    columns = ("episode_index", "observation.state", "action")
    frames = rec.recorded_frames(root, list(columns))
    episode, states, actions = (frames[c] for c in columns)
    bounds = np.searchsorted(episode, np.arange(episode.max() + 2))  # frames are in episode order
    found, truth = [], []
    for index, meta in enumerate(rec.recorded_episodes(root)):
        if "plant" not in meta:
            continue
        s, a = (x[bounds[index]:bounds[index + 1]].astype(np.float64) for x in (states, actions))
        end = window_end(s, window, at)
        if end is None:
            continue
        now = torch.tensor(s[end:end + 1], dtype=torch.float32)
        history = policy.history_input(torch.tensor(s[None, end - window:end], dtype=torch.float32),
                                       torch.tensor(a[None, end - window:end], dtype=torch.float32),
                                       torch.zeros(1, window, dtype=torch.bool), now)
        found.append(1 + policy.authority_estimate(history, now)[0].numpy())
        truth.append(true_authority(env, meta["plant"]))
    return np.array(found).reshape(-1, 6), np.array(truth).reshape(-1, 6)


def summary(found: np.ndarray, truth: np.ndarray) -> list[dict]:
    """Per group: episodes, correlation over every axis of every episode, median |error|, true range."""
    out = []
    for name, axes in GROUPS:
        e, t = found[:, axes].ravel(), truth[:, axes].ravel()
        corr = float(np.corrcoef(e, t)[0, 1]) if len(e) > 1 and e.std() > 0 and t.std() > 0 else float("nan")
        out.append({"group": name, "episodes": len(found), "correlation": corr,
                    "median_error": float(np.median(np.abs(e - t))) if len(e) else float("nan"),
                    "true_range": (float(t.min()), float(t.max())) if len(t) else (float("nan"),) * 2})
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m lerobot_ilsrd.benchmark.authority", description=__doc__.split("\n\n")[0])
    parser.add_argument("root", type=Path, help="a dataset written by ilsrd-record (its meta/ilsrd_episodes.jsonl has the plants)")
    parser.add_argument("--window", type=int, default=50, help="steps in the estimate's window (the policy's history_steps)")
    parser.add_argument("--at", choices=("start", "near"), default="start",
                        help=f"the first window, or the one before the deputy first comes within {NEAR_RANGE:g} m of the port")
    args = parser.parse_args(argv)
    if args.window < 1:
        parser.error(f"--window must be >= 1, got {args.window}")
    if not (args.root / rec.EPISODES_FILE).is_file():
        parser.error(f"{args.root}: no {rec.EPISODES_FILE} (not a dataset written by ilsrd-record)")
    for row in summary(*estimates(args.root, args.window, args.at)):
        low, high = row["true_range"]
        print(f"{row['group']}: {row['episodes']} episodes, correlation {row['correlation']:.3f}, "
              f"median |error| {row['median_error']:.3f}, true values {low:.2f}-{high:.2f}")


if __name__ == "__main__":
    main()
