"""MPC expert for `SpacecraftDocking-v0` (IL-SRD §3.2), built with CasADi on `envs.dynamics`.

Cost (the paper's): Σ_k h_k (eₖᵀ Q eₖ + uₖᵀ R uₖ) + e_Nᵀ P e_N with
e = [r − r̂ (m), v (m/s), vec(q̂⁻¹ ⊗ q), ω (rad/s)] and u = [f (N/kg, LVLH), τ (N·m, body)],
box constraints on f and τ, prediction horizon N_p intervals and control horizon N_c (the
control of block N_c − 1 is held to the end of the horizon). Stage costs are weighted by the
interval length h_k (s), so Q and R are cost rates per second, independent of the grid.

Design (why it is fast enough to run every 0.1 s step):

* **Split.** In `dynamics` the thrust acts in LVLH, so the translation (CW, linear) does not
  depend on the attitude and the attitude (quaternion + Euler) does not depend on the
  translation; with a block-diagonal Q, R, P the coupled 13-state problem separates exactly
  into two problems. The constructor checks this independence on the CasADi graph of
  `dynamics.rk4_step`. (A coupled 13-state NMPC with IPOPT took ~75 ms per solve here.)
* **Translation: condensed QP.** The interval maps are obtained from `dynamics.rk4_step` by
  `casadi.jacobian` (exact: the CW step is affine) and composed over the env's 0.1 s
  substeps, so the prediction equals the nominal plant. Condensing over the controls gives a
  QP in 3·N_c thrusts with a constant Hessian (built once); only the gradient, one block of
  rows and the bounds depend on the measured state; it is solved (DAQP, a dual active-set
  method, by default) through zero-copy buffers. Constraints besides the thrust box: the keep-out sphere as
  the tangent half-space aₖᵀrₖ ≥ ρ at each node, aₖ being the direction of that node in the
  previous plan (a convex inner approximation; re-linearised every step it slides the plan
  around the sphere, so starts behind the chief go round it), softened by one slack with an
  exact L1 + quadratic penalty; and a per-axis speed cap |vᵢ| ≤ v_max at each node, relaxed
  to what braking at half thrust reaches when the current speed is above it, so the QP is
  always feasible.
* **Attitude: Gauss-Newton SQP (real-time iteration).** Single shooting over the torques with
  `dynamics.rk4_step` on CasADi SX (expanded); one function returns the stacked weighted
  residuals and their Jacobian, and each SQP iteration solves the convex box-constrained QP
  min ½ΔᵀJᵀJΔ + (Jᵀr)ᵀΔ (qrqp by default). Warm start: the previous plan shifted by the
  time elapsed.
  ``sqp_iterations`` = 1 (default) is the real-time iteration scheme: with a warm start one
  Gauss-Newton step per 0.1 s suffices, including detumbling from |ω| ≈ 1.7 rad/s with the
  torque saturated and 180° slews.
* **Grid.** Both problems re-solve at every env step; their first interval is one env step
  (0.1 s, exactly what is applied, so the prediction matches the plant with no hold
  mismatch), the following ones are coarse (translation 1 s, attitude 0.5 s) to reach far
  with few variables: 30 intervals ≈ 29 s for the translation, 15 ≈ 7 s for the attitude.

The attitude cost uses the vector part of q̂⁻¹ ⊗ q, whose quadratic form is the same for q
and −q; the measured q is also moved to the hemisphere of q̂ before solving, so q and −q give
identical actions. (Exactly 180° from q̂ with ω = 0 is a stationary point of this cost;
rounding, any rate or noise leaves it.)

A failed subproblem (solver status not successful, non-finite result or an exception) never
raises: that subsystem applies its previous plan at the elapsed time (with no plan, or once
it has run out: zero thrust / the rate-damping torque τ = −Jω·1 s⁻¹) and `solver_failures`
is incremented.

The model is the plant it is built from: the env's nominal one (`MPCExpert.from_env(env)`),
or a privileged expert's true plant (`from_env(env, plant=info["plant"])`; `PrivilegedMPC`
takes each episode's own). A privileged model's thrust gain and misalignment enter the
translation QP as a change of variables (`_TranslationQP.set_thrust_map`), its inertia the
attitude SQP as an input of the residual function; the nominal expert is unchanged by either.

Measured on the 2-core development CPU, 20 seeds of the env's start distribution: all 20
dock (steps 1003 / 1174 / 1462, min / median / max, of 2,500) and stay docked; `act` takes
1.1 ms median, 1.9 ms p95 (`solve_times`).
"""

from __future__ import annotations

import hashlib
import math
import os
import shutil
import subprocess
import tempfile
import time
import warnings
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Sequence

import casadi as ca
import numpy as np

from ..envs import dynamics
from ..envs.task import TASK

