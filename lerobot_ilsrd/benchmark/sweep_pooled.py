"""`ilsrd-sweep` rows pooled over training runs: one table and one figure per sweep, with every
controller the reader compares side by side, from the sweep folders each run wrote.

```bash
python -m lerobot_ilsrd.benchmark.sweep_pooled --output-dir OUT \
    --row "MPC (nominal model)=SWEEPS/mpc:mpc" --row "IL-SRD=SWEEPS/ilsrd_1000,SWEEPS/ilsrd_2000" \
    --row "IL-SRD robust=SWEEPS/robust_1000,SWEEPS/robust_2000" --compare "IL-SRD robust=IL-SRD"
```

A row is ``NAME=RUN[:CONTROLLER],...``: the named controller's episodes in each run (one a
training run; the controller may be left out where a run holds one). A run is a folder, or
``FOLDER+FOLDER...``: one training run's sweeps flown at different levels (e.g. a widened sweep,
then levels past it), read as one. Every run must hold the same sweeps and levels, and every
folder the same seeds and episode length (its ``sweep.json``), every episode of each point once,
or the tool says which is missing; the nominal level joins each sweep where every
run holds it (one env shared by all sweeps). ``--compare B=A`` pairs B's runs with A's in
order, episode by episode (`paired.episode_id`), and adds McNemar's exact test of docking at each
point. Writes ``pooled.md`` (a table per sweep: docked pooled with its 95 % interval, per run, the
collisions with the chief, ATTP and ATRP), ``pooled.json`` and ``fig_<sweep>.png`` (`sweep.plot`).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

from ..dataset_tools.provenance import CorruptFileError, write_atomic
from ..envs import metrics
from ..output_dir import create_output_dir
from .paired import rows_by_episode
from .sweep import SWEEPS, Sweep, plot, point_summary

SETTINGS_FILE = "sweep.json"
SHARED_SETTINGS = ("episodes", "seed", "episode_steps")


class Run(tuple):
    """One training run's sweep folders (a tuple of Paths), named as given: ``A`` or ``A+B``."""

    def __str__(self) -> str:
        return "+".join(map(str, self))


def parse_row(spec: str) -> tuple[str, list[tuple[Run, str | None]]]:
    """``NAME=RUN[:CONTROLLER],...`` (a run: ``FOLDER[+FOLDER...]``) → (name, [(run, controller or
    None)]); ValueError naming the bad spec."""
    name, sep, runs = spec.partition("=")
    if not sep or not name.strip() or not runs.strip():
        raise ValueError(f"--row must be NAME=FOLDER[+FOLDER...][:CONTROLLER],..., got {spec!r}")
    out = []
    for item in runs.split(","):
        folders, _, controller = item.partition(":")
        out.append((Run(Path(f) for f in folders.split("+")), controller or None))
    return name.strip(), out


def read_settings(folder: Path) -> dict:
    """The sweep settings a folder's points were flown with (its ``sweep.json``)."""
    path = folder / SETTINGS_FILE
    if not path.is_file():
        raise ValueError(f"{folder} holds no {SETTINGS_FILE} (not an ilsrd-sweep output folder)")
    try:
        settings = json.loads(path.read_text())["settings"]
    except (json.JSONDecodeError, KeyError) as e:
        raise ValueError(f"{path}: not an ilsrd-sweep settings file ({e})") from None
    return {k: settings[k] for k in (*SHARED_SETTINGS, "sweeps")}


def check_shared(settings: dict, where, first: dict, first_where, keys) -> None:
    """ValueError naming `where` if its `settings` differ from `first`'s (at `first_where`) in any of `keys`."""
    for key in keys:
        if settings[key] != first[key]:
            raise ValueError(f"{where}: {key} {settings[key]} differs from {first_where}'s {first[key]}")


