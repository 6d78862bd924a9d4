"""The whole demo pipeline on tiny settings: record → lerobot-train ×2 → DAgger → lerobot-eval →
benchmark → report, through the real CLIs (launched by the per-seed harness `reproduce`, which
summarises it); then it resumes without redoing a stage, and refuses other settings in the same
output dir."""

import json
import subprocess
import sys

from conftest import ENV
from lerobot_ilsrd.workflows.dagger import final_checkpoint

TINY = ["--recipe", "nominal", "--expert", "pd", "--randomize", "mild", "--dart-sigma", "0.05", "--aggregation-coeff", "-0.3", "--keep-out-features",
        "--dagger-randomize", "mild", "thrust_gain=0.8:1.0", "--history-steps", "2", "--history-encoding", "thrust_authority",
        "--authority-noise-estimate",
        "--episodes", "1", "--coverage-episodes", "2", "--episode-steps", "30",
        "--coverage-steps", "10", "--ilsrd-steps", "2", "--bc-steps", "2", "--batch-size", "4", "--dagger-rounds", "1",
        "--dagger-rollouts", "1", "--label-every", "15", "--segment-steps", "5", "--dagger-train-steps", "2",
        "--near-chief-rounds", "1", "--near-chief-rollouts", "2", "--near-chief-label-every", "15",
        "--second-dagger-rounds", "1", "--second-near-chief-rounds", "1", "--second-randomize", "mild", "noise_scale=0:2",
        "--validation-episodes", "1", "--test-episodes", "1", "--workers", "1", "--num-workers", "0"]


def demo(out, *extra):
    return subprocess.run([sys.executable, "-m", "lerobot_ilsrd.workflows.demo", "--output-dir", str(out), *TINY, *extra],
                          env=ENV, capture_output=True, text=True, timeout=900)


def test_tiny_demo_runs_every_stage_resumes_and_refuses_other_settings(tmp_path):
    first = subprocess.run([sys.executable, "-m", "lerobot_ilsrd.workflows.reproduce", "--seeds", "1000", "--output-dir",
                            str(tmp_path / "seeds"), *TINY], env=ENV, capture_output=True, text=True, timeout=900)
    assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-3000:]
    out = tmp_path / "seeds" / "seed_1000"
    summary = (tmp_path / "seeds" / "summary.md").read_text()
    assert "| 1000 | " in summary and "of 1 [" in summary
    stages = json.loads((out / "stages.json").read_text())["done"]
    assert list(stages) == ["record", "train_ilsrd", "train_vanilla_bc", "dagger", "dagger_near_chief", "second_dagger",
                            "second_dagger_near_chief", "lerobot_eval", "benchmark"]
    report = (out / "report.md").read_text()
    assert "lerobot-eval" in report and "| **total** |" in report and "| IL-SRD |" in report and "| MPC |" in report
    assert "docked at the end" in report and "300000–300000" in report
    rounds = json.loads((out / "dagger" / "dagger.json").read_text())["rounds"]
    assert [r["round"] for r in rounds] == [0, 1] and (out / "benchmark" / "fig_heldout.png").is_file()
    assert all(r["collisions"] in (0, 1) for r in rounds)  # DAgger's score counts collisions, on the recording's plants
    assert "plants drawn from the DAgger ranges (mild thrust_gain=0.8:1.0); the second pass's from mild noise_scale=0:2" \
        in report and "| collisions with the chief |" in report
    near = json.loads((out / "dagger_near_chief" / "dagger.json").read_text())
    assert near["settings"]["near_chief"] == [0.08, 5] and near["settings"]["seed"] == 570_000
    assert near["policy_path"] == str(final_checkpoint(out / "dagger"))  # it goes on from the first rounds
    for stage, before, seed in (("second_dagger", "dagger_near_chief", 580_000),
                                ("second_dagger_near_chief", "second_dagger", 585_000)):  # each from the stage before
        entry = json.loads((out / stage / "dagger.json").read_text())
        assert entry["policy_path"] == str(final_checkpoint(out / before)) and entry["settings"]["seed"] == seed
    assert entry["settings"]["near_chief"] == [0.08, 5]
    for row in ("| near-chief 1 | ", "| second 1 | ", "| second near-chief 1 | "):
        assert row in report
    assert summary.count(" → ") == 4  # rounds 0, 1, near-chief 1, second 1, second near-chief 1 scored
    assert json.loads((out / "lerobot_eval" / "eval_info.json").read_text())["overall"]["n_episodes"] == 1
    recording = json.loads((out / "dataset" / "meta" / "ilsrd_recording.json").read_text())  # the robust flags arrived
    assert recording["randomize"] and recording["dart_sigma"] == 0.05
    dagger_plants = {**recording["randomize"], "thrust_gain": [0.8, 1.0]}  # DAgger's own ranges, not the recording's
    second_plants = {**recording["randomize"], "noise_scale": [0.0, 2.0]}
    for stage, plants in (("dagger", dagger_plants), ("dagger_near_chief", dagger_plants),
                          ("second_dagger", second_plants), ("second_dagger_near_chief", second_plants)):
        validation = [json.loads(line) for line in (out / stage / "validation" / "episodes.jsonl").read_text().splitlines()]
        assert validation and all(r["env_kwargs"] == {"randomize": plants} for r in validation)
    for model in (out / "train_ilsrd" / "checkpoints" / "last" / "pretrained_model",
                  final_checkpoint(out / "second_dagger_near_chief")):
        config = json.loads((model / "config.json").read_text())  # κ and the features: trained, DAgger, tested
        assert config["aggregation_coeff"] == -0.3 and config["keep_out_features"] is True
        assert (config["history_steps"], config["history_encoding"], config["authority_noise_estimate"]) == (
            2, "thrust_authority", True)

    again = demo(out)  # finished stages are skipped
    assert again.returncode == 0 and again.stdout.count("done in an earlier run") == 9
    other = demo(out, "--seed", "7")
    assert other.returncode != 0 and "--seed (1000 there, 7 now)" in other.stderr


