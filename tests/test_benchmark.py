"""ilsrd-benchmark on a tiny run: table, JSON and figures, metrics equal to the metrics module's."""

import json
import subprocess

import gymnasium as gym
import numpy as np
import pytest

import lerobot_ilsrd  # noqa: F401
from lerobot_ilsrd.benchmark import run as bench
from lerobot_ilsrd.benchmark.protocols import make_protocol
from lerobot_ilsrd.envs import metrics
from lerobot_ilsrd.envs.rollout import rollout, rollout_batch
from lerobot_ilsrd.controllers.policy import PolicyController


def test_tiny_benchmark_writes_table_json_figures_and_resumes(checkpoint, tmp_path, capsys):
    out = tmp_path / "bench"
    argv = ["--controllers", "pd,ilsrd", "--checkpoint", f"ilsrd={checkpoint}", "--protocols", "paper,disturbed",
            "--initial-states", "1", "--runs", "1", "--episode-steps", "60", "--output-dir", str(out)]
    bench.main(argv)
    report = (out / "report.md").read_text()
    assert "| PD |" in report and "| IL-SRD |" in report and "ATTP" in report
    assert (out / "fig_paper.png").stat().st_size > 10_000 and (out / "fig_disturbed.png").is_file()
    results = json.loads((out / "results.json").read_text())
    assert len(results["episodes"]) == 4
    task = metrics.DockingTask.from_env(gym.make("SpacecraftDocking-v0"))
    for row in results["episodes"]:
        traj = np.load(out / row["trajectory"])
        assert len(traj["actions"]) == 60
        expected = {**metrics.episode_metrics(traj["states"], traj["actions"], task),
                    "collided": row["status"] == "crashed", "filter_interventions": 0, "filter_backups": 0}
        assert row["metrics"] == json.loads(json.dumps(expected))
    paper = make_protocol("paper", initial_states=1, runs=1)
    assert results["episodes"][0]["initial_state"] == list(paper.episodes[0].initial_state)
    lines = (out / "episodes.jsonl").read_text().count("\n")
    bench.main(argv)  # resumed: nothing is run again
    assert (out / "episodes.jsonl").read_text().count("\n") == lines


def test_batched_policy_rollout_equals_one_env_at_a_time(checkpoint):
    controller = PolicyController(checkpoint)
    starts = [{"seed": 3, "options": None}, {"seed": 4, "options": None}]
    envs = [gym.make("SpacecraftDocking-v0", max_episode_steps=30) for _ in starts]
    batched = rollout_batch(envs, controller, starts)
    for start, traj in zip(starts, batched):
        single = rollout(gym.make("SpacecraftDocking-v0", max_episode_steps=30), controller, **start)
        assert np.allclose(single.actions, traj.actions, atol=1e-5) and single.status == traj.status


def test_workers_give_the_same_episodes_as_one_process(tmp_path):
    """MPC episodes over 2 spawned workers: the same rows (metrics, status, trajectories) as in one process."""
    common = ["--controllers", "mpc,pd", "--protocols", "heldout", "--episodes", "3", "--episode-steps", "40"]
    bench.main([*common, "--output-dir", str(tmp_path / "one")])
    bench.main([*common, "--workers", "2", "--output-dir", str(tmp_path / "two")])
    one, two = (json.loads((tmp_path / d / "results.json").read_text())["episodes"] for d in ("one", "two"))
    assert [r["key"] for r in one] == [r["key"] for r in two] and len(one) == 6
    for a, b in zip(one, two):
        assert a["metrics"] == b["metrics"] and a["status"] == b["status"]
        np.testing.assert_array_equal(np.load(tmp_path / "one" / a["trajectory"])["actions"],
                                      np.load(tmp_path / "two" / b["trajectory"])["actions"])


@pytest.mark.parametrize("argv, match", [
    (["--controllers", "mpc,foo"], "unknown controller 'foo'"),
    (["--controllers", "ilsrd"], "needs --checkpoint ilsrd=PATH"),
    (["--protocols", "lunar"], "unknown protocol 'lunar'"),
    (["--checkpoint", "ilsrd=/nonexistent"], "does not exist"),
    (["--runs", "0"], "--runs must be >= 1"),
    (["--workers", "0"], "--workers must be >= 1"),
])
def test_bad_arguments_are_clear_errors(argv, match, capsys):
    with pytest.raises(SystemExit):
        bench.parse_args(argv)
    assert match in capsys.readouterr().err


