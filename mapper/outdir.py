"""Output folders: lmap replaces only what it can prove it wrote, one writer per OUT, and a publish that
leaves OUT or its predecessor at every instant. ``lmap build`` and ``lmap detect`` write through here;
every command that opens OUT calls :func:`recover_if_needed` first.

Names beside ``OUT`` (all in OUT's parent folder):

* ``OUT.partial/`` -- the staging folder. It holds lmap's marker file ``.lmap-out`` from the moment it is
  created (JSON: ``tool``, ``kind`` build|detect, the ``out`` it is for, a random ``build_id``, pid, host,
  created time). A failed or interrupted run leaves it, with its logs; the next run replaces it only when
  it carries the marker for this OUT's name and OUT's lock is free (an empty folder is replaced too). A build
  claimed with ``resume`` keeps an earlier build's staging folder instead (a new marker, ``resumed_from`` the
  old id): nothing in it is deleted before the new build has taken the step outputs it can reuse
  (``mapper.steps``); the published OUT is only ever read, until the publish replaces it.
* ``OUT.lock`` -- an advisory ``flock`` held for the whole run (released by the kernel when the process
  dies); its content names the holder. Born with its content (written to a temporary file, then
  hard-linked into place), never deleted unless it is lmap's and held by the deleting process.
* ``OUT.publishing`` -- a journal, only when the file system has no atomic exchange (see below).

Proof of ownership: a published OUT holds the marker with ``complete: true`` and the list of every entry
lmap wrote (``files``); a build's ``manifest.json`` carries ``"tool": "landmark-mapper"`` and the same
``build_id``. OUT is replaced only when it is empty or carries that proof and holds nothing else (a
``results.jsonl`` a user put there later stops the replacement). Builds of lmap versions before the marker
are accepted when ``manifest.json`` says ``"tool": "landmark-mapper"``, ``sparse/`` exists and every entry
is a name lmap builds write; detect folders of those versions when they hold only detect's own files.
A command that adds a file to a published OUT must add it to the marker's ``files`` (``lmap report``
rewrites ``report.html``, which is listed already).

Publish: ``renameat2(RENAME_EXCHANGE)`` swaps the staging folder and OUT atomically (Linux 3.15+, on
ext4, xfs, btrfs, tmpfs and most others), then the old build, now at the staging name and marked, is
removed. Where the exchange is not available: journal, ``OUT -> OUT.old``, ``OUT.partial -> OUT``, remove
``OUT.old``, remove the journal; a run cut in between is finished (the new build is complete) or rolled
back by the next command that opens OUT, guided by the journal's build ids, with a warning line.
"""

from __future__ import annotations

import ctypes
import errno
import fcntl
import json
import os
import re
import secrets
import shutil
import socket
import stat
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from export.buildfiles import MANIFEST_FILE, TOOL
from export.files import fsync_directory
from mapper import __version__
from mapper.console import warn
from mapper.errors import InputError

MARKER_FILE = ".lmap-out"
KIND_BUILD = "build"
KIND_DETECT = "detect"
STAGING_SUFFIX = ".partial"
OLD_SUFFIX = ".old"
LOCK_SUFFIX = ".lock"
JOURNAL_SUFFIX = ".publishing"
LOCK_RECORD_BYTES = 1024  # the lock file's content is one fixed-size record, rewritten in one write()

# What builds and detect runs of lmap versions before the marker wrote (their folders are replaceable).
LEGACY_BUILD_NAMES = {"manifest.json", "map.lmap", "map.glb", "report.html", "landmarks_gallery.png",
                      "landmarks_topdown.png", "landmarks_summary.json", "sparse", "keyframes.txt", "points.ply",
                      "database.db", "detections.jsonl", "tracks.npz", "detections_contact_sheet.png", "logs",
                      "frames", "work"}
LEGACY_DETECT_NAMES = {"detections.jsonl", "tracks.npz", "detections_contact_sheet.png", "overlays", "frames"}
# A temporary file of export.files.write_bytes_atomic left by a kill: ".NAME.RANDOM.tmp".
ATOMIC_LEFTOVER = re.compile(r"^\.(?P<name>.+)\.[^.]+\.tmp$")


