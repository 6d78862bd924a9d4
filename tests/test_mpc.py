"""MPC expert: docking, actuator limits, q/−q invariance, solver-failure fallback, robustness."""

import gymnasium as gym
import numpy as np
import pytest

import lerobot_ilsrd  # noqa: F401  (registers SpacecraftDocking-v0)
from lerobot_ilsrd.dataset_tools.mpc import MPCExpert
from lerobot_ilsrd.envs import dynamics
from lerobot_ilsrd.envs.rollout import rollout

TARGET = np.array([0.5, 1.26, 0.5])
BEHIND = -TARGET / np.linalg.norm(TARGET)  # unit vector from the chief away from the target


def _state(r, v, q, w):
    q = np.asarray(q, dtype=float)
    return np.concatenate([r, v, q / np.linalg.norm(q), w]).astype(float)


STARTS = {
    # 15 m out, tumbling at |ω| ≈ 1.3 rad/s.
    "oblique": _state([12.0, -8.0, 5.0], [0.05, -0.02, 0.01], [0.3, -0.5, 0.7, 0.4], [0.8, -0.5, 0.9]),
    # Behind the chief: the straight line to the target crosses the keep-out sphere; 180° slew.
    "behind_chief": _state(15.0 * BEHIND + [0.3, 0.0, -0.2], [0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0],
                           [0.2, 0.9, 0.1]),
    # 20 m out, the largest initial rate of the env's distribution (|ω| ≈ 1.7 rad/s).
    "fast_spin": _state([-5.0, 18.0, -6.0], [0.0, -0.1, 0.05], [-0.6, 0.2, 0.1, 0.77], [0.99, 0.99, 0.99]),
}


class Recorder:
    """Wraps a controller and keeps its raw outputs (before the env's clipping)."""

    def __init__(self, controller):
        self.controller, self.outputs = controller, []

    def reset(self):
        self.controller.reset()
        self.outputs = []

    def act(self, observed_state):
        a = self.controller.act(observed_state)
        self.outputs.append(np.array(a, copy=True))
        return a


@pytest.fixture(scope="module")
def env():
    e = gym.make("SpacecraftDocking-v0")
    yield e
    e.close()


@pytest.fixture(scope="module")
def expert(env):
    return MPCExpert.from_env(env)


def _docked(states, env):
    base = env.unwrapped
    pt, vt, at, wt = base.tolerances
    d = np.linalg.norm(states[:, :3] - base.target_position, axis=1)
    v = np.linalg.norm(states[:, 3:6], axis=1)
    alpha = dynamics.attitude_error_angle(states[:, 6:10], base.target_quaternion)
    w = np.linalg.norm(states[:, 10:13], axis=1)
    return (d <= pt) & (v <= vt) & (alpha <= at) & (w <= wt)


@pytest.mark.parametrize("name", sorted(STARTS))
def test_docks_and_stays_docked_within_limits(env, expert, name):
    rec = Recorder(expert)
    tr = rollout(env, rec, options={"initial_state": STARTS[name]}, max_steps=1000)
    assert tr.status == "docked", tr.status
    assert tr.docked_step is not None
    assert _docked(tr.states[tr.docked_step:], env).all(), "left the docking tolerance after docking"
    assert np.linalg.norm(tr.states[:, :3], axis=1).min() > env.unwrapped.keep_out_radius
    assert expert.solver_failures == 0
    assert len(expert.solve_times) == len(tr.actions)

    out = np.asarray(rec.outputs)
    low, high = env.unwrapped.action_low, env.unwrapped.action_high
    assert np.isfinite(out).all()
    assert (out >= low).all() and (out <= high).all()
    np.testing.assert_array_equal(out, tr.actions)  # the env had nothing to clip
    assert np.isclose(np.abs(out[:, 3:]).max(), high[3])  # the torque saturated at the start


def test_q_and_minus_q_give_the_same_trajectory(env, expert):
    s = STARTS["oblique"]
    s_neg = s.copy()
    s_neg[6:10] *= -1
    a = rollout(env, expert, options={"initial_state": s}, max_steps=200)
    b = rollout(env, expert, options={"initial_state": s_neg}, max_steps=200)
    np.testing.assert_allclose(b.actions, a.actions, rtol=0, atol=1e-9)
    np.testing.assert_allclose(b.states[:, :6], a.states[:, :6], rtol=0, atol=1e-9)
    np.testing.assert_allclose(b.states[:, 10:], a.states[:, 10:], rtol=0, atol=1e-9)
    np.testing.assert_allclose(b.states[:, 6:10], -a.states[:, 6:10], rtol=0, atol=1e-9)


def test_prediction_model_is_the_nominal_plant(env, expert):
    """The condensed translation model's first node equals one plant step (built from dynamics)."""
    base = env.unwrapped
    plant = dynamics.Plant(base.nominal_params, base.dt)
    s = STARTS["oblique"]
    f = np.array([0.1, -0.05, 0.2])
    trans = expert._trans
    U = np.zeros(trans.nU)
    U[:3] = f
    predicted = trans.Phi[0] @ s[:6] + trans.d[0]
    predicted[:3] += trans.Gpos[0] @ U
    truth = plant.step(s, np.concatenate([f, np.zeros(3)]))
    np.testing.assert_allclose(predicted[:3], truth[:3], rtol=0, atol=1e-12)


