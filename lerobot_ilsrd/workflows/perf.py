"""`make bench`: performance figures, one `name: value unit` per line.

`python -m lerobot_ilsrd.workflows.perf [SECTION ...]` runs some sections only (default: all).
"""

from __future__ import annotations

import json
import resource
import subprocess
import sys
import time

from pathlib import Path

import gymnasium as gym
import numpy as np

import lerobot_ilsrd  # noqa: F401
from lerobot_ilsrd.envs import dynamics as dyn
from lerobot_ilsrd.envs.task import EPISODE_STEPS, GYM_ID


def _rate(fn, n: int) -> float:
    """Calls per second of fn() over n calls (best of 3 runs)."""
    best = np.inf
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, time.perf_counter() - t0)
    return n / best


def _env_steps_per_second(env: gym.Env, action: np.ndarray, n: int = 20_000) -> float:
    """Steps per second of a stepping loop that resets whenever an episode ends."""
    best = np.inf
    for _ in range(3):
        env.reset(seed=0)
        t0 = time.perf_counter()
        for _ in range(n):
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset()
        best = min(best, time.perf_counter() - t0)
    return n / best


def bench_env() -> dict[str, tuple[float, str]]:
    action = np.array([0.05, -0.05, 0.02, 1.0, -1.0, 0.5], dtype=np.float32)
    env = gym.make(GYM_ID)
    out = {
        "env_step_throughput": (_env_steps_per_second(env.unwrapped, action), "steps/s"),
        "env_step_throughput_registered_wrappers": (_env_steps_per_second(env, action), "steps/s"),
    }
    out[f"episode_{EPISODE_STEPS}_steps_time"] = (EPISODE_STEPS / out["env_step_throughput_registered_wrappers"][0], "s")
    plant = env.unwrapped._plant
    s, a = env.unwrapped.state, action.astype(float)
    out["physics_rk4_step_throughput"] = (_rate(lambda: plant.step(s, a), 20_000), "steps/s")
    S, A = np.tile(s, (4096, 1)), np.tile(a, (4096, 1))
    out["physics_rk4_batch4096_throughput"] = (_rate(lambda: plant.step_batch(S, A), 50) * 4096, "states/s")
    return out


def _policy_config(preset: str):
    from lerobot.configs import FeatureType, PolicyFeature

    from lerobot_ilsrd.policies.ilsrd.configuration_ilsrd import ILSRDConfig
    from lerobot_ilsrd.presets import preset_path

    preset_json = json.loads(preset_path(f"ilsrd_{preset}").read_text())
    fields = {k: v for k, v in preset_json["policy"].items() if k not in ("type", "push_to_hub")}
    fields["device"] = "cpu"
    return ILSRDConfig(input_features={"observation.state": PolicyFeature(FeatureType.STATE, (13,))},
                       output_features={"action": PolicyFeature(FeatureType.ACTION, (6,))}, **fields)


def policy_train_worker(preset: str, batch: int, steps: int) -> dict:
    """Model update time of `steps` AdamW steps on synthetic batches (data loading excluded)."""
    import torch

    from lerobot_ilsrd.policies.ilsrd.modeling_ilsrd import ILSRDPolicy

    torch.set_num_threads(1)
    cfg = _policy_config(preset)
    policy = ILSRDPolicy(cfg)
    opt = torch.optim.AdamW(policy.parameters(), lr=cfg.optimizer_lr)
    n = cfg.chunk_size
    states = torch.randn(batch, n + 1, 13) if cfg.uses_future_states else torch.randn(batch, 13)
    data = {"observation.state": states, "action": torch.randn(batch, n, 6),
            "action_is_pad": torch.zeros(batch, n, dtype=torch.bool),
            "observation.state_is_pad": torch.zeros(batch, n + 1, dtype=torch.bool)}
    times = []
    for _ in range(steps + 1):
        t0 = time.perf_counter()
        policy.train()
        loss, _ = policy.forward(data)
        opt.zero_grad()
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - t0)
    step = float(np.median(times[1:]))
    peak_gib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    out = {"train_step_s": step, "samples_per_s": batch / step, "peak_rss_gib": peak_gib}
    if preset == "cpu":
        policy.reset()
        obs = {"observation.state": torch.randn(1, 13)}
        lat = []
        for _ in range(300):
            t0 = time.perf_counter()
            policy.select_action(obs)
            lat.append(time.perf_counter() - t0)
        out["select_action_median_ms"] = float(np.median(lat) * 1e3)
        out["select_action_p95_ms"] = float(np.percentile(lat, 95) * 1e3)
    return out


