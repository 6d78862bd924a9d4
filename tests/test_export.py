"""ilsrd-export and the OnnxController: the real CLI on tiny checkpoints, per-step actions equal to
the PyTorch policy's in closed loop, no torch in its process, clear errors for bad input."""

import json
import shutil
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch

import lerobot_ilsrd  # noqa: F401
from lerobot_ilsrd.controllers.policy import PolicyController
from lerobot_ilsrd.controllers.registry import checkpoint_type, controller_for_checkpoint
from lerobot_ilsrd.dataset_tools.provenance import checkpoint_digest
from lerobot_ilsrd.envs.rollout import rollout_batch
from lerobot_ilsrd.export.controller import OnnxController, TemporalAggregation
from lerobot_ilsrd.export.graph import ExportError, export

from conftest import BIN, ENV, REPO, run

BOUND = np.r_[[0.2] * 3, [8.0] * 3]  # the actuator limits (N/kg, N·m)
EQUIVALENCE = 1e-4  # of the action bound, per step


@pytest.fixture(scope="session")
def exported(checkpoint, tmp_path_factory):
    out = tmp_path_factory.mktemp("export") / "onnx"
    res = run([BIN / "ilsrd-export", "--policy-path", checkpoint, "--output-dir", out], out.parent)
    assert "verified: max |ONNX - PyTorch|" in res.stdout
    return out


def variant(checkpoint, dst, **fields):
    """A copy of a pretrained_model folder with config fields replaced."""
    shutil.copytree(checkpoint, dst)
    config = json.loads((dst / "config.json").read_text())
    (dst / "config.json").write_text(json.dumps({**config, **fields}))
    return dst


class Both:
    """Steps the envs with `reference`'s actions and records |other − reference| / bound per step."""

    def __init__(self, reference, other):
        self.reference, self.other, self.errors = reference, other, []

    def reset(self):
        self.reference.reset()
        self.other.reset()

    def act_batch(self, observed_states):
        a, b = self.reference.act_batch(observed_states), self.other.act_batch(observed_states)
        self.errors.append(np.abs(a - b) / BOUND)
        return a


def closed_loop_error(reference, other, seeds=range(3, 13), steps=150, **env_kwargs) -> float:
    """max |Δ action| / bound over every step of a batch of closed-loop episodes (one per seed)."""
    both = Both(reference, other)
    envs = [gym.make("SpacecraftDocking-v0", max_episode_steps=steps, **env_kwargs) for _ in seeds]
    rollout_batch(envs, both, [{"seed": s} for s in seeds])
    return float(np.max(both.errors))


def error_line(out: subprocess.CompletedProcess, prog: str) -> str:
    """The one-line error a failed CLI ends with (after argparse's usage, if any), no traceback."""
    assert out.returncode in (1, 2) and "Traceback" not in out.stderr, out.stderr[-3000:]
    line = out.stderr.strip().splitlines()[-1]
    assert line.startswith(f"{prog}: error: "), out.stderr[-3000:]
    return line


def cli(tool, *args, cwd):
    return subprocess.run([str(BIN / tool), *map(str, args)], cwd=cwd, env=ENV, capture_output=True, text=True,
                          timeout=600)


def test_export_writes_a_graph_and_its_spec_that_the_registry_takes(exported, checkpoint):
    spec = json.loads((exported / "controller.json").read_text())
    assert spec["policy_type"] == "ilsrd" and spec["source"]["digest"] == checkpoint_digest(checkpoint)
    assert spec["horizon"] == 11 and spec["temporal_aggregation"] and spec["n_action_steps"] == 1
    assert spec["aggregation_coeff"] == pytest.approx(1 / 11) and spec["action_high"] == list(BOUND)
    assert spec["verification"]["max_error_of_bound"] <= 1e-4
    assert checkpoint_type(exported) == "ilsrd_onnx" and controller_for_checkpoint(exported) == "ilsrd_onnx"
    assert checkpoint_digest(exported) != checkpoint_digest(checkpoint)
    chunk = OnnxController(exported).chunk(np.zeros((5, 13)))
    assert chunk.shape == (5, 11, 6) and chunk.dtype == np.float32 and (np.abs(chunk) <= BOUND).all()


def test_onnx_actions_equal_pytorch_per_step_in_closed_loop_batched(exported, checkpoint):
    assert closed_loop_error(PolicyController(checkpoint), OnnxController(exported)) <= EQUIVALENCE


def test_open_loop_chunks_without_aggregation_are_exported_too(checkpoint, tmp_path):
    policy = variant(checkpoint, tmp_path / "open_loop", temporal_aggregation=False, n_action_steps=4)
    (tmp_path / "onnx").mkdir()
    spec = export(policy, tmp_path / "onnx", checkpoint_digest(policy))
    assert not spec["temporal_aggregation"] and spec["n_action_steps"] == 4
    assert closed_loop_error(PolicyController(policy), OnnxController(tmp_path / "onnx"), steps=30) <= EQUIVALENCE


