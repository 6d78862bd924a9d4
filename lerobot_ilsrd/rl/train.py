"""Train the paper's DRL baselines on `SpacecraftDocking-v0`.

    python -m lerobot_ilsrd.rl.train --algo sac --preset cpu --seed 0 --output-dir outputs/rl/sac
    python -m lerobot_ilsrd.rl.train --algo sac --preset cpu --seed 0 --output-dir outputs/rl/sac_priv \\
        --obs-noise-std 0.01 --asymmetric
    python -m lerobot_ilsrd.rl.train --algo d4pg --preset long --seed 0 --output-dir outputs/rl/d4pg

Presets (`ALGOS[algo].presets`, i.e. `sac.PRESETS`, `d4pg.PRESETS`): `cpu` trains in about half
an hour on one core, `long` is a longer run of bigger networks. An interrupted run continues
from its latest checkpoint with `--resume`. The result is `OUTPUT_DIR/final_model.zip`; load it
(or any checkpoint) for the benchmark with `lerobot_ilsrd.rl.load_controller`.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import torch

from . import algos


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--algo", choices=tuple(algos.ALGOS), required=True)
    parser.add_argument("--preset", choices=("cpu", "long"), default="cpu")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output-dir", type=Path, required=True)
    parser.add_argument("--total-steps", type=int, help="env steps (overrides the preset's)")
    parser.add_argument("--obs-noise-std", type=float, default=0.0,
                        help="std of the Gaussian sensor noise on every state component (env units)")
    parser.add_argument("--asymmetric", action="store_true",
                        help="SAC only: critics see the noise-free state, the actor the noisy observation")
    parser.add_argument("--resume", action="store_true", help="continue from the latest checkpoint in --output-dir")
    parser.add_argument("--torch-threads", type=int, default=1)
    args = parser.parse_args(argv)
    spec = algos.ALGOS[args.algo]
    if args.asymmetric and spec.privileged_policy is None:
        parser.error(f"--asymmetric is SAC's privileged critic; {args.algo.upper()} is trained as in the paper, "
                     "without it")
    if args.total_steps is not None and args.total_steps <= 0:
        parser.error("--total-steps must be positive")
    torch.set_num_threads(args.torch_threads)

    cfg = spec.presets[args.preset]
    if args.total_steps is not None:
        cfg = dataclasses.replace(cfg, total_steps=args.total_steps)
    path = algos.train(args.algo, cfg, args.output_dir, seed=args.seed, obs_noise_std=args.obs_noise_std,
                       asymmetric=args.asymmetric, resume=args.resume)
    print(f"model: {path}  (lerobot_ilsrd.rl.load_controller)")


if __name__ == "__main__":
    main()
