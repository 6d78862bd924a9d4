"""sweep_pooled on two tiny ilsrd-sweep runs: pooled counts against each run's own summary, the paired
column against ilsrd-paired's, the figures, and refusals naming what is wrong."""

import json
import subprocess
import sys

import pytest

import lerobot_ilsrd  # noqa: F401
from lerobot_ilsrd.benchmark import paired, sweep, sweep_pooled

LEVELS = ["--sweeps", "mass,noise", "--levels", "mass=1,2", "--levels", "noise=3", "--episodes", "2",
          "--episode-steps", "30"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("pooled")
    sweep.main(["--controllers", "pd,pid", *LEVELS, "--output-dir", str(root / "a")])
    sweep.main(["--controllers", "pd", *LEVELS, "--output-dir", str(root / "b")])
    return root


def test_rows_pool_their_runs_and_pair_like_ilsrd_paired(runs, tmp_path):
    a, b = runs / "a", runs / "b"
    out = tmp_path / "out"
    sweep_pooled.main(["--row", f"PID={a}:pid,{a}:pid", "--row", f"PD={a}:pd,{b}", "--compare", "PD=PID",
                       "--output-dir", str(out)])
    result = json.loads((out / "pooled.json").read_text())["summaries"]
    own = {f: json.loads((f / "sweep.json").read_text())["summaries"] for f in (a, b)}
    assert set(result["noise"]["PD"]) == {"0", "3"}  # the nominal env joins the sweep that did not fly it
    for name, levels in (("mass", ("1", "2")), ("noise", ("3",))):
        assert (out / f"fig_{name}.png").stat().st_size > 10_000
        for level in levels:
            pd = result[name]["PD"][level]
            runs_pd = (own[a][name]["PD"][level], own[b][name]["PD"][level])
            assert pd["episodes"] == 4 and pd["docked_per_run"] == [r["docked"] for r in runs_pd]
            assert pd["collisions"] == sum(r["collisions"] for r in runs_pd)
            assert result[name]["PID"][level]["docked"] == 2 * own[a][name]["PID"][level]["docked"]
    # The paired cells: ilsrd-paired on the same folder pairs, its groups keyed by env settings.
    reference = paired.compare([a, a], [a, b], ("pid", "pd"))
    heavy = json.dumps({"mass_factor": 2.0, "inertia_factor": 2.0}, sort_keys=True)
    cell = result["mass"]["PD"]["2"]["paired"]
    assert cell["against"] == "PID" and cell["pairs"] == 4
    assert {k: cell[k] for k in ("better", "worse", "p")} == {k: reference["test", heavy][k] for k in ("better", "worse", "p")}
    text = (out / "pooled.md").read_text()
    assert "| 2 | PD |" in text and "vs PID:" in text and "| 1 (nominal) | PID |" in text


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "lerobot_ilsrd.benchmark.sweep_pooled", *args],
                          capture_output=True, text=True)


def test_bad_rows_are_refused_naming_them(runs, tmp_path):
    a = runs / "a"
    other = tmp_path / "other"
    sweep.main(["--controllers", "pd", *LEVELS[:-4], "--episodes", "1", "--episode-steps", "30",
                "--output-dir", str(other)])
    cases = [
        (["--row", "PD"], "--row must be NAME=FOLDER"),
        (["--row", f"PD={tmp_path}"], "holds no sweep.json"),
        (["--row", f"PD={a}:pd,{other}"], "episodes 1 differs from"),
        (["--row", f"PD={a}:pd", "--compare", "PD=MPC"], "--compare must be B=A"),
        (["--row", f"PD={a}:pd", "--row", f"PID={a}:pid,{a}:pid", "--compare", "PD=PID"], "PD has 1 runs, PID 2"),
        (["--row", f"X={a}:mpc"], "0 of the 2 episodes of mpc at mass = 1"),
        (["--row", f"X={a}"], "several controllers"),
    ]
    for args, message in cases:
        proc = _cli(*args, "--output-dir", str(tmp_path / "out"))
        assert proc.returncode == 2 and message in proc.stderr, (args, proc.stderr)


def test_a_run_flown_in_two_folders_pools_as_one(runs, tmp_path):
    """One run's sweeps at different levels (FOLDER+FOLDER) read as the folder that flew them all."""
    first, rest = tmp_path / "first", tmp_path / "rest"
    sweep.main(["--controllers", "pd", "--sweeps", "mass", "--levels", "mass=1", *LEVELS[4:],
                "--output-dir", str(first)])
    sweep.main(["--controllers", "pd", *LEVELS[:2], "--levels", "mass=2", *LEVELS[4:], "--output-dir", str(rest)])
    sweep_pooled.main(["--row", f"whole={runs / 'b'}", "--row", f"split={first}+{rest}", "--compare", "split=whole",
                       "--output-dir", str(tmp_path / "out")])
    result = json.loads((tmp_path / "out" / "pooled.json").read_text())
    assert result["rows"]["split"] == [f"{first}+{rest}"]
    for name in ("mass", "noise"):
        whole, split = result["summaries"][name]["whole"], result["summaries"][name]["split"]
        assert set(split) == set(whole)  # the levels, the nominal one included
        for level in whole:
            assert {k: split[level][k] for k in whole[level]} == whole[level]
            assert {k: split[level]["paired"][k] for k in ("pairs", "better", "worse")} == {"pairs": 2, "better": 0,
                                                                                           "worse": 0}
    both = _cli("--row", f"X={first}+{runs / 'b'}", "--output-dir", str(tmp_path / "again"))
    assert both.returncode == 2 and f"is in both {first} and {runs / 'b'}" in both.stderr, both.stderr
    short = _cli("--row", f"X={runs / 'b'}", "--row", f"Y={rest}", "--output-dir", str(tmp_path / "again"))
    assert short.returncode == 2 and "sweeps" in short.stderr and "differs from" in short.stderr, short.stderr
