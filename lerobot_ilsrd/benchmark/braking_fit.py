"""How closely a trained checkpoint reproduces its expert's braking on recorded frames (an offline fit test).

`python -m lerobot_ilsrd.benchmark.braking_fit CHECKPOINT DATASET_ROOT [--range 2 5] [--min-closing 0.5]`:
the dataset's frames where the observed deputy is within the range (m) of the chief's centre and
closing on it at `--min-closing` m/s or more. For each such frame the checkpoint acts once on the
recorded observation, reset as at an episode's first step (so with temporal aggregation its first
chunk's first action alone), and its thrust and the expert's label are compared as braking (thrust
along r̂, away from the chief, N/kg: `collisions.braking`). It prints the frames, the label's and the
policy's braking (median and 90th percentile), their correlation and the policy's shortfall (label
minus policy, median), and for reference the median thrust error (N/kg) over a random sample of all
frames. A policy that fits its data brakes as its labels do here.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from ..dataset_tools.record import recorded_frames
from .collisions import braking, closing_speed

BATCH = 512  # frames acted on at once
SAMPLE = 2000  # frames of the whole dataset for the reference error


def dataset_frames(root: Path) -> tuple[np.ndarray, np.ndarray]:
    """Every frame's observed state (N, 13) and action label (N, 6) of the LeRobotDataset at `root`."""
    frames = recorded_frames(root, ["observation.state", "action"])
    return frames["observation.state"].astype(np.float64), frames["action"].astype(np.float64)


def approach_mask(states: np.ndarray, low: float, high: float, min_closing: float) -> np.ndarray:
    """Frames within [low, high] m of the chief's centre, closing at ≥ min_closing m/s."""
    distance = np.linalg.norm(states[:, :3], axis=1)
    return (distance >= low) & (distance <= high) & (closing_speed(states) >= min_closing)


def first_actions(controller, states: np.ndarray) -> np.ndarray:
    """The controller's action on each state (N, 13) as its first after a reset: (N, 6)."""
    out = []
    for start in range(0, len(states), BATCH):
        controller.reset()
        out.append(controller.act_batch(states[start:start + BATCH]))
    return np.concatenate(out) if out else np.zeros((0, 6))


def fit(controller, states: np.ndarray, labels: np.ndarray, mask: np.ndarray, seed: int = 0) -> dict:
    """The braking comparison on the frames in `mask` and the reference thrust error (see the module)."""
    approach = np.flatnonzero(mask)
    sample = np.random.default_rng(seed).choice(len(states), size=min(SAMPLE, len(states)), replace=False)
    acted = first_actions(controller, states[np.r_[approach, sample]])
    on_approach, on_sample = acted[: len(approach)], acted[len(approach):]
    label = braking(states[approach], labels[approach])
    policy = braking(states[approach], on_approach)
    thrust_error = np.linalg.norm(on_sample[:, :3] - labels[sample, :3], axis=1)
    out = {"frames": len(approach), "sampled": len(sample), "median_thrust_error": float(np.median(thrust_error))}
    if len(approach):
        out |= {"label": np.percentile(label, [50, 90]).tolist(), "policy": np.percentile(policy, [50, 90]).tolist(),
                "shortfall": float(np.median(label - policy)),
                "correlation": float(np.corrcoef(label, policy)[0, 1]) if len(approach) > 1 and label.std() > 0
                and policy.std() > 0 else float("nan")}
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m lerobot_ilsrd.benchmark.braking_fit", description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint", type=Path, help="a pretrained_model folder (lerobot-train or ilsrd-dagger)")
    p.add_argument("root", type=Path, help="a LeRobotDataset folder (ilsrd-record's, or a DAgger run's grown copy)")
    p.add_argument("--range", type=float, nargs=2, default=(2.0, 5.0), metavar=("LOW", "HIGH"),
                   help="distance from the chief's centre, m")
    p.add_argument("--min-closing", type=float, default=0.5, help="closing speed on the chief's centre, m/s")
    args = p.parse_args(argv)
    low, high = args.range
    if not (np.isfinite([low, high]).all() and 0 <= low < high):
        p.error(f"--range needs 0 <= LOW < HIGH (m), got {low:g} {high:g}")
    if not np.isfinite(args.min_closing):
        p.error(f"--min-closing must be finite, got {args.min_closing}")
    if not (args.checkpoint / "config.json").is_file():
        p.error(f"{args.checkpoint}: no config.json (not a pretrained_model folder)")
    if not (args.root / "meta" / "info.json").is_file():
        p.error(f"{args.root}: no meta/info.json (not a LeRobotDataset folder)")
    from ..controllers.policy import PolicyController

    states, labels = dataset_frames(args.root)
    r = fit(PolicyController(args.checkpoint), states, labels, approach_mask(states, low, high, args.min_closing))
    print(f"frames {low:g}-{high:g} m from the chief's centre, closing at >= {args.min_closing:g} m/s: {r['frames']}")
    if r["frames"]:
        print(f"braking along r̂ (N/kg), median / 90th percentile: label {r['label'][0]:.3f} / {r['label'][1]:.3f}, "
              f"policy {r['policy'][0]:.3f} / {r['policy'][1]:.3f}; shortfall (median) {r['shortfall']:.3f}; "
              f"correlation {r['correlation']:.2f}")
    print(f"median thrust error over {r['sampled']} frames of the dataset: {r['median_thrust_error']:.4f} N/kg")


if __name__ == "__main__":
    main()
