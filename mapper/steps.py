"""Steps of a build and the one runner that runs them (GUIDE.md section 9; hloc's ``main(conf, paths)`` is the
model). A step is a function of (options, inputs, output folder) that writes its outputs into that folder and
returns a small JSON-able record. The runner, for every step:

* fingerprints it: its options (canonical JSON), its inputs by content (a file: size + SHA-256; a folder: every
  file's relative name, size and SHA-256; an in-memory input: the digest it carries, e.g. the traversal's
  ``fingerprint()``, computed once), the fingerprints of the steps it reads from (``after``) and the versions of
  lmap and its dependencies (other code, other outputs);
* reuses it when a record of a finished run with the same fingerprint exists and every output it listed is
  intact, first in the staging folder itself (a failed or killed run of this OUT, kept by ``mapper.outdir``),
  then in the published OUT (copied in, never linked: OUT must stay as it is until the new build publishes);
* otherwise removes whatever an earlier run left under its output names and runs it: a walk's step as a task of
  the build's executor (``mapper.cluster``: a Dask worker runs ``run`` alone; the fingerprint, the reuse and the
  record stay here, the record written only once the task has succeeded);
* times it, records it into the build's ``BuildProgress`` (what a failed build's manifest and report show), says
  on the console what it reused, and keeps a manifest entry per step: ``ran`` or ``reused``, fingerprint, seconds,
  CPU seconds and, for a step that ran, its peak memory where it ran (``peak_rss_mb``: :func:`measure_memory`).

A step's record lives beside its outputs, ``OUT_DIR/steps/NAME.json``, and is written only after the step has
finished: a step cut short leaves no record, so it runs again. Outputs are never changed after their step has
finished (a later step that needs to change a file works on its own copy: matching copies features.db), which is
what makes "intact" a cheap test: the size and modification time (ns) of every output file, as listed in the
record, are unchanged. That is not a checksum (a write that keeps size and mtime goes unseen), but every writer
through the file system API moves the mtime, and hashing gigabytes of SIFT descriptors on every re-run would cost
what the cache saves. One exception: COLMAP opens its database read-write and commits an empty transaction on every
open (SQLite's change counters in the header move, and the mtime); an SQLite output therefore also carries a
SHA-256 of its bytes with those counters zeroed, checked when its mtime has moved.
"""

from __future__ import annotations

import ctypes
import errno
import fcntl
import functools
import hashlib
import json
import os
import shutil
import stat
import threading
import time
from collections.abc import Callable, Collection, Iterable
from dataclasses import asdict, dataclass, field, is_dataclass
from pathlib import Path
from typing import Any

from export.buildfiles import TOOL
from export.files import write_text_atomic
from mapper.cluster import STEP_LOCK_SUFFIX, remove_stale_lock
from mapper.console import info
from mapper.outdir import MARKER_FILE

RECORD_DIR = "steps"  # a step's record: OUT_DIR/steps/NAME.json
RECORD_FORMAT = 1  # the record's layout; a record of another format is never reused
FICLONE = 0x40049409  # Linux ioctl: a copy-on-write clone of a whole file (btrfs, xfs, bcachefs; others refuse)


@dataclass(frozen=True)
class Produced:
    """An input that an earlier step wrote (a path in the staging folder): passed on as it is, fingerprinted
    through that step (``Step.after``), never hashed again (COLMAP's database is gigabytes on a long walk)."""

    path: Path


@dataclass(frozen=True)
class Content:
    """An in-memory input with the digest of its content, computed once by whoever made it (the traversal's
    frames: ``Traversal.fingerprint()``, SHA-256 over every frame's name and bytes)."""

    value: Any
    digest: str


@dataclass(kw_only=True)
class Step:
    """One step: ``run(options, inputs, out_dir) -> record``. The record is JSON-able; its ``figures`` (a dict)
    are what the build's stages table shows, its ``outputs`` (relative paths) add to the declared ``outputs``."""

    name: str  # the stage name the console, the manifest, the report and the cache use ("features")
    run: Callable[[Any, dict[str, Any], Path], dict]
    out_dir: Path  # where it writes: OUT.partial/walks/LABEL for a walk's steps, OUT.partial for the site's
    options: Any = None  # passed to run: a dataclass or JSON-able value
    key: Any = None  # what of ``options`` decides the outputs, fingerprinted (None: all of options)
    inputs: dict[str, Any] = field(default_factory=dict)  # name -> Path (by content) | Content | Produced | JSON value
    after: tuple[str, ...] = ()  # the steps whose outputs it reads: their fingerprints enter its own
    outputs: tuple[str, ...] = ()  # what it writes, relative to out_dir: checked before a reuse, removed before a run
    walk: str | None = None  # the walk it belongs to (None: the site); a walk's steps run as the executor's tasks
    cores: int | None = 1  # cores its run can use (None: every core: pycolmap's or OpenCV's thread pools)

    @property
    def qualified_name(self) -> str:
        """Unique within a build: ``LABEL/NAME`` for a walk's step, ``NAME`` for the site's."""
        return f"{self.walk}/{self.name}" if self.walk else self.name


