"""`ilsrd-sweep`: where each controller breaks — docking rate and terminal precision against one
disturbance at a time, closed loop through the physics (the paper's Table 3, widened).

| sweep | level | true plant / sensor (env kwargs; the nominal level is the nominal env) |
|---|---|---|
| ``noise`` | k × `protocols.SENSOR_NOISE_STD` | ``obs_noise_std`` = k·σ (1 cm, 1 mm/s, 5e-4, 5e-4 rad/s at k = 1) |
| ``mass`` | f | ``mass_factor`` = ``inertia_factor`` = f: true mass and inertia / nominal |
| ``thrust_gain`` | g | ``thrust_gain`` = g on every axis |
| ``misalignment`` | degrees | ``thrust_misalignment_deg``: thrusters turned about body (1, 1, 1)/√3 |

The controllers know only the nominal model, except ``mpc_privileged`` (the oracle: the MPC
planning on each level's true plant). ``--wide`` widens the levels to where the nominal MPC degrades. Every level runs the same held-out episodes (test
seeds by default; paired across levels and controllers). Writes into ``--output-dir``:
``sweep.md`` (a table per sweep), ``sweep.json`` (the summaries), ``fig_<sweep>.png`` (docked
rate with its 95 % interval and ATTP against the level, one line per controller), and the
benchmark's ``episodes.jsonl`` and trajectories, under the benchmark's episode keys: a rerun
resumes, the nominal level is computed once for all sweeps, and an ``ilsrd-benchmark``
heldout run in the same folder (same seeds and steps) is reused. ``--safety-filter none,asif``
adds a row per controller flown behind the env's run-time assurance ("<controller> + ASIF").
``--backend ray`` runs each point's episodes as Ray tasks (one episode, or one ``--batch-size``
batch of a learned policy, a task; its checkpoint shipped through Ray's object store), at most
``--workers`` at a time.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

from .. import parallel
from ..dataset_tools import seeds
from ..dataset_tools.provenance import CorruptFileError, checkpoint_digest, write_atomic
from ..envs import metrics
from ..envs.task import EPISODE_STEPS
from ..output_dir import create_output_dir
from .protocols import HELDOUT_SEED, SENSOR_NOISE_STD, Episode, Protocol, with_safety_filter
from .report import safety_cells
from .run import add_controller_arguments, comma_list, evaluate, load_done, resolve_controllers, row_label


@dataclass(frozen=True)
class Sweep:
    label: str  # the x axis
    levels: tuple[float, ...]
    nominal: float
    env_kwargs: Callable[[float], dict]

    def protocol(self, level: float, episodes: tuple[Episode, ...]) -> Protocol:
        """The held-out episodes on this level's env (the nominal level: the nominal env, so its
        episodes are shared with every sweep and with the benchmark's heldout protocol)."""
        return Protocol("heldout", episodes, {} if level == self.nominal else self.env_kwargs(level))


SWEEPS = {
    "noise": Sweep("sensor noise (multiple of the default σ)", (0.0, 1.0, 3.0, 10.0, 30.0), 0.0,
                   lambda k: {"obs_noise_std": [k * s for s in SENSOR_NOISE_STD]}),
    "mass": Sweep("true mass and inertia / nominal", (0.7, 0.85, 1.0, 1.15, 1.3), 1.0,
                  lambda f: {"mass_factor": f, "inertia_factor": f}),
    "thrust_gain": Sweep("thrust gain (realised / commanded)", (0.7, 0.85, 1.0, 1.15, 1.3), 1.0,
                         lambda g: {"thrust_gain": g}),
    "misalignment": Sweep("thruster misalignment (deg, body axis (1,1,1)/√3)", (0.0, 5.0, 10.0, 20.0, 30.0), 0.0,
                          lambda deg: {"thrust_misalignment_deg": deg}),
}


# `--wide`: out to where the nominal MPC degrades (issue 21): mass and inertia 0.5-2, thrust gain
# down to 0.4, misalignment to 60°; the noise sweep's own levels already reach 30×.
WIDE_LEVELS = {"noise": SWEEPS["noise"].levels, "mass": (0.5, 0.7, 0.85, 1.0, 1.15, 1.3, 1.5, 2.0),
               "thrust_gain": (0.4, 0.55, 0.7, 0.85, 1.0, 1.15, 1.3),
               "misalignment": (0.0, 5.0, 10.0, 20.0, 30.0, 45.0, 60.0)}