def test_the_demo_flies_the_robust_recipe_and_make_demo_nominal_the_paper_setting():
    """`make demo`'s default is the robust recipe, `make demo-robust` adds the near-chief rounds; the
    Makefile's `demo-nominal` line parses as the nominal one, whose settings are those of runs
    before recipes (so they resume)."""
    import shlex
    from pathlib import Path

    from lerobot_ilsrd.workflows.demo import AUTHORITY_OFF, RECIPES, parse_args, run_settings

    robust = parse_args([])
    assert (robust.randomize, robust.expert, robust.dart_sigma) == (["wide"], "mpc_privileged", 0.0)
    assert (robust.expert_keep_out_margin, robust.expert_keep_out_flank_margin) == (0.3, 1.0)
    assert robust.aggregation_coeff == -0.5 and run_settings(robust)["aggregation_coeff"] == -0.5
    assert robust.keep_out_features is False and "keep_out_features" not in run_settings(robust)  # resumes older runs
    assert robust.near_chief_rounds == 0 and "near_chief" not in run_settings(robust)  # resumes older runs
    line = (Path(__file__).parents[1] / "Makefile").read_text().split("\ndemo-robust:", 1)[1].split("\n\n", 1)[0]
    full = parse_args(shlex.split(line.split("lerobot_ilsrd.workflows.demo", 1)[1]))
    assert (full.recipe, full.near_chief_rounds, full.near_chief) == ("robust", 2, [0.08, 5])
    assert run_settings(full)["near_chief_rounds"] == 2 and str(full.output_dir).endswith("outputs/demo-robust")
    assert parse_args(["--keep-out-features"]).keep_out_features is True
    assert parse_args(["--expert-keep-out-flank-margin", "0.6"]).expert_keep_out_flank_margin == 0.6  # a flag wins
    line = (Path(__file__).parents[1] / "Makefile").read_text().split("\ndemo-nominal:", 1)[1].split("\n\n", 1)[0]
    nominal = parse_args(shlex.split(line.split("lerobot_ilsrd.workflows.demo", 1)[1]))
    assert {k: getattr(nominal, k) for k in RECIPES["nominal"]} == {
        "expert": "mpc", "randomize": None, "dart_sigma": 0.0, "expert_keep_out_margin": None,
        "expert_keep_out_flank_margin": None, "aggregation_coeff": None, "keep_out_features": False,
        "near_chief_rounds": 0, **AUTHORITY_OFF}
    assert not set(run_settings(nominal)) & {"recipe", "randomize", "dart_sigma", "expert_keep_out_margin",
                                              "expert_keep_out_flank_margin", "aggregation_coeff", "keep_out_features",
                                              "near_chief_rounds", "near_chief_rollouts", "near_chief"} \
        and run_settings(nominal)["expert"] == "mpc"
    assert run_settings(robust)["expert_keep_out_flank_margin"] == 1.0
    assert not set(run_settings(robust)) & {"dagger_randomize", "history_steps", "history_encoding"}  # resumes older runs
    line = (Path(__file__).parents[1] / "Makefile").read_text().split("\ndemo-authority:", 1)[1].split("\n\n", 1)[0]
    authority = parse_args(shlex.split(line.split("lerobot_ilsrd.workflows.demo", 1)[1]))
    assert (authority.dagger_randomize, authority.history_steps, authority.history_encoding,
            authority.near_chief_rounds) == (["authority"], 50, "thrust_authority", 3)
    assert (authority.second_randomize, authority.second_dagger_rounds, authority.second_near_chief_rounds,
            authority.authority_noise_estimate) == (["authority", "noise_scale=0:10"], 2, 1, True)
    assert robust.authority_noise_estimate is False and "authority_noise_estimate" not in run_settings(robust)
    assert {k: getattr(authority, k) for k in RECIPES["robust"] if k not in AUTHORITY_OFF and k != "near_chief_rounds"} \
        == {k: getattr(robust, k) for k in RECIPES["robust"] if k not in AUTHORITY_OFF and k != "near_chief_rounds"}
    assert str(authority.output_dir).endswith("outputs/demo-authority") and run_settings(authority)["history_steps"] == 50