def canonical_json(value: Any) -> str:
    """One text per value: dataclasses as dicts, keys sorted, paths as text. Anything else that JSON cannot hold
    is an error: its str() (``<object at 0x...>``) would differ on every run, and the step would never be reused."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), default=_plain, ensure_ascii=True)


def _plain(value: Any) -> Any:
    if is_dataclass(value) and not isinstance(value, type):
        return asdict(value)
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if isinstance(value, (set, frozenset)):
        return sorted(value)
    if hasattr(value, "item") and callable(value.item):  # a numpy scalar
        return value.item()
    raise TypeError(f"a step's options and inputs must be JSON-able or dataclasses, not {type(value).__name__}")


def file_digest(path: Path) -> str:
    with open(path, "rb") as handle:
        return hashlib.file_digest(handle, "sha256").hexdigest()


def content_digest(path: Path) -> str:
    """A file's size + SHA-256, or a folder's files (relative names, sizes, SHA-256) in name order."""
    path = Path(path)
    if path.is_dir():
        digest = hashlib.sha256()
        for file in sorted(p for p in path.rglob("*") if p.is_file()):
            digest.update(f"{file.relative_to(path).as_posix()}\0{file.stat().st_size}\0{file_digest(file)}\n".encode())
        return "dir:" + digest.hexdigest()
    return f"file:{path.stat().st_size}:{file_digest(path)}"


SQLITE_MAGIC = b"SQLite format 3\0"
# An SQLite file's header bytes that a reader's empty write transaction changes: the file change counter (24-27)
# and the version-valid-for number (92-95). COLMAP opens its database read-write and commits one on every open, so
# a later step (mapping, the landmark step) or a later command (lmap localize --against full) moves its mtime and
# these 8 bytes and nothing else.
SQLITE_COUNTERS = ((24, 28), (92, 96))
SQLITE_SIDE_FILES = ("-wal", "-journal", "-shm")  # what SQLite keeps beside a database while it is open

def sqlite_digest(path: Path) -> str | None:
    """SHA-256 of an SQLite file with its change counters zeroed (None: not an SQLite file)."""
    with open(path, "rb") as handle:
        header = bytearray(handle.read(100))
        if not header.startswith(SQLITE_MAGIC):
            return None
        for start, end in SQLITE_COUNTERS:
            header[start:end] = bytes(end - start)
        digest = hashlib.sha256(header)
        while chunk := handle.read(1 << 22):
            digest.update(chunk)
    return digest.hexdigest()


def list_outputs(out_dir: Path, names: Iterable[str], known: dict | None = None) -> dict[str, list]:
    """Every file of the outputs ``names`` (files or folders, relative to ``out_dir``): relative path ->
    [size, mtime_ns] (+ the counter-blind digest of an SQLite file). ``known``: an earlier listing whose digests
    still hold for files of the same size and mtime (a copy keeps both). A missing output is an error of the step
    that should have written it."""
    known = known or {}
    listed: dict[str, list] = {}
    for name in names:
        path = out_dir / name
        if path.is_dir():
            files = sorted(p for p in path.rglob("*") if p.is_file())
        elif path.is_file():
            files = [path]
        else:
            raise RuntimeError(f"step output {path} was not written")
        for file in files:
            status = file.stat()
            relative = file.relative_to(out_dir).as_posix()
            entry = [status.st_size, status.st_mtime_ns]
            before = known.get(relative)
            if before is not None and before[:2] == entry:
                entry = list(before)
            else:
                digest = sqlite_digest(file)
                entry += [digest] if digest else []
            listed[relative] = entry
    return listed


def outputs_intact(out_dir: Path, listed: dict) -> bool:
    """Every listed file is there with its size and mtime, or (an SQLite file a reader has opened since) its
    content apart from the change counters."""
    for name, entry in listed.items():
        path = out_dir / name
        try:
            status = path.lstat()
        except OSError:
            return False
        if not stat.S_ISREG(status.st_mode) or status.st_size != entry[0]:
            return False
        if len(entry) == 3 and any(_pending(path, suffix) for suffix in SQLITE_SIDE_FILES):
            return False  # a writer's changes still in its write-ahead log or journal: not the file listed
        if status.st_mtime_ns != entry[1] and (len(entry) < 3 or sqlite_digest(path) != entry[2]):
            return False
    return True


def _pending(path: Path, suffix: str) -> bool:
    try:
        return path.with_name(path.name + suffix).stat().st_size > 0
    except OSError:
        return False


def read_record(path: Path) -> dict | None:
    """A step record lmap wrote, or None (missing, damaged, another format)."""
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    if not (isinstance(record, dict) and record.get("tool") == TOOL and record.get("format") == RECORD_FORMAT
            and isinstance(record.get("fingerprint"), str) and isinstance(record.get("files"), dict)
            and isinstance(record.get("outputs"), list) and isinstance(record.get("record"), dict)):
        return None
    names = [*record["outputs"], *record["files"]]
    if not all(isinstance(n, str) and "\0" not in n and Path(n).parts and not Path(n).is_absolute()
               and ".." not in Path(n).parts for n in names):
        return None  # a record names only paths inside its step's folder, never the folder itself (".")
    if not all(isinstance(e, list) and len(e) in (2, 3) and all(isinstance(v, int) for v in e[:2])
               for e in record["files"].values()):
        return None
    return record


def clone_or_copy(source: Path, target: Path) -> None:
    """``target`` as a new, independent file with ``source``'s bytes and times: a copy-on-write clone where the
    file system offers one (instant, no extra space), else a plain copy. Never a hard link: a later step or a
    later command may open a carried file for writing (SQLite opens COLMAP's database read-write), and through a
    link that write would change the published OUT, which must stay intact until the new build replaces it."""
    target.parent.mkdir(parents=True, exist_ok=True)
    with open(source, "rb") as src, open(target, "xb") as dst:
        try:
            fcntl.ioctl(dst.fileno(), FICLONE, src.fileno())
        except OSError as error:
            if error.errno not in (errno.EOPNOTSUPP, errno.ENOTTY, errno.EXDEV, errno.EINVAL, errno.ENOSYS,
                                   errno.EBADF, errno.EPERM):
                raise
            shutil.copyfileobj(src, dst, 1 << 22)
    shutil.copystat(source, target)


def remove_path(path: Path) -> None:
    """Remove an output (a file with SQLite's side files: a stale write-ahead log beside a new database of the
    same name would be replayed into it; or a folder)."""
    if path.is_symlink() or path.is_file():
        path.unlink()
        for suffix in SQLITE_SIDE_FILES:
            path.with_name(path.name + suffix).unlink(missing_ok=True)
    elif path.is_dir():
        shutil.rmtree(path)


MEMORY_SAMPLE_SECONDS = 0.2  # how often a step's child processes' RSS is sampled (their peak can only be sampled)
_memory_lock = threading.Lock()
_memory_state = {"active": 0, "started": 0}  # steps measured in this process now, and since it started


def _status_kb(field: str, pid: str = "self") -> int | None:
    """A ``kB`` field of /proc/PID/status (VmHWM, VmRSS), or None (not Linux, the process gone)."""
    try:
        with open(f"/proc/{pid}/status", "rb") as handle:
            for line in handle:
                if line.startswith(field.encode() + b":"):
                    return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


def _reset_peak_rss() -> bool:
    """Reset this process's RSS high-water mark (VmHWM) to its current RSS: "5" into /proc/self/clear_refs (Linux
    4.0+, no privilege needed for one's own process). False where that is refused or missing."""
    try:
        with open("/proc/self/clear_refs", "w") as handle:
            handle.write("5")
        return True
    except OSError:
        return False


def release_free_memory() -> bool:
    """Give the heap's free pages back to the kernel (glibc's ``malloc_trim(0)``, every arena). Freed memory otherwise
    stays in this process's RSS: glibc keeps large freed blocks in its heaps (its mmap threshold rises with each
    large free) and one arena per thread that allocated (pycolmap's matcher and Ceres run thread pools), so each
    step would start from the previous one's peak instead of what is still in use. False: no glibc here."""
    try:
        libc = ctypes.CDLL(None)
        trim = libc.malloc_trim
    except (OSError, AttributeError):
        return False
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    trim(0)
    return True


def _descendants(pid: int) -> list[int]:
    """Every live descendant of ``pid`` (/proc/PID/task/TID/children)."""
    found, stack = [], [pid]
    while stack:
        parent = stack.pop()
        try:
            tasks = os.listdir(f"/proc/{parent}/task")
        except OSError:
            continue
        for tid in tasks:
            try:
                with open(f"/proc/{parent}/task/{tid}/children", "rb") as handle:
                    children = [int(c) for c in handle.read().split()]
            except (OSError, ValueError):
                continue
            found += children
            stack += children
    return found


def children_rss_kb(before: Collection[int] = ()) -> int:
    """The summed RSS (kB) of this process's live descendants (a long walk's segment workers), but those in
    ``before``: processes that ran before the step (a local Dask cluster's nanny and workers) are not its memory."""
    return sum(_status_kb("VmRSS", str(child)) or 0 for child in _descendants(os.getpid()) if child not in before)


def measure_memory(function: Callable, *args) -> tuple[Any, dict]:
    """``function(*args)`` and the memory it took where it ran: ``peak_rss_mb``, this process's RSS high-water mark
    during the call (VmHWM, reset when the call starts: exact, whatever the allocation's length); with child
    processes (segment workers), ``peak_children_rss_mb``, the peak of their summed RSS, sampled every
    ``MEMORY_SAMPLE_SECONDS``; ``rss_at_start_mb``, this process's RSS when it started (what earlier steps and the
    build still hold, after :func:`release_free_memory`). The high-water mark is one per process: when another
    measured call ran in this process at the same time (walks' steps in threads of their own), the figure covers
    both and ``peak_rss_shared`` says so. Where the mark cannot be reset, the figure is the process's peak so far
    (``peak_rss_since_start``)."""
    with _memory_lock:
        alone = _memory_state["active"] == 0
        if alone:  # another step's working memory is not this one's to give back
            release_free_memory()
        reset = _reset_peak_rss() if alone else True
        at_start = _status_kb("VmRSS")
        _memory_state["active"] += 1
        _memory_state["started"] += 1
        started = _memory_state["started"]
    children = [0]
    done = threading.Event()
    earlier = set(_descendants(os.getpid()))  # pids are not reused while their processes live

    def sample() -> None:
        while not done.wait(MEMORY_SAMPLE_SECONDS):
            children[0] = max(children[0], children_rss_kb(earlier))

    sampler = threading.Thread(target=sample, name="lmap-step-memory", daemon=True)
    sampler.start()
    try:
        value = function(*args)
    finally:
        done.set()
        sampler.join()
        with _memory_lock:
            _memory_state["active"] -= 1
            shared = not alone or _memory_state["started"] != started
            peak = _status_kb("VmHWM")
    memory: dict[str, Any] = {}
    if peak is not None:
        memory["peak_rss_mb"] = round(peak / 1024, 1)
        if at_start is not None:
            memory["rss_at_start_mb"] = round(at_start / 1024, 1)  # what earlier steps still hold
        if shared:
            memory["peak_rss_shared"] = True
        if not reset:
            memory["peak_rss_since_start"] = True
    if children[0]:
        memory["peak_children_rss_mb"] = round(children[0] / 1024, 1)
    return value, memory


def cpu_seconds() -> float:
    """User + system CPU seconds of this process and of its finished child processes (segment workers): a step's
    cost that a loaded machine changes far less than its wall seconds."""
    times = os.times()
    return times.user + times.system + times.children_user + times.children_system


class StepRunner:
    """Runs a build's steps in the staging folder, reusing what matches (module docstring).

    ``sources``: finished earlier builds to copy matching step outputs from (the published OUT);
    ``fresh``: reuse nothing; ``progress``: the build's ``BuildProgress`` (None: not recorded); ``executor``: where
    a walk's steps run (``mapper.cluster``; None: here). Walks may run their steps from threads of their own at
    once: what the runner shares (fingerprints, entries, progress) is kept under one lock, and its fingerprint,
    reuse and record stay here whoever runs the step."""

    def __init__(self, staging: Path, *, sources: Iterable[Path] = (), fresh: bool = False, progress=None,
                 versions: dict | None = None, executor=None) -> None:
        self.staging = Path(staging)
        self.sources = [Path(s) for s in sources]
        self.fresh = fresh
        self.progress = progress
        self.versions = versions or {}
        self.executor = executor
        self.fingerprints: dict[str, str] = {}  # step name (and key) -> fingerprint, for the steps run so far
        self._entries: list[tuple[tuple, dict]] = []  # (order, entry) per step: what the manifest's "steps" holds
        self.status: dict[str, str] = {}  # qualified step name -> "ran" | "reused", this run
        self._digests: dict[Path, str] = {}
        self._records: set[Path] = set()  # records this run made or reused
        self._outputs: set[Path] = set()  # every output file of this run's steps
        self._lock = threading.RLock()
        self._counts: dict[str | None, int] = {}  # entries so far per walk (None: the site's)
        self.tasks: dict[str, list[int]] = {}  # stage -> [done, total] of the executor's tasks (its console lines)
        self.say_tasks = True  # those lines on the console (off: --quiet)

    @property
    def entries(self) -> list[dict]:
        """One per step: every walk's reading first, then each walk's steps walk by walk in label order, then the
        site's, each in the order it ran: the same whatever walk finished first."""
        with self._lock:
            return [entry for _order, entry in sorted(self._entries, key=lambda item: item[0])]

    def _add_entry(self, entry: dict) -> None:
        walk = entry["walk"]
        count = self._counts[walk] = self._counts.get(walk, 0) + 1
        group = 2 if walk is None else 0 if entry["step"] == "read_input" else 1
        self._entries.append(((group, walk or "", count), entry))

    def expect_tasks(self, stage: str, total: int) -> None:
        """``total`` tasks of ``stage`` to come (one per walk): the console says ``stage: done/total tasks``."""
        with self._lock:
            self.tasks[stage] = [0, total]

    def _task_done(self, stage: str, ran: bool) -> None:
        counts = self.tasks.get(stage)
        if counts is None or self.executor is None or not self.executor.distributed:
            return
        counts[0] += 1
        if self.say_tasks:
            info(f"{stage}: {counts[0]}/{counts[1]} tasks" + ("" if ran else " (reused)"))

    # ------------------------------------------------------------------------------------ the staging folder

    def begin(self) -> None:
        """Keep only what can be reused from the staging folder an earlier run of this OUT left (every step
        record with intact outputs, and those outputs; ``mapper.outdir`` kept the folder for this); everything
        else it holds (reports, logs, half-written outputs of the step that was cut) goes. With ``fresh``, the
        folder is expected to be new (outdir made it so)."""
        keep: set[Path] = set()
        for path in self._record_files(self.staging):
            record = read_record(path)
            out_dir = path.parent.parent
            if record is None or not outputs_intact(out_dir, record["files"]):
                continue
            keep.add(path)
            keep.update(out_dir / name for name in record["files"])
        for root, dirs, files in os.walk(self.staging, topdown=False):
            root_path = Path(root)
            for name in files:
                path = root_path / name
                if path.parent == self.staging and name.startswith(MARKER_FILE):
                    continue  # the marker (outdir's), or its atomic writer's temporary file
                if name.endswith(STEP_LOCK_SUFFIX):
                    remove_stale_lock(path)  # kept while a task of an earlier run still holds it (mapper.cluster)
                    continue
                if path not in keep:
                    path.unlink()
            for name in dirs:
                path = root_path / name
                if path.is_symlink():
                    path.unlink()
                elif not any(path.iterdir()):
                    path.rmdir()

    def finish(self) -> None:
        """Remove records (and their outputs) of steps this run did not have (another walk label, a step that
        no longer exists): the published folder holds this build's steps only."""
        for path in self._record_files(self.staging):
            if path in self._records:
                continue
            record = read_record(path)
            out_dir = path.parent.parent
            for name in (record or {}).get("files", {}):
                if out_dir / name not in self._outputs:
                    (out_dir / name).unlink(missing_ok=True)
            path.unlink()
        for root, dirs, _files in os.walk(self.staging, topdown=False):
            for name in dirs:
                path = Path(root) / name
                if not path.is_symlink() and not any(path.iterdir()):
                    path.rmdir()

    @staticmethod
    def _record_files(folder: Path) -> list[Path]:
        return sorted(p for p in folder.rglob(f"{RECORD_DIR}/*.json") if p.is_file() and not p.is_symlink())

    # ------------------------------------------------------------------------------------------- one step

    def fingerprint(self, step: Step) -> str:
        inputs = {}
        for name, value in sorted(step.inputs.items()):
            if isinstance(value, Content):
                inputs[name] = value.digest
            elif isinstance(value, Produced):
                inputs[name] = "after"
            elif isinstance(value, Path):
                if value not in self._digests:
                    self._digests[value] = content_digest(value)
                inputs[name] = self._digests[value]
            else:
                inputs[name] = canonical_json(value)
        after = {}
        with self._lock:  # a walk's own step first (LABEL/NAME): another walk's of that name may have run since
            for name in step.after:
                own = f"{step.walk}/{name}" if step.walk and "/" not in name else None
                found = self.fingerprints.get(own) if own else None
                after[name] = found if found is not None else self.fingerprints.get(name)
        missing = [name for name, value in after.items() if value is None]
        if missing:
            raise RuntimeError(f"step {step.qualified_name} runs after {', '.join(missing)}, which have not run")
        text = canonical_json({"step": step.name, "walk": step.walk,
                               "options": step.options if step.key is None else step.key, "inputs": inputs,
                               "after": after, "versions": self.versions})
        return hashlib.sha256(text.encode()).hexdigest()

    def run(self, step: Step) -> dict:
        """Run ``step`` (or reuse it); its record."""
        fingerprint = self.fingerprint(step)
        record_path = step.out_dir / RECORD_DIR / f"{step.name}.json"
        with self._lock:
            if self.progress is not None:
                self.progress.start(step.name)
        started, cpu_started, task, memory = time.perf_counter(), cpu_seconds(), None, {}
        found = None if self.fresh else self._find(step, fingerprint)
        if found is not None:
            source, stored = found
            if source != self.staging:
                self._carry(step, source, stored, record_path)
            record, status, where = stored["record"], "reused", source
            info(f"{step.qualified_name if self._parallel() else step.name}: reused (fingerprint {fingerprint[:8]}…"
                 f"{'' if source == self.staging else f', from {source}'})")
        else:
            self._remove_outputs(step, record_path)
            step.out_dir.mkdir(parents=True, exist_ok=True)
            inputs = {k: v.value if isinstance(v, Content) else v.path if isinstance(v, Produced) else v
                      for k, v in step.inputs.items()}
            if step.walk is not None and self.executor is not None:  # a walk's step: the executor's task
                (record, memory), task = self.executor.run_step(
                    functools.partial(_measured_step, step.run), step.options, inputs, step.out_dir,
                    key=f"{step.name}-{step.walk}-{fingerprint[:8]}", label=f"walk {step.walk}, {step.name}",
                    outputs=step.outputs, cores=step.cores)
            else:
                record, memory = measure_memory(step.run, step.options, inputs, step.out_dir)
            # Written here, after the task has succeeded: a worker lost mid-step leaves no record, the step runs again.
            outputs = list(step.outputs) + [o for o in record.get("outputs", []) if o not in step.outputs]
            stored = {"tool": TOOL, "format": RECORD_FORMAT, "step": step.name, "walk": step.walk,
                      "fingerprint": fingerprint, "seconds": round(time.perf_counter() - started, 3),
                      "finished_unix": round(time.time(), 3), "outputs": outputs,
                      "files": list_outputs(step.out_dir, outputs), "record": record}
            write_text_atomic(record_path, json.dumps(stored, indent=1) + "\n")
            status, where = "ran", None
        seconds = time.perf_counter() - started
        spent = cpu_seconds() - cpu_started if task is None else task["cpu_seconds"]  # a task's own, on its worker
        with self._lock:
            self.fingerprints[step.name] = self.fingerprints[step.qualified_name] = fingerprint
            self.status[step.qualified_name] = status
            self._records.add(record_path)
            self._outputs.update(step.out_dir / name for name in stored["files"])
            entry = {"step": step.name, "walk": step.walk, "status": status, "fingerprint": fingerprint,
                     "seconds": round(seconds, 3), "cpu_seconds": round(spent, 3), **memory}
            if task is not None:  # where it ran: a cluster's worker, with how many cores
                entry.update(worker=task["worker"], cores=task["cores"])
            if status == "reused":
                entry["seconds_when_run"] = stored.get("seconds")
                entry["reused_from"] = "OUT.partial" if where == self.staging else "OUT"
            self._add_entry(entry)
            if self.progress is not None:
                self.progress.finish(step.name, seconds, status=status, **record.get("figures", {}))
            if step.walk is not None:
                self._task_done(step.name, status == "ran")
        return record

    def _parallel(self) -> bool:
        return self.executor is not None and self.executor.distributed

    def call(self, name: str, work: Callable[..., tuple[Any, dict]], walk: str | None = None,
             args: tuple = (), cores: int | None = 1, task: bool = False) -> Any:
        """A stage that is not cached (reading the input itself, the report): ``work(*args)`` returns (a value, its
        figures); timed and recorded like a step, entry status "ran" without a fingerprint. ``task``: a walk's stage
        that is the executor's task (``work`` then a module-level function, ``args`` picklable)."""
        with self._lock:
            if self.progress is not None:
                self.progress.start(name)
        started, cpu_started = time.perf_counter(), cpu_seconds()
        if task and walk is not None and self._parallel():
            ((value, figures), memory), task = self.executor.run_step(
                functools.partial(_measured_step, _call_work), work, args, None, key=f"{name}-{walk}",
                label=f"walk {walk}, {name}", cores=cores)
        else:
            ((value, figures), memory), task = measure_memory(work, *args), None
        seconds = time.perf_counter() - started
        spent = cpu_seconds() - cpu_started if task is None else task["cpu_seconds"]
        with self._lock:
            self._add_entry({"step": name, "walk": walk, "status": "ran", "fingerprint": None,
                             "seconds": round(seconds, 3), "cpu_seconds": round(spent, 3), **memory,
                             **({"worker": task["worker"], "cores": task["cores"]} if task else {})})
            if self.progress is not None:
                self.progress.finish(name, seconds, **figures)
            if task and walk is not None:
                self._task_done(name, True)
        return value

    def _find(self, step: Step, fingerprint: str) -> tuple[Path, dict] | None:
        """A finished run of ``step`` with ``fingerprint`` and intact outputs: in the staging folder, then in a
        source; (the folder, its record) or None."""
        relative = step.out_dir.relative_to(self.staging)
        for folder in [self.staging, *self.sources]:
            out_dir = folder / relative
            stored = read_record(out_dir / RECORD_DIR / f"{step.name}.json")
            if stored is not None and stored["fingerprint"] == fingerprint and \
                    outputs_intact(out_dir, stored["files"]) and all((out_dir / o).exists() for o in stored["outputs"]):
                return folder, stored
        return None

    def _remove_outputs(self, step: Step, record_path: Path, more: Iterable[str] = ()) -> None:
        """Before ``step`` runs or is carried in: its record goes first (a run cut short must leave none behind),
        then whatever an earlier run left under its names, including the outputs that run listed beyond the
        declared ones (occupancy.* of a metric map), so that no stale file is published with the new ones."""
        earlier = read_record(record_path)
        record_path.unlink(missing_ok=True)
        with self._lock:
            produced = set(self._outputs)
        for name in {*step.outputs, *more, *(earlier["outputs"] if earlier else [])}:
            path = step.out_dir / name
            if name not in step.outputs and any(p == path or path in p.parents for p in produced):
                continue  # an earlier step of this run writes it now (sparse/ moves to alignment with priors)
            remove_path(path)

    def _carry(self, step: Step, source: Path, stored: dict, record_path: Path) -> None:
        """Copy a source's outputs of ``step`` into the staging folder, then its record (listing the copies)."""
        source_dir = source / step.out_dir.relative_to(self.staging)
        self._remove_outputs(step, record_path, stored["outputs"])
        for name in stored["files"]:
            clone_or_copy(source_dir / name, step.out_dir / name)
        stored["files"] = list_outputs(step.out_dir, stored["outputs"], known=stored["files"])
        write_text_atomic(record_path, json.dumps(stored, indent=1) + "\n")


def _measured_step(run: Callable, options: Any, inputs: Any, out_dir: Path | None) -> tuple[Any, dict]:
    """A step's ``run`` as the executor calls it, measured where it runs (a Dask worker's process, or this one):
    (its record, :func:`measure_memory`'s figures)."""
    return measure_memory(run, options, inputs, out_dir)


def _call_work(work: Callable[..., tuple[Any, dict]], args: tuple, _out_dir) -> tuple[Any, dict]:
    """``StepRunner.call``'s work as an executor's step (``run(options, inputs, out_dir)``)."""
    return work(*args)