def bench_policy() -> dict[str, tuple[float, str]]:
    """CPU preset at its batch size and the paper's configuration at batch 32 (its batch 256
    is a GPU job), each in a fresh process so that peak memory is its own."""
    out = {}
    for preset, batch, steps in (("cpu", 64, 10), ("paper", 32, 3)):
        proc = subprocess.run([sys.executable, "-m", "lerobot_ilsrd.workflows.perf", "--worker", preset, str(batch), str(steps)],
                              capture_output=True, text=True, check=True)
        res = json.loads(proc.stdout.strip().splitlines()[-1])
        tag = f"ilsrd_{preset}_batch{batch}"
        out[f"{tag}_train_step"] = (res["train_step_s"], "s")
        out[f"{tag}_train_samples_per_s"] = (res["samples_per_s"], "samples/s")
        out[f"{tag}_train_peak_rss"] = (res["peak_rss_gib"], "GiB")
        for key in ("select_action_median_ms", "select_action_p95_ms"):
            if key in res:
                out[f"ilsrd_{preset}_{key.removesuffix('_ms')}"] = (res[key], "ms")
    return out


def bench_mpc(episodes: int = 20) -> dict[str, tuple[float, str]]:
    """MPC solve time per control step and the expert's own metrics over seeded episodes."""
    from lerobot_ilsrd.dataset_tools.mpc import MPCExpert
    from lerobot_ilsrd.envs import metrics
    from lerobot_ilsrd.envs.rollout import rollout

    env = gym.make(GYM_ID)
    expert = MPCExpert.from_env(env)
    task = metrics.DockingTask.from_env(env)
    times, results, failures = [], [], 0
    for seed in range(episodes):
        traj = rollout(env, expert, seed=10_000 + seed)
        times.extend(expert.solve_times)
        failures += expert.solver_failures
        results.append(metrics.episode_metrics(traj.states, traj.actions, task))
    s = metrics.summarize(results)
    out = {"mpc_solve_median": (np.median(times) * 1e3, "ms"), "mpc_solve_p95": (np.percentile(times, 95) * 1e3, "ms"),
           "mpc_solver_failures": (failures, "count"), "mpc_success_rate": (s["success_rate"] * 100, "%")}
    for key, name, unit in (("cs", "cs", "steps"), ("sec", "sec", "J/step"), ("ttp", "attp", "m+m/s"),
                            ("trp", "atrp", "rad^2+rad/s"), ("esr", "esr", "reward/step"),
                            ("time_to_dock_s", "time_to_dock", "s")):
        out[f"mpc_{name}_mean"] = (s[key]["mean"], unit)
    return out


def _record(tmp: Path, name: str, episodes: int, workers: int, expert: str) -> tuple[float, float]:
    """Wall time (s) and peak RSS (GiB) of one `ilsrd-record` run in a fresh process."""
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "lerobot_ilsrd.dataset_tools.record", "--root", str(tmp / name),
                           "--num-episodes", str(episodes), "--workers", str(workers), "--expert", expert],
                          capture_output=True, text=True)
    if proc.returncode:
        raise RuntimeError(proc.stderr[-2000:])
    return time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 2**20


