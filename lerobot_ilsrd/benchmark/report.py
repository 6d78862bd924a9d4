"""Tables in the paper's layout and error plots in the style of its Fig. 4/5."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..envs import metrics
from ..envs.dynamics import STATE_NAMES

COLUMNS = (("cs", "CS", "{:.1f}"), ("cs_argmin", "CS argmin", "{:.1f}"), ("sec", "SEC (J/step)", "{:.3f}"),
           ("sec_inverse_dynamics", "SEC inv. dyn.", "{:.3f}"), ("ttp", "ATTP", "{:.3f}"),
           ("trp", "ATRP", "{:.3f}"), ("esr", "ESR", "{:.3f}"), ("time_to_dock_s", "time to dock (s)", "{:.1f}"))

# The paper's Table 2 (nominal) for reference: mean ± std of CS, SEC, ATTP, ATRP, ESR.
PAPER_TABLE2 = {
    "PID": ("2403.6 ± 71.0", "1.287 ± 0.122", "2.051 ± 0.463", "0.011 ± 0.003", "-0.304 ± 0.494"),
    "SAC": ("NA", "19.026 ± 0.088", "190.969 ± 0.279", "5.118 ± 3.114", "-1.810 ± 0.552"),
    "D4PG": ("NA", "24.820 ± 2.073", "116.233 ± 55.537", "9.128 ± 3.050", "-1.158 ± 0.647"),
    "Vanilla BC": ("84.6 ± 35.7", "0.194 ± 0.125", "39.134 ± 5.532", "5.708 ± 3.027", "-1.401 ± 0.097"),
    "MPC": ("2304.4 ± 103.5", "5.274 ± 0.425", "0", "0", "-0.266 ± 0.339"),
    "IL-SRD": ("2152.2 ± 80.0", "4.166 ± 0.269", "1.229 ± 0.185", "0", "-0.266 ± 0.309"),
}


def cell(summary: dict, key: str, fmt: str) -> str:
    s = summary[key]
    if not s["n"]:
        return "NA"
    text = f"{fmt.format(s['mean'])} ± {fmt.format(s['std'])}"
    return text if s["n"] == summary["steps"]["n"] else f"{text} (n={s['n']})"


def safety_cells(episodes: list[dict]) -> tuple[str, str, str]:
    """Collisions with the chief (k/n), the safety filter's edited steps as a share of all steps
    with their mean per episode, and its backup steps in all (from `ilsrd-benchmark` metrics)."""
    steps = sum(e["steps"] for e in episodes)
    edits = sum(e.get("filter_interventions", 0) for e in episodes)
    share = f"{edits / steps:.2%} ({edits / len(episodes):.1f}/ep.)" if steps else "NA"
    return (f"{sum(bool(e.get('collided')) for e in episodes)}/{len(episodes)}", share,
            str(sum(e.get("filter_backups", 0) for e in episodes)))


def table(rows: dict[str, list[dict]]) -> str:
    """Markdown table: one row per controller label, mean ± std over its episodes, then the
    docking rates, collisions and what the safety filter did."""
    head = ("| Metrics | " + " | ".join(c[1] for c in COLUMNS)
            + " | docked at the end [95 % CI] | docked at any step | collisions | filter: edited steps | "
              "filter: backup steps |")
    lines = [head, "|" + "---|" * (len(COLUMNS) + 6)]
    for label, episodes in rows.items():
        s = metrics.summarize(episodes)
        lo, hi = s["success_interval"]
        lines.append(f"| {label} | " + " | ".join(cell(s, k, f) for k, _, f in COLUMNS)
                     + f" | {s['success_rate']:.0%} [{lo:.0%}, {hi:.0%}] ({len(episodes)} ep.) "
                     f"| {s['docked_any_step_rate']:.0%} | " + " | ".join(safety_cells(episodes)) + " |")
    return "\n".join(lines)


def paper_table() -> str:
    lines = ["| Metrics (paper, Table 2) | CS | SEC | ATTP | ATRP | ESR |", "|---|---|---|---|---|---|"]
    lines += [f"| {k} | " + " | ".join(v) + " |" for k, v in PAPER_TABLE2.items()]
    return "\n".join(lines)


def plot_errors(trajectories: dict[str, np.ndarray], target: np.ndarray, dt: float, path: Path, title: str) -> None:
    """13 panels — position, velocity, quaternion and rate errors over time — one line per
    controller (quaternions shown in the hemisphere of the target, since q ≡ −q)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(4, 4, figsize=(16, 12), sharex=True)
    units = ["m"] * 3 + ["m/s"] * 3 + [""] * 4 + ["rad/s"] * 3
    for label, states in trajectories.items():
        err = states - target
        sign = np.where((states[:, 6:10] @ target[6:10]) < 0, -1.0, 1.0)
        err[:, 6:10] = states[:, 6:10] * sign[:, None] - target[6:10]
        t = np.arange(len(states)) * dt
        for i in range(13):
            axes.flat[i].plot(t, err[:, i], lw=1.0, label=label)
    for i, ax in enumerate(axes.flat):
        if i >= 13:
            ax.axis("off")
            continue
        ax.set_title(f"({chr(97 + i)}) error in {STATE_NAMES[i]}" + (f" [{units[i]}]" if units[i] else ""), fontsize=9)
        ax.grid(alpha=0.3)
        if i >= 9:
            ax.set_xlabel("time (s)")
    axes.flat[0].legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