def test_keep_out_features_train_through_lerobot_train_and_export(tiny_dataset, tmp_path):
    """`--policy.keep_out_features=true` reaches the checkpoint, and its exported graph computes the
    same features: per-step actions equal PyTorch's in closed loop from starts 3-8 m from the chief,
    where the features do not saturate."""
    train_dir = tmp_path / "train"
    run([BIN / "lerobot-train", "--policy.type=ilsrd", f"--dataset.repo_id={REPO}", f"--dataset.root={tiny_dataset}",
         "--policy.device=cpu", "--policy.push_to_hub=false", "--wandb.enable=false", "--num_workers=0",
         "--steps=2", "--batch_size=4", "--save_freq=2", "--policy.chunk_size=6", "--policy.chunk_stride=2",
         "--policy.keep_out_features=true", f"--output_dir={train_dir}"], tmp_path)
    policy = train_dir / "checkpoints" / "last" / "pretrained_model"
    assert json.loads((policy / "config.json").read_text())["keep_out_features"] is True
    (tmp_path / "onnx").mkdir()
    export(policy, tmp_path / "onnx", checkpoint_digest(policy))
    assert closed_loop_error(PolicyController(policy), OnnxController(tmp_path / "onnx"), steps=60,
                             separation_range=(3.0, 8.0)) <= EQUIVALENCE


def test_vanilla_bc_exports_its_one_action_per_step(tiny_dataset, tmp_path):
    run([BIN / "lerobot-train", "--policy.type=vanilla_bc", f"--dataset.repo_id={REPO}", f"--dataset.root={tiny_dataset}",
         "--policy.device=cpu", "--policy.push_to_hub=false", "--wandb.enable=false", "--num_workers=0",
         "--steps=2", "--batch_size=4", "--save_freq=2", "--policy.hidden_dim=32", f"--output_dir={tmp_path / 'bc'}"],
        tmp_path)
    policy = tmp_path / "bc" / "checkpoints" / "last" / "pretrained_model"
    (tmp_path / "onnx").mkdir()
    spec = export(policy, tmp_path / "onnx", checkpoint_digest(policy))
    assert spec["horizon"] == 1 and checkpoint_type(tmp_path / "onnx") == "vanilla_bc_onnx"
    assert closed_loop_error(PolicyController(policy), OnnxController(tmp_path / "onnx"), steps=40) <= EQUIVALENCE


@pytest.mark.parametrize("coeff, horizon", [(-0.1, 96), (1 / 11, 11), (0.5, 2), (0.3, 1)])
def test_numpy_aggregation_is_lerobots_temporal_ensembler(coeff, horizon):
    from lerobot.policies.act.modeling_act import ACTTemporalEnsembler

    ours, lerobots = TemporalAggregation(coeff, horizon), ACTTemporalEnsembler(coeff, horizon)
    rng = np.random.default_rng(0)
    for _ in range(2 * horizon + 3):
        chunk = rng.normal(size=(3, horizon, 6)).astype(np.float32)
        np.testing.assert_allclose(ours.update(chunk), lerobots.update(torch.from_numpy(chunk)).numpy(), atol=1e-6)


def test_importing_the_controller_loads_neither_torch_nor_lerobot():
    code = ("import sys; import lerobot_ilsrd.export.controller; "
            "assert 'torch' not in sys.modules and 'lerobot' not in sys.modules, "
            "sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'lerobot'))")
    out = subprocess.run([sys.executable, "-c", code], env=ENV, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]


def test_the_pytorch_chunk_runs_through_a_trace_equal_to_the_module_and_dropped_by_train_or_new_weights(checkpoint):
    policy = PolicyController(checkpoint).policy
    state = torch.randn(5, 13)
    with torch.no_grad():
        for b in (1, 5):  # traced at one batch size, run at any
            torch.testing.assert_close(policy.predict_action_chunk({"observation.state": state[:b]}),
                                       policy.dense_chunk(state[:b]), rtol=1e-4, atol=1e-5)
    assert policy._traced
    policy.train()
    assert not policy._traced
    policy.eval()
    policy.predict_action_chunk({"observation.state": state})
    policy.load_state_dict(policy.state_dict())
    assert not policy._traced


