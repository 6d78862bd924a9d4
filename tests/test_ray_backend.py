"""--backend ray (lerobot_ilsrd.parallel): the same datasets and benchmark rows as the local backend
for the same seeds, a killed Ray worker or a Ctrl-C losing only the work in flight, clear errors
for bad flags and for a missing Ray. One local Ray with 2 CPUs serves the module."""

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import ray

from conftest import running
from lerobot_ilsrd import parallel
from lerobot_ilsrd.benchmark import ablation, sweep
from lerobot_ilsrd.benchmark import run as bench
from lerobot_ilsrd.benchmark.protocols import make_protocol
from lerobot_ilsrd.dataset_tools import record as rec
from lerobot_ilsrd.workflows import dagger

REPO = "local/test_ray"
SETTINGS = rec.RecordingSettings(expert="pd", episode_steps=30)
VALIDATION_SEED = 100_000


@pytest.fixture(scope="module")
def local_ray():
    # address="local": a Ray of its own, even while another test's `ray start --head` runs beside it
    ray.init(address="local", num_cpus=2, include_dashboard=False, configure_logging=False)
    yield
    ray.shutdown()


def files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_ray_records_the_same_dataset_as_the_local_backend(local_ray, tmp_path):
    """Frames, LeRobot's metadata and stats, our episode metadata: the same files, byte for byte."""
    local, remote = tmp_path / "local", tmp_path / "ray"
    rec.record(REPO, local, num_episodes=2, seed=3, settings=SETTINGS, part_frames=1)
    rec.main(["--expert", "pd", "--episode-steps", "30", "--repo-id", REPO, "--root", str(remote), "--num-episodes",
              "2", "--seed", "3", "--part-frames", "1", "--workers", "2", "--backend", "ray"])
    a, b = files(local), files(remote)
    assert {"meta/stats.json", "meta/info.json", rec.EPISODES_FILE} <= set(a) and any(k.startswith("data/") for k in a)
    assert a == b
    assert [m["seed"] for m in rec.recorded_episodes(remote)] == [3, 4]


def test_ctrl_c_with_ray_merges_the_finished_parts_and_a_resume_records_the_rest(local_ray, tmp_path, monkeypatch):
    """Ctrl-C while the last of 3 parts arrives: the 2 before it are merged, the resume records the third."""
    root = tmp_path / "ds"
    real, stored = rec.store_part, []

    def interrupted(files, part_dir):
        if len(stored) == 2:
            raise KeyboardInterrupt
        stored.append(part_dir.name)
        real(files, part_dir)

    monkeypatch.setattr(rec, "store_part", interrupted)
    with pytest.raises(KeyboardInterrupt):
        rec.record(REPO, root, 3, 0, SETTINGS, workers=2, part_frames=1, backend="ray")
    assert sorted(m["key"] for m in rec.recorded_episodes(root)) == sorted(stored)
    monkeypatch.setattr(rec, "store_part", real)
    assert rec.record(REPO, root, 3, 0, SETTINGS, workers=2, resume=True, part_frames=1, backend="ray") == 3
    assert sorted(m["seed"] for m in rec.recorded_episodes(root)) == [0, 1, 2]


def test_ray_benchmark_rows_equal_the_local_backend(local_ray, tmp_path):
    common = ["--controllers", "pid", "--protocols", "heldout", "--episodes", "2", "--seed", str(VALIDATION_SEED),
              "--episode-steps", "40"]
    bench.main([*common, "--output-dir", str(tmp_path / "local")])
    bench.main([*common, "--workers", "2", "--backend", "ray", "--output-dir", str(tmp_path / "ray")])
    one, two = (json.loads((tmp_path / d / "results.json").read_text())["episodes"] for d in ("local", "ray"))
    assert [r["key"] for r in one] == [r["key"] for r in two] and len(one) == 2
    for a, b in zip(one, two):
        assert a["metrics"] == b["metrics"] and a["status"] == b["status"]
        np.testing.assert_array_equal(np.load(tmp_path / "local" / a["trajectory"])["states"],
                                      np.load(tmp_path / "ray" / b["trajectory"])["states"])


def kill_first_worker_running(task: str, ready) -> threading.Thread:
    """A thread that, once `ready()`, kills -9 the first Ray worker whose title says it runs `task`."""
    def target():
        while not ready():
            time.sleep(0.005)
        while not (pids := running(task)):
            time.sleep(0.005)
        os.kill(pids[0], signal.SIGKILL)

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    return thread


