"""A real multi-node Ray cluster on this machine: `parallel.local_cluster` starts 2 node processes
(each its own raylet, object store and workers; 1 CPU each). Studies fan out over both nodes with
no shared filesystem (datasets and checkpoints travel through the object store), give the local
backend's results byte for byte, and survive losing a node; `--ray-address` reaches a
`ray start` head, and a bad address fails fast. The tests that need no cluster come first: they
want no Ray connected in this process."""

import json
import os
from collections import Counter
import socket
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import ray

from conftest import BIN, ENV, TINY_ABLATION, pids_where, running
from lerobot_ilsrd import parallel
from lerobot_ilsrd.benchmark import ablation, sweep
from lerobot_ilsrd.benchmark import run as bench
from lerobot_ilsrd.benchmark.protocols import make_protocol

VALIDATION_SEED = 100_000
NO_AUTH = {**ENV, "RAY_AUTH_MODE": "disabled"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def placements(err: str, task: str) -> Counter:
    """Tasks per node id, summed over the `[ray] <task>: ... tasks on ... node(s): <id> <n>, ...` lines."""
    per_node = Counter()
    for line in err.splitlines():
        if f"[ray] {task}: " in line:
            for item in line.split("node(s): ")[1].split(", "):
                node, n = item.split()
                per_node[node] += int(n)
    return per_node


def rows_by_key(out: Path) -> dict[str, dict]:
    return {r["key"]: r for r in map(json.loads, (out / bench.EPISODES_FILE).read_text().splitlines())}


def assert_same_episodes(a: Path, b: Path, same_keys: bool = True) -> None:
    """The same episodes (keys too, unless the checkpoints' config.json name other parents: a
    fine-tune's `pretrained_path`), metrics, statuses and trajectories, array for array."""
    def episodes(out: Path) -> list[dict]:
        return sorted(rows_by_key(out).values(), key=lambda r: (r["protocol"], json.dumps(r["env_kwargs"]),
                                                               r["controller"], r["seed"]))

    one, two = episodes(a), episodes(b)
    assert len(one) == len(two) and one
    for x, y in zip(one, two):
        assert (x["key"] == y["key"]) if same_keys else (x["seed"] == y["seed"] and x["controller"] == y["controller"])
        assert x["metrics"] == y["metrics"] and x["status"] == y["status"]
        p, q = np.load(a / x["trajectory"]), np.load(b / y["trajectory"])
        for name in ("states", "observations", "actions"):
            np.testing.assert_array_equal(p[name], q[name])


def test_a_bad_address_fails_within_seconds_with_one_line(tmp_path):
    assert not ray.is_initialized()
    start = time.monotonic()
    with pytest.raises(SystemExit) as e:
        bench.main(["--controllers", "pid", "--protocols", "heldout", "--episodes", "1", "--seed", str(VALIDATION_SEED),
                    "--backend", "ray", "--ray-address", f"127.0.0.1:{free_port()}", "--output-dir", str(tmp_path)])
    assert time.monotonic() - start < 30  # ray.init alone retries for minutes
    assert str(e.value.code).startswith("ilsrd-benchmark: error: cannot start or reach --ray-address 127.0.0.1:")
    assert "nothing answers" in e.value.code and "ray start --head" in e.value.code and "\n" not in e.value.code
    assert not ray.is_initialized()


@pytest.mark.parametrize("device, gpus", [("cpu", 0), ("cuda", 1)])
def test_each_training_run_asks_ray_for_its_cpus_and_a_gpu_with_cuda(tiny_dataset, tmp_path, monkeypatch, device, gpus):
    asked = []

    def run_tasks(fn, tasks, workers, backend, address, **resources):
        asked.append((fn.__name__, len(tasks), workers, backend, address, resources))
        raise KeyboardInterrupt  # enough: what was asked for is known

    monkeypatch.setattr(parallel, "connect_ray", lambda *args: None)
    monkeypatch.setattr(parallel, "ship", lambda path, digest: parallel.Shipped(path.name, digest, None))
    monkeypatch.setattr(parallel, "run_tasks", run_tasks)
    with pytest.raises(KeyboardInterrupt):
        ablation.main(["--dataset-root", str(tiny_dataset), "--variants", "IL-SRD (ours),Zero Initial Target",
                       "--seeds", "7,8", "--device", device, "--cpus-per-run", "3", "--backend", "ray",
                       "--ray-address", "head:6379", "--output-dir", str(tmp_path)])
    assert asked == [("_train_in_worker", 4, 4, "ray", "head:6379",
                      {"num_cpus": 3, "num_gpus": gpus, "retries": ablation.RUN_RETRIES})]


def test_cpus_per_run_below_one_is_refused(tiny_dataset, capsys):
    with pytest.raises(SystemExit):
        ablation.parse_args(["--dataset-root", str(tiny_dataset), "--cpus-per-run", "0"])
    assert "--cpus-per-run must be >= 1, got 0" in capsys.readouterr().err


def ray_processes(temp_dir: Path) -> list[int]:
    """Pids of the processes whose command line names `temp_dir` (a `ray start --temp-dir`'s)."""
    return pids_where(lambda cmdline: str(temp_dir).encode() in cmdline)


def test_ray_address_reaches_a_ray_start_head(tmp_path):
    """`ray start --head` (its own temp dir), then a CLI on `--ray-address HOST:PORT`: it connects,
    runs its episodes there and writes its outputs here."""
    temp_dir = Path(f"/tmp/ilsrd-ray-{os.getpid()}")  # short: Ray's socket paths must fit 107 bytes
    port = free_port()
    subprocess.run([BIN / "ray", "start", "--head", f"--port={port}", "--num-cpus=1", f"--temp-dir={temp_dir}",
                    "--include-dashboard=false", "--disable-usage-stats"], env=NO_AUTH, check=True,
                   capture_output=True, timeout=120)
    try:
        out = tmp_path / "bench"
        done = subprocess.run([BIN / "ilsrd-benchmark", "--controllers", "pid", "--protocols", "heldout", "--episodes",
                               "2", "--seed", str(VALIDATION_SEED), "--episode-steps", "20", "--workers", "2",
                               "--backend", "ray", "--ray-address", f"127.0.0.1:{port}", "--output-dir", out],
                              env=NO_AUTH, capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr
        assert f"[ray] 127.0.0.1:{port}: 1 node(s), 1 CPUs, 0 GPUs" in done.stderr
        assert "[ray] _episodes_in_worker: 2 tasks on 1 node(s)" in done.stderr
        assert len(rows_by_key(out)) == 2
    finally:
        for pid in ray_processes(temp_dir):
            try:
                os.kill(pid, 9)
            except ProcessLookupError:
                pass
        subprocess.run(["rm", "-rf", str(temp_dir)], check=False)


@pytest.fixture(scope="module")
def cluster():
    with parallel.local_cluster(nodes=2, cpus=1) as c:
        yield c


def test_sweep_on_two_nodes_gives_the_local_episodes(cluster, checkpoint, tmp_path, capfd):
    """PID and IL-SRD over a two-level sweep: the episodes (the checkpoint shipped, not read from
    its path) run on both nodes and equal the local backend's, array for array."""
    common = ["--controllers", "pid,ilsrd", "--checkpoint", f"ilsrd={checkpoint}", "--sweeps", "mass", "--levels",
              "mass=1,1.3", "--episodes", "2", "--seed", str(VALIDATION_SEED), "--episode-steps", "30",
              "--batch-size", "1"]
    sweep.main([*common, "--output-dir", str(tmp_path / "local")])
    capfd.readouterr()
    sweep.main([*common, "--workers", "2", "--backend", "ray", "--ray-address", cluster.address,
                "--output-dir", str(tmp_path / "ray")])
    per_node = placements(capfd.readouterr().err, "_episodes_in_worker")
    assert len(per_node) == 2 and sum(per_node.values()) == 8, per_node  # 2 controllers × 2 levels × 2 episodes
    assert_same_episodes(tmp_path / "local", tmp_path / "ray")


def test_a_shipped_folder_or_file_is_unpacked_in_the_worker_not_read_at_its_path(cluster, tmp_path):
    folder, file = tmp_path / "ckpt", tmp_path / "actor.zip"
    (folder / "sub").mkdir(parents=True)
    (folder / "sub" / "w.bin").write_bytes(b"weights")
    file.write_bytes(b"actor")
    """Each worker reads its own unpacked copy, not the path; every node's copies are gone when
    the run ends (the cluster's nodes share this machine's temp dir), though Ray kills its workers
    before their atexit hooks run."""
    tasks = [(parallel.ship(folder, "digest-of-folder"),), (parallel.ship(file, "digest-of-file"),)]
    copies = {}
    for i, copy in parallel.run_tasks(parallel.local_copy, tasks, 2, "ray"):  # read while the run lasts
        copies[i] = copy
        assert copy.read_bytes() == b"actor" if i else (copy / "sub" / "w.bin").read_bytes() == b"weights"
    assert copies[0] != folder and copies[0].name == "ckpt" and copies[1] != file and copies[1].name == "actor.zip"
    assert parallel.ship(folder, "digest-of-folder") is tasks[0][0]  # put once per digest
    assert not copies[0].exists() and not copies[1].exists()
    assert not [p for p in Path(tempfile.gettempdir()).iterdir() if p.name.startswith(("ilsrd-digest-of-f"))]


ABLATION = [*TINY_ABLATION, "--variants", "IL-SRD (ours)"]


def test_ablation_trains_on_both_nodes_and_gets_the_local_weights(cluster, tiny_dataset, tiny_ablation, tmp_path,
                                                                  capfd):
    """Two training runs (lerobot-train and a DAgger round each) as two Ray tasks, one per node,
    the dataset shipped: each run's folder comes back whole, seed 7's weights and episodes are
    the local backend's byte for byte (its run in the shared `tiny_ablation`, the same settings),
    and a rerun resumes from what came back."""
    from lerobot_ilsrd.dataset_tools.provenance import dataset_digest

    local, remote = tiny_ablation.out, tmp_path / "ray"
    argv = ["--dataset-root", str(tiny_dataset), *ABLATION, "--seeds", "7,8", "--backend", "ray", "--ray-address",
            cluster.address, "--output-dir", str(remote)]
    ablation.main(argv)
    captured = capfd.readouterr()
    assert "[ray] _train_in_worker: 2 tasks on 2 node(s)" in captured.err, captured.err
    final = Path("dagger/round_01/checkpoints/last/pretrained_model/model.safetensors")
    run = "il_srd__ours/seed_7"
    assert (local / run / final).read_bytes() == (remote / run / final).read_bytes()
    assert_same_episodes(local / run, remote / run, same_keys=False)
    for seed in (7, 8):
        back = remote / f"il_srd__ours/seed_{seed}"
        assert "End of training" in (back / "train.log").read_text()  # the logs came back with the run
        assert dataset_digest(back / "dataset") != dataset_digest(tiny_dataset)  # DAgger grew its copy
        assert not list(back.parent.glob("*.incoming"))
    summary = json.loads((remote / "ablation.json").read_text())["summaries"]["IL-SRD (ours)"]
    assert summary["episodes"] == {"7": 2, "8": 2}
    trained = {s: (remote / f"il_srd__ours/seed_{s}/train/checkpoints/last/pretrained_model/model.safetensors")
               .stat().st_mtime_ns for s in (7, 8)}
    ablation.main(argv)  # resumed: each run's task finds its training and DAgger done
    for seed in (7, 8):
        back = remote / f"il_srd__ours/seed_{seed}"
        assert "round 1: done before" in (back / "dagger.log").read_text()
        assert (back / "train/checkpoints/last/pretrained_model/model.safetensors").stat().st_mtime_ns == trained[seed]
    assert {p: p.read_text().count("\n") for p in remote.rglob("episodes.jsonl")} == {
        remote / f"il_srd__ours/seed_{s}/episodes.jsonl": 2 for s in (7, 8)}


def test_a_stage_failing_on_a_node_names_its_log_here(cluster, tiny_dataset, tmp_path):
    """lerobot-train refusing its config inside a Ray task: the command ends with the stage's
    error naming the log under this --output-dir, and the log came back with the failure."""
    from lerobot_ilsrd.presets import preset_path

    config = json.loads(preset_path("ilsrd_cpu").read_text())
    config["policy"]["chunk_size"] = 0
    (tmp_path / "bad.json").write_text(json.dumps(config))
    out = tmp_path / "abl"
    with pytest.raises(SystemExit) as e:
        ablation.main(["--dataset-root", str(tiny_dataset), *ABLATION, "--config-path", str(tmp_path / "bad.json"),
                       "--seeds", "7", "--backend", "ray", "--ray-address", cluster.address, "--output-dir", str(out)])
    log = out / "il_srd__ours" / "seed_7" / "train.log"
    assert str(e.value.code).startswith("ilsrd-ablation: error: training IL-SRD (ours), seed 7 failed (its output: "
                                        f"{log}); rerun the same command to resume"), e.value.code
    assert "chunk_size" in log.read_text()


def test_a_lost_node_ends_the_benchmark_clearly_and_a_rerun_completes_once(cluster, tmp_path):
    """The worker node removed while an episode runs on it, once the first episode is saved: a
    WorkerLost naming it, the finished episodes kept; the rerun on the node left computes only
    the rest, each episode once, equal to the local backend's."""
    EPISODES = 12
    protocol = make_protocol("heldout", episodes=EPISODES, seed=VALIDATION_SEED)
    out = tmp_path / "bench"
    out.mkdir()
    log = out / bench.EPISODES_FILE
    [node] = cluster.worker_nodes()
    raylet = node.all_processes["raylet"][0].process.pid  # that node's workers are its raylet's children

    def parent(pid: int) -> int | None:
        try:
            return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
        except OSError:  # ended meanwhile
            return None

    def running_there() -> list[int]:
        return [pid for pid in running("_episodes_in_worker") if parent(pid) == raylet]

    def remove_after_first_episode():
        while not (log.is_file() and log.read_text().count("\n") >= 1 and running_there()):
            time.sleep(0.005)
        cluster.remove_node(node)

    remover = threading.Thread(target=remove_after_first_episode, daemon=True)
    remover.start()
    with pytest.raises(parallel.WorkerLost, match="a Ray worker died"):
        bench.evaluate("pid", None, protocol, out, 2500, 1, {}, workers=2, backend="ray")
    remover.join(timeout=60)
    assert 1 <= len(bench.load_done(out)) < EPISODES
    rows = bench.evaluate("pid", None, protocol, out, 2500, 1, bench.load_done(out), workers=2, backend="ray")
    keys = [json.loads(line)["key"] for line in log.read_text().splitlines()]
    assert len(keys) == len(set(keys)) == EPISODES and {r["key"] for r in rows} == set(keys)
    here = bench.evaluate("pid", None, protocol, tmp_path / "local", 2500, 1, {}, workers=1)
    assert [r["metrics"] for r in rows] == [r["metrics"] for r in here]


def test_a_task_with_retries_lost_with_its_node_runs_again_on_the_other(cluster, capfd):
    """Two 3-s tasks, one per node, the worker node removed under its task: with retries (as the
    ablation's training runs have) both results still come, the lost one from the head node."""
    node = cluster.add_node()  # the previous test removed the worker node
    cluster.cluster.wait_for_nodes()

    def remove_once_both_run():
        while len(running("sleep")) < 2:
            time.sleep(0.01)
        cluster.remove_node(node)

    threading.Thread(target=remove_once_both_run, daemon=True).start()
    results = dict(parallel.run_tasks(time.sleep, [(3,), (3,)], 2, "ray", retries=1))
    assert results == {0: None, 1: None}
    assert "[ray] sleep: 2 tasks on 1 node(s)" in capfd.readouterr().err


def test_a_stage_dies_with_the_process_that_started_it(tmp_path):
    """A stage started through `dying_with_parent` by a process then killed -9 (as a cancelled
    Ray task's worker is) is killed too, instead of training on, orphaned."""
    import sys

    from lerobot_ilsrd.lerobot_cli import dying_with_parent

    marker = tmp_path / "stage.pid"
    code = ("import subprocess, sys, time\n"
            f"p = subprocess.Popen({dying_with_parent(['/bin/sh', '-c', f'echo $$ > {marker}; exec sleep 60'])!r})\n"
            "time.sleep(60)\n")
    parent = subprocess.Popen([sys.executable, "-c", code])
    deadline = time.monotonic() + 30
    while not (marker.is_file() and marker.read_text().strip()) and time.monotonic() < deadline:
        time.sleep(0.05)
    stage = int(marker.read_text())
    assert Path(f"/proc/{stage}").exists()
    parent.kill()
    parent.wait()
    deadline = time.monotonic() + 10
    while Path(f"/proc/{stage}").exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not Path(f"/proc/{stage}").exists() or "Z" in Path(f"/proc/{stage}/stat").read_text().split()[2]
