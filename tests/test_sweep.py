"""ilsrd-sweep on a tiny run: tables, figures, the disturbance actually applied, resume, errors."""

import json
import subprocess

import numpy as np
import pytest

import lerobot_ilsrd  # noqa: F401
from lerobot_ilsrd.benchmark import sweep

from conftest import BIN


def test_tiny_sweep_writes_tables_and_figures_shares_the_nominal_level_and_resumes(checkpoint, tmp_path):
    out = tmp_path / "sweep"
    argv = ["--controllers", "pd,ilsrd", "--checkpoint", f"ilsrd={checkpoint}", "--sweeps", "noise,mass,misalignment",
            "--levels", "noise=0,3", "--levels", "mass=0.7,1", "--levels", "misalignment=0,20",
            "--episodes", "2", "--episode-steps", "40", "--output-dir", str(out)]
    sweep.main(argv)
    text = (out / "sweep.md").read_text()
    for name in ("noise", "mass", "misalignment"):
        assert f"## `{name}`" in text and (out / f"fig_{name}.png").stat().st_size > 10_000
    assert "| 0 (nominal) | PD |" in text and "| 0.7 | IL-SRD |" in text and "| collisions |" in text
    rows = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    # 3 sweeps × 2 levels, one of them nominal and shared: 4 distinct envs × 2 controllers × 2 episodes
    assert len(rows) == 16 and len({r["key"] for r in rows}) == 16
    kwargs = {json.dumps(r["env_kwargs"], sort_keys=True) for r in rows}
    assert kwargs == {"{}", json.dumps({"mass_factor": 0.7, "inertia_factor": 0.7}, sort_keys=True),
                      json.dumps({"thrust_misalignment_deg": 20.0}),
                      json.dumps({"obs_noise_std": [3 * s for s in sweep.SENSOR_NOISE_STD]})}
    # The same seeds at every level: the trajectories start alike, and noise shows in the observations.
    by = {(r["controller"], json.dumps(r["env_kwargs"], sort_keys=True), r["seed"]): r for r in rows}
    clean = np.load(out / by[("pd", "{}", 300000)]["trajectory"])
    noisy_key = json.dumps({"obs_noise_std": [3 * s for s in sweep.SENSOR_NOISE_STD]})
    noisy = np.load(out / by[("pd", noisy_key, 300000)]["trajectory"])
    assert np.array_equal(clean["states"][0], noisy["states"][0])
    assert np.allclose(clean["observations"], clean["states"][:len(clean["observations"])], atol=1e-5)
    assert 0.01 < np.std(noisy["observations"][:, 0] - noisy["states"][:len(noisy["observations"]), 0]) < 0.06
    summary = json.loads((out / "sweep.json").read_text())["summaries"]
    assert set(summary["mass"]["PD"]) == {"0.7", "1"} and summary["mass"]["PD"]["1"]["episodes"] == 2
    sweep.main(argv)  # resumed: nothing is run again
    assert (out / "episodes.jsonl").read_text().count("\n") == 16


@pytest.mark.parametrize("args, message", [
    (["--sweeps", "wind"], "unknown sweep 'wind'"),
    (["--levels", "mass=1,x"], "--levels mass: levels must be numbers"),
    (["--levels", "gain=1"], "--levels must be SWEEP=v1,v2"),
    (["--levels", "thrust_gain=1,-1"], "--levels thrust_gain: thrust_gain"),
    (["--levels", "mass=1,1"], "repeated level"),
    (["--controllers", "ilsrd"], "needs --checkpoint ilsrd=PATH"),
    (["--seed", "5"], "leaves the test seed range"),
    (["--episodes", "0"], "--episodes must be >= 1"),
])
def test_bad_arguments_are_named(args, message, tmp_path):
    proc = subprocess.run([BIN / "ilsrd-sweep", *args, "--output-dir", str(tmp_path)], capture_output=True, text=True)
    assert proc.returncode == 2 and message in proc.stderr, proc.stderr


def test_wide_levels_and_the_oracle_mpc_flies_each_levels_true_plant(tmp_path):
    args = sweep.parse_args(["--controllers", "mpc_privileged", "--wide", "--levels", "noise=0,30"])
    assert args.sweep_defs["mass"].levels == sweep.WIDE_LEVELS["mass"] and args.sweep_defs["noise"].levels == (0, 30)
    assert min(args.sweep_defs["thrust_gain"].levels) == 0.4 and max(args.sweep_defs["misalignment"].levels) == 60
    out = tmp_path / "sweep"
    sweep.main(["--controllers", "mpc,mpc_privileged", "--sweeps", "mass", "--levels", "mass=1,2", "--episodes", "1",
                "--episode-steps", "20", "--output-dir", str(out)])
    summary = json.loads((out / "sweep.json").read_text())["summaries"]["mass"]
    assert set(summary) == {"MPC", "MPC (true plant)"}
    rows = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert len(rows) == 4  # two controllers × two levels × one episode
