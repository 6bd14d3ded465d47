"""Readers of the files a build folder holds, one reader per format, shared by the report, the build and
``lmap`` commands (``export`` never imports ``mapper``, so the readers live here)."""

from __future__ import annotations

import json
import math
from pathlib import Path

from export.errors import MapFileError
from export.style import format_bytes

DETECTIONS_FILE = "detections.jsonl"
MANIFEST_FILE = "manifest.json"
TOOL = "landmark-mapper"  # a build manifest's "tool", lmap's marker files' too
MAX_MANIFEST_BYTES = 256_000_000  # a manifest is kilobytes to a few MB (frame names); anything this big is not one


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


def read_manifest(folder: Path) -> dict:
    """The checked ``manifest.json`` of a build folder (finished, or a failed build's staging folder)."""
    if not folder.is_dir():
        raise NotABuildError(f"{folder} is not a folder: give the output folder of `lmap build -o OUT`")
    path = folder / MANIFEST_FILE
    if not path.is_file():
        partial = folder.with_name(folder.name + ".partial")
        hint = f"; {partial} holds an unfinished build (`lmap report {partial}` explains it)" if partial.is_dir() else ""
        raise NotABuildError(f"{folder} is not a finished lmap build: it has no {MANIFEST_FILE} "
                             f"(give the folder `lmap build -o OUT` wrote){hint}")
    if path.stat().st_size > MAX_MANIFEST_BYTES:
        raise NotABuildError(f"{path} is {format_bytes(path.stat().st_size)}, too large for a manifest; rebuild with "
                             "`lmap build`")
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise NotABuildError(f"{path}: not a readable manifest ({error}); rebuild with `lmap build`") from None
    return check_manifest(manifest, str(path))


def check_manifest(manifest: object, where: str) -> dict:
    if not isinstance(manifest, dict) or manifest.get("tool") != TOOL:
        raise NotABuildError(f"{where}: not an lmap build manifest (no \"tool\": \"landmark-mapper\")")
    for path, kind in MANIFEST_FIELDS.items():
        check_manifest_field(manifest, path, kind, where)
    alignment = manifest.get("alignment")
    if alignment and not isinstance(alignment.get("residual_rmse"), (int, float)):
        raise NotABuildError(f"{where}: field alignment.residual_rmse (metres) is missing or not a number; "
                             "rebuild with `lmap build`")
    return manifest


# The manifest fields the report reads, and what each must be when present (a part may be absent or null: older
# and failed builds lack some). "*" walks a list's items. Anything else is refused naming the field, not a crash.
MANIFEST_FIELDS = {
    "input": "object", "input.frame_names": "names", "input.source": "text", "camera": "object", "sfm": "object",
    "sfm.counts": "object", "sfm.seconds": "object", "sfm.initialisation": "object",
    "sfm.fragments": "objects", "sfm.fragments.*.first": "text", "sfm.fragments.*.last": "text",
    "sfm.fragments.*.initial_pair": "names", "sfm.bridges": "objects", "sfm.unregistered": "objects",
    "sfm.unregistered.*.name": "text", "seconds": "object", "counts": "object", "detection": "object",
    "detection.frames": "integer", "detection.detection_frames": "integer", "detection.boxes": "integer",
    "landmarks": "object", "map_file": "object", "versions": "object", "options": "object",
    "alignment": "object", "alignment.scale": "number", "alignment.residual_max": "number", "failure": "object",
    "stages": "objects", "planned_stages": "names", "outputs": "object",
}
_KINDS = {
    "object": (lambda v: isinstance(v, dict), "an object"),
    "objects": (lambda v: isinstance(v, list) and all(isinstance(x, dict) for x in v), "a list of objects"),
    "names": (lambda v: isinstance(v, list) and all(isinstance(x, str) for x in v), "a list of names"),
    "text": (lambda v: isinstance(v, str), "text"),
    "integer": (lambda v: isinstance(v, int) and not isinstance(v, bool), "a whole number"),
    "number": (lambda v: isinstance(v, (int, float)) and not isinstance(v, bool), "a number"),
}


def check_manifest_field(node: object, path: str, kind: str, where: str, done: str = "") -> None:
    head, _, rest = path.partition(".")
    if head == "*":
        for i, item in enumerate(node if isinstance(node, list) else []):
            check_manifest_field(item, rest, kind, where, f"{done}[{i}]")
        return
    value = node.get(head) if isinstance(node, dict) else None
    if value is None:
        return
    name = f"{done}.{head}" if done else head
    if rest:
        check_manifest_field(value, rest, kind, where, name)
        return
    test, words = _KINDS[kind]
    if not test(value):
        raise NotABuildError(f"{where}: field {name} must be {words}, got {json.dumps(value)[:40]}; "
                             "rebuild with `lmap build`")


# Where a build keeps each output when its manifest does not say (builds before the walks/LABEL/ layout kept the
# walk's files at the top of OUT, under these names).
LEGACY_OUTPUTS = {"database": "database.db", "detections": DETECTIONS_FILE, "tracks": "tracks.npz", "model": "sparse"}


def build_output(folder: Path, manifest: dict | None, key: str) -> Path:
    """A build folder's output ``key`` ("database", "detections", "tracks", "model", ...): the path its manifest's
    ``outputs`` names (relative to the folder), else where builds before the walks/ layout put it."""
    outputs = manifest.get("outputs") if isinstance(manifest, dict) else None
    relative = outputs.get(key) if isinstance(outputs, dict) else None
    if not isinstance(relative, str) or not relative.strip("/") or Path(relative).is_absolute() or ".." in Path(relative).parts:
        relative = LEGACY_OUTPUTS.get(key, key)
    return Path(folder) / relative.strip("/")