def test_benchmark_runs_the_exported_controller_batched_like_the_pytorch_one(exported, checkpoint, tmp_path):
    out = tmp_path / "bench"
    run([BIN / "ilsrd-benchmark", "--controllers", "ilsrd,ilsrd_onnx", "--checkpoint", f"ilsrd={checkpoint}",
         "--checkpoint", f"ilsrd_onnx={exported}", "--protocols", "heldout", "--episodes", "2", "--episode-steps", "50",
         "--output-dir", out], tmp_path)
    results = json.loads((out / "results.json").read_text())
    rows = {c: [r for r in results["episodes"] if r["controller"] == c] for c in ("ilsrd", "ilsrd_onnx")}
    assert [r["seed"] for r in rows["ilsrd"]] == [r["seed"] for r in rows["ilsrd_onnx"]] and len(rows["ilsrd"]) == 2
    assert "| IL-SRD (ONNX) |" in (out / "report.md").read_text()
    for a, b in zip(rows["ilsrd"], rows["ilsrd_onnx"]):
        assert a["status"] == b["status"]
        np.testing.assert_allclose(np.load(out / a["trajectory"])["states"], np.load(out / b["trajectory"])["states"],
                                   atol=1e-5)


@pytest.fixture
def truncated(checkpoint, tmp_path):
    dst = shutil.copytree(checkpoint, tmp_path / "truncated")
    (dst / "model.safetensors").write_bytes((checkpoint / "model.safetensors").read_bytes()[:1000])
    return dst


@pytest.fixture
def a_file(tmp_path):
    (tmp_path / "file").write_text("not a folder")
    return tmp_path / "file"


def test_export_errors_are_one_line_naming_the_path(checkpoint, exported, truncated, a_file, tmp_path):
    no_stats = shutil.copytree(checkpoint, tmp_path / "no_stats")
    (no_stats / "policy_postprocessor_step_0_unnormalizer_processor.safetensors").unlink()
    cases = [(tmp_path, f"{tmp_path} is a folder without config.json"),
             (truncated, f"{truncated / 'model.safetensors'} is not a readable safetensors file"),
             (no_stats, f"{no_stats / 'policy_postprocessor_step_0_unnormalizer_processor.safetensors'} does not exist"),
             (variant(checkpoint, tmp_path / "act", type="act"), "a 'act' checkpoint; ilsrd-export takes ilsrd or vanilla_bc"),
             (exported, "a 'ilsrd_onnx' checkpoint")]
    for policy, message in cases:
        out = cli("ilsrd-export", "--policy-path", policy, "--output-dir", tmp_path / "out", cwd=tmp_path)
        assert message in error_line(out, "ilsrd-export") and out.returncode == 2
    assert not (tmp_path / "out").exists()
    out = cli("ilsrd-export", "--policy-path", checkpoint, "--output-dir", a_file / "onnx", cwd=tmp_path)
    assert f"--output-dir {a_file / 'onnx'}: {a_file} is a file, not a folder" in error_line(out, "ilsrd-export")


def test_a_config_the_graph_cannot_represent_is_refused_naming_the_field(checkpoint, tmp_path):
    policy = variant(checkpoint, tmp_path / "literal", aggregation_renormalize=False)
    out = cli("ilsrd-export", "--policy-path", policy, "--output-dir", tmp_path / "out", cwd=tmp_path)
    assert "aggregation_renormalize=False" in error_line(out, "ilsrd-export") and out.returncode == 1
    assert not (tmp_path / "out").exists()
    with pytest.raises(ExportError, match="prediction='state'"):
        export(variant(checkpoint, tmp_path / "state", prediction="state"), tmp_path, "x")


def test_benchmark_errors_are_one_line_naming_the_path(checkpoint, exported, truncated, a_file, tmp_path):
    common = ["--protocols", "heldout", "--episodes", "1", "--episode-steps", "5"]
    out = cli("ilsrd-benchmark", "--controllers", "ilsrd", "--checkpoint", f"ilsrd={truncated}", *common,
              "--output-dir", tmp_path / "bench", cwd=tmp_path)
    assert f"{truncated / 'model.safetensors'} is not a readable safetensors file" in error_line(out, "ilsrd-benchmark")
    broken = shutil.copytree(exported, tmp_path / "broken")
    (broken / "model.onnx").write_bytes(b"\x08\x07garbage")
    out = cli("ilsrd-benchmark", "--controllers", "ilsrd_onnx", "--checkpoint", f"ilsrd_onnx={broken}", *common,
              "--output-dir", tmp_path / "bench", cwd=tmp_path)
    assert f"{broken / 'model.onnx'} is not a loadable ONNX model" in error_line(out, "ilsrd-benchmark")
    assert not (tmp_path / "bench").exists()
    out = cli("ilsrd-benchmark", "--controllers", "pd", *common, "--output-dir", a_file / "bench", cwd=tmp_path)
    assert f"--output-dir {a_file / 'bench'}: {a_file} is a file, not a folder" in error_line(out, "ilsrd-benchmark")