_QUIET_QP = {
    "qrqp": {"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False},
    "osqp": {"osqp": {"verbose": False}, "error_on_fail": False},
    "qpoases": {"printLevel": "none", "error_on_fail": False},
}


@dataclass(frozen=True)
class MPCConfig:
    """Tuning of `MPCExpert` (defaults in the fields); weights are diagonals or full matrices.

    Q: stage weight per second on e = [r − r̂ (m), v (m/s), vec(q̂⁻¹⊗q) (-), ω (rad/s)] (12);
       default 1, 100, 10, 1 per group of three.
    R: control weight per second on u = [f (N/kg), τ (N·m)] (6), positive definite; default
       400 (thrust), 0.01 (torque). With these the unconstrained translation loop is
       overdamped (poles ≈ −0.1 and −0.5 s⁻¹: no overshoot towards the chief) and the
       attitude reaches its tolerances 15-26 s after the env's start states.
    P: terminal weight on e (12), or None: the discrete LQR cost-to-go (Riccati iteration) of
       each subsystem linearised at the target on its coarse interval.
    Q, R and P must not couple translation (first 6 / 3 entries) with attitude.
    trans_horizon / trans_control_horizon: N_p / N_c of the translation QP (intervals).
    trans_interval: length (s) of the translation intervals after the first (a multiple of dt;
       the first interval is always one env step).
    att_horizon / att_control_horizon / att_interval: the same for the attitude SQP.
    att_rk4_substeps: `dynamics.rk4_step` steps per coarse attitude interval (the first
       interval is one RK4 step of dt, identical to the plant's integration).
    trans_solver, att_solver: CasADi conic plugin names ("daqp", "qrqp", "qpoases", "osqp" …)
       for the translation QP and the attitude SQP subproblems; *_solver_options are passed to
       `casadi.conic` (they update quiet defaults), e.g. {"max_iter": 50} for qrqp or
       {"daqp": {"iter_limit": 500}} for DAQP.
    sqp_iterations: Gauss-Newton SQP iterations per step for the attitude (1 = real-time
       iteration).
    compile_residual: evaluate the attitude residuals and their Jacobian from C code compiled
       once per machine (`compiled`) instead of CasADi's SX virtual machine: the same numbers,
       about 8× faster (1.3 → 0.17 ms here; the whole `act` 3.1 → ~1.9 ms).
    cold_start_iterations: iterations of the first solve after `reset()` (no plan to warm
       start from), stopped early once the step is below 1e-4 N·m: one Gauss-Newton step from
       zero torque is far from the optimum (from a tumbling start it gave [−3.5, 8, −6] N·m
       against [8, −2.2, −8] converged), and DAgger labels segments that start cold.
    max_speed: per-axis speed cap (m/s) on the planned translation nodes (default 1).
    keep_out_margin: the planned nodes keep ‖r‖ ≥ keep_out_radius + margin (m, default 0.1).
    keep_out_flank_margin: if given, the margin (m) on the chief's flank instead: a node more
       than 2·approach_cone_deg from the port's direction r̂/|r̂| keeps this margin, one within
       approach_cone_deg keeps keep_out_margin, and the margin goes linearly with the angle in
       between (a wide berth round the chief, the close one only in the approach corridor).
    approach_cone_deg: half-angle (deg) of that approach corridor (default 30).
    approach_brake: if given (N/kg), a braking gate: each planned node's closing speed towards the
       chief's centre stays ≤ approach_speed + √(2·approach_brake·(‖r‖ − its keep-out radius)),
       the speed from which braking at approach_brake stops at the berth, so the plan keeps
       thrust in reserve on the way in (None: no gate, the expert brakes as late as its cost
       lets it). A node is allowed what braking at half thrust reaches from the current speed
       if that is higher, so the rows are always feasible.
    approach_speed: the gate's speed at the berth (m/s, default 0.05).
    slack_weight: L1 and quadratic penalty on the keep-out slack (m, m²).
    """

    Q: Sequence[float] | np.ndarray = (1.0, 1.0, 1.0, 100.0, 100.0, 100.0,
                                       10.0, 10.0, 10.0, 1.0, 1.0, 1.0)
    R: Sequence[float] | np.ndarray = (400.0, 400.0, 400.0, 0.01, 0.01, 0.01)
    P: Sequence[float] | np.ndarray | None = None
    trans_horizon: int = 30
    trans_control_horizon: int = 30
    trans_interval: float = 1.0
    att_horizon: int = 15
    att_control_horizon: int = 15
    att_interval: float = 0.5
    att_rk4_substeps: int = 1
    trans_solver: str = "daqp"
    trans_solver_options: dict = field(default_factory=dict)
    att_solver: str = "qrqp"
    att_solver_options: dict = field(default_factory=dict)
    sqp_iterations: int = 1
    cold_start_iterations: int = 30
    compile_residual: bool = True
    max_speed: float = 1.0
    keep_out_margin: float = 0.1
    keep_out_flank_margin: float | None = None
    approach_cone_deg: float = 30.0
    approach_brake: float | None = None
    approach_speed: float = 0.05
    slack_weight: float = 1e6


def _weight(name: str, value, size: int) -> np.ndarray:
    """A symmetric PSD size×size matrix from a diagonal sequence or a matrix."""
    W = np.asarray(value, dtype=float)
    if W.ndim == 1:
        W = np.diag(W)
    if W.shape != (size, size) or not np.all(np.isfinite(W)) or not np.allclose(W, W.T):
        raise ValueError(f"{name} must be {size} numbers or a symmetric {size}x{size} matrix")
    if np.linalg.eigvalsh(W).min() < -1e-12:
        raise ValueError(f"{name} must be positive semi-definite")
    return W


def _split(name: str, W: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The translation and attitude blocks of W, which must not be coupled."""
    if np.any(W[:k, k:] != 0):
        raise ValueError(f"{name} couples translation and attitude; the split MPC needs it block-diagonal")
    return W[:k, :k], W[k:, k:]


def _sqrtm(W: np.ndarray) -> np.ndarray:
    """L with LᵀL = W for a PSD W."""
    lam, V = np.linalg.eigh(W)
    return (V * np.sqrt(np.clip(lam, 0.0, None))) @ V.T


def _riccati(A, B, Q, R, iterations: int = 100_000, tol: float = 1e-10) -> np.ndarray:
    """Cost-to-go P of the discrete LQR x⁺ = Ax + Bu, Σ xᵀQx + uᵀRu (fixed-point iteration)."""
    P = Q.copy()
    for _ in range(iterations):
        BtP = B.T @ P
        P_new = Q + A.T @ P @ A - A.T @ P @ B @ np.linalg.solve(R + BtP @ B, BtP @ A)
        P_new = 0.5 * (P_new + P_new.T)
        if np.max(np.abs(P_new - P)) <= tol * max(1.0, np.max(np.abs(P))):
            return P_new
        P = P_new
    raise RuntimeError("Riccati iteration did not converge")


def _substeps(name: str, interval: float, dt: float) -> int:
    """interval / dt as a positive integer, or ValueError."""
    m = round(interval / dt)
    if m < 1 or abs(m * dt - interval) > 1e-9 * max(1.0, interval):
        raise ValueError(f"{name} ({interval!r} s) must be a positive multiple of dt ({dt!r} s)")
    return m


class _QP:
    """A CasADi conic solver for min ½zᵀHz + gᵀz, lba ≤ Az ≤ uba, lbz ≤ z ≤ ubz (dense), called
    through zero-copy buffers: the NumPy arrays below are the solver's inputs and output.

    `At` holds A column-major, i.e. as its transpose (n, n_con); `H` likewise (symmetric).
    """

    def __init__(self, name: str, plugin: str, n: int, n_con: int, options: dict):
        opts = dict(_QUIET_QP.get(plugin, {"error_on_fail": False}))
        opts.update(options)
        sp = {"h": ca.Sparsity.dense(n, n), "a": ca.Sparsity.dense(n_con, n)}
        self.function = ca.conic(name, plugin, sp, opts)
        self.H, self.At = np.zeros((n, n)), np.zeros((n, n_con))
        self.g, self.lbz, self.ubz, self.z = np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n)
        self.lba, self.uba = np.zeros(n_con), np.zeros(n_con)
        self._buf, self._eval = self.function.buffer()
        f = self.function
        for key, arr in (("h", self.H), ("g", self.g), ("a", self.At), ("lba", self.lba), ("uba", self.uba),
                         ("lbx", self.lbz), ("ubx", self.ubz)):
            self._buf.set_arg(f.index_in(key), memoryview(arr))
        self._buf.set_res(f.index_out("x"), memoryview(self.z))

    def solve(self) -> np.ndarray:
        """The minimiser z; raises RuntimeError if the solver does not report success."""
        self._eval()
        stats = self._buf.stats()
        if self._buf.ret() != 0 or not stats.get("success", False) or not np.all(np.isfinite(self.z)):
            raise RuntimeError(f"{self.function.name()} failed: {stats.get('return_status')}")
        return self.z


def _finite(x: np.ndarray, what: str) -> np.ndarray:
    """x, or RuntimeError if it has a NaN or inf (a plan is committed only when finite)."""
    if not np.all(np.isfinite(x)):
        raise RuntimeError(f"{what} is not finite")
    return x


class _Plan:
    """A piecewise-constant control plan: interval k lasts h[k] (s) and applies block
    `block[k]`. `age` is the time (s) since the plan was computed."""

    def __init__(self, h: np.ndarray, block: np.ndarray, n_blocks: int):
        self.starts = np.concatenate([[0.0], np.cumsum(h)[:-1]])
        self.block = block
        first = np.array([np.flatnonzero(block == j)[0] for j in range(n_blocks)])
        self._block_mid = self.starts[first] + 0.5 * h[first]  # midpoint of each block's first interval
        self.duration = float(np.sum(h))
        self.controls: np.ndarray | None = None  # (n_blocks, 3)
        self.age = 0.0

    def at(self, t: float) -> np.ndarray:
        """The control applied at time t (s) after the plan was computed (the last one is held)."""
        k = min(int(np.searchsorted(self.starts, t, side="right")) - 1, len(self.starts) - 1)
        return self.controls[self.block[k]]

    def shifted(self) -> np.ndarray:
        """The plan resampled on a grid starting `age` later (warm start), (n_blocks, 3)."""
        return np.stack([self.at(self.age + t) for t in self._block_mid])


def _grid(dt: float, interval_substeps: int, horizon: int, control_horizon: int):
    """Substeps per interval, interval lengths h (s) and block index per interval: the first
    interval is one env step, the others `interval_substeps` steps."""
    ints = isinstance(horizon, int) and isinstance(control_horizon, int)
    if not (ints and 1 <= control_horizon <= horizon):
        raise ValueError(f"need integers 1 <= N_c <= N_p, got N_p={horizon!r}, N_c={control_horizon!r}")
    m = np.array([1] + [interval_substeps] * (horizon - 1))
    return m, m * dt, np.minimum(np.arange(horizon), control_horizon - 1)


class _TranslationQP:
    """Condensed CW QP: decision z = [f_0 … f_{N_c−1} (N/kg), slack σ ≥ 0].

    Built on `params`' translation with the thrust as realised (u = f); `set_thrust_map(M)` turns
    the decisions into commands that realise u = M f (a privileged model's thrust gain and
    misalignment) by the change of variables U = T F, T = blockdiag(M, …, M), of the condensed
    matrices: H → TᵀHT (the R weight stays on the commands), gradient and rows → Tᵀ·. The
    terminal weight P stays the realised-thrust model's.
    """

    def __init__(self, params, dt, low, high, target, Q, R, P, cfg: MPCConfig, keep_out_radius):
        x = ca.SX.sym("x", 13)
        u = ca.SX.sym("u", 6)
        params = dynamics.PlantParams.create(params.n, params.inertia)  # thrust as realised
        nxt = ca.vertcat(*dynamics.rk4_step(ca.vertsplit(x), ca.vertsplit(u), params, dt))[:6]
        if ca.depends_on(nxt, ca.vertcat(x[6:], u[3:])):
            raise ValueError("translation depends on attitude or torque: the split MPC does not apply")
        jac = ca.Function("cw_step", [x, u], [ca.jacobian(nxt, x[:6]), ca.jacobian(nxt, u[:3]), nxt])
        zero = np.zeros(13)
        zero[6] = 1.0
        A1, B1, c1 = (np.array(v) for v in jac(zero, np.zeros(6)))
        c1 = c1.ravel()

        m, h, block = _grid(dt, _substeps("trans_interval", cfg.trans_interval, dt),
                            cfg.trans_horizon, cfg.trans_control_horizon)
        N, Nc = cfg.trans_horizon, cfg.trans_control_horizon
        maps = {}
        for mi in set(m.tolist()):
            A, B, c = np.eye(6), np.zeros((6, 3)), np.zeros(6)
            for _ in range(mi):
                A, B, c = A1 @ A, A1 @ B + B1, A1 @ c + c1
            maps[mi] = (A, B, c)
        # Node k (end of interval k): x_k = Phi[k] x0 + Gam[k] U + d[k].
        Phi, Gam, d = np.zeros((N, 6, 6)), np.zeros((N, 6, 3 * Nc)), np.zeros((N, 6))
        Pk, Gk, dk = np.eye(6), np.zeros((6, 3 * Nc)), np.zeros(6)
        for k in range(N):
            A, B, c = maps[int(m[k])]
            Pk, Gk, dk = A @ Pk, A @ Gk, A @ dk + c
            j = int(block[k])
            Gk[:, 3 * j:3 * j + 3] += B
            Phi[k], Gam[k], d[k] = Pk, Gk, dk
        if P is None:
            Am, Bm, _ = maps[int(m[-1])]
            hc = float(h[-1])
            P = _riccati(Am, Bm, hc * Q, hc * R)
        xref = np.concatenate([target, np.zeros(3)])
        W = np.zeros((N, 6, 6))
        W[:] = Q
        W *= h[:, None, None]
        W[-1] += P
        GW = np.einsum("kia,kij->kaj", Gam, W)  # Γₖᵀ Wₖ
        Rbar = np.zeros((3 * Nc, 3 * Nc))
        for k in range(N):
            j = int(block[k])
            Rbar[3 * j:3 * j + 3, 3 * j:3 * j + 3] += h[k] * R
        nU = 3 * Nc
        # Rows: N keep-out rows aₖᵀrₖ + σ ≥ ρ, then 3N speed rows |vₖ| ≤ bₖ (per axis), then with
        # the braking gate N rows aₖᵀvₖ ≥ −gₖ (closing speed at most the gate's).
        if cfg.approach_brake is not None and not (math.isfinite(cfg.approach_brake) and cfg.approach_brake > 0):
            raise ValueError(f"approach_brake must be finite and > 0 (N/kg), got {cfg.approach_brake!r}")
        if not (math.isfinite(cfg.approach_speed) and cfg.approach_speed >= 0):
            raise ValueError(f"approach_speed must be finite and >= 0 (m/s), got {cfg.approach_speed!r}")
        self.gate = cfg.approach_brake is not None
        self.qp = _QP("translation_qp", cfg.trans_solver, nU + 1, (5 if self.gate else 4) * N, cfg.trans_solver_options)
        self.H_state, self.Rbar = np.einsum("kaj,kjb->ab", GW, Gam), Rbar  # over the realised thrusts U
        self.qp.H[nU, nU] = 2.0 * cfg.slack_weight
        self.G = 2.0 * np.einsum("kaj,kjb->ab", GW, Phi)  # gradient over U: G x0 + g0
        self.g0 = 2.0 * np.einsum("kaj,kj->a", GW, d - xref)
        self.qp.g[nU] = cfg.slack_weight
        self.speed_rows = Gam[:, 3:6, :].reshape(3 * N, nU).T
        self.Gvel = np.ascontiguousarray(Gam[:, 3:6, :])  # (N, 3, 3N_c) velocity sensitivities
        self.qp.At[nU, :N] = 1.0
        self.qp.uba[:N] = np.inf
        self.qp.uba[4 * N:] = np.inf
        self.approach = (cfg.approach_brake, cfg.approach_speed)
        self.qp.lbz[:] = np.append(np.tile(low, Nc), 0.0)
        self.qp.ubz[:] = np.append(np.tile(high, Nc), np.inf)
        # Speed bound per node and axis: the cap, or what braking at half thrust reaches from
        # the current speed if that is higher (so the rows are always feasible).
        self.vmax = float(cfg.max_speed)
        self.half_brake = 0.5 * np.minimum(-low, high)[None, :] * np.cumsum(h)[:, None]  # (N, 3), u = f
        self.rho = float(keep_out_radius) + float(cfg.keep_out_margin)
        self.stale_distance = 0.5  # m; a plan whose first node is this far off is not reused
        if not 0 <= self.rho < np.linalg.norm(target):
            raise ValueError(f"keep_out_radius + keep_out_margin ({self.rho!r} m) must be in [0, |target|)")
        flank = cfg.keep_out_margin if cfg.keep_out_flank_margin is None else cfg.keep_out_flank_margin
        if not (math.isfinite(flank) and flank >= 0):
            raise ValueError(f"keep_out_flank_margin must be finite and >= 0 (m), got {flank!r}")
        if not 0 < cfg.approach_cone_deg < 90:
            raise ValueError(f"approach_cone_deg must be in (0, 90) degrees, got {cfg.approach_cone_deg!r}")
        self.flank_extra = float(flank) - float(cfg.keep_out_margin)  # m added on the flank
        self.port_direction = target / np.linalg.norm(target)
        self.cone = math.radians(cfg.approach_cone_deg)
        self.Phi, self.d, self.N, self.nU = Phi, d, N, nU
        self.Gpos = np.ascontiguousarray(Gam[:, :3, :])  # (N, 3, 3N_c) position sensitivities
        self.first = Phi[0], Gam[0][:, :3], d[0]  # the first node: one env step, x₁ = Φ₀x₀ + B₀u₀ + d₀
        self.plan = _Plan(h, block, Nc)
        self.nodes: np.ndarray | None = None  # planned positions (N, 3), keep-out linearisation
        self._map_thrust(None)

    def set_thrust_map(self, M: np.ndarray | None) -> None:
        """Decisions are commands realising u = M f (3×3, LVLH) on every interval; None: u = f."""
        if not (M is None and self.M is None or M is not None and self.M is not None and np.array_equal(M, self.M)):
            self._map_thrust(M)

    def _map_thrust(self, M: np.ndarray | None) -> None:
        self.M, nU, H = M, self.nU, self.qp.H
        state = self.H_state if M is None else self._to_commands(self._to_commands(self.H_state).T)
        H[:nU, :nU] = 2.0 * (state + self.Rbar)
        H[:] = 0.5 * (H + H.T)
        self.qp.At[:nU, self.N:4 * self.N] = self._to_commands(self.speed_rows)
        # braking at half the command box realises at least the smallest singular value of M of it
        self.brake = self.half_brake if M is None else self.half_brake * np.linalg.svd(M, compute_uv=False).min()

    def _to_commands(self, X: np.ndarray) -> np.ndarray:
        """TᵀX: rows over the realised thrusts U (first axis, 3N_c) as rows over the commands F."""
        if self.M is None:
            return X
        return np.einsum("ab,jam->jbm", self.M, X.reshape(self.nU // 3, 3, -1)).reshape(X.shape)

    def realised(self, F: np.ndarray) -> np.ndarray:
        """U = T F: the thrusts commands F (3N_c, or 3) realise."""
        return F if self.M is None else (F.reshape(-1, 3) @ self.M.T).reshape(F.shape)

    def keep_out_radii(self, directions: np.ndarray) -> np.ndarray:
        """The radius (m) each node keeps, from its direction from the chief (N, 3, unit): the
        keep-out radius plus the margin, widened towards the flank margin with the angle from the
        port's direction (`MPCConfig.keep_out_flank_margin`)."""
        if not self.flank_extra:
            return np.full(len(directions), self.rho)
        angle = np.arccos(np.clip(directions @ self.port_direction, -1.0, 1.0))
        return self.rho + self.flank_extra * np.clip(angle / self.cone - 1.0, 0.0, 1.0)

    def reset(self):
        self.plan.controls, self.plan.age, self.nodes = None, 0.0, None

    def solve(self, x0: np.ndarray) -> np.ndarray:
        """Optimal thrust (3, N/kg) for translational state x0 (6); raises on failure."""
        N, nU, qp = self.N, self.nU, self.qp
        free = self.Phi @ x0 + self.d  # (N, 6) unforced prediction
        if self.nodes is not None and np.linalg.norm(self.nodes[0] - x0[:3]) > self.stale_distance:
            self.nodes = None  # the previous plan is from elsewhere: linearise at x0 instead
        ref = self.nodes if self.nodes is not None else np.tile(x0[:3], (N, 1))
        norms = np.linalg.norm(ref, axis=1, keepdims=True)
        fallback = x0[:3] / max(np.linalg.norm(x0[:3]), 1e-9)
        a = np.where(norms > 1e-6, ref / np.maximum(norms, 1e-12), fallback)
        qp.g[:nU] = self._to_commands(self.G @ x0 + self.g0)
        qp.At[:nU, :N] = self._to_commands(np.einsum("ki,kia->ak", a, self.Gpos))
        radii = self.keep_out_radii(a)
        qp.lba[:N] = radii - np.einsum("ki,ki->k", a, free[:, :3])
        bound = np.maximum(self.vmax, np.abs(x0[3:6])[None, :] - self.brake).reshape(-1)
        vfree = free[:, 3:6].reshape(-1)
        qp.lba[N:4 * N] = -bound - vfree
        qp.uba[N:4 * N] = bound - vfree
        if self.gate:
            brake, speed = self.approach
            gate = speed + np.sqrt(2.0 * brake * np.maximum(norms[:, 0] - radii, 0.0))
            gate = np.maximum(gate, -np.einsum("ki,i->k", a, x0[3:6]) - self.brake.min(axis=1))
            qp.At[:nU, 4 * N:] = self._to_commands(np.einsum("ki,kia->ak", a, self.Gvel))
            qp.lba[4 * N:] = -gate - np.einsum("ki,ki->k", a, free[:, 3:6])
        U = _finite(qp.solve()[:nU], "translation plan")
        self.nodes = free[:, :3] + self.Gpos @ self.realised(U)
        self.plan.controls, self.plan.age = U.reshape(-1, 3).copy(), 0.0
        return self.plan.controls[0]


CODEGEN_FLAGS = ("-O1", "-shared", "-fPIC")


def compiled(f: ca.Function) -> ca.Function:
    """`f` from a shared library compiled from CasADi's C code by the system compiler (``$CC``,
    else ``cc``) and cached by a hash of the function under ``$LEROBOT_ILSRD_CACHE`` (default
    ``~/.cache/lerobot_ilsrd``): built once per machine (≈25 s), loaded in milliseconds after.
    Without a compiler, or if it fails, `f` itself with a warning."""
    cache = Path(os.environ.get("LEROBOT_ILSRD_CACHE", Path.home() / ".cache" / "lerobot_ilsrd")) / "casadi"
    key = hashlib.sha256((f.serialize() + " ".join(CODEGEN_FLAGS)).encode()).hexdigest()[:16]
    lib = cache / f"{f.name()}_{key}.so"
    if not lib.is_file():
        compiler = shutil.which(os.environ.get("CC", "cc"))
        try:
            if compiler is None:
                raise FileNotFoundError("no C compiler (cc) on PATH")
            cache.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=cache) as tmp:
                gen = ca.CodeGenerator(f"{f.name()}.c")
                gen.add(f)
                source = gen.generate(tmp + os.sep)
                built = Path(tmp) / lib.name
                subprocess.run([compiler, *CODEGEN_FLAGS, source, "-o", str(built)], check=True, capture_output=True)
                os.replace(built, lib)  # atomic: processes compiling the same library at once are harmless
        except (OSError, subprocess.CalledProcessError) as e:
            warnings.warn(f"MPC: evaluating {f.name()} on CasADi's virtual machine ({e})", stacklevel=2)
            return f
    return ca.external(f.name(), str(lib))


def _matrix3(v: ca.SX) -> tuple:
    """A 3×3 matrix (column-major 9-vector of symbols) as the rows `dynamics` takes."""
    M = ca.reshape(v, 3, 3)
    return tuple(tuple(M[i, j] for j in range(3)) for i in range(3))


class _AttitudeSQP:
    """Single-shooting Gauss-Newton SQP over the body torques τ_0 … τ_{N_c−1} (N·m).

    With `plant_input` the inertia (J, J⁻¹) and the terminal weight's root √P are inputs of the
    residual function, not constants: `set_inertia` swaps plants without rebuilding it (one
    function, compiled once, for every plant a privileged expert flies)."""

    def __init__(self, params, dt, low, high, target_q, Q, R, P, cfg: MPCConfig, plant_input: bool = False):
        s = ca.SX.sym("s", 13)
        u = ca.SX.sym("u", 6)
        nxt = ca.vertcat(*dynamics.rk4_step(ca.vertsplit(s), ca.vertsplit(u), params, dt))[6:]
        if ca.depends_on(nxt, ca.vertcat(s[:6], u[:3])):
            raise ValueError("attitude depends on translation or thrust: the split MPC does not apply")
        _, h, block = _grid(dt, _substeps("att_interval", cfg.att_interval, dt),
                            cfg.att_horizon, cfg.att_control_horizon)
        N, Nc = cfg.att_horizon, cfg.att_control_horizon
        qt_inv = dynamics.quat_conj(tuple(float(v) for v in target_q))

        substeps = int(cfg.att_rk4_substeps)
        if substeps < 1:
            raise ValueError(f"att_rk4_substeps must be >= 1, got {cfg.att_rk4_substeps!r}")

        # J (9), J⁻¹ (9) and √P (36), column-major; the inertia alone also feeds the terminal weight
        plant = ca.SX.sym("plant", 54) if plant_input else None
        inertia_in = [] if plant is None else [plant[:18]]
        model = params if plant is None else \
            dynamics.PlantParams(params.n, _matrix3(plant[:9]), _matrix3(plant[9:18]), (1.0, 1.0, 1.0))

        def step(x7, tau, hstep):
            s13 = [0.0] * 6 + ca.vertsplit(x7)  # translation is irrelevant (checked above)
            out = dynamics.rk4_step(s13, [0.0] * 3 + ca.vertsplit(tau), model, hstep)
            return ca.vertcat(*out[6:])

        def error(x7):
            qe = dynamics.quat_mul(qt_inv, ca.vertsplit(x7[:4]))
            return ca.vertcat(*qe[1:], x7[4:])

        xs, us = ca.SX.sym("xs", 7), ca.SX.sym("us", 3)
        self._P, self._lin, self._target, self._QR = P, None, np.r_[target_q, 0.0, 0.0, 0.0], (float(h[-1]), Q, R)
        if P is None:  # Riccati on the linearisation at the target, in error coordinates (`_terminal_weight`)
            xn = xs
            for _ in range(substeps):
                xn = step(xn, us, h[-1] / substeps)
            self._lin = ca.Function("lin", [xs, us, *inertia_in], [ca.jacobian(error(xn), xs),
                                                                   ca.jacobian(error(xn), us), ca.jacobian(error(xs), xs)])
        self.first_step = ca.Function("att_step", [xs, us, *inertia_in], [step(xs, us, h[0])])  # the first interval

        LQ, LR = _sqrtm(Q), _sqrtm(R)
        LP = _sqrtm(self._terminal_weight()) if plant is None else ca.reshape(plant[18:], 6, 6)
        x0 = ca.SX.sym("x0", 7)
        U = ca.SX.sym("U", 3 * Nc)
        res, xk = [], x0
        for k in range(N):
            j = int(block[k])
            uk = U[3 * j:3 * j + 3]
            sub = 1 if k == 0 else substeps
            for _ in range(sub):
                xk = step(xk, uk, h[k] / sub)
            res += [np.sqrt(h[k]) * (LQ @ error(xk)), np.sqrt(h[k]) * (LR @ uk)]
        res.append(LP @ error(xk))
        r = ca.vertcat(*res)
        self.nU, n_r = 3 * Nc, r.numel()
        self.iterations = int(cfg.sqp_iterations)
        self.cold_iterations = int(cfg.cold_start_iterations)
        if self.iterations < 1 or self.cold_iterations < 1:
            raise ValueError(f"sqp_iterations and cold_start_iterations must be >= 1, got "
                             f"{cfg.sqp_iterations!r} and {cfg.cold_start_iterations!r}")
        # Residuals and their Jacobian (stored transposed: column-major), via zero-copy buffers.
        residual = ca.Function("att_residual", [U, x0, *([] if plant is None else [plant])],
                               [r, ca.densify(ca.jacobian(r, U))])
        self.residual = compiled(residual) if cfg.compile_residual else residual
        self._U, self._x0 = np.zeros(self.nU), np.zeros(7)
        self._r, self._Jt = np.zeros(n_r), np.zeros((self.nU, n_r))
        self._buf, self._eval = self.residual.buffer()
        self._buf.set_arg(0, memoryview(self._U))
        self._buf.set_arg(1, memoryview(self._x0))
        self._buf.set_res(0, memoryview(self._r))
        self._buf.set_res(1, memoryview(self._Jt))
        self.plant = None if plant is None else np.zeros(plant.numel())  # the plant input's values
        if plant is not None:
            self._buf.set_arg(2, memoryview(self.plant))
            self.set_inertia(params)
        self.qp = _QP("attitude_qp", cfg.att_solver, self.nU, 0, cfg.att_solver_options)
        self.low, self.high = np.tile(low, Nc), np.tile(high, Nc)
        self.reg = 1e-9 * np.eye(self.nU)
        self.plan = _Plan(h, block, Nc)

    def _terminal_weight(self, *inertia) -> np.ndarray:
        """P: the configured one, or the discrete LQR cost-to-go of the model (with `inertia`, the
        plant input's first 18 values, if it takes one) linearised at the target."""
        if self._lin is None:
            return self._P
        Jx, Ju, E = (np.array(v) for v in self._lin(self._target, np.zeros(3), *inertia))
        # pinv(E) maps an error perturbation to the state perturbation tangent to |q| = 1.
        hc, Q, R = self._QR
        return _riccati(Jx @ np.linalg.pinv(E), Ju, hc * Q, hc * R)

    def set_inertia(self, params: dynamics.PlantParams) -> None:
        """Plan with `params`' inertia (a `plant_input` SQP only)."""
        inertia = np.concatenate([np.asarray(params.inertia).ravel("F"), np.asarray(params.inertia_inv).ravel("F")])
        self.plant[:] = np.concatenate([inertia, _sqrtm(self._terminal_weight(inertia)).ravel("F")])

    def predict(self, x7: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """The model's attitude state (q, ω) one env step after x7 under torque tau (N·m)."""
        inertia = [] if self.plant is None else [self.plant[:18]]
        return np.array(self.first_step(x7, tau, *inertia)).ravel()

    def reset(self):
        self.plan.controls, self.plan.age = None, 0.0

    def solve(self, x0: np.ndarray) -> np.ndarray:
        """Torque (3, N·m) for attitude state x0 = (q, ω) (7); raises on failure."""
        warm = self.plan.controls is not None
        U = np.clip(self.plan.shifted().ravel() if warm else np.zeros(self.nU), self.low, self.high)
        self._x0[:] = x0
        qp = self.qp
        for _ in range(self.iterations if warm else self.cold_iterations):
            self._U[:] = U
            self._eval()
            Jt = self._Jt
            qp.H[:] = Jt @ Jt.T + self.reg
            qp.g[:] = Jt @ self._r
            qp.lbz[:] = self.low - U
            qp.ubz[:] = self.high - U
            step = qp.solve()
            U = np.clip(U + step, self.low, self.high)
            if not warm and np.max(np.abs(step)) < 1e-4:
                break
        _finite(U, "attitude plan")
        self.plan.controls, self.plan.age = U.reshape(-1, 3), 0.0
        return self.plan.controls[0]


class MPCExpert:
    """Split nonlinear MPC expert (see the module docstring); satisfies `envs.rollout.Controller`.

    Args:
        params: the plant (`dynamics.PlantParams`) the controller plans with: the env's nominal
            model, or a true plant (a privileged expert, `from_env(env, plant=...)`). Its mass,
            inertia and thrust gain are modelled exactly; a thrust misalignment turns the thrust
            by the attitude's conjugate rotation (`dynamics.realised_thrust`), which couples
            translation to attitude: the translation QP takes it at the measured attitude, held
            over its horizon (`thrust_map`), exact while the attitude holds still.
        dt: env step (s); the action is re-computed at every step.
        action_low, action_high: actuator limits (6: N/kg LVLH thrust, N·m body torque); the
            optimisers' bounds, and a final clip.
        target_position: r̂ (m, LVLH); target velocity and rate are zero.
        target_quaternion: q̂ (scalar first, body→LVLH).
        keep_out_radius: radius (m) of the sphere around the chief the plan must avoid.
        plant_input: build the attitude model with the inertia as an input, so that `set_plant`
            can swap plants (the privileged experts' form; the nominal one bakes it in).
        **options: fields of `MPCConfig` (weights, horizons, solvers …).

    `act` is meant to be called along one trajectory (warm starts); call `reset()` before
    asking about an unrelated state.

    Attributes:
        solver_failures: failed subproblem solves since `reset()` (translation and attitude
            counted separately).
        solve_times: wall time (s) of each `act` call since `reset()`.
    """

    def __init__(self, params: dynamics.PlantParams, dt: float, action_low, action_high,
                 target_position, target_quaternion=TASK.target_quaternion, keep_out_radius: float = TASK.keep_out_radius,
                 plant_input: bool = False, **options):
        unknown = set(options) - {f.name for f in fields(MPCConfig)}
        if unknown:
            raise TypeError(f"unknown MPC options: {sorted(unknown)}")
        cfg = MPCConfig(**options)
        self.config, self.dt, self.plant_input = cfg, float(dt), plant_input
        self.low = np.asarray(action_low, dtype=float).reshape(6)
        self.high = np.asarray(action_high, dtype=float).reshape(6)
        if not np.all(self.low < self.high):
            raise ValueError("action_low must be below action_high")
        self.target_position = np.asarray(target_position, dtype=float).reshape(3)
        qt = np.asarray(target_quaternion, dtype=float).reshape(4)
        self.target_quaternion = qt / np.linalg.norm(qt)
        Qt, Qa = _split("Q", _weight("Q", cfg.Q, 12), 6)
        Rt, Ra = _split("R", _weight("R", cfg.R, 6), 3)
        Pt, Pa = (None, None) if cfg.P is None else _split("P", _weight("P", cfg.P, 12), 6)
        if np.linalg.eigvalsh(Rt).min() <= 0 or np.linalg.eigvalsh(Ra).min() <= 0:
            raise ValueError("R must be positive definite")
        self._trans = _TranslationQP(params, self.dt, self.low[:3], self.high[:3], self.target_position,
                                     Qt, Rt, Pt, cfg, keep_out_radius)
        self._att = _AttitudeSQP(params, self.dt, self.low[3:], self.high[3:], self.target_quaternion,
                                 Qa, Ra, Pa, cfg, plant_input)
        self.params = None
        self._use(params)
        self.reset()

    @classmethod
    def from_env(cls, env, plant: dict | None = None, **options) -> "MPCExpert":
        """An expert for `env` (a `SpacecraftDocking-v0`, wrapped or not) that plans with its nominal
        model or, given a plant description (the dict ``info["plant"]`` holds at reset; keys left
        out are the env's fixed plant's), with that plant: a privileged expert (`set_plant`-able)."""
        e = env.unwrapped
        params = e.nominal_params if plant is None else e.plant_params(plant)
        return cls(params, e.dt, e.action_low, e.action_high, e.target_position,
                   e.target_quaternion, e.keep_out_radius, plant_input=plant is not None, **options)

    def set_plant(self, params: dynamics.PlantParams) -> None:
        """Plan with the plant `params` from now on (an expert built with `plant_input`); its
        translation must be the same orbit's (mean motion)."""
        if not self.plant_input:
            raise RuntimeError("set_plant needs an MPCExpert built with plant_input=True")
        if params.n != self.params.n:
            raise ValueError(f"set_plant: mean motion {params.n!r} rad/s, the expert's QP was built for {self.params.n!r}")
        if params != self.params:
            self._att.set_inertia(params)
            self._use(params)

    def _use(self, params: dynamics.PlantParams) -> None:
        self.params, self._J = params, np.asarray(params.inertia)
        self._misaligned = params.thrust_misalignment is not None
        nominal_thrust = params.thrust_gain == (1.0, 1.0, 1.0) and not self._misaligned
        self._trans.set_thrust_map(None if nominal_thrust else self.thrust_map(self.target_quaternion))

    def thrust_map(self, q) -> np.ndarray:
        """M (3×3): at attitude q (scalar first) a command f (N/kg, LVLH) realises M f on this
        expert's model (`dynamics.realised_thrust`, which is linear in f)."""
        return np.array(dynamics.realised_thrust(tuple(q), tuple(np.eye(3)), self.params))

    def predict(self, state: np.ndarray, action: np.ndarray) -> np.ndarray:
        """The state (13) one env step after `state` under `action` (6) as this expert's model
        predicts it: the translation QP's first node (thrust map at `state`'s attitude) and the
        attitude SQP's first interval — to check the model against a plant."""
        s, a = np.asarray(state, dtype=float), np.asarray(action, dtype=float)
        A, B, c = self._trans.first
        thrust = a[:3] if self._trans.M is None else self.thrust_map(s[6:10]) @ a[:3]
        return np.concatenate([A @ s[:6] + B @ thrust + c, self._att.predict(s[6:13], a[3:])])

    def reset(self) -> None:
        """Forget plans, failure count and timings (call at the start of each episode)."""
        self._trans.reset()
        self._att.reset()
        self.solver_failures = 0
        self.solve_times: list[float] = []

    def act(self, observed_state: np.ndarray) -> np.ndarray:
        """Action (6: thrust N/kg LVLH, torque N·m body) for an observed 13-state."""
        t0 = time.perf_counter()
        s = np.asarray(observed_state, dtype=float).reshape(13).copy()
        with np.errstate(all="ignore"):  # a zero or non-finite q makes the attitude fall back
            s[6:10] /= np.linalg.norm(s[6:10])
        if s[6:10] @ self.target_quaternion < 0:  # q and −q are one attitude: take q̂'s hemisphere
            s[6:10] = -s[6:10]
        if self._misaligned and np.all(np.isfinite(s[6:10])):  # the thrust's turn at this attitude
            self._trans.set_thrust_map(self.thrust_map(s[6:10]))
        thrust = self._solve(self._trans, s[:6], np.zeros(3))
        damping = np.clip(np.nan_to_num(-self._J @ s[10:13]), self.low[3:], self.high[3:])
        torque = self._solve(self._att, s[6:13], damping)
        action = np.clip(np.concatenate([thrust, torque]), self.low, self.high)
        self.solve_times.append(time.perf_counter() - t0)
        return action

    def _solve(self, sub, x: np.ndarray, safe: np.ndarray) -> np.ndarray:
        """The subsystem's first control, or its fallback after a failure."""
        plan = sub.plan
        if plan.controls is not None:
            plan.age += self.dt
        if np.all(np.isfinite(x)):
            try:
                return sub.solve(x)
            except Exception:  # noqa: BLE001 - any solver failure must degrade, never raise
                pass
        self.solver_failures += 1
        if plan.controls is None or plan.age >= plan.duration:
            return safe
        return plan.at(plan.age + 0.5 * self.dt)


class PrivilegedMPC(MPCExpert):
    """The privileged expert: an `MPCExpert` whose model is, in every episode, that episode's true
    plant (`env.unwrapped.true_params`: mass, inertia, thrust gain and misalignment, as the env's
    ``randomize`` drew them or its fixed kwargs set them), taken at `reset()` — which rollouts call
    right after the env's reset. The sensor noise is not part of the model."""

    def __init__(self, env, **options):
        self.env = env.unwrapped
        e = self.env
        super().__init__(e.true_params, e.dt, e.action_low, e.action_high, e.target_position, e.target_quaternion,
                         e.keep_out_radius, plant_input=True, **options)

    def reset(self) -> None:
        self.set_plant(self.env.true_params)
        super().reset()
