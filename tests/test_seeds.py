"""Seed ranges: disjoint by construction, and every command keeps to its role's range."""

import pytest

from lerobot_ilsrd.benchmark import run as bench
from lerobot_ilsrd.benchmark.protocols import make_protocol
from lerobot_ilsrd.dataset_tools import record as rec
from lerobot_ilsrd.dataset_tools import seeds


def test_ranges_are_disjoint_and_overlaps_are_caught():
    spans = sorted(seeds.SEED_RANGES.values(), key=lambda r: r.start)
    assert all(a.stop <= b.start for a, b in zip(spans, spans[1:]))
    with pytest.raises(AssertionError, match="overlap"):
        seeds._assert_disjoint({"a": range(0, 10), "b": range(9, 20)})


def test_every_role_draws_from_its_own_range():
    jobs = rec.seed_jobs(0, 3) + rec.coverage_jobs(0, 3, rec.RecordingSettings(coverage_steps=5))
    assert [seeds.role_of(j.seed) for j in jobs] == ["record"] * 3 + ["coverage"] * 3
    paper = make_protocol("paper", initial_states=2, runs=2)
    assert {seeds.role_of(e.seed) for e in paper.episodes} == {"paper_runs"}
    heldout = make_protocol("heldout", episodes=3)
    assert {seeds.role_of(e.seed) for e in heldout.episodes} == {"test"}


@pytest.mark.parametrize("argv, match", [
    (["--seed", "19990", "--num-episodes", "20"], "leaves the record seed range"),
    (["--seed", "100000"], "leaves the record seed range"),
])
def test_recorder_refuses_seeds_outside_its_range(argv, match, capsys):
    with pytest.raises(SystemExit):
        rec.parse_args(argv)
    assert match in capsys.readouterr().err


def test_benchmark_heldout_seeds_are_validation_or_test(capsys):
    with pytest.raises(SystemExit):
        bench.parse_args(["--protocols", "heldout", "--seed", "0"])
    assert "validation or test seed range" in capsys.readouterr().err
    assert bench.parse_args(["--protocols", "heldout", "--seed", "100000"]).seed == 100_000
