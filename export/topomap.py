"""The landmark map file: writer, reader and validator, one symmetric module.

``write_map`` is the only code that writes a map: it checks the ``LandmarkMap`` first (ids, references,
shapes, finite numbers), writes a temporary SQLite file beside the target, fsyncs it and renames it into
place, so a crash leaves either the previous map or the new one, never half a map. ``read_map`` /
``open_map`` read it back with nothing but ``sqlite3`` and numpy (no pycolmap, no OpenCV). ``validate_map``
reports the first problem of a file (damage, schema, meta, value types, blob sizes, references).

The format is defined in ``export.schema`` and documented in ``docs/map-format.md``.
"""

from __future__ import annotations

import math
import os
import sqlite3
import tempfile
from collections import Counter, defaultdict
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from functools import lru_cache
from importlib import metadata
from pathlib import Path

import numpy as np

from export import schema
from export.errors import MapFileError, MapFormatError, MapVersionError
from export.files import new_file_mode
from export.style import format_bytes
from landmarks.types import (
    Edge,
    Keyframe,
    Landmark,
    LandmarkMap,
    LandmarkPoint,
    LandmarkView,
    MapCamera,
    Patch,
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
        ]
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
        os.replace(temporary, path)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise
    _fsync_directory(path.parent)
    with open_map(path) as reader:
        return reader.summary()


def _fsync_directory(directory: Path) -> None:
    """Make the rename itself durable (POSIX); a no-op where directories cannot be opened."""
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
    yield "keyframes", ((k.keyframe_id, k.name, int(k.index), k.camera_id,
                         None if k.timestamp is None else _number(k.timestamp, f"keyframe {k.name} timestamp"),
                         _encode(k.world_from_cam, schema.blob_layout("keyframes", "world_from_cam"),
                                 f"keyframe {k.name}"))
                        for k in landmark_map.keyframes)
    yield "landmarks", (_landmark_row(lm) for lm in landmark_map.landmarks)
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


@lru_cache(maxsize=1)
def _schema_columns() -> dict[str, list[tuple[str, str, bool]]]:
    """table -> [(column, declared type, nullable)] of this version's schema, from the SQL itself."""
    connection = sqlite3.connect(":memory:")
    try:
        connection.executescript(schema.SCHEMA_SQL)
        return {table: [(name, declared, not notnull and not pk)
                        for _cid, name, declared, notnull, _default, pk
                        in connection.execute(f"PRAGMA table_info({table})")]
                for table in schema.TABLES}
    finally:
        connection.close()


def _expected_columns() -> dict[str, list[str]]:
    return {table: [name for name, _t, _n in columns] for table, columns in _schema_columns().items()}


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
    """File-level problems, with their own messages, before SQLite sees the file."""
    if not path.exists():
        raise MapFileError(f"{path}: no such map file")
    if not path.is_file():
        raise MapFileError(f"{path}: not a file")
    size = path.stat().st_size
    with open(path, "rb") as f:
        header = f.read(100)
    if size == 0:
        raise MapFormatError(f"{path}: empty file, not a landmark map")
    if header[:16] != SQLITE_HEADER:
        if SQLITE_HEADER.startswith(header):
            raise MapFormatError(f"{path}: truncated ({size} bytes, not even an SQLite header)")
        raise MapFormatError(f"{path}: not a landmark map (not an SQLite file)")
    if len(header) < 100:
        raise MapFormatError(f"{path}: truncated ({size} bytes, the SQLite header alone is 100)")
    page_size = int.from_bytes(header[16:18], "big")
    page_size = 65536 if page_size == 1 else page_size
    page_count = int.from_bytes(header[28:32], "big")
    change_counter = int.from_bytes(header[24:28], "big")
    valid_for = int.from_bytes(header[92:96], "big")
    # The header's page count is trustworthy when it was written by the same change as the file (SQLite's rule).
    if page_count and change_counter == valid_for and size < page_count * page_size:
        raise MapFormatError(f"{path}: truncated ({size} bytes, its header says {page_count * page_size})")
    if page_size and size % page_size:
        raise MapFormatError(f"{path}: truncated or damaged ({size} bytes is not a whole number of "
                             f"{page_size}-byte pages)")


