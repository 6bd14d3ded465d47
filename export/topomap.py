"""The landmark map file: writer, reader and validator, one symmetric module.

``write_map`` is the only code that writes a map: it checks the ``LandmarkMap`` first (ids, references,
shapes, finite numbers), writes a temporary SQLite file beside the target, fsyncs it, validates it and renames
it into place, so a crash leaves either the previous map or the new one, never half a map, and what it
publishes every reader accepts. ``open_map`` checks every rule of ``export.schema.RULES`` before it returns a
reader (``MapFileError`` naming the first rule broken), so ``read_map``, ``validate_map`` and every command that
opens a map share one check; they need nothing but ``sqlite3``, ``zlib`` and numpy (no pycolmap, no OpenCV).

The format is defined in ``export.schema`` and documented in ``docs/map-format.md``.
"""

from __future__ import annotations

import json
import math
import os
import re
import sqlite3
import tempfile
import zlib
from collections import Counter, defaultdict
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from functools import lru_cache
from importlib import metadata
from pathlib import Path

import numpy as np

from export import schema
from export.errors import MapFileError, MapFormatError, MapVersionError
from export.files import fsync_directory, new_file_mode
from export.style import format_bytes
from landmarks.types import (
    Edge,
    Keyframe,
    Landmark,
    LandmarkChange,
    LandmarkEvidence,
    LandmarkMap,
    LandmarkPoint,
    LandmarkView,
    MapCamera,
    SINGLE_WALK_ID,
    MapWalk,
    Patch,
    change_of_evidence,
    implicit_walk,
)

SQLITE_HEADER = b"SQLite format 3\x00"
_NATIVE = {"<f8": np.float64, "<f4": np.float32, "u1": np.uint8}


# --------------------------------------------------------------------------------------------- summary


@dataclass
class MapSummary:
    """What a map file holds, in counts: ``lmap info``, and what ``write_map`` returns."""

    path: str
    bytes: int
    format: str
    schema_version: str
    tool_version: str
    units: str
    n_cameras: int
    n_keyframes: int
    n_landmarks: int
    n_views: int
    n_points: int
    n_patches: int
    n_edges: int
    landmarks_by_kind: dict[str, int]
    edges_by_kind: dict[str, int]
    bytes_by_table: dict[str, int] | None  # pages per table incl. its indexes; None without SQLite's dbstat
    option_sections: list[str] = field(default_factory=list)  # build option sections recorded (schema 1.3+)
    walks: dict[str, int] = field(default_factory=dict)  # walk label -> its keyframes (one implicit walk before 1.4)
    # landmarks per change status (schema 1.5+, table landmark_changes); {} before 1.5
    changes: dict[str, int] = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)

    def format_text(self) -> str:
        kinds = ", ".join(f"{n} {k}" for k, n in sorted(self.landmarks_by_kind.items())) or "none"
        edges = ", ".join(f"{n} {k}" for k, n in sorted(self.edges_by_kind.items())) or "none"
        lines = [
            f"{self.path}: {self.format} {self.schema_version} (written by landmark-mapper {self.tool_version}), "
            f"{format_bytes(self.bytes)}, units {self.units}",
            f"  landmarks  {self.n_landmarks} ({kinds})",
            f"  keyframes  {self.n_keyframes} (cameras {self.n_cameras})",
            f"  views      {self.n_views} (landmark-keyframe observations)",
            f"  points     {self.n_points} (with SIFT descriptors)",
            f"  patches    {self.n_patches} (PNG)",
            f"  edges      {self.n_edges} ({edges})",
            f"  options    {', '.join(self.option_sections) or 'none recorded'} (what the map was built with)",
        ]
        if self.walks:
            shown = ", ".join(f"{label} {n}" for label, n in list(self.walks.items())[:10])
            more = f", ... {len(self.walks) - 10} more" if len(self.walks) > 10 else ""
            lines.append(f"  walks      {len(self.walks)} ({shown}{more} keyframes)")
        if len(self.walks) >= 2 and self.changes:
            lines.append("  changes    " + ", ".join(f"{n} {status}" for status, n in self.changes.items())
                         + " (the last walk against the earlier ones)")
        if self.bytes_by_table:
            parts = ", ".join(f"{t} {format_bytes(n)}" for t, n in self.bytes_by_table.items())
            lines.append(f"  bytes by table: {parts}")
        return "\n".join(lines)


# ----------------------------------------------------------------------------------------------- blobs


def _encode(value, layout: schema.BlobLayout, what: str) -> bytes:
    array = np.asarray(value)
    if None in layout.shape:
        array = array.reshape(-1)
    elif array.shape != layout.shape:
        if array.size != math.prod(layout.shape):
            raise ValueError(f"{what}: {layout.column} has shape {array.shape}, expected {layout.shape}")
        array = array.reshape(layout.shape)
    if layout.dtype == "u1":
        if array.dtype != np.uint8 and array.size and (array.min() < 0 or array.max() > 255
                                                       or not np.array_equal(array, np.round(array))):
            raise ValueError(f"{what}: {layout.column} must hold integers 0..255")
    elif not np.all(np.isfinite(array)):
        raise ValueError(f"{what}: {layout.column} has non-finite values")
    return np.ascontiguousarray(array, dtype=layout.dtype).tobytes()


def _decode(blob, layout: schema.BlobLayout, what: str, count: int | None = None) -> np.ndarray:
    """Blob -> native-endian array of the layout's shape (``count`` elements for variable layouts)."""
    if not isinstance(blob, bytes):
        raise MapFormatError(f"{what}: {layout.table}.{layout.column} is {type(blob).__name__}, not a blob")
    shape = layout.shape if None not in layout.shape else (count if count is not None else -1,)
    expected = math.prod(shape) * layout.itemsize if -1 not in shape else None
    if (expected is not None and len(blob) != expected) or len(blob) % layout.itemsize:
        raise MapFormatError(f"{what}: {layout.table}.{layout.column} has {len(blob)} bytes, expected "
                             f"{expected if expected is not None else f'a multiple of {layout.itemsize}'}")
    return np.frombuffer(blob, dtype=layout.dtype).reshape(shape).astype(_NATIVE[layout.dtype])


