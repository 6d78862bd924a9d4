"""The benchmark's controllers by name: each factory builds a `Controller` for an env; the
checkpoints they take, by the type they declare and the files loading them reads.

Adding a controller is one entry in `CONTROLLERS`: a factory `(env, checkpoint) -> Controller`
(checkpoint is None for model-based controllers), its label, and the `checkpoint_type` its
checkpoint must declare (None: it takes none).
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from ..export import MODEL_FILE, SPEC_FILE
from .ensemble import EnsembleController, is_ensemble, members

PROCESSOR_FILES = ("policy_preprocessor.json", "policy_postprocessor.json")  # of a pretrained_model folder


@dataclass(frozen=True)
class ControllerSpec:
    factory: Callable
    label: str
    checkpoint_type: str | None = None  # as `checkpoint_type(path)` reads it
    options: tuple[str, ...] = ()  # keyword options its factory takes (`make_controller`)

    @property
    def needs_checkpoint(self) -> bool:
        return self.checkpoint_type is not None


def checkpoint_type(path: Path) -> str:
    """What a checkpoint declares itself to be: a LeRobot `pretrained_model` folder's config
    "type" (e.g. "ilsrd", "vanilla_bc"); an `ilsrd-export` folder's policy type with "_onnx"
    ("ilsrd_onnx"); an ensemble folder its members' common type with "_ensemble" ("ilsrd_ensemble");
    for a stable-baselines3 archive (`.zip`) of `rl`, the algorithm in its
    `ilsrd_meta` ("sac", "d4pg"), or "sac" for any SAC archive without one.
    Raises ValueError for anything else, e.g. a D4PG `.pt` of the former hand-written trainer."""
    path = Path(path)
    if is_ensemble(path):
        types = sorted({checkpoint_type(m) for m in members(path)})
        if len(types) != 1 or types[0].endswith("_ensemble"):
            raise ValueError(f"{path} is an ensemble of {', '.join(types)}: its members must be one policy type")
        return f"{types[0]}_ensemble"
    if path.is_dir() and (path / SPEC_FILE).is_file():
        from ..export.controller import read_spec

        return f"{read_spec(path)['policy_type']}_onnx"
    if path.is_dir():
        config = path / "config.json"
        if not config.is_file():
            raise ValueError(f"{path} is a folder without config.json, not a LeRobot pretrained_model")
        try:
            return str(json.loads(config.read_text())["type"])
        except (json.JSONDecodeError, KeyError, TypeError):
            raise ValueError(f"{config} has no policy \"type\"") from None
    if not zipfile.is_zipfile(path):  # SB3 archives and torch files are both zip archives
        raise ValueError(f"{path} is neither a pretrained_model folder nor a SAC/D4PG checkpoint file")
    with zipfile.ZipFile(path) as archive:
        if "_stable_baselines3_version" in archive.namelist():
            data = json.loads(archive.read("data"))
            meta = data.get("ilsrd_meta")
            if isinstance(meta, dict) and "algo" in meta:
                return str(meta["algo"])
            # SAC archives from before `ilsrd_meta["algo"]`: SAC is the only stable-baselines3
            # algorithm with an entropy coefficient.
            return "sac" if "ent_coef" in data else f"stable-baselines3 {data['policy_class'].get('__module__')}"
    import torch

    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several types for files it cannot read
        raise ValueError(f"{path} is not a readable checkpoint ({type(e).__name__}: {e})") from None
    if isinstance(ckpt, dict) and {"config", "meta", "agent"} <= set(ckpt) and "actor" in ckpt["agent"]:
        raise ValueError(f"{path} is a D4PG checkpoint of the former hand-written trainer (.pt), which can no longer "
                         "be loaded: retrain with `ilsrd-train-rl --algo d4pg` (it writes a stable-baselines3 "
                         "final_model.zip)")
    raise ValueError(f"{path} is a torch file, not a SAC/D4PG checkpoint (a stable-baselines3 .zip)")


def _check_safetensors(path: Path) -> None:
    from safetensors import SafetensorError, safe_open

    if not path.is_file():
        raise ValueError(f"{path} does not exist")
    try:
        with safe_open(path, framework="np"):
            pass
    except (SafetensorError, OSError) as e:
        raise ValueError(f"{path} is not a readable safetensors file ({e}): truncated or damaged?") from None


def check_checkpoint_files(path: Path) -> None:
    """Raise ValueError naming the file unless a checkpoint folder holds what loading it reads:
    a `pretrained_model` its model.safetensors, readable, and its processors (normalisation
    stats, action clip) with their state files; an `ilsrd-export` folder a loadable model.onnx.
    (A file checkpoint is one archive, read whole by its loader.)"""
    path = Path(path)
    if not path.is_dir():
        return
    if is_ensemble(path):
        for member in members(path):
            check_checkpoint_files(member)
        return
    if (path / SPEC_FILE).is_file():
        from ..export.controller import load_session

        load_session(path / MODEL_FILE)
        return
    _check_safetensors(path / "model.safetensors")
    for name in PROCESSOR_FILES:
        pipeline = path / name
        if not pipeline.is_file():
            raise ValueError(f"{path} has no {name} (the policy's normalisation stats and action clip)")
        try:
            steps = json.loads(pipeline.read_text())["steps"]
            state_files = [step["state_file"] for step in steps if "state_file" in step]
        except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError):
            raise ValueError(f"{pipeline} is not a LeRobot processor file (no \"steps\")") from None
        for state_file in state_files:
            _check_safetensors(path / state_file)


def _mpc(env, checkpoint, **options):
    from ..dataset_tools.mpc import MPCExpert

    return MPCExpert.from_env(env, **options)


def _mpc_privileged(env, checkpoint, **options):
    from ..dataset_tools.mpc import PrivilegedMPC

    return PrivilegedMPC(env, **options)


def _pid(env, checkpoint):
    from .pid import PIDController

    return PIDController.from_env(env)


def _pd(env, checkpoint):
    from ..dataset_tools.pd import PDController

    return PDController.from_env(env)


def _ram(env, checkpoint):
    from .ram import RamController

    return RamController.from_env(env)


def _lerobot_policy(env, checkpoint):
    from .policy import PolicyController

    return PolicyController(checkpoint)


def _onnx(env, checkpoint):
    from ..export.controller import OnnxController

    return OnnxController(checkpoint)


def _ensemble(env, checkpoint):
    return EnsembleController([make_controller(controller_for_checkpoint(m), env, m) for m in members(checkpoint)])


def _rl(env, checkpoint):
    from ..rl import load_controller

    return load_controller(checkpoint)


# The MPC's berth beyond the keep-out sphere (m) and its braking gate (N/kg) (`MPCConfig`).
MPC_OPTIONS = ("keep_out_margin", "keep_out_flank_margin", "approach_brake")
CONTROLLERS: dict[str, ControllerSpec] = {
    "mpc": ControllerSpec(_mpc, "MPC", options=MPC_OPTIONS),
    "mpc_privileged": ControllerSpec(_mpc_privileged, "MPC (true plant)", options=MPC_OPTIONS),
    "pid": ControllerSpec(_pid, "PID"),
    "pd": ControllerSpec(_pd, "PD"),
    "ram": ControllerSpec(_ram, "Ram (aimed at the chief)"),
    "bc": ControllerSpec(_lerobot_policy, "Vanilla BC", "vanilla_bc"),
    "ilsrd": ControllerSpec(_lerobot_policy, "IL-SRD", "ilsrd"),
    "ilsrd_ensemble": ControllerSpec(_ensemble, "IL-SRD (ensemble)", "ilsrd_ensemble"),
    "ilsrd_onnx": ControllerSpec(_onnx, "IL-SRD (ONNX)", "ilsrd_onnx"),
    "bc_onnx": ControllerSpec(_onnx, "Vanilla BC (ONNX)", "vanilla_bc_onnx"),
    "sac": ControllerSpec(_rl, "SAC", "sac"),
    "d4pg": ControllerSpec(_rl, "D4PG", "d4pg"),
}


def controller_for_checkpoint(checkpoint: Path) -> str:
    """The controller name whose checkpoint type `checkpoint` declares (e.g. "ilsrd")."""
    kind = checkpoint_type(checkpoint)
    names = [name for name, spec in CONTROLLERS.items() if spec.checkpoint_type == kind]
    if not names:
        raise ValueError(f"{checkpoint} is a {kind!r} checkpoint, which no controller takes")
    return names[0]


def make_controller(name: str, env, checkpoint: Path | None = None, **options):
    """The controller `name` for `env`, with its checkpoint if it is learned and any of its
    spec's `options` (e.g. an MPC's ``keep_out_margin``); ValueError naming a bad one."""
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; choose from {sorted(CONTROLLERS)}")
    spec = CONTROLLERS[name]
    if spec.needs_checkpoint and checkpoint is None:
        raise ValueError(f"controller {name!r} needs a checkpoint (--checkpoint {name}=PATH)")
    unknown = sorted(set(options) - set(spec.options))
    if unknown:
        raise ValueError(f"controller {name!r} takes no option {', '.join(unknown)} "
                         f"(its options: {', '.join(spec.options) or 'none'})")
    return spec.factory(env, checkpoint, **options)


def parse_checkpoints(items: list[str], controllers: list[str]) -> dict[str, Path]:
    """`--checkpoint NAME=PATH` arguments → {name: path}, each path checked to exist and to be
    the checkpoint type its controller takes, and one given for every learned controller in
    `controllers`. Raises ValueError naming the bad argument."""
    learned = [n for n, spec in CONTROLLERS.items() if spec.needs_checkpoint]
    checkpoints = {}
    for item in items:
        name, sep, path = item.partition("=")
        if not sep or name not in learned:
            raise ValueError(f"--checkpoint must be NAME=PATH with NAME in {','.join(learned)}, got {item!r}")
        if not Path(path).exists():
            raise ValueError(f"--checkpoint {name}: {path} does not exist")
        try:
            found = checkpoint_type(Path(path))
        except ValueError as e:
            raise ValueError(f"--checkpoint {name}: {e}") from None
        if found != CONTROLLERS[name].checkpoint_type:
            raise ValueError(f"--checkpoint {name}={path}: a {found!r} checkpoint, but {name} ({CONTROLLERS[name].label}) "
                             f"needs type {CONTROLLERS[name].checkpoint_type!r}")
        try:
            check_checkpoint_files(Path(path))
        except ValueError as e:
            raise ValueError(f"--checkpoint {name}: {e}") from None
        checkpoints[name] = Path(path)
    for c in controllers:
        if CONTROLLERS[c].needs_checkpoint and c not in checkpoints:
            raise ValueError(f"controller {c!r} needs --checkpoint {c}=PATH")
    return checkpoints