def bench_record() -> dict[str, tuple[float, str]]:
    """Recorder throughput with 1 and 2 workers (MPC, 2,500-step episodes, process start-up
    included) and its peak memory at 10 and 50 episodes (PD expert, one process)."""
    import tempfile

    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        # Memory first: RUSAGE_CHILDREN keeps the largest child's peak so far.
        for episodes in (10, 50):
            _, peak = _record(tmp, f"pd{episodes}", episodes, 1, "pd")
            out[f"record_peak_rss_{episodes}_episodes"] = (peak, "GiB")
        for workers in (1, 2):
            wall, _ = _record(tmp, f"mpc{workers}", 6, workers, "mpc")
            out[f"record_mpc_{workers}_workers"] = (6 / wall * 60, "episodes/min")
    return out


def _no_op(x):
    return x


def bench_scaling(episodes: int = 12, steps: int = 400, no_ops: int = 200) -> dict[str, tuple[float, str]]:
    """`ilsrd-benchmark`'s MPC episodes (heldout starts, validation seeds, `steps` steps each) per
    minute in this process, over 2 local worker processes and over a local Ray with 2 CPUs
    (worker start-up included; Ray's own start, once per process, apart), the Ray rate over the
    local pool's, and what Ray adds to each episode: the wall time per task of `no_ops` tasks
    that do nothing, on the same warm workers."""
    import tempfile

    from lerobot_ilsrd import parallel
    from lerobot_ilsrd.benchmark.protocols import make_protocol
    from lerobot_ilsrd.benchmark.run import evaluate
    from lerobot_ilsrd.dataset_tools import seeds

    protocol = make_protocol("heldout", episodes=episodes, seed=seeds.first("validation"))
    walls, out = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for label, workers, backend in (("local_1_worker", 1, "local"), ("local_2_workers", 2, "local"),
                                        ("ray_2_cpus", 2, "ray")):
            if backend == "ray":
                t0 = time.perf_counter()
                parallel.connect_ray(None, workers)
                out["scaling_ray_local_start"] = (time.perf_counter() - t0, "s")
            t0 = time.perf_counter()
            evaluate("mpc", None, protocol, Path(tmp) / label, steps, 1, {}, workers, backend=backend)
            walls[label] = time.perf_counter() - t0
            out[f"scaling_mpc_{label}"] = (episodes / walls[label] * 60, "episodes/min")
    out["scaling_ray_over_local_2_workers"] = (walls["local_2_workers"] / walls["ray_2_cpus"], "ratio")
    t0 = time.perf_counter()
    for _ in parallel.run_tasks(_no_op, [(i,) for i in range(no_ops)], 2, "ray"):
        pass
    out["scaling_ray_overhead_per_episode"] = ((time.perf_counter() - t0) / no_ops, "s")
    return out


def bench_cluster(episodes: int = 16, steps: int = 400) -> dict[str, tuple[float, str]]:
    """The same `ilsrd-benchmark` workload (MPC episodes from heldout starts, validation seeds,
    `steps` steps each) on a local Ray cluster of 1 and then 2 nodes (`parallel.local_cluster`,
    1 CPU a node, each a fresh cluster whose workers first run one 2-step episode each, so that
    neither the cluster's start nor its workers' imports are timed), in episodes per minute, and
    the 2-node rate over the 1-node rate."""
    import tempfile

    from lerobot_ilsrd import parallel
    from lerobot_ilsrd.benchmark.protocols import make_protocol
    from lerobot_ilsrd.benchmark.run import evaluate
    from lerobot_ilsrd.dataset_tools import seeds

    protocol = make_protocol("heldout", episodes=episodes, seed=seeds.first("validation"))
    out, rates = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for nodes in (1, 2):
            with parallel.local_cluster(nodes=nodes, cpus=1) as cluster:
                warm_up = make_protocol("heldout", episodes=nodes, seed=seeds.first("validation") + episodes)
                evaluate("mpc", None, warm_up, Path(tmp) / f"warm_up_{nodes}", 2, 1, {}, nodes, "ray", cluster.address)
                t0 = time.perf_counter()
                evaluate("mpc", None, protocol, Path(tmp) / f"nodes_{nodes}", steps, 1, {}, nodes, "ray",
                         cluster.address)
                rates[nodes] = episodes / (time.perf_counter() - t0) * 60
            out[f"cluster_mpc_{nodes}_node{'s' if nodes > 1 else ''}"] = (rates[nodes], "episodes/min")
    out["cluster_2_nodes_over_1_node"] = (rates[2] / rates[1], "ratio")
    return out