def test_ablation_trains_variants_with_dagger_per_seed_and_resumes(tiny_dataset, tiny_ablation, tmp_path):
    """Three variants for one seed through the real CLIs, two runs at once: the base (trained and
    its DAgger round) and the zero target (the same) side by side, each on one torch thread with
    its output in its run directory, then an inference-time variant on the base's final
    checkpoint; the dataset is copied per run and the original never grows; a rerun (one run at
    a time) in the moved output dir recomputes nothing; other settings are refused. The run is
    the shared `tiny_ablation` (the Ray tests compare with it); moved here, it is put back."""
    from conftest import ENV, run

    from lerobot_ilsrd.dataset_tools.provenance import dataset_digest

    out, log = tiny_ablation.out, tiny_ablation.log  # the default config was found outside the checkout
    events = [line.split(":")[0] for line in log.splitlines() if "training" in line and line.startswith("[ablation]")]
    assert set(events[:2]) == {"[ablation] training IL-SRD (ours), seed 7",
                               "[ablation] training Zero Initial Target, seed 7"}, log  # both started before
    assert events[2].startswith("[ablation] finished training"), log                   # either ended
    text = (out / "ablation.md").read_text()
    assert "| Zero Initial Target | " in text
    assert "| w/o temporal aggregation |" in text and "1 DAgger rounds" in text
    assert dataset_digest(tiny_dataset) == tiny_ablation.dataset_digest
    zero = out / "zero_initial_target" / "seed_7"
    cfg = json.loads((zero / "train" / "checkpoints" / "last" / "pretrained_model" / "config.json").read_text())
    assert cfg["decoder_target"] == "zero"
    rounds = json.loads((zero / "dagger" / "dagger.json").read_text())["rounds"]
    assert [r["round"] for r in rounds] == [1] and rounds[0]["segments"] > 0  # no validation: no round 0
    assert dataset_digest(zero / "dataset") != tiny_ablation.dataset_digest  # DAgger grew the run's own copy
    assert f"(OMP_NUM_THREADS=1, output: {zero / 'train.log'})" in log
    assert "End of training" in (zero / "train.log").read_text()  # lerobot-train's own output
    derived = json.loads((out / "w_o_temporal_aggregation" / "seed_7" / "pretrained_model" / "config.json").read_text())
    assert derived["temporal_aggregation"] is False and derived["n_action_steps"] is None
    base_final = out / "il_srd__ours" / "seed_7" / "dagger" / "round_01" / "checkpoints" / "last" / "pretrained_model"
    assert (base_final / "model.safetensors").read_bytes() == (
        out / "w_o_temporal_aggregation" / "seed_7" / "pretrained_model" / "model.safetensors").read_bytes()
    summary = json.loads((out / "ablation.json").read_text())["summaries"]
    assert summary["Zero Initial Target"]["episodes"] == {"7": 2}
    episodes = {p.relative_to(out): p.read_text().count("\n") for p in out.rglob("episodes.jsonl")}
    assert len(episodes) == 3 and set(episodes.values()) == {2}
    moved = tmp_path / "moved"
    out.rename(moved)  # a run folder moved (to another disk, say) still resumes
    try:
        argv = [moved if a == out else a for a in tiny_ablation.argv]
        log = run(argv, cwd=tmp_path).stdout  # resumed: nothing trained or evaluated again
        assert "[ablation] training" not in log and "round 1: done before" in log, log
        assert {p.relative_to(moved): p.read_text().count("\n") for p in moved.rglob("episodes.jsonl")} == episodes
        argv[argv.index("--steps") + 1] = "3"
        again = subprocess.run([str(a) for a in argv], cwd=tmp_path, env=ENV, capture_output=True,
                               text=True, timeout=300)
        assert again.returncode != 0 and "made with other steps" in again.stderr  # never mixed with the 2-step one
    finally:
        moved.rename(out)


