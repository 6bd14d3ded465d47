"""Errors of the map file. ``export`` never imports ``mapper``, so it has its own error classes; the
``lmap`` CLI turns :class:`MapFileError` into ``error: ...`` and exit code 1, like any bad input."""

from __future__ import annotations


class MapFileError(Exception):
    """A map file that cannot be read or used: missing, not a map, damaged, or of an unknown version."""


class MapFormatError(MapFileError):
    """The file is not a valid landmark map: not SQLite, truncated, corrupted, or breaking the schema."""


class MapVersionError(MapFileError):
    """The map's major schema version is one this reader does not know."""
