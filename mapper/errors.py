"""User-facing errors.

Every failure that a user's input or data can cause is raised as :class:`LmapError` with a message that
says what was wrong and what to do. The CLI turns it into ``error: ...`` on stderr and exit code 1; it
never shows a traceback for these.
"""

from __future__ import annotations


class LmapError(Exception):
    """An error caused by the user's input or data (exit code 1)."""


class InputError(LmapError):
    """Bad or unreadable input: a traversal, a calibration file, a pose file, a map."""


class ReconstructionError(LmapError):
    """SfM could not produce a model; the message carries the counts that explain why."""
