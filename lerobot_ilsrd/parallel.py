"""Where the recorder's, DAgger's and the benchmark's worker tasks run: ``--backend local`` (a
spawned process pool on this machine, the default) or ``--backend ray`` (Ray tasks, on a local
Ray started here or the cluster at ``--ray-address``). Ray is an optional extra
(``pip install -e ".[ray]"``) and is imported only for the Ray backend.

Either way, `run_tasks` yields each result as it finishes; on an error, Ctrl-C or the caller
stopping early, the tasks in flight are killed with their worker processes and the queued ones
dropped, so what the caller saved from finished tasks is all that survives. A worker that dies
(kill -9, OOM) is a `WorkerLost`. Tasks and their results travel pickled: a task writes nothing
that the caller needs to find on a shared filesystem.
"""

from __future__ import annotations

import argparse
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator, Sequence

BACKENDS = ("local", "ray")
RAY_EXTRA = 'pip install -e ".[ray]"'


class WorkerLost(RuntimeError):
    """A worker process died (killed, out of memory) with tasks in flight."""


class BackendUnavailable(RuntimeError):
    """Ray could not be started or reached."""


def add_arguments(parser: argparse.ArgumentParser, what: str) -> None:
    """``--backend`` and ``--ray-address`` for the CLI whose worker tasks are `what`."""
    parser.add_argument("--backend", choices=BACKENDS, default="local",
                        help=f"where {what} run: 'local' (--workers spawned processes here) or 'ray' (Ray tasks, "
                             f"at most --workers at a time; the optional extra: {RAY_EXTRA})")
    parser.add_argument("--ray-address", default=None,
                        help="with --backend ray: the Ray cluster to use (e.g. 'auto', 'ray://head:10001'); "
                             "default: start a local Ray with --workers CPUs. Every node needs this package "
                             "installed (and ilsrd-benchmark's --checkpoint files at the same path); results "
                             "come back to this process, so the outputs need no shared filesystem")


def check_arguments(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Refuse ``--ray-address`` without ``--backend ray``, and ``--backend ray`` without Ray."""
    if args.ray_address is not None and args.backend != "ray":
        parser.error(f"--ray-address {args.ray_address} needs --backend ray, got --backend {args.backend}")
    if args.backend == "ray":
        try:
            import_ray()
        except ImportError as e:
            parser.error(str(e))


def import_ray():
    """The `ray` module, or an ImportError naming the extra that installs it."""
    try:
        import ray
    except ImportError as e:
        raise ImportError(f"--backend ray needs Ray, an optional extra: {RAY_EXTRA} ({e})") from None
    return ray


def connect_ray(address: str | None, workers: int):
    """Ray, connected to the cluster at `address` or to a local Ray started with `workers` CPUs
    (once per process: later calls reuse the connection, which Ray closes at exit)."""
    ray = import_ray()
    if not ray.is_initialized():
        try:
            if address is None:
                ray.init(num_cpus=workers, include_dashboard=False, configure_logging=False)
            else:
                ray.init(address=address, configure_logging=False)
        except (ConnectionError, RuntimeError, ValueError) as e:
            where = f"--ray-address {address}" if address else "a local Ray"
            raise BackendUnavailable(f"cannot start or reach {where}: {e}") from None
    return ray


def run_tasks(fn: Callable, tasks: Sequence[tuple], workers: int, backend: str = "local",
              ray_address: str | None = None) -> Iterator[tuple[int, object]]:
    """(index, fn(*tasks[index])) for every task as each finishes, at most `workers` at a time
    (`fn`, its arguments and its result must pickle; `fn` must be importable by the workers)."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "local":
        return _run_local(fn, tasks, workers)
    return _run_ray(fn, tasks, workers, ray_address)


def _worker_init(parent_pid: int) -> None:
    """Pool workers leave Ctrl-C to their parent and die with it, even when it is killed -9
    (they would otherwise go on, reparented, and block forever on their results)."""
    from tqdm import tqdm

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # tqdm's default lock is a multiprocessing one (a process's own, with spawn) that a killed
    # worker leaves registered: the resource tracker would warn of a "leaked semaphore".
    tqdm.set_lock(threading.RLock())

    def watchdog():
        while os.getppid() == parent_pid:
            time.sleep(0.2)
        os._exit(1)

    threading.Thread(target=watchdog, daemon=True).start()


def _run_local(fn, tasks, workers):
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                             initializer=_worker_init, initargs=(os.getpid(),)) as pool:
        futures = {pool.submit(fn, *args): i for i, args in enumerate(tasks)}
        try:
            for future in as_completed(futures):
                yield futures[future], future.result()
        except BrokenProcessPool as e:
            raise WorkerLost(f"a worker process died: {e}") from None
        except BaseException:
            processes = list(pool._processes.values())  # no public way before Python 3.14's kill_workers()
            pool.shutdown(wait=False, cancel_futures=True)
            for proc in processes:
                proc.kill()
            raise


def _run_ray(fn, tasks, workers, address):
    ray = connect_ray(address, workers)
    # No retries: a lost task is the caller's to redo, as with the local pool.
    remote = ray.remote(num_cpus=1, max_retries=0)(fn)
    queue = iter(enumerate(tasks))
    in_flight: dict = {}

    def submit() -> None:
        for i, args in queue:
            in_flight[remote.remote(*args)] = i
            if len(in_flight) >= workers:
                return

    try:
        submit()
        while in_flight:
            [ref], _ = ray.wait(list(in_flight), num_returns=1)
            i = in_flight.pop(ref)
            try:
                result = ray.get(ref)
            except (ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError,
                    ray.exceptions.OutOfMemoryError) as e:
                raise WorkerLost(f"a Ray worker died: {e}") from None
            submit()
            yield i, result
    except BaseException:
        for ref in in_flight:
            try:
                ray.cancel(ref, force=True)
            except Exception:  # noqa: BLE001  (a Ray already gone, e.g. after Ctrl-C reached its processes)
                pass
        raise
