"""The output folder of a command, made before any work is done, or a one-line error naming it."""

from __future__ import annotations

import os
import sys
from pathlib import Path


def create_output_dir(path: Path, prog: str, flag: str = "--output-dir") -> Path:
    """Make `path` (and its parents) and check it is writable; otherwise exit with
    ``<prog>: error: <flag> <path>: <why>`` (status 1), naming what is in the way."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        blocker = next((p for p in (path, *path.parents) if p.exists()), None)
        why = (f"{blocker} is a file, not a folder" if blocker is not None and not blocker.is_dir()
               else f"cannot create it ({e.strerror})")
        sys.exit(f"{prog}: error: {flag} {path}: {why}")
    if not os.access(path, os.W_OK | os.X_OK):
        sys.exit(f"{prog}: error: {flag} {path}: not writable")
    return path