def read_run(run: Run, controller: str | None) -> tuple[dict, dict[str, dict]]:
    """(settings with each sweep's levels over the run's folders, the run's rows by episode id);
    ValueError if two of its folders hold the same episode."""
    settings, sweeps, episodes, seen = None, {}, {}, {}
    for folder in run:
        s = read_settings(folder)
        if settings is None:
            settings, first = s, folder
        check_shared(s, folder, settings, first, SHARED_SETTINGS)
        for name, levels in s["sweeps"].items():
            sweeps[name] = sorted({*sweeps.get(name, ()), *levels})
        for key, row in rows_by_episode(folder, controller).items():
            if key in seen:
                raise ValueError(f"{run}: seed {row['seed']} at {json.dumps(row['env_kwargs'])} is in both "
                                 f"{seen[key]} and {folder}")
            seen[key], episodes[key] = folder, row
    return {**settings, "sweeps": sweeps}, episodes


def point_rows(episodes: dict[str, dict], sweep: Sweep, level: float, seeds: range, steps: int) -> dict[str, dict]:
    """The rows of one sweep point (that level's env, those seeds and length) by episode id."""
    env_kwargs = json.loads(json.dumps(sweep.protocol(level, ()).env_kwargs))
    return {k: r for k, r in episodes.items()
            if r["env_kwargs"] == env_kwargs and r["seed"] in seeds and r["episode_steps"] == steps}


def pool(rows: dict[str, list[tuple[Run, str | None]]], compare: dict[str, str]) -> tuple[dict, dict]:
    """(shared settings, {sweep: {row: {level: summary}}}): each row's points pooled over its
    runs, with each run's docked count and, for a compared row, McNemar against its pair."""
    settings, episodes = None, {}
    for name, row_runs in rows.items():
        for run, controller in row_runs:
            s, episodes[name, run, controller] = read_run(run, controller)
            if settings is None:
                settings, first = s, run
            check_shared(s, run, settings, first, ("sweeps", *SHARED_SETTINGS))
    seeds = range(settings["seed"], settings["seed"] + settings["episodes"])
    steps = settings["episode_steps"]
    levels = {}
    for sweep_name, flown in settings["sweeps"].items():
        sweep = SWEEPS[sweep_name]
        # The nominal env is one point shared by every sweep: drawn in each where every run holds it.
        shared = all(len(point_rows(e, sweep, sweep.nominal, seeds, steps)) == len(seeds) for e in episodes.values())
        levels[sweep_name] = sorted({*flown, sweep.nominal}) if shared else list(flown)
    runs, out = {}, {}
    for sweep_name, sweep_levels in levels.items():
        for name, row_runs in rows.items():
            for level in sweep_levels:
                per_run = []
                for run, controller in row_runs:
                    point = point_rows(episodes[name, run, controller], SWEEPS[sweep_name], level, seeds, steps)
                    if len(point) != len(seeds):
                        raise ValueError(f"{run}: {len(point)} of the {len(seeds)} episodes of "
                                         f"{controller or 'its controller'} at {sweep_name} = {level:g}")
                    per_run.append(point)
                runs[sweep_name, name, level] = per_run
                summary = point_summary([r for p in per_run for r in p.values()])
                summary["docked_per_run"] = [sum(r["metrics"]["success"] for r in p.values()) for p in per_run]
                out.setdefault(sweep_name, {}).setdefault(name, {})[level] = summary
    for b, a in compare.items():
        for (sweep_name, name, level), per_run_b in runs.items():
            if name == b:
                pairs = [(ra[key]["metrics"]["success"], rb[key]["metrics"]["success"])
                         for ra, rb in zip(runs[sweep_name, a, level], per_run_b) for key in ra.keys() & rb.keys()]
                out[sweep_name][b][level]["paired"] = {"against": a, "pairs": len(pairs), **metrics.mcnemar(
                    [x for x, _ in pairs], [y for _, y in pairs])}
    return {**settings, "sweeps": levels}, out


