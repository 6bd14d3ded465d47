"""Errors of the map file. ``export`` never imports ``mapper``, so it has its own error classes; the
``lmap`` CLI turns :class:`MapFileError` into ``error: ...`` and exit code 1, like any bad input."""

from __future__ import annotations


class MapFileError(Exception):
    """A map file that cannot be read or used: missing, not a map, damaged, or of an unknown version.

    ``rule``: the rule of docs/map-format.md ("Rules", ``export.schema.RULES``) that the file breaks; the message
    ends with "(rule: NAME)" so that the one ``error:`` line names it.
    """

    def __init__(self, message: str, rule: str | None = None):
        self.rule = rule
        message = message.replace("\r", " ").replace("\n", " ")  # one line, whatever SQLite's own report held
        super().__init__(f"{message} (rule: {rule})" if rule else message)


class MapFormatError(MapFileError):
    """The file is not a valid landmark map: not SQLite, truncated, corrupted, or breaking the schema."""


class MapVersionError(MapFileError):
    """The map's major schema version is one this reader does not know."""

    def __init__(self, message: str, rule: str | None = "version"):
        super().__init__(message, rule)


class ForeignFileError(MapFileError):
    """An output path holds a file that lmap did not write: lmap refuses to overwrite it."""
