"""Where the worker tasks of the recorder, DAgger, the benchmark, the sweep and the ablation run:
``--backend local`` (a spawned process pool on this machine, the default) or ``--backend ray``
(Ray tasks, on a local Ray started here or the cluster at ``--ray-address``). Ray is an optional
extra (``pip install -e ".[ray]"``) and is imported only for the Ray backend.

Either way, `run_tasks` yields each result as it finishes; on an error, Ctrl-C or the caller
stopping early, the tasks in flight are killed with their worker processes and the queued ones
dropped, so what the caller saved from finished tasks is all that survives. A worker or node that
dies (kill -9, OOM, a node lost) is a `WorkerLost`, unless the task was given Ray retries
(`retries`: Ray runs it again, on another node if need be). Tasks and their results travel
pickled, and so do their input folders (`ship` / `local_copy`: a dataset or a checkpoint goes
through Ray's object store once and is unpacked in each worker's temp dir), so no node needs a
shared filesystem.
"""

from __future__ import annotations

import argparse
import io
import os
import shutil
import signal
import socket
import sys
import tarfile
import tempfile
import threading
import time
import traceback
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

BACKENDS = ("local", "ray")
RAY_EXTRA = 'pip install -e ".[ray]"'
CONNECT_TIMEOUT_S = 10.0  # for --ray-address to answer (ray.init itself would retry for minutes)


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
                        help="with --backend ray: the Ray cluster to use ('HOST:6379' of a `ray start --head`, "
                             "'auto', 'ray://HEAD:10001'); default: start a local Ray with --workers CPUs. Every "
                             "node needs this package installed; inputs (datasets, checkpoints) and results travel "
                             "through Ray, so no node needs a shared filesystem")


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


def _check_reachable(address: str) -> None:
    """Refuse, within `CONNECT_TIMEOUT_S`, a cluster address nothing answers at ('auto' is first
    resolved as Ray resolves it: RAY_ADDRESS, else the last `ray start` on this machine)."""
    if address == "auto":
        try:  # Ray's own resolution (a private function: without it, Ray resolves 'auto' itself)
            from ray._private.services import canonicalize_bootstrap_address
        except ImportError:
            return
        try:
            resolved = canonicalize_bootstrap_address("auto")
        except (ConnectionError, ValueError) as e:
            raise BackendUnavailable(f"--ray-address auto: no Ray cluster found ({e})") from None
        if resolved is None:
            raise BackendUnavailable("--ray-address auto: no Ray cluster found (start one with `ray start --head`)")
        address = resolved
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not port.isdigit():
        raise BackendUnavailable(f"--ray-address {address}: expected HOST:PORT, 'auto' or ray://HOST:PORT")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as e:
        raise BackendUnavailable(f"nothing answers there within {CONNECT_TIMEOUT_S:g} s "
                                 f"({e.strerror or e}); is `ray start --head` running there?") from None


def connect_ray(address: str | None, workers: int):
    """Ray, connected to the cluster at `address` or to a local Ray started with `workers` CPUs
    (once per process: later calls reuse the connection, which Ray closes at exit). Says on stderr
    what it connected to: nodes, CPUs, GPUs."""
    ray = import_ray()
    if not ray.is_initialized():
        try:
            if address is None:
                # address="local": a new Ray here, even where a `ray start` (or a test cluster) left its address
                ray.init(address="local", num_cpus=workers, include_dashboard=False, configure_logging=False)
            else:
                _check_reachable(address)
                ray.init(address=address, configure_logging=False)
        except (ConnectionError, RuntimeError, ValueError) as e:
            where = f"--ray-address {address}" if address else "a local Ray"
            raise BackendUnavailable(f"cannot start or reach {where}: {str(e).splitlines()[0]}") from None
        nodes = [n for n in ray.nodes() if n["Alive"]]
        total = Counter()
        for n in nodes:
            total.update(n["Resources"])
        print(f"[ray] {'local Ray' if address is None else address}: {len(nodes)} node(s), {total['CPU']:g} CPUs, "
              f"{total.get('GPU', 0):g} GPUs", file=sys.stderr, flush=True)
    return ray


