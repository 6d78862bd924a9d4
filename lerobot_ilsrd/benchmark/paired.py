"""`ilsrd-paired`: two controllers compared on the same episodes, from their evaluation folders.

Each folder holds an ``episodes.jsonl`` (an `ilsrd-ablation` run folder, an `ilsrd-benchmark`
or `ilsrd-sweep` output). ``--a`` and ``--b`` take equally many folders, paired in order (e.g.
the two training seeds of two recipes); within a pair, episodes are matched on what decides
their outcome apart from the controller: the env settings, the seed, the start and the length.
Per seed role (validation or test: a choice and a reported number are never pooled) and env
setting, the table gives each side's docked count and collisions with the chief, and
McNemar's exact test of docking over the matched pairs (`metrics.mcnemar`): ``better`` counts
the pairs B docked and A did not.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..dataset_tools import seeds
from ..dataset_tools.provenance import CorruptFileError
from ..envs import metrics
from .run import EPISODES_FILE, load_done


def episode_id(row: dict) -> str:
    """What makes two controllers' rows the same episode."""
    return json.dumps([row["env_kwargs"], row["seed"], row["initial_state"], row["episode_steps"]], sort_keys=True)


def evaluation_group(row: dict) -> tuple[str, str]:
    """(seed role, env settings as JSON): the rows a table pools, never validation with test."""
    return seeds.role_of(row["seed"]), json.dumps(row["env_kwargs"], sort_keys=True)


def rows_by_episode(folder: Path, controller: str | None) -> dict[str, dict]:
    """The folder's rows (of `controller` if given) by `episode_id`; ValueError if one episode has
    rows of several controllers or checkpoints there."""
    out = {}
    for row in load_done(folder).values():
        if controller is not None and row["controller"] != controller:
            continue
        key = episode_id(row)
        if key in out and (out[key]["controller"], out[key]["checkpoint"]) != (row["controller"], row["checkpoint"]):
            raise ValueError(f"{folder}: seed {row['seed']} has rows of several controllers or checkpoints "
                             f"({out[key]['controller']} {out[key]['checkpoint']}, {row['controller']} "
                             f"{row['checkpoint']}); pass --controller or a folder of one checkpoint")
        out[key] = row
    return out


def compare(a: list[Path], b: list[Path],
            controllers: tuple[str | None, str | None] = (None, None)) -> dict[tuple[str, str], dict]:
    """{(seed role, env settings as JSON): {pairs, a/b docked, a/b collisions, better, worse, p}}
    over the matched episodes of each folder pair."""
    outcomes: dict[tuple[str, str], tuple[list, list]] = {}
    for fa, fb in zip(a, b):
        ra, rb = rows_by_episode(fa, controllers[0]), rows_by_episode(fb, controllers[1])
        for key in sorted(ra.keys() & rb.keys()):
            side_a, side_b = outcomes.setdefault(evaluation_group(ra[key]), ([], []))
            side_a.append(ra[key]["metrics"])
            side_b.append(rb[key]["metrics"])
    out = {}
    for setting, (ma, mb) in outcomes.items():
        test = metrics.mcnemar([m["success"] for m in ma], [m["success"] for m in mb])
        out[setting] = {"pairs": len(ma), "a_docked": sum(m["success"] for m in ma),
                        "b_docked": sum(m["success"] for m in mb),
                        "a_collisions": sum(bool(m["collided"]) for m in ma),
                        "b_collisions": sum(bool(m["collided"]) for m in mb), **test}
    return out


def table(results: dict[tuple[str, str], dict], names: tuple[str, str]) -> str:
    a, b = names
    lines = [f"| seeds | env settings | pairs | {a}: docked (collisions) | {b}: docked (collisions) | "
             f"{b} better, worse | McNemar p |", "|---|---|---|---|---|---|---|"]
    for (role, setting), r in sorted(results.items()):
        lines.append(f"| {role} | `{setting}` | {r['pairs']} | {r['a_docked']} ({r['a_collisions']}) | "
                     f"{r['b_docked']} ({r['b_collisions']}) | {r['better']}, {r['worse']} | {r['p']:.2g} |")
    return "\n".join(lines)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="ilsrd-paired", description=__doc__.split("\n\n")[0])
    p.add_argument("--a", type=Path, nargs="+", required=True, help="evaluation folders of controller A")
    p.add_argument("--b", type=Path, nargs="+", required=True, help="as many folders of controller B, paired in order")
    p.add_argument("--names", nargs=2, default=("A", "B"), metavar=("A", "B"), help="the two columns' names")
    p.add_argument("--controllers", nargs=2, default=(None, None), metavar=("A", "B"),
                   help="only these controllers' rows (e.g. mpc ilsrd in one benchmark folder)")
    args = p.parse_args(argv)
    if len(args.a) != len(args.b):
        p.error(f"--a and --b need as many folders, got {len(args.a)} and {len(args.b)}")
    for folder in (*args.a, *args.b):
        if not (folder / EPISODES_FILE).is_file():
            p.error(f"{folder} holds no {EPISODES_FILE}")
    try:
        results = compare(args.a, args.b, tuple(args.controllers))
    except (ValueError, CorruptFileError) as e:
        sys.exit(f"ilsrd-paired: error: {e}")
    if not results:
        sys.exit("ilsrd-paired: error: no episode of --a matches one of --b (other seeds, settings or lengths)")
    print(table(results, tuple(args.names)))


if __name__ == "__main__":
    main()
