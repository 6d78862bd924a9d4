"""Configs are package data found one way: the wheel's console scripts and presets work outside the checkout."""

import json
import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from lerobot_ilsrd.benchmark import ablation
from lerobot_ilsrd.presets import preset_names, preset_path

from conftest import ENV

ROOT = Path(__file__).resolve().parents[1]


def _source_copy(dest: Path) -> Path:
    """What the wheel is built from, copied so the build leaves no build/ in the checkout (whose stale
    files a later wheel would ship): pyproject, README and the folders its package-dir maps."""
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    folders = {Path(d).parts[0] for d in pyproject["tool"]["setuptools"]["package-dir"].values()}
    for name in ("pyproject.toml", pyproject["project"]["readme"]):
        shutil.copy2(ROOT / name, dest / name)
    for folder in folders:
        shutil.copytree(ROOT / folder, dest / folder, ignore=shutil.ignore_patterns("__pycache__"))
    return dest


def _run(*cmd, env, cwd=None) -> str:
    out = subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    return out.stdout


def test_installed_wheel_runs_its_console_script_and_finds_presets_outside_the_checkout(tmp_path):
    src, wheels, target, elsewhere = (tmp_path / d for d in ("src", "wheels", "target", "elsewhere"))
    for d in (src, elsewhere):
        d.mkdir()
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "--no-input", "-q"]
    offline = {**ENV, "PIP_NO_INDEX": "1"}
    _run(*pip, "wheel", "--no-deps", "--no-build-isolation", "-w", wheels, _source_copy(src), env=offline)
    (wheel,) = wheels.glob("lerobot_policy_ilsrd-*.whl")
    _run(*pip, "install", "--no-deps", "--target", target, wheel, env=offline)
    # The wheel's copy first on sys.path; its dependencies still come from this venv.
    env = {**ENV, "PYTHONPATH": os.pathsep.join(filter(None, [str(target), os.environ.get("PYTHONPATH")]))}

    def run_there(*cmd):
        return _run(*cmd, env=env, cwd=elsewhere)

    # The same interpreter and sys.path the console script below runs with: modules come from the wheel.
    where = json.loads(run_there(sys.executable, "-c", "import json, lerobot_ilsrd, lerobot_ilsrd.dataset_tools.record"
                                 " as r, lerobot_ilsrd.presets as p; print(json.dumps([lerobot_ilsrd.__file__, "
                                 "r.__file__, p.preset_names()]))"))
    assert all(Path(f).is_relative_to(target) for f in where[:2]), where
    assert where[2] == preset_names() == ["ilsrd_cpu", "ilsrd_paper", "vanilla_bc_cpu"]
    assert "--num-episodes" in run_there(target / "bin" / "ilsrd-record", "--help")

    path = Path(run_there(sys.executable, "-m", "lerobot_ilsrd.presets", "ilsrd_cpu").strip())
    assert path.is_relative_to(target) and path.is_file(), path
    assert json.loads(path.read_text())["policy"]["type"] == "ilsrd"


def test_preset_path_takes_a_name_or_an_existing_file_and_names_the_known_presets(tmp_path):
    assert preset_path("ilsrd_paper") == ROOT / "configs" / "ilsrd_paper.json"
    own = tmp_path / "mine.json"
    own.write_text("{}")
    assert preset_path(str(own)) == own and preset_path(own) == own
    with pytest.raises(ValueError, match=r"'ilsrd_gpu' is neither an existing file nor a preset "
                                         r"\(known: ilsrd_cpu, ilsrd_paper, vanilla_bc_cpu\)"):
        preset_path("ilsrd_gpu")


def test_ablation_finds_its_default_config_from_any_directory_and_refuses_unknown_ones(tmp_path, monkeypatch, capsys):
    dataset = tmp_path / "ds"
    (dataset / "meta").mkdir(parents=True)
    (dataset / "meta" / "info.json").write_text("{}")
    monkeypatch.chdir(tmp_path)
    for config, error in ((["--config-path", "configs/ilsrd_cpu.json"],
                           "--config-path: config 'configs/ilsrd_cpu.json' is neither an existing file nor a preset "
                           "(known: ilsrd_cpu, ilsrd_paper, vanilla_bc_cpu)"),
                          ([], "--steps must be >= 1, got 0")):  # the default preset was found: the next check fails
        with pytest.raises(SystemExit) as exit_:
            ablation.main(["--dataset-root", str(dataset), "--steps", "0", *config])
        assert exit_.value.code == 2 and error in capsys.readouterr().err
