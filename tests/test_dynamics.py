"""Physics against independent oracles: CW closed form, exact ZOH, two-body truth, rigid body."""

import math

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from lerobot_ilsrd.envs import dynamics as dyn
from lerobot_ilsrd.envs import orbits

N = dyn.mean_motion(7.5e6)
J = dyn.box_inertia(100.0, (2.52, 1.26, 1.26))
PARAMS = dyn.PlantParams.create(N, J)
DT = 0.1


def cw_closed_form(x0, t, n):
    """Hill's closed form in the paper's axes (x along-track, y radial, z = −normal)."""
    x, y, z, vx, vy, vz = x0
    s, c = math.sin(n * t), math.cos(n * t)
    return np.array([
        x + 6 * (s - n * t) * y + 2 / n * (c - 1) * vy + (4 * s - 3 * n * t) / n * vx,
        (4 - 3 * c) * y + s / n * vy + 2 / n * (1 - c) * vx,
        z * c + vz / n * s,
        6 * n * (c - 1) * y - 2 * s * vy + (4 * c - 3) * vx,
        3 * n * s * y + c * vy + 2 * s * vx,
        -z * n * s + vz * c,
    ])


def cw_matrices(n):
    A = np.zeros((6, 6))
    A[:3, 3:] = np.eye(3)
    A[3, 4] = -2 * n
    A[4, 3], A[4, 1] = 2 * n, 3 * n * n
    A[5, 2] = -n * n
    B = np.vstack([np.zeros((3, 3)), np.eye(3)])
    return A, B


def propagate(s0, actions):
    plant = dyn.Plant(PARAMS, DT)
    s = np.asarray(s0, dtype=float)
    out = [s]
    for a in actions:
        s = plant.step(s, np.asarray(a, dtype=float))
        out.append(s)
    return np.array(out)


def test_closed_form_is_a_cw_solution():
    # The oracle itself: at t=0 it is the identity and it satisfies the ODE (finite differences).
    x0 = np.array([30.0, -40.0, 10.0, 0.05, -0.02, 0.01])
    assert np.allclose(cw_closed_form(x0, 0.0, N), x0)
    A, _ = cw_matrices(N)
    h = 1e-3
    deriv = (cw_closed_form(x0, 500 + h, N) - cw_closed_form(x0, 500 - h, N)) / (2 * h)
    assert np.allclose(deriv, A @ cw_closed_form(x0, 500, N), rtol=1e-6, atol=1e-9)


def test_zero_thrust_translation_matches_closed_form_over_1000_s():
    x0 = np.array([60.0, -80.0, 25.0, 0.08, -0.05, 0.02])
    s0 = np.concatenate([x0, [1, 0, 0, 0], [0, 0, 0]])
    traj = propagate(s0, np.zeros((10_000, 6)))
    for k in (1000, 5000, 10_000):
        exact = cw_closed_form(x0, k * DT, N)
        rel = np.linalg.norm(traj[k, :6] - exact) / np.linalg.norm(exact)
        assert rel < 1e-6, (k, rel)


def test_thrust_matches_exact_zero_order_hold_and_fine_reference():
    rng = np.random.default_rng(0)
    A, B = cw_matrices(N)
    M = expm(np.block([[A, B], [np.zeros((3, 9))]]) * DT)
    Ad, Bd = M[:6, :6], M[:6, 6:]
    thrust = rng.uniform(-0.2, 0.2, (2000, 3))
    actions = np.hstack([thrust, np.zeros((2000, 3))])
    x = np.array([20.0, 10.0, -5.0, 0.0, 0.1, 0.0])
    traj = propagate(np.concatenate([x, [1, 0, 0, 0], [0, 0, 0]]), actions)
    for k, u in enumerate(thrust):
        x = Ad @ x + Bd @ u
        assert np.allclose(traj[k + 1, :6], x, rtol=1e-9, atol=1e-9)
    # Fine-step reference (adaptive high-order solver) over the first 50 steps.
    y = traj[0, :6]
    for k in range(50):
        sol = solve_ivp(lambda t, z: A @ z + B @ thrust[k], (0, DT), y, rtol=1e-12, atol=1e-12)
        y = sol.y[:, -1]
    assert np.allclose(traj[50, :6], y, atol=1e-9)


