"""`ilsrd-ablation`: train and evaluate the paper's Table 4 variants from one command.

Each variant is the base `lerobot-train` config plus `--policy.*` overrides: chunk lengths,
the zero and learnable decoder targets, and no temporal aggregation. Every variant is trained
with `lerobot-train` and scored by the benchmark on the `paper` protocol. A rerun reuses a
variant's checkpoint only if it was trained from the same base config, overrides, steps and
dataset (``<variant>/variant.json``; other settings are refused), and its episodes only under
the benchmark's keys (same checkpoint digest and protocol).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

from ..envs.task import EPISODE_STEPS
from ..dataset_tools.provenance import dataset_digest, write_atomic
from ..lerobot_cli import FINAL_CHECKPOINT, lerobot_train, offline_env
from ..presets import preset_path
from . import report
from .protocols import make_protocol
from .run import evaluate, load_done

# name -> --policy.* overrides. "cpu" scales the paper's chunk lengths (100…600 steps at stride
# 1) to strided chunks a CPU can train: the same spans in seconds at a fifth of the tokens.
_TARGETS_AND_AGGREGATION = {
    "Zero Initial Target": {"decoder_target": "zero"},
    "Learnable Target": {"decoder_target": "learnable"},
    "w/o temporal aggregation": {"temporal_aggregation": "false"},
    "IL-SRD (ours)": {},
}
PRESETS: dict[str, dict[str, dict[str, str]]] = {
    preset: {**{f"IL-SRD({n})": {"chunk_size": str(n)} for n in chunks}, **_TARGETS_AND_AGGREGATION}
    for preset, chunks in (("cpu", (5, 10, 30)), ("paper", (100, 200, 400, 600)))
}


def slug(name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in name).strip("_").lower()


def train_variant(name: str, overrides: dict, args, out: Path) -> Path:
    """`lerobot-train` for one variant, unless its checkpoint exists from the same base config,
    overrides, steps and dataset (recorded in ``variant.json``); other settings are refused."""
    checkpoint = out / "train" / FINAL_CHECKPOINT
    settings = {"variant": name, "overrides": overrides, "steps": args.steps, "device": args.device,
                "config": json.loads(args.config_path.read_text()), "dataset": dataset_digest(args.dataset_root)}
    record = out / "variant.json"
    if record.is_file():
        previous = json.loads(record.read_text())
        if previous != settings:
            differ = sorted(k for k in settings if previous.get(k) != settings[k])
            sys.exit(f"ilsrd-ablation: error: {out} holds variant {name!r} trained with other {', '.join(differ)}; "
                     "use another --output-dir or remove it")
        if (checkpoint / "model.safetensors").is_file():
            return checkpoint
    shutil.rmtree(out / "train", ignore_errors=True)  # an interrupted training starts again
    out.mkdir(parents=True, exist_ok=True)
    write_atomic(record, json.dumps(settings, indent=1))
    cmd = lerobot_train(args.repo_id, args.dataset_root, out / "train", config_path=args.config_path, options={
        "policy.device": args.device, "job_name": slug(name), **({"steps": args.steps} if args.steps else {}),
        **{f"policy.{k}": v for k, v in overrides.items()}})
    print(f"[ablation] training {name}: {' '.join(cmd[1:])}", flush=True)
    if subprocess.run(cmd, env=offline_env()).returncode:
        sys.exit(f"ilsrd-ablation: error: lerobot-train failed for variant {name!r} (its output is above)")
    return checkpoint


def main(argv=None) -> None:
    import torch

    import lerobot_ilsrd  # noqa: F401

    p = argparse.ArgumentParser(prog="ilsrd-ablation", description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", choices=sorted(PRESETS), default="cpu")
    p.add_argument("--dataset-root", type=Path, required=True)
    p.add_argument("--repo-id", default="local/spacecraft_docking_mpc")
    p.add_argument("--config-path", default=None,
                   help="base lerobot-train config: a file or a preset name (default ilsrd_<--preset>)")
    p.add_argument("--variants", default=None, help="comma list of variant names (default: all of the preset)")
    p.add_argument("--steps", type=int, default=None, help="override the config's training steps")
    p.add_argument("--runs", type=int, default=1, help="paper protocol runs per start state")
    p.add_argument("--initial-states", type=int, default=5)
    p.add_argument("--episode-steps", type=int, default=EPISODE_STEPS)
    p.add_argument("--device", default="cpu")
    p.add_argument("--output-dir", type=Path, default=Path("outputs/ablation"))
    args = p.parse_args(argv)
    try:
        args.config_path = preset_path(args.config_path or f"ilsrd_{args.preset}")
    except ValueError as e:
        p.error(f"--config-path: {e}")
    variants = PRESETS[args.preset]
    if args.variants:
        wanted = [v.strip() for v in args.variants.split(",")]
        unknown = [v for v in wanted if v not in variants]
        if unknown:
            p.error(f"--variants: unknown {unknown}; the {args.preset} preset has {list(variants)}")
        variants = {v: variants[v] for v in wanted}
    if not (args.dataset_root / "meta" / "info.json").is_file():
        p.error(f"--dataset-root {args.dataset_root} is not a LeRobot dataset (no meta/info.json)")
    if args.steps is not None and args.steps < 1:
        p.error(f"--steps must be >= 1, got {args.steps}")
    torch.set_num_threads(1)

    protocol = make_protocol("paper", initial_states=args.initial_states, runs=args.runs)
    rows = {}
    for name, overrides in variants.items():
        out = args.output_dir / slug(name)
        checkpoint = train_variant(name, overrides, args, out)
        rows[name] = [r["metrics"] for r in evaluate("ilsrd", checkpoint, protocol, out, args.episode_steps, 25,
                                                     load_done(out))]
    text = f"# Ablation ({args.preset} preset, paper protocol)\n\n{report.table(rows)}\n"
    (args.output_dir / "ablation.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