def _filter_step_times(env: gym.Env, controller, seed: int, options: dict | None = None) -> tuple[list, list]:
    """Wall times (s) of the env's safety filter on every step of one episode, split into the
    steps it passed and the steps it edited (or backed up)."""
    from lerobot_ilsrd.envs.rollout import rollout

    safety = env.unwrapped._filter
    inner, times = safety.filter, {"pass": [], "edit": []}

    def timed(measured, action):
        t0 = time.perf_counter()
        out = inner(measured, action)
        times["pass" if safety.last_event == "pass" else "edit"].append(time.perf_counter() - t0)
        return out

    safety.filter = timed
    try:
        rollout(env, controller, seed=seed, options=options)
    finally:
        del safety.filter
    return times["pass"], times["edit"]


def bench_safety(episodes: int = 5) -> dict[str, tuple[float, str]]:
    """Cost of the `asif` safety filter per control step: on MPC episodes (validation seeds,
    nominal: it passes every command) and on the ram controller aimed at the chief (it edits
    most steps), median and p99; and the env's stepping rate with and without it."""
    from lerobot_ilsrd.controllers.ram import RamController
    from lerobot_ilsrd.dataset_tools import seeds
    from lerobot_ilsrd.dataset_tools.mpc import MPCExpert

    env = gym.make(GYM_ID, safety_filter="asif")
    passed, edited = [], []
    mpc = MPCExpert.from_env(env)
    for k in range(episodes):
        p, e = _filter_step_times(env, mpc, seeds.first("validation") + k)
        passed += p
        edited += e
    for k in range(episodes):
        start = np.r_[0.0, 20.0 + 5 * k, 0.0, 0.0, -0.3, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
        p, e = _filter_step_times(env, RamController.from_env(env), k, {"initial_state": start})
        passed += p
        edited += e
    out = {"safety_filter_pass_steps": (len(passed), "steps"), "safety_filter_edited_steps": (len(edited), "steps")}
    for name, times in (("pass", passed), ("edit", edited), ("all", passed + edited)):
        out[f"safety_filter_{name}_median"] = (np.median(times) * 1e3, "ms")
        out[f"safety_filter_{name}_p99"] = (np.percentile(times, 99) * 1e3, "ms")
    action = np.array([0.05, -0.05, 0.02, 1.0, -1.0, 0.5], dtype=np.float32)
    for mode in ("none", "asif"):
        out[f"env_step_throughput_safety_filter_{mode}"] = (
            _env_steps_per_second(gym.make(GYM_ID, safety_filter=mode).unwrapped, action), "steps/s")
    return out


# Peak resident memory (VmHWM, KiB) of a process that only runs a controller: getrusage's
# maxrss would hold the benchmark's own, the process it was started from.
_RSS_SCRIPT = """import sys
import numpy as np
if sys.argv[1] == "onnx":
    from lerobot_ilsrd.export.controller import OnnxController as Controller
else:
    import torch
    torch.set_num_threads(1)
    from lerobot_ilsrd.controllers.policy import PolicyController as Controller
controller = Controller(sys.argv[2])
controller.reset()
for o in np.load(sys.argv[3]):
    controller.act(o)
print(next(line.split()[1] for line in open("/proc/self/status") if line.startswith("VmHWM:")))
"""


def _mpc_episodes(min_steps: int, min_episodes: int = 10) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """Closed-loop MPC episodes (seeds 10,000, …) until `min_steps` solves and `min_episodes` episodes: each episode's
    observed states (its last, after the final step, dropped), the solve times (s), and the
    actions applied."""
    from lerobot_ilsrd.dataset_tools.mpc import MPCExpert
    from lerobot_ilsrd.envs.rollout import rollout

    env = gym.make(GYM_ID)
    expert = MPCExpert.from_env(env)
    episodes, times, actions = [], [], []
    while len(times) < min_steps or len(episodes) < min_episodes:
        traj = rollout(env, expert, seed=10_000 + len(episodes))
        episodes.append(traj.observations[:-1])
        times += expert.solve_times
        actions.append(traj.actions)
    return episodes, np.asarray(times), np.concatenate(actions)


def _bench_checkpoint(folder: Path, observations: np.ndarray, actions: np.ndarray) -> tuple[Path, str]:
    """$ILSRD_BENCH_CHECKPOINT if set (an ilsrd pretrained_model), else the `ilsrd_cpu` preset with
    random weights (the same operations and cost as trained ones) and the normalisation stats
    of the MPC episodes, saved into `folder` as lerobot-train saves a checkpoint; and its label."""
    import os

    if os.environ.get("ILSRD_BENCH_CHECKPOINT"):
        return Path(os.environ["ILSRD_BENCH_CHECKPOINT"]), "checkpoint"
    import torch

    from lerobot_ilsrd.policies.ilsrd.modeling_ilsrd import ILSRDPolicy
    from lerobot_ilsrd.policies.ilsrd.processor_ilsrd import make_ilsrd_pre_post_processors

    torch.manual_seed(0)
    cfg = _policy_config("cpu")
    stats = {key: {"mean": x.mean(0).astype(np.float32), "std": x.std(0).astype(np.float32)}
             for key, x in (("observation.state", observations), ("action", actions))}
    for part in (ILSRDPolicy(cfg, dataset_stats=stats), *make_ilsrd_pre_post_processors(cfg, stats)):
        part.save_pretrained(folder)
    return folder, "ilsrd_cpu_random_weights"


def _act_times(controller, episodes: list[np.ndarray]) -> tuple[float, np.ndarray, np.ndarray]:
    """Seconds of a first `controller.act` call (set-up included: the PyTorch trace), then
    seconds per call over every observation of each episode (reset at its start), and the
    actions (steps, 6)."""
    t0 = time.perf_counter()
    controller.act(episodes[0][0])
    first, times, actions = time.perf_counter() - t0, [], []
    for observations in episodes:
        controller.reset()
        for o in observations:
            t0 = time.perf_counter()
            actions.append(controller.act(o))
            times.append(time.perf_counter() - t0)
    return first, np.asarray(times), np.asarray(actions)


def _batch_throughput(controller, observations: np.ndarray, batch: int = 25, steps: int = 400) -> float:
    """Env-steps per second of `controller.act_batch` on `batch` rows, each row walking the
    observations from its own offset (best of 3 runs of `steps` steps)."""
    offsets = np.arange(batch) * (len(observations) // batch)
    best = np.inf
    for _ in range(3):
        controller.reset()
        t0 = time.perf_counter()
        for t in range(steps):
            controller.act_batch(observations[(offsets + t) % len(observations)])
        best = min(best, time.perf_counter() - t0)
    return batch * steps / best


def bench_deploy(min_steps: int = 10_000) -> dict[str, tuple[float, str]]:
    """Cost per control step at batch 1 on one thread, in this process: the MPC solve, the
    PyTorch `ilsrd` through `PolicyController.act` (LeRobot's processors and select_action) and
    its `ilsrd-export` through `OnnxController.act`, each on the observations of the same
    closed-loop MPC episodes (≥ `min_steps` steps); their ratios and largest action difference;
    batch-25 throughput; the graph's size and the peak memory of a process running only it."""
    import tempfile

    import torch

    from lerobot_ilsrd.controllers.policy import PolicyController
    from lerobot_ilsrd.dataset_tools.provenance import checkpoint_digest
    from lerobot_ilsrd.export.controller import MODEL_FILE, OnnxController
    from lerobot_ilsrd.export.graph import export

    torch.set_num_threads(1)
    episodes, mpc_times, mpc_actions = _mpc_episodes(min_steps)
    observations = np.concatenate(episodes)
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        checkpoint, label = _bench_checkpoint(tmp / "pretrained_model", observations, mpc_actions)
        (tmp / "onnx").mkdir()
        export(checkpoint, tmp / "onnx", checkpoint_digest(checkpoint))
        pytorch, onnx = PolicyController(checkpoint), OnnxController(tmp / "onnx")
        out[f"deploy_policy_{label}_params"] = (sum(p.numel() for p in pytorch.policy.parameters()), "params")
        times = {"mpc_solve": mpc_times}
        first = {}
        first["pytorch"], times["pytorch_select_action"], pytorch_actions = _act_times(pytorch, episodes)
        first["onnx"], times["onnx_step"], onnx_actions = _act_times(onnx, episodes)
        for name, seconds in first.items():
            out[f"deploy_{name}_first_call"] = (seconds * 1e3, "ms")
        out["deploy_steps_timed"] = (len(observations), "steps")
        for name, t in times.items():
            for stat, value in (("median", np.median(t)), ("p99", np.percentile(t, 99)), ("max", t.max())):
                out[f"deploy_{name}_{stat}"] = (value * 1e3, "ms")
        median = {name: np.median(t) for name, t in times.items()}
        out["deploy_mpc_over_onnx_median"] = (median["mpc_solve"] / median["onnx_step"], "ratio")
        out["deploy_pytorch_over_onnx_median"] = (median["pytorch_select_action"] / median["onnx_step"], "ratio")
        bound = np.maximum(np.abs(onnx.low), np.abs(onnx.high))
        out["deploy_onnx_max_action_difference"] = (np.max(np.abs(onnx_actions - pytorch_actions) / bound),
                                                    "of action bound")
        for name, controller in (("pytorch", pytorch), ("onnx", onnx)):
            out[f"deploy_{name}_batch25_throughput"] = (_batch_throughput(controller, observations), "steps*envs/s")
        out["deploy_onnx_model_size"] = ((tmp / "onnx" / MODEL_FILE).stat().st_size / 2**20, "MiB")
        np.save(tmp / "observations.npy", episodes[0][:1000])
        for name, folder in (("onnx", tmp / "onnx"), ("pytorch", checkpoint)):
            proc = subprocess.run([sys.executable, "-c", _RSS_SCRIPT, name, str(folder), str(tmp / "observations.npy")],
                                  capture_output=True, text=True, check=True)
            out[f"deploy_{name}_1000_steps_process_peak_rss"] = (int(proc.stdout.split()[-1]) / 2**10, "MiB")
    return out


SECTIONS = {"env": bench_env, "mpc": bench_mpc, "record": bench_record, "policy": bench_policy,
            "scaling": bench_scaling, "cluster": bench_cluster, "safety": bench_safety, "deploy": bench_deploy}


def main(argv=None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--worker"]:
        print(json.dumps(policy_train_worker(argv[1], int(argv[2]), int(argv[3]))))
        return
    unknown = [a for a in argv if a not in SECTIONS]
    if unknown:
        sys.exit(f"bench: unknown section(s) {unknown}; choose from {list(SECTIONS)}")
    for key in argv or SECTIONS:
        for name, (value, unit) in SECTIONS[key]().items():
            print(f"{name}: {value:.6g} {unit}", flush=True)


if __name__ == "__main__":
    main()