def png_size(png: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR chunk, None when the bytes are not a PNG."""
    if len(png) < 24 or png[:8] != schema.PNG_SIGNATURE or png[12:16] != b"IHDR":
        return None
    return int.from_bytes(png[16:20], "big"), int.from_bytes(png[20:24], "big")


def _vector(value, n: int, what: str) -> tuple[float, ...]:
    array = np.asarray(value, dtype=np.float64).reshape(-1)
    if array.size != n:
        raise ValueError(f"{what}: expected {n} numbers, got shape {np.shape(value)}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{what}: non-finite value in {array.tolist()}")
    return tuple(float(x) for x in array)


def _number(value, what: str) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{what}: non-finite value {value}")
    return value


# ---------------------------------------------------------------------------------------------- writer


def default_tool_version() -> str:
    try:
        return metadata.version("landmark-mapper")
    except metadata.PackageNotFoundError:
        return "unknown"


def write_map(landmark_map: LandmarkMap, path: str | os.PathLike, *, tool_version: str | None = None) -> MapSummary:
    """Write ``landmark_map`` to ``path`` atomically and return what the file holds.

    ``tool_version`` goes into ``meta.tool_version``; by default ``landmark_map.meta["tool_version"]`` or the
    installed landmark-mapper version. An inconsistent map (duplicate ids, dangling references, wrong shapes,
    NaN) raises ValueError before anything is written; an existing file at ``path`` is only ever replaced by
    a complete new one.
    """
    path = Path(path)
    _check_map(landmark_map)
    meta = {"format": schema.FORMAT_NAME, "schema_version": schema.SCHEMA_VERSION, "units": landmark_map.units,
            **schema.CONVENTIONS, "tool_version": default_tool_version(), **landmark_map.meta}
    if tool_version is not None:
        meta["tool_version"] = tool_version
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(handle)
    temporary = Path(temporary_name)
    try:
        os.chmod(temporary, new_file_mode())
        _write_database(temporary, landmark_map, meta)
        with open(temporary, "rb") as f:
            os.fsync(f.fileno())
        # The validator reads the finished file before it takes the name: what write_map publishes is a map that
        # every reader accepts, and a rule the in-memory checks missed leaves the previous map in place.
        try:
            with open_map(temporary) as reader:
                summary = reader.summary()
        except MapFileError as error:
            raise ValueError(f"the map breaks a rule of the file format: {error}") from error
        os.replace(temporary, path)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise
    fsync_directory(path.parent)
    summary.path = str(path)
    return summary


def _write_database(file: Path, landmark_map: LandmarkMap, meta: dict[str, str]) -> None:
    connection = sqlite3.connect(file, isolation_level=None)
    try:
        # The file is a private temporary: a crash loses only it, so no rollback journal and no per-page
        # syncs (write_map fsyncs the finished file once before the rename).
        connection.execute("PRAGMA journal_mode = OFF")
        connection.execute("PRAGMA synchronous = OFF")
        connection.execute("PRAGMA foreign_keys = ON")
        connection.executescript(schema.SCHEMA_SQL)
        connection.execute("BEGIN")
        for table, rows in _table_rows(landmark_map, meta):
            columns = _expected_columns()[table]
            sql = f"INSERT INTO {table} ({', '.join(columns)}) VALUES ({', '.join('?' * len(columns))})"
            try:
                connection.executemany(sql, rows)
            except sqlite3.IntegrityError as error:
                raise ValueError(f"map rejected by the schema in table {table}: {error}") from error
        # The version goes in last, with the meta rows, in the same transaction: a file cut short before the
        # commit is never mistaken for a map.
        connection.execute(f"PRAGMA user_version = {schema.encode_user_version(schema.SCHEMA_MAJOR, schema.SCHEMA_MINOR)}")
        connection.execute("COMMIT")
    finally:
        connection.close()


def _table_rows(landmark_map: LandmarkMap, meta: dict[str, str]) -> Iterator[tuple[str, Iterator[tuple]]]:
    """(table, rows) in the column order of ``_expected_columns``; rows are generated while inserting so
    that a big map is never held twice in memory. ``meta`` comes last (see ``_write_database``)."""
    yield "cameras", ((c.camera_id, c.model, int(c.width), int(c.height),
                       _encode(np.asarray(c.params, dtype=np.float64), schema.blob_layout("cameras", "params"),
                               f"camera {c.camera_id}"))
                      for c in landmark_map.cameras)
    yield "walks", ((w.walk_id, w.label, w.source, int(w.frames), int(w.component))
                    for w in landmark_map.walks_or_implicit())
    yield "keyframes", ((k.keyframe_id, k.name, int(k.index), k.camera_id,
                         None if k.timestamp is None else _number(k.timestamp, f"keyframe {k.name} timestamp"),
                         _encode(k.world_from_cam, schema.blob_layout("keyframes", "world_from_cam"),
                                 f"keyframe {k.name}"), k.walk_id)
                        for k in landmark_map.keyframes)
    yield "landmarks", (_landmark_row(lm) for lm in landmark_map.landmarks)
    yield "landmark_walks", ((None, landmark_id, walk_id, num_views)
                             for landmark_id, walks in landmark_map.landmark_walks().items()
                             for walk_id, num_views in walks.items())
    descriptor = schema.blob_layout("landmark_points", "descriptor")
    yield "landmark_points", ((p.point_id, p.landmark_id, *_vector(p.xyz, 3, f"point {p.point_id} xyz"),
                               *(int(v) for v in np.asarray(p.rgb).reshape(3)),
                               _encode(p.descriptor, descriptor, f"point {p.point_id}"), int(p.num_observations))
                              for p in landmark_map.points)
    extra = schema.blob_layout("point_descriptors", "descriptor")
    yield "point_descriptors", ((None, p.point_id, _encode(d, extra, f"point {p.point_id} extra descriptor"))
                                for p in landmark_map.points
                                for d in np.asarray(p.extra_descriptors, dtype=np.uint8).reshape(-1, 128))
    yield "landmark_views", ((view_id, v.landmark_id, v.keyframe_id,
                              *_vector(v.box, 4, f"view {view_id} box"), int(v.num_points),
                              *_vector(v.bearing_cam, 3, f"view {view_id} bearing"),
                              _number(v.distance, f"view {view_id} distance"))
                             for view_id, v in enumerate(landmark_map.views))
    yield "patches", (_patch_row(p) for p in landmark_map.patches)
    axes_of = {lm.landmark_id: np.asarray(lm.axes, dtype=np.float64).reshape(3, 3) for lm in landmark_map.landmarks}
    yield "landmark_edges", (_edge_row(edge_id, e, axes_of[e.landmark_a])
                             for edge_id, e in enumerate(landmark_map.edges))
    yield "build_options", ((None, section, name, json.dumps(value, allow_nan=False))
                            for section, options in sorted(landmark_map.build_options.items())
                            for name, value in sorted(options.items()))
    yield "landmark_evidence", ((None, e.landmark_id, e.walk_id, int(e.expected), int(e.found))
                                for e in sorted(landmark_map.evidence, key=lambda e: (e.landmark_id, e.walk_id)))
    yield "landmark_changes", (_change_row(c) for c in sorted(landmark_map.changes, key=lambda c: c.landmark_id))
    yield "meta", iter(sorted(meta.items()))


def _landmark_row(lm: Landmark) -> tuple:
    what = f"landmark {lm.landmark_id}"
    normal = (None, None, None) if lm.normal is None else _vector(lm.normal, 3, f"{what} normal")
    return (lm.landmark_id, lm.kind, *_vector(lm.center, 3, f"{what} center"),
            _encode(lm.axes, schema.blob_layout("landmarks", "axes"), what),
            *_vector(lm.extent, 3, f"{what} extent"), *normal, lm.colour_name,
            _encode(lm.hsv_histogram, schema.blob_layout("landmarks", "hsv_histogram"), what),
            _number(lm.size, f"{what} size"), int(lm.num_views))


def _patch_row(p: Patch) -> tuple:
    what = f"patch {p.patch_id}"
    size = png_size(bytes(p.png))
    if size is None:
        raise ValueError(f"{what}: png is not a PNG file")
    return (p.patch_id, p.landmark_id, p.keyframe_id, *_vector(p.box, 4, f"{what} box"), *size, bytes(p.png),
            _encode(p.hsv_histogram, schema.blob_layout("patches", "hsv_histogram"), what), int(p.num_merged))


def _change_row(c: LandmarkChange) -> tuple:
    displacement = (None, None, None) if c.displacement is None else _vector(
        c.displacement, 3, f"landmark {c.landmark_id} displacement")
    return (None, c.landmark_id, min(c.judged_walk_ids), c.status, c.partner_id, *displacement)


def _edge_row(edge_id: int, e: Edge, axes_a: np.ndarray) -> tuple:
    what = f"edge {edge_id} ({e.kind} {e.landmark_a}-{e.landmark_b})"
    offset = np.array(_vector(e.offset, 3, f"{what} offset"))
    # The same offset in landmark a's own box frame: what a robot that sees a (and not the map frame) needs.
    offset_in_a = axes_a.T @ offset
    return (edge_id, e.kind, e.landmark_a, e.landmark_b, _number(e.weight, f"{what} weight"),
            *offset.tolist(), *offset_in_a.tolist(), _number(e.distance, f"{what} distance"))


def _check_map(landmark_map: LandmarkMap) -> None:
    """Ids unique, references resolvable, derived lists consistent: the writer never writes a map that
    ``validate_map`` would reject."""
    if landmark_map.units not in schema.UNITS:
        raise ValueError(f"units {landmark_map.units!r}: expected one of {schema.UNITS}")
    for key, value in landmark_map.meta.items():
        if not isinstance(key, str) or not isinstance(value, str):
            raise ValueError(f"meta {key!r}: keys and values must be strings (json.dumps structured values)")
        if key in schema.RESERVED_META_KEYS:
            raise ValueError(f"meta key {key!r} is written by the map format itself")

    def unique(ids: list, what: str) -> set:
        duplicates = [i for i, n in Counter(ids).items() if n > 1]
        if duplicates:
            raise ValueError(f"duplicate {what}: {sorted(duplicates)[:10]}")
        return set(ids)

    _check_build_options(landmark_map.build_options)
    camera_ids = unique([c.camera_id for c in landmark_map.cameras], "camera ids")
    for camera in landmark_map.cameras:
        expected = schema.COLMAP_MODEL_NUM_PARAMS.get(camera.model)
        if expected is None:
            raise ValueError(f"camera {camera.camera_id}: unknown COLMAP model {camera.model!r}")
        if np.asarray(camera.params).size != expected:
            raise ValueError(f"camera {camera.camera_id}: {camera.model} has {expected} parameters, "
                             f"got {np.asarray(camera.params).size}")
    keyframe_ids = unique([k.keyframe_id for k in landmark_map.keyframes], "keyframe ids")
    unique([k.name for k in landmark_map.keyframes], "keyframe names")
    for keyframe in landmark_map.keyframes:
        if keyframe.camera_id not in camera_ids:
            raise ValueError(f"keyframe {keyframe.name}: camera {keyframe.camera_id} is not in the map")
    _check_walks(landmark_map, unique)
    landmark_ids = unique([lm.landmark_id for lm in landmark_map.landmarks], "landmark ids")
    unique([p.point_id for p in landmark_map.points], "point ids")
    unique([p.patch_id for p in landmark_map.patches], "patch ids")

    points_of: dict[int, list[int]] = defaultdict(list)
    for point in landmark_map.points:
        if point.landmark_id not in landmark_ids:
            raise ValueError(f"point {point.point_id}: landmark {point.landmark_id} is not in the map")
        points_of[point.landmark_id].append(point.point_id)
    keyframes_of: dict[int, set[int]] = defaultdict(set)
    for view in landmark_map.views:
        if view.landmark_id not in landmark_ids or view.keyframe_id not in keyframe_ids:
            raise ValueError(f"view of landmark {view.landmark_id} in keyframe {view.keyframe_id}: "
                             "landmark or keyframe is not in the map")
        keyframes_of[view.landmark_id].add(view.keyframe_id)
    for lm in landmark_map.landmarks:
        # The file stores views and points, not these lists: the reader derives them, so they must agree.
        if sorted(lm.point_ids) != sorted(points_of[lm.landmark_id]):
            raise ValueError(f"landmark {lm.landmark_id}: point_ids {sorted(lm.point_ids)[:10]} differ from the "
                             f"points whose landmark_id is {lm.landmark_id} {sorted(points_of[lm.landmark_id])[:10]}")
        if sorted(set(lm.keyframe_ids)) != sorted(keyframes_of[lm.landmark_id]):
            raise ValueError(f"landmark {lm.landmark_id}: keyframe_ids {sorted(lm.keyframe_ids)[:10]} differ from "
                             f"the keyframes of its views {sorted(keyframes_of[lm.landmark_id])[:10]}")
        if not lm.kind or not lm.colour_name:
            raise ValueError(f"landmark {lm.landmark_id}: kind and colour_name must not be empty")
    for patch in landmark_map.patches:
        if patch.landmark_id not in landmark_ids or patch.keyframe_id not in keyframe_ids:
            raise ValueError(f"patch {patch.patch_id}: landmark {patch.landmark_id} or keyframe "
                             f"{patch.keyframe_id} is not in the map")
    unique([(e.kind, e.landmark_a, e.landmark_b) for e in landmark_map.edges], "edges (kind, a, b)")
    for edge in landmark_map.edges:
        if edge.landmark_a not in landmark_ids or edge.landmark_b not in landmark_ids:
            raise ValueError(f"{edge.kind} edge {edge.landmark_a}-{edge.landmark_b}: landmark not in the map")
        if edge.landmark_a == edge.landmark_b:
            raise ValueError(f"{edge.kind} edge {edge.landmark_a}-{edge.landmark_b}: an edge joins two landmarks")
    _check_changes(landmark_map, unique)


def _check_changes(landmark_map: LandmarkMap, unique: Callable[[list, str], set]) -> None:
    """Evidence and changes (rules ``unique``, ``references`` and ``changes``): objects and walks of the map, found <=
    expected, one judged split that is a suffix of the walks (the walks from ``since_walk_id`` on), moved pairs."""
    objects = {lm.landmark_id: lm for lm in landmark_map.objects}
    walk_ids = sorted(w.walk_id for w in landmark_map.walks_or_implicit())
    unique([(e.landmark_id, e.walk_id) for e in landmark_map.evidence], "evidence rows (landmark, walk)")
    for e in landmark_map.evidence:
        what = f"evidence of landmark {e.landmark_id} in walk {e.walk_id}"
        if e.landmark_id not in objects or e.walk_id not in walk_ids:
            raise ValueError(f"{what}: not a landmark (the ground has none) or not a walk of the map")
        for name in ("expected", "found"):
            value = getattr(e, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not 0 <= value <= schema.INT_MAX:
                raise ValueError(f"{what}: {name} {value!r} is not an integer 0..{schema.INT_MAX}")
        if e.found > e.expected:
            raise ValueError(f"{what}: found {e.found} > expected {e.expected} (a frame that found it also looked)")
    unique([c.landmark_id for c in landmark_map.changes], "change rows (landmark)")
    judged = {tuple(sorted(c.judged_walk_ids)) for c in landmark_map.changes}
    if len(judged) > 1:
        raise ValueError(f"changes judged for several sets of walks {sorted(judged)}: a map stores one judgement")
    for walks in judged:
        if not walks or list(walks) != [w for w in walk_ids if w >= walks[0]]:
            raise ValueError(f"changes judged for walks {list(walks)}: the map file stores the walks from one walk "
                             f"on (a suffix of {walk_ids}): judge_changes' default, or every walk added after a label")
    compared = all(walks and walks[0] > walk_ids[0] for walks in judged)  # an earlier walk to compare with
    change_of = {c.landmark_id: c for c in landmark_map.changes}
    for c in landmark_map.changes:
        what = f"change of landmark {c.landmark_id}"
        if not compared and c.status != schema.UNKNOWN_STATUS:
            raise ValueError(f"{what}: status {c.status!r}, but every walk of the map is judged: with no earlier walk "
                             f"to compare, every status is {schema.UNKNOWN_STATUS}")
        if c.landmark_id not in objects:
            raise ValueError(f"{what}: not a landmark of the map (the ground has no status)")
        if c.status not in schema.CHANGE_STATUSES:
            raise ValueError(f"{what}: status {c.status!r} is not one of {', '.join(schema.CHANGE_STATUSES)}")
        moved = c.status == schema.MOVED_STATUS
        if moved != (c.partner_id is not None) or moved != (c.displacement is not None):
            raise ValueError(f"{what}: a moved landmark has a partner and a displacement, any other neither")
        if moved:
            partner = change_of.get(c.partner_id)
            if partner is None or partner.status != schema.MOVED_STATUS or partner.partner_id != c.landmark_id:
                raise ValueError(f"{what}: its partner {c.partner_id} is not a moved landmark paired with it")
            problem = displacement_problem(objects[c.landmark_id].center, objects[c.partner_id].center,
                                           c.displacement)
            if problem:
                raise ValueError(f"{what}: {problem}")


def displacement_problem(center, partner_center, displacement) -> str | None:
    """What is wrong with a moved landmark's displacement (partner's centre minus its own, rule ``changes``)."""
    center = np.asarray(center, np.float64).reshape(3)
    expected = np.asarray(partner_center, np.float64).reshape(3) - center
    error = np.abs(np.asarray(displacement, np.float64).reshape(3) - expected).max()
    if not error <= schema.DISPLACEMENT_TOLERANCE * (1 + np.linalg.norm(center)):
        return (f"displacement {np.round(np.asarray(displacement, np.float64), 6).tolist()} is not its partner's "
                f"centre minus its own ({np.round(expected, 6).tolist()})")
    return None


def _check_walks(landmark_map: LandmarkMap, unique: Callable[[list, str], set]) -> None:
    """Walks (rule ``walks``): ids and labels unique, labels one word without "/", every keyframe in a walk, and in a
    map of two or more walks every keyframe named LABEL/IMAGE with its own walk's label."""
    walks = landmark_map.walks_or_implicit()
    walk_ids = unique([w.walk_id for w in walks], "walk ids")
    unique([w.label for w in walks], "walk labels")
    for walk in walks:
        what = f"walk {walk.walk_id} ({walk.label!r})"
        if not isinstance(walk.label, str) or not walk.label or any(ch.isspace() or ord(ch) < 32 or ord(ch) == 127
                                                                    for ch in walk.label):
            raise ValueError(f"{what}: a walk label is one word (not empty, no spaces or control characters)")
        if schema.WALK_NAME_SEPARATOR in walk.label:
            raise ValueError(f"{what}: a walk label holds no {schema.WALK_NAME_SEPARATOR!r} (frames are named "
                             "LABEL/IMAGE)")
        if walk.source is not None and (not isinstance(walk.source, str) or not walk.source.strip()
                                        or any(ord(ch) < 32 or ord(ch) == 127 for ch in walk.source)):
            raise ValueError(f"{what}: source {walk.source!r} must be None or a non-empty text without control "
                             "characters")
        for name in ("walk_id", "frames", "component"):
            value = getattr(walk, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not 0 <= value <= schema.INT_MAX:
                raise ValueError(f"{what}: {name} {value!r} is not an integer 0..{schema.INT_MAX}")
    label_of = {w.walk_id: w.label for w in walks}
    for keyframe in landmark_map.keyframes:
        if keyframe.walk_id not in walk_ids:
            raise ValueError(f"keyframe {keyframe.name}: walk {keyframe.walk_id} is not in the map "
                             f"(walks {sorted(walk_ids)[:10]})")
        prefix = label_of[keyframe.walk_id] + schema.WALK_NAME_SEPARATOR
        if len(walks) > 1 and not (keyframe.name.startswith(prefix) and len(keyframe.name) > len(prefix)):
            raise ValueError(f"keyframe {keyframe.name}: a map of {len(walks)} walks names its keyframes LABEL/IMAGE; "
                             f"this one is in walk {keyframe.walk_id}, so its name starts with {prefix!r}")


def _check_build_options(build_options: dict) -> None:
    """Sections and names one word, values JSON scalars (the file's rule ``options`` checks the known ones)."""
    if not isinstance(build_options, dict):
        raise ValueError(f"build_options must be a dict of sections, got {type(build_options).__name__}")
    for section, options in build_options.items():
        if not isinstance(options, dict):
            raise ValueError(f"build_options[{section!r}] must be a dict of option name -> value")
        for name in (section, *options):
            if not isinstance(name, str) or not name or any(ch.isspace() or ord(ch) < 32 for ch in name):
                raise ValueError(f"build option section or name {name!r}: one word")
        for name, value in options.items():
            if not isinstance(value, (bool, int, float, str)) or (isinstance(value, float) and not math.isfinite(value)):
                raise ValueError(f"build option {section}.{name} = {value!r}: a finite number, a boolean or a string")


@lru_cache(maxsize=None)
def _schema_columns(minor: int = schema.SCHEMA_MINOR) -> dict[str, list[tuple[str, str, bool]]]:
    """table -> [(column, declared type, nullable)] of a file of ``SCHEMA_MAJOR.minor`` (this version's by default),
    from the SQL itself: the tables and columns added after ``minor`` left out."""
    connection = sqlite3.connect(":memory:")
    try:
        connection.executescript(schema.SCHEMA_SQL)
        return {table: [(name, declared, not notnull and not pk)
                        for _cid, name, declared, notnull, _default, pk
                        in connection.execute(f"PRAGMA table_info({table})")
                        if schema.column_of_version(table, name, minor)]
                for table in schema.tables_of_version(minor)}
    finally:
        connection.close()


def _expected_columns(minor: int = schema.SCHEMA_MINOR) -> dict[str, list[str]]:
    return {table: [name for name, _t, _n in columns] for table, columns in _schema_columns(minor).items()}


# ---------------------------------------------------------------------------------------------- reader


@dataclass
class PointArrays:
    """All landmark points as arrays, sorted by point id: what localization matches against."""

    point_ids: np.ndarray  # (N,) int64
    landmark_ids: np.ndarray  # (N,) int64
    xyz: np.ndarray  # (N, 3) float64, map frame
    rgb: np.ndarray  # (N, 3) uint8
    descriptors: np.ndarray  # (N, 128) uint8 SIFT
    num_observations: np.ndarray  # (N,) int64


def _check_file(path: Path) -> None:
    """File-level problems, with their own messages, before SQLite sees the file (rule ``file``)."""
    if not path.exists():
        raise MapFileError(f"{path}: no such map file", "file")
    if not path.is_file():
        raise MapFileError(f"{path}: not a regular file", "file")
    size = path.stat().st_size
    try:
        with open(path, "rb") as f:
            header = f.read(100)
    except OSError as error:
        raise MapFileError(f"{path}: cannot read it ({error.strerror or error})", "file") from error
    if size == 0:
        raise MapFormatError(f"{path}: empty file, not a landmark map", "file")
    if header[:16] != SQLITE_HEADER:
        if SQLITE_HEADER.startswith(header):
            raise MapFormatError(f"{path}: truncated ({size} bytes, not even an SQLite header)", "file")
        raise MapFormatError(f"{path}: not a landmark map (not an SQLite file)", "file")
    if len(header) < 100:
        raise MapFormatError(f"{path}: truncated ({size} bytes, the SQLite header alone is 100)", "file")
    page_size = int.from_bytes(header[16:18], "big")
    page_size = 65536 if page_size == 1 else page_size
    if page_size < 512 or page_size & (page_size - 1):
        raise MapFormatError(f"{path}: damaged SQLite header (page size {page_size} is not a power of two "
                             "from 512 to 65536)", "file")
    page_count = int.from_bytes(header[28:32], "big")
    change_counter = int.from_bytes(header[24:28], "big")
    valid_for = int.from_bytes(header[92:96], "big")
    # The header's page count is trustworthy when it was written by the same change as the file (SQLite's rule).
    if page_count and change_counter == valid_for and size < page_count * page_size:
        raise MapFormatError(f"{path}: truncated ({size} bytes, its header says {page_count * page_size})", "file")
    if size % page_size:
        raise MapFormatError(f"{path}: truncated or damaged ({size} bytes is not a whole number of "
                             f"{page_size}-byte pages)", "file")


# ------------------------------------------------------------------------------------------------- PNG check

_PNG_CRITICAL = (b"IHDR", b"PLTE", b"IDAT", b"IEND")
_INFLATE_STEP = 1 << 20  # bytes inflated at a time: the check never holds more than this of the image


def png_problem(png: bytes, width: int, height: int) -> str | None:
    """What is wrong with a patch PNG (rule ``patches``), or None. The header is read first and its size checked
    against ``schema.PATCH_MAX_SIDE`` and the row's ``width`` x ``height`` before a byte is inflated; the image data
    is then inflated in bounded steps and never past the size the header allows, so a decompression bomb costs
    nothing. Pure Python (zlib): the reader needs no image library."""
    size = png_size(png)
    if size is None:
        return "is not a PNG file (no PNG signature and IHDR chunk)"
    if len(png) < 33 or int.from_bytes(png[8:12], "big") != 13:
        return "has a damaged IHDR chunk"
    png_width, png_height = size
    bit_depth, colour_type, compression, filtering, interlace = png[24:29]
    limit = schema.PATCH_MAX_SIDE
    if not (1 <= png_width <= limit and 1 <= png_height <= limit):
        return f"is {png_width}x{png_height} by its header; a patch is 1..{limit} pixels on each side"
    if size != (width, height):
        return f"is {png_width}x{png_height}, the row says {width}x{height}"
    if (bit_depth, colour_type) != (8, 2):
        return f"has bit depth {bit_depth} and colour type {colour_type}; a patch is 8-bit RGB (8, 2)"
    if compression or filtering or interlace:
        return f"has compression {compression}, filter {filtering}, interlace {interlace}; a patch has 0, 0, 0"
    stride = 1 + 3 * png_width
    expected = stride * png_height
    inflater = zlib.decompressobj()
    produced = 0
    position = 8
    seen_iend = False
    while position < len(png):
        if seen_iend:
            return f"has {len(png) - position} bytes after its IEND chunk"
        if position + 12 > len(png):
            return f"is cut short inside a chunk header at byte {position}"
        length = int.from_bytes(png[position:position + 4], "big")
        kind = png[position + 4:position + 8]
        end = position + 12 + length
        if length > 2**31 - 1 or end > len(png):
            return f"is cut short: chunk {kind!r} at byte {position} says {length} bytes"
        data = png[position + 8:position + 8 + length]
        if zlib.crc32(kind + data) != int.from_bytes(png[end - 4:end], "big"):
            return f"has a wrong CRC in chunk {kind!r} at byte {position}"
        if not kind.isalpha():
            return f"has a chunk with an invalid type {kind!r} at byte {position}"
        if kind[0:1].isupper() and kind not in _PNG_CRITICAL:
            return f"has an unknown critical chunk {kind!r}"
        if kind == b"IHDR" and position != 8:
            return "has a second IHDR chunk"
        if kind == b"IDAT":
            pending = data
            while pending:
                try:
                    out = inflater.decompress(pending, _INFLATE_STEP)
                except zlib.error as error:
                    return f"has damaged image data ({error})"
                problem = _row_filters(out, produced, stride, expected)
                if problem:
                    return problem
                produced += len(out)
                pending = inflater.unconsumed_tail
        seen_iend = kind == b"IEND"
        position = end
    if not seen_iend:
        return "has no IEND chunk (cut short)"
    if not inflater.eof or produced != expected:
        return f"has image data of {produced} bytes (incomplete); {png_width}x{png_height} RGB needs {expected}"
    return None


def _row_filters(out: bytes, offset: int, stride: int, expected: int) -> str | None:
    """Check the filter byte of every row that starts in ``out`` (inflated bytes from ``offset``)."""
    if offset + len(out) > expected:
        return f"inflates to more than the {expected} bytes its header allows"
    first = -offset % stride
    for index in range(first, len(out), stride):
        if out[index] > 4:
            return f"has an invalid row filter {out[index]} in row {(offset + index) // stride}"
    return None


def _show(value) -> str:
    """A value for a message: short, one line, ASCII (a damaged text can hold anything)."""
    if value is None:
        return "NULL"
    if isinstance(value, bytes):
        return f"a {len(value)}-byte blob"
    if isinstance(value, float):
        return repr(value)
    text = ascii(value) if isinstance(value, str) else str(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _decode_text(raw: bytes) -> str:
    """SQLite text as str; invalid UTF-8 keeps its bytes as surrogates, which the ``text`` rule refuses (the
    reader never fails on a text value before the validator has named it)."""
    return raw.decode("utf-8", errors="surrogateescape")


def _bad_text(value: str, one_word: bool, non_empty: bool) -> str | None:
    try:
        value.encode("utf-8")
    except UnicodeEncodeError:
        return "is not valid UTF-8"
    if any(ord(ch) < 32 or ord(ch) == 127 for ch in value):
        return "holds a control character"
    if non_empty and not value.strip():
        return "is empty"
    if one_word and any(ch.isspace() for ch in value):
        return "is not one word"
    return None


def _matrix_problem(matrices: np.ndarray, rigid: bool) -> tuple[int, str] | None:
    """(index, problem) of the first (n, 3, 3) rotation that is not orthonormal with determinant +1."""
    tolerance = schema.UNIT_TOLERANCE
    gram = np.einsum("nji,njk->nik", matrices, matrices) - np.eye(3)
    off = np.abs(gram).reshape(len(matrices), -1).max(axis=1) if len(matrices) else np.zeros(0)
    determinant = np.linalg.det(matrices) if len(matrices) else np.zeros(0)
    for index in range(len(matrices)):
        if off[index] > tolerance:
            part = "its rotation block" if rigid else "it"
            return index, f"{part} is not orthonormal (|R^T R - I| = {off[index]:.3g} > {tolerance:g})"
        if determinant[index] < 0:
            return index, f"{'its rotation block' if rigid else 'it'} is a reflection (determinant " \
                          f"{determinant[index]:.3g}, not +1)"
    return None


class MapReader:
    """An open map file, read-only. Opening runs every rule of the format (``open_map``: 0.26 s on a 10 MB map);
    then read what you need.

    Lists come back sorted by their id (views and edges in the order they were written); a landmark's
    ``keyframe_ids`` and ``point_ids`` are derived from its views and points, sorted.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        _check_file(self.path)
        try:
            self._db = sqlite3.connect(self.path.resolve().as_uri() + "?mode=ro", uri=True, isolation_level=None)
        except sqlite3.Error as error:
            raise MapFormatError(f"{self.path}: cannot open as SQLite ({error})", "integrity") from error
        # Text as it is stored: invalid UTF-8 keeps its bytes (as surrogates) until the text rule names it.
        self._db.text_factory = _decode_text
        try:
            # One read transaction: the rows checked are the rows read, even if another process writes meanwhile.
            self._rows("BEGIN")
            self.meta, self.schema_version = self._check_version()
            # A file of an older minor lacks the tables and columns added since; a newer minor's extras are ignored.
            self.minor = min(self.schema_version[1], schema.SCHEMA_MINOR)
            self.tables = schema.tables_of_version(self.minor)
            self.check()
        except BaseException:
            self._db.close()
            raise

    # -- context manager
    def close(self) -> None:
        self._db.close()

    def __enter__(self) -> MapReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _rows(self, sql: str, params: tuple = ()) -> list[tuple]:
        try:
            return self._db.execute(sql, params).fetchall()
        except sqlite3.DatabaseError as error:
            raise MapFormatError(f"{self.path}: damaged or incomplete map file ({error})", "integrity") from error

    def _each_row(self, sql: str, params: tuple = ()) -> Iterator[tuple]:
        """The rows of ``sql`` fetched one at a time (for blobs too large to hold all at once)."""
        try:
            cursor = self._db.execute(sql, params)
            while (row := cursor.fetchone()) is not None:
                yield row
        except sqlite3.DatabaseError as error:
            raise MapFormatError(f"{self.path}: damaged or incomplete map file ({error})", "integrity") from error

    def _check_version(self) -> tuple[dict, tuple[int, int]]:
        user_version = self._rows("PRAGMA user_version")[0][0]
        tables = {name for (name,) in self._rows("SELECT name FROM sqlite_master WHERE type = 'table'")}
        # meta(key, value) and PRAGMA user_version are the two things that no major version may change.
        if "meta" not in tables:
            raise MapFormatError(f"{self.path}: not a landmark map (an SQLite file without a meta table)", "format")
        meta = dict(self._rows("SELECT key, value FROM meta"))
        if meta.get("format") != schema.FORMAT_NAME:
            raise MapFormatError(f"{self.path}: not a landmark map (meta format is {_show(meta.get('format'))}, "
                                 f"expected {schema.FORMAT_NAME!r})", "format")
        text = meta.get("schema_version", "")
        match = re.fullmatch(r"(\d{1,6})\.(\d{1,3})", text) if isinstance(text, str) else None
        if match is None:
            raise MapFormatError(f"{self.path}: meta schema_version {_show(text)} is not MAJOR.MINOR", "version")
        major, minor = int(match.group(1)), int(match.group(2))
        if major != schema.SCHEMA_MAJOR:
            newer = "update landmark-mapper to read it" if major > schema.SCHEMA_MAJOR else "rebuild the map"
            raise MapVersionError(f"{self.path}: map schema version {major}.{minor} is not supported: this reader "
                                  f"reads major version {schema.SCHEMA_MAJOR} ({schema.SCHEMA_MAJOR}.x); {newer}")
        if schema.decode_user_version(user_version) != (major, minor):
            raise MapFormatError(f"{self.path}: meta schema_version {text} disagrees with PRAGMA user_version "
                                 f"{user_version} (expected {schema.encode_user_version(major, minor)})", "version")
        return meta, (major, minor)

    @property
    def units(self) -> str:
        return self.meta.get("units", "")

    @property
    def producer_meta(self) -> dict[str, str]:
        """``LandmarkMap.meta``: the meta keys that are not the format's own."""
        return {k: v for k, v in self.meta.items() if k not in schema.RESERVED_META_KEYS}

    # -- counts
    def count(self, table: str) -> int:
        if table not in schema.TABLES:
            raise ValueError(f"unknown table {table}")
        if table not in self.tables:
            return 0  # a table this file's (older) minor version does not have
        return self._rows(f"SELECT COUNT(*) FROM {table}")[0][0]

    def summary(self) -> MapSummary:
        return MapSummary(
            path=str(self.path), bytes=self.path.stat().st_size, format=self.meta["format"],
            schema_version=self.meta["schema_version"], tool_version=self.meta.get("tool_version", "unknown"),
            units=self.units, n_cameras=self.count("cameras"), n_keyframes=self.count("keyframes"),
            n_landmarks=self.count("landmarks"), n_views=self.count("landmark_views"),
            n_points=self.count("landmark_points"), n_patches=self.count("patches"),
            n_edges=self.count("landmark_edges"),
            landmarks_by_kind=dict(self._rows("SELECT kind, COUNT(*) FROM landmarks GROUP BY kind ORDER BY kind")),
            edges_by_kind=dict(self._rows("SELECT kind, COUNT(*) FROM landmark_edges GROUP BY kind ORDER BY kind")),
            bytes_by_table=self._bytes_by_table(),
            option_sections=sorted(self.build_options()) if "build_options" in self.tables else [],
            walks=self._keyframes_by_walk(), changes=self._changes_by_status())

    def _changes_by_status(self) -> dict[str, int]:
        """status -> landmarks (every status listed) from landmark_changes; {} before 1.5 or without rows."""
        if "landmark_changes" not in self.tables or not self.count("landmark_changes"):
            return {}
        counts = dict(self._rows("SELECT status, COUNT(*) FROM landmark_changes GROUP BY status"))
        return {status: int(counts.get(status, 0)) for status in schema.CHANGE_STATUSES}

    def _keyframes_by_walk(self) -> dict[str, int]:
        walks = self.walks()
        if "walks" not in self.tables:
            return {walks[0].label: self.count("keyframes")}
        counts = dict(self._rows("SELECT walk_id, COUNT(*) FROM keyframes GROUP BY walk_id"))
        return {w.label: int(counts.get(w.walk_id, 0)) for w in walks}

    def _bytes_by_table(self) -> dict[str, int] | None:
        try:
            rows = self._db.execute(
                "SELECT m.tbl_name, SUM(d.pgsize) FROM dbstat d JOIN sqlite_master m ON d.name = m.name "
                "GROUP BY m.tbl_name").fetchall()
        except sqlite3.DatabaseError:
            return None  # this SQLite was built without the dbstat table
        sizes = dict(rows)
        return {table: int(sizes[table]) for table in schema.TABLES if table in sizes}

    # -- content
    def cameras(self) -> list[MapCamera]:
        layout = schema.blob_layout("cameras", "params")
        return [MapCamera(camera_id=cid, model=model, width=width, height=height,
                          params=_decode(params, layout, f"camera {cid}",
                                         schema.COLMAP_MODEL_NUM_PARAMS.get(model)))
                for cid, model, width, height, params in self._rows(
                    "SELECT camera_id, model, width, height, params FROM cameras ORDER BY camera_id")]

    def keyframes(self) -> list[Keyframe]:
        layout = schema.blob_layout("keyframes", "world_from_cam")
        # before 1.4 every keyframe is the one implicit walk's (SINGLE_WALK_ID, the reader's own constant)
        walk = "walk_id" if schema.column_of_version("keyframes", "walk_id", self.minor) else str(SINGLE_WALK_ID)
        return [Keyframe(keyframe_id=kid, name=name, index=index, camera_id=camera_id,
                         world_from_cam=_decode(pose, layout, f"keyframe {name}"), timestamp=timestamp,
                         walk_id=walk_id)
                for kid, name, index, camera_id, timestamp, pose, walk_id in self._rows(
                    f"SELECT keyframe_id, name, frame_index, camera_id, timestamp, world_from_cam, {walk} "
                    "FROM keyframes ORDER BY keyframe_id")]

    def walks(self) -> list[MapWalk]:
        """The walks the map was built from, by walk_id; a file before schema 1.4 is one implicit walk
        (``landmarks.types.implicit_walk``: walk_id 1, labelled from ``meta.source``)."""
        if "walks" not in self.tables:
            return [implicit_walk(self.meta.get("source"), self.count("keyframes"))]
        return [MapWalk(walk_id=walk_id, label=label, source=source, frames=frames, component=component)
                for walk_id, label, source, frames, component in self._rows(
                    "SELECT walk_id, label, source, frames, component FROM walks ORDER BY walk_id")]

    def landmark_walks(self) -> dict[int, dict[int, int]]:
        """landmark id -> {walk id: its views in that walk}: the ``landmark_walks`` table (checked against the views
        by the rule ``walks``), or derived from the views in a file before 1.4 (all in the implicit walk)."""
        if "landmark_walks" in self.tables:
            rows = self._rows("SELECT landmark_id, walk_id, num_views FROM landmark_walks "
                              "ORDER BY landmark_id, walk_id")
        else:
            rows = self._rows(f"SELECT landmark_id, {SINGLE_WALK_ID}, COUNT(*) FROM landmark_views "
                              "GROUP BY landmark_id ORDER BY landmark_id")
        out: dict[int, dict[int, int]] = {}
        for landmark_id, walk_id, num_views in rows:
            out.setdefault(landmark_id, {})[walk_id] = num_views
        return out

    def landmarks(self) -> list[Landmark]:
        axes_layout = schema.blob_layout("landmarks", "axes")
        hist_layout = schema.blob_layout("landmarks", "hsv_histogram")
        keyframes_of: dict[int, list[int]] = defaultdict(list)
        for landmark_id, keyframe_id in self._rows(
                "SELECT DISTINCT landmark_id, keyframe_id FROM landmark_views ORDER BY landmark_id, keyframe_id"):
            keyframes_of[landmark_id].append(keyframe_id)
        points_of: dict[int, list[int]] = defaultdict(list)
        for landmark_id, point_id in self._rows(
                "SELECT landmark_id, point_id FROM landmark_points ORDER BY point_id"):
            points_of[landmark_id].append(point_id)
        result = []
        for (lid, kind, cx, cy, cz, axes, ex, ey, ez, nx, ny, nz, colour, hist, size, num_views) in self._rows(
                "SELECT landmark_id, kind, center_x, center_y, center_z, axes, extent_x, extent_y, extent_z, "
                "normal_x, normal_y, normal_z, colour_name, hsv_histogram, size, num_views FROM landmarks "
                "ORDER BY landmark_id"):
            what = f"landmark {lid}"
            result.append(Landmark(
                landmark_id=lid, kind=kind, center=np.array([cx, cy, cz], dtype=np.float64),
                axes=_decode(axes, axes_layout, what), extent=np.array([ex, ey, ez], dtype=np.float64),
                normal=None if nx is None else np.array([nx, ny, nz], dtype=np.float64), colour_name=colour,
                hsv_histogram=_decode(hist, hist_layout, what).reshape(-1), size=float(size),
                num_views=num_views, keyframe_ids=keyframes_of[lid], point_ids=points_of[lid]))
        return result

    def points(self, landmark_id: int | None = None) -> list[LandmarkPoint]:
        layout = schema.blob_layout("landmark_points", "descriptor")
        where, params = ("WHERE landmark_id = ?", (landmark_id,)) if landmark_id is not None else ("", ())
        extras = self._extra_descriptors(landmark_id)
        return [LandmarkPoint(point_id=pid, landmark_id=lid, xyz=np.array([x, y, z], dtype=np.float64),
                              rgb=np.array([r, g, b], dtype=np.uint8),
                              descriptor=_decode(descriptor, layout, f"point {pid}"), num_observations=nobs,
                              extra_descriptors=extras.get(pid, np.zeros((0, 128), np.uint8)))
                for pid, lid, x, y, z, r, g, b, descriptor, nobs in self._rows(
                    "SELECT point_id, landmark_id, x, y, z, red, green, blue, descriptor, num_observations "
                    f"FROM landmark_points {where} ORDER BY point_id", params)]

    def _extra_descriptors(self, landmark_id: int | None = None) -> dict[int, np.ndarray]:
        """point id -> (k, 128) uint8 of its extra descriptors (schema 1.1+; none in a 1.0 file)."""
        if "point_descriptors" not in self.tables:
            return {}
        layout = schema.blob_layout("point_descriptors", "descriptor")
        where, params = ("JOIN landmark_points p USING (point_id) WHERE p.landmark_id = ?", (landmark_id,)) \
            if landmark_id is not None else ("", ())
        grouped: dict[int, list[np.ndarray]] = defaultdict(list)
        for pid, blob in self._rows(f"SELECT point_id, d.descriptor FROM point_descriptors d {where} "
                                    "ORDER BY d.descriptor_id", params):
            grouped[pid].append(_decode(blob, layout, f"point {pid} extra descriptor"))
        return {pid: np.stack(rows) for pid, rows in grouped.items()}

    def point_arrays(self) -> PointArrays:
        rows = self._rows("SELECT point_id, landmark_id, x, y, z, red, green, blue, num_observations, descriptor "
                          "FROM landmark_points ORDER BY point_id")
        layout = schema.blob_layout("landmark_points", "descriptor")
        for row in rows:
            if not isinstance(row[9], bytes) or len(row[9]) != layout.nbytes:
                _decode(row[9], layout, f"point {row[0]}")  # raises, naming the sizes

        def column(index: int, dtype) -> np.ndarray:
            return np.array([row[index] for row in rows], dtype=dtype)

        return PointArrays(point_ids=column(0, np.int64), landmark_ids=column(1, np.int64),
                           xyz=np.array([row[2:5] for row in rows], dtype=np.float64).reshape(-1, 3),
                           rgb=np.array([row[5:8] for row in rows], dtype=np.uint8).reshape(-1, 3),
                           descriptors=np.frombuffer(b"".join(row[9] for row in rows), dtype=np.uint8)
                           .reshape(-1, 128).copy(),
                           num_observations=column(8, np.int64))

    def views(self) -> list[LandmarkView]:
        return [LandmarkView(landmark_id=lid, keyframe_id=kid, box=(x0, y0, x1, y1), num_points=num_points,
                             bearing_cam=np.array([bx, by, bz], dtype=np.float64), distance=distance)
                for lid, kid, x0, y0, x1, y1, num_points, bx, by, bz, distance in self._rows(
                    "SELECT landmark_id, keyframe_id, box_x0, box_y0, box_x1, box_y1, num_points, "
                    "bearing_x, bearing_y, bearing_z, distance FROM landmark_views ORDER BY view_id")]

    def patches(self, landmark_id: int | None = None) -> list[Patch]:
        layout = schema.blob_layout("patches", "hsv_histogram")
        where, params = ("WHERE landmark_id = ?", (landmark_id,)) if landmark_id is not None else ("", ())
        return [Patch(patch_id=pid, landmark_id=lid, keyframe_id=kid, box=(x0, y0, x1, y1), png=bytes(png),
                      hsv_histogram=_decode(hist, layout, f"patch {pid}").reshape(-1), num_merged=num_merged)
                for pid, lid, kid, x0, y0, x1, y1, png, hist, num_merged in self._rows(
                    "SELECT patch_id, landmark_id, keyframe_id, box_x0, box_y0, box_x1, box_y1, png, "
                    f"hsv_histogram, num_merged FROM patches {where} ORDER BY patch_id", params)]

    def edges(self) -> list[Edge]:
        return [Edge(kind=kind, landmark_a=a, landmark_b=b, weight=weight,
                     offset=np.array([ox, oy, oz], dtype=np.float64), distance=distance)
                for kind, a, b, weight, ox, oy, oz, distance in self._rows(
                    "SELECT kind, landmark_a, landmark_b, weight, offset_x, offset_y, offset_z, distance "
                    "FROM landmark_edges ORDER BY edge_id")]

    def build_options(self) -> dict[str, dict[str, bool | int | float | str]]:
        """section -> {option name: value}: the options the map was built with (schema 1.3+; {} in an older file,
        or when the producer recorded none). The values were checked by the rule ``options``."""
        if "build_options" not in self.tables:
            return {}
        recorded: dict[str, dict] = {}
        for section, name, value in self._rows("SELECT section, name, value FROM build_options ORDER BY option_id"):
            recorded.setdefault(section, {})[name] = _option_value(value)[0]
        return recorded

    def evidence(self) -> list[LandmarkEvidence]:
        """Per landmark and walk, the frames that looked and that found it (schema 1.5+; [] in an older file),
        by (landmark id, walk id)."""
        if "landmark_evidence" not in self.tables:
            return []
        return [LandmarkEvidence(landmark_id=lid, walk_id=wid, expected=expected, found=found)
                for lid, wid, expected, found in self._rows(
                    "SELECT landmark_id, walk_id, expected, found FROM landmark_evidence ORDER BY landmark_id, walk_id")]

    def changes(self, landmarks: list[Landmark] | None = None, evidence: list[LandmarkEvidence] | None = None,
                walks: list[MapWalk] | None = None) -> list[LandmarkChange]:
        """Each landmark's stored status (schema 1.5+; [] in an older file), by landmark id, with its counts and
        walks from the evidence (``landmarks.changes.change_of_evidence``): the judged walks are those from
        ``since_walk_id`` on. ``landmarks``, ``evidence``, ``walks``: what was already read (None: read here)."""
        if "landmark_changes" not in self.tables:
            return []
        rows = self._rows("SELECT landmark_id, since_walk_id, status, partner_id, displacement_x, displacement_y, "
                          "displacement_z FROM landmark_changes ORDER BY landmark_id")
        if not rows:
            return []
        landmark_of = {lm.landmark_id: lm for lm in (self.landmarks() if landmarks is None else landmarks)}
        walk_list = self.walks() if walks is None else walks
        shell = LandmarkMap(units=self.units, cameras=[], keyframes=[], landmarks=[], points=[], views=[],
                            patches=[], edges=[], meta=self.producer_meta, walks=walk_list)
        rows_of: dict[int, list[LandmarkEvidence]] = defaultdict(list)
        for row in self.evidence() if evidence is None else evidence:
            rows_of[row.landmark_id].append(row)
        out = []
        for lid, since, status, partner, dx, dy, dz in rows:
            later = {w.walk_id for w in walk_list if w.walk_id >= since}
            displacement = None if dx is None else np.array([dx, dy, dz], dtype=np.float64)
            out.append(change_of_evidence(shell, landmark_of[lid], status, rows_of.get(lid, []), later, partner,
                                          displacement))
        return out

    def read(self) -> LandmarkMap:
        landmarks, walks, evidence = self.landmarks(), self.walks(), self.evidence()
        return LandmarkMap(units=self.units, cameras=self.cameras(), keyframes=self.keyframes(),
                           landmarks=landmarks, points=self.points(), views=self.views(),
                           patches=self.patches(), edges=self.edges(), meta=self.producer_meta,
                           build_options=self.build_options(), walks=walks, evidence=evidence,
                           changes=self.changes(landmarks, evidence, walks))

    # -- validation
    def check(self) -> None:
        """Raise MapFormatError naming the first rule of ``schema.RULES`` that the file breaks (``file``,
        ``format`` and ``version`` were checked on opening). One scan per table evaluates every per-row
        condition; blobs, text and PNGs are checked in Python, each at its rule's place in the order."""
        # integrity_check, not quick_check: it also compares every index with its table, and the reader's queries
        # by landmark go through indexes (15 ms more on a 10 MB map)
        integrity = self._rows("PRAGMA integrity_check")
        if integrity != [("ok",)]:
            report = str(integrity[0][0])
            report = report if len(report) <= 200 else report[:197] + "..."
            raise MapFormatError(f"{self.path}: damaged SQLite file ({report})", "integrity")
        self._check_tables()
        self._check_meta()
        checks = _scalar_checks(self.minor)
        first_bad = self._scan()
        # The rules whose checks go beyond one SQL condition per row run in Python, at their place in the order.
        in_python = {"text": self._rule_text, "finite": self._rule_finite, "magnitudes": self._rule_magnitudes,
                     "camera": self._rule_camera, "poses": self._rule_poses, "axes": self._rule_axes,
                     "histograms": self._rule_histograms, "patches": self._rule_patches, "unique": self._rule_unique,
                     "references": self._rule_references, "ground": self._rule_ground, "walks": self._rule_walks,
                     "options": self._rule_options, "changes": self._rule_changes}
        for rule in schema.RULE_NAMES[schema.RULE_NAMES.index("types"):]:
            for index, check in enumerate(checks):
                if check.rule == rule and first_bad.get(index) is not None:
                    self._refuse_row(check, first_bad[index])
            if rule in in_python:
                in_python[rule]()

    def _fail(self, message: str, rule: str) -> None:
        raise MapFormatError(f"{self.path}: {message}", rule)

    def _check_tables(self) -> None:
        present = {name for (name,) in self._rows("SELECT name FROM sqlite_master WHERE type = 'table'")}
        for table, columns in _expected_columns(self.minor).items():
            if table not in present:
                self._fail(f"table {table} is missing", "tables")
            info = {row[1]: row for row in self._rows(f"PRAGMA table_info({table})")}
            missing = [c for c in columns if c not in info]
            if missing:
                self._fail(f"table {table} has no column {missing[0]}", "tables")
            key = schema.PRIMARY_KEYS[table]
            keys = [name for name, row in info.items() if row[5]]
            if keys != [key] or (table != "meta" and info[key][2].upper() != "INTEGER"):
                self._fail(f"table {table}: {key} is not its {'' if table == 'meta' else 'INTEGER '}PRIMARY KEY "
                           f"(primary key: {', '.join(keys) or 'none'})", "tables")

    def _check_meta(self) -> None:
        for key_type, value_type, key, value in self._rows("SELECT typeof(key), typeof(value), key, value FROM meta"):
            if key_type != "text" or value_type != "text":
                self._fail(f"meta key {_show(key)} ({key_type}) = {_show(value)} ({value_type}): meta keys and "
                           "values are text", "meta")
        for key in schema.REQUIRED_META_KEYS:
            if key not in self.meta:
                self._fail(f"meta has no {key!r}", "meta")
        if self.units not in schema.UNITS:
            self._fail(f"meta units {_show(self.units)} is not one of {schema.UNITS}", "meta")
        for key, value in schema.CONVENTIONS.items():
            if self.meta[key] != value:
                self._fail(f"meta {key} is {_show(self.meta[key])}; format {schema.SCHEMA_MAJOR}.x fixes it to "
                           f"{value!r}", "meta")

    def _scan(self) -> dict[int, int | None]:
        """check index -> the first row id (primary key) that breaks it, one query per table."""
        checks = _scalar_checks(self.minor)
        first_bad: dict[int, int | None] = {}
        for table in self.tables:
            indices = [i for i, c in enumerate(checks) if c.table == table]
            if not indices:
                continue
            key = schema.PRIMARY_KEYS[table]
            columns = ", ".join(f"MIN(CASE WHEN {checks[i].bad} THEN {key} END)" for i in indices)
            row = self._rows(f"SELECT {columns} FROM {table}")[0]
            first_bad.update(zip(indices, row))
        return first_bad

    def _refuse_row(self, check: _Scalar, row_id: int) -> None:
        key = schema.PRIMARY_KEYS[check.table]
        values = self._rows(f"SELECT {', '.join(check.show)} FROM {check.table} WHERE {key} = ?", (row_id,))[0]
        self._fail(f"{check.table} row {key}={row_id}: {check.message(*values)}", check.rule)

    # Rules checked in Python (check() calls them at their place in the order).
    def _rule_text(self) -> None:
        one_word, non_empty = set(schema.ONE_WORD_TEXT), set(schema.NON_EMPTY_TEXT)
        for raw_key, raw_value in self._rows("SELECT CAST(key AS BLOB), CAST(value AS BLOB) FROM meta"):
            for what, raw in (("key", raw_key), ("value", raw_value)):
                text = _decode_text(raw or b"")
                if _bad_text(text, False, False) == "is not valid UTF-8":
                    self._fail(f"meta {what} {_show(text)} is not valid UTF-8", "text")
        for table, columns in _schema_columns(self.minor).items():
            if table == "meta":
                continue
            key = schema.PRIMARY_KEYS[table]
            for column, nullable in ((c, n) for c, declared, n in columns if declared == "TEXT"):
                for row_id, raw in self._rows(f"SELECT {key}, CAST({column} AS BLOB) FROM {table}"):
                    if raw is None and nullable:  # a NULL where the types rule allows one (walks.source)
                        continue
                    text = _decode_text(raw or b"")
                    problem = _bad_text(text, (table, column) in one_word, (table, column) in non_empty)
                    if problem:
                        self._fail(f"{table} row {key}={row_id}: {column} = {_show(text)} {problem}", "text")

    def _float_blobs(self, table: str, column: str) -> tuple[list[int], np.ndarray]:
        """(row ids, (n, k) values) of a fixed-size float blob column (sizes were checked by the blobs rule)."""
        layout = schema.blob_layout(table, column)
        key = schema.PRIMARY_KEYS[table]
        rows = self._rows(f"SELECT {key}, {column} FROM {table} ORDER BY {key}")
        width = math.prod(layout.shape)
        values = np.frombuffer(b"".join(blob for _, blob in rows), dtype=layout.dtype).reshape(len(rows), width)
        return [row_id for row_id, _ in rows], values.astype(np.float64)

    def _camera_params(self) -> list[tuple[int, str, np.ndarray]]:
        return [(camera_id, model, np.frombuffer(params, "<f8").astype(np.float64))
                for camera_id, model, params in self._rows(
                    "SELECT camera_id, model, params FROM cameras ORDER BY camera_id")
                if model in schema.COLMAP_MODEL_NUM_PARAMS]

    def _float_columns(self) -> list[tuple[str, str, list[int], np.ndarray]]:
        """(table, column, row ids, values) of every fixed-size float blob column."""
        out = []
        for table, column in (("keyframes", "world_from_cam"), ("landmarks", "axes"), ("landmarks", "hsv_histogram"),
                              ("patches", "hsv_histogram")):
            ids, values = self._float_blobs(table, column)
            out.append((table, column, ids, values))
        return out

    def _rule_finite(self) -> None:
        for camera_id, _model, params in self._camera_params():
            if not np.all(np.isfinite(params)):
                self._fail(f"cameras row camera_id={camera_id}: params {params.tolist()} has non-finite values",
                           "finite")
        for table, column, ids, values in self._float_columns():
            bad = np.flatnonzero(~np.all(np.isfinite(values), axis=1))
            if len(bad):
                key = schema.PRIMARY_KEYS[table]
                element = int(np.flatnonzero(~np.isfinite(values[bad[0]]))[0])
                self._fail(f"{table} row {key}={ids[bad[0]]}: {column} has non-finite values (element {element} is "
                           f"{values[bad[0], element]!r})", "finite")

    def _rule_magnitudes(self) -> None:
        limit = schema.MAGNITUDE_MAX
        for camera_id, _model, params in self._camera_params():
            if np.any(np.abs(params) > limit):
                self._fail(f"cameras row camera_id={camera_id}: params {params.tolist()} has a value beyond "
                           f"+-{limit:g}", "magnitudes")
        for table, column in (("keyframes", "world_from_cam"), ("landmarks", "axes")):
            ids, values = self._float_blobs(table, column)
            bad = np.flatnonzero(np.any(np.abs(values) > limit, axis=1))
            if len(bad):
                key = schema.PRIMARY_KEYS[table]
                self._fail(f"{table} row {key}={ids[bad[0]]}: {column} has a value beyond +-{limit:g} "
                           f"({np.abs(values[bad[0]]).max():.3g})", "magnitudes")

    def _rule_camera(self) -> None:
        for camera_id, model, params in self._camera_params():
            for index in schema.COLMAP_FOCAL_PARAMS[model]:
                if not params[index] > 0:
                    name = ("f",) if len(schema.COLMAP_FOCAL_PARAMS[model]) == 1 else ("fx", "fy")
                    self._fail(f"cameras row camera_id={camera_id}: {model} focal length "
                               f"{name[schema.COLMAP_FOCAL_PARAMS[model].index(index)]} = {params[index]!r} is not "
                               "> 0", "camera")

    def _rule_poses(self) -> None:
        ids, values = self._float_blobs("keyframes", "world_from_cam")
        poses = values.reshape(-1, 4, 4)
        bottom = np.abs(poses[:, 3, :] - [0.0, 0.0, 0.0, 1.0]).max(axis=1) if len(poses) else np.zeros(0)
        bad = np.flatnonzero(bottom > schema.UNIT_TOLERANCE)
        if len(bad):
            self._fail(f"keyframes row keyframe_id={ids[bad[0]]}: world_from_cam's bottom row is "
                       f"{poses[bad[0], 3].tolist()}, not [0, 0, 0, 1]", "poses")
        problem = _matrix_problem(poses[:, :3, :3], rigid=True)
        if problem:
            self._fail(f"keyframes row keyframe_id={ids[problem[0]]}: world_from_cam is not rigid: {problem[1]}",
                       "poses")

    def _rule_axes(self) -> None:
        ids, values = self._float_blobs("landmarks", "axes")
        problem = _matrix_problem(values.reshape(-1, 3, 3), rigid=False)
        if problem:
            self._fail(f"landmarks row landmark_id={ids[problem[0]]}: axes {problem[1]}", "axes")

    def _rule_histograms(self) -> None:
        tolerance = schema.HISTOGRAM_SUM_TOLERANCE
        for table in ("landmarks", "patches"):
            ids, values = self._float_blobs(table, "hsv_histogram")
            key = schema.PRIMARY_KEYS[table]
            outside = np.flatnonzero(np.any((values < 0) | (values > 1), axis=1))
            sums = values.sum(axis=1)
            off = np.flatnonzero(np.abs(sums - 1) > tolerance)
            if len(outside) and (not len(off) or outside[0] <= off[0]):
                row = values[outside[0]]
                self._fail(f"{table} row {key}={ids[outside[0]]}: hsv_histogram has a bin outside 0..1 "
                           f"({row[(row < 0) | (row > 1)][0]!r})", "histograms")
            if len(off):
                self._fail(f"{table} row {key}={ids[off[0]]}: hsv_histogram sums to {sums[off[0]]:.6g}, not 1 "
                           f"(+-{tolerance:g})", "histograms")

    def _rule_patches(self) -> None:
        # Sizes first, from the rows and the headers alone (no blob is read whole before its header passed).
        for patch_id, length, head, width, height in self._rows(
                "SELECT patch_id, length(png), substr(png, 1, 33), width, height FROM patches ORDER BY patch_id"):
            if length > schema.PATCH_MAX_BYTES:
                self._fail(f"patches row patch_id={patch_id}: png is {length} bytes; a patch PNG is at most "
                           f"{schema.PATCH_MAX_BYTES}", "patches")
            size = png_size(bytes(head or b""))  # SQLite's substr of an empty blob is NULL
            if size is None:
                self._fail(f"patches row patch_id={patch_id}: png is not a PNG file", "patches")
            limit = schema.PATCH_MAX_SIDE
            if not (1 <= size[0] <= limit and 1 <= size[1] <= limit):
                self._fail(f"patches row patch_id={patch_id}: png is {size[0]}x{size[1]} by its header; a patch is "
                           f"1..{limit} pixels on each side", "patches")
            if size != (width, height):
                self._fail(f"patches row patch_id={patch_id}: the PNG is {size[0]}x{size[1]}, the row says "
                           f"{width}x{height}", "patches")
        # One query whose rows are fetched one at a time: one PNG in memory, not a query per patch.
        for patch_id, png, width, height in self._each_row(
                "SELECT patch_id, png, width, height FROM patches ORDER BY patch_id"):
            problem = png_problem(png, width, height)
            if problem:
                self._fail(f"patches row patch_id={patch_id}: png {problem}", "patches")

    def _rule_unique(self) -> None:
        for table, columns in schema.UNIQUE:
            if table not in self.tables:
                continue
            key = schema.PRIMARY_KEYS[table]
            listed = ", ".join(columns)
            bad = self._rows(f"SELECT {listed}, MIN({key}), MAX({key}) FROM {table} GROUP BY {listed} "
                             f"HAVING COUNT(*) > 1 ORDER BY MIN({key}) LIMIT 1")
            if bad:
                *values, first, second = bad[0]
                shown = ", ".join(_show(v) for v in values)
                self._fail(f"{table} rows {key}={first} and {key}={second} have the same {listed} ({shown})", "unique")

    def _rule_references(self) -> None:
        for ref in schema.REFERENCES:
            if not schema.column_of_version(ref.table, ref.column, self.minor):
                continue
            key = schema.PRIMARY_KEYS[ref.table]
            # a NULL refers to nothing (landmark_changes.partner_id; the types rule allows NULL nowhere else)
            bad = self._rows(f"SELECT c.{key}, c.{ref.column} FROM {ref.table} c LEFT JOIN {ref.parent} p "
                             f"ON c.{ref.column} = p.{ref.parent_column} WHERE p.{ref.parent_column} IS NULL "
                             f"AND c.{ref.column} IS NOT NULL ORDER BY c.{key} LIMIT 1")
            if bad:
                self._fail(f"{ref.table} row {key}={bad[0][0]}: {ref.column} {bad[0][1]} refers to no row of "
                           f"{ref.parent}", "references")
        bad = self._rows("SELECT edge_id, landmark_a FROM landmark_edges WHERE landmark_a = landmark_b "
                         "ORDER BY edge_id LIMIT 1")
        if bad:
            self._fail(f"landmark_edges row edge_id={bad[0][0]} joins landmark {bad[0][1]} to itself", "references")

    def _rule_ground(self) -> None:
        grounds = [lid for (lid,) in self._rows("SELECT landmark_id FROM landmarks WHERE kind = ? "
                                                "ORDER BY landmark_id", (schema.GROUND_KIND,))]
        if len(grounds) > 1:
            self._fail(f"landmarks rows landmark_id={grounds[0]} and landmark_id={grounds[1]} are both of kind "
                       f"ground; a map has at most one ground landmark", "ground")
        if not grounds:
            return
        for table, column in (("landmark_views", "landmark_id"), ("patches", "landmark_id"),
                              ("landmark_edges", "landmark_a"), ("landmark_edges", "landmark_b")):
            key = schema.PRIMARY_KEYS[table]
            bad = self._rows(f"SELECT {key} FROM {table} WHERE {column} = ? ORDER BY {key} LIMIT 1", (grounds[0],))
            if bad:
                self._fail(f"{table} row {key}={bad[0][0]}: {column} {grounds[0]} is the ground landmark, which "
                           "has no views, patches or edges", "ground")

    def _rule_walks(self) -> None:
        if "walks" not in self.tables:
            return  # a file before 1.4: one implicit walk, nothing to check
        separator = schema.WALK_NAME_SEPARATOR
        bad = self._rows("SELECT walk_id, label FROM walks WHERE instr(label, ?) > 0 ORDER BY walk_id LIMIT 1",
                         (separator,))
        if bad:
            self._fail(f"walks row walk_id={bad[0][0]}: label {_show(bad[0][1])} holds {separator!r} (keyframes of a "
                       "map of several walks are named LABEL/IMAGE)", "walks")
        walks = self.count("walks")
        if walks > 1:
            bad = self._rows("SELECT k.keyframe_id, k.name, w.label FROM keyframes k JOIN walks w USING (walk_id) "
                             "WHERE substr(k.name, 1, length(w.label) + 1) != w.label || ? "
                             "OR length(k.name) <= length(w.label) + 1 ORDER BY k.keyframe_id LIMIT 1", (separator,))
            if bad:
                self._fail(f"keyframes row keyframe_id={bad[0][0]}: name {_show(bad[0][1])} does not start with its "
                           f"walk's label {_show(bad[0][2] + separator)}; a map of {walks} walks names every keyframe "
                           "LABEL/IMAGE", "walks")
        derived = {(lid, wid): n for lid, wid, n in self._rows(
            "SELECT v.landmark_id, k.walk_id, COUNT(*) FROM landmark_views v JOIN keyframes k USING (keyframe_id) "
            "GROUP BY v.landmark_id, k.walk_id")}
        recorded = {(lid, wid): (row_id, n) for row_id, lid, wid, n in self._rows(
            "SELECT landmark_walk_id, landmark_id, walk_id, num_views FROM landmark_walks")}
        for lid, wid in sorted(set(derived) | set(recorded)):
            if (lid, wid) not in recorded:
                self._fail(f"landmark_walks has no row for landmark {lid} in walk {wid}, which has {derived[lid, wid]} "
                           "of its views", "walks")
            row_id, n = recorded[lid, wid]
            if derived.get((lid, wid), 0) != n:
                self._fail(f"landmark_walks row landmark_walk_id={row_id}: num_views = {_show(n)}, but landmark {lid} "
                           f"has {derived.get((lid, wid), 0)} views in walk {wid}'s keyframes", "walks")

    def _rule_changes(self) -> None:
        if "landmark_changes" not in self.tables:
            return  # a file before 1.5: no evidence, no statuses
        for table, key in (("landmark_evidence", "landmark_evidence_id"), ("landmark_changes", "landmark_change_id")):
            bad = self._rows(f"SELECT t.{key}, t.landmark_id FROM {table} t JOIN landmarks l USING (landmark_id) "
                             f"WHERE l.kind = ? ORDER BY t.{key} LIMIT 1", (schema.GROUND_KIND,))
            if bad:
                self._fail(f"{table} row {key}={bad[0][0]}: landmark {bad[0][1]} is the ground, which has no "
                           "evidence and no status", "changes")
        bad = self._rows("SELECT landmark_evidence_id, expected, found FROM landmark_evidence WHERE found > expected "
                         "ORDER BY landmark_evidence_id LIMIT 1")
        if bad:
            self._fail(f"landmark_evidence row landmark_evidence_id={bad[0][0]}: found = {_show(bad[0][2])} > "
                       f"expected = {_show(bad[0][1])} (a frame that found the landmark also looked at it)", "changes")
        since = self._rows("SELECT DISTINCT since_walk_id FROM landmark_changes ORDER BY since_walk_id LIMIT 2")
        if len(since) > 1:
            first = self._rows("SELECT landmark_change_id FROM landmark_changes WHERE since_walk_id = ? ORDER BY "
                               "landmark_change_id LIMIT 1", (since[1][0],))[0][0]
            self._fail(f"landmark_changes row landmark_change_id={first}: since_walk_id = {since[1][0]}, but other "
                       f"rows judge the walks from {since[0][0]} on (a map stores one judgement)", "changes")
        statuses = ", ".join(f"'{s}'" for s in schema.CHANGE_STATUSES)
        bad = self._rows(f"SELECT landmark_change_id, status FROM landmark_changes WHERE status NOT IN ({statuses}) "
                         "ORDER BY landmark_change_id LIMIT 1")
        if bad:
            self._fail(f"landmark_changes row landmark_change_id={bad[0][0]}: status {_show(bad[0][1])} is not one "
                       f"of {', '.join(schema.CHANGE_STATUSES)}", "changes")
        earliest, walk_count = self._rows("SELECT MIN(walk_id), COUNT(*) FROM walks")[0] if "walks" in self.tables \
            else (None, 0)
        if since and walk_count >= 2 and since[0][0] <= earliest:
            # Every walk of a site judged: nothing was compared, so nothing can have changed (a 'gone' here would make
            # localization leave the landmark out on no evidence; localize also ignores such a judgement, and a map
            # of one walk, where lmap writes only unknown).
            bad = self._rows("SELECT landmark_change_id, status FROM landmark_changes WHERE status != ? "
                             "ORDER BY landmark_change_id LIMIT 1", (schema.UNKNOWN_STATUS,))
            if bad:
                self._fail(f"landmark_changes row landmark_change_id={bad[0][0]}: status {_show(bad[0][1])}, but "
                           f"the walks judged (from walk {since[0][0]} on) are every walk of the map: with no earlier "
                           f"walk to compare, every status is {schema.UNKNOWN_STATUS}", "changes")
        moved = schema.MOVED_STATUS
        bad = self._rows("SELECT landmark_change_id, status FROM landmark_changes WHERE (status = ?) != "
                         "(partner_id IS NOT NULL) OR (status = ?) != (displacement_x IS NOT NULL) OR "
                         "(displacement_x IS NULL) != (displacement_y IS NULL) OR "
                         "(displacement_y IS NULL) != (displacement_z IS NULL) ORDER BY landmark_change_id LIMIT 1",
                         (moved, moved))
        if bad:
            self._fail(f"landmark_changes row landmark_change_id={bad[0][0]}: status {_show(bad[0][1])}, but a moved "
                       "landmark has a partner_id and all three displacement_* and any other none", "changes")
        for row_id, lid, partner, partner_status, partner_partner, dx, dy, dz, cx, cy, cz, px, py, pz in self._rows(
                "SELECT c.landmark_change_id, c.landmark_id, c.partner_id, p.status, p.partner_id, c.displacement_x, "
                "c.displacement_y, c.displacement_z, l.center_x, l.center_y, l.center_z, m.center_x, m.center_y, "
                "m.center_z FROM landmark_changes c JOIN landmarks l ON l.landmark_id = c.landmark_id "
                "JOIN landmarks m ON m.landmark_id = c.partner_id LEFT JOIN landmark_changes p "
                "ON p.landmark_id = c.partner_id WHERE c.status = ? ORDER BY c.landmark_change_id", (moved,)):
            if partner == lid or partner_status != moved or partner_partner != lid:
                self._fail(f"landmark_changes row landmark_change_id={row_id}: landmark {lid} is moved with partner "
                           f"{partner}, which is not a moved landmark paired with it", "changes")
            problem = displacement_problem((cx, cy, cz), (px, py, pz), (dx, dy, dz))
            if problem:
                self._fail(f"landmark_changes row landmark_change_id={row_id}: landmark {lid}: {problem}", "changes")

    def _rule_options(self) -> None:
        if "build_options" not in self.tables:
            return
        for option_id, section, name, value in self._rows(
                "SELECT option_id, section, name, value FROM build_options ORDER BY option_id"):
            parsed, problem = _option_value(value)
            spec = schema.BUILD_OPTION_SPECS.get((section, name))
            if problem is None and spec is not None:
                problem = spec.problem(parsed)
                problem = None if problem is None else f"{_show(value)} {problem} (allowed: {spec.kind} " \
                                                       f"{spec.range_text()})"
            if problem is not None:
                self._fail(f"build_options row option_id={option_id}: {section}.{name} = {problem}", "options")


def _option_value(text: str) -> tuple[bool | int | float | str | None, str | None]:
    """(the value, None) of a build option's JSON text, or (None, what is wrong with it)."""
    if len(text) > schema.BUILD_OPTION_VALUE_MAX_CHARS:
        return None, f"a text of {len(text)} characters (at most {schema.BUILD_OPTION_VALUE_MAX_CHARS})"

    def refuse_constant(word: str):
        raise ValueError(f"{word} is not a finite number")

    try:
        value = json.loads(text, parse_constant=refuse_constant)
    except (ValueError, RecursionError) as error:  # JSONDecodeError is a ValueError; so is a 5000-digit integer
        return None, f"{_show(text)} is not JSON text ({str(error).splitlines()[0][:80]})"
    if isinstance(value, float) and not math.isfinite(value):
        return None, f"{_show(text)} is not a finite number"
    if not isinstance(value, (bool, int, float, str)):
        return None, f"{_show(text)} is not one number, true, false or a string"
    if isinstance(value, (int, float)) and not isinstance(value, bool) and abs(value) > schema.MAGNITUDE_MAX:
        return None, f"{_show(text)} is beyond +-{schema.MAGNITUDE_MAX:g}"
    return value, None


@dataclass(frozen=True)
class _Scalar:
    """One per-row condition of a rule: ``bad`` (SQL) is true for a row that breaks it; ``message`` says how,
    from the values of the ``show`` expressions in that row."""

    rule: str
    table: str
    bad: str
    show: tuple[str, ...]
    message: Callable[..., str]


@lru_cache(maxsize=None)
def _scalar_checks(minor: int = schema.SCHEMA_MINOR) -> tuple[_Scalar, ...]:
    """Every per-row condition of the rules for a file of ``SCHEMA_MAJOR.minor``, built from the schema (one scan per
    table evaluates them all)."""
    allowed_types = {"INTEGER": ("integer",), "REAL": ("real", "integer"), "TEXT": ("text",), "BLOB": ("blob",)}
    nullable = set(schema.NULLABLE)
    checks: list[_Scalar] = []
    limit = schema.MAGNITUDE_MAX
    for table, columns in _schema_columns(minor).items():
        if table == "meta":
            continue
        for column, declared, _ in columns:
            allowed = allowed_types[declared] + (("null",) if (table, column) in nullable else ())
            checks.append(_Scalar("types", table, f"typeof({column}) NOT IN ({', '.join(repr(a) for a in allowed)})",
                                  (f"typeof({column})",),
                                  lambda t, column=column, allowed=allowed: f"{column} is {t}, expected "
                                                                            f"{' or '.join(allowed)}"))
            shown = lambda v, column=column: f"{column} = {_show(v)}"  # noqa: E731
            if declared == "REAL":
                checks.append(_Scalar("finite", table, f"{column} IN (9e999, -9e999)", (column,),
                                      lambda v, column=column: f"{column} is infinite"))
                if (table, column) not in schema.UNBOUNDED_REALS:
                    checks.append(_Scalar("magnitudes", table, f"({column} > {limit!r} OR {column} < -{limit!r})",
                                          (column,), lambda v, s=shown: f"{s(v)} is beyond +-{limit:g}"))
            if declared == "INTEGER":
                if (table, column) in schema.COLOUR_COLUMNS:
                    checks.append(_Scalar("colours", table, f"({column} < 0 OR {column} > 255)", (column,),
                                          lambda v, s=shown: f"{s(v)} is outside 0..255"))
                else:
                    checks.append(_Scalar("integers", table, f"({column} < 0 OR {column} > {schema.INT_MAX})",
                                          (column,), lambda v, s=shown: f"{s(v)} is outside 0..{schema.INT_MAX}"))
            if (table, column) in schema.NON_NEGATIVE:
                checks.append(_Scalar("non-negative", table, f"{column} < 0", (column,),
                                      lambda v, s=shown: f"{s(v)} is negative"))
    for layout in schema.BLOBS:
        if layout.nbytes is not None:
            checks.append(_Scalar(
                "blobs", layout.table, f"length({layout.column}) != {layout.nbytes}", (f"length({layout.column})",),
                lambda n, layout=layout: f"{layout.column} has {n} bytes, expected {layout.nbytes} ({layout.dtype} "
                                         f"{'x'.join(map(str, layout.shape))})"))
    models = ", ".join(repr(m) for m in schema.COLMAP_MODEL_NUM_PARAMS)
    by_model = " ".join(f"WHEN {m!r} THEN {8 * n}" for m, n in schema.COLMAP_MODEL_NUM_PARAMS.items())
    checks.append(_Scalar(
        "blobs", "cameras", f"(model IN ({models}) AND length(params) != CASE model {by_model} END)",
        ("length(params)", "model"),
        lambda n, model: f"params has {n} bytes, expected {8 * schema.COLMAP_MODEL_NUM_PARAMS[model]} "
                         f"({schema.COLMAP_MODEL_NUM_PARAMS[model]} float64 for {model})"))
    checks.append(_Scalar("camera", "cameras", f"model NOT IN ({models})", ("model",),
                          lambda m: f"model = {_show(m)} is not a COLMAP camera model"))
    for column in ("width", "height"):
        checks.append(_Scalar("camera", "cameras", f"{column} < 1", (column,),
                              lambda v, column=column: f"{column} = {_show(v)} is not >= 1"))
    normals = ("normal_x", "normal_y", "normal_z")
    checks.append(_Scalar("normals", "landmarks", "((normal_x IS NULL) != (normal_y IS NULL) OR "
                                                  "(normal_y IS NULL) != (normal_z IS NULL))", normals,
                          lambda *v: f"normal = ({', '.join(map(_show, v))}): all three NULL or all three set"))
    kinds = ", ".join(repr(k) for k in schema.KINDS_WITH_NORMAL)
    checks.append(_Scalar("normals", "landmarks", f"(kind IN ({kinds}) AND normal_x IS NULL)", ("kind",),
                          lambda kind: f"a {kind} landmark has no normal"))
    tolerance = schema.UNIT_TOLERANCE
    for table, (x, y, z) in schema.UNIT_VECTORS:
        # |v| within 1 +- tolerance  <=>  |v|^2 within (1 +- tolerance)^2
        low, high = (1 - tolerance) ** 2, (1 + tolerance) ** 2
        squared = f"({x} * {x} + {y} * {y} + {z} * {z})"
        checks.append(_Scalar(
            "unit vectors", table, f"({x} IS NOT NULL AND ({squared} < {low!r} OR {squared} > {high!r}))",
            (x, y, z, squared),
            lambda a, b, c, n, names=(x, y, z): f"{', '.join(names)} = ({a!r}, {b!r}, {c!r}) has length "
                                                f"{math.sqrt(n):.9g}, not 1"))
    for table in schema.BOXES:
        for low, high in (("box_x0", "box_x1"), ("box_y0", "box_y1")):
            checks.append(_Scalar("boxes", table, f"{low} > {high}", (low, high),
                                  lambda a, b, low=low, high=high: f"{low} = {a!r} > {high} = {b!r}"))
    return tuple(checks)


def open_map(path: str | os.PathLike) -> MapReader:
    """Open a map for reading: every rule of ``schema.RULES`` is checked first (MapFileError naming the first one
    broken), so what the reader then returns is safe to use. Use as a context manager."""
    return MapReader(path)


def read_map(path: str | os.PathLike) -> LandmarkMap:
    """The whole map as a ``LandmarkMap`` (checked first, like ``open_map``)."""
    with open_map(path) as reader:
        return reader.read()


def validate_map(path: str | os.PathLike) -> MapSummary:
    """Check a map file; raise MapFileError with its first problem (and its rule), or return its summary."""
    with open_map(path) as reader:
        return reader.summary()
