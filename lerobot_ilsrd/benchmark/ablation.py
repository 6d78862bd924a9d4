"""`ilsrd-ablation`: the paper's Table 4 in closed loop — every variant trained with one recipe
(`lerobot-train`, then `ilsrd-dagger` rounds) for every training seed, scored on held-out seeds.

Variants (`PRESETS[--preset]`):

* trained: the base config with `--policy.*` overrides (chunk lengths, the zero and learnable
  decoder targets, P_ADT at the decoder input as the paper writes it), and Vanilla BC from its
  own preset given the same budget and DAgger rounds (what DAgger buys without the architecture);
* inference-time: the base variant's final checkpoint of each seed with its aggregation rule
  changed in ``config.json`` — without temporal aggregation (chunks executed open loop) and the
  other sign of κ (the paper's oldest-first exp(−i/horizon) against the CPU preset's newest-first
  κ = −0.1) — the same weights, another rule at run time;
* named only (not in the default set, not a row of the paper's Table 4): IL-SRD conditioned on its
  last `HISTORY_STEPS` steps (``history_steps``: past states and actions), and on its past states
  alone (``history_actions`` false), each trained as the base.

Scored on test seeds (reported numbers) or, for a choice, on validation seeds (``--seed`` in
that range); ``--randomize`` flies every episode on a plant drawn from its seed (the env's
``randomize``). Each variant is also compared with the base on the same episodes (paired by
training seed and episode: McNemar's exact test).

Per variant and seed, in ``<output-dir>/<variant>/seed_<s>/``: ``run.json`` (the settings it
was run with: a rerun with others is refused), ``dataset/`` (a copy of ``--dataset-root`` that
DAgger grows; the original is never written), ``train/``, ``dagger/``, the evaluation's
``episodes.jsonl`` and trajectories (the benchmark's keys). Every stage resumes: a finished
training is reused, an interrupted one is run again, DAgger and the evaluation resume on their
own keys. ``--jobs N`` runs N runs at once. Writes ``ablation.md`` and ``ablation.json``: per
variant the docked count of each seed, pooled with its 95 % interval, the collisions with the
chief, CS, SEC, ATTP, ATRP, ESR as mean ± std over the seeds' means, and the paired test against
the base. They hold the latest evaluation: the same runs scored another way (other seeds or
plants) keep every episode in their folders, and rerunning a command rewrites its table from them.

``--backend ray`` makes each training run (its lerobot-train and DAgger stages) one Ray task
asking for ``--cpus-per-run`` CPUs and, with ``--device cuda``, one GPU: the dataset goes to the
cluster once through Ray's object store, each run's folder (as far as it got) goes with its task
and comes back whole when it ends, so no node needs a shared filesystem. A task lost with its node
is run again elsewhere (`RUN_RETRIES`); the evaluations run as Ray tasks too.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
from concurrent.futures import FIRST_EXCEPTION, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from .. import parallel
from ..controllers.registry import controller_for_checkpoint
from ..dataset_tools import record as rec
from ..dataset_tools import seeds
from ..dataset_tools.provenance import checkpoint_digest, dataset_digest, write_atomic
from ..envs import metrics
from ..envs.task import EPISODE_STEPS
from ..lerobot_cli import FINAL_CHECKPOINT, command, dying_with_parent, lerobot_train, offline_env
from ..output_dir import create_output_dir
from ..presets import preset_path
from ..workflows.dagger import final_checkpoint
from .protocols import HELDOUT_SEED, make_protocol, with_randomized_plants
from .run import evaluate, load_done

BASE = "IL-SRD (ours)"
HISTORY_STEPS = 20  # the history variants' past steps (2 s at dt = 0.1 s)
# What a training run's Ray task takes with it and brings back: the rest of its folder is the evaluation's.
RUN_ENTRIES = ("run.json", "dataset", "train", "dagger", "train.log", "dagger.log")
RUN_RETRIES = 2  # Ray runs a training task lost with its worker or node again, up to this many times


@dataclass(frozen=True)
class Variant:
    """`overrides`: `--policy.*` values (trained) or config.json fields (`inference_only`: set on
    the base variant's final checkpoints); `config`: a preset of its own instead of the base."""

    overrides: dict = field(default_factory=dict)
    config: str | None = None
    inference_only: bool = False
    in_default: bool = True  # False: run only when --variants names it (not a row of the paper's Table 4)


def _preset(chunks: tuple[int, ...], base_chunk: int, other_kappa: tuple[str, float | None]) -> dict[str, Variant]:
    kappa_name, kappa = other_kappa
    return {
        BASE: Variant(),
        **{f"IL-SRD({n} knots)": Variant({"chunk_size": n}) for n in chunks if n != base_chunk},
        "Zero Initial Target": Variant({"decoder_target": "zero"}),
        "Learnable Target": Variant({"decoder_target": "learnable"}),
        "P_ADT at the input (paper)": Variant({"positional_embedding": "paper"}),
        "w/o temporal aggregation": Variant({"temporal_aggregation": False, "n_action_steps": None},
                                            inference_only=True),
        kappa_name: Variant({"aggregation_coeff": kappa}, inference_only=True),
        "Vanilla BC + DAgger": Variant(config="vanilla_bc_cpu"),
        f"IL-SRD + history ({HISTORY_STEPS} steps)": Variant({"history_steps": HISTORY_STEPS}, in_default=False),
        f"IL-SRD + state history ({HISTORY_STEPS} steps)": Variant(
            {"history_steps": HISTORY_STEPS, "history_actions": False}, in_default=False),
    }


# "cpu": chunks of 2-60 knots 5 steps apart (6-296 steps, 0.6-30 s) around the preset's 20;
# "paper": the paper's own lengths at stride 1.
PRESETS: dict[str, dict[str, Variant]] = {
    "cpu": _preset((2, 5, 20, 60), 20, ("κ oldest-first (paper: +1/horizon)", None)),
    "paper": _preset((100, 200, 400, 500, 600), 500, ("κ newest-first (−0.1)", -0.1)),
}


def slug(name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in name).strip("_").lower()


class Stages:
    """Runs the stages' subprocesses. Where runs go in parallel (`threads` set), each stage gets
    that many torch threads (``OMP_NUM_THREADS``: on a 2-core CPU two one-thread trainings together
    make about twice the steps of one two-thread training) and writes its output to
    ``<run_dir>/<stage>.log`` instead of the terminal; `stop()` ends those still running when
    another run failed."""

    def __init__(self, threads: int | None = None):
        self.threads, self.running, self.stopped, self.lock = threads, set(), False, threading.Lock()
        self.env = offline_env(**({"OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)} if threads else {}))

    def __call__(self, cmd: list, what: str, log: Path) -> None:
        argv = [str(c) for c in cmd]
        self.say(f"{what}: {' '.join(argv[1:])}" + (f" (OMP_NUM_THREADS={self.threads}, output: {log})"
                                                     if self.threads else ""))
        with open(log, "a") if self.threads else contextlib.nullcontext() as out:
            with self.lock:
                if self.stopped:
                    sys.exit(1)  # another run failed: its error is the one reported
                proc = subprocess.Popen(dying_with_parent(argv), env=self.env, stdout=out,
                                        stderr=subprocess.STDOUT if out else None)
                self.running.add(proc)
            rc = proc.wait()
            with self.lock:
                self.running.discard(proc)
        if rc:
            where = log if self.threads else "above"
            sys.exit(f"ilsrd-ablation: error: {what} failed (its output: {where}); rerun the same command to resume")
        self.say(f"finished {what}")

    def say(self, text: str) -> None:
        with self.lock:  # one line at a time: print's text and newline are separate writes
            print(f"[ablation] {text}", flush=True)

    def stop(self) -> None:
        with self.lock:
            self.stopped = True
            for proc in self.running:
                proc.terminate()


def check_settings(run_dir: Path, settings: dict) -> None:
    """Record `settings` in run.json, or refuse if the run there was made with others."""
    record = run_dir / "run.json"
    if record.is_file():
        previous = json.loads(record.read_text())
        if previous != settings:
            differ = sorted(k for k in settings if previous.get(k) != settings[k])
            sys.exit(f"ilsrd-ablation: error: {run_dir} holds a run made with other {', '.join(differ)}; "
                     "use another --output-dir or remove it")
    run_dir.mkdir(parents=True, exist_ok=True)
    write_atomic(record, json.dumps(settings, indent=1))


def run_config(variant: Variant, args) -> Path:
    """The lerobot-train config a variant trains from: its own preset, else the base config."""
    return preset_path(variant.config) if variant.config else args.config_path


def run_settings(name: str, variant: Variant, seed: int, args) -> dict:
    """What run.json records of a training run (its config's content, not its path)."""
    return {"variant": name, "overrides": variant.overrides, "config": json.loads(run_config(variant, args).read_text()),
            "seed": seed,
            "steps": args.steps, "recipe": args.recipe, "device": args.device, "dataset": args.dataset}


def run_checkpoint(run_dir: Path, args) -> Path:
    """The final checkpoint of a finished training run: its last DAgger round's, else lerobot-train's."""
    return final_checkpoint(run_dir / "dagger") if args.dagger_rounds else run_dir / "train" / FINAL_CHECKPOINT


def train_run(name: str, variant: Variant, seed: int, args, run_dir: Path, stage: Stages) -> Path:
    """Copy the dataset, lerobot-train the variant, run the DAgger rounds; the final checkpoint."""
    config = run_config(variant, args)
    check_settings(run_dir, run_settings(name, variant, seed, args))
    dataset = run_dir / "dataset"
    if not (dataset / "meta" / "info.json").is_file():
        shutil.rmtree(dataset, ignore_errors=True)
        shutil.copytree(args.dataset_root, run_dir / "dataset.tmp", dirs_exist_ok=True)
        (run_dir / "dataset.tmp").rename(dataset)
    trained = run_dir / "train" / FINAL_CHECKPOINT
    if not (trained / "model.safetensors").is_file():
        shutil.rmtree(run_dir / "train", ignore_errors=True)  # an interrupted training starts again
        stage(lerobot_train(args.repo_id, dataset, run_dir / "train", config_path=config, options={
            "steps": args.steps, "save_freq": args.steps, "seed": seed, "policy.device": args.device,
            "num_workers": args.num_workers, "job_name": slug(name),
            **{f"policy.{k}": v for k, v in variant.overrides.items()}}), f"training {name}, seed {seed}",
              run_dir / "train.log")
    if not args.dagger_rounds:
        return trained
    stage(dagger_command(dataset, trained, run_dir / "dagger", args), f"DAgger for {name}, seed {seed}",
          run_dir / "dagger.log")
    return run_checkpoint(run_dir, args)


def dagger_command(dataset: Path, trained: Path, out: Path, args) -> list[str]:
    """The `ilsrd-dagger` command of a training run: the recipe's rounds from `trained` on its dataset copy."""
    r = args.recipe
    return command("ilsrd-dagger", "--dataset-root", dataset, "--repo-id", args.repo_id, "--policy-path", trained,
                   "--output-dir", out, "--rounds", args.dagger_rounds, "--rollouts", r["rollouts"],
                   "--rollout-steps", args.episode_steps, "--label-every", r["label_every"], "--segment-steps",
                   r["segment_steps"], "--train-steps", r["train_steps"], "--batch-size", r["batch_size"],
                   "--eval-episodes", 0, "--decay-lr", r["decay_lr"], "--workers", args.workers, "--num-workers",
                   args.num_workers, "--device", args.device,
                   *(["--near-port", *r["near_port"]] if "near_port" in r else []))


# The fields of the command's arguments a training run reads (`train_run`), sent with its Ray task.
TASK_FIELDS = ("repo_id", "steps", "recipe", "device", "dataset", "num_workers", "dagger_rounds", "episode_steps")


def _train_in_worker(name: str, variant: Variant, seed: int, fields: dict, config: str, dataset: parallel.Shipped,
                     files: bytes, cpus: int) -> tuple[str | None, bytes, str]:
    """One training run in a Ray task: its folder (`files`, as far as it got) and the shipped
    dataset unpacked in a scratch directory, `train_run` there on `cpus` threads (DAgger labelling on as
    many processes). Returns the error (None if it finished), the run's `RUN_ENTRIES` (logs too,
    also after a failure) and where it ran, to name the logs by the caller's paths."""
    import lerobot_ilsrd  # noqa: F401

    scratch = Path(tempfile.mkdtemp(prefix="ilsrd-ablation-"))
    try:
        run_dir = scratch / "run"
        parallel.unpack_dir(files, run_dir)
        (scratch / "config.json").write_text(config)
        args = argparse.Namespace(**fields, config_path=scratch / "config.json", workers=cpus,
                                  dataset_root=parallel.local_copy(dataset))
        error = None
        try:
            train_run(name, variant, seed, args, run_dir, Stages(threads=cpus))
        except SystemExit as e:  # a failed stage, or run.json made with other settings
            error = str(e.code)
        return error, parallel.pack_dir(run_dir, RUN_ENTRIES), str(run_dir)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def take_back(files: bytes, run_dir: Path) -> None:
    """A Ray task's `RUN_ENTRIES` in place of the run folder's own (each swapped in whole)."""
    incoming = run_dir.with_name(run_dir.name + ".incoming")
    parallel.unpack_dir(files, incoming)
    run_dir.mkdir(parents=True, exist_ok=True)
    for entry in sorted(incoming.iterdir()):
        old = run_dir / entry.name
        if old.is_dir():
            shutil.rmtree(old)
        os.replace(entry, old)
    incoming.rmdir()


def derived_checkpoint(base: Path, overrides: dict, run_dir: Path) -> Path:
    """A copy of `base` with config.json fields set to `overrides` (the same weights)."""
    out = run_dir / "pretrained_model"
    if not ((run_dir / "derived_from").is_file() and (run_dir / "derived_from").read_text() == checkpoint_digest(base)):
        shutil.rmtree(out, ignore_errors=True)
        shutil.copytree(base, out)
        config = json.loads((out / "config.json").read_text())
        config.update(overrides)
        write_atomic(out / "config.json", json.dumps(config, indent=4))
        write_atomic(run_dir / "derived_from", checkpoint_digest(base))
    return out


SUMMARY = (("cs", "CS", "{:.0f}"), ("sec", "SEC (J/step)", "{:.3f}"), ("ttp", "ATTP", "{:.3f}"),
           ("trp", "ATRP", "{:.3f}"), ("esr", "ESR", "{:.2f}"))


def variant_summary(per_seed: dict[int, list[dict]]) -> dict:
    """Docked count per seed, pooled with its Wilson interval, the collisions with the chief
    (pooled), and each metric's mean ± std over
    the seeds' episode means (a seed without any defined value, e.g. CS never reached, is left out)."""
    docked = {s: sum(m["success"] for m in eps) for s, eps in per_seed.items()}
    n = sum(len(eps) for eps in per_seed.values())
    out = {"docked": docked, "episodes": {s: len(eps) for s, eps in per_seed.items()},
           "collisions": sum(bool(m.get("collided")) for eps in per_seed.values() for m in eps),
           "pooled_rate": sum(docked.values()) / n, "pooled_interval": metrics.wilson_interval(sum(docked.values()), n)}
    summaries = [metrics.summarize(eps) for eps in per_seed.values()]
    for key, _, _ in SUMMARY:
        means = [s[key]["mean"] for s in summaries]
        means = [m for m in means if m is not None and np.isfinite(m)]
        out[key] = {"mean": float(np.mean(means)) if means else None,
                    "std": float(np.std(means)) if means else None, "seeds": len(means)}
    return out


def paired_with_base(results: dict[str, dict[int, list[dict]]]) -> dict[str, dict]:
    """Each variant against the base on the same episodes (same training seed, same episode):
    `metrics.mcnemar` of docking; empty without the base's rows."""
    if results.get(BASE) is None:
        return {}
    docked = {name: [m["success"] for s in sorted(per_seed) for m in per_seed[s]] for name, per_seed in results.items()}
    return {name: metrics.mcnemar(docked[BASE], d) for name, d in docked.items() if name != BASE}


def table(summaries: dict[str, dict], paired: dict[str, dict] | None = None) -> str:
    paired = paired or {}
    lines = ["| variant | docked per seed | docked, pooled [95 % CI] | collisions | " + " | ".join(c[1] for c in SUMMARY)
             + " | vs the base: better, worse (McNemar p) |", "|---|---|---|---|" + "---|" * (len(SUMMARY) + 1)]
    for name, s in summaries.items():
        per_seed = ", ".join(f"{k}/{s['episodes'][seed]}" for seed, k in s["docked"].items())
        lo, hi = s["pooled_interval"]
        cells = []
        for key, _, fmt in SUMMARY:
            m = s[key]
            cell = "NA" if m["mean"] is None else f"{fmt.format(m['mean'])} ± {fmt.format(m['std'])}"
            cells.append(cell if m["seeds"] in (0, len(s["docked"])) else f"{cell} ({m['seeds']} seeds)")
        vs = paired.get(name)
        versus = "—" if vs is None else f"{vs['better']}, {vs['worse']} (p = {vs['p']:.2g})"
        lines.append(f"| {name} | {per_seed} | {s['pooled_rate']:.0%} [{lo:.0%}, {hi:.0%}] | "
                     f"{s['collisions']}/{sum(s['episodes'].values())} | " + " | ".join(cells) + f" | {versus} |")
    return "\n".join(lines)


def trained_here(args, out: Path, trained: list[str], inference: list[str], base: Variant, stage: Stages, scored,
                 derived) -> dict:
    """Every run on this machine, `args.jobs` at a time: {(variant, seed): (checkpoint, rows)}."""
    def trained_run(name: str, seed: int) -> tuple[Path, list[dict] | None]:
        run_dir = out / slug(name) / f"seed_{seed}"
        checkpoint = train_run(name, args.variants.get(name, base), seed, args, run_dir, stage)
        return checkpoint, scored(name, checkpoint, run_dir)

    # The inference-time variants are queued after every training: a run waits only on a base
    # run queued before it (so on one already running or done), and no thread idles on it early.
    pool = ThreadPoolExecutor(args.jobs)
    try:
        runs = {(n, s): pool.submit(trained_run, n, s) for n in trained for s in args.seeds}
        runs |= {(n, s): pool.submit(lambda n, s: derived(n, s, runs[BASE, s].result()[0]), n, s)
                 for n in inference for s in args.seeds}
        finished, _ = wait(runs.values(), return_when=FIRST_EXCEPTION)  # the first failure, in whichever run
        for future in finished:
            if future.exception() is not None:
                raise future.exception()
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        stage.stop()
        raise
    pool.shutdown()
    return {key: future.result() for key, future in runs.items()}


def trained_on_ray(args, out: Path, trained: list[str], base: Variant, scored) -> dict:
    """Every training run as one Ray task, all submitted at once (the cluster's free CPUs and GPUs
    decide how many run), each evaluated as its task comes back: {(variant, seed): (checkpoint, rows)}."""
    parallel.connect_ray(args.ray_address, args.workers)  # a local Ray: --workers CPUs, as for the other CLIs
    dataset = parallel.ship(args.dataset_root, args.dataset)
    fields = {k: getattr(args, k) for k in TASK_FIELDS}
    keys, tasks = [], []
    for name in trained:
        variant = args.variants.get(name, base)
        config = run_config(variant, args).read_text()
        for seed in args.seeds:
            run_dir = out / slug(name) / f"seed_{seed}"
            check_settings(run_dir, run_settings(name, variant, seed, args))  # a rerun with others: refused here
            keys.append((name, seed))
            tasks.append((name, variant, seed, fields, config, dataset, parallel.pack_dir(run_dir, RUN_ENTRIES),
                          args.cpus_per_run))
            print(f"[ablation] training {name}, seed {seed}: a Ray task ({args.cpus_per_run} CPU"
                  f"{', 1 GPU' if args.device.startswith('cuda') else ''})", flush=True)
    runs = {}
    gpus = 1 if args.device.startswith("cuda") else 0
    with contextlib.closing(parallel.run_tasks(_train_in_worker, tasks, len(tasks), "ray", args.ray_address,
                                               num_cpus=args.cpus_per_run, num_gpus=gpus,
                                               retries=RUN_RETRIES)) as finished:
        for i, (error, files, there) in finished:
            name, seed = keys[i]
            run_dir = out / slug(name) / f"seed_{seed}"
            take_back(files, run_dir)
            if error:
                sys.exit(error.replace(there, str(run_dir)))
            print(f"[ablation] finished training {name}, seed {seed}", flush=True)
            checkpoint = run_checkpoint(run_dir, args)
            runs[name, seed] = checkpoint, scored(name, checkpoint, run_dir)
    return runs


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="ilsrd-ablation", description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", choices=sorted(PRESETS), default="cpu")
    p.add_argument("--dataset-root", type=Path, required=True, help="the recorded demonstrations (copied per run)")
    p.add_argument("--repo-id", default="local/spacecraft_docking_mpc")
    p.add_argument("--config-path", default=None,
                   help="base lerobot-train config: a file or a preset name (default ilsrd_<--preset>)")
    p.add_argument("--variants", default=None, help="comma list of variant names (default: all of the preset)")
    p.add_argument("--seeds", default="1000,2000", help="comma list of training seeds (lerobot-train --seed)")
    p.add_argument("--steps", type=int, default=5000, help="lerobot-train steps of every trained variant")
    p.add_argument("--dagger-rounds", type=int, default=3, help="0: no DAgger")
    p.add_argument("--dagger-rollouts", type=int, default=20)
    p.add_argument("--label-every", type=int, default=50)
    p.add_argument("--segment-steps", type=int, default=50)
    p.add_argument("--dagger-near-port", type=float, nargs=2, default=None, metavar=("RADIUS", "STEPS"),
                   help="DAgger also labels every STEPS-th state of an approach's last RADIUS m (ilsrd-dagger --near-port)")
    p.add_argument("--dagger-train-steps", type=int, default=1500)
    p.add_argument("--dagger-decay-lr", type=float, default=1e-5)
    p.add_argument("--batch-size", type=int, default=64, help="DAgger fine-tunes' batch size")
    p.add_argument("--protocol", choices=("heldout", "paper"), default="heldout")
    p.add_argument("--episodes", type=int, default=20, help="heldout: episodes per run")
    p.add_argument("--seed", type=int, default=HELDOUT_SEED,
                   help="heldout: first seed, in the test range (reported numbers) or the validation range (choices)")
    p.add_argument("--randomize", nargs="+", default=None, metavar="PRESET|KEY=LO:HI",
                   help="score on per-episode plants drawn from these ranges (as ilsrd-record's --randomize)")
    p.add_argument("--runs", type=int, default=1, help="paper protocol: runs per start state")
    p.add_argument("--initial-states", type=int, default=5, help="paper protocol: start states")
    p.add_argument("--episode-steps", type=int, default=EPISODE_STEPS)
    p.add_argument("--workers", type=int, default=2,
                   help="expert processes of the DAgger labelling; with --backend ray, evaluation tasks at once "
                        "(and the CPUs of a local Ray, without --ray-address)")
    p.add_argument("--jobs", type=int, default=1,
                   help="runs at once, each stage on one torch thread, its output in <run_dir>/<stage>.log "
                        "(on a 2-core CPU, 2 trains about twice as fast as 1: see the README)")
    p.add_argument("--num-workers", type=int, default=0, help="lerobot-train data-loading workers")
    p.add_argument("--device", default="cpu", help="lerobot-train's device; with --backend ray, 'cuda' makes each "
                                                   "training run's task ask for a GPU")
    parallel.add_arguments(p, "the training runs (one Ray task each, every run submitted at once) and evaluations")
    p.add_argument("--cpus-per-run", type=int, default=1,
                   help="with --backend ray: the CPUs each training run's task asks for (its torch threads and "
                        "DAgger labelling processes)")
    p.add_argument("--output-dir", type=Path, default=Path("outputs/ablation"))
    args = p.parse_args(argv)
    parallel.check_arguments(p, args)
    try:
        args.config_path = preset_path(args.config_path or f"ilsrd_{args.preset}")
    except ValueError as e:
        p.error(f"--config-path: {e}")
    variants = PRESETS[args.preset]
    if args.variants:
        wanted = [v.strip() for v in args.variants.split(",") if v.strip()]
        unknown = [v for v in wanted if v not in variants]
        if unknown or not wanted:
            p.error(f"--variants: unknown {unknown}; the {args.preset} preset has {list(variants)}")
        variants = {v: variants[v] for v in wanted}
    else:
        variants = {n: v for n, v in variants.items() if v.in_default}
    args.variants = variants
    try:
        args.seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    except ValueError:
        p.error(f"--seeds must be a comma list of integers, got {args.seeds!r}")
    if not args.seeds or len(set(args.seeds)) != len(args.seeds) or min(args.seeds) < 0:
        p.error(f"--seeds must be distinct integers >= 0, got {args.seeds}")
    for name in ("steps", "dagger_rollouts", "label_every", "segment_steps", "dagger_train_steps", "batch_size",
                 "episodes", "runs", "initial_states", "episode_steps", "workers", "jobs", "cpus_per_run"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    for name in ("dagger_rounds", "num_workers"):
        if getattr(args, name) < 0:
            p.error(f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
    if not (np.isfinite(args.dagger_decay_lr) and args.dagger_decay_lr >= 0):
        p.error(f"--dagger-decay-lr must be finite and >= 0, got {args.dagger_decay_lr}")
    if args.protocol == "heldout":
        args.seed_role = "validation" if seeds.role_of(args.seed) == "validation" else "test"
        try:
            seeds.check(args.seed_role, args.seed, args.episodes)
        except ValueError as e:
            p.error(str(e))
    try:
        args.randomize = rec.parse_randomize(args.randomize) if args.randomize else None
    except ValueError as e:
        p.error(f"--randomize: {e}")
    if not (args.dataset_root / "meta" / "info.json").is_file():
        p.error(f"--dataset-root {args.dataset_root} is not a LeRobot dataset (no meta/info.json)")
    args.dataset = dataset_digest(args.dataset_root)
    args.recipe = {"rounds": args.dagger_rounds, "rollouts": args.dagger_rollouts, "label_every": args.label_every,
                   "segment_steps": args.segment_steps, "train_steps": args.dagger_train_steps,
                   "batch_size": args.batch_size, "decay_lr": args.dagger_decay_lr}
    if args.dagger_near_port is not None:  # (absent otherwise: the settings of runs from before the flag)
        radius, every = args.dagger_near_port
        if not (np.isfinite(radius) and radius > 0 and every >= 1 and every == int(every)):
            p.error(f"--dagger-near-port needs RADIUS > 0 (m) and an integer STEPS >= 1, got {radius} {every}")
        args.recipe["near_port"] = [radius, int(every)]
    return args


def main(argv=None) -> None:
    import lerobot_ilsrd  # noqa: F401

    args = parse_args(argv)
    out = create_output_dir(args.output_dir.resolve(), "ilsrd-ablation")
    protocol = with_randomized_plants(make_protocol(args.protocol, initial_states=args.initial_states, runs=args.runs,
                                                    episodes=args.episodes, seed=args.seed), args.randomize)
    base = PRESETS[args.preset][BASE]
    inference = [n for n in args.variants if args.variants[n].inference_only]
    trained = [n for n in args.variants if n not in inference]
    if inference and BASE not in trained:
        trained.insert(0, BASE)  # trained for its checkpoints only
    stage = Stages(1 if args.jobs > 1 else None)
    if args.jobs > 1 or args.backend == "ray":
        import torch

        torch.set_num_threads(1)  # the evaluations run in parallel too (on Ray: as its one-CPU workers do)

    def scored(name: str, checkpoint: Path, run_dir: Path) -> list[dict] | None:
        if name not in args.variants:
            return None  # the base, trained for its checkpoints only
        rows = evaluate(controller_for_checkpoint(checkpoint), checkpoint, protocol, run_dir, args.episode_steps, 25,
                        load_done(run_dir), args.workers, args.backend, args.ray_address)
        return [r["metrics"] for r in rows]

    def derived(name: str, seed: int, base_checkpoint: Path) -> tuple[Path, list[dict] | None]:
        run_dir = out / slug(name) / f"seed_{seed}"
        checkpoint = derived_checkpoint(base_checkpoint, args.variants[name].overrides, run_dir)
        return checkpoint, scored(name, checkpoint, run_dir)

    try:
        if args.backend == "ray":
            runs = trained_on_ray(args, out, trained, base, scored)
            runs |= {(n, s): derived(n, s, runs[BASE, s][0]) for n in inference for s in args.seeds}
        else:
            runs = trained_here(args, out, trained, inference, base, stage, scored, derived)
    except (parallel.WorkerLost, parallel.BackendUnavailable) as e:
        sys.exit(f"ilsrd-ablation: error: {e}; the finished runs are saved, rerun the same command to resume")
    results = {n: {s: runs[n, s][1] for s in args.seeds} for n in args.variants}
    summaries = {name: variant_summary(results[name]) for name in args.variants}
    paired = paired_with_base(results)
    what = (f"{args.episodes} held-out episodes ({args.seed_role} seeds {args.seed}-{args.seed + args.episodes - 1})"
            if args.protocol == "heldout" else f"the paper protocol ({args.initial_states} starts × {args.runs} runs)")
    what += f" on plants drawn per episode from `{json.dumps(args.randomize)}`" if args.randomize else " on the nominal plant"
    text = (f"# Ablation ({args.preset} preset)\n\nGenerated {datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC. Each "
            f"trained variant: {args.steps} lerobot-train steps, then {args.dagger_rounds} DAgger rounds "
            f"(`{json.dumps(args.recipe)}`), training seeds {args.seeds}; scored on {what} of {args.episode_steps} "
            f"steps, docked judged at the final state; metrics are mean ± std over the seeds' means. Inference-time "
            f"variants reuse the {BASE} checkpoints.\n\n{table(summaries, paired)}\n")
    write_atomic(out / "ablation.md", text)
    write_atomic(out / "ablation.json", json.dumps({"settings": {k: str(v) if isinstance(v, Path) else v for k, v in
                                                                 vars(args).items() if k != "variants"},
                                                    "variants": list(args.variants), "summaries": summaries,
                                                    "paired_with_base": paired}, indent=1))
    print(text)


if __name__ == "__main__":
    main()