class OwnershipError(InputError):
    """A folder or file lmap would have to replace or delete is not provably lmap's."""


class BusyError(InputError):
    """Another lmap process holds OUT's lock."""


@dataclass(frozen=True)
class OutPaths:
    """OUT and the names lmap uses beside it."""

    out: Path
    staging: Path
    old: Path
    lock: Path
    journal: Path

    @classmethod
    def of(cls, out: str | os.PathLike) -> "OutPaths":
        out = resolve_out(out)
        return cls(out=out, staging=out.with_name(out.name + STAGING_SUFFIX),
                   old=out.with_name(out.name + OLD_SUFFIX), lock=out.with_name(out.name + LOCK_SUFFIX),
                   journal=out.with_name(out.name + JOURNAL_SUFFIX))


def resolve_out(out: str | os.PathLike) -> Path:
    """OUT as an absolute path without ``.``/``..`` (so ``-o .`` names a folder with a parent); refuses ``/``
    and a symbolic link (renaming the link would leave the folder it points to behind)."""
    path = Path(os.path.abspath(os.fspath(out)))
    if path.parent == path:
        raise InputError(f"output {path} is the root of the file system: give a folder below it with -o")
    if path.is_symlink():
        raise InputError(f"output {path} is a symbolic link: give the folder it points to "
                         f"({os.path.realpath(path)}) with -o")
    return path


# ---------------------------------------------------------------------------------------------- markers


def new_marker(kind: str, out: Path) -> dict:
    return {"tool": TOOL, "kind": kind, "out": str(out), "build_id": secrets.token_hex(8), "version": __version__,
            "pid": os.getpid(), "host": socket.gethostname(), "created_unix": round(time.time(), 3),
            "created": time.strftime("%Y-%m-%d %H:%M:%S %z"), "complete": False}


def read_marker(folder: Path) -> dict | None:
    """lmap's marker of ``folder``, or None when it has none (or one lmap did not write)."""
    path = folder / MARKER_FILE
    try:
        if not stat.S_ISREG(path.lstat().st_mode):
            return None
        marker = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    if not (isinstance(marker, dict) and marker.get("tool") == TOOL and isinstance(marker.get("build_id"), str)
            and marker.get("kind") in (KIND_BUILD, KIND_DETECT)):
        return None
    return marker


def write_marker(folder: Path, marker: dict) -> None:
    from export.files import write_text_atomic

    write_text_atomic(folder / MARKER_FILE, json.dumps(marker, indent=1) + "\n")