def test_ablation_history_variant_on_validation_seeds_and_randomised_plants(tiny_dataset, tmp_path):
    """A choice's ablation: the history variant (named only) beside the base, scored on
    validation seeds on plants drawn per episode, each compared with the base on the same
    episodes (McNemar); the history run trains with history_steps through lerobot-train."""
    from conftest import BIN, REPO, run

    from lerobot_ilsrd.benchmark import ablation
    from lerobot_ilsrd.benchmark.run import load_done

    history = f"IL-SRD + history ({ablation.HISTORY_STEPS} steps)"
    out = tmp_path / "abl"
    run([BIN / "ilsrd-ablation", "--dataset-root", tiny_dataset, "--repo-id", REPO, "--variants",
         f"IL-SRD (ours),{history}", "--seeds", "7", "--steps", "2", "--dagger-rounds", "0", "--episodes", "2",
         "--episode-steps", "30", "--seed", "100000", "--randomize", "mass_factor=1.4:1.5", "--jobs", "2",
         "--output-dir", out],
        cwd=tmp_path)
    text = (out / "ablation.md").read_text()
    assert "validation seeds 100000-100001" in text and '{"mass_factor": [1.4, 1.5]}' in text
    row = next(line for line in text.splitlines() if line.startswith(f"| {history} |"))
    assert "(p = " in row.split("|")[-2]  # the last cell: against the base
    assert next(line for line in text.splitlines() if line.startswith("| IL-SRD (ours) |")).endswith("| — |")
    run_dir = out / ablation.slug(history) / "seed_7"
    cfg = json.loads((run_dir / "train" / "checkpoints" / "last" / "pretrained_model" / "config.json").read_text())
    assert cfg["history_steps"] == ablation.HISTORY_STEPS
    rows = list(load_done(run_dir).values())
    assert len(rows) == 2 and {r["seed"] for r in rows} == {100_000, 100_001}
    assert all(r["env_kwargs"] == {"randomize": {"mass_factor": [1.4, 1.5]}} for r in rows)
    paired = json.loads((out / "ablation.json").read_text())["paired_with_base"][history]
    assert paired["better"] + paired["worse"] <= 2 and 0 < paired["p"] <= 1


def test_ablation_seeds_and_variants_are_checked(tiny_dataset, capsys):
    from lerobot_ilsrd.benchmark import ablation

    base = ["--dataset-root", str(tiny_dataset)]
    assert all(v.in_default for v in ablation.parse_args(base).variants.values())
    assert not any("history" in name for name in ablation.parse_args(base).variants)
    assert ablation.parse_args(base).seed_role == "test"
    assert ablation.parse_args(base + ["--seed", "100000"]).seed_role == "validation"
    for argv, match in ((["--seed", "0"], "--seed 0 with 20 episode(s) leaves the test seed range"),
                        (["--seed", "199990"], "leaves the validation seed range"),
                        (["--randomize", "mass_factor=2:1"], "--randomize: "),
                        (["--randomize", "gain=1:2"], "--randomize: ")):
        with pytest.raises(SystemExit):
            ablation.parse_args(base + argv)
        assert match in capsys.readouterr().err


def test_paired_matches_episodes_across_folders_and_tests_them(tmp_path, capsys):
    """ilsrd-paired on real benchmark folders: two controllers' rows matched episode by episode
    (only shared episodes), counted per env setting and tested with McNemar."""
    from lerobot_ilsrd.benchmark import paired

    common = ["--protocols", "heldout,disturbed", "--initial-states", "1", "--runs", "2", "--episode-steps", "30"]
    bench.main(["--controllers", "pd,pid", "--episodes", "3", *common, "--output-dir", str(tmp_path / "both")])
    bench.main(["--controllers", "pid", "--episodes", "2", *common, "--output-dir", str(tmp_path / "pid")])
    capsys.readouterr()
    results = paired.compare([tmp_path / "both"], [tmp_path / "pid"], ("pd", None))
    heldout, disturbed = results["test", "{}"], next(v for k, v in results.items() if "obs_noise_std" in k[1])
    assert heldout["pairs"] == 2 and disturbed["pairs"] == 2  # pid's folder has 2 of the 3 held-out seeds
    assert {role for role, _ in results} == {"test", "paper_runs"}  # seed roles never pooled
    rows = bench.load_done(tmp_path / "both")
    pd_ok = {r["seed"]: r["metrics"]["success"] for r in rows.values() if r["controller"] == "pd" and not r["env_kwargs"]}
    assert heldout["a_docked"] == sum(pd_ok[300_000 + i] for i in range(2))
    assert heldout["p"] == metrics.mcnemar([pd_ok[300_000 + i] for i in range(2)], [
        r["metrics"]["success"] for r in sorted((r for r in bench.load_done(tmp_path / "pid").values()
                                                 if not r["env_kwargs"]), key=lambda r: r["seed"])])["p"]
    paired.main(["--a", str(tmp_path / "both"), "--b", str(tmp_path / "pid"), "--controllers", "pd", "pid",
                 "--names", "PD", "PID"])
    assert "| PD: docked (collisions) | PID: docked (collisions) |" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="several controllers or checkpoints"):
        paired.main(["--a", str(tmp_path / "both"), "--b", str(tmp_path / "pid")])
    with pytest.raises(SystemExit):
        paired.main(["--a", str(tmp_path / "both"), "--b", str(tmp_path / "pid"), str(tmp_path)])
    assert "need as many folders" in capsys.readouterr().err


