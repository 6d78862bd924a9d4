"""The paper's evaluation metrics (IL-SRD §4.1) from one episode's states and actions.

Inputs are the true states s_0 … s_T (T+1, 13) and, where available, the applied actions
a_0 … a_{T−1} (T, 6), a_t acting from s_t to s_{t+1}. Quaternion sign is never counted as
error: attitudes are compared with α(q, q̂) = 2·arccos|Re(q ⊗ q̂⁻¹)|.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import dynamics as dyn

CS_WINDOW = 20


@dataclass(frozen=True)
class DockingTask:
    """What the metrics compare against: target pose, tolerances and the nominal plant."""

    target_position: np.ndarray
    target_quaternion: np.ndarray
    tolerances: tuple[float, float, float, float]  # m, m/s, rad, rad/s
    mass: float  # kg, turns thrust acceleration (N/kg) into force (N)
    params: dyn.PlantParams  # nominal model, for inverse dynamics
    dt: float

    @classmethod
    def from_env(cls, env) -> "DockingTask":
        e = env.unwrapped
        return cls(e.target_position, e.target_quaternion, e.tolerances, e.mass, e.nominal_params, e.dt)


def error_terms(states: np.ndarray, task: DockingTask) -> np.ndarray:
    """Per-state (‖r − r̂‖, ‖v‖, α(q, q̂), ‖ω‖), shape (T+1, 4)."""
    s = np.asarray(states, dtype=float)
    return np.stack([
        np.linalg.norm(s[:, :3] - task.target_position, axis=1),
        np.linalg.norm(s[:, 3:6], axis=1),
        dyn.attitude_error_angle(s[:, 6:10], task.target_quaternion),
        np.linalg.norm(s[:, 10:13], axis=1),
    ], axis=1)


def docked_mask(states: np.ndarray, task: DockingTask) -> np.ndarray:
    """True where every error term is within its docking tolerance."""
    return np.all(error_terms(states, task) <= np.asarray(task.tolerances), axis=1)


def convergence_step(states: np.ndarray, tolerance: float = 0.05, window: int = CS_WINDOW) -> int | None:
    """CS: "the step which leads the start of a consecutive 20 steps that has the minimum mean
    error compared to the final state, to ensure that there will be no aggressive changes for
    the following steps" (paper §4.1).

    Reading chosen (the literal arg-min is always the last window, which holds the final state
    itself): the error of s_t to the final state is ‖Δr‖ + ‖Δv‖ + α(q_t, q_T) + ‖Δω‖, and CS
    is the first t whose window [t, t + 20) has mean error ≤ `tolerance` (default 0.05, the
    docking position tolerance). It measures when the episode settles, wherever it settles —
    so a policy converging to a wrong state gets a small CS, as Vanilla BC does in Table 2.
    None if no window qualifies.
    """
    means = _window_errors_to_final(states, window)
    if means is None:
        return None
    hits = np.flatnonzero(means <= tolerance)
    return int(hits[0]) if hits.size else None


def convergence_step_argmin(states: np.ndarray, window: int = CS_WINDOW) -> int | None:
    """CS read literally: the first t whose window [t, t + 20) has the minimum mean error to the
    final state (same error as `convergence_step`). On a trajectory that still moves by any amount
    at its end, that is T − 19, the window ending at the final state; only an exactly constant
    tail gives its first step. Reported beside the project's reading so the two can be compared."""
    means = _window_errors_to_final(states, window)
    return None if means is None else int(np.argmin(means))


def _window_errors_to_final(states: np.ndarray, window: int) -> np.ndarray | None:
    """Mean over each window [t, t + window) of ‖Δr‖ + ‖Δv‖ + α(q_t, q_T) + ‖Δω‖ to the final
    state, one value per start t (None if the episode is shorter than a window)."""
    s = np.asarray(states, dtype=float)
    if len(s) < window:
        return None
    final = s[-1]
    err = (np.linalg.norm(s[:, :3] - final[:3], axis=1) + np.linalg.norm(s[:, 3:6] - final[3:6], axis=1)
           + dyn.attitude_error_angle(s[:, 6:10], final[6:10]) + np.linalg.norm(s[:, 10:13] - final[10:13], axis=1))
    return np.convolve(err, np.ones(window) / window, mode="valid")


