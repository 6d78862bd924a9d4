"""Where the collisions with the chief happen, from evaluation folders' saved trajectories.

`python -m lerobot_ilsrd.benchmark.collisions FOLDER...` (an `ilsrd-ablation` run folder, an
`ilsrd-benchmark` or `ilsrd-sweep` output): per seed role and env setting, the collisions split
into those *at the port* (the deputy had come within `NEAR_PORT` of the docking port, then
overshot into the chief) and those *on the way in* (it never got that close: its path cut through
the keep-out sphere), the angle between the collision point and the port's direction from the
chief's centre (0°: under the port; 180°: the far side), the speed it was closing on the chief
at `CLOSING_RANGE` from its centre (how late it braked), the hardest braking commanded inside
that range in the colliding episodes and in the others (how much of its authority it used), and
the starts that collide in more than one folder.
"""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path

import numpy as np

from ..envs.task import TASK
from .paired import evaluation_group
from .run import load_done

NEAR_PORT = 0.3  # m from the docking port
CLOSING_RANGE = 5.0  # m from the chief's centre


def collision_site(states: np.ndarray, port=TASK.target_position) -> dict:
    """A crashed episode's states (T+1, 13): whether it came within `NEAR_PORT` of the port first,
    the collision point's angle (deg) from the port's direction, and the closing speed (m/s,
    −v·r/‖r‖) at its first state within `CLOSING_RANGE` of the chief's centre."""
    r, port = states[:, :3], np.asarray(port, dtype=float)
    hit = r[-1]
    cos = hit @ port / (np.linalg.norm(hit) * np.linalg.norm(port))
    distance = np.linalg.norm(r, axis=1)
    t = int(np.argmax(distance < CLOSING_RANGE))
    return {"at_port": bool(np.linalg.norm(r - port, axis=1).min() < NEAR_PORT),
            "angle_deg": float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))),
            "closing_speed": float(closing_speed(states[t:t + 1])[0])}


def braking(states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """Commanded thrust along r̂, away from the chief's centre (N/kg), per step: states (T, 13) and
    their LVLH actions (T, 6)."""
    r = states[:, :3]
    return (actions[:, :3] * r).sum(axis=1) / np.linalg.norm(r, axis=1)


def closing_speed(states: np.ndarray) -> np.ndarray:
    """−v·r/‖r‖ (m/s), per state (T, 13): positive while closing on the chief's centre."""
    r = states[:, :3]
    return -(r * states[:, 3:6]).sum(axis=1) / np.linalg.norm(r, axis=1)


def stopping_deceleration(states: np.ndarray, keep_out_radius: float = TASK.keep_out_radius) -> np.ndarray:
    """max(c, 0)²/(2·g) (N/kg), per state (T, 13): the constant deceleration along r̂ that stops the
    closing speed c (`closing_speed`) within the gap g = ‖r‖ − R to the chief's keep-out sphere
    (g floored at 1 mm); the physical counterpart of the policy's `keep_out_features`."""
    gap = np.maximum(np.linalg.norm(states[:, :3], axis=1) - keep_out_radius, 1e-3)
    return np.maximum(closing_speed(states), 0.0) ** 2 / (2.0 * gap)


def peak_braking(states: np.ndarray, actions: np.ndarray) -> float | None:
    """The largest `braking` of an episode's actions (T, 6) over its steps within `CLOSING_RANGE`
    of the chief's centre while closing on it (states (T+1, 13)); None if there are none."""
    s = states[:-1]
    closing = (np.linalg.norm(s[:, :3], axis=1) < CLOSING_RANGE) & (closing_speed(s) > 0)
    if not closing.any():
        return None
    return float(braking(s, actions)[closing].max())


def _median_max(values: list[float], digits: int) -> list[float]:
    return [round(float(np.median(values)), digits), round(max(values), digits)] if values else []


def collisions(folders: list[Path]) -> dict[tuple[str, str], dict]:
    """{(seed role, env settings as JSON): {episodes, collisions, at_port, on_the_way_in,
    angle_deg (quartiles), closing_speed (m/s at `CLOSING_RANGE`: median and max), peak_braking
    ({"collisions", "others"}: `peak_braking`'s median and max, N/kg), repeated_starts (seeds
    that collide in more than one folder)}}."""
    groups: dict[tuple[str, str], dict] = {}
    for folder in folders:
        for row in load_done(folder).values():
            g = groups.setdefault(evaluation_group(row), {"episodes": 0, "sites": [], "seeds": Counter(),
                                                          "braking": {"collisions": [], "others": []}})
            g["episodes"] += 1
            trajectory = np.load(folder / row["trajectory"])
            states, collided = trajectory["states"], row["metrics"]["collided"]  # each npz read decompresses
            if (braking := peak_braking(states, trajectory["actions"])) is not None:
                g["braking"]["collisions" if collided else "others"].append(braking)
            if collided:
                g["sites"].append(collision_site(states))
                g["seeds"][row["seed"]] += 1
    out = {}
    for key, g in groups.items():
        angles, closing = [s["angle_deg"] for s in g["sites"]], [s["closing_speed"] for s in g["sites"]]
        near = sum(s["at_port"] for s in g["sites"])
        out[key] = {"episodes": g["episodes"], "collisions": len(g["sites"]), "at_port": near,
                    "on_the_way_in": len(g["sites"]) - near,
                    "angle_deg": np.percentile(angles, [0, 25, 50, 75, 100]).round(0).tolist() if angles else [],
                    "closing_speed": _median_max(closing, 2),
                    "peak_braking": {k: _median_max(v, 3) for k, v in g["braking"].items()},
                    "repeated_starts": sorted(s for s, n in g["seeds"].items() if n > 1)}
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m lerobot_ilsrd.benchmark.collisions", description=__doc__.split("\n\n")[0])
    p.add_argument("folders", type=Path, nargs="+", help="evaluation folders (each with an episodes.jsonl)")
    args = p.parse_args(argv)
    for folder in args.folders:
        if not (folder / "episodes.jsonl").is_file():
            p.error(f"{folder} holds no episodes.jsonl")
    print("| seeds | env settings | episodes | collisions | at the port | on the way in | "
          f"angle from the port axis, min/25/50/75/max % (deg) | closing speed at {CLOSING_RANGE:g} m, median/max (m/s) | "
          f"peak braking commanded within {CLOSING_RANGE:g} m, median/max (N/kg): collisions; the others | "
          "starts colliding in > 1 folder |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for (role, setting), c in sorted(collisions(args.folders).items()):
        print(f"| {role} | `{setting}` | {c['episodes']} | {c['collisions']} | {c['at_port']} | {c['on_the_way_in']} | "
              f"{', '.join(f'{a:.0f}' for a in c['angle_deg']) or '—'} | "
              f"{', '.join(f'{v:.2f}' for v in c['closing_speed']) or '—'} | "
              + "; ".join(", ".join(f"{v:.3f}" for v in c["peak_braking"][k]) or "—" for k in ("collisions", "others"))
              + f" | {len(c['repeated_starts'])} |")


if __name__ == "__main__":
    main()
