"""Train the paper's DRL baselines on `SpacecraftDocking-v0`.

    python -m lerobot_ilsrd.rl.train --algo sac --preset cpu --seed 0 --output-dir outputs/rl/sac
    python -m lerobot_ilsrd.rl.train --algo sac --preset cpu --seed 0 --output-dir outputs/rl/sac_priv \\
        --sensor-noise --asymmetric
    python -m lerobot_ilsrd.rl.train --algo d4pg --preset long --seed 0 --output-dir outputs/rl/d4pg

Presets (`ALGOS[algo].presets`, i.e. `sac.PRESETS`, `d4pg.PRESETS`): `cpu` trains in about half
an hour on one core, `long` is a longer run of bigger networks. An interrupted run continues
from its latest checkpoint with `--resume`. The result is `OUTPUT_DIR/final_model.zip`; load it
(or any checkpoint) for the benchmark with `lerobot_ilsrd.rl.load_controller`.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from pathlib import Path

import torch

from ..output_dir import create_output_dir
from . import algos


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--algo", choices=tuple(algos.ALGOS), required=True)
    parser.add_argument("--preset", choices=("cpu", "long"), default="cpu")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output-dir", type=Path, required=True)
    parser.add_argument("--total-steps", type=int, help="env steps (overrides the preset's)")
    parser.add_argument("--obs-noise-std", type=float, nargs="+", default=[0.0], metavar="STD",
                        help="std of the Gaussian sensor noise (env units): one number for every state component, "
                             "or 13; `--sensor-noise` instead: the benchmark's disturbed-protocol default")
    parser.add_argument("--sensor-noise", action="store_true",
                        help="train with the benchmark's default sensor noise (benchmark.protocols.SENSOR_NOISE_STD)")
    parser.add_argument("--asymmetric", action="store_true",
                        help="SAC only: critics see the noise-free state, the actor the noisy observation")
    parser.add_argument("--resume", action="store_true", help="continue from the latest checkpoint in --output-dir")
    parser.add_argument("--torch-threads", type=int, default=1)
    args = parser.parse_args(argv)
    spec = algos.ALGOS[args.algo]
    if args.asymmetric and spec.privileged_policy is None:
        parser.error(f"--asymmetric is SAC's privileged critic; {args.algo.upper()} is trained as in the paper, "
                     "without it")
    if args.sensor_noise:
        from ..benchmark.protocols import SENSOR_NOISE_STD

        if args.obs_noise_std != [0.0]:
            parser.error("give either --sensor-noise or --obs-noise-std, not both")
        args.obs_noise_std = list(SENSOR_NOISE_STD)
    if len(args.obs_noise_std) not in (1, 13):
        parser.error(f"--obs-noise-std takes 1 or 13 numbers, got {len(args.obs_noise_std)}: {args.obs_noise_std}")
    if not all(math.isfinite(x) and x >= 0 for x in args.obs_noise_std):
        parser.error(f"--obs-noise-std must be finite and >= 0, got {args.obs_noise_std}")
    noise = args.obs_noise_std[0] if len(args.obs_noise_std) == 1 else args.obs_noise_std
    if args.total_steps is not None and args.total_steps <= 0:
        parser.error("--total-steps must be positive")
    torch.set_num_threads(args.torch_threads)

    cfg = spec.presets[args.preset]
    if args.total_steps is not None:
        cfg = dataclasses.replace(cfg, total_steps=args.total_steps)
    create_output_dir(args.output_dir, "ilsrd-train-rl")
    path = algos.train(args.algo, cfg, args.output_dir, seed=args.seed, obs_noise_std=noise,
                       asymmetric=args.asymmetric, resume=args.resume)
    print(f"model: {path}  (lerobot_ilsrd.rl.load_controller)")


if __name__ == "__main__":
    main()