class MapReader:
    """An open map file, read-only. Cheap to open (header, meta and version only); read what you need.

    Lists come back sorted by their id (views and edges in the order they were written); a landmark's
    ``keyframe_ids`` and ``point_ids`` are derived from its views and points, sorted.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        _check_file(self.path)
        try:
            self._db = sqlite3.connect(self.path.resolve().as_uri() + "?mode=ro", uri=True)
        except sqlite3.Error as error:
            raise MapFormatError(f"{self.path}: cannot open as SQLite ({error})") from error
        try:
            self.meta, self.schema_version = self._check_version()
        except BaseException:
            self._db.close()
            raise
        # A file of an older minor lacks the tables added since; a newer minor's extra tables are ignored.
        self.tables = schema.tables_of_version(min(self.schema_version[1], schema.SCHEMA_MINOR))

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
            raise MapFormatError(f"{self.path}: damaged or incomplete map file ({error})") from error

    def _check_version(self) -> tuple[dict[str, str], tuple[int, int]]:
        user_version = self._rows("PRAGMA user_version")[0][0]
        tables = {name for (name,) in self._rows("SELECT name FROM sqlite_master WHERE type = 'table'")}
        # meta(key, value) and PRAGMA user_version are the two things that no major version may change.
        if "meta" not in tables:
            raise MapFormatError(f"{self.path}: not a landmark map (an SQLite file without a meta table)")
        meta = dict(self._rows("SELECT key, value FROM meta"))
        if meta.get("format") != schema.FORMAT_NAME:
            raise MapFormatError(f"{self.path}: not a landmark map (meta format is {meta.get('format')!r}, "
                                 f"expected {schema.FORMAT_NAME!r})")
        text = meta.get("schema_version", "")
        try:
            major, minor = (int(part) for part in text.split("."))
        except ValueError:
            raise MapFormatError(f"{self.path}: meta schema_version {text!r} is not MAJOR.MINOR") from None
        if major != schema.SCHEMA_MAJOR:
            newer = "update landmark-mapper to read it" if major > schema.SCHEMA_MAJOR else "rebuild the map"
            raise MapVersionError(f"{self.path}: map schema version {major}.{minor} is not supported: this reader "
                                  f"reads major version {schema.SCHEMA_MAJOR} ({schema.SCHEMA_MAJOR}.x); {newer}")
        if schema.decode_user_version(user_version) != (major, minor):
            raise MapFormatError(f"{self.path}: meta schema_version {text} disagrees with PRAGMA user_version "
                                 f"{user_version} (expected {schema.encode_user_version(major, minor)})")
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
            bytes_by_table=self._bytes_by_table())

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
        return [Keyframe(keyframe_id=kid, name=name, index=index, camera_id=camera_id,
                         world_from_cam=_decode(pose, layout, f"keyframe {name}"), timestamp=timestamp)
                for kid, name, index, camera_id, timestamp, pose in self._rows(
                    "SELECT keyframe_id, name, frame_index, camera_id, timestamp, world_from_cam FROM keyframes "
                    "ORDER BY keyframe_id")]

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

    def read(self) -> LandmarkMap:
        return LandmarkMap(units=self.units, cameras=self.cameras(), keyframes=self.keyframes(),
                           landmarks=self.landmarks(), points=self.points(), views=self.views(),
                           patches=self.patches(), edges=self.edges(), meta=self.producer_meta)

    # -- validation
    def check(self) -> None:
        """Raise MapFormatError with the first problem of the file (the version was checked on opening)."""
        integrity = self._rows("PRAGMA quick_check")
        if integrity != [("ok",)]:
            raise MapFormatError(f"{self.path}: damaged SQLite file ({integrity[0][0]})")
        self._check_tables()
        self._check_meta()
        self._check_value_types()
        self._check_blobs()
        self._check_references()

    def _check_tables(self) -> None:
        present = {name for (name,) in self._rows("SELECT name FROM sqlite_master WHERE type = 'table'")}
        for table, columns in _expected_columns().items():
            if table not in self.tables:
                continue
            if table not in present:
                raise MapFormatError(f"{self.path}: table {table} is missing")
            have = {row[1] for row in self._rows(f"PRAGMA table_info({table})")}
            missing = [c for c in columns if c not in have]
            if missing:
                raise MapFormatError(f"{self.path}: table {table} has no column {missing[0]}")

    def _check_meta(self) -> None:
        for key in schema.REQUIRED_META_KEYS:
            if key not in self.meta:
                raise MapFormatError(f"{self.path}: meta has no {key!r}")
        if self.units not in schema.UNITS:
            raise MapFormatError(f"{self.path}: meta units {self.units!r} is not one of {schema.UNITS}")
        for key, value in schema.CONVENTIONS.items():
            if self.meta[key] != value:
                raise MapFormatError(f"{self.path}: meta {key} is {self.meta[key]!r}; format "
                                     f"{schema.SCHEMA_MAJOR}.x fixes it to {value!r}")

    def _check_value_types(self) -> None:
        """Every column holds what its declared type says (SQLite itself would store text in a REAL column),
        and no REAL is infinite."""
        allowed_types = {"INTEGER": ("integer",), "REAL": ("real", "integer"), "TEXT": ("text",), "BLOB": ("blob",)}
        for table, columns in _schema_columns().items():
            if table not in self.tables:
                continue
            key = schema.PRIMARY_KEYS[table]
            for column, declared, nullable in columns:
                allowed = allowed_types[declared] + (("null",) if nullable else ())
                placeholders = ", ".join("?" * len(allowed))
                bad = self._rows(f"SELECT {key}, typeof({column}) FROM {table} "
                                 f"WHERE typeof({column}) NOT IN ({placeholders}) LIMIT 1", allowed)
                if bad:
                    raise MapFormatError(f"{self.path}: {table} row {key}={bad[0][0]}: {column} is {bad[0][1]}, "
                                         f"expected {' or '.join(allowed)}")
                if declared == "REAL":
                    bad = self._rows(f"SELECT {key} FROM {table} WHERE {column} IN (9e999, -9e999) LIMIT 1")
                    if bad:
                        raise MapFormatError(f"{self.path}: {table} row {key}={bad[0][0]}: {column} is infinite")

    def _check_blobs(self) -> None:
        for layout in schema.BLOBS:
            if layout.table not in self.tables:
                continue
            key = schema.PRIMARY_KEYS[layout.table]
            if layout.nbytes is not None:
                bad = self._rows(f"SELECT {key}, length({layout.column}) FROM {layout.table} "
                                 f"WHERE length({layout.column}) != ? LIMIT 1", (layout.nbytes,))
                if bad:
                    raise MapFormatError(
                        f"{self.path}: {layout.table} row {key}={bad[0][0]}: {layout.column} has {bad[0][1]} bytes, "
                        f"expected {layout.nbytes} ({layout.dtype} {'x'.join(map(str, layout.shape))})")
        for camera_id, model, length in self._rows("SELECT camera_id, model, length(params) FROM cameras"):
            expected = schema.COLMAP_MODEL_NUM_PARAMS.get(model)
            if expected is None:
                raise MapFormatError(f"{self.path}: cameras row camera_id={camera_id}: unknown model {model!r}")
            if length != 8 * expected:
                raise MapFormatError(f"{self.path}: cameras row camera_id={camera_id}: params has {length} bytes, "
                                     f"expected {8 * expected} ({expected} float64 for {model})")
        for patch_id, head, width, height in self._rows("SELECT patch_id, substr(png, 1, 24), width, height "
                                                        "FROM patches"):
            size = png_size(bytes(head))
            if size is None:
                raise MapFormatError(f"{self.path}: patches row patch_id={patch_id}: png is not a PNG file")
            if size != (width, height):
                raise MapFormatError(f"{self.path}: patches row patch_id={patch_id}: the PNG is {size[0]}x{size[1]}, "
                                     f"the row says {width}x{height}")
        for table, column in (("keyframes", "world_from_cam"), ("landmarks", "axes"),
                              ("landmarks", "hsv_histogram"), ("patches", "hsv_histogram")):
            layout = schema.blob_layout(table, column)
            key = schema.PRIMARY_KEYS[table]
            for row_id, blob in self._rows(f"SELECT {key}, {column} FROM {table}"):
                if not np.all(np.isfinite(_decode(blob, layout, f"{table} row {key}={row_id}"))):
                    raise MapFormatError(f"{self.path}: {table} row {key}={row_id}: {column} has non-finite values")

    def _check_references(self) -> None:
        for ref in schema.REFERENCES:
            if ref.table not in self.tables:
                continue
            key = schema.PRIMARY_KEYS[ref.table]
            bad = self._rows(f"SELECT c.{key}, c.{ref.column} FROM {ref.table} c LEFT JOIN {ref.parent} p "
                             f"ON c.{ref.column} = p.{ref.parent_column} WHERE p.{ref.parent_column} IS NULL LIMIT 1")
            if bad:
                raise MapFormatError(f"{self.path}: {ref.table} row {key}={bad[0][0]}: {ref.column} {bad[0][1]} "
                                     f"refers to no row of {ref.parent}")
        bad = self._rows("SELECT edge_id, landmark_a FROM landmark_edges WHERE landmark_a = landmark_b LIMIT 1")
        if bad:
            raise MapFormatError(f"{self.path}: landmark_edges row edge_id={bad[0][0]} joins landmark {bad[0][1]} "
                                 "to itself")


def open_map(path: str | os.PathLike) -> MapReader:
    """Open a map for reading (checks the file, the format name and the version). Use as a context manager."""
    return MapReader(path)


def read_map(path: str | os.PathLike) -> LandmarkMap:
    """The whole map as a ``LandmarkMap``."""
    with open_map(path) as reader:
        return reader.read()


def validate_map(path: str | os.PathLike) -> MapSummary:
    """Check a map file; raise MapFileError with its first problem, or return its summary."""
    with open_map(path) as reader:
        reader.check()
        return reader.summary()