def run_tasks(fn: Callable, tasks: Sequence[tuple], workers: int, backend: str = "local",
              ray_address: str | None = None, *, num_cpus: float = 1, num_gpus: float = 0,
              retries: int = 0) -> Iterator[tuple[int, object]]:
    """(index, fn(*tasks[index])) for every task as each finishes, at most `workers` at a time
    (`fn`, its arguments and its result must pickle; `fn` must be importable by the workers).
    On Ray each task asks for `num_cpus` and `num_gpus`, and one lost with its worker or node is
    run again up to `retries` times (for tasks safe to repeat); at the end, the tasks per node go
    to stderr."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "local":
        return _run_local(fn, tasks, workers)
    return _run_ray(fn, tasks, workers, ray_address, num_cpus, num_gpus, retries)


def _worker_init(parent_pid: int) -> None:
    """Local workers leave Ctrl-C to their parent and die with it, even when it is killed -9
    (they would otherwise go on, reparented, and block forever on their pipes)."""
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


def _worker_loop(conn, fn: Callable, parent_pid: int) -> None:
    """A local worker: runs each task its parent sends, answers (True, result) or (False, error),
    until the parent closes the pipe."""
    _worker_init(parent_pid)
    while True:
        try:
            args = conn.recv()
        except EOFError:
            return
        try:
            answer = (True, fn(*args))
        except Exception as e:
            e.add_note(f"raised in the worker process {os.getpid()}:\n{traceback.format_exc()}")
            answer = (False, e)
        try:
            conn.send(answer)
        except Exception as e:  # an unpicklable result or error
            conn.send((False, RuntimeError(f"{fn.__name__}: its answer would not pickle: {e!r}")))


def _run_local(fn, tasks, workers):
    """The local backend: `workers` spawned processes, each fed one task at a time through its
    own pipe. Not ProcessPoolExecutor: on Python < 3.12.8, killing its workers to stop early can
    deadlock its shutdown (CPython gh-125451), and a Ctrl-C then hangs instead of exiting."""
    import multiprocessing as mp
    from multiprocessing.connection import wait

    ctx = mp.get_context("spawn")
    queue = list(enumerate(tasks))[::-1]
    procs, idle, busy = [], [], {}  # busy: the pipe of each worker with a task -> its task's index
    try:
        for _ in range(min(workers, len(queue))):
            conn, child = ctx.Pipe()
            proc = ctx.Process(target=_worker_loop, args=(child, fn, os.getpid()), daemon=True)
            procs.append((proc, conn))
            proc.start()
            child.close()  # the worker holds the only other end: its death reads as EOF here
            idle.append(conn)
        while queue or busy:
            while queue and idle:
                conn = idle.pop()
                index, args = queue.pop()
                busy[conn] = index
                try:
                    conn.send(args)
                except OSError:  # a broken pipe: the worker died idle
                    raise WorkerLost(f"a worker process died before task {index}") from None
            for conn in wait(list(busy)):
                try:
                    ok, value = conn.recv()
                except EOFError:
                    raise WorkerLost(f"a worker process died running task {busy[conn]}") from None
                index = busy.pop(conn)
                idle.append(conn)
                if not ok:
                    raise value
                yield index, value
    finally:  # the tasks in flight are killed with their workers; idle workers go too
        for proc, conn in procs:
            if proc.pid is not None:
                proc.kill()
        for proc, conn in procs:
            if proc.pid is not None:
                proc.join()
            conn.close()


def _on_node(fn: Callable, *args) -> tuple[str, object]:
    """fn(*args) in a Ray task, with the id of the node that ran it."""
    import ray

    return ray.get_runtime_context().get_node_id(), fn(*args)


def _run_ray(fn, tasks, workers, address, num_cpus, num_gpus, retries):
    ray = connect_ray(address, workers)
    # Retries off by default: a lost task is the caller's to redo, as with the local pool. The
    # task's name stays fn's, which is what its worker's process title shows (ray::<name>).
    remote = ray.remote(_on_node).options(name=fn.__name__, num_cpus=num_cpus, num_gpus=num_gpus,
                                          max_retries=retries)
    queue = iter(enumerate(tasks))
    in_flight: dict = {}
    per_node: Counter = Counter()

    def submit() -> None:
        for i, args in queue:
            in_flight[remote.remote(fn, *args)] = i
            if len(in_flight) >= workers:
                return

    try:
        submit()
        while in_flight:
            [ref], _ = ray.wait(list(in_flight), num_returns=1)
            i = in_flight.pop(ref)
            try:
                node, result = ray.get(ref)
            except (ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError,
                    ray.exceptions.OutOfMemoryError, ray.exceptions.ObjectLostError) as e:
                raise WorkerLost(f"a Ray worker died ({type(e).__name__}): {str(e).splitlines()[0]}") from None
            per_node[node] += 1
            submit()
            yield i, result
    except BaseException:
        for ref in in_flight:
            try:
                ray.cancel(ref, force=True)
            except Exception:  # noqa: BLE001  (a Ray already gone, e.g. after Ctrl-C reached its processes)
                pass
        raise
    finally:
        if per_node:
            print(f"[ray] {fn.__name__}: {sum(per_node.values())} tasks on {len(per_node)} node(s): " + ", ".join(
                f"{node[:8]} {n}" for node, n in sorted(per_node.items())), file=sys.stderr, flush=True)
        _remove_copies(ray)


def _remove_copies(ray) -> None:
    """Remove every node's unpacked copies of what this process shipped: Ray kills its idle
    workers, so their atexit hooks do not run and the copies would stay in each node's temp dir.
    One zero-CPU task a live node, waited on for `CONNECT_TIMEOUT_S` at most; a node that does
    not answer keeps its copies."""
    if not _SHIPPED:
        return
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    prefixes = [_copy_prefix(digest) for digest in _SHIPPED]
    try:
        remover = ray.remote(_remove_local_copies)
        refs = [remover.options(num_cpus=0, scheduling_strategy=NodeAffinitySchedulingStrategy(node["NodeID"], soft=False))
                .remote(prefixes) for node in ray.nodes() if node["Alive"]]
        ray.wait(refs, num_returns=len(refs), timeout=CONNECT_TIMEOUT_S)
    except Exception:  # noqa: BLE001  (a Ray going down, e.g. after Ctrl-C: the copies are all that is lost)
        pass


def _copy_prefix(digest: str) -> str:
    return f"ilsrd-{digest[:12]}."


def _remove_local_copies(prefixes: Sequence[str]) -> None:
    for entry in Path(tempfile.gettempdir()).iterdir():
        if entry.name.startswith(tuple(prefixes)):
            shutil.rmtree(entry, ignore_errors=True)


def pack_dir(root: Path, entries: Sequence[str] | None = None) -> bytes:
    """`root` (or only its `entries` that exist) as an uncompressed tar."""
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w") as tar:
        for name in ["."] if entries is None else entries:
            if (root / name).exists():
                tar.add(root / name, arcname=name)
    return buffer.getvalue()


def unpack_dir(files: bytes, dest: Path) -> None:
    """Unpack a `pack_dir` tar at `dest` (under a ``.tmp`` name, renamed once whole)."""
    tmp = dest.with_name(dest.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    with tarfile.open(fileobj=io.BytesIO(files)) as tar:
        tar.extractall(tmp, filter="data")
    os.replace(tmp, dest)


@dataclass(frozen=True)
class Shipped:
    """A folder or file sent to the Ray workers through the object store: `digest` names its content."""

    name: str
    digest: str
    ref: object  # a ray.ObjectRef of the `pack_dir` bytes of its parent with it alone


_SHIPPED: dict[str, Shipped] = {}  # in the caller: digest → Shipped (each is put once)
_COPIES: dict[str, Path] = {}  # in a worker: digest → its unpacked copy


def ship(path: Path, digest: str) -> Shipped:
    """`path` (a folder or a file) put into Ray's object store once per `digest` (the caller must
    be connected)."""
    if digest not in _SHIPPED:
        import ray

        _SHIPPED[digest] = Shipped(path.name, digest, ray.put(pack_dir(path.parent, [path.name])))
    return _SHIPPED[digest]


def local_copy(item: Path | Shipped | None) -> Path | None:
    """A path this process can read: `item` itself, or a `Shipped` one unpacked once per worker
    process into its temp dir (removed when the worker exits, and on every node when the
    `run_tasks` that shipped it ends; a worker Ray keeps for a later one unpacks it again)."""
    if not isinstance(item, Shipped):
        return item
    if item.digest not in _COPIES or not _COPIES[item.digest].exists():
        import atexit

        import ray

        scratch = Path(tempfile.mkdtemp(prefix=_copy_prefix(item.digest)))
        atexit.register(shutil.rmtree, scratch, True)
        unpack_dir(ray.get(item.ref), scratch / "shipped")
        _COPIES[item.digest] = scratch / "shipped" / item.name
    return _COPIES[item.digest]


class local_cluster:
    """A Ray cluster of `nodes` node processes on this machine (`ray.cluster_utils.Cluster`, each
    node its own raylet, object store and workers), `cpus` CPUs each, token auth off; this process
    connected to it while the ``with`` lasts. For tests and the scaling benchmark: `add_node` and
    `remove_node` change it while a run goes on."""

    def __init__(self, nodes: int = 2, cpus: int = 1):
        self.nodes, self.cpus, self.cluster = nodes, cpus, None

    def __enter__(self):
        from ray.cluster_utils import Cluster

        ray = import_ray()
        if ray.is_initialized():
            ray.shutdown()
            _SHIPPED.clear()  # its object refs died with that Ray
        self.cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": self.cpus, "include_dashboard": False},
                               enable_token_auth=False)
        for _ in range(self.nodes - 1):
            self.add_node()
        self.cluster.wait_for_nodes()
        connect_ray(self.address, self.cpus * self.nodes)
        return self

    @property
    def address(self) -> str:
        return self.cluster.address

    def add_node(self):
        return self.cluster.add_node(num_cpus=self.cpus)

    def worker_nodes(self) -> list:
        return list(self.cluster.worker_nodes)

    def remove_node(self, node) -> None:
        self.cluster.remove_node(node, allow_graceful=False)

    def __exit__(self, *exc):
        import ray

        ray.shutdown()
        self.cluster.shutdown()
        _SHIPPED.clear()  # its object refs died with the cluster
