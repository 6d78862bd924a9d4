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
    run sequentially; a ValueError naming the file if it cannot be loaded."""
    path = Path(path)
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    if not path.is_file():
        raise ValueError(f"{path} does not exist")
    try:
        return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own types (InvalidProtobuf, Fail, ...)
        reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ValueError(f"{path} is not a loadable ONNX model ({reason})") from None


class TemporalAggregation:
    """LeRobot's `ACTTemporalEnsembler` in NumPy (float32, the same operations in the same
    order): this step's action is the weighted mean Σ w_i a_i / Σ w_i over the chunks that
    predicted it, w_i = exp(−coeff·i) with i = 0 the oldest, kept as a running mean per future
    step. The count of chunks in each running mean follows from the number of updates alone
    (step j ahead, after k updates: min(k, horizon − 1 − j)), so its weights are tabulated."""

    def __init__(self, coeff: float, horizon: int):
        weights = np.exp(-coeff * np.arange(horizon, dtype=np.float32))
        cumsum = np.cumsum(weights)
        counts = np.minimum(np.arange(horizon)[:, None], horizon - 1 - np.arange(horizon - 1))  # [k, j]
        self._kept = cumsum[counts - 1][..., None]  # Σ w over the chunks already in the mean
        self._new = weights[counts][..., None]  # the weight of this step's chunk
        self._total = cumsum[counts][..., None]
        self.reset()

    def reset(self) -> None:
        self._mean, self._updates = None, 0  # running means (B, horizon − 1, 6) of the steps ahead

    def update(self, chunk: np.ndarray) -> np.ndarray:
        """The chunk (B, horizon, 6) predicted at this step → this step's action (B, 6)."""
        if self._mean is None:
            mean = chunk.copy()
        else:
            k = min(self._updates, len(self._kept) - 1)
            mean = self._mean * self._kept[k]
            mean += chunk[:, :-1] * self._new[k]
            mean /= self._total[k]
            mean = np.concatenate([mean, chunk[:, -1:]], axis=1)
        self._mean, self._updates = mean[:, 1:], self._updates + 1
        return mean[:, 0]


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
        self._input, self._output = self.spec["input"]["name"], self.spec["output"]["name"]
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
        return self.session.run([self._output], feed)[0]

    def act_batch(self, observed_states: np.ndarray) -> np.ndarray:
        if self._aggregation is not None:
            action = self._aggregation.update(self.chunk(observed_states))
        else:
            if self._queue is None or self._next == self._n_action_steps:
                self._queue, self._next = self.chunk(observed_states)[:, :self._n_action_steps], 0
            action = self._queue[:, self._next]
            self._next += 1
        return np.clip(action, self.low, self.high).astype(np.float64)  # the mean of clipped actions, to the ulp

    def act(self, observed_state: np.ndarray) -> np.ndarray:
        return self.act_batch(np.asarray(observed_state)[None])[0]