def test_bad_near_chief_settings_are_refused_naming_them(capsys):
    import pytest

    from lerobot_ilsrd.workflows.demo import parse_args

    for argv, match in ((["--near-chief", "0", "5"], "--near-chief needs BRAKING > 0 (N/kg) and an integer STEPS >= 1, "
                                                      "got 0 5"),
                        (["--near-chief-rounds", "-1"], "--near-chief-rounds must be >= 0, got -1"),
                        (["--dagger-rounds", "70", "--near-chief-rounds", "1"],
                         "--dagger-rounds 70 with --dagger-rollouts 20 reach rollout seed 570020, into the next stage's "
                         "(from 570000)"),
                        (["--second-dagger-rounds", "5", "--second-near-chief-rounds", "1"],
                         "--second-dagger-rounds 5 with --dagger-rollouts 20 reach rollout seed 585020, into the next "
                         "stage's (from 585000)"),
                        (["--second-near-chief-rounds", "15"], "--second-near-chief-rounds 15 with --near-chief-rollouts "
                                                               "200 reach rollout seed 600200, into the next stage's (from "
                                                               "600000) or past the dagger range"),
                        (["--second-randomize", "noise_scale=-1:2"], "--second-randomize: "),
                        (["--history-steps", "-2"], "--history-steps must be >= 0, got -2"),
                        (["--history-encoding", "authority"], "--history-encoding authority estimates from the window: "
                                                              "it needs --history-steps >= 1, got 0"),
                        (["--dagger-randomize", "thrust_gain=1.3:0.4"], "--dagger-randomize: "),
                        (["--dagger-randomize", "heavy"], "--dagger-randomize: ")):
        with pytest.raises(SystemExit):
            parse_args(argv)
        assert match in capsys.readouterr().err
    assert parse_args(["--dagger-rounds", "70"]).dagger_rounds == 70  # no near-chief rounds (the default)
