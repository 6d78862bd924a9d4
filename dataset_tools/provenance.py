"""What identifies a resumable output, and the append-only jsonl logs that record it.

A resumed run may reuse an output only if everything that determined it is the same: the
settings (`settings_digest`) and, for a learned controller, the weights it ran
(`checkpoint_digest`). The jsonl logs (recorder metadata, benchmark rows) are appended one
line at a time; a kill mid-write leaves at most one partial last line, which `read_jsonl`
drops (and `append_jsonl` cuts off before writing). Anything else unreadable is an error
naming the file and line.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from pathlib import Path

from ..controllers.ensemble import is_ensemble, members
from ..export import MODEL_FILE, SPEC_FILE

# A pretrained_model folder's (config, weights), or an ilsrd-export folder's (spec, graph).
CHECKPOINT_FILES = ("config.json", "model.safetensors", SPEC_FILE, MODEL_FILE)
# The processors' state (normalisation stats) decides the actions as much as the weights do.
PROCESSOR_GLOB = "policy_*processor*"
DATASET_FILES = ("meta/info.json", "meta/stats.json", "meta/ilsrd_episodes.jsonl")


class CorruptFileError(ValueError):
    """A file that cannot be read as what it should be; the message names the file."""


def settings_digest(settings: dict) -> str:
    """A short stable hash of JSON-serialisable settings (key order does not matter)."""
    text = json.dumps(settings, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _files_digest(files: list[Path]) -> str:
    h = hashlib.sha256()
    for f in files:
        h.update(f.name.encode())
        with open(f, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()[:16]


def checkpoint_digest(path: str | Path) -> str:
    """A short hash of a `pretrained_model` folder's config, weights and processor state (its
    identity, wherever it is copied), of an `ilsrd-export` folder's controller.json and graph;
    for a file checkpoint (an RL actor), of the file; for an ensemble, of its members' digests."""
    path = Path(path)
    if path.is_file():
        return _files_digest([path])
    if is_ensemble(path):
        return settings_digest({"ensemble": [checkpoint_digest(m) for m in members(path)]})
    files = [path / name for name in CHECKPOINT_FILES if (path / name).is_file()]
    if not files:
        raise FileNotFoundError(f"checkpoint {path} has none of {CHECKPOINT_FILES}")
    return _files_digest(files + sorted(path.glob(PROCESSOR_GLOB)))


def dataset_digest(root: str | Path) -> str:
    """A short hash of a LeRobot dataset's metadata (info, stats, per-episode log): it changes
    whenever episodes are added or re-recorded."""
    files = [Path(root) / name for name in DATASET_FILES if (Path(root) / name).is_file()]
    if not files:
        raise FileNotFoundError(f"{root} is not a LeRobot dataset (none of {DATASET_FILES})")
    return _files_digest(files)


def _complete_text(path: Path) -> tuple[str, bool]:
    """The file's text up to its last newline, and whether a partial tail was dropped."""
    text = path.read_text()
    if text and not text.endswith("\n"):
        return text[:text.rfind("\n") + 1], True
    return text, False


def read_jsonl(path: str | Path) -> list[dict]:
    """The rows of a jsonl log ([] if it does not exist). A partial last line (a kill during
    the write) is dropped with a warning; any other bad line raises `CorruptFileError`."""
    path = Path(path)
    if not path.is_file():
        return []
    text, partial = _complete_text(path)
    if partial:
        print(f"warning: {path}: dropping an incomplete last line (interrupted write)", file=sys.stderr)
    rows = []
    for number, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as e:
            raise CorruptFileError(f"{path}, line {number}: not valid JSON ({e.msg}); "
                                   "remove or repair that line") from None
        if not isinstance(row, dict):
            raise CorruptFileError(f"{path}, line {number}: expected a JSON object, got {type(row).__name__}")
        rows.append(row)
    return rows


def append_jsonl(path: str | Path, row: dict) -> None:
    """Append one row as one line, flushed to disk; a partial last line is cut off first."""
    path = Path(path)
    if path.is_file():
        text, partial = _complete_text(path)
        if partial:
            with open(path, "r+") as f:
                f.truncate(len(text.encode()))
    with open(path, "a") as f:
        f.write(json.dumps(row) + "\n")
        f.flush()
        os.fsync(f.fileno())


def write_atomic(path: str | Path, text: str) -> None:
    """Write a whole file so that a reader sees the old or the new content, never a part."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
