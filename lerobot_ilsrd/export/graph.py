"""One control step of a trained `ilsrd` or `vanilla_bc` as an ONNX graph, checked against PyTorch.

The graph maps observed 13-states (B, 13), float32 in physical units, to the dense chunk of
actions (B, horizon, 6) the policy predicts from them (LVLH thrust N/kg, body torque N·m):
the preprocessor's normalisation, the network (`dense_chunk`: for `ilsrd` the transformer, the
asinh decoding and the interpolation of knots to every step; for `vanilla_bc` its one action, a
chunk of 1), the postprocessor's un-normalisation and clip to the actuator limits; for `ilsrd`
all of it as `compact_ilsrd.CompactNetwork`, rewritten for fewer nodes (opset 23's `Attention`
among them). It is stateless: `controller.OnnxController` aggregates the chunks of successive steps.
"""

from __future__ import annotations

import json
import logging
import os
import warnings
from pathlib import Path

import numpy as np
import torch
from lerobot.configs import FeatureType, PreTrainedConfig
from lerobot.utils.constants import ACTION, OBS_STATE
from onnxscript import opset23 as op23
from torch import Tensor, nn

from ..controllers.policy import PolicyController
from ..dataset_tools.provenance import write_atomic
from ..envs.task import TASK
from ..policies.ilsrd.compact_ilsrd import CompactNetwork, scaled_attention
from . import MODEL_FILE, SPEC_FILE
from .controller import FORMAT, FORMAT_VERSION, load_session

OPSET = 23  # the first with a standard `Attention` op
INPUT, OUTPUT = "observed_state", "action_chunk"
# The processor steps the graph reproduces, by registry name, in order (ours: `make_ilsrd_pre_post_processors`).
PIPELINES = {"policy_preprocessor.json": ["rename_observations_processor", "to_batch_processor",
                                          "device_processor", "normalizer_processor"],
             "policy_postprocessor.json": ["unnormalizer_processor", "ilsrd_clip_action", "device_processor"]}
TOLERANCE = 1e-4  # max |ONNX − PyTorch| over the verification states, in units of each action's bound
# (float32 rounding, amplified by the asinh decoding, gives a few 1e-6)
VERIFY_SCALES = (1.0, 10.0, 100.0, 1000.0)  # × the docking tolerances: verification states from docked to far


class ExportError(ValueError):
    """A checkpoint the graph cannot represent exactly, or an export that does not match PyTorch."""


def exportable_config(policy_path: Path) -> PreTrainedConfig:
    """The checkpoint's config, or ExportError naming why its inference cannot be one stateless
    graph plus `OnnxController`'s aggregation (`unsupported`)."""
    config = PreTrainedConfig.from_pretrained(str(policy_path))
    why = unsupported(policy_path, config)
    if why:
        raise ExportError(f"{policy_path} cannot be exported: {why}")
    return config


def unsupported(policy_path: Path, config) -> str | None:
    """Why the checkpoint's inference cannot be one stateless graph plus `OnnxController`'s
    aggregation, naming the field or processor step; None if it can."""
    for name, expected in PIPELINES.items():
        steps = json.loads((policy_path / name).read_text())["steps"]
        names = [s.get("registry_name") for s in steps]
        if names != expected:
            return f"{policy_path / name}: processor steps {names}, the graph holds {expected}"
        renames = steps[0]["config"].get("rename_map") if name == "policy_preprocessor.json" else None
        if renames:
            return f"{policy_path / name}: rename_map {renames} (the graph takes {OBS_STATE} as it is)"
    if config.type != "ilsrd":
        return None
    if config.history_steps:
        return (f"history_steps={config.history_steps}: the policy conditions on its last observations and actions, "
                "which the stateless graph does not keep; only history_steps=0 exports")
    if config.prediction != "action":
        return (f"prediction={config.prediction!r}: the inverse-dynamics servo acts on the aggregated state "
                "inside select_action; only prediction='action' exports")
    if config.temporal_aggregation and not config.aggregation_renormalize:
        return "aggregation_renormalize=False: OnnxController aggregates with LeRobot's renormalised weights only"
    if config.temporal_aggregation and (config.action_transform != "asinh"
                                        or any(lo > -hi for lo, hi in zip(config.action_low, config.action_high))):
        return (f"action_transform={config.action_transform!r} with temporal_aggregation: the graph clips each "
                "chunk before aggregation, PyTorch the aggregate; they agree only for chunks within the limits, "
                "which action_transform='asinh' with action_low = -action_high guarantees")
    return None


