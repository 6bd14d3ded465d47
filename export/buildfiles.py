"""Readers of the files a build folder holds, one reader per format, shared by the report, the build and
``lmap`` commands (``export`` never imports ``mapper``, so the readers live here)."""

from __future__ import annotations

import json
import math
from pathlib import Path

from export.errors import MapFileError

DETECTIONS_FILE = "detections.jsonl"


class NotABuildError(MapFileError):
    """The folder is not an lmap build, or one of its files is damaged. A MapFileError, so the ``lmap`` CLI
    reports it as ``error: ...`` with exit code 1, like any bad map."""


def read_detections(path: Path) -> list[dict]:
    """The records of ``detections.jsonl`` in frame order: ``frame`` (name), ``boxes`` ([x0, y0, x1, y1] in frame
    pixels) and the detector's counts. A damaged line is an error naming the file and the line."""
    records = []
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as error:
        raise NotABuildError(f"{path}: cannot read ({error})") from None
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as error:
            raise NotABuildError(f"{path} line {number}: not JSON ({error})") from None
        if not isinstance(record, dict) or not isinstance(record.get("frame"), str) \
                or not isinstance(record.get("boxes"), list):
            raise NotABuildError(f"{path} line {number}: expected a record with \"frame\" and \"boxes\"")
        for box in record["boxes"]:
            if not (isinstance(box, list) and len(box) == 4
                    and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                            for v in box)):
                raise NotABuildError(f"{path} line {number}: a box is not 4 finite numbers: {str(box)[:60]}")
        records.append(record)
    return records