def test_cw_agrees_with_two_body_truth_over_600_s():
    rng = np.random.default_rng(3)
    for _ in range(3):
        chief = orbits.chief_elements(7.5e6, math.radians(45), rng)
        direction = rng.standard_normal(6)
        deputy = orbits.perturbed_elements(chief, direction / np.linalg.norm(direction), 100.0)
        r_c, v_c = orbits.coe_to_eci(chief)
        r_d, v_d = orbits.coe_to_eci(deputy)
        r0, v0 = orbits.relative_state_lvlh(r_c, v_c, r_d, v_d)
        sep = np.linalg.norm(r0)
        traj = propagate(np.concatenate([r0, v0, [1, 0, 0, 0], [0, 0, 0]]), np.zeros((6000, 6)))
        for k in (1500, 3000, 6000):
            t = k * DT
            rc, vc = orbits.coe_to_eci(orbits.kepler_propagate(chief, t))
            rd, vd = orbits.coe_to_eci(orbits.kepler_propagate(deputy, t))
            r_true, _ = orbits.relative_state_lvlh(rc, vc, rd, vd)
            assert np.linalg.norm(traj[k, :3] - r_true) < 0.01 * sep


def test_lvlh_axes_are_along_track_radial_and_minus_normal():
    r_c, v_c = orbits.coe_to_eci(orbits.OrbitalElements(7.5e6, 0.0, 0.3, 0.2, 0.0, 1.0))
    R = orbits.eci_to_lvlh_matrix(r_c, v_c)
    assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    assert np.allclose(R @ (r_c / np.linalg.norm(r_c)), [0, 1, 0])
    assert np.allclose(R @ (v_c / np.linalg.norm(v_c)), [1, 0, 0])


def test_torque_free_rotation_conserves_momentum_and_energy():
    w0 = np.array([1.0, 0.9, 0.8])  # |ω| ≈ 1.6 rad/s
    q0 = np.array([0.9, 0.1, -0.3, 0.3])
    q0 /= np.linalg.norm(q0)
    traj = propagate(np.concatenate([np.zeros(6), q0, w0]), np.zeros((1000, 6)))

    def momentum_inertial(s):
        return np.array(dyn.quat_rotate(s[6:10].tolist(), (J @ s[10:13]).tolist()))

    h0 = momentum_inertial(traj[0])
    e0 = 0.5 * w0 @ J @ w0
    for s in traj[1:]:
        assert np.linalg.norm(momentum_inertial(s) - h0) / np.linalg.norm(h0) < 1e-5
        assert abs(0.5 * s[10:13] @ J @ s[10:13] - e0) / e0 < 1e-5
        assert abs(np.linalg.norm(s[6:10]) - 1) < 1e-12
    assert not np.allclose(traj[-1, 10:13], w0)  # the motion really is non-trivial


def test_constant_principal_torque_gives_analytic_spin_up():
    tau = 4.0
    steps = 200
    traj = propagate(np.concatenate([np.zeros(6), [1, 0, 0, 0], np.zeros(3)]),
                     np.tile([0, 0, 0, tau, 0, 0], (steps, 1)))
    t = steps * DT
    assert np.isclose(traj[-1, 10], tau / J[0, 0] * t, rtol=1e-12)
    theta = 0.5 * tau / J[0, 0] * t * t
    # RK4 truncation error at ω·dt up to 0.3 rad per step: about 2e-5 after 200 steps.
    assert np.allclose(traj[-1, 6:10], [math.cos(theta / 2), math.sin(theta / 2), 0, 0], atol=1e-4)