def test_ablation_stage_failure_with_parallel_runs_names_its_log(tiny_dataset, tmp_path):
    """A training that fails while another runs beside it (Vanilla BC, from its own preset, for
    100k steps) ends the command with an error naming the failed stage's log, and the other
    training is ended with it."""
    from conftest import BIN, ENV, REPO

    from lerobot_ilsrd.presets import preset_path

    config = json.loads(preset_path("ilsrd_cpu").read_text())
    config["policy"]["chunk_size"] = 0
    (tmp_path / "bad.json").write_text(json.dumps(config))
    out = tmp_path / "abl"
    failed = subprocess.run([str(a) for a in [
        BIN / "ilsrd-ablation", "--dataset-root", tiny_dataset, "--repo-id", REPO, "--config-path", tmp_path / "bad.json",
        "--variants", "IL-SRD (ours),Vanilla BC + DAgger", "--seeds", "7", "--steps", "100000", "--dagger-rounds", "0",
        "--episodes", "1", "--episode-steps", "30", "--jobs", "2", "--output-dir", out]],
        cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=300)
    assert failed.returncode != 0
    assert "failed (its output: " in failed.stderr and "train.log); rerun the same command to resume" in failed.stderr
    assert "chunk_size" in "".join(p.read_text() for p in out.rglob("train.log"))
    assert "Traceback" not in failed.stderr
    assert subprocess.run(["pgrep", "-f", str(out)], capture_output=True).returncode == 1  # none left
    bc = out / "vanilla_bc___dagger" / "seed_7"
    assert (bc / "run.json").is_file() and not (bc / "train" / "checkpoints").exists()


def test_ablation_summary_is_mean_and_spread_over_seeds():
    from lerobot_ilsrd.benchmark import ablation

    def ep(success, ttp, cs, collided=False):
        return {"success": success, "ttp": ttp, "trp": 0.0, "sec": 1.0, "esr": -1.0, "cs": cs, "dock_step": None,
                "collided": collided}

    s = ablation.variant_summary({1: [ep(True, 0.1, 10), ep(False, 0.3, None, True)], 2: [ep(True, 0.5, None)] * 2})
    assert s["docked"] == {1: 1, 2: 2} and s["pooled_rate"] == 0.75 and s["collisions"] == 1
    assert s["ttp"]["mean"] == pytest.approx(0.35) and s["ttp"]["std"] == pytest.approx(0.15)
    assert s["cs"] == {"mean": 10.0, "std": 0.0, "seeds": 1}  # seed 2 never settles
    row = ablation.table({"X": s}).splitlines()[-1]
    assert row.startswith("| X | 1/2, 2/2 | 75% [") and "] | 1/4 | " in row and "10 ± 0 (1 seeds)" in row


def test_collision_sites_against_closed_forms_and_a_real_benchmark_folder(tmp_path, capsys):
    """The site of a collision: a straight run in from the far side hits at the angle the
    geometry gives, at the speed it flew, and never neared the port; an overshoot after the port
    is "at the port"; the peak braking counts only what is commanded inside 5 m while closing;
    the ram controller's crashes in a real benchmark folder are all counted."""
    from lerobot_ilsrd.benchmark import collisions
    from lerobot_ilsrd.envs.task import TASK

    port = np.asarray(TASK.target_position)
    line = np.zeros((50, 13))
    line[:, 1] = np.linspace(-3.0, -0.99, 50)  # along −y, into the chief's far side
    line[:, 4] = 0.2  # m/s towards the chief
    site = collisions.collision_site(line)
    assert not site["at_port"] and site["closing_speed"] == pytest.approx(0.2)
    assert site["angle_deg"] == pytest.approx(np.degrees(np.arccos(-port[1] / np.linalg.norm(port))))
    overshoot = np.zeros((3, 13))
    overshoot[:, :3] = [port * 1.5, port * 1.05, port / np.linalg.norm(port) * 0.99]
    assert collisions.collision_site(overshoot) == {"at_port": True, "angle_deg": pytest.approx(0.0, abs=1e-5),
                                                    "closing_speed": 0.0}
    # Braking along r̂ = −y (away from the chief) at 0.05 N/kg, once 0.08, while closing; a larger
    # push outside 5 m and one while receding (the last state, moving out) do not count.
    actions = np.zeros((49, 6))
    actions[:, 1] = -0.05
    actions[30, 1] = -0.08
    far = np.concatenate([[[0.0, -8.0] + [0.0] * 11], line])  # one state 8 m out, first
    far[0, 4] = 0.2
    assert collisions.peak_braking(far, np.concatenate([[[0, -0.15, 0, 0, 0, 0]], actions])) == pytest.approx(0.08)
    receding = line[::-1].copy()
    receding[:, 4] = -0.2  # moving out along −y
    assert collisions.peak_braking(receding, actions) is None

    bench.main(["--controllers", "ram", "--protocols", "heldout", "--episodes", "2", "--episode-steps", "600",
                "--output-dir", str(tmp_path / "ram")])
    rows = list(bench.load_done(tmp_path / "ram").values())
    assert all(r["status"] == "crashed" for r in rows)
    c = collisions.collisions([tmp_path / "ram", tmp_path / "ram"])[("test", "{}")]
    assert c["episodes"] == 4 and c["collisions"] == 4 and c["at_port"] + c["on_the_way_in"] == 4
    assert c["repeated_starts"] == [300_000, 300_001]  # the same folder twice: every start repeats
    assert len(c["peak_braking"]["collisions"]) == 2 and c["peak_braking"]["others"] == []
    capsys.readouterr()
    collisions.main([str(tmp_path / "ram")])
    assert "| test | `{}` | 2 | 2 |" in capsys.readouterr().out


