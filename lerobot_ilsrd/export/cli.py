"""`ilsrd-export`: a trained `ilsrd` or `vanilla_bc` checkpoint as an ONNX control step.

Writes ``<output-dir>/model.onnx`` (observed states → the clipped chunk of physical actions,
`graph`) and ``<output-dir>/controller.json`` (horizon, temporal aggregation, limits, the source
checkpoint's digest), verified against the PyTorch policy before they are written. Run them with
`lerobot_ilsrd.export.controller.OnnxController` (NumPy + onnxruntime), or benchmark them with
``ilsrd-benchmark --controllers ilsrd_onnx --checkpoint ilsrd_onnx=<output-dir>``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..controllers.registry import check_checkpoint_files, checkpoint_type
from ..dataset_tools.provenance import checkpoint_digest
from ..output_dir import create_output_dir
from . import MODEL_FILE, SPEC_FILE

EXPORTABLE = ("ilsrd", "vanilla_bc")


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="ilsrd-export", description=__doc__.split("\n\n")[0])
    p.add_argument("--policy-path", type=Path, required=True,
                   help="a pretrained_model folder, e.g. outputs/train/checkpoints/last/pretrained_model")
    p.add_argument("--output-dir", type=Path, required=True, help="where model.onnx and controller.json go")
    args = p.parse_args(argv)
    path = args.policy_path
    if not path.exists():
        p.error(f"--policy-path {path} does not exist")
    try:
        kind = checkpoint_type(path)
        if kind not in EXPORTABLE:
            p.error(f"--policy-path {path}: a {kind!r} checkpoint; ilsrd-export takes {' or '.join(EXPORTABLE)} "
                    "pretrained_model folders")
        check_checkpoint_files(path)
    except ValueError as e:
        p.error(f"--policy-path: {e}")
    if (args.output_dir / "config.json").exists():
        p.error(f"--output-dir {args.output_dir} holds a pretrained_model (config.json): export into a folder of its own")
    return args


def main(argv=None) -> None:
    args = parse_args(argv)
    import torch

    from ..envs.checks import ConfigFieldError
    from .graph import ExportError, export, exportable_config

    torch.set_num_threads(1)
    try:
        exportable_config(args.policy_path)  # before anything is written
        out = create_output_dir(args.output_dir, "ilsrd-export")
        spec = export(args.policy_path, out, checkpoint_digest(args.policy_path))
    except (ExportError, ConfigFieldError) as e:
        sys.exit(f"ilsrd-export: error: {e}")
    check = spec["verification"]
    if spec["horizon"] == 1:
        schedule = "one action per step"
    elif spec["temporal_aggregation"]:
        schedule = (f"chunks of {spec['horizon']} steps aggregated over time "
                    f"(aggregation_coeff {spec['aggregation_coeff']:g})")
    else:
        schedule = f"chunks of {spec['horizon']} steps, the first {spec['n_action_steps']} of each run open loop"
    print(f"written: {out / MODEL_FILE} ({(out / MODEL_FILE).stat().st_size / 2**20:.2f} MiB, opset {spec['opset']}) "
          f"and {out / SPEC_FILE}\n"
          f"{spec['policy_type']}: {schedule}\n"
          f"verified: max |ONNX - PyTorch| = {check['max_error_of_bound']:.2g} of the action bound over "
          f"{check['states']} states (tolerance {check['tolerance_of_bound']:g})")


if __name__ == "__main__":
    main()
