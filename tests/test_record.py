"""ilsrd-record: LeRobotDataset round trip, resume after interrupt and kill, workers, validation."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import lerobot_ilsrd  # noqa: F401
from lerobot_ilsrd.dataset_tools import record as rec
from lerobot_ilsrd.envs.task import TASK
from lerobot_ilsrd.envs.rollout import rollout

REPO = "local/test_docking"
SETTINGS = rec.RecordingSettings(expert="pd", episode_steps=200)


def load(root):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(REPO, root=root)


def frames(ds):
    data = ds.hf_dataset.with_format("numpy")
    return {k: np.stack(data[k]) for k in ("observation.state", "action", "episode_index", "next.done")}


@pytest.mark.parametrize("expert", ["pd", "mpc"])
def test_tiny_recording_round_trips(tmp_path, expert):
    root = tmp_path / "ds"
    settings = rec.RecordingSettings(expert=expert, episode_steps=200)
    n = rec.record(REPO, root, num_episodes=2, seed=5, settings=settings)
    ds = load(root)
    assert n == 2 and ds.num_episodes == 2 and ds.num_frames == 400 and ds.fps == 10
    f = frames(ds)
    env = settings.make_env()
    for ep, seed in enumerate((5, 6)):
        traj = rollout(env, rec.make_expert(expert, env), seed=seed)
        sel = f["episode_index"] == ep
        assert np.array_equal(f["observation.state"][sel], traj.observations[:-1])
        assert np.allclose(f["action"][sel], traj.actions, atol=1e-6)
        assert f["next.done"][sel][-1] and not f["next.done"][sel][:-1].any()
    limits = np.r_[[0.2] * 3, [8.0] * 3]
    assert np.all(np.abs(f["action"]) <= limits + 1e-6)
    stats = ds.meta.stats
    assert np.allclose(stats["observation.state"]["mean"], f["observation.state"].mean(0), rtol=1e-4, atol=1e-5)
    assert np.allclose(stats["action"]["max"], f["action"].max(0), atol=1e-6)
    assert ds.meta.features["observation.state"]["names"][6] == "qw"
    meta = rec.recorded_episodes(root)
    assert [m["seed"] for m in meta] == [5, 6]
    assert {"initial_state", "solver_failures", "docked", "cs", "sec", "status"} <= set(meta[0])
    env.reset(seed=5)
    assert np.allclose(meta[0]["initial_state"], env.unwrapped.state)
    assert "Dock the deputy" in ds.meta.tasks.index[0] and (root / "README.md").is_file()
    with pytest.raises(FileExistsError, match="--resume"):
        rec.record(REPO, root, num_episodes=3, seed=5, settings=SETTINGS)


def test_resume_after_interrupt_no_duplicates_no_loss(tmp_path, monkeypatch):
    root = tmp_path / "ds"
    real = rec.record_part
    calls = []

    def interrupted(jobs, *args, **kwargs):
        calls.append(jobs[0].seed)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(jobs, *args, **kwargs)

    monkeypatch.setattr(rec, "record_part", interrupted)
    with pytest.raises(KeyboardInterrupt):
        rec.record(REPO, root, num_episodes=4, seed=0, settings=SETTINGS, part_frames=1)  # a part per episode
    assert load(root).num_episodes == 2  # loadable, holding what finished
    monkeypatch.setattr(rec, "record_part", real)
    with pytest.raises(ValueError, match="different settings"):
        rec.record(REPO, root, 4, 0, rec.RecordingSettings(expert="pd", episode_steps=100), resume=True)
    assert rec.record(REPO, root, num_episodes=4, seed=0, settings=SETTINGS, resume=True) == 4
    assert [m["seed"] for m in rec.recorded_episodes(root)] == [0, 1, 2, 3]
    fresh = tmp_path / "fresh"
    rec.record(REPO, fresh, num_episodes=4, seed=0, settings=SETTINGS)
    a, b = frames(load(root)), frames(load(fresh))
    assert all(np.array_equal(a[k], b[k]) for k in a)


def test_two_workers_equal_one_worker(tmp_path, capsys):
    one, two = tmp_path / "one", tmp_path / "two"
    bars = []
    for root, workers in ((one, 1), (two, 2)):
        rec.record(REPO, root, num_episodes=3, seed=10, settings=SETTINGS, workers=workers)
        bars.append(capsys.readouterr().err)
    a, b = frames(load(one)), frames(load(two))
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert [m["seed"] for m in rec.recorded_episodes(two)] == [10, 11, 12]
    docked = sum(m["docked"] for m in rec.recorded_episodes(two))
    assert all(f"docked={docked}/3" in bar for bar in bars)  # the bar counts the docked episodes


def test_killed_recorder_resumes_from_its_parts(tmp_path):
    root = tmp_path / "ds"
    cmd = [sys.executable, "-m", "lerobot_ilsrd.dataset_tools.record", "--expert", "pd", "--root", str(root),
           "--repo-id", REPO, "--num-episodes", "6", "--episode-steps", "300", "--part-frames", "1"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while not rec.completed_parts(root) and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    survived = len(rec.completed_parts(root)) + len(rec.recorded_episodes(root))
    assert 1 <= survived <= 6
    out = subprocess.run(cmd + ["--resume"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    seeds = [m["seed"] for m in rec.recorded_episodes(root)]
    assert sorted(seeds) == list(range(6)) and load(root).num_episodes == 6


@pytest.mark.parametrize("argv, match", [
    (["--num-episodes", "-1"], "--num-episodes and --coverage-episodes must be >= 0"),
    (["--num-episodes", "0"], "not both 0"),
    (["--coverage-range", "0.5", "10"], "--coverage-range must satisfy 1 < LO"),
    (["--workers", "0"], "--workers must be >= 1"),
    (["--repo-id", "no slash"], "--repo-id must look like"),
    (["--separation-range", "5", "1"], "--separation-range"),
    (["--root", "{file}/ds"], "not writable"),
    (["--expert-keep-out-margin", "-0.1"], "--expert-keep-out-margin: expert_keep_out_margin must be in [0, 0.445)"),
    (["--expert-keep-out-margin", "0.5"], "expert_keep_out_margin must be in [0, 0.445) m"),
    (["--expert-keep-out-margin", "nan"], "expert_keep_out_margin must be in"),
    (["--expert", "pd", "--expert-keep-out-margin", "0.2"], "an MPC expert's setting, the expert is 'pd'"),
    (["--expert-keep-out-flank-margin", "-0.1"],
     "--expert-keep-out-flank-margin: expert_keep_out_flank_margin must be in [0, 2.0] m, got -0.1"),
    (["--expert-keep-out-flank-margin", "inf"], "expert_keep_out_flank_margin must be in [0, 2.0] m, got inf"),
    (["--expert", "pd", "--expert-keep-out-flank-margin", "0.6"],
     "expert_keep_out_flank_margin is an MPC expert's setting, the expert is 'pd'"),
    (["--expert-approach-brake", "0"], "--expert-approach-brake: expert_approach_brake must be in (0, 0.2] N/kg"),
    (["--expert-approach-brake", "nan"], "expert_approach_brake must be in (0, 0.2] N/kg (the thrust bound), got nan"),
    (["--expert", "pd", "--expert-approach-brake", "0.03"], "expert_approach_brake is an MPC expert's setting"),
    (["--target-coverage", "nan"], "--target-coverage: target_coverage must be in [0, 1], got nan"),
    (["--approach-coverage", "1.5"], "--approach-coverage: approach_coverage must be in [0, 1], got 1.5"),
    (["--approach-coverage", "0.7", "--target-coverage", "0.4"],
     "target_coverage + approach_coverage must be <= 1 (fractions of the coverage episodes), got 0.4 + 0.7"),
    (["--approach-range", "5", "3"],
     "--approach-range: approach_range must satisfy 1.1 < LO <= HI (m from the chief's centre: outside its keep-out "
     "sphere plus 10 cm), got 5.0 3.0"),
    (["--approach-range", "1.05", "3"], "approach_range must satisfy 1.1 < LO <= HI"),
    (["--approach-range", "2", "nan"], "approach_range must satisfy 1.1 < LO <= HI"),
])
def test_bad_arguments_are_clear_errors(argv, match, capsys, tmp_path):
    (tmp_path / "file").write_text("")
    with pytest.raises(SystemExit):
        rec.parse_args([a.format(file=tmp_path / "file") for a in argv])
    assert match in capsys.readouterr().err


def test_existing_root_without_resume_is_an_error(tmp_path):
    root = tmp_path / "ds"
    root.mkdir()
    out = subprocess.run([sys.executable, "-m", "lerobot_ilsrd.dataset_tools.record", "--root", str(root)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode != 0 and "--resume" in out.stderr and not any(root.iterdir())


def test_grouped_parts_hold_the_same_episodes(tmp_path):
    jobs = [rec.EpisodeJob(f"seg-{k}", seed=k, initial_state=None, steps=40) for k in range(3)]
    roots = []
    for group in (1, 2):
        root = tmp_path / f"g{group}"
        rec.create_root(root, REPO, SETTINGS)
        assert rec.run_jobs(REPO, root, jobs, SETTINGS, group=group) == 3
        roots.append(root)
    a, b = frames(load(roots[0])), frames(load(roots[1]))
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert [m["key"] for m in rec.recorded_episodes(roots[1])] == ["seg-0", "seg-1", "seg-2"]


def test_target_coverage_starts_near_the_port_nearly_still():
    """`target_coverage`: that fraction of coverage starts lies 2 cm-3 m from the port (never inside
    the chief's keep-out sphere), slower than 5 cm/s; at 0 the starts are the same as before."""
    plain, near = rec.RecordingSettings(), rec.RecordingSettings(target_coverage=0.4)
    s = np.array([rec.coverage_start(np.random.default_rng([k, 2]), near) for k in range(2000)])
    port = np.linalg.norm(s[:, :3] - np.array(TASK.target_position), axis=1)
    lo, hi = rec.TARGET_COVERAGE_RANGE
    close = port < 0.3  # log-uniform in [2 cm, 3 m): 0.4 · ln(15)/ln(150) of the starts; plain coverage: ~none
    assert abs(close.mean() - 0.4 * np.log(0.3 / lo) / np.log(hi / lo)) < 0.04 and port.min() >= lo
    assert np.linalg.norm(s[:, :3], axis=1).min() > TASK.keep_out_radius + 0.1
    assert np.mean(np.linalg.norm(s[close, 3:6], axis=1) < rec.TARGET_COVERAGE_SPEED) > 0.97
    p0 = np.array([rec.coverage_start(np.random.default_rng([k, 2]), plain) for k in range(2000)])
    assert np.mean(np.linalg.norm(p0[:, :3] - np.array(TASK.target_position), axis=1) < 0.3) < 0.01
    for k in range(20):
        np.testing.assert_array_equal(rec.coverage_start(np.random.default_rng([k, 2]), plain),
                                      rec.coverage_start(np.random.default_rng([k, 2]), rec.RecordingSettings(
                                          target_coverage=0.0)))
    assert plain.digest == rec.RecordingSettings(target_coverage=0.0).digest != near.digest


def test_approach_coverage_starts_head_at_the_chief_as_fast_as_it_can_still_stop(tmp_path):
    """`approach_coverage`: that fraction of coverage starts lies 2.5-40 m from the chief's centre,
    its velocity aimed within 2 m of the centre, at 10-100 % of the speed from which the thrust
    bound stops 10 cm outside the keep-out sphere (v² = 2·a·(ρ − R − 0.1), the closed form);
    with a target fraction the two kinds share the coverage; at 0 the starts are as before. The
    privileged MPC, started from the fastest of them, stays out of the sphere."""
    settings = rec.RecordingSettings(approach_coverage=0.5, target_coverage=0.2)
    s = np.array([rec.coverage_start(np.random.default_rng([k, 2]), settings) for k in range(3000)])
    r, v = s[:, :3], s[:, 3:6]
    rho, speed = np.linalg.norm(r, axis=1), np.linalg.norm(v, axis=1)
    t = -(r * v).sum(1) / speed ** 2  # time of closest approach on the straight line
    miss = np.linalg.norm(r + t[:, None] * v, axis=1)
    lo, hi = rec.APPROACH_COVERAGE_RANGE
    kind = np.array([np.random.default_rng([k, 2]).uniform() for k in range(3000)])  # each start's first draw
    heading = (0.2 <= kind) & (kind < 0.7)
    assert ((t > 0) & (miss <= rec.APPROACH_AIM_RADIUS + 1e-9) & (rho >= lo) & (rho <= hi))[heading].all()
    near_port = np.linalg.norm(r - np.array(TASK.target_position), axis=1) < 0.3  # as in the target test above
    port_lo, port_hi = rec.TARGET_COVERAGE_RANGE
    assert abs(heading.mean() - 0.5) < 0.04
    assert abs(near_port.mean() - 0.2 * np.log(0.3 / port_lo) / np.log(port_hi / port_lo)) < 0.03
    a, clear = min(TASK.max_thrust), TASK.keep_out_radius + 0.1
    v_stop = np.minimum(rec.APPROACH_COVERAGE_SPEED, np.sqrt(2 * a * (rho[heading] - clear)))
    ratio = speed[heading] / v_stop
    assert ratio.min() >= 0.1 - 1e-9 and ratio.max() <= 1 + 1e-9 and abs(ratio.mean() - 0.55) < 0.03
    assert speed[heading].max() > 0.95 * rec.APPROACH_COVERAGE_SPEED  # the cap binds from ~7.7 m out
    plain = rec.RecordingSettings()
    for k in range(20):
        np.testing.assert_array_equal(rec.coverage_start(np.random.default_rng([k, 2]), plain),
                                      rec.coverage_start(np.random.default_rng([k, 2]), rec.RecordingSettings(
                                          approach_coverage=0.0)))
    assert plain.digest == rec.RecordingSettings(approach_coverage=0.0).digest != rec.RecordingSettings(
        approach_coverage=0.5).digest
    with pytest.raises(ValueError, match=r"approach_coverage must be in \[0, 1\], got -0.1"):
        rec.RecordingSettings(approach_coverage=-0.1)
    # `approach_range`: every heading start within it (the same draws otherwise); the default keeps the key
    narrow = rec.RecordingSettings(approach_coverage=1.0, approach_range=(3.0, 8.0))
    rho_narrow = np.array([np.linalg.norm(rec.coverage_start(np.random.default_rng([k, 2]), narrow)[:3])
                           for k in range(500)])
    assert rho_narrow.min() >= 3.0 and rho_narrow.max() <= 8.0 and abs(np.median(rho_narrow) - np.sqrt(24)) < 0.3
    assert rec.RecordingSettings(approach_range=rec.APPROACH_COVERAGE_RANGE).digest == plain.digest != \
        rec.RecordingSettings(approach_range=(3.0, 8.0)).digest
    # the fastest start within 5 m: the expert brakes and keeps out of the sphere
    near = rho[heading] < 5.0
    start = s[heading][near][np.argmax(ratio[near])]
    expert_settings = rec.RecordingSettings(expert="mpc_privileged", expert_keep_out_margin=0.3,
                                            expert_keep_out_flank_margin=1.0)
    env = expert_settings.make_env()
    traj = rollout(env, rec.make_expert("mpc_privileged", env, **expert_settings.expert_options()), seed=0,
                   options={"initial_state": start.tolist()}, max_steps=150)
    assert np.linalg.norm(traj.states[:, :3], axis=1).min() > TASK.keep_out_radius and traj.status != "crashed"


def test_coverage_episodes_spread_over_the_state_space_and_are_recorded(tmp_path):
    settings = rec.RecordingSettings(expert="pd", episode_steps=10, coverage_steps=5, coverage_range=(2.0, 50.0),
                                     max_initial_speed=0.5, max_initial_rate=0.3)
    s = np.array([rec.coverage_start(np.random.default_rng(k), settings) for k in range(2000)])
    dist, speed = np.linalg.norm(s[:, :3], axis=1), np.linalg.norm(s[:, 3:6], axis=1)
    assert 2.0 <= dist.min() and dist.max() <= 50.0 and 1e-3 <= speed.min() and speed.max() < 0.5
    # log-uniform: as many starts in 2-10 m as in 10-50 m
    assert abs(np.mean(dist < 10.0) - 0.5) < 0.05
    assert np.allclose(np.linalg.norm(s[:, 6:10], axis=1), 1.0) and np.abs(s[:, 10:]).max() <= 0.3
    assert (s[:, 10:] < 0).any() and (s[:, 10:] > 0).any()  # rates of both signs, unlike the paper's
    assert np.linalg.norm((s[:, :3] / dist[:, None]).mean(0)) < 0.1  # directions spread over the sphere
    root = tmp_path / "ds"
    assert rec.record(REPO, root, num_episodes=1, seed=7, settings=settings, coverage_episodes=3) == 4
    meta = rec.recorded_episodes(root)
    assert [m["key"] for m in meta] == ["seed-000007", "coverage-1000007", "coverage-1000008", "coverage-1000009"]
    assert [m["length"] for m in meta] == [10, 5, 5, 5]
    assert np.allclose(meta[2]["initial_state"], rec.coverage_start(np.random.default_rng([1_000_008, 2]), settings))
    assert rec.load_settings(root) == settings
    # resuming to more coverage episodes adds only the new ones
    assert rec.record(REPO, root, num_episodes=1, seed=7, settings=settings, resume=True, coverage_episodes=4) == 5


def test_an_expert_option_goes_through_the_controller_registry():
    """The margin reaches the expert through `make_controller`, the one place controllers are
    built; a controller without that option refuses it, naming it."""
    from lerobot_ilsrd.controllers.registry import make_controller

    env = rec.RecordingSettings().make_env()
    for name in ("mpc", "mpc_privileged"):
        config = rec.make_expert(name, env, **rec.RecordingSettings(
            expert=name, expert_keep_out_margin=0.3, expert_keep_out_flank_margin=0.6,
            expert_approach_brake=0.03).expert_options()).config
        assert (config.keep_out_margin, config.keep_out_flank_margin, config.approach_brake) == (0.3, 0.6, 0.03)
        config = rec.make_expert(name, env).config
        assert (config.keep_out_margin, config.keep_out_flank_margin, config.approach_brake) == (0.1, None, None)
    with pytest.raises(ValueError, match=r"controller 'pd' takes no option keep_out_margin \(its options: none\)"):
        rec.make_expert("pd", env, keep_out_margin=0.3)
    with pytest.raises(ValueError, match=r"controller 'mpc' takes no option horizon_s "
                                         r"\(its options: keep_out_margin, keep_out_flank_margin, approach_brake\)"):
        make_controller("mpc", env, horizon_s=5)


def test_the_expert_keeps_its_keep_out_margin_round_the_chief(tmp_path):
    """From behind the chief the MPC goes round it to the port: by default it skims its planning
    margin (0.1 m), with --expert-keep-out-margin 0.3 it keeps 0.3 m, and with a flank margin of
    0.6 it keeps 0.6 m wherever it is more than 60° from the port's direction, yet still docks;
    the recorded settings say so and key the parts apart."""
    behind = [0.3, -2.0, 0.2, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0]  # the far side from the port (+y), at rest
    port = np.asarray(TASK.target_position) / np.linalg.norm(TASK.target_position)
    clearance, flank = {}, {}
    for margins in ((None, None), (0.3, None), (0.3, 0.6)):
        settings = rec.RecordingSettings(expert="mpc", expert_keep_out_margin=margins[0],
                                         expert_keep_out_flank_margin=margins[1])
        env = settings.make_env()
        traj = rollout(env, rec.make_expert("mpc", env, **settings.expert_options()), seed=0,
                       options={"initial_state": behind}, max_steps=300)  # round the chief by ~140, near the port by ~260
        r = np.linalg.norm(traj.states[:, :3], axis=1)
        angle = np.degrees(np.arccos(traj.states[:, :3] @ port / r))
        clearance[margins], flank[margins] = r.min() - TASK.keep_out_radius, r[angle > 60].min() - TASK.keep_out_radius
        assert np.linalg.norm(traj.states[-1, :3] - TASK.target_position) < 0.2  # it reached the port
    assert 0.05 < clearance[None, None] < 0.15 and 0.27 < clearance[0.3, None] < 0.35, clearance
    assert 0.57 < flank[0.3, 0.6] < 0.65 and flank[0.3, None] < 0.35, flank
    assert rec.RecordingSettings(expert="mpc", expert_keep_out_margin=0.3).digest != rec.RecordingSettings().digest
    assert rec.RecordingSettings(expert="mpc", expert_keep_out_margin=0.3, expert_keep_out_flank_margin=0.6).digest \
        != rec.RecordingSettings(expert="mpc", expert_keep_out_margin=0.3).digest
    assert "expert_keep_out" not in rec.RecordingSettings().digest  # older parts keep their keys
    root = tmp_path / "ds"
    rec.main(["--repo-id", REPO, "--root", str(root), "--num-episodes", "0", "--coverage-episodes", "1",
              "--coverage-steps", "5", "--expert-keep-out-margin", "0.3", "--expert-keep-out-flank-margin", "0.6",
              "--expert-approach-brake", "0.03"])
    recorded = rec.load_settings(root)
    assert (recorded.expert_keep_out_margin, recorded.expert_keep_out_flank_margin, recorded.expert_approach_brake) \
        == (0.3, 0.6, 0.03)
    assert recorded.digest != rec.RecordingSettings(expert="mpc", expert_keep_out_margin=0.3,
                                                    expert_keep_out_flank_margin=0.6).digest