def point_summary(rows: list[dict]) -> dict:
    """Docked count, rate and 95 % interval, collisions, ATTP and ATRP (mean ± std) and the
    safety filter's cells (`report.safety_cells`) of one level's episodes."""
    episodes = [r["metrics"] for r in rows]
    s = metrics.summarize(episodes)
    collisions, edited, backups = safety_cells(episodes)
    return {"episodes": len(rows), "docked": round(s["success_rate"] * len(rows)), "success_rate": s["success_rate"],
            "success_interval": s["success_interval"], "collisions": sum(bool(e["collided"]) for e in episodes),
            "attp": s["ttp"]["mean"], "attp_std": s["ttp"]["std"], "atrp": s["trp"]["mean"], "atrp_std": s["trp"]["std"],
            "filter_edited": edited, "filter_backups": int(backups)}


def table(sweep: Sweep, summaries: dict[str, dict[float, dict]]) -> str:
    """One row per level and controller: docked k/n [95 % CI], collisions, ATTP / ATRP means and
    what the safety filter did."""
    lines = [f"| {sweep.label} | controller | docked [95 % CI] | collisions | ATTP | ATRP | filter: edited steps | "
             "filter: backup steps |", "|---|---|---|---|---|---|---|---|"]
    for level in sweep.levels:
        for label, points in summaries.items():
            p = points[level]
            lo, hi = p["success_interval"]
            lines.append(f"| {level:g}{' (nominal)' if level == sweep.nominal else ''} | {label} | "
                         f"{p['docked']}/{p['episodes']} [{lo:.0%}, {hi:.0%}] | {p['collisions']}/{p['episodes']} | "
                         f"{p['attp']:.3g} | {p['atrp']:.3g} | {p['filter_edited']} | {p['filter_backups']} |")
    return "\n".join(lines)


