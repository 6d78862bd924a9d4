"""The lerobot-train presets in `configs/`, installed as the package data `lerobot_ilsrd.configs`.

`python -m lerobot_ilsrd.presets NAME` prints a preset's path, for `lerobot-train --config_path=...`.
"""

from __future__ import annotations

import argparse
import os
from importlib.resources import files
from pathlib import Path

_CONFIGS = files("lerobot_ilsrd.configs")


def preset_names() -> list[str]:
    """The shipped presets' names, e.g. "ilsrd_cpu" for `configs/ilsrd_cpu.json`."""
    return sorted(f.name.removesuffix(".json") for f in _CONFIGS.iterdir() if f.name.endswith(".json"))


def preset_path(name: str | os.PathLike) -> Path:
    """The file of preset `name`, or `name` itself if it is an existing file (a user's own config)."""
    if Path(name).is_file():
        return Path(name)
    if str(name) not in preset_names():
        raise ValueError(f"config {str(name)!r} is neither an existing file nor a preset "
                         f"(known: {', '.join(preset_names())})")
    return Path(_CONFIGS / f"{name}.json")


if __name__ == "__main__":
    p = argparse.ArgumentParser(prog="python -m lerobot_ilsrd.presets", description="Print a preset's path.")
    p.add_argument("name", choices=preset_names())
    print(preset_path(p.parse_args().name))