def test_symbolic_casadi_model_equals_numeric_step():
    x, u = ca.SX.sym("x", 13), ca.SX.sym("u", 6)
    f = ca.Function("f", [x, u], [ca.vertcat(*dyn.rk4_step(ca.vertsplit(x), ca.vertsplit(u), PARAMS, DT))])
    rng = np.random.default_rng(1)
    s = np.concatenate([rng.normal(0, 50, 3), rng.normal(0, 0.1, 3), [0.5, 0.5, 0.5, 0.5], rng.normal(0, 1, 3)])
    a = rng.uniform(-1, 1, 6)
    assert np.allclose(np.array(f(s, a)).ravel(), dyn.Plant(PARAMS, DT).step(s, a), rtol=1e-14, atol=1e-14)


def test_batched_step_equals_single_steps():
    rng = np.random.default_rng(2)
    q = rng.standard_normal((5, 4))
    s = np.hstack([rng.normal(0, 50, (5, 6)), q / np.linalg.norm(q, axis=1, keepdims=True), rng.normal(0, 1, (5, 3))])
    a = rng.uniform(-1, 1, (5, 6))
    plant = dyn.Plant(PARAMS, DT)
    assert np.allclose(plant.step_batch(s, a), [plant.step(si, ai) for si, ai in zip(s, a)], atol=1e-14)


def test_inverse_dynamics_recovers_applied_wrench():
    rng = np.random.default_rng(4)
    actions = np.repeat(rng.uniform(-1, 1, (20, 6)) * [0.2, 0.2, 0.2, 8, 8, 8], 10, axis=0)
    traj = propagate(np.concatenate([[10, 20, 5, 0, 0, 0], [1, 0, 0, 0], [0.1, 0.2, 0.3]]), actions)
    thrust, torque = dyn.inverse_dynamics(traj, DT, PARAMS)
    interior = np.ones(len(actions) - 1, bool)
    interior[9::10] = False  # central differences straddle a change of action there
    assert np.allclose(thrust[interior], actions[1:, :3][interior], atol=1e-6)
    assert np.allclose(torque[interior], actions[1:, 3:][interior], atol=2e-2)


def test_misaligned_thrust_is_the_command_turned_in_the_body_frame():
    """Free space (n = 0), no rotation: after t seconds of constant command f the velocity is
    exactly t·R_q·R_m·R_qᵀ·(g ⊙ f), with the rotations built by scipy from the quaternions
    (an independent statement of the body-fixed misalignment); inverse dynamics on that plant
    recovers the command."""
    from scipy.spatial.transform import Rotation

    q = np.array([0.8, 0.2, -0.4, 0.4]) / np.linalg.norm([0.8, 0.2, -0.4, 0.4])
    angle, axis = math.radians(7.0), np.array([1.0, 1.0, 1.0]) / math.sqrt(3)
    m = np.r_[math.cos(angle / 2), math.sin(angle / 2) * axis]
    gain = np.array([0.9, 1.1, 1.0])
    plant = dyn.PlantParams.create(0.0, J, gain, m)
    f = np.array([0.05, -0.1, 0.02])
    state = np.r_[[10.0, 20, 5], [0, 0, 0], q, [0, 0, 0]]
    steps = 30
    traj = [state]
    for _ in range(steps):
        traj.append(np.array(dyn.rk4_step(traj[-1].tolist(), np.r_[f, 0, 0, 0].tolist(), plant, DT)))
    as_rot = lambda quat: Rotation.from_quat(np.r_[quat[1:], quat[0]])  # noqa: E731 scipy is scalar-last
    expected = (as_rot(q) * as_rot(m) * as_rot(q).inv()).apply(gain * f)
    assert np.allclose(traj[-1][3:6], steps * DT * expected, atol=1e-12)
    thrust, _ = dyn.inverse_dynamics(np.array(traj), DT, plant)
    assert np.allclose(thrust, f, atol=1e-9)
    with pytest.raises(ValueError, match="thrust_misalignment"):
        dyn.PlantParams.create(N, J, thrust_misalignment=[1, 1, 0, 0])


@pytest.mark.parametrize("bad", [np.eye(3) * -1, np.ones((3, 3)), np.zeros((2, 2))])
def test_bad_inertia_is_rejected(bad):
    with pytest.raises(ValueError, match="inertia"):
        dyn.PlantParams.create(N, bad)