def test_braking_fit_selects_approaches_and_compares_braking_against_closed_forms(checkpoint, tiny_dataset, capsys):
    """The offline fit test: frames are chosen by distance from the chief's centre and closing
    speed as hand-placed states say; a controller braking at half its labels shows a shortfall of
    the other half and a perfect correlation; every action is a first one after a reset; the CLI
    on a real checkpoint and recording counts every frame when the range takes them all, and
    refuses bad ranges naming the flag."""
    from lerobot_ilsrd.benchmark import braking_fit

    states = np.zeros((4, 13))
    states[:, 0] = [3.0, 3.0, 8.0, 1.0]  # m along x from the chief's centre
    states[:, 3] = [-0.6, 0.6, -0.6, -0.6]  # m/s: closing, receding, closing (too far), closing (too near)
    assert braking_fit.approach_mask(states, 2.0, 5.0, 0.5).tolist() == [True, False, False, False]

    class HalfBrake:  # thrust along r̂ at half the label's magnitude, scaled per state
        resets = 0

        def reset(self):
            self.resets += 1

        def act_batch(self, s):
            r = s[:, :3] / np.linalg.norm(s[:, :3], axis=1, keepdims=True)
            return np.c_[r * (0.05 * np.abs(s[:, :1])), np.zeros((len(s), 3))]

    rng = np.random.default_rng(1)
    s = np.zeros((1200, 13))
    s[:, :3] = rng.normal(size=(1200, 3)) * 3
    s[:, 3:6] = -s[:, :3] * 0.3  # every frame closes on the chief's centre
    controller = HalfBrake()
    labels = 2 * controller.act_batch(s)
    r = braking_fit.fit(controller, s, labels, braking_fit.approach_mask(s, 2.0, 5.0, 0.5))
    mask = braking_fit.approach_mask(s, 2.0, 5.0, 0.5)
    half = 0.05 * np.abs(s[mask, 0])
    assert r["frames"] == mask.sum() > 10 and r["correlation"] == pytest.approx(1.0)
    assert r["policy"] == pytest.approx(np.percentile(half, [50, 90]).tolist())
    assert r["shortfall"] == pytest.approx(float(np.median(half)))
    assert controller.resets == -(-(mask.sum() + len(s)) // braking_fit.BATCH)  # one reset a batch (all 1,200 sampled)

    frames = len(braking_fit.dataset_frames(tiny_dataset)[0])
    braking_fit.main([str(checkpoint), str(tiny_dataset), "--range", "0", "1e6", "--min-closing=-1e6"])
    out = capsys.readouterr().out
    assert f"closing at >= -1e+06 m/s: {frames}\n" in out and "median thrust error over" in out
    for bad, message in ((["--range", "5", "2"], "--range needs 0 <= LOW < HIGH (m), got 5 2"),
                         (["--min-closing", "nan"], "--min-closing must be finite, got nan")):
        with pytest.raises(SystemExit):
            braking_fit.main([str(checkpoint), str(tiny_dataset), *bad])
        assert message in capsys.readouterr().err