def read_manifest_tool(folder: Path) -> dict | None:
    """``manifest.json`` of ``folder`` when it is lmap's (``"tool": "landmark-mapper"``), else None."""
    try:
        manifest = json.loads((folder / MANIFEST_FILE).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    return manifest if isinstance(manifest, dict) and manifest.get("tool") == TOOL else None


def inventory(folder: Path) -> list[str]:
    """Every entry below ``folder`` (folders end in "/"), relative, sorted; the marker itself excluded."""
    entries = []
    for root, dirs, files in os.walk(folder):
        relative = Path(root).relative_to(folder)
        entries += [(relative / d).as_posix() + "/" for d in dirs]
        entries += [(relative / f).as_posix() for f in files if not (root == str(folder) and f == MARKER_FILE)]
    return sorted(entries)


def foreign_entries(folder: Path, known: set[str]) -> list[str]:
    """Entries of ``folder`` not in ``known`` (an inventory), allowing an atomic writer's leftover temp file."""
    extra = []
    for entry in inventory(folder):
        if entry in known:
            continue
        leftover = ATOMIC_LEFTOVER.match(Path(entry.rstrip("/")).name)
        parent = Path(entry.rstrip("/")).parent.as_posix()
        if leftover and (leftover["name"] if parent == "." else f"{parent}/{leftover['name']}") in known:
            continue
        extra.append(entry)
    return extra


def why_not_replaceable(folder: Path, kind: str) -> str | None:
    """Why lmap may not replace ``folder`` with new ``kind`` output, or None when it may (it is absent,
    empty, or provably an earlier lmap output of the same kind that holds nothing else)."""
    if not folder.exists() and not folder.is_symlink():
        return None
    if folder.is_symlink():
        return "is a symbolic link"
    if not folder.is_dir():
        return "exists and is not a folder"
    try:
        names = {p.name for p in folder.iterdir()}
    except OSError as error:
        return f"cannot be listed ({error.strerror})"
    if not names:
        return None
    marker = read_marker(folder)
    if marker is None:
        return legacy_reason(folder, names, kind)
    if marker["kind"] != kind:
        return f"is lmap {marker['kind']} output, not {kind} output (-o replaces only the same command's output)"
    if kind == KIND_BUILD:
        manifest = read_manifest_tool(folder)
        adopted = marker.get("adopted")  # an earlier version's build, marked just before its replacement
        if manifest is None or (not adopted and manifest.get("build_id") != marker["build_id"]):
            return f"has lmap's marker but its {MANIFEST_FILE} is missing or from another build"
    if not marker.get("complete") or not isinstance(marker.get("files"), list):
        # A staging folder's marker lists nothing, so it cannot prove what else the folder holds.
        return "is an unfinished lmap run's working folder (a failed build renamed?), not a published output"
    extra = foreign_entries(folder, set(marker["files"]))
    if extra:
        shown = ", ".join(extra[:3]) + (f" and {len(extra) - 3} more" if len(extra) > 3 else "")
        return f"holds {shown}, which lmap did not write"
    return None


def legacy_reason(folder: Path, names: set[str], kind: str) -> str | None:
    """Folders written by lmap versions before the marker: accepted only when every entry is theirs."""
    if kind == KIND_BUILD:
        manifest = read_manifest_tool(folder)
        if manifest is None:
            what = (f"its {MANIFEST_FILE} is not lmap's" if (folder / MANIFEST_FILE).exists()
                    else f"no {MARKER_FILE} marker, no lmap {MANIFEST_FILE}")
            return f"is not an lmap build folder ({what})"
        outputs = manifest.get("outputs") if isinstance(manifest.get("outputs"), dict) else {}
        known = LEGACY_BUILD_NAMES | {str(v).strip("/") for v in outputs.values() if isinstance(v, str)}
        if not (folder / "sparse").is_dir():
            return f"is not an lmap build folder (an lmap {MANIFEST_FILE} but no sparse/)"
    else:
        known = LEGACY_DETECT_NAMES
        if not {"detections.jsonl", "tracks.npz"} <= names:
            return f"is not lmap detect output (no {MARKER_FILE} marker, no detections.jsonl + tracks.npz)"
    extra = sorted(names - known)
    if extra:
        return f"holds {', '.join(extra[:3])}{' ...' if len(extra) > 3 else ''}, which lmap did not write"
    return None


def check_replaceable(folder: Path, kind: str) -> None:
    reason = why_not_replaceable(folder, kind)
    if reason is not None:
        raise OwnershipError(f"{folder} {reason}; lmap replaces only folders it made: choose another -o or "
                             "move it away")


def remove_owned(folder: Path, build_id: str | None) -> bool:
    """Delete ``folder`` when it is lmap's (its marker's build id is ``build_id``, or any marker when None)
    or empty; True when it is gone."""
    if not folder.exists():
        return True
    marker = read_marker(folder)
    if marker is not None and (build_id is None or marker["build_id"] == build_id):
        shutil.rmtree(folder)
        return True
    try:
        folder.rmdir()  # an empty folder loses nothing
        return True
    except OSError:
        return False


# ------------------------------------------------------------------------------------------------- lock


@dataclass
class OutLock:
    """OUT's advisory lock, held for a whole run; released by :meth:`release` or by the process's death."""

    path: Path
    fd: int

    @classmethod
    def acquire(cls, paths: OutPaths, command: str) -> "OutLock":
        record = {"tool": TOOL, "command": command, "out": str(paths.out), "pid": os.getpid(),
                  "host": socket.gethostname(), "started_unix": round(time.time(), 3),
                  "started": time.strftime("%Y-%m-%d %H:%M:%S %z")}
        try:
            paths.lock.parent.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise InputError(f"cannot create the folder {paths.lock.parent} for {paths.out} ({error.strerror}"
                             + ("; a file is in the way" if isinstance(error, (FileExistsError, NotADirectoryError))
                                else "") + ")") from None
        for _ in range(20):
            fd = _open_or_create_lock(paths.lock, record)
            if fd is None:
                continue  # created or removed by another process meanwhile: look again
            try:
                if not stat.S_ISREG(os.fstat(fd).st_mode):
                    raise OwnershipError(f"{paths.lock} exists and is not a file; move it away or choose "
                                         "another -o")
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except BlockingIOError:
                    raise BusyError(f"{paths.out} is being written by {describe_holder(read_lock_record(fd))} "
                                    f"(lock {paths.lock}); wait for it to finish or choose another -o") from None
                if not _same_file(fd, paths.lock):
                    os.close(fd)  # its holder deleted it on release; take the new one
                    continue
                if read_lock_record(fd) is None:
                    raise OwnershipError(f"{paths.lock} exists and is not lmap's lock file; move it away or "
                                         "choose another -o")
                _write_lock_record(fd, record)
                return cls(path=paths.lock, fd=fd)
            except BaseException:
                if fd is not None:
                    try:
                        os.close(fd)
                    except OSError:
                        pass
                raise
        raise BusyError(f"{paths.lock} keeps changing: another lmap process is starting on {paths.out}; try again")

    def release(self) -> None:
        if self.fd < 0:
            return
        if _same_file(self.fd, self.path):
            try:
                self.path.unlink()  # still locked by us: nobody else can be holding it
            except OSError:
                pass
        os.close(self.fd)
        self.fd = -1


def _open_or_create_lock(path: Path, record: dict) -> int | None:
    try:
        return os.open(path, os.O_RDWR | os.O_NOFOLLOW)
    except FileNotFoundError:
        pass
    except OSError as error:
        if error.errno == errno.ELOOP:
            raise OwnershipError(f"{path} is a symbolic link, not lmap's lock file; move it away or choose "
                                 "another -o") from None
        raise InputError(f"cannot open {path} ({error.strerror})") from None
    # Born with its content: a temporary file, hard-linked into place (fails if the name exists).
    try:
        handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as error:
        raise InputError(f"cannot create a lock file in {path.parent} ({error.strerror})") from None
    try:
        _write_lock_record(handle, record)
        try:
            os.link(temporary, path)
        except FileExistsError:
            return None
        except OSError:  # a file system without hard links: exclusive create, content written at once
            try:
                fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o644)
            except FileExistsError:
                return None
            try:
                _write_lock_record(fd, record)
            except BaseException:  # a lock file without its record would read as someone else's forever
                os.close(fd)
                os.unlink(path)
                raise
            return fd
        return os.open(path, os.O_RDWR | os.O_NOFOLLOW)
    except FileNotFoundError:
        return None
    finally:
        os.close(handle)
        try:
            os.unlink(temporary)
        except OSError:
            pass


