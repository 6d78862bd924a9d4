"""ilsrd-record under faults: Ctrl-C and kill -9 with workers, two recorders on one root, a kill at
every point of the merge, parts from other settings, damaged files, flags the env would reject."""

import multiprocessing
import os
import re
import shutil
import signal
import subprocess
import time
from dataclasses import asdict

import pytest

from conftest import BIN, ENV
from lerobot_ilsrd.dataset_tools import record as rec
from lerobot_ilsrd.dataset_tools.provenance import settings_digest

REPO = "local/test_faults"
STEPS = 30
SETTINGS = rec.RecordingSettings(expert="pd", episode_steps=STEPS)
MANY = 200  # more episodes than the recorder finishes before a test's Ctrl-C, on a slow machine too


def cli(root, num_episodes, *extra):
    return [str(BIN / "ilsrd-record"), "--expert", "pd", "--episode-steps", str(STEPS), "--repo-id", REPO,
            "--root", str(root), "--num-episodes", str(num_episodes), "--part-frames", "1", *extra]


def start(root, num_episodes, *extra):
    """The CLI in its own process group (a terminal's Ctrl-C goes to the whole group); its stderr
    goes to ``proc.log`` (a pipe nobody reads could fill up and stall it)."""
    log = root.with_name(root.name + ".log")
    with open(log, "w") as f:
        # SIGINT back to its default first: a shell ignores it in commands it starts with `&`, and
        # Python then installs no KeyboardInterrupt handler (a background `make test` would fail).
        proc = subprocess.Popen(cli(root, num_episodes, *extra), env=ENV, stdout=subprocess.DEVNULL, stderr=f,
                                start_new_session=True,
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    proc.log = log
    return proc


def wait_for(condition, proc, timeout=120):
    deadline = time.monotonic() + timeout
    while not condition():
        if proc.poll() is not None:
            pytest.fail(f"recorder exited early ({proc.returncode}): {proc.log.read_text()[-2000:]}")
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


def group_empty(pgid, timeout=5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.05)
    return False


def interrupt(proc, timeout=30):
    """Ctrl-C as a terminal sends it; returns (stderr, seconds until the recorder exited)."""
    t0 = time.monotonic()
    os.killpg(proc.pid, signal.SIGINT)
    proc.wait(timeout=timeout)
    return proc.log.read_text(), time.monotonic() - t0


def saved_count(stderr: str) -> int:
    match = re.search(r"interrupted: (\d+) episodes saved in .*rerun with --resume", stderr)
    assert match, stderr[-2000:]
    return int(match.group(1))


def assert_holds(root, keys):
    """`root` loads with LeRobot and holds exactly `keys`, once each, with consistent frame counts."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    meta = rec.recorded_episodes(root)
    assert sorted(m["key"] for m in meta) == sorted(keys)
    ds = LeRobotDataset(REPO, root=root)
    assert ds.num_episodes == len(keys) and ds.num_frames == len(ds.hf_dataset) == sum(m["length"] for m in meta)


def seed_keys(n):
    return [f"seed-{s:06d}" for s in range(n)]


def add_part(root, seed, settings=SETTINGS):
    key = f"seed-{seed:06d}"
    rec.parts_dir(root).mkdir(parents=True, exist_ok=True)
    rec.record_part([rec.EpisodeJob(key, seed)], settings, rec.parts_dir(root) / key, REPO)
    return rec.parts_dir(root) / key


def copy_dataset(src, dst):
    shutil.copytree(src, dst)
    if rec.parts_dir(src).exists():
        shutil.copytree(rec.parts_dir(src), rec.parts_dir(dst))


# --------------------------------------------------------------------------- interrupts and concurrency
def test_ctrl_c_with_workers_merges_the_finished_parts_and_exits_130(tmp_path):
    root = tmp_path / "ds"
    proc = start(root, MANY, "--workers", "2")
    wait_for(lambda: rec.completed_parts(root), proc)
    # A second recorder on the same root is refused while the first runs.
    with pytest.raises(RuntimeError, match="being recorded by another process"):
        rec.record(REPO, root, MANY, 0, SETTINGS, resume=True)
    err, seconds = interrupt(proc)
    assert proc.returncode == 130 and seconds < 10, err[-2000:]
    assert group_empty(proc.pid), "a worker outlived the recorder"
    saved = saved_count(err)
    assert 1 <= saved < MANY and not rec.completed_parts(root)  # everything finished is merged
    assert_holds(root, [m["key"] for m in rec.recorded_episodes(root)])
    assert len(rec.recorded_episodes(root)) == saved


def test_second_ctrl_c_abandons_the_merge_and_exits_at_once(tmp_path):
    root = tmp_path / "ds"
    rec.record(REPO, root, 1, 0, SETTINGS)
    proc = start(root, MANY, "--resume")  # one worker: the second Ctrl-C comes after any pool is gone anyway
    wait_for(lambda: len(rec.completed_parts(root)) >= 2, proc)
    os.killpg(proc.pid, signal.SIGINT)
    # The merge Ctrl-C started is under way. (Not the staging folder alone: were every episode
    # recorded before the first Ctrl-C, it would be the normal merge's, and a second signal sent
    # before the first is delivered arrives with it as one.)
    wait_for(lambda: "merging the finished parts" in proc.log.read_text(), proc)
    wait_for(lambda: root.with_name("ds.staging").exists(), proc)
    err, seconds = interrupt(proc)
    assert proc.returncode == 130 and "merge skipped" in err and seconds < 5, err[-2000:]
    saved = saved_count(err)
    assert saved == len(rec.completed_keys(root)) >= 3
    assert_holds(root, [m["key"] for m in rec.recorded_episodes(root)])  # the root it had, or the merged one
    rec.check(root, SETTINGS)  # the parts it did not merge are intact: --resume merges them (see the kills below)


def test_a_second_ctrl_c_while_the_first_unwinds_still_skips_the_merge(tmp_path, monkeypatch, capsys, request):
    # Ctrl-C as Python's default here, whatever an earlier test in this process left behind: a
    # full-suite run on 2026-12-18 once found it not raising at this point (the file alone passes).
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    request.addfinalizer(lambda: signal.signal(signal.SIGINT, previous))
    root = tmp_path / "ds"
    rec.record(REPO, root, 1, 0, SETTINGS)
    merges = []

    def merge_cut_by_two_presses(*args):
        merges.append(args)
        try:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(10)  # the first Ctrl-C lands here
        finally:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(10)  # and the second while the first unwinds, before the recorder's handler

    monkeypatch.setattr(rec, "merge", merge_cut_by_two_presses)
    with pytest.raises(KeyboardInterrupt):
        rec.run_jobs(REPO, root, rec.seed_jobs(0, 3), SETTINGS)
    assert len(merges) == 1 and "merge skipped" in capsys.readouterr().err
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    assert len(rec.recorded_episodes(root)) == 1 and sorted(rec.completed_keys(root)) == seed_keys(3)
    rec.check(root, SETTINGS)


def test_kill_9_of_the_recorder_takes_its_workers_and_its_lock_with_it(tmp_path):
    root = tmp_path / "ds"
    proc = start(root, 60, "--workers", "2")
    parts = rec.parts_dir(root)
    wait_for(lambda: parts.is_dir() and any(p.name.endswith(".tmp") for p in parts.iterdir()), proc)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert group_empty(proc.pid), "workers outlived a kill -9 of the recorder"
    assert root.with_name("ds.lock").exists()
    with rec.root_lock(root):  # left behind, yet it blocks no one
        rec.check(root, SETTINGS)


# --------------------------------------------------------------------------- a kill at every point of the merge
# What the kill leaves beside the root at each point (with 2 parts waiting before the merge).
LEFT_AT = {"merge-aggregated": ({".staging"}, 2), "merge-staged": ({".new"}, 2),
           "merge-root-moved": ({".new", ".old"}, 2), "merge-swapped": ({".old"}, 2),
           "merge-old-removed": (set(), 2), "merge-part-removed": (set(), 1)}


def cli_with_fault(point, argv):
    os.environ[rec.FAULT_ENV] = point
    rec.main(argv)


@pytest.fixture(scope="module")
def killed_merges(tmp_path_factory):
    """For each fault point: a root with one episode and two parts waiting, and an
    `ilsrd-record --resume` on it (`main`, in a process forked from a server that imported
    the recorder once, not six slow interpreter starts) that is killed at that point."""
    assert set(LEFT_AT) == set(rec.FAULT_POINTS)
    base = tmp_path_factory.mktemp("faults")
    rec.record(REPO, base / "ds", 1, 0, SETTINGS)
    for seed in (1, 2):
        add_part(base / "ds", seed)
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload([__name__, "lerobot.datasets.aggregate", "pyarrow.parquet"])
    runs = {}
    for point in rec.FAULT_POINTS:
        root = base / point / "ds"
        copy_dataset(base / "ds", root)
        runs[point] = root, ctx.Process(target=cli_with_fault, args=(point, cli(root, 3, "--resume")[1:]))
        runs[point][1].start()
    yield runs
    for _, proc in runs.values():
        proc.kill()


@pytest.mark.parametrize("point", rec.FAULT_POINTS)
def test_a_kill_anywhere_in_the_merge_loses_and_duplicates_nothing(killed_merges, point):
    root, proc = killed_merges[point]
    proc.join(timeout=120)
    assert proc.exitcode == 137
    siblings, parts = LEFT_AT[point]
    assert {s for s in (".staging", ".new", ".old") if root.with_name("ds" + s).exists()} == siblings
    assert len(rec.completed_parts(root)) == parts and root.exists() == (point != "merge-root-moved")
    assert rec.record(REPO, root, 3, 0, SETTINGS, resume=True) == 3
    assert_holds(root, seed_keys(3))
    assert not any(root.with_name("ds" + s).exists() for s in (".staging", ".new", ".old", ".parts"))


# --------------------------------------------------------------------------- parts and files that do not fit
def test_a_part_recorded_with_other_settings_is_refused(tmp_path):
    root = tmp_path / "ds"
    stale = add_part(root, 0, rec.RecordingSettings(expert="pd", episode_steps=STEPS + 10))
    with pytest.raises(ValueError, match=rf"part {re.escape(str(stale))} was recorded with other settings"):
        rec.record(REPO, root, 2, 0, SETTINGS)
    assert stale.is_dir()  # refused, not deleted
    shutil.rmtree(stale)
    assert rec.record(REPO, root, 2, 0, SETTINGS, resume=True) == 2
    # the key of settings without target or approach coverage (at its default range), randomisation, DART or an
    # expert option is the one parts had before those fields existed
    digest = settings_digest({k: v for k, v in asdict(SETTINGS).items()
                              if k not in ("target_coverage", "approach_coverage", "approach_range", "randomize",
                                           "dart_sigma", "expert_keep_out_margin", "expert_keep_out_flank_margin",
                                           "expert_approach_brake")})
    assert SETTINGS.digest == digest
    assert all(m["length"] == STEPS and m["settings_digest"] == digest for m in rec.recorded_episodes(root))


@pytest.fixture(scope="module")
def two_episodes(tmp_path_factory):
    root = tmp_path_factory.mktemp("recorded") / "ds"
    rec.record(REPO, root, 2, 0, SETTINGS)
    return root


def truncate(path):
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def data_file(root):
    return next((root / "data").rglob("*.parquet"))


@pytest.mark.parametrize("damage, match", [
    (lambda root: truncate(data_file(root)), r"data/chunk-000/file-000\.parquet: unreadable parquet"),
    (lambda root: truncate(next((root / "meta" / "episodes").rglob("*.parquet"))), r"meta/episodes/.*unreadable"),
    (lambda root: (root / rec.EPISODES_FILE).write_text("{not json\n" + (root / rec.EPISODES_FILE).read_text()),
     r"ilsrd_episodes\.jsonl, line 1: not valid JSON"),
    (lambda root: (root / rec.EPISODES_FILE).write_text((root / rec.EPISODES_FILE).read_text().splitlines()[0] + "\n"),
     r"meta/info\.json lists 2 episodes of 60 frames, .*ilsrd_episodes\.jsonl 1 of 30"),
])
def test_a_damaged_root_is_an_error_naming_the_file(two_episodes, tmp_path, damage, match):
    root = tmp_path / "ds"
    copy_dataset(two_episodes, root)
    damage(root)
    before = sorted(p.relative_to(root) for p in root.rglob("*"))
    with pytest.raises(SystemExit) as exit_:
        rec.main(cli(root, 3, "--resume")[1:])
    assert str(exit_.value.code).startswith("ilsrd-record: error: ") and re.search(match, str(exit_.value.code))
    assert sorted(p.relative_to(root) for p in root.rglob("*")) == before  # left for the user to repair


def test_a_damaged_part_is_discarded_and_recorded_again(two_episodes, tmp_path, capsys):
    root = tmp_path / "ds"
    copy_dataset(two_episodes, root)
    good, damaged = add_part(root, 2), add_part(root, 3)
    truncate(data_file(damaged))
    assert rec.record(REPO, root, 4, 0, SETTINGS, resume=True) == 4
    assert f"discarding the damaged part {damaged}" in capsys.readouterr().err
    assert_holds(root, seed_keys(4))
    assert not good.exists()


# --------------------------------------------------------------------------- flags
@pytest.mark.parametrize("argv, match", [
    (["--action-noise-std", "nan", "0"], "--action-noise-std must be finite, got [nan, 0.0]"),
    (["--obs-noise-std", "inf"], "--obs-noise-std must be finite"),
    (["--max-initial-rate", "nan"], "--max-initial-rate must be finite"),
    (["--seed", "-1"], "--seed must be >= 0, got -1"),
    (["--separation-range", "300", "400"], "the env rejects these settings: separation_range must satisfy"),
    (["--max-initial-rate", "15"], "the env rejects these settings: max_initial_rate"),
    (["--coverage-range", "2", "250"], "--coverage-range must stay below the env's max_distance (200)"),
    (["--max-initial-speed", "12"], "--max-initial-speed must stay below the env's max_speed (9)"),
])
def test_flags_are_checked_before_anything_is_written(argv, match, tmp_path, capsys):
    with pytest.raises(SystemExit):
        rec.parse_args(["--root", str(tmp_path / "ds"), *argv])
    assert match in capsys.readouterr().err and not any(tmp_path.iterdir())
