"""Running LeRobot's console scripts (lerobot-train, lerobot-eval) and ours from this venv."""

from __future__ import annotations

import os
import sys
from pathlib import Path

FINAL_CHECKPOINT = Path("checkpoints") / "last" / "pretrained_model"  # under a lerobot-train --output_dir


def command(tool: str, *args) -> list[str]:
    """argv for a console script installed beside the running interpreter."""
    return [str(Path(sys.executable).parent / tool), *(str(a) for a in args)]


# Before exec'ing the command: ask Linux to SIGKILL this process when its parent dies
# (PR_SET_PDEATHSIG = 1; kept across exec). Elsewhere the command runs as it is.
_GUARD = ("import ctypes, os, sys\nif sys.platform == 'linux': ctypes.CDLL(None).prctl(1, 9)\n"
          "os.execv(sys.argv[1], sys.argv[1:])")


def dying_with_parent(argv: list[str]) -> list[str]:
    """`argv` run so that it is killed with the process that starts it (a cancelled Ray task or a
    kill -9 then leaves no lerobot-train behind; Ctrl-C and normal exits are unchanged)."""
    return [sys.executable, "-c", _GUARD, *argv]


def offline_env(**extra: str) -> dict[str, str]:
    """The environment for a stage: HF_HUB_OFFLINE=1 unless the caller set it, plus `extra`."""
    return {**os.environ, "HF_HUB_OFFLINE": os.environ.get("HF_HUB_OFFLINE", "1"), **extra}


def lerobot_train(repo_id: str, root: Path, output_dir: Path, *, config_path: Path | None = None,
                  policy_path: Path | None = None, options: dict | None = None) -> list[str]:
    """argv of `lerobot-train` on the local dataset `root`: from a preset (`config_path`) or
    from a checkpoint (`policy_path`, a fine-tune), with `options` as ``--key=value`` (bools
    lower-case); its final checkpoint is ``output_dir / FINAL_CHECKPOINT``."""
    if (config_path is None) == (policy_path is None):
        raise ValueError("lerobot_train needs exactly one of config_path and policy_path")
    start = f"--config_path={config_path}" if config_path is not None else f"--policy.path={policy_path}"
    flags = [f"--{k}={str(v).lower() if isinstance(v, bool) else v}" for k, v in (options or {}).items()]
    return command("lerobot-train", start, f"--dataset.repo_id={repo_id}", f"--dataset.root={root}",
                   f"--output_dir={output_dir}", *flags)
