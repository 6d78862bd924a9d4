"""The exported controller: an `ilsrd-export` folder run with NumPy and onnxruntime alone.

The folder holds `model.onnx`, one stateless control step (observed states → the chunk of
clipped actions the policy predicts from them), and `controller.json`, how chunks become the
actions of successive steps. That memory is kept here, in NumPy, not in the graph. Importing
this module loads neither torch nor LeRobot.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnxruntime as ort

from . import MODEL_FILE, SPEC_FILE

FORMAT = "lerobot-ilsrd onnx controller"
FORMAT_VERSION = 1
SPEC_FIELDS = ("policy_type", "input", "output", "horizon", "temporal_aggregation", "aggregation_coeff",
               "n_action_steps", "action_low", "action_high")


def read_spec(folder: str | Path) -> dict:
    """`controller.json` of an export folder; ValueError naming the file (and field) if it is
    missing, unreadable or not written by this version of `ilsrd-export`."""
    path = Path(folder) / SPEC_FILE
    try:
        spec = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"{folder} has no {SPEC_FILE}, not an ilsrd-export folder") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: not readable JSON ({e})") from None
    if not isinstance(spec, dict) or spec.get("format") != FORMAT:
        raise ValueError(f"{path} was not written by ilsrd-export (no \"format\": {FORMAT!r})")
    if spec.get("version") != FORMAT_VERSION:
        raise ValueError(f"{path} has version {spec.get('version')!r}; this ilsrd reads version {FORMAT_VERSION}: "
                         "export the checkpoint again")
    missing = [name for name in SPEC_FIELDS if name not in spec]
    if missing:
        raise ValueError(f"{path} lacks {', '.join(missing)}")
    return spec


def load_session(path: str | Path) -> ort.InferenceSession:
    """An onnxruntime session of an ONNX file (an export folder's `model.onnx`) on one thread,
    run sequentially; a ValueError naming the file if it cannot be loaded. onnxruntime's
    SkipLayerNormalization fusion is off: its kernel made `ilsrd`'s step slower here (batch 1:
    0.22 → 0.20 ms without it; batch 25: 3.5 → 2.7 ms)."""
    path = Path(path)
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    if not path.is_file():
        raise ValueError(f"{path} does not exist")
    try:
        return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"],
                                    disabled_optimizers=["SkipLayerNormFusion"])
    except Exception as e:  # onnxruntime raises its own types (InvalidProtobuf, Fail, ...)
        reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ValueError(f"{path} is not a loadable ONNX model ({reason})") from None


class TemporalAggregation:
    """LeRobot's `ACTTemporalEnsembler` in NumPy (float32, to its rounding): this step's action
    is the weighted mean Σ w_i a_i / Σ w_i over the chunks that predicted it, w_i = exp(−coeff·i)
    with i = 0 the oldest. Kept as weighted sums per future step: the number of chunks behind
    each (step j ahead, after k updates: min(k, horizon − 1 − j)) follows from k alone, so the
    weight each new chunk gets and each step's Σ w_i are tabulated. The sums sit in a window
    that slides along a buffer twice the horizon long, moved back once every horizon steps."""

    def __init__(self, coeff: float, horizon: int):
        weights = np.exp(-coeff * np.arange(horizon, dtype=np.float32))
        counts = np.minimum(np.arange(horizon + 1)[:, None], horizon - 1 - np.arange(horizon))  # [k, j]
        self._new = weights[counts][..., None]  # (horizon + 1, horizon, 1): this chunk's weight per step ahead
        self._inverse_total = (1.0 / np.cumsum(weights)[counts[:, 0]]).astype(np.float32)  # 1 / Σ w_i of this step
        self.horizon = horizon
        self.reset()

    def reset(self) -> None:
        self._sums, self._start, self._updates = None, 0, 0

    def update(self, chunk: np.ndarray) -> np.ndarray:
        """The chunk (B, horizon, 6) predicted at this step → this step's action (B, 6)."""
        h = self.horizon
        if self._sums is None:
            self._sums = np.zeros((len(chunk), 2 * h, chunk.shape[2]), dtype=np.float32)
        k, start = min(self._updates, h), self._start
        window = self._sums[:, start:start + h]
        window += chunk * self._new[k]
        action = window[:, 0] * self._inverse_total[k]
        self._updates, self._start = self._updates + 1, start + 1
        if self._start == h:  # slide back: the next window's first h − 1 sums to the front
            self._sums[:, :h - 1] = self._sums[:, h:2 * h - 1]
            self._sums[:, h - 1:] = 0.0
            self._start = 0
        return action


class OnnxController:
    """An export folder as a `Controller` and `BatchController` (`envs.rollout`), like
    `PolicyController`: observed 13-states (LVLH position m, velocity m/s, quaternion, body rate
    rad/s) → 6-actions (LVLH thrust N/kg, body torque N·m), one env (`act`) or a batch of envs
    stepped together (`act_batch`, one row and one history per env). Each step runs the graph
    once and either aggregates its chunk with the earlier ones (`TemporalAggregation`) or, with
    aggregation off, executes the first n_action_steps of a chunk open loop before the next."""

    def __init__(self, folder: str | Path):
        self.spec = read_spec(folder)
        self.session = load_session(Path(folder) / MODEL_FILE)
        self._input, self._outputs = self.spec["input"]["name"], [self.spec["output"]["name"]]
        self.low = np.asarray(self.spec["action_low"], dtype=np.float32)
        self.high = np.asarray(self.spec["action_high"], dtype=np.float32)
        self._aggregation = (TemporalAggregation(self.spec["aggregation_coeff"], self.spec["horizon"])
                             if self.spec["temporal_aggregation"] else None)
        self._n_action_steps = int(self.spec["n_action_steps"])
        self.reset()

    def reset(self) -> None:
        """Forget every earlier chunk (call at every env reset)."""
        if self._aggregation is not None:
            self._aggregation.reset()
        self._queue, self._next = None, 0  # the open-loop chunk (B, n_action_steps, 6) and its next step

    def chunk(self, observed_states: np.ndarray) -> np.ndarray:
        """One graph run: observed states (B, 13) → clipped action chunk (B, horizon, 6), float32."""
        feed = {self._input: np.asarray(observed_states, dtype=np.float32)}
        return self.session.run(self._outputs, feed)[0]

    def act_batch(self, observed_states: np.ndarray) -> np.ndarray:
        if self._aggregation is not None:
            action = self._aggregation.update(self.chunk(observed_states))
        else:
            if self._queue is None or self._next == self._n_action_steps:
                self._queue, self._next = self.chunk(observed_states)[:, :self._n_action_steps], 0
            action = self._queue[:, self._next]
            self._next += 1
        # the mean of clipped actions is within the limits to the ulp; np.clip costs 5 µs more
        return np.minimum(np.maximum(action, self.low), self.high).astype(np.float64)

    def act(self, observed_state: np.ndarray) -> np.ndarray:
        return self.act_batch(np.asarray(observed_state)[None])[0]
