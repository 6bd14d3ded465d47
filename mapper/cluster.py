"""Where a build's per-walk and per-segment steps run: in this process (``--serial``), on an embedded Dask
``LocalCluster`` (the default), or on an existing Dask cluster (``--scheduler ADDRESS``).

One interface for all three (:class:`Executor`): ``run_step`` runs one step's ``run(options, inputs, out_dir)``
and returns its record; ``map_tasks`` runs independent tasks (a walk's segments) and returns their results in
task order. The step runner (``mapper.steps``) keeps the fingerprint, the reuse and the record in the client:
only the step's own work goes to a worker, and the record is written by the client after the task succeeded, so a
worker that dies mid-step leaves no record and the step runs again (on a retry, or on the next build).

Threads: a task holds cores of its machine for as long as it runs (:class:`CoreLease`, one lock file per core,
shared by every lmap process of this user on the machine: local workers, ``dask worker`` processes, two builds).
A step that runs pycolmap's or OpenCV's thread pools asks for every core and gets those that are free (at least
one); a single-threaded step (the detector, mapping, a segment) asks for one. Its pycolmap ``num_threads`` and
``cv2.setNumThreads`` are set to what it holds, so the tasks of all workers together never use more threads than
the machine has cores, and a step running alone (one walk's features) still uses all of them. The share never
enters a fingerprint: what comes out does not depend on the layout of workers and threads (docs/sfm.md).

Nothing here imports Dask unless a Dask executor is opened; nothing here imports pycolmap.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import fcntl
import hashlib
import importlib.util
import io
import logging
import os
import secrets
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mapper.console import info
from mapper.errors import LmapError

TOKEN_PREFIX = ".lmap-cluster-check-"  # the staging folder's file every worker must read before any work


@dataclass(kw_only=True)
class ClusterOptions:
    """Where the per-walk and per-segment steps run (``lmap build --scheduler/--workers/--serial``). Never part of
    a fingerprint: the map is the same whatever runs it."""

    scheduler: str | None = None  # an existing Dask scheduler's address (tcp://HOST:PORT); None: an embedded one
    workers: int | None = None  # embedded cluster's worker processes; None: one per core (cores // threads)
    threads: int = 1  # threads per embedded worker: 1, since a task's native code sets process-wide thread counts
    serial: bool = False  # no Dask at all: every step in this process, one after the other (as before Dask)
    retries: int = 2  # runs again of a task whose worker died or that raised a non-input error, before the build stops
    connect_timeout: float = 10.0  # seconds to reach --scheduler and to see a worker there (a LAN answers in ms)
    # Seconds a task waits with no worker left in the cluster before the build stops (resumable): a nanny restarts a
    # dead worker in seconds, a batch system's replacement may queue for a minute; waiting for ever says nothing.
    no_worker_timeout: float = 120.0
    # Fewer frames in the walks to build, all together: in-process, unless --workers or --scheduler asks for Dask.
    # The embedded cluster's start costs ~7 s CPU (two workers and their nannies importing distributed and lmap; two
    # rendered walks of 11 frames: 27 s CPU against 20 serial), more than two short walks at once save.
    min_frames: int = 100


def machine_cores() -> int:
    """Cores this process may run on (the affinity mask: a container's or taskset's share, not the machine's)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def local_layout(options: ClusterOptions) -> tuple[int, int]:
    """(workers, threads per worker) of the embedded cluster: workers x threads never above the cores."""
    cores = machine_cores()
    threads = max(1, min(options.threads, cores))
    workers = options.workers if options.workers is not None else cores // threads
    return max(1, min(workers, cores // threads)), threads


# ----------------------------------------------------------------------------------------------- the cores held


class CoreLease:
    """Cores of this machine held by one task: an exclusive ``flock`` on one lock file per core (released by the
    kernel when the process dies: a killed worker never keeps cores). ``want``: how many it can use; it waits for
    the first one, then takes as many more as are free."""

    def __init__(self, want: int, folder: Path | None = None) -> None:
        self.want = max(1, want)
        self.folder = folder or Path(tempfile.gettempdir()) / f"lmap-cores-{os.getuid()}"
        self.handles: list[int] = []

    def acquire(self) -> int:
        self.folder.mkdir(mode=0o700, parents=True, exist_ok=True)
        cores = machine_cores()
        # Tasks waiting for cores line up on one more lock: the next freed core goes to the first in line, not to
        # whichever task started last (a step asking for every core would otherwise starve one waiting for one).
        queue = os.open(self.folder / "queue.lock", os.O_RDWR | os.O_CREAT, 0o600)
        try:
            fcntl.flock(queue, fcntl.LOCK_EX)
            delay = 0.01
            while not self.handles:
                self._take(cores, self.want)
                if not self.handles:
                    time.sleep(delay)
                    delay = min(delay * 2, 0.1)
        finally:
            os.close(queue)
        return len(self.handles)

    def _take(self, cores: int, want: int) -> None:
        for core in range(cores):
            if len(self.handles) >= want:
                return
            handle = os.open(self.folder / f"core-{core}.lock", os.O_RDWR | os.O_CREAT, 0o600)
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as error:
                os.close(handle)
                if error.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
                    raise
                continue
            self.handles.append(handle)

    def release(self) -> None:
        for handle in self.handles:
            os.close(handle)  # closing the only descriptor drops its flock
        self.handles = []

    @contextlib.contextmanager
    def released(self) -> Iterator[None]:
        """Give the cores back while the task only waits (a mapping task waiting for its segments), then take as
        many again as it had."""
        held = len(self.handles)
        self.release()
        try:
            yield
        finally:
            self.want = held
            self.acquire()


# ------------------------------------------------------------------------------------- what runs on a worker


class _ThreadConsole(io.TextIOBase):
    """The console of a worker process: what a task's thread says (``mapper.console.info``/``warn``) goes into
    that task's buffer, returned with its result and said again by the client (a worker of another machine has
    no terminal the user sees); other threads' text goes where it went before."""

    def __init__(self, fallback) -> None:
        self.fallback = fallback
        self.local = threading.local()

    def write(self, text: str) -> int:
        buffer = getattr(self.local, "buffer", None)
        return (buffer if buffer is not None else self.fallback).write(text)

    def flush(self) -> None:
        if getattr(self.local, "buffer", None) is None:
            self.fallback.flush()

    def isatty(self) -> bool:
        return False


_install_lock = threading.Lock()
_task = threading.local()  # the task this thread runs on a worker: its lease, its label


def _capture() -> _ThreadConsole:
    from mapper import console

    with _install_lock:
        if not isinstance(console._console, _ThreadConsole):
            console._console = _ThreadConsole(console.console())
        return console._console


def for_worker(options: Any, share: int) -> Any:
    """A step's options as a worker runs them: every dataclass among them with ``num_threads`` (SfmOptions) gets
    the task's share, one with ``progress`` (StepContext) none (the client says the progress per stage)."""
    if isinstance(options, tuple):
        return tuple(for_worker(o, share) for o in options)
    if dataclasses.is_dataclass(options) and not isinstance(options, type):
        names = {f.name for f in dataclasses.fields(options)}
        changes = {}
        if "num_threads" in names:
            changes["num_threads"] = share
        if "progress" in names and isinstance(options.progress, bool):
            changes["progress"] = False
        return dataclasses.replace(options, **changes) if changes else options
    return options


@dataclass
class TaskResult:
    """What a task gives back: its value (or the input error it raised: not retried, the input's fault), what it
    said on the console, the CPU seconds of its worker process while it ran (with its native threads and child
    processes), where it ran."""

    value: Any
    error: tuple | None  # (type, args, attributes) of an LmapError: rebuilt as it was (InitialisationError's
    console: str  # diagnosis), whatever its __init__ takes
    cpu_seconds: float
    worker: str
    cores: int  # the cores it held (its pycolmap, OpenCV, OpenMP and BLAS threads)

    def raised(self) -> LmapError | None:
        if self.error is None:
            return None
        kind, args, attributes = self.error
        error = kind.__new__(kind)
        error.args = args
        error.__dict__.update(attributes)
        return error


class StepLock:
    """One task at a time writes a step's outputs: an exclusive ``flock`` on a lock file in the step's folder, held
    for the whole task. A cancelled future's task runs on to its end on its worker (Dask cannot stop a running
    thread: a build stopped by another walk's failure leaves its other walks' tasks running on a ``--scheduler``
    cluster), and a worker the scheduler gave up on may still be running the task it retried elsewhere; the next
    attempt waits for them (outside the worker's thread pool), then clears what they wrote. The file goes with its
    lock (the holder unlinks it; a waiter that finds another file at the path tries again); one a killed worker left
    is removed by the next build (:func:`remove_stale_lock`)."""

    def __init__(self, out_dir: Path, label: str) -> None:
        self.path = out_dir / f".{hashlib.sha256(label.encode()).hexdigest()[:12]}{STEP_LOCK_SUFFIX}"
        self.handle: int | None = None

    def acquire(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        while self.handle is None:
            handle = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o600)
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                with _seceded():  # the wait holds no slot of the worker's thread pool (the holder may need one)
                    fcntl.flock(handle, fcntl.LOCK_EX)
            try:
                same = os.fstat(handle).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                self.handle = handle
            else:  # its holder unlinked the file this descriptor locked: lock the one at the path now
                os.close(handle)

    def release(self) -> None:
        if self.handle is not None:
            self.path.unlink(missing_ok=True)  # while held: a waiter then sees another file (or none) and retries
            os.close(self.handle)
            self.handle = None


STEP_LOCK_SUFFIX = ".lmap-task.lock"


def remove_stale_lock(path: Path) -> bool:
    """Remove a step's lock file that no task holds (a killed worker's); True when removed."""
    try:
        handle = os.open(path, os.O_RDWR)
    except FileNotFoundError:
        return True
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        path.unlink(missing_ok=True)  # while held, as StepLock.release does
        return True
    except BlockingIOError:
        return False  # a task still runs
    finally:
        os.close(handle)


@contextlib.contextmanager
def _seceded() -> Iterator[None]:
    """Out of the Dask worker's thread pool for the duration (in this thread's task), when on a worker."""
    if "distributed" not in sys.modules:
        yield
        return
    from distributed import rejoin, secede
    from distributed.worker import get_worker

    try:
        get_worker()
    except ValueError:
        yield
        return
    secede()
    try:
        yield
    finally:
        rejoin()


def run_task(function: Callable, args: tuple, kwargs: dict, cores: int, label: str, retries: int,
             clear: Sequence[str] = (), out_dir: str | None = None) -> TaskResult:
    """One task on a worker: its step's lock (:class:`StepLock`) taken, then the cores it may use; OpenCV's threads
    set to them, its console captured; ``clear``: outputs under ``out_dir`` an earlier attempt (a worker killed
    mid-step) left, removed first."""
    step_lock = StepLock(Path(out_dir), label) if out_dir is not None else None
    if step_lock is not None:
        step_lock.acquire()  # before the cores: a waiter holding cores would starve the holder's segments
    try:
        return _run_task(function, args, kwargs, cores, label, retries, clear, out_dir)
    finally:
        if step_lock is not None:
            step_lock.release()


def _run_task(function: Callable, args: tuple, kwargs: dict, cores: int, label: str, retries: int,
              clear: Sequence[str], out_dir: str | None) -> TaskResult:
    import cv2
    from threadpoolctl import threadpool_limits

    from mapper.steps import cpu_seconds, remove_path

    router = _capture()
    lease = CoreLease(cores)
    share = lease.acquire()
    buffer = io.StringIO()
    router.local.buffer = buffer
    previous = getattr(_task, "state", None)
    _task.state = (lease, label, retries)
    started = cpu_seconds()
    try:
        for name in clear:
            remove_path(Path(out_dir) / name)
        if out_dir is not None:
            Path(out_dir).mkdir(parents=True, exist_ok=True)
        cv2.setNumThreads(share)
        if "options" in kwargs:
            kwargs = {**kwargs, "options": for_worker(kwargs["options"], share)}
        # OpenMP (pycolmap's verification) and BLAS to the share as well: a Dask nanny starts its workers with
        # OMP_NUM_THREADS=1, which made the sample's matching and registration run on one core of two.
        with threadpool_limits(limits=share):
            try:
                value, error = function(*args, **kwargs), None
            except LmapError as raised:
                value, error = None, (type(raised), raised.args, dict(raised.__dict__))
    finally:
        router.local.buffer = None
        _task.state = previous
        lease.release()
    try:
        from distributed import get_worker

        worker = get_worker().address
    except (ImportError, ValueError):
        worker = "this process"
    return TaskResult(value, error, buffer.getvalue(), cpu_seconds() - started, worker, share)


def _step_call(run: Callable, options: Any, inputs: Any, out_dir: str | None) -> dict:
    return run(options, inputs, None if out_dir is None else Path(out_dir))


def check_worker(token_path: str, token: str, paths: Sequence[str]) -> str | None:
    """On a worker: None when it reads ``token`` from ``token_path`` (the client wrote it into the staging folder)
    and sees every path; else the first path it cannot see."""
    try:
        if Path(token_path).read_text(encoding="utf-8") != token:
            return f"{token_path} (it holds another build's check)"
    except OSError:
        return token_path
    for path in paths:
        if not os.path.exists(path):
            return path
    return None


# ---------------------------------------------------------------------------------------------- executors


class Executor:
    """Runs steps and independent tasks; see the module docstring."""

    distributed = False
    description = "serial"

    def run_step(self, run: Callable, options: Any, inputs: dict, out_dir: Path, *, key: str, label: str,
                 outputs: Sequence[str] = (), cores: int | None = None) -> tuple[dict, dict | None]:
        """``run(options, inputs, out_dir)`` -> (its record, where it ran as a task: ``cpu_seconds``, ``cores`` it
        held, ``worker``; None: here, measured by the caller)."""
        if out_dir is None:
            return run(options, inputs, out_dir), None
        from mapper.steps import remove_path

        lock = StepLock(Path(out_dir), label)
        lock.acquire()  # a task of a stopped --scheduler build may still be writing this step's outputs
        try:
            for name in outputs:
                remove_path(Path(out_dir) / name)  # what it wrote while we waited
            return run(options, inputs, out_dir), None
        finally:
            lock.release()

    def map_tasks(self, function: Callable, tasks: Sequence[tuple], on_done: Callable[[int, Any], None], *,
                  key: str, labels: Sequence[str], workers: int, folders: Sequence[Path] | None = None) -> list[Any]:
        """``folders``: where each task writes; one task at a time per folder (:class:`StepLock` in its parent)."""
        raise NotImplementedError


class SerialExecutor(Executor):
    """Everything in this process, one step after the other. ``processes``: a long walk's segments still in
    ``segment_workers`` processes, as before Dask (a build too small for the cluster); False (``--serial``): they
    too one after the other, here."""

    def __init__(self, processes: bool = False) -> None:
        self.processes = processes


def _failure(label: str, error: BaseException, retries: int | None) -> BaseException:
    """A task's error as the build reports it: a dead worker (after the retries) as an LmapError naming the step
    and its walk or segment; a bug keeps its own type and traceback, with the task named in a note."""
    name = type(error).__name__
    if name == "KilledWorker":
        tries = f"{retries + 1} tries" if retries is not None else "each try its scheduler allows"
        return LmapError(f"{label}: its worker died while running it ({tries}); the steps that finished "
                         "stay in OUT.partial: run the same build again to resume from them")
    if name in ("CancelledError", "FutureCancelledError"):
        return LmapError(f"{label}: the cluster cancelled it (its scheduler restarted or the client lost it); "
                         "run the same build again to resume from the finished steps")
    if isinstance(error, BaseException) and hasattr(error, "add_note"):
        error.add_note(f"in the Dask task for {label}")
    return error


class DaskExecutor(Executor):
    """Steps as Dask tasks through ``client`` (an embedded LocalCluster's or an existing scheduler's)."""

    distributed = True

    def __init__(self, client, options: ClusterOptions, description: str, abort: threading.Event | None = None):
        self._client = client
        self.options = options
        self.description = description
        self.abort = abort or threading.Event()
        self.start: Callable[[], Any] | None = None  # makes the client at the first task (None: given)
        self._starting = threading.Lock()

    @property
    def started(self) -> bool:
        return self._client is not None

    @property
    def client(self):
        with self._starting:  # walks' threads ask at once: one cluster, one try
            if self._client is None and self.start is not None:
                start, self.start = self.start, None
                try:
                    self._client = start()
                except BaseException as error:
                    self._failed = error
                    raise
            if self._client is None and getattr(self, "_failed", None) is not None:
                if isinstance(self._failed, LmapError):  # the same line whichever walk's thread is reported
                    raise LmapError(str(self._failed)) from None
                raise LmapError(f"the Dask cluster did not start ({self._failed})")
            return self._client

    @client.setter
    def client(self, client) -> None:
        self._client = client

    poll = 0.5  # seconds between looks at the build's abort flag (and, every 5 s, at the cluster's workers)

    def _wait(self, future, label: str):
        """The future's TaskResult; gives up (cancels it) when the build is stopping. Waits for the future to be
        done, then takes its result with no timeout: ``future.result(timeout=...)`` raised UnboundLocalError from
        inside distributed whenever fetching the result took longer than the timeout (a large result, a slow link)."""
        done = threading.Event()
        future.add_done_callback(lambda _future: done.set())
        checked, workerless = time.monotonic(), None  # when the cluster was first seen with no worker
        while not done.wait(self.poll):
            if self.abort.is_set():
                future.cancel()
                raise LmapError(f"{label}: stopped, another task of the build failed")
            now = time.monotonic()
            if now - checked < min(5.0, self.options.no_worker_timeout / 2):
                continue
            checked = now
            try:
                workers = len(self._client.nthreads())
            except Exception:  # noqa: BLE001 - the scheduler gone: the future says so when it is cancelled
                continue
            workerless = None if workers else workerless if workerless is not None else now
            if workerless is not None and now - workerless >= self.options.no_worker_timeout:
                future.cancel()
                raise LmapError(f"{label}: the Dask cluster has had no worker for {now - workerless:.0f} s (the last "
                                "one died or left); the steps that finished stay in OUT.partial: start workers and "
                                "run the same build again to resume from them")
        try:
            return future.result()
        except Exception as error:  # noqa: BLE001 - the task's own error, or the cluster's
            # a dead worker's task is tried as often as the scheduler's allowed-failures says: the embedded one's is
            # set to the retries, an existing one's is its own (3 by default)
            embedded = self.options.scheduler is None and not isinstance(self, WorkerExecutor)
            raise _failure(label, error, self.options.retries if embedded else None) from None

    def _say(self, result: TaskResult) -> TaskResult:
        if result.console:
            from mapper.console import console

            console().write(result.console)
            console().flush()
        if result.error is not None:
            raise result.raised()
        return result

    def run_step(self, run, options, inputs, out_dir, *, key, label, outputs=(), cores=None):
        want = machine_cores() if cores is None else cores
        folder = None if out_dir is None else str(out_dir)
        future = self.client.submit(run_task, _step_call, (run,), {"options": options, "inputs": inputs,
                                                                    "out_dir": folder},
                                    want, label, self.options.retries, tuple(outputs), folder,
                                    key=f"{key}-{secrets.token_hex(3)}", retries=self.options.retries, pure=False)
        try:
            result = self._say(self._wait(future, label))
        except LmapError as error:
            if label not in str(error):
                error.args = (f"{label}: {error}",)
            raise
        return result.value, {"cpu_seconds": result.cpu_seconds, "cores": result.cores, "worker": result.worker}

    def map_tasks(self, function, tasks, on_done, *, key, labels, workers, folders=None):
        from distributed import as_completed

        token = secrets.token_hex(3)
        # A task's lock beside its folder: a segment of an earlier attempt of its mapping (a worker that died, a
        # stopped build) may still run on another worker, writing there.
        parents = [None if folders is None else str(Path(folders[k]).parent) for k in range(len(tasks))]
        futures = {self.client.submit(run_task, function, tuple(task), {}, 1, labels[k], self.options.retries, (),
                                      parents[k], key=f"{key}-{k}-{token}",
                                      retries=self.options.retries, pure=False): k for k, task in enumerate(tasks)}
        results: list[Any] = [None] * len(tasks)
        try:
            for future in as_completed(list(futures), loop=self.client.loop):  # our client is no default one
                index = futures[future]
                results[index] = self._say(self._wait(future, labels[index])).value
                on_done(index, results[index])
        except BaseException:
            for future in futures:
                future.cancel()
            raise
        return results


class WorkerExecutor(DaskExecutor):
    """Inside a task on a worker: more tasks (a walk's segments) through the worker's own client, this task's
    cores given back while it waits for them."""

    def map_tasks(self, function, tasks, on_done, *, key, labels, workers, folders=None):
        from distributed import worker_client

        state = getattr(_task, "state", None)
        lease = state[0] if state else None
        labels = [f"{state[1]}, {label}" if state else label for label in labels]  # "walk A mapping, segment 2 of 3"
        with contextlib.ExitStack() as stack:
            if lease is not None:
                stack.enter_context(lease.released())
            client = stack.enter_context(worker_client())
            outer, self.client = self.client, client
            try:
                return super().map_tasks(function, tasks, on_done, key=key, labels=labels, workers=workers,
                                         folders=folders)
            finally:
                self.client = outer


_current: Executor | None = None  # the build's executor in the client (None: serial)


def current() -> Executor | None:
    """The executor tasks started here go to: on a worker, the cluster's (from within a task); in the client, the
    build's; None: in this process."""
    if "distributed" not in sys.modules:  # serial: Dask never imported
        return _current
    from distributed import get_worker

    try:
        worker = get_worker()
    except ValueError:
        return _current
    state = getattr(_task, "state", None)
    retries = state[2] if state else ClusterOptions().retries
    return WorkerExecutor(None, ClusterOptions(retries=retries), f"worker {worker.address}")


@contextlib.contextmanager
def using(executor: Executor) -> Iterator[Executor]:
    global _current
    before, _current = _current, executor
    try:
        yield executor
    finally:
        _current = before


# ------------------------------------------------------------------------------------------------- opening


@contextlib.contextmanager
def open_executor(options: ClusterOptions, staging: Path, paths: Sequence[Path], quiet: bool = False,
                  walks: int = 2) -> Iterator[Executor]:
    """The build's executor for as long as the build runs: serial, or Dask through an embedded LocalCluster or
    ``options.scheduler``. The cluster starts at the first task (a build whose walks' steps are all reused starts
    none), its workers checked first: they must read a token written into ``staging`` and see ``paths`` (the
    inputs) at the same paths as here. ``walks``: how many walks have steps of their own to run; with fewer than
    two and neither a scheduler nor a worker count given, serial: a lone walk's chain has nothing to run beside it
    (its segments still run in processes), and the cluster would only cost its start."""
    alone = walks < 2 and options.scheduler is None and options.workers is None
    if options.serial or alone:
        with using(SerialExecutor(processes=not options.serial)) as executor:
            yield executor
        return
    with contextlib.ExitStack() as stack:
        executor = DaskExecutor(None, options, "Dask")
        executor.start = lambda: _start(stack, executor, options, staging, paths, quiet)
        if options.scheduler is not None:
            executor.client  # noqa: B018 - an existing cluster is reached (and checked) before any work
        with using(executor):
            yield executor


def _start(stack: contextlib.ExitStack, executor: DaskExecutor, options: ClusterOptions, staging: Path,
           paths: Sequence[Path], quiet: bool):
    """The client of the build's cluster (started now, closed with ``stack``), its workers checked."""
    import dask
    from distributed import Client, LocalCluster

    # The cluster's chatter is not the build's console: its own loggers too (dask's config gives distributed.client
    # a level of its own, whose tracebacks a scheduler going away printed before the build's one error line).
    for name in ("distributed", "tornado", "bokeh", *logging.root.manager.loggerDict):
        if name.split(".")[0] in ("distributed", "tornado", "bokeh"):
            logging.getLogger(name).setLevel(logging.CRITICAL)
    stack.enter_context(dask.config.set({"distributed.scheduler.allowed-failures": options.retries,
                                         "distributed.admin.system-monitor.gil.enabled": False}))
    if options.scheduler is None:
        workers, threads = local_layout(options)
        try:
            cluster = stack.enter_context(LocalCluster(
                n_workers=workers, threads_per_worker=threads, processes=True, memory_limit=0,
                dashboard_address=":0", silence_logs=logging.CRITICAL, scheduler_port=0, host="127.0.0.1"))
            client = stack.enter_context(Client(cluster, set_as_default=False))
            client.register_plugin(_ctrl_c_plugin(), name="lmap-ctrl-c")
        except Exception as error:  # noqa: BLE001 - Dask's own (a worker that cannot start, a port, a timeout)
            text = str(error).splitlines()[0] if str(error) else "no reason given"
            raise LmapError(f"the embedded Dask cluster did not start ({type(error).__name__}: {text}); --serial "
                            "builds without it, in this process") from None
        executor.description = (f"embedded Dask cluster, {workers} worker{'s' if workers > 1 else ''} x {threads} "
                                f"thread{'s' if threads > 1 else ''}")
    else:
        client = stack.enter_context(connect(options))
        count = len(client.nthreads())  # every worker (scheduler_info lists a few)
        executor.description = f"Dask scheduler {options.scheduler}, {count} worker{'s' if count > 1 else ''}"
    if not quiet:
        link = dashboard_link(client)
        info(f"tasks: {executor.description}; " + (f"dashboard {link}" if link else
                                                    "dashboard off (bokeh not installed where the scheduler runs: "
                                                    "pip install bokeh for it)"))
    check_workers(client, staging, paths)
    return client


def _ctrl_c_plugin():
    """A worker plugin that makes the embedded cluster's workers (and the ones their nannies start again) ignore
    SIGINT: Ctrl-C reaches the terminal's whole process group, the workers' tracebacks filled the console before the
    build's "interrupted" line; the build itself stops them when it closes the cluster."""
    from distributed.diagnostics.plugin import WorkerPlugin

    class IgnoreCtrlC(WorkerPlugin):
        def setup(self, worker) -> None:
            import signal

            if threading.current_thread() is threading.main_thread():  # where a worker's event loop runs
                signal.signal(signal.SIGINT, signal.SIG_IGN)

    return IgnoreCtrlC()


def _has_bokeh() -> bool:
    return importlib.util.find_spec("bokeh") is not None


def dashboard_link(client) -> str | None:
    """The scheduler's dashboard, when it runs one (its HTTP server runs without bokeh too, with no dashboard)."""
    try:
        if "dashboard" not in client.scheduler_info().get("services", {}) or not client.run_on_scheduler(_has_bokeh):
            return None
        return client.dashboard_link
    except Exception:  # noqa: BLE001 - a scheduler without the services table: no link to show
        return None


def connect(options: ClusterOptions):
    """A client of ``options.scheduler`` with at least one worker, or one line saying why not."""
    from distributed import Client

    address = options.scheduler
    check_address(address)  # before Client(): a client that failed to parse one waits 20 s at exit, then a traceback
    try:
        client = Client(address, timeout=options.connect_timeout, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as error:
        raise LmapError(f"--scheduler {address}: no Dask scheduler answered within {options.connect_timeout:g} s "
                        f"({type(error).__name__}: {str(error).splitlines()[0] if str(error) else 'no reply'}); start "
                        "one with `dask scheduler` (it prints its tcp://HOST:PORT) or check the address") from None
    try:
        client.wait_for_workers(1, timeout=options.connect_timeout)
    except (OSError, TimeoutError) as error:
        client.close()
        raise LmapError(f"--scheduler {address}: the scheduler has no worker after {options.connect_timeout:g} s; "
                        f"start some with `dask worker {address}` ({type(error).__name__})") from None
    return client


def check_address(address: str) -> None:
    """One line for a --scheduler value that cannot be a scheduler's address (no port, an unknown scheme, TLS with no
    TLS settings here), before any connection is tried."""
    from distributed.comm import get_address_host_port, parse_address
    from distributed.comm.registry import get_backend

    try:
        scheme, _location = parse_address(address)
        if scheme == "inproc":
            raise ValueError("inproc:// is a scheduler inside this very process")
        get_backend(scheme)
        if scheme in ("tcp", "tls"):
            _host, port = get_address_host_port(address)
            if not 0 < port < 65536:
                raise ValueError(f"port {port} is not in 1-65535")
    except ValueError as error:
        raise LmapError(f"--scheduler {address}: not a Dask scheduler address ({error}); give it as `dask scheduler` "
                        "prints it: tcp://HOST:PORT") from None
    if scheme in ("tls", "wss"):
        from distributed.security import Security

        if Security().get_connection_args("client").get("ssl_context") is None:
            raise LmapError(f"--scheduler {address}: a {scheme}:// scheduler needs Dask's TLS settings on this machine "
                            "(distributed.comm.tls.ca-file, .client.cert and .client.key in ~/.config/dask/*.yaml, or "
                            "their DASK_DISTRIBUTED__COMM__TLS__* variables)")


def check_workers(client, staging: Path, paths: Sequence[Path]) -> None:
    """Every worker reads a token the client wrote into the staging folder and sees every input path, or one
    line naming the first worker that cannot and the path."""
    token = secrets.token_hex(16)
    token_path = staging / f"{TOKEN_PREFIX}{token[:8]}"
    token_path.write_text(token, encoding="utf-8")
    try:
        answers = client.run(check_worker, str(token_path), token, [os.fspath(p) for p in paths])
    finally:
        token_path.unlink(missing_ok=True)
    for worker, missing in sorted(answers.items()):
        if missing is not None:
            raise LmapError(f"Dask worker {worker} cannot see {missing}: every worker must see the inputs and OUT's "
                            "staging folder at the same paths as this machine (a shared file system mounted at the "
                            "same place)")
