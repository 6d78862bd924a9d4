"""Several trained policies flown as one controller: each member acts on the same observation
with its own temporal aggregation and clip, and the command is the mean of theirs (so it stays
within the actuator limits). Runs trained from different seeds collide on different starts;
whether their mean collides less is measured in the README ("Two students flown as one": on
the demo's recipe it did not).

An ensemble checkpoint is a folder holding `ENSEMBLE_FILE` and one folder per member, copies of
their `pretrained_model` folders, so it is one self-contained path for `--checkpoint` (and for
Ray, which ships the folder). Write one with

    python -m lerobot_ilsrd.controllers.ensemble OUT CHECKPOINT CHECKPOINT [CHECKPOINT ...]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np

ENSEMBLE_FILE = "ensemble.json"  # {"members": [member folder names inside it], "sources": [where each was copied from]}


def is_ensemble(path: Path) -> bool:
    return Path(path).is_dir() and (Path(path) / ENSEMBLE_FILE).is_file()


def members(path: Path) -> list[Path]:
    """The member folders an ensemble checkpoint lists; ValueError naming its file if the list is
    not ≥ 2 names of folders inside it."""
    spec = Path(path) / ENSEMBLE_FILE
    try:
        names = json.loads(spec.read_text())["members"]
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError):
        raise ValueError(f"{spec} is not an ensemble file (a JSON object with \"members\")") from None
    if not isinstance(names, list) or len(names) < 2 or not all(isinstance(n, str) and n for n in names):
        raise ValueError(f"{spec}: \"members\" must list at least 2 member folder names, got {names!r}")
    folders = [Path(path) / n for n in names]
    for name, folder in zip(names, folders):
        if Path(name).is_absolute() or ".." in Path(name).parts or not folder.is_dir():
            raise ValueError(f"{spec}: member {name!r} is not a folder inside {path}")
    return folders


class EnsembleController:
    """The mean command of its member controllers (each a `Controller` with `act_batch`)."""

    def __init__(self, controllers: list):
        self.controllers = list(controllers)

    def reset(self) -> None:
        for c in self.controllers:
            c.reset()

    def act_batch(self, observed_states: np.ndarray) -> np.ndarray:
        return np.mean([c.act_batch(observed_states) for c in self.controllers], axis=0)

    def act(self, observed_state: np.ndarray) -> np.ndarray:
        return self.act_batch(np.asarray(observed_state)[None])[0]


def write_ensemble(out: Path, checkpoints: list[Path]) -> Path:
    """Copy `checkpoints` (≥ 2 `pretrained_model` folders of one policy type, each complete) into
    `out` as member_0, member_1, … and write its `ENSEMBLE_FILE`; `out` must not exist yet.
    ValueError naming the bad argument."""
    from .registry import check_checkpoint_files, checkpoint_type

    out, checkpoints = Path(out), [Path(c) for c in checkpoints]
    if len(checkpoints) < 2:
        raise ValueError(f"an ensemble needs at least 2 checkpoints, got {len(checkpoints)}")
    if out.exists():
        raise ValueError(f"output {out} exists already: give a new folder")
    for c in checkpoints:
        if not c.is_dir() or is_ensemble(c):
            raise ValueError(f"checkpoint {c} is not a pretrained_model folder")
    scratch = out.with_name(out.name + ".partial")  # no half-written ensemble under `out`
    shutil.rmtree(scratch, ignore_errors=True)
    scratch.mkdir(parents=True)
    names = [f"member_{i}" for i in range(len(checkpoints))]
    for name, c in zip(names, checkpoints):
        shutil.copytree(c, scratch / name)
    (scratch / ENSEMBLE_FILE).write_text(json.dumps({"members": names, "sources": [str(c) for c in checkpoints]},
                                                    indent=1))
    try:  # the registry's own checks of an ensemble: one policy type, every member's files
        checkpoint_type(scratch)
        check_checkpoint_files(scratch)
    except ValueError as e:
        shutil.rmtree(scratch)
        raise ValueError(f"the checkpoints {', '.join(map(str, checkpoints))} make no ensemble "
                         f"(member_i is the i-th of them): {e}") from None
    scratch.rename(out)
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m lerobot_ilsrd.controllers.ensemble",
                                description="Write an ensemble checkpoint (its members' mean command) from "
                                            "pretrained_model folders of one policy type.")
    p.add_argument("output", type=Path, help="the ensemble folder to write (must not exist)")
    p.add_argument("checkpoints", type=Path, nargs="+", help="the members' pretrained_model folders (>= 2)")
    args = p.parse_args(argv)
    try:
        out = write_ensemble(args.output, args.checkpoints)
    except ValueError as e:
        sys.exit(f"error: {e}")
    print(f"wrote {out} ({len(args.checkpoints)} members)")


if __name__ == "__main__":
    main()