def rotation_increments(states: np.ndarray) -> np.ndarray:
    """Δθ_t (rad, body axes of s_t): rotation vector of q_t⁻¹ ⊗ q_{t+1}, shape (T, 3)."""
    q = np.asarray(states, dtype=float)[:, 6:10]
    dq = np.stack(dyn.quat_mul(tuple(dyn.quat_conj(tuple(q[:-1].T))), tuple(q[1:].T)), axis=1)
    dq *= np.where(dq[:, :1] < 0, -1.0, 1.0)  # shortest rotation: q and −q are the same
    vec_norm = np.linalg.norm(dq[:, 1:], axis=1)
    angle = 2.0 * np.arctan2(vec_norm, dq[:, 0])
    scale = np.where(vec_norm > 1e-12, angle / np.maximum(vec_norm, 1e-300), 2.0)
    return dq[:, 1:] * scale[:, None]


def energy(states: np.ndarray, thrust_acc: np.ndarray, torque: np.ndarray, task: DockingTask,
           start: int = 0) -> tuple[float, float]:
    """Work of thrust and torque (J), paper §4.1:
    W_F = Σ_t ‖F_t ⊙ (r_{t+1} − r_t)‖₁ with F = m·f, and W_τ = Σ_t ‖τ_t ⊙ Δθ_t‖₁.

    thrust_acc (N/kg, LVLH) and torque (N·m, body) are aligned with states[start:]: row k acts
    from s_{start+k} to s_{start+k+1}.
    """
    s = np.asarray(states, dtype=float)
    k = len(thrust_acc)
    dr = s[start + 1:start + 1 + k, :3] - s[start:start + k, :3]
    dtheta = rotation_increments(s[start:start + k + 1])
    w_f = float(np.abs(task.mass * np.asarray(thrust_acc) * dr).sum())
    w_t = float(np.abs(np.asarray(torque) * dtheta).sum())
    return w_f, w_t