def _write_lock_record(fd: int, record: dict) -> None:
    data = json.dumps(record).encode().ljust(LOCK_RECORD_BYTES - 1) + b"\n"
    os.pwrite(fd, data, 0)
    os.fsync(fd)


def read_lock_record(fd: int) -> dict | None:
    try:
        # One JSON line; a longer earlier record may leave bytes after the newline.
        record = json.loads(os.pread(fd, 16 * LOCK_RECORD_BYTES, 0).split(b"\n", 1)[0].decode("utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    return record if isinstance(record, dict) and record.get("tool") == TOOL else None


def describe_holder(record: dict | None) -> str:
    if record is None:
        return "another process"
    return (f"lmap {record.get('command', '?')} (pid {record.get('pid', '?')} on {record.get('host', '?')}, "
            f"started {record.get('started', '?')})")


def _same_file(fd: int, path: Path) -> bool:
    try:
        here, there = os.fstat(fd), os.stat(path, follow_symlinks=False)
    except OSError:
        return False
    return (here.st_dev, here.st_ino) == (there.st_dev, there.st_ino)


# --------------------------------------------------------------------------------------------- renames

RENAME_NOREPLACE = 1
RENAME_EXCHANGE = 2
AT_FDCWD = -100
_renameat2 = None


def _libc_renameat2():
    global _renameat2
    if _renameat2 is None:
        try:
            function = ctypes.CDLL(None, use_errno=True).renameat2
            function.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
            function.restype = ctypes.c_int
            _renameat2 = function
        except (AttributeError, OSError):
            _renameat2 = False
    return _renameat2


def renameat2(source: Path, target: Path, flags: int) -> bool:
    """renameat2(2); False when this system or file system does not offer it (the caller falls back)."""
    function = _libc_renameat2()
    if not function:
        return False
    if function(AT_FDCWD, os.fsencode(source), AT_FDCWD, os.fsencode(target), flags) == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False
    raise OSError(code, os.strerror(code), str(source), None, str(target))


def exchange(a: Path, b: Path) -> bool:
    """Swap two folders atomically; False when not available here."""
    return renameat2(a, b, RENAME_EXCHANGE)


def rename(source: Path, target: Path) -> None:
    """One rename of the fallback publish (a separate function so tests can cut a publish here)."""
    os.rename(source, target)


def rename_new(source: Path, target: Path) -> None:
    """Rename to a name that must not exist (never replaces an empty folder someone just made)."""
    if not renameat2(source, target, RENAME_NOREPLACE):
        if target.exists() or target.is_symlink():
            raise FileExistsError(errno.EEXIST, "exists", str(target))
        os.rename(source, target)


# ---------------------------------------------------------------------------------------------- claim


class Claim:
    """One run's hold on OUT: the lock, a fresh marked staging folder, and :meth:`publish`.

    Use as a context manager; leaving it (normally or by an error) releases the lock and leaves the
    staging folder, with its logs, when it was not published."""

    def __init__(self, out: str | os.PathLike, kind: str, resume: bool = False) -> None:
        self.paths = OutPaths.of(out)
        self.kind = kind
        self.resume = resume  # keep an earlier build's staging folder of this OUT for its reusable step outputs
        self.resumed_from: str | None = None  # the build id of the staging folder kept (None: a new one)
        self.marker: dict = {}
        self.lock: OutLock | None = None

    @property
    def out(self) -> Path:
        return self.paths.out

    @property
    def staging(self) -> Path:
        return self.paths.staging

    @property
    def build_id(self) -> str:
        return self.marker["build_id"]

    def __enter__(self) -> "Claim":
        self.lock = OutLock.acquire(self.paths, self.kind)
        try:
            recover(self.paths)
            check_replaceable(self.paths.out, self.kind)
            self._fresh_staging()
        except BaseException:
            self.release()
            raise
        return self

    def __exit__(self, *_exc) -> None:
        self.release()

    def release(self) -> None:
        if self.lock is not None:
            self.lock.release()
            self.lock = None

    def _fresh_staging(self) -> None:
        staging = self.paths.staging
        if staging.exists() or staging.is_symlink():
            if staging.is_symlink() or not staging.is_dir():
                raise OwnershipError(f"{staging} exists and is not a folder lmap made; move it away or choose "
                                     "another -o")
            marker = read_marker(staging)
            if marker is not None and Path(str(marker.get("out"))).name != self.paths.out.name:
                raise OwnershipError(f"{staging} is lmap output made for {marker.get('out')}, not a staging folder "
                                     f"of {self.paths.out}; move it away or choose another -o")
            if self.resume and marker is not None and marker["kind"] == self.kind == KIND_BUILD:
                # A failed or killed build of this OUT (or the previous output a publish left at this name): kept
                # as it is, under a new marker, so that nothing it holds is deleted before the new build has
                # taken what it can reuse (mapper.steps.StepRunner.begin removes the rest). OUT is not touched.
                self.resumed_from = marker["build_id"]
                self.marker = new_marker(self.kind, self.paths.out) | {"resumed_from": marker["build_id"]}
                write_marker(staging, self.marker)
                return
            if not remove_owned(staging, None):  # lmap's (we hold OUT's lock, so no run is using it) or empty
                raise OwnershipError(
                    f"{staging} is not an lmap staging folder (no {MARKER_FILE} marker); lmap deletes only "
                    "what it made: move it away or choose another -o (an interrupted build of an lmap "
                    "version without the marker has none: delete it yourself)")
        try:
            staging.mkdir()
        except OSError as error:
            raise InputError(f"cannot create {staging} ({error.strerror})") from None
        self.marker = new_marker(self.kind, self.paths.out)
        write_marker(staging, self.marker)

    def previous_build(self) -> Path | None:
        """OUT when it is a finished lmap output of this kind (marked complete, holding only what lmap wrote): a
        source a new build may copy reusable step outputs from. Read only; it stays as it is until publish."""
        out = self.paths.out
        marker = read_marker(out) if out.is_dir() and not out.is_symlink() else None
        if marker is None or marker["kind"] != self.kind or not marker.get("complete"):
            return None
        return out if why_not_replaceable(out, self.kind) is None else None

    def publish(self) -> None:
        """Make the finished staging folder OUT. For a build, ``manifest.json`` must exist and carry
        this run's ``build_id``."""
        paths, staging = self.paths, self.paths.staging
        if self.lock is None:
            raise RuntimeError("publish() outside the claim")
        if self.kind == KIND_BUILD:
            manifest = read_manifest_tool(staging)
            if manifest is None or manifest.get("build_id") != self.build_id:
                raise RuntimeError(f"{staging / MANIFEST_FILE} is missing or lacks this run's build_id")
        self.marker.update(complete=True, finished_unix=round(time.time(), 3))
        self.marker["files"] = inventory(staging)
        write_marker(staging, self.marker)
        try:
            if not (paths.out.exists() or paths.out.is_symlink()):
                rename_new(staging, paths.out)
            else:
                # OUT may have changed during the run (a file added): check again, adopt an older lmap's build.
                try:
                    check_replaceable(paths.out, self.kind)
                except OwnershipError as error:
                    raise OwnershipError(f"{error} (the new output is complete in {staging})") from None
                old_id = adopt(paths.out, self.kind)
                if exchange(staging, paths.out):
                    fsync_directory(paths.out.parent)
                    remove_previous(staging, old_id)
                else:
                    publish_with_journal(paths, old_id, self.build_id)
        except OSError as error:
            raise InputError(f"cannot publish {paths.out} ({error.strerror or error}); the new output is complete "
                             f"in {staging}") from None
        fsync_directory(paths.out.parent)


def claim(out: str | os.PathLike, kind: str, resume: bool = False) -> Claim:
    """``with claim(OUT, KIND_BUILD) as c: ...write into c.staging...; c.publish()``. ``resume``: an earlier
    build's staging folder of this OUT is kept (with a new marker) instead of removed, for its reusable steps."""
    return Claim(out, kind, resume)


def adopt(folder: Path, kind: str) -> str | None:
    """The build id of a replaceable OUT, giving a folder of an earlier lmap version a marker first (so
    that it is provably lmap's at every step of the swap); None for an empty folder."""
    marker = read_marker(folder)
    if marker is not None:
        return marker["build_id"]
    if not any(folder.iterdir()):
        return None
    marker = new_marker(kind, folder) | {"complete": True, "adopted": True, "files": inventory(folder)}
    write_marker(folder, marker)
    return marker["build_id"]


# -------------------------------------------------------------------------------- journal and recovery


def publish_with_journal(paths: OutPaths, old_id: str | None, new_id: str) -> None:
    """Two renames where the exchange is not available, with a journal that lets the next command finish
    or roll back a publish cut between them."""
    from export.files import write_text_atomic

    if paths.old.exists() or paths.old.is_symlink():
        raise OwnershipError(f"{paths.old} exists and this file system cannot swap folders atomically; move it "
                             f"away (the new output is complete in {paths.staging})")
    if paths.journal.exists() or paths.journal.is_symlink():
        raise OwnershipError(f"{paths.journal} exists and is not a journal of this run; move it away (the new "
                             f"output is complete in {paths.staging})")
    write_text_atomic(paths.journal, json.dumps({"tool": TOOL, "out": str(paths.out), "old": str(paths.old),
                                                 "staging": str(paths.staging), "old_id": old_id,
                                                 "new_id": new_id}) + "\n")
    fsync_directory(paths.out.parent)
    rename(paths.out, paths.old)
    rename(paths.staging, paths.out)
    fsync_directory(paths.out.parent)
    try:
        remove_previous(paths.old, old_id)
    finally:
        paths.journal.unlink()  # the new output is OUT: nothing is left to finish or roll back


def read_journal(path: Path) -> dict | None:
    try:
        journal = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    if isinstance(journal, dict) and journal.get("tool") == TOOL and isinstance(journal.get("new_id"), str):
        return journal
    return None


def _marker_id(folder: Path) -> str | None:
    marker = read_marker(folder) if folder.is_dir() else None
    return marker["build_id"] if marker else None


def recover(paths: OutPaths) -> str | None:
    """Finish or roll back a publish cut between its renames (the caller holds OUT's lock). Returns what
    was done (also printed as a warning), None when there was nothing to do."""
    journal = read_journal(paths.journal)
    if journal is None:
        return None  # no journal, or a file of that name that is not lmap's: nothing of ours to finish
    old_id, new_id = journal.get("old_id"), journal["new_id"]
    out_id, staging_id = _marker_id(paths.out), _marker_id(paths.staging)
    staging_complete = staging_id == new_id and bool(read_marker(paths.staging).get("complete"))
    if paths.out.exists() and out_id == new_id:
        done = f"finished an interrupted publish of {paths.out} (removed the previous output)"
    elif not paths.out.exists() and staging_complete:
        rename_new(paths.staging, paths.out)
        done = f"finished an interrupted publish: {paths.out} is the new output"
    elif not paths.out.exists() and paths.old.is_dir() and (
            (old_id is not None and _marker_id(paths.old) == old_id)
            or (old_id is None and not any(paths.old.iterdir()))):
        rename_new(paths.old, paths.out)
        done = f"rolled back an interrupted publish: {paths.out} is the previous output again"
    elif paths.out.exists() and out_id == old_id:
        paths.journal.unlink()  # cut before the first rename: OUT is untouched, the new output stays staged
        done = f"an interrupted publish of {paths.out} had not started; the new output stays in {paths.staging}"
        warn(done)
        return done
    else:
        raise InputError(f"{paths.journal} records an interrupted publish of {paths.out} that lmap cannot "
                         f"finish (build ids changed); look at {paths.out}, {paths.old} and {paths.staging}, "
                         "keep the right one as OUT and delete the journal")
    fsync_directory(paths.out.parent)
    try:
        if paths.old.is_dir():
            remove_previous(paths.old, old_id)
    finally:
        paths.journal.unlink()
    warn(done)
    return done


def remove_previous(folder: Path, build_id: str | None) -> None:
    """After a publish, delete the previous output now at ``folder`` (lmap's, with ``build_id``; an empty folder
    when None). Best effort: the new OUT is in place whatever happens here, so a failure is a warning."""
    try:
        removed = remove_owned(folder, build_id) if build_id is not None else _remove_if_empty(folder)
    except OSError as error:
        warn(f"the previous output is now {folder} and could not be removed ({error.strerror or error}); "
             "delete it by hand")
        return
    if not removed:
        warn(f"the previous output is now {folder} and is not provably lmap's any more; it was left in place")


def _remove_if_empty(folder: Path) -> bool:
    try:
        folder.rmdir()
        return True
    except OSError:
        return False


def recover_if_needed(out: str | os.PathLike) -> str | None:
    """For every command that opens OUT: finish or roll back a cut publish first. Nothing is touched (no
    lock file made) unless a journal exists; when another lmap process holds the lock, it is left alone."""
    try:
        paths = OutPaths.of(out)
    except InputError:
        return None
    if read_journal(paths.journal) is None:
        return None
    try:
        lock = OutLock.acquire(paths, "recover")
    except BusyError:
        return None  # a publish is under way; it finishes itself
    try:
        return recover(paths)
    finally:
        lock.release()
