"""Atomic file writes: a temporary file beside the target, flushed to disk, then renamed into place,
so a crash never leaves half a file under the final name."""

from __future__ import annotations

import os
import stat
import tempfile
from pathlib import Path

from export.errors import ForeignFileError

SIGNATURE_BYTES = 1 << 20  # an lmap output's signature stands in its first MiB (a GLB lists its scene nodes before it)


def new_file_mode() -> int:
    """The mode an ordinary new file gets (0666 minus the umask); mkstemp's own 0600 would hide a map or an
    export from the robot's other users."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def fsync_directory(directory: str | os.PathLike) -> None:
    """Make a rename in ``directory`` durable (POSIX); a no-op where directories cannot be opened."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    write_files_atomic([(path, data)])


def write_files_atomic(files: list[tuple[str | os.PathLike, bytes]]) -> None:
    """Write every file to a temporary file beside it first, then rename them all into place: files that go
    together (a PGM and the YAML that describes it) are never left as a new one beside an old one because a
    write failed halfway."""
    temporaries: list[tuple[str, Path]] = []
    try:
        for path, data in files:
            path = Path(path)
            path.parent.mkdir(parents=True, exist_ok=True)
            handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
            temporaries.append((temporary, path))
            os.chmod(temporary, new_file_mode())
            with os.fdopen(handle, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
        for temporary, path in temporaries:
            os.replace(temporary, path)
    except BaseException:
        for temporary, _ in temporaries:
            if os.path.exists(temporary):
                os.unlink(temporary)
        raise


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    write_bytes_atomic(path, text.encode("utf-8"))


def check_overwritable(path: str | os.PathLike, signature: bytes, what: str) -> None:
    """Refuse (ForeignFileError) to replace ``path`` unless it is absent or an earlier lmap output of the same
    kind: a regular file whose first bytes hold ``signature``. Call it before the work, so a refusal costs
    nothing."""
    path = Path(path)
    try:
        mode = os.lstat(path).st_mode
    except FileNotFoundError:
        return
    except OSError as error:
        raise ForeignFileError(f"{path}: cannot check it before writing ({error.strerror})") from None
    if not stat.S_ISREG(mode):
        raise ForeignFileError(f"{path} exists and is not a regular file; choose another output path")
    try:
        with open(path, "rb") as f:
            head = f.read(SIGNATURE_BYTES)
    except OSError as error:
        raise ForeignFileError(f"{path}: cannot read it to check it is lmap's ({error.strerror})") from None
    if signature not in head:
        raise ForeignFileError(f"{path} exists and is not {what} written by lmap; lmap overwrites only its own "
                               "outputs: choose another output path or move the file away")