def test_iteration_limit_falls_back_to_safe_actions(env):
    mpc = MPCExpert.from_env(env, trans_solver_options={"daqp": {"iter_limit": 0}},
                             att_solver_options={"max_iter": 0})
    obs, _ = env.reset(seed=3)
    for k in range(5):
        a = mpc.act(obs["agent_pos"])
        assert np.isfinite(a).all()
        assert (a >= env.unwrapped.action_low).all() and (a <= env.unwrapped.action_high).all()
        np.testing.assert_array_equal(a[:3], 0.0)  # no plan yet: zero thrust
        w = obs["agent_pos"][10:13].astype(float)
        J = np.asarray(env.unwrapped.nominal_params.inertia)
        np.testing.assert_allclose(a[3:], np.clip(-J @ w, -8, 8))  # rate damping
        obs, *_ = env.step(a)
    assert mpc.solver_failures == 10  # both subproblems, every step
    mpc.reset()
    assert mpc.solver_failures == 0 and mpc.solve_times == []


def test_solver_exception_and_garbage_fall_back_to_previous_plan(env, monkeypatch):
    mpc = MPCExpert.from_env(env)
    obs, _ = env.reset(options={"initial_state": STARTS["fast_spin"]})
    for _ in range(3):
        obs, *_ = env.step(mpc.act(obs["agent_pos"]))
    trans_plan = mpc._trans.plan.controls.copy()
    att_plan = mpc._att.plan.controls.copy()

    def boom():
        raise RuntimeError("solver crashed")

    monkeypatch.setattr(mpc._att.qp, "solve", boom)
    monkeypatch.setattr(mpc._trans.qp, "solve", lambda: np.full(mpc._trans.nU + 1, np.nan))
    a1 = mpc.act(obs["agent_pos"])
    a2 = mpc.act(obs["agent_pos"])
    assert mpc.solver_failures == 4
    for a in (a1, a2):
        assert np.isfinite(a).all()
    # The previous plans, 0.1 s and 0.2 s on: interval 1 (block 1) of each plan.
    np.testing.assert_array_equal(a1[:3], trans_plan[1])
    np.testing.assert_array_equal(a1[3:], att_plan[1])
    np.testing.assert_array_equal(a2[3:], att_plan[1])
    np.testing.assert_array_equal(mpc._trans.plan.controls, trans_plan)  # garbage was not committed

    monkeypatch.undo()
    a3 = mpc.act(obs["agent_pos"])
    assert np.isfinite(a3).all() and mpc.solver_failures == 4


def test_non_finite_observation_does_not_raise(env, expert):
    expert.reset()
    s = STARTS["oblique"].copy()
    expert.act(s)
    s[[2, 11]] = np.nan
    a = expert.act(s)
    assert np.isfinite(a).all() and expert.solver_failures == 2


def test_runs_under_noise_and_plant_mismatch():
    env = gym.make("SpacecraftDocking-v0", obs_noise_std=1e-3, mass_factor=1.2, inertia_factor=1.2)
    mpc = MPCExpert.from_env(env)
    rec = Recorder(mpc)
    tr = rollout(env, rec, seed=7, max_steps=300)
    out = np.asarray(rec.outputs)
    assert len(out) == 300 and np.isfinite(out).all()
    assert (out >= env.unwrapped.action_low).all() and (out <= env.unwrapped.action_high).all()
    assert tr.status in ("running", "timeout", "docked")
    # Planned with the nominal model, not the truth.
    assert mpc.params == env.unwrapped.nominal_params != env.unwrapped.true_params
    env.close()


def test_options_are_validated(env):
    with pytest.raises(TypeError):
        MPCExpert.from_env(env, horizon=3)
    Q = np.eye(12)
    Q[0, 6] = Q[6, 0] = 0.1
    with pytest.raises(ValueError, match="couples"):
        MPCExpert.from_env(env, Q=Q)
    with pytest.raises(ValueError, match="multiple of dt"):
        MPCExpert.from_env(env, trans_interval=0.25)
    with pytest.raises(ValueError):
        MPCExpert.from_env(env, att_horizon=5, att_control_horizon=6)
    with pytest.raises(ValueError, match="keep_out"):
        MPCExpert.from_env(env, keep_out_margin=0.5)  # 1.5 m > |r̂| = 1.445 m


