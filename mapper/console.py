"""Console output for long work: one progress bar per stage, and a capture of native (C++) logs.

pycolmap logs through glog to the process's stderr file descriptor; :func:`native_log_to` points that
descriptor at a log file for the duration of a stage so the console shows our progress bars, not
thousands of glog lines. Nothing here runs at import time.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import click


_console = None


def console():
    """The terminal's stderr, kept on its own descriptor so it stays visible while fd 2 is redirected."""
    global _console
    if _console is None:
        sys.stderr.flush()
        _console = os.fdopen(os.dup(2), "w", buffering=1)
    return _console


def info(message: str) -> None:
    click.echo(message, file=console())


def warn(message: str) -> None:
    click.echo(click.style("warning: ", fg="yellow") + message, file=console())


class Stage:
    """A named stage with a progress bar on stderr and its elapsed seconds."""

    def __init__(self, name: str, total: int | None = None, quiet: bool = False) -> None:
        self.name = name
        self.total = total
        self.quiet = quiet or not total
        self.done = 0
        self.seconds = 0.0
        self._start = 0.0
        self._bar = None

    def __enter__(self) -> "Stage":
        self._start = time.perf_counter()
        if not self.quiet:
            self._bar = click.progressbar(length=self.total, label=f"{self.name:<22}", file=console(),
                                          show_pos=True, show_eta=True, width=30)
            self._bar.__enter__()
        else:
            info(f"{self.name} ...")
        return self

    def advance(self, steps: int = 1) -> None:
        self.done += steps
        if self._bar is not None:
            self._bar.update(steps)

    def set(self, done: int) -> None:
        if done > self.done:
            self.advance(done - self.done)

    def __exit__(self, *exc) -> None:
        self.seconds = time.perf_counter() - self._start
        if self._bar is not None:
            self._bar.__exit__(*exc)


@contextlib.contextmanager
def native_log_to(log_path: Path | None) -> Iterator[None]:
    """Send whatever native code writes to stderr (fd 2) into ``log_path`` until the block ends."""
    if log_path is None:
        yield
        return
    log_path.parent.mkdir(parents=True, exist_ok=True)
    sys.stderr.flush()
    saved = os.dup(2)
    with open(log_path, "ab") as log:
        os.dup2(log.fileno(), 2)
        try:
            yield
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)


def crash_log_dir() -> Path:
    """Where unexpected errors leave their traceback: ``$XDG_CACHE_HOME/lmap`` (default ``~/.cache/lmap``)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "lmap"


def write_crash_log(text: str) -> Path | None:
    """Write ``text`` (a traceback and what was run) to a new ``crash-TIMESTAMP.log``; the path, or None when no
    folder could take it. Tries the cache folder, then the system's temporary folder; never raises."""
    import tempfile

    stamp = time.strftime("%Y%m%d-%H%M%S")
    for folder in (crash_log_dir(), Path(tempfile.gettempdir()) / "lmap"):
        try:
            folder.mkdir(parents=True, exist_ok=True)
            for attempt in range(100):
                path = folder / f"crash-{stamp}-{os.getpid()}{f'-{attempt}' if attempt else ''}.log"
                try:
                    with open(path, "x", encoding="utf-8", errors="backslashreplace") as log:
                        log.write(text)
                    return path
                except FileExistsError:
                    continue
        except Exception:  # noqa: BLE001 - a crash report must not crash: try the next folder
            continue
    return None
