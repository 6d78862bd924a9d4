"""`make demo-seeds`: the demo once per training seed, and the rates and times side by side.

Runs ``python -m lerobot_ilsrd.workflows.demo --seed S --output-dir <output-dir>/seed_S`` for each seed,
one after the other (each resumable, as the demo is), passing every other flag on to the demo,
then writes ``<output-dir>/summary.md``: per seed, the test-seed docking rate under lerobot-eval
and ilsrd-benchmark (final state, 95 % Wilson interval), the validation rate after every DAgger
round (the near-chief rounds' too) and the demo's own stage wall times. A benchmark run, not a
test: each seed is a full demo.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from datetime import datetime, timezone
from pathlib import Path

from ..dataset_tools.provenance import write_atomic
from ..envs.metrics import wilson_interval
from .demo import dagger_rounds


def seed_row(out: Path, seed: int) -> str:
    stages = json.loads((out / "stages.json").read_text())["done"]
    ev = json.loads((out / "lerobot_eval" / "eval_info.json").read_text())["overall"]
    n = int(ev["n_episodes"])
    k = round(ev["pc_success"] / 100 * n)
    lo, hi = wilson_interval(k, n)
    results = json.loads((out / "benchmark" / "results.json").read_text())
    bench = results["summaries"]["heldout"]["IL-SRD"]
    n_b = sum(r["controller"] == "ilsrd" for r in results["episodes"])
    blo, bhi = bench["success_interval"]
    rounds = [r for _, r in dagger_rounds(out) if "success_rate" in r]
    val = " → ".join(f"{r['success_rate']:.0%}" for r in rounds)
    times = " / ".join(f"{stages[s] / 60:.1f}" for s in stages)
    return (f"| {seed} | {k}/{n} [{lo:.0%}, {hi:.0%}] | {bench['success_rate']:.0%} of {n_b} [{blo:.0%}, {bhi:.0%}] "
            f"| {val} | {sum(stages.values()) / 60:.1f} | {times} |")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="reproduce", description=__doc__.split("\n\n")[0],
                                epilog="Other flags are passed to the demo (see python -m lerobot_ilsrd.workflows.demo --help).")
    p.add_argument("--seeds", type=int, nargs="+", default=[1000, 2000, 3000], help="training seeds")
    p.add_argument("--output-dir", type=Path, default=Path("outputs/demo_seeds"))
    args, demo_flags = p.parse_known_args(argv)
    if "--seed" in demo_flags or any(f.startswith("--seed=") for f in demo_flags):
        p.error("give training seeds with --seeds, not --seed")
    out = args.output_dir.resolve()
    out.mkdir(parents=True, exist_ok=True)
    for seed in args.seeds:
        print(f"\n=== training seed {seed} ===", flush=True)
        cmd = [sys.executable, "-m", "lerobot_ilsrd.workflows.demo", "--seed", str(seed), "--output-dir",
               str(out / f"seed_{seed}"), *demo_flags]
        if status := subprocess.call(cmd):
            sys.exit(f"reproduce: the demo for seed {seed} failed (status {status}); rerun to resume")
    lines = [f"# The demo over training seeds\n\nGenerated {datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC; demo "
             f"flags `{' '.join(demo_flags) or '(defaults)'}`. Docked judged at the final state; test seeds.\n",
             "| training seed | lerobot-eval docked [95 % CI] | ilsrd-benchmark docked [95 % CI] | DAgger rounds "
             "(validation) | total (min) | stage times (min) |", "|---|---|---|---|---|---|"]
    lines += [seed_row(out / f"seed_{s}", s) for s in args.seeds]
    text = "\n".join(lines) + "\n"
    write_atomic(out / "summary.md", text)
    print("\n" + text)


if __name__ == "__main__":
    main()