def episode_metrics(states: np.ndarray, actions: np.ndarray | None, task: DockingTask,
                    cs_tolerance: float = 0.05) -> dict:
    """All per-episode metrics as a flat dict of floats (None where undefined).

    * ``cs``: convergence step (see `convergence_step`); ``cs_argmin``: the paper's sentence read
      literally (`convergence_step_argmin`).
    * ``sec``: stepwise energy consumption (W_F + W_τ) / T, J per step — "SEC is computed based
      on the episode length". From the applied actions when given, else (and always as
      ``sec_inverse_dynamics``) from central-difference inverse dynamics, as the paper does for
      state-predicting policies.
    * ``ttp`` = ‖r_T − r̂‖ + ‖v_T‖ (m + m/s), ``trp`` = α(q_T, q̂)² + ‖ω_T‖ (rad² + rad/s):
      terminal translational and rotational precision; their episode means are ATTP and ATRP.
    * ``esr``: episodic stepwise reward, (1/T) Σ_{t=1..T} −(‖r_t − r̂‖ + ‖v_t‖ + α² + ‖ω_t‖).
    * ``success``: docked (all four tolerances) at the final state; ``dock_step``: first step
      docked (None if never); ``time_to_dock_s`` = dock_step · dt.
    """
    s = np.asarray(states, dtype=float)
    if s.ndim != 2 or s.shape[1] != dyn.STATE_DIM or len(s) < 2:
        raise ValueError(f"states must have shape (T+1 >= 2, 13), got {s.shape}")
    if not np.all(np.isfinite(s)):
        raise ValueError("states contain NaN or inf")
    T = len(s) - 1
    terms = error_terms(s, task)
    out: dict = {"steps": T, "cs": convergence_step(s, cs_tolerance), "cs_argmin": convergence_step_argmin(s)}
    if len(s) >= 3:
        thrust, torque = dyn.inverse_dynamics(s, task.dt, task.params)
        w_f, w_t = energy(s, thrust, torque, task, start=1)
        out.update(sec_inverse_dynamics=(w_f + w_t) / T, work_thrust_inverse_dynamics=w_f,
                   work_torque_inverse_dynamics=w_t)
    else:
        out.update(sec_inverse_dynamics=None, work_thrust_inverse_dynamics=None, work_torque_inverse_dynamics=None)
    if actions is not None:
        a = np.asarray(actions, dtype=float)
        if a.shape != (T, dyn.ACTION_DIM):
            raise ValueError(f"actions must have shape ({T}, 6) to match states, got {a.shape}")
        w_f, w_t = energy(s, a[:, :3], a[:, 3:], task)
        out.update(sec=(w_f + w_t) / T, work_thrust=w_f, work_torque=w_t)
    else:
        out.update(sec=out["sec_inverse_dynamics"], work_thrust=out["work_thrust_inverse_dynamics"],
                   work_torque=out["work_torque_inverse_dynamics"])
    final = terms[-1]
    out["ttp"] = float(final[0] + final[1])
    out["trp"] = float(final[2] ** 2 + final[3])
    out["esr"] = float(-(terms[1:, 0] + terms[1:, 1] + terms[1:, 2] ** 2 + terms[1:, 3]).mean())
    docked = np.all(terms <= np.asarray(task.tolerances), axis=1)
    out["success"] = bool(docked[-1])
    first = np.flatnonzero(docked)
    out["dock_step"] = int(first[0]) if first.size else None
    out["time_to_dock_s"] = out["dock_step"] * task.dt if first.size else None
    return out


def summarize(episodes: list[dict]) -> dict:
    """Mean, std and count of each metric over episodes (undefined values left out):
    ATTP = mean ttp, ATRP = mean trp; ``success_rate`` is the fraction of episodes docked at
    their final state, with its 95 % Wilson ``success_interval``; ``docked_any_step_rate`` the
    fraction docked at some step (lerobot-eval's reading)."""
    keys = [k for k in episodes[0] if k != "success"] if episodes else []
    out = {}
    for k in keys:
        vals = [float(e[k]) for e in episodes if e.get(k) is not None]
        out[k] = {"mean": float(np.mean(vals)) if vals else math.nan,
                  "std": float(np.std(vals)) if vals else math.nan, "n": len(vals)}
    out["success_rate"] = float(np.mean([e["success"] for e in episodes])) if episodes else math.nan
    out["success_interval"] = wilson_interval(sum(bool(e["success"]) for e in episodes), len(episodes))
    out["docked_any_step_rate"] = float(np.mean([e["dock_step"] is not None for e in episodes])) \
        if episodes else math.nan
    return out


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval of a success rate (95 % by default); (nan, nan) for n = 0."""
    if n == 0:
        return (math.nan, math.nan)
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def mcnemar(a: list[bool], b: list[bool]) -> dict:
    """Paired comparison of two controllers' outcomes on the same episodes (`a[i]`, `b[i]`: docked
    on episode i): ``better`` (b docked, a did not), ``worse`` (a docked, b did not) and the exact
    two-sided McNemar p-value, the binomial test of ``better`` among the discordant pairs."""
    if len(a) != len(b):
        raise ValueError(f"paired outcomes need the same episodes, got {len(a)} and {len(b)}")
    better = sum(bool(y) and not x for x, y in zip(a, b))
    worse = sum(bool(x) and not y for x, y in zip(a, b))
    n, k = better + worse, min(better, worse)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2 ** n
    return {"better": better, "worse": worse, "p": min(1.0, 2 * tail)}