def test_ctrl_c_with_ray_kills_the_episodes_in_flight_and_a_rerun_computes_only_the_rest(local_ray, tmp_path,
                                                                                        monkeypatch):
    protocol = make_protocol("heldout", episodes=3, seed=VALIDATION_SEED)
    out = tmp_path / "bench"
    real = bench.save_episode
    in_flight = []

    def interrupted(*args):
        if (out / bench.EPISODES_FILE).is_file():
            in_flight.extend(running("_episodes_in_worker"))
            raise KeyboardInterrupt
        return real(*args)

    def alive() -> list[int]:
        return [pid for pid in in_flight if Path(f"/proc/{pid}").exists()]

    monkeypatch.setattr(bench, "save_episode", interrupted)
    out.mkdir()
    with pytest.raises(KeyboardInterrupt):  # at the second episode, the third (~1.5 s) in flight
        bench.evaluate("pid", None, protocol, out, 2500, 1, {}, workers=2, backend="ray")
    assert in_flight
    # A worker whose episode ends normally lives on for the next task: only the cancel kills it.
    deadline = time.monotonic() + 10.0
    while alive() and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not alive(), f"the workers running the episodes in flight, {in_flight}, were not killed"
    monkeypatch.setattr(bench, "save_episode", real)
    assert len(bench.load_done(out)) == 1
    rows = bench.evaluate("pid", None, protocol, out, 2500, 1, bench.load_done(out), workers=2, backend="ray")
    keys = [json.loads(line)["key"] for line in (out / bench.EPISODES_FILE).read_text().splitlines()]
    assert len(keys) == len(set(keys)) == 3 and {r["key"] for r in rows} == set(keys)


def test_a_killed_ray_worker_loses_only_the_episodes_in_flight(local_ray, tmp_path):
    protocol = make_protocol("heldout", episodes=6, seed=VALIDATION_SEED)
    out = tmp_path / "bench"
    out.mkdir()
    log = out / bench.EPISODES_FILE
    killer = kill_first_worker_running("_episodes_in_worker", lambda: log.is_file() and log.read_text().count("\n") >= 1)
    with pytest.raises(parallel.WorkerLost):
        bench.evaluate("pid", None, protocol, out, 600, 1, {}, workers=2, backend="ray")
    killer.join(timeout=5)
    kept = bench.load_done(out)
    assert 1 <= len(kept) < 6
    rows = bench.evaluate("pid", None, protocol, out, 600, 1, bench.load_done(out), workers=2, backend="ray")
    keys = [json.loads(line)["key"] for line in log.read_text().splitlines()]
    assert len(keys) == len(set(keys)) == 6 and {r["key"] for r in rows} == set(keys)
    local = bench.evaluate("pid", None, protocol, tmp_path / "local", 600, 1, {}, workers=1)
    assert [r["metrics"] for r in rows] == [r["metrics"] for r in local]


def test_the_local_backend_never_imports_ray():
    code = ("import sys\nfrom lerobot_ilsrd import parallel\nfrom lerobot_ilsrd.benchmark import run\n"
            "run.parse_args(['--workers', '2'])\n"
            "assert sorted(parallel.run_tasks(abs, [(-1,), (-2,)], 2)) == [(0, 1), (1, 2)]\n"
            "assert 'ray' not in sys.modules\n")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_dagger_labels_through_the_chosen_backend(monkeypatch, tmp_path):
    calls = []

    def run_jobs(*args):
        calls.append(args)
        raise KeyboardInterrupt  # enough: the round stops before fine-tuning

    monkeypatch.setattr(dagger, "visited_states", lambda *args: [dagger.Visit(500_000, 0, np.zeros(13), None)])
    monkeypatch.setattr(dagger, "lead_in_steps", lambda checkpoint: 0)
    monkeypatch.setattr(rec, "run_jobs", run_jobs)
    args = argparse.Namespace(seed=500_000, rollouts=1, rollout_steps=40, label_every=20, segment_steps=10,
                              near_port=None, near_chief=None, repo_id=REPO, dataset_root=tmp_path, workers=2,
                              backend="ray", ray_address="auto")
    with pytest.raises(KeyboardInterrupt):
        dagger.train_round(1, tmp_path / "policy", "0" * 64, SETTINGS, args)
    assert calls[0][4:] == (2, 1, "ray", "auto")  # workers, group, backend, address


CLIS = {"ilsrd-record": rec.parse_args, "ilsrd-benchmark": bench.parse_args, "ilsrd-sweep": sweep.parse_args,
        "ilsrd-ablation": lambda argv: ablation.parse_args(["--dataset-root", "nowhere", *argv]),
        "ilsrd-dagger": lambda argv: dagger.main(["--dataset-root", "nowhere", "--policy-path", "nothing", *argv])}


@pytest.mark.parametrize("cli", CLIS)
@pytest.mark.parametrize("argv, match", [
    (["--backend", "dask"], "argument --backend: invalid choice: 'dask'"),
    (["--ray-address", "auto"], "--ray-address auto needs --backend ray, got --backend local"),
])
def test_bad_backend_flags_are_clear_errors(cli, argv, match, capsys):
    with pytest.raises(SystemExit):
        CLIS[cli](argv)
    assert match in capsys.readouterr().err


@pytest.mark.parametrize("cli", CLIS)
def test_backend_ray_without_ray_names_the_extra(cli, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now fails as if it were not installed
    with pytest.raises(SystemExit):
        CLIS[cli](["--backend", "ray"])
    err = capsys.readouterr().err
    assert 'error: --backend ray needs Ray, an optional extra: pip install -e ".[ray]"' in err
    assert "Traceback" not in err