def action_schedule(config) -> dict:
    """How `OnnxController` turns successive chunks into actions, as the policy's select_action
    does: `ilsrd`'s horizon (steps per chunk) with temporal aggregation (κ = aggregation_coeff) or
    n_action_steps executed open loop; `vanilla_bc`'s one action per step."""
    if config.type == "vanilla_bc":
        return {"horizon": 1, "temporal_aggregation": False, "aggregation_coeff": None, "n_action_steps": 1}
    return {"horizon": config.horizon, "temporal_aggregation": config.temporal_aggregation,
            "aggregation_coeff": float(config.kappa) if config.temporal_aggregation else None,
            "n_action_steps": config.n_action_steps}


@torch.library.custom_op("ilsrd::attention", mutates_args=())
def attention(q: Tensor, k: Tensor, v: Tensor, heads: int) -> Tensor:
    """`compact_ilsrd.scaled_attention` as one op, exported as one ONNX `Attention` node in its
    3-D form (no reshapes or transposes around it)."""
    return scaled_attention(q, k, v, heads)


@attention.register_fake
def _(q, k, v, heads):
    return q.new_empty(q.shape[:-1] + v.shape[-1:])


def _attention_onnx(q, k, v, heads: int):
    return op23.Attention(q, k, v, q_num_heads=heads, kv_num_heads=heads, scale=1.0)[0]


def compact_step(controller: PolicyController) -> nn.Module:
    """observed states (B, 13), physical → clipped action chunk (B, horizon, 6), physical: an
    `ilsrd` checkpoint's `ControlStep` as `CompactNetwork`, the processors' maps folded in."""
    normalizer = controller.preprocessor.steps[-1]
    unnormalizer, clip = controller.postprocessor.steps[:2]
    return CompactNetwork(controller.policy,
                          normalize=lambda x: normalizer._apply_transform(x, OBS_STATE, FeatureType.STATE),
                          unnormalize=lambda x: unnormalizer._apply_transform(x, ACTION, FeatureType.ACTION, inverse=True),
                          bounds=(clip.low, clip.high), attend=attention)


class ControlStep(nn.Module):
    """observed states (B, 13), physical → clipped action chunk (B, horizon, 6), physical: the
    loaded checkpoint's own processor steps around its `dense_chunk`."""

    def __init__(self, controller: PolicyController):
        super().__init__()
        self.policy = controller.policy
        self.normalizer = controller.preprocessor.steps[-1]
        self.unnormalizer, self.clip = controller.postprocessor.steps[:2]
        self.register_buffer("low", torch.tensor(self.clip.low, dtype=torch.float32))
        self.register_buffer("high", torch.tensor(self.clip.high, dtype=torch.float32))

    def forward(self, observed_state: Tensor) -> Tensor:
        state = self.normalizer._apply_transform(observed_state, OBS_STATE, FeatureType.STATE)
        chunk = self.unnormalizer._apply_transform(self.policy.dense_chunk(state), ACTION, FeatureType.ACTION,
                                                   inverse=True)
        return torch.clamp(chunk, self.low, self.high)


def verification_states(n_per_scale: int = 32, seed: int = 0) -> np.ndarray:
    """Observed states (n, 13) around the docking target, off it by `VERIFY_SCALES` × the docking
    tolerances (position m, velocity m/s, attitude rad, rate rad/s): docked to tens of metres out."""
    rng = np.random.default_rng(seed)
    pos, vel, att, rate = TASK.tolerances
    states = []
    for c in VERIFY_SCALES:
        n = n_per_scale
        q = np.asarray(TASK.target_quaternion) + np.c_[np.zeros(n), rng.normal(0, min(c * att, 1.0) / 2, (n, 3))]
        states.append(np.c_[np.asarray(TASK.target_position) + rng.normal(0, c * pos, (n, 3)),
                            rng.normal(0, c * vel, (n, 3)), q / np.linalg.norm(q, axis=1, keepdims=True),
                            rng.normal(0, c * rate, (n, 3))])
    return np.concatenate(states).astype(np.float32)