def plot(sweep: Sweep, summaries: dict[str, dict[float, dict]], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_rate, ax_ttp) = plt.subplots(1, 2, figsize=(11, 4))
    x = list(sweep.levels)
    for label, points in summaries.items():
        p = [points[level] for level in x]
        line, = ax_rate.plot(x, [q["success_rate"] for q in p], marker="o", label=label)
        ax_rate.fill_between(x, [q["success_interval"][0] for q in p], [q["success_interval"][1] for q in p],
                             color=line.get_color(), alpha=0.15)
        ax_ttp.plot(x, [q["attp"] for q in p], marker="o", label=label)
    ax_rate.set(xlabel=sweep.label, ylabel="docked at the final state", ylim=(-0.03, 1.03))
    ax_ttp.set(xlabel=sweep.label, ylabel="ATTP (m + m/s), log scale", yscale="log")
    positive = [v for v in x if v > 0]
    spread = min(x) >= 0 and positive and max(x) / min(positive) >= 10  # levels spanning decades from 0
    for ax in (ax_rate, ax_ttp):
        if spread:
            ax.set_xscale("symlog", linthresh=min(positive))
            ax.set_xlim(-0.1 * min(positive), 1.1 * max(x))
        ax.set_xticks(x, [f"{v:g}" for v in x])
        ax.axvline(sweep.nominal, color="grey", lw=0.8, ls=":")
        ax.grid(alpha=0.3)
    ax_rate.legend()
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def parse_levels(items: list[str]) -> dict[str, tuple[float, ...]]:
    """`--levels SWEEP=v1,v2,...` → {sweep: levels} (ValueError naming the bad item)."""
    out = {}
    for item in items:
        name, sep, values = item.partition("=")
        if not sep or name not in SWEEPS:
            raise ValueError(f"--levels must be SWEEP=v1,v2,... with SWEEP in {','.join(SWEEPS)}, got {item!r}")
        try:
            levels = tuple(float(v) for v in values.split(","))
        except ValueError:
            raise ValueError(f"--levels {name}: levels must be numbers, got {values!r}") from None
        if len(set(levels)) != len(levels):
            raise ValueError(f"--levels {name}: repeated level in {values!r}")
        out[name] = levels
    return out


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="ilsrd-sweep", description=__doc__.split("\n\n")[0])
    add_controller_arguments(p)
    p.add_argument("--sweeps", default=",".join(SWEEPS), help=f"comma list of {','.join(SWEEPS)}")
    p.add_argument("--levels", action="append", default=[], metavar="SWEEP=V1,V2,...",
                   help="replace a sweep's levels (defaults: " + "; ".join(
                       f"{n} {','.join(f'{v:g}' for v in s.levels)}" for n, s in SWEEPS.items()) + ")")
    p.add_argument("--wide", action="store_true",
                   help="the widened levels (" + "; ".join(f"{n} {','.join(f'{v:g}' for v in v_)}"
                                                            for n, v_ in WIDE_LEVELS.items()) + "); --levels still wins")
    p.add_argument("--episodes", type=int, default=20, help="held-out episodes per level and controller")
    p.add_argument("--seed", type=int, default=HELDOUT_SEED, help="first seed (test range; validation for choices)")
    p.add_argument("--episode-steps", type=int, default=EPISODE_STEPS)
    p.add_argument("--batch-size", type=int, default=25, help="envs stepped together for learned policies")
    p.add_argument("--workers", type=int, default=1,
                   help="processes for controllers that act on one env at a time; with --backend ray, tasks at once")
    parallel.add_arguments(p, "the episodes (of a learned policy: its batches)")
    p.add_argument("--output-dir", type=Path, default=Path("outputs/sweep"))
    args = p.parse_args(argv)
    parallel.check_arguments(p, args)
    resolve_controllers(p, args)
    args.sweeps = comma_list(p, args.sweeps, "sweep", SWEEPS)
    for name in ("episodes", "episode_steps", "batch_size", "workers"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    try:
        levels = {**(WIDE_LEVELS if args.wide else {}), **parse_levels(args.levels)}
        seeds.check("validation" if seeds.role_of(args.seed) == "validation" else "test", args.seed, args.episodes)
    except ValueError as e:
        p.error(str(e))
    args.sweep_defs = {}
    for name in args.sweeps:
        sweep = SWEEPS[name]
        if name in levels:
            sweep = replace(sweep, levels=levels[name])
            try:  # the env's own checks name the bad value (e.g. a negative gain)
                for level in sweep.levels:
                    sweep.protocol(level, ()).make_env(2).close()
            except ValueError as e:
                p.error(f"--levels {name}: {e}")
        args.sweep_defs[name] = sweep
    return args


def main(argv=None) -> None:
    import torch

    import lerobot_ilsrd  # noqa: F401

    torch.set_num_threads(1)
    args = parse_args(argv)
    try:
        run(args)
    except (parallel.WorkerLost, parallel.BackendUnavailable) as e:
        sys.exit(f"ilsrd-sweep: error: {e}; the finished episodes are saved, rerun the same command to resume")


def run(args: argparse.Namespace) -> None:
    """Every sweep's points into ``args.output_dir``, then sweep.md, sweep.json and the figures."""
    out = args.output_dir
    create_output_dir(out, "ilsrd-sweep")
    try:
        done = load_done(out)
    except CorruptFileError as e:
        sys.exit(f"ilsrd-sweep: error: {e}")
    episodes = tuple(Episode(i, args.seed + i) for i in range(args.episodes))
    record = {"controllers": args.controllers, "safety_filters": args.safety_filters, "sweeps": {n: list(s.levels) for n, s in args.sweep_defs.items()},
              "episodes": args.episodes, "seed": args.seed, "episode_steps": args.episode_steps,
              "checkpoints": {k: {"path": str(v), "digest": checkpoint_digest(v)} for k, v in args.checkpoints.items()}}
    sections = [f"# Robustness sweeps\n\nGenerated {datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC: "
                f"{args.episodes} episodes per level and controller, seeds {args.seed}-{args.seed + args.episodes - 1}, "
                f"{args.episode_steps} steps; docked judged at the final state. Settings: `{json.dumps(record)}`.\n"]
    results = {}
    for name, sweep in args.sweep_defs.items():
        summaries = {}
        for controller, mode in ((c, m) for m in args.safety_filters for c in args.controllers):
            label = row_label(controller, mode)
            summaries[label] = {}
            for level in sweep.levels:
                protocol = with_safety_filter(sweep.protocol(level, episodes), mode)
                print(f"[sweep] {name} = {level:g}: {label}", file=sys.stderr, flush=True)
                rows = evaluate(controller, args.checkpoints.get(controller), protocol, out, args.episode_steps,
                                args.batch_size, done, args.workers, args.backend, args.ray_address)
                summaries[label][level] = point_summary(rows)
        plot(sweep, summaries, out / f"fig_{name}.png", f"{name}: {args.episodes} episodes per point")
        sections.append(f"## `{name}`\n\n{table(sweep, summaries)}\n\n![{name}](fig_{name}.png)\n")
        results[name] = {label: {f"{level:g}": p for level, p in points.items()} for label, points in summaries.items()}
    text = "\n".join(sections)
    write_atomic(out / "sweep.md", text)
    write_atomic(out / "sweep.json", json.dumps({"settings": record, "summaries": results}, indent=1))
    print(text)
    print(f"\nwritten: {out / 'sweep.md'}", file=sys.stderr)


if __name__ == "__main__":
    main()
