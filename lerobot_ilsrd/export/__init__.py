"""A trained policy as a stateless ONNX control step (`ilsrd-export`, `graph`) and the controller
that runs it with NumPy and onnxruntime alone (`controller`, which imports neither torch nor LeRobot).

An export folder holds these two files (its identity for `checkpoint_digest` and the registry):
"""

MODEL_FILE = "model.onnx"  # the graph of one control step
SPEC_FILE = "controller.json"  # how its chunks become actions, the limits, the source checkpoint