def pytorch_chunk(controller: PolicyController, observed_states: np.ndarray) -> np.ndarray:
    """The PyTorch reference of the graph: LeRobot's preprocessing and the saved pipelines around
    the policy's `predict_action_chunk`, as `PolicyController` runs them → (B, horizon, 6)."""
    with torch.no_grad():
        batch = controller.preprocessor(controller._to_batch({"agent_pos": observed_states}))
        return controller.postprocessor(controller.policy.predict_action_chunk(batch)).numpy()


def max_relative_error(controller: PolicyController, session, states: np.ndarray, bound: np.ndarray) -> float:
    """max |ONNX − PyTorch| / bound over the states, at batch 1 (the first) and batch len(states)."""
    errors = [np.abs(session.run([OUTPUT], {INPUT: s})[0] - pytorch_chunk(controller, s)) / bound
              for s in (states[:1], states)]
    return float(max(e.max() for e in errors))


def export(policy_path: Path, output_dir: Path, digest: str) -> dict:
    """Write `model.onnx` and `controller.json` into the folder `output_dir` (existing ones
    replaced only once the new graph has verified); returns the controller spec. Raises
    ExportError for a checkpoint it cannot represent or a graph off PyTorch by more than TOLERANCE."""
    config = exportable_config(policy_path)
    controller = PolicyController(policy_path)
    # `ilsrd` rewritten for a small graph; `ControlStep` is the checkpoint's own steps as they are.
    step = (compact_step(controller) if config.type == "ilsrd" else ControlStep(controller)).eval()
    clip = controller.postprocessor.steps[1]
    tmp = output_dir / f".{MODEL_FILE}.tmp"
    logging.getLogger("onnxscript").setLevel(logging.ERROR)  # its optimiser's notes on each constant fold
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # torch.export's notes on the traced code
        program = torch.onnx.export(step, (torch.zeros(2, 13),), dynamo=True, external_data=False, optimize=True,
                                    opset_version=OPSET, input_names=[INPUT], output_names=[OUTPUT], verbose=False,
                                    custom_translation_table={torch.ops.ilsrd.attention.default: _attention_onnx},
                                    dynamic_shapes=({0: torch.export.Dim("batch")},))
    program.save(tmp)
    states, bound = verification_states(), np.maximum(np.abs(np.asarray(clip.low)), np.abs(np.asarray(clip.high)))
    error = max_relative_error(controller, load_session(tmp), states, bound)
    if not error <= TOLERANCE:
        tmp.unlink()
        raise ExportError(f"the exported graph is off the PyTorch policy by {error:.3g} of the action bound "
                          f"(tolerance {TOLERANCE:g}) on the verification states; not written")
    schedule = action_schedule(config)
    spec = {"format": FORMAT, "version": FORMAT_VERSION, "policy_type": config.type,
            "source": {"path": str(policy_path), "digest": digest},
            "model": MODEL_FILE, "opset": OPSET, "exporter": f"torch.onnx (dynamo) {torch.__version__}",
            "input": {"name": INPUT, "shape": ["batch", 13], "dtype": "float32",
                      "units": "observed state: LVLH position m, velocity m/s, quaternion (w, x, y, z), body rate rad/s"},
            "output": {"name": OUTPUT, "shape": ["batch", schedule["horizon"], 6], "dtype": "float32",
                       "units": "actions of this and the next horizon-1 steps: LVLH thrust N/kg, body torque N·m, "
                                "clipped to action_low/high"},
            **schedule,
            "action_low": list(clip.low), "action_high": list(clip.high),
            "verification": {"states": len(states), "max_error_of_bound": error, "tolerance_of_bound": TOLERANCE}}
    (output_dir / SPEC_FILE).unlink(missing_ok=True)  # never an old spec beside the new graph
    os.replace(tmp, output_dir / MODEL_FILE)
    write_atomic(output_dir / SPEC_FILE, json.dumps(spec, indent=1) + "\n")
    return spec
