"""`make demo`: the main job end to end on CPU, offline, from nothing, with a small embedded default.

1. record: MPC demonstrations with `ilsrd-record`: episodes from the paper's starts plus short
   coverage episodes (LeRobotDataset v3);
2. train: `ilsrd` (preset ``ilsrd_cpu``) and the Vanilla BC baseline (``vanilla_bc_cpu``) with
   `lerobot-train` on those demonstrations;
3. dagger: expert-in-the-loop rounds with `ilsrd-dagger` (scored on validation seeds), then
   (``--near-chief-rounds``) rounds that also label the learner's fast approaches on the chief
   (`ilsrd-dagger --near-chief`, many more rollouts); then, if asked (``--second-dagger-rounds``,
   ``--second-near-chief-rounds``), a second pass of both kinds on other plants
   (``--second-randomize``), each stage going on from the one before's last checkpoint;
4. lerobot-eval: the final `ilsrd` checkpoint, `--env.type=spacecraft_docking` on test seeds,
   success read at the final state (``--env.success_at_end=true``);
5. benchmark: MPC, PID, Vanilla BC and IL-SRD with `ilsrd-benchmark` on the same test seeds;
6. report: ``<output-dir>/report.md`` (stage wall times, docking rate per DAgger round, test
   rates with both readings of "docked", the table in the paper's layout, the error figure).

`--recipe` (`RECIPES`) sets the expert and the plants; its flags, given, override it.
``robust`` (the default since 2026-12-21, chosen on validation seeds) records and labels on
per-episode randomised plants (`wide`), with the MPC planning on each episode's true plant 0.3 m
beyond the keep-out sphere near the port's axis and 1.0 m beyond it on the chief's flank, no
DART, and trains `ilsrd` with κ = −0.5 (the newest chunks weigh most; since 2026-12-22);
``--near-chief-rounds 2`` (`make demo-robust`) adds two near-chief rounds after its three DAgger
rounds (chosen on validation seeds on 2026-12-23; over this demo's 30-minute budget, so not its default);
DAgger's per-round score flies those plants too, and the test stages (lerobot-eval, the
benchmark) the nominal one. ``nominal`` (`make demo-nominal`, the demo's recipe until then) is
the paper's setting: the MPC on the nominal plant with its own 0.1 m margin. ``authority``
(`make demo-authority`, 2026-12-24's AN3E, chosen on validation seeds, see the README) is the
robust recipe with a student that reads its last 50 steps' thrust authority (``--history-steps
50 --history-encoding thrust_authority``) with the estimate's prior weighed by the window's sensor
noise (``--authority-noise-estimate``; AN3E had it from its second pass on, the recipe from its
first training), DAgger's rollouts on the `authority` plants (``--dagger-randomize``), three
near-chief rounds, then a second pass of two DAgger rounds and one near-chief round with the
sensor noise up to 10×.
`--dart-sigma` adds DART noise to the expert's executed actions.

Seeds (see `dataset_tools.seeds`): recording, coverage, DAgger rollouts, validation (DAgger's
per-round score) and test (the reported numbers) ranges are disjoint. Every stage's output is
progress-logged to the console and to ``<output-dir>/<stage>.log``. Interrupted, the demo
resumes: finished stages (``stages.json``) are skipped, the recorder, DAgger and the benchmark
resume from their own keys, an interrupted training or evaluation is run again. A rerun with
other settings into the same output dir is refused.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import NamedTuple

from ..dataset_tools import seeds
from ..dataset_tools.provenance import write_atomic
from ..dataset_tools.record import EXPERTS, parse_randomize
from ..envs.metrics import wilson_interval
from ..envs.task import EPISODE_STEPS
from ..lerobot_cli import FINAL_CHECKPOINT, command, lerobot_train, offline_env
from ..policies.ilsrd.configuration_ilsrd import HISTORY_ENCODINGS
from ..presets import preset_path
from .dagger import ROUND_SEED_STRIDE, final_checkpoint

REPO_ID = "local/spacecraft_docking_demo"
STAGES_FILE = "stages.json"


class DaggerStage(NamedTuple):
    """One DAgger stage of the demo: its rounds flag (an args attribute), its first rollout seed in
    the dagger range (round r rolls out seed + ROUND_SEED_STRIDE·r + i; each stage's clear of the
    next one's, which parse_args checks), near-chief rounds or plain ones, second pass or first,
    and its rounds' label in the report."""

    rounds: str
    seed: int
    near_chief: bool
    second: bool
    label: str


# In the order they run, each from the one before's last checkpoint.
DAGGER_STAGES = {
    "dagger": DaggerStage("dagger_rounds", seeds.first("dagger"), False, False, ""),
    "dagger_near_chief": DaggerStage("near_chief_rounds", seeds.first("dagger") + 70_000, True, False, "near-chief "),
    "second_dagger": DaggerStage("second_dagger_rounds", seeds.first("dagger") + 80_000, False, True, "second "),
    "second_dagger_near_chief": DaggerStage("second_near_chief_rounds", seeds.first("dagger") + 85_000, True, True,
                                            "second near-chief "),
}
STAGES = ("record", "train_ilsrd", "train_vanilla_bc", *DAGGER_STAGES, "lerobot_eval", "benchmark")
# The authority recipe's own settings, off (runs from before them resume without them).
AUTHORITY_OFF = {"dagger_randomize": None, "history_steps": 0, "history_encoding": "steps", "second_randomize": None,
                 "second_dagger_rounds": 0, "second_near_chief_rounds": 0, "authority_noise_estimate": False}
# The expert, plants and κ of each recipe (None: the recorder's, or the preset's, own default).
RECIPES = {
    "robust": {"expert": "mpc_privileged", "randomize": ["wide"], "dart_sigma": 0.0,
               "expert_keep_out_margin": 0.3, "expert_keep_out_flank_margin": 1.0, "aggregation_coeff": -0.5,
               "keep_out_features": False, "near_chief_rounds": 0, **AUTHORITY_OFF},
    "nominal": {"expert": "mpc", "randomize": None, "dart_sigma": 0.0,
                "expert_keep_out_margin": None, "expert_keep_out_flank_margin": None, "aggregation_coeff": None,
                "keep_out_features": False, "near_chief_rounds": 0, **AUTHORITY_OFF},
}
RECIPES["authority"] = {**RECIPES["robust"], "dagger_randomize": ["authority"], "history_steps": 50,
                        "history_encoding": "thrust_authority", "near_chief_rounds": 3,
                        "second_randomize": ["authority", "noise_scale=0:10"], "second_dagger_rounds": 2,
                        "second_near_chief_rounds": 1, "authority_noise_estimate": True}
# The near-chief rounds' settings, dropped from a run's settings without them (runs from before).
NEAR_CHIEF_SETTINGS = ("near_chief_rounds", "near_chief_rollouts", "near_chief", "near_chief_label_every")
UNSET = object()  # a recipe's flag not given on the command line


def stream(cmd: list, log: Path) -> int:
    """Run a stage's command with its output shown live and kept in `log`; returns its status."""
    print(f"$ {' '.join(str(c) for c in cmd)}\n  (log: {log})", flush=True)
    env = offline_env()
    with open(log, "wb") as f:
        proc = subprocess.Popen([str(c) for c in cmd], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env)
        try:
            while chunk := os.read(proc.stdout.fileno(), 4096):  # chunks, not lines: tqdm redraws with \r
                f.write(chunk)
                sys.stdout.buffer.write(chunk)
                sys.stdout.flush()
        except KeyboardInterrupt:
            proc.wait()  # the stage got the same Ctrl-C and saves what it can
            raise
        return proc.wait()


class Stages:
    """The demo's settings and each finished stage's wall time, in ``stages.json``."""

    def __init__(self, out: Path, settings: dict):
        self.path = out / STAGES_FILE
        saved = json.loads(self.path.read_text()) if self.path.is_file() else {"settings": settings, "done": {}}
        if saved["settings"] != settings:
            differ = sorted(k for k in settings if saved["settings"].get(k) != settings[k])
            sys.exit(f"demo: error: {out} holds a demo run with other " + ", ".join(
                f"--{k.replace('_', '-')} ({saved['settings'].get(k)} there, {settings[k]} now)" for k in differ)
                + "; use another --output-dir or remove it")
        self.state = saved
        self.out = out

    def run(self, name: str, cmd: list, reset: Path | None = None) -> None:
        """Run stage `name` unless it finished before; `reset` is an output a rerun must start without."""
        number = f"[{STAGES.index(name) + 1}/{len(STAGES)}] {name}"
        if name in self.state["done"]:
            print(f"{number}: done in an earlier run ({self.state['done'][name] / 60:.1f} min), skipped", flush=True)
            return
        print(f"\n{number}", flush=True)
        if reset is not None and reset.exists():
            shutil.rmtree(reset)  # an interrupted lerobot-train or lerobot-eval cannot continue into its dir
        t0 = time.perf_counter()
        if status := stream(cmd, self.out / f"{name}.log"):
            sys.exit(f"demo: stage {name} failed (status {status}); its output is above and in "
                     f"{self.out / f'{name}.log'}. Rerun the same command to resume.")
        self.state["done"][name] = time.perf_counter() - t0
        write_atomic(self.path, json.dumps(self.state, indent=1))

    @property
    def times(self) -> dict[str, float]:
        return dict(self.state["done"])


def train_command(preset: str, steps: int, dataset: Path, out: Path, args, policy: dict | None = None) -> list:
    return lerobot_train(REPO_ID, dataset, out, config_path=preset_path(preset), options={
        "steps": steps, "save_freq": steps, "seed": args.seed, "num_workers": args.num_workers,
        "job_name": f"demo_{preset}", **({"batch_size": args.batch_size} if args.batch_size else {}),
        **{f"policy.{k}": v for k, v in (policy or {}).items()}})


def dagger_rounds(out: Path) -> list[tuple[str, dict]]:
    """(name, dagger.json entry) of every DAgger round of the demo run in `out`: the first stage's
    from round 0, then each later stage's trained rounds, if it ran (its round 0 is the stage
    before's last checkpoint again)."""
    rounds = []
    for name, stage in DAGGER_STAGES.items():
        if (out / name / "dagger.json").is_file():
            rounds += [(f"{stage.label}{r['round']}", r) for r in json.loads((out / name / "dagger.json").read_text())["rounds"]
                       if r["round"] > 0 or name == "dagger"]
    return rounds


def stage_rollouts(args, stage: DaggerStage) -> int:
    return args.near_chief_rollouts if stage.near_chief else args.dagger_rollouts


def stage_plants(args, stage: DaggerStage) -> list[str] | None:
    """A DAgger stage's plant ranges: the second pass's own, else the first pass's (``--dagger-randomize``,
    else the recording's)."""
    first = args.dagger_randomize or args.randomize
    return (args.second_randomize or first) if stage.second else first


def dagger_command(args, dataset: Path, policy: Path, out: Path, name: str) -> list:
    """`ilsrd-dagger` for DAgger stage `name` from checkpoint `policy` into `out`; the first stage
    rolls out from ilsrd-dagger's own default seed."""
    stage, steps = DAGGER_STAGES[name], args.episode_steps
    sampling = (["--label-every", args.near_chief_label_every, "--near-chief", *args.near_chief] if stage.near_chief
                else ["--label-every", args.label_every])
    plants = stage_plants(args, stage)
    return command(
        "ilsrd-dagger", "--dataset-root", dataset, "--repo-id", REPO_ID, "--policy-path", policy, "--output-dir", out,
        "--rounds", getattr(args, stage.rounds), "--rollouts", stage_rollouts(args, stage), *sampling,
        "--rollout-steps", steps, "--segment-steps", args.segment_steps,
        "--train-steps", args.dagger_train_steps, "--batch-size", args.batch_size or 64,
        "--eval-episodes", args.validation_episodes, "--eval-steps", steps, "--decay-lr", args.dagger_decay_lr,
        *([] if name == "dagger" else ["--seed", stage.seed]), "--expert", args.expert,
        *(["--randomize", *plants] if plants else []), "--dart-sigma", args.dart_sigma,
        "--workers", args.workers, "--num-workers", args.num_workers)


def dagger_plants(args) -> str:
    """The plants DAgger's rounds were scored on, in words."""
    if args.dagger_randomize:
        first = f"plants drawn from the DAgger ranges ({' '.join(args.dagger_randomize)})"
    else:
        first = "plants drawn from the recording ranges" if args.randomize else "nominal plant"
    second = DAGGER_STAGES["second_dagger"]
    if args.second_dagger_rounds or args.second_near_chief_rounds:
        first += f"; the second pass's from {' '.join(stage_plants(args, second))}"
    return first


def write_report(out: Path, args, stages: Stages) -> str:
    dagger = dagger_rounds(out)
    ev = json.loads((out / "lerobot_eval" / "eval_info.json").read_text())["overall"]
    n_eval = int(ev["n_episodes"])
    k_eval = round(ev["pc_success"] / 100 * n_eval)
    lo, hi = wilson_interval(k_eval, n_eval)
    results = json.loads((out / "benchmark" / "results.json").read_text())
    ilsrd = results["summaries"]["heldout"].get("IL-SRD", {})
    times = stages.times
    test = f"{args.test_seed}–{args.test_seed + args.test_episodes - 1}"
    val = f"{seeds.first('validation')}–{seeds.first('validation') + args.validation_episodes - 1}"
    lines = [
        "# lerobot-ilsrd demo", "",
        f"Generated {datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC on {os.cpu_count()} CPU cores, training seed "
        f"{args.seed}. Settings: `{json.dumps(stages.state['settings'])}`.", "",
        "## Result", "",
        f"- **lerobot-eval** (final `ilsrd`, test seeds {test}, docked judged at the final state of "
        f"{args.episode_steps}-step episodes): **{k_eval}/{n_eval}** ({ev['pc_success']:.0f} %, 95 % Wilson interval "
        f"{lo:.0%}–{hi:.0%}); mean sum of rewards {ev['avg_sum_reward']:.1f}. Videos: `lerobot_eval/videos/`.",
    ]
    if ilsrd:
        blo, bhi = ilsrd["success_interval"]
        lines.append(f"- **ilsrd-benchmark** (same seeds): docked at the end {ilsrd['success_rate']:.0%} "
                     f"({blo:.0%}–{bhi:.0%}), docked at some step {ilsrd['docked_any_step_rate']:.0%}.")
    lines += ["", "## Stage wall times", "", "| stage | wall time (min) |", "|---|---|"]
    lines += [f"| {name} | {times[name] / 60:.1f} |" for name in STAGES if name in times]
    lines += [f"| **total** | **{sum(times.values()) / 60:.1f}** |", "",
              "Measured by the demo's own stage timer (stages run in earlier, interrupted invocations count with "
              "the time of the run that finished them).", "",
              f"## DAgger rounds (docked at the end, validation seeds {val}, "
              f"{dagger_plants(args)})", "",
              "| round | expert segments | docked | collisions with the chief | mean terminal position error (m) |",
              "|---|---|---|---|---|"]
    lines += [f"| {name} | {r.get('segments', '—')} | {r['success_rate']:.0%} | "
              f"{r.get('collisions', '—')}/{args.validation_episodes} | {r['ttp']:.3f} |"
              for name, r in dagger if "success_rate" in r]
    body = (out / "benchmark" / "report.md").read_text().replace("](fig_", "](benchmark/fig_")
    lines += ["", "## Benchmark (test seeds)", "", body.split("\n", 1)[1].strip()]
    text = "\n".join(lines) + "\n"
    write_atomic(out / "report.md", text)
    return text


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="demo", description=__doc__.split("\n\n")[0])
    p.add_argument("--output-dir", type=Path, default=Path("outputs/demo"))
    p.add_argument("--seed", type=int, default=1000, help="training seed (lerobot-train --seed)")
    p.add_argument("--recipe", choices=RECIPES, default="robust",
                   help="the expert, plants, κ, the keep-out features, the near-chief rounds, the history, its "
                        "noise estimate and the second DAgger pass (the fifteen flags below, each overriding it "
                        "when given)")
    p.add_argument("--expert", choices=EXPERTS, default=UNSET, help="the labeller, recording and DAgger (ilsrd-record)")
    p.add_argument("--randomize", nargs="+", default=UNSET, metavar="PRESET|KEY=LO:HI",
                   help="record and roll out DAgger on per-episode plants drawn from these ranges (ilsrd-record)")
    p.add_argument("--dart-sigma", type=float, default=UNSET, metavar="FRACTION",
                   help="DART noise on the expert's executed actions, recording and DAgger (ilsrd-record)")
    p.add_argument("--expert-keep-out-margin", type=float, default=UNSET, metavar="M",
                   help="the MPC expert's clearance beyond the chief's keep-out sphere, recording and DAgger "
                        "(ilsrd-record; None in the recipe: the MPC's 0.1 m)")
    p.add_argument("--expert-keep-out-flank-margin", type=float, default=UNSET, metavar="M",
                   help="the MPC expert's clearance on the chief's flank, recording and DAgger "
                        "(ilsrd-record; None in the recipe: the keep-out margin)")
    p.add_argument("--aggregation-coeff", type=float, default=UNSET, metavar="KAPPA",
                   help="ilsrd's temporal aggregation κ (lerobot-train --policy.aggregation_coeff; DAgger's rollouts "
                        "and the test stages fly the checkpoint's); None in the recipe: the preset's own")
    p.add_argument("--keep-out-features", action=argparse.BooleanOptionalAction, default=UNSET,
                   help="ilsrd's state embedding sees the gap to the chief's keep-out sphere, the closing speed and "
                        "the deceleration that stops at it (lerobot-train --policy.keep_out_features)")
    p.add_argument("--near-chief-rounds", type=int, default=UNSET, metavar="N",
                   help="DAgger rounds after the first ones that also label every STEPS-th state from which stopping "
                        "short of the chief's keep-out sphere takes more than BRAKING N/kg (ilsrd-dagger --near-chief); "
                        "0: none (make demo-robust: 2)")
    p.add_argument("--dagger-randomize", nargs="+", default=UNSET, metavar="PRESET|KEY=LO:HI",
                   help="DAgger's rollouts, labels and per-round score on plants drawn from these ranges instead "
                        "(ilsrd-dagger --randomize; unset: the recording's; the authority recipe: authority)")
    p.add_argument("--history-steps", type=int, default=UNSET, metavar="K",
                   help="ilsrd conditions on its last K steps (lerobot-train --policy.history_steps; 0: none)")
    p.add_argument("--history-encoding", choices=HISTORY_ENCODINGS, default=UNSET,
                   help="what of that window ilsrd sees (lerobot-train --policy.history_encoding)")
    p.add_argument("--authority-noise-estimate", action=argparse.BooleanOptionalAction, default=UNSET,
                   help="the authority estimate weighs its prior by the sensor noise the window shows "
                        "(lerobot-train --policy.authority_noise_estimate; needs an authority --history-encoding)")
    p.add_argument("--second-dagger-rounds", type=int, default=UNSET, metavar="N",
                   help="a second DAgger pass after the near-chief rounds: N rounds as the first ones' (0: none) ...")
    p.add_argument("--second-near-chief-rounds", type=int, default=UNSET, metavar="N",
                   help="... then N near-chief rounds (0: none)")
    p.add_argument("--second-randomize", nargs="+", default=UNSET, metavar="PRESET|KEY=LO:HI",
                   help="the second pass's plants (unset: the first pass's; the authority recipe: authority "
                        "noise_scale=0:10)")
    p.add_argument("--episodes", type=int, default=30, help="MPC demonstrations from the paper's starts")
    p.add_argument("--coverage-episodes", type=int, default=400, help="short coverage episodes")
    p.add_argument("--episode-steps", type=int, default=EPISODE_STEPS)
    p.add_argument("--coverage-steps", type=int, default=300)
    p.add_argument("--target-coverage", type=float, default=0.0,
                   help="fraction of coverage episodes starting near the port, nearly still (ilsrd-record)")
    p.add_argument("--ilsrd-steps", type=int, default=5000)
    p.add_argument("--bc-steps", type=int, default=1000)
    p.add_argument("--batch-size", type=int, default=None, help="override the presets' batch size")
    p.add_argument("--dagger-rounds", type=int, default=3)
    p.add_argument("--dagger-rollouts", type=int, default=20)
    p.add_argument("--label-every", type=int, default=50)
    p.add_argument("--segment-steps", type=int, default=50)
    p.add_argument("--dagger-train-steps", type=int, default=1500)
    p.add_argument("--dagger-decay-lr", type=float, default=1e-5,
                   help="DAgger fine-tunes decay the learning rate along a cosine to this (ilsrd-dagger --decay-lr)")
    p.add_argument("--near-chief-rollouts", type=int, default=200,
                   help="policy rollouts per near-chief round: fast approaches are rare, so many more than --dagger-rollouts")
    p.add_argument("--near-chief-label-every", type=int, default=500,
                   help="the near-chief rounds' every-k-th label (--label-every), sparse over their many rollouts")
    p.add_argument("--near-chief", type=float, nargs=2, default=[0.08, 5], metavar=("BRAKING", "STEPS"),
                   help="the near-chief rounds' extra labels (ilsrd-dagger --near-chief)")
    p.add_argument("--validation-episodes", type=int, default=20, help="DAgger's per-round score")
    p.add_argument("--test-episodes", type=int, default=20)
    p.add_argument("--test-seed", type=int, default=seeds.first("test"))
    p.add_argument("--workers", type=int, default=2,
                   help="expert processes (recording, DAgger labelling, the benchmark's MPC and PID episodes)")
    p.add_argument("--num-workers", type=int, default=0,
                   help="lerobot-train data-loading workers (0: in-process, both cores train; see column_cache)")
    args = p.parse_args(argv)
    for name, value in RECIPES[args.recipe].items():
        if getattr(args, name) is UNSET:
            setattr(args, name, value)
    for name in ("episode_steps", "coverage_steps", "ilsrd_steps", "bc_steps", "dagger_rounds", "dagger_rollouts",
                 "label_every", "near_chief_rollouts", "near_chief_label_every",
                 "segment_steps", "dagger_train_steps", "validation_episodes", "test_episodes", "workers"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    for name in ("seed", "episodes", "coverage_episodes", "num_workers", "near_chief_rounds", "history_steps",
                 "second_dagger_rounds", "second_near_chief_rounds"):
        if getattr(args, name) < 0:
            p.error(f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
    if args.authority_noise_estimate and args.history_encoding == "steps":
        p.error("--authority-noise-estimate weighs the authority estimate's prior: it needs --history-encoding "
                "authority or thrust_authority, got steps")
    if args.history_encoding != "steps" and not args.history_steps:
        p.error(f"--history-encoding {args.history_encoding} estimates from the window: it needs --history-steps >= 1, "
                f"got {args.history_steps}")
    for flag, items in (("--randomize", args.randomize), ("--dagger-randomize", args.dagger_randomize),
                        ("--second-randomize", args.second_randomize)):
        try:
            if items:
                parse_randomize(items)
        except ValueError as e:
            p.error(f"{flag}: {e}")
    if not 0 <= args.target_coverage <= 1:  # also refuses nan
        p.error(f"--target-coverage must be in [0, 1], got {args.target_coverage}")
    if not 0 <= args.dart_sigma < math.inf:  # also refuses nan
        p.error(f"--dart-sigma must be finite and >= 0, got {args.dart_sigma}")
    if args.aggregation_coeff is not None and not math.isfinite(args.aggregation_coeff):
        p.error(f"--aggregation-coeff must be a finite number, got {args.aggregation_coeff}")
    if not (math.isfinite(args.dagger_decay_lr) and args.dagger_decay_lr >= 0):
        p.error(f"--dagger-decay-lr must be finite and >= 0, got {args.dagger_decay_lr}")
    braking, every = args.near_chief
    if not (math.isfinite(braking) and braking > 0 and every >= 1 and every == int(every)):
        p.error(f"--near-chief needs BRAKING > 0 (N/kg) and an integer STEPS >= 1, got {braking:g} {every:g}")
    args.near_chief = [braking, int(every)]
    running = [stage for stage in DAGGER_STAGES.values() if getattr(args, stage.rounds)]
    ends = [*(stage.seed for stage in running[1:]), seeds.SEED_RANGES["dagger"].stop]
    for stage, end in zip(running, ends):
        rounds, rollouts = getattr(args, stage.rounds), stage_rollouts(args, stage)
        if (reach := stage.seed + ROUND_SEED_STRIDE * rounds + rollouts) > end:
            rollouts_flag = "--near-chief-rollouts" if stage.near_chief else "--dagger-rollouts"
            p.error(f"--{stage.rounds.replace('_', '-')} {rounds} with {rollouts_flag} {rollouts} reach rollout seed "
                    f"{reach}, into the next stage's (from {end}) or past the dagger range; use fewer")
    if args.batch_size is not None and args.batch_size < 1:
        p.error(f"--batch-size must be >= 1, got {args.batch_size}")
    try:
        seeds.check("test", args.test_seed, args.test_episodes, "--test-seed")
    except ValueError as e:
        p.error(str(e))
    args.output_dir = args.output_dir.resolve()
    return args


def run_settings(args: argparse.Namespace) -> dict:
    """The settings a run is resumed by: the recipe's values, not its name; those at the nominal
    recipe's values left out, as runs from before these flags (and recipes) wrote them."""
    settings = {k: v for k, v in vars(args).items() if k not in ("output_dir", "recipe")}
    for name, value in RECIPES["nominal"].items():
        if name != "expert" and settings[name] == value:
            del settings[name]
    if not (args.near_chief_rounds or args.second_near_chief_rounds):
        for name in NEAR_CHIEF_SETTINGS:
            settings.pop(name, None)
    return settings


def main(argv=None) -> None:
    args = parse_args(argv)
    out = args.output_dir
    out.mkdir(parents=True, exist_ok=True)
    stages = Stages(out, run_settings(args))
    dataset = out / "dataset"
    steps = args.episode_steps
    robust = [*(["--randomize", *args.randomize] if args.randomize else []), "--dart-sigma", args.dart_sigma]
    margin = [a for flag, value in (("--expert-keep-out-margin", args.expert_keep_out_margin),
                                    ("--expert-keep-out-flank-margin", args.expert_keep_out_flank_margin))
              if value is not None for a in (flag, value)]

    stages.run("record", command(
        "ilsrd-record", "--repo-id", REPO_ID, "--root", dataset, "--num-episodes", args.episodes,
        "--coverage-episodes", args.coverage_episodes, "--episode-steps", steps, "--coverage-steps",
        args.coverage_steps, "--target-coverage", args.target_coverage, "--workers", args.workers, "--expert", args.expert,
        *robust, *margin, *(["--resume"] if dataset.exists() else [])))
    # Vanilla BC is the paper's plain baseline: it learns from the demonstrations only, so it
    # trains before DAgger grows the dataset.
    policy = {**({} if args.aggregation_coeff is None else {"aggregation_coeff": args.aggregation_coeff}),
              **({"keep_out_features": True} if args.keep_out_features else {}),
              **({"history_steps": args.history_steps, "history_encoding": args.history_encoding}
                 if args.history_steps else {}),
              **({"authority_noise_estimate": True} if args.authority_noise_estimate else {})}
    stages.run("train_ilsrd", train_command("ilsrd_cpu", args.ilsrd_steps, dataset, out / "train_ilsrd", args, policy),
               reset=out / "train_ilsrd")
    stages.run("train_vanilla_bc", train_command("vanilla_bc_cpu", args.bc_steps, dataset, out / "train_vanilla_bc",
                                                 args), reset=out / "train_vanilla_bc")
    ilsrd = out / "train_ilsrd" / FINAL_CHECKPOINT
    for name, stage in DAGGER_STAGES.items():
        if getattr(args, stage.rounds):
            stages.run(name, dagger_command(args, dataset, ilsrd, out / name, name))
            ilsrd = final_checkpoint(out / name)
    bc = out / "train_vanilla_bc" / FINAL_CHECKPOINT
    stages.run("lerobot_eval", command(
        "lerobot-eval", f"--policy.path={ilsrd}", "--env.type=spacecraft_docking", f"--env.episode_length={steps}",
        "--env.success_at_end=true", f"--eval.n_episodes={args.test_episodes}",
        f"--eval.batch_size={min(args.test_episodes, 25)}",
        "--eval.use_async_envs=false", f"--seed={args.test_seed}", "--policy.device=cpu",
        f"--output_dir={out / 'lerobot_eval'}"), reset=out / "lerobot_eval")
    stages.run("benchmark", command(
        "ilsrd-benchmark", "--controllers", "mpc,pid,bc,ilsrd", "--checkpoint", f"bc={bc}", "--checkpoint",
        f"ilsrd={ilsrd}", "--protocols", "heldout", "--episodes", args.test_episodes, "--seed", args.test_seed,
        "--episode-steps", steps, "--workers", args.workers, "--output-dir", out / "benchmark"))
    print("\n" + write_report(out, args, stages))


if __name__ == "__main__":
    main()
