"""The local backend of `parallel.run_tasks`: results, a task's error, a worker's death, stopping
early, and Ctrl-C at any moment (ProcessPoolExecutor's shutdown could deadlock there on
Python < 3.12.8, CPython gh-125451: a CI run hung on it on 2026-12-24)."""

import math
import os
import signal
import subprocess
import sys
import time

import pytest

from lerobot_ilsrd import parallel

CHILD = """
import sys, time
from lerobot_ilsrd import parallel


def task(i):
    time.sleep(0.002)
    return i


if __name__ == "__main__":
    print("started", flush=True)
    try:
        for _ in parallel.run_tasks(task, [(i,) for i in range(3000)], 2):
            pass
    except KeyboardInterrupt:
        sys.exit(130)
"""


def children() -> set[int]:
    return {int(p) for p in open(f"/proc/{os.getpid()}/task/{os.getpid()}/children").read().split()}


def test_every_result_comes_back_with_its_task_index():
    assert sorted(parallel.run_tasks(abs, [(-i,) for i in range(20)], 2)) == [(i, i) for i in range(20)]


def test_a_task_error_is_raised_here_with_the_worker_traceback():
    with pytest.raises(ValueError, match="math domain error") as info:
        list(parallel.run_tasks(math.sqrt, [(4.0,), (-1.0,)], 2))
    assert any("raised in the worker process" in note for note in info.value.__notes__)


def test_a_dead_worker_is_a_worker_lost():
    with pytest.raises(parallel.WorkerLost, match="died running task 0"):
        list(parallel.run_tasks(os._exit, [(3,)], 1))


def test_stopping_early_kills_the_workers():
    before = children()
    results = parallel.run_tasks(time.sleep, [(0,)] + [(60,)] * 3, 2)
    assert next(results) == (0, None)
    results.close()
    assert children() == before


@pytest.mark.parametrize("attempt", range(10))
def test_ctrl_c_at_any_moment_exits_at_once(attempt, tmp_path):
    # Thousands of short tasks, and a Ctrl-C from the workers' start to well after it: it lands
    # while workers start, and while tasks and results are in motion. Run this way (under runpy,
    # stderr piped), the ProcessPoolExecutor backend hung in 2 of these 10 on 2026-12-24.
    (tmp_path / "child.py").write_text(CHILD)
    proc = subprocess.Popen([sys.executable, "-c", "import runpy; runpy.run_path('child.py', run_name='__main__')"],
                            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    assert proc.stdout.readline() == "started\n"
    time.sleep(1.0 + 0.1 * attempt)
    os.killpg(proc.pid, signal.SIGINT)
    try:
        assert proc.wait(timeout=20) == 130
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