def table(sweep: Sweep, summaries: dict[str, dict[float, dict]]) -> str:
    lines = [f"| {sweep.label} | controller | docked, pooled [95 % CI] | docked per run | collisions | ATTP | ATRP | "
             "paired: better, worse (McNemar p) |", "|---|---|---|---|---|---|---|---|"]
    levels = next(iter(summaries.values())).keys()
    for level in levels:
        for label, points in summaries.items():
            p = points[level]
            lo, hi = p["success_interval"]
            runs = ", ".join(f"{d}/{p['episodes'] // len(p['docked_per_run'])}" for d in p["docked_per_run"])
            paired = p.get("paired")
            cell = (f"vs {paired['against']}: {paired['better']}, {paired['worse']} (p = {paired['p']:.2g})"
                    if paired else "")
            lines.append(f"| {level:g}{' (nominal)' if level == sweep.nominal else ''} | {label} | "
                         f"{p['docked']}/{p['episodes']} [{lo:.0%}, {hi:.0%}] | {runs} | "
                         f"{p['collisions']}/{p['episodes']} | {p['attp']:.3g} | {p['atrp']:.3g} | {cell} |")
    return "\n".join(lines)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m lerobot_ilsrd.benchmark.sweep_pooled",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--row", action="append", required=True, metavar="NAME=FOLDER[+FOLDER...][:CONTROLLER],...",
                   help="a table row: that controller's episodes in these sweep folders (one a training run; "
                        "A+B: one run's sweeps at different levels, read as one)")
    p.add_argument("--compare", action="append", default=[], metavar="B=A",
                   help="pair row B's runs with row A's in order and test docking (McNemar)")
    p.add_argument("--output-dir", type=Path, required=True)
    args = p.parse_args(argv)
    try:
        rows = dict(parse_row(spec) for spec in args.row)
        compare = {}
        for spec in args.compare:
            b, sep, a = spec.partition("=")
            if not sep or b not in rows or a not in rows:
                raise ValueError(f"--compare must be B=A with two --row names ({', '.join(rows)}), got {spec!r}")
            if len(rows[a]) != len(rows[b]):
                raise ValueError(f"--compare {spec}: {b} has {len(rows[b])} runs, {a} {len(rows[a])}")
            compare[b] = a
        settings, pooled = pool(rows, compare)
    except (ValueError, CorruptFileError) as e:
        p.exit(2, f"{p.prog}: error: {e}\n")
    out = create_output_dir(args.output_dir, p.prog)
    runs = {name: [f"{run}{':' + c if c else ''}" for run, c in row_runs] for name, row_runs in rows.items()}
    sections = [f"# Sweeps pooled over training runs\n\n{settings['episodes']} episodes per level and run, seeds "
                f"{settings['seed']}-{settings['seed'] + settings['episodes'] - 1}, {settings['episode_steps']} steps; "
                f"docked judged at the final state. Rows: `{json.dumps(runs)}`.\n"]
    runs_per_row = {len(row_runs) for row_runs in rows.values()}
    for sweep_name, summaries in pooled.items():
        sweep = replace(SWEEPS[sweep_name], levels=tuple(settings["sweeps"][sweep_name]))
        plot(sweep, summaries, out / f"fig_{sweep_name}.png",
             f"{sweep_name}: {settings['episodes']} episodes per point and run "
             f"({'/'.join(str(n) for n in sorted(runs_per_row))} runs a row)")
        sections.append(f"## `{sweep_name}`\n\n{table(sweep, summaries)}\n\n![{sweep_name}](fig_{sweep_name}.png)\n")
    text = "\n".join(sections)
    write_atomic(out / "pooled.md", text)
    write_atomic(out / "pooled.json", json.dumps(
        {"settings": settings, "rows": runs, "compare": compare,
         "summaries": {s: {n: {f"{lv:g}": v for lv, v in pts.items()} for n, pts in rows_.items()}
                       for s, rows_ in pooled.items()}}, indent=1))
    print(text)
    print(f"\nwritten: {out / 'pooled.md'}", file=sys.stderr)


if __name__ == "__main__":
    main()