def test_the_flank_margin_widens_with_the_angle_from_the_port(env):
    """keep_out_flank_margin: a node within the approach cone (30°) keeps keep_out_margin, one
    beyond twice the cone the flank margin, linear in the angle between (45° is half-way); refused
    when negative or not finite, naming the field."""
    qp = MPCExpert.from_env(env, keep_out_margin=0.3, keep_out_flank_margin=0.9)._trans
    port = np.asarray(env.unwrapped.target_position) / np.linalg.norm(env.unwrapped.target_position)
    side = np.cross(port, [1.0, 0.0, 0.0])
    side /= np.linalg.norm(side)
    angles = np.radians([0.0, 20.0, 30.0, 45.0, 60.0, 120.0, 180.0])
    directions = np.cos(angles)[:, None] * port + np.sin(angles)[:, None] * side
    radius = env.unwrapped.keep_out_radius
    np.testing.assert_allclose(qp.keep_out_radii(directions), radius + np.array([0.3, 0.3, 0.3, 0.6, 0.9, 0.9, 0.9]))
    assert np.all(MPCExpert.from_env(env)._trans.keep_out_radii(directions) == radius + 0.1)  # no flank margin
    for bad in (-0.1, float("nan")):
        with pytest.raises(ValueError, match="keep_out_flank_margin must be finite and >= 0"):
            MPCExpert.from_env(env, keep_out_flank_margin=bad)
    with pytest.raises(ValueError, match="approach_cone_deg must be in"):
        MPCExpert.from_env(env, approach_cone_deg=90)


def test_the_braking_gate_holds_the_closing_speed_to_what_braking_at_its_level_stops(env):
    """With `approach_brake` A, the closing speed towards the chief stays within
    approach_speed + √(2A(‖r‖ − ρ)) (ρ: keep-out radius + margin) once the plan has braked down to
    it, where without the gate the expert flies faster; it still docks. From 20 m out, coming
    straight in at 1.2 m/s (faster than the gate allows from there)."""
    brake, rho = 0.03, env.unwrapped.keep_out_radius + 0.1
    start = _state(20.0 * TARGET / np.linalg.norm(TARGET), -1.2 * TARGET / np.linalg.norm(TARGET), [1, 0, 0, 0], [0, 0, 0])
    closing = {}
    for gate in (None, brake):
        tr = rollout(env, MPCExpert.from_env(env, approach_brake=gate), options={"initial_state": start}, max_steps=1500)
        assert tr.status == "docked", (gate, tr.status)
        r = np.linalg.norm(tr.states[:, :3], axis=1)
        closing[gate] = (-np.einsum("ki,ki->k", tr.states[:, :3], tr.states[:, 3:6]) / r, r)
    c, r = closing[brake]
    limit = 0.05 + np.sqrt(2 * brake * np.maximum(r - rho, 0.0))
    braked = np.argmax(c <= limit)  # the start is over the gate: it may brake down to it first
    assert 0 < braked < 300 and np.all(c[braked:] <= limit[braked:] + 0.01), (c - limit)[braked:].max()
    free_c, free_r = closing[None]
    assert np.any(free_c > 0.05 + np.sqrt(2 * brake * np.maximum(free_r - rho, 0.0)) + 0.1)  # the gate binds
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="approach_brake must be finite and > 0"):
            MPCExpert.from_env(env, approach_brake=bad)
    with pytest.raises(ValueError, match="approach_speed must be finite and >= 0"):
        MPCExpert.from_env(env, approach_brake=brake, approach_speed=-0.1)


def test_first_label_after_reset_is_a_converged_solve(env):
    """A cold expert (DAgger segments start from `reset()`) iterates its first attitude solve:
    from a tumbling start its first torque matches a 200-iteration solve, where a single
    Gauss-Newton step from zero torque is newtons-metres off."""
    obs, _ = env.reset(seed=4)
    s = obs["agent_pos"]
    reference = MPCExpert.from_env(env, cold_start_iterations=200).act(s)[3:]
    converged = MPCExpert.from_env(env).act(s)[3:]
    one_step = MPCExpert.from_env(env, cold_start_iterations=1).act(s)[3:]
    assert np.abs(converged - reference).max() < 0.05
    assert np.abs(one_step - reference).max() > 1.0
    warm = MPCExpert.from_env(env, cold_start_iterations=1)
    for _ in range(60):  # the real-time iteration converges over steps at a fixed state
        a = warm.act(s)[3:]
    assert np.abs(a - reference).max() < 0.5


def test_compiled_residual_gives_the_same_plan_as_the_virtual_machine(env, tmp_path, monkeypatch):
    """The attitude residuals from compiled C code equal CasADi's own evaluation; the cached
    library is reused; without a compiler the expert warns and falls back."""
    monkeypatch.setenv("LEROBOT_ILSRD_CACHE", str(tmp_path))
    obs, _ = env.reset(seed=2)
    fast, slow = MPCExpert.from_env(env), MPCExpert.from_env(env, compile_residual=False)
    assert list(tmp_path.glob("casadi/att_residual_*.so"))
    for _ in range(20):
        a = fast.act(obs["agent_pos"])
        assert np.allclose(a, slow.act(obs["agent_pos"]), rtol=1e-9, atol=1e-12)
        obs, *_ = env.step(a)
    monkeypatch.setenv("LEROBOT_ILSRD_CACHE", str(tmp_path / "empty"))
    monkeypatch.setenv("CC", "no-such-compiler")
    with pytest.warns(UserWarning, match="virtual machine"):
        fallback = MPCExpert.from_env(env)
    cold = MPCExpert.from_env(env, compile_residual=False)
    assert np.allclose(fallback.act(obs["agent_pos"]), cold.act(obs["agent_pos"]))
