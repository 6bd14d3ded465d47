"""The map-file fuzz harness: damaged variants of a real map, and every command that opens a map run on each.

``make_variants(base_map)`` returns the damaged variants of a map that ``lmap build`` wrote: truncations at many
offsets, byte flips, SQL-level damage to every column of every table (NULL, wrong type, out of range,
NaN/infinity, dangling reference), PNG bombs and garbage PNGs. ``FuzzRunner`` runs every map-opening command on
each variant (``lmap info``, ``validate``, ``export --format json|glb|ply|pcd|occupancy|graph``, ``localize`` against the landmarks
and ``--against full``, ``evaluate --map``, ``report`` on a build folder that holds the damaged map, and the
Python ``read_map``), each in a child forked from a server process that imported everything once, so a case costs
milliseconds plus its own work; the child's peak RSS comes from ``os.wait4``.

A command run is **ok** (exit 0), **refused** (exit 1 and exactly one line, ``error: ... (rule: NAME)`` with NAME
one of the rules of docs/map-format.md) or a **failure** (anything else: a traceback, a catch-all message without
a rule, several lines, a signal, a timeout, more than 1 GB). A variant is **refused** when every command refused
it with the same rule, **accepted** when every command succeeded, and a **failure** otherwise, or when it
contradicts what the variant expects (a colour of 300 that no command refused).

Full run with the table of counts (builds the sample's frames 0:14 first, about 20 s):

    .venv/bin/python -m tests.mapfuzz --work /tmp/mapfuzz
"""

from __future__ import annotations

import argparse
import json
import os
import random
import re
import resource
import shutil
import signal
import sqlite3
import struct
import subprocess
import sys
import time
import zlib
from collections import Counter, defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from export import schema

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "samples" / "hololens-000"
QUERY_NAME = "00018.jpg"  # a sample frame just after the base build's frames 0:14
MAX_RSS_MB = 1024  # no run may go over 1 GB
CASE_TIMEOUT_S = 300  # a run this long is a hang
OUTCOMES = ("refused", "accepted", "failure")

# --------------------------------------------------------------------------------------------- the commands

# name -> argv; {map} the damaged map, {dir} its build folder, {query} one query image, {results} + {gt} a results
# file made on the intact map with the sample's ground truth, {out} a scratch folder for outputs.
COMMANDS: dict[str, list[str]] = {
    "info": ["info", "{map}"],
    "validate": ["validate", "{map}"],
    "export-json": ["export", "{map}", "--format", "json", "-o", "{out}/map.json", "--with-patches"],
    "export-glb": ["export", "{map}", "--format", "glb", "-o", "{out}/map.glb"],
    "export-ply": ["export", "{map}", "--format", "ply", "-o", "{out}/map.ply", "--colour-by", "landmark"],
    "export-pcd": ["export", "{map}", "--format", "pcd", "-o", "{out}/map.pcd"],
    "export-occupancy": ["export", "{map}", "--format", "occupancy", "-o", "{out}/grid.yaml"],
    "export-graph": ["export", "{map}", "--format", "graph", "-o", "{out}/map.graphml"],
    "export-graph-json": ["export", "{map}", "--format", "graph", "-o", "{out}/graph.json"],
    "localize": ["localize", "{map}", "{query}", "-o", "{out}/results.jsonl", "--quiet"],
    "localize-full": ["localize", "{map}", "{query}", "-o", "{out}/results-full.jsonl", "--against", "full",
                      "--quiet"],
    "evaluate-map": ["evaluate", "{results}", "--gt", "{gt}", "--map", "{map}"],
    "report": ["report", "{dir}"],
    "changes": ["changes", "{dir}", "--json"],
    "read_map": ["<read_map>", "{map}"],  # the Python reader, export.topomap.read_map
}


# What a command may answer on a valid map that holds nothing for its task (one error line, exit 1): declining
# the task, not refusing the map. Anything else without a rule is a failure.
DECLINES: dict[str, tuple[str, ...]] = {
    "localize": ("the map holds no landmark points",),
    "export-pcd": ("the map has no points",),
    "export-occupancy": ("the map has no ground landmark", "the map has neither ground points nor keyframes",
                         "the occupancy grid would be"),
    "changes": ("this map predates change evidence",),  # a 1.4 file of two or more walks
}


def rules_of_the_document() -> list[str]:
    """The rule names of docs/map-format.md's numbered list (``1. **name**: ...``), in order."""
    text = (ROOT / "docs" / "map-format.md").read_text()
    section = text.split("## Rules", 1)[1].split("\n## ", 1)[0] if "## Rules" in text else ""
    return re.findall(r"^\d+\. \*\*([a-z][a-z -]*)\*\*", section, flags=re.M)


# ------------------------------------------------------------------------------------------------ variants


@dataclass
class Variant:
    """One damaged copy of the base map. ``expect``: the rule that must refuse it, "accept", or None (either)."""

    name: str
    category: str  # truncate, byteflip, null, wrong-type, out-of-range, nan-inf, dangling, png, control
    target: str  # table.column for SQL-level and PNG damage, "" for file-level damage
    damage: Callable[[Path], None]  # applies the damage to a copy of the base map, in place
    expect: str | None = None


def relax_schema(path: Path) -> None:
    """Rewrite the CREATE TABLE statements of ``path`` without NOT NULL and CHECK constraints (the record format
    does not change, so the file stays sound): the values a damaged or hostile writer could store."""
    connection = sqlite3.connect(path)
    try:
        rows = connection.execute("SELECT name, sql FROM sqlite_master WHERE type = 'table'").fetchall()
        rewrite_schema(connection, {name: strip_constraints(sql) for name, sql in rows})
    finally:
        connection.close()


def rewrite_schema(connection: sqlite3.Connection, sql_by_table: dict[str, str]) -> None:
    """Replace tables' CREATE statements in place (writable_schema) and bump schema_version so SQLite rereads them."""
    connection.execute("PRAGMA writable_schema = ON")
    for name, sql in sql_by_table.items():
        connection.execute("UPDATE sqlite_master SET sql = ? WHERE type = 'table' AND name = ?", (sql, name))
    version = connection.execute("PRAGMA schema_version").fetchone()[0]
    connection.execute(f"PRAGMA schema_version = {version + 1}")
    connection.execute("PRAGMA writable_schema = OFF")
    connection.commit()


def untype(path: Path, table: str, column: str) -> None:
    """Drop ``column``'s declared type from the schema, so that SQLite stores a value as given: in a TEXT column
    SQLite itself turns an integer or a real into text, which a hostile writer's own schema need not do."""
    connection = sqlite3.connect(path)
    try:
        sql = connection.execute("SELECT sql FROM sqlite_master WHERE type = 'table' AND name = ?",
                                 (table,)).fetchone()[0]
        untyped = re.sub(rf"(\n\s*{column}\s+)TEXT\b", r"\1", sql, count=1)
        assert untyped != sql, (table, column)
        rewrite_schema(connection, {table: untyped})
    finally:
        connection.close()


def strip_constraints(sql: str) -> str:
    sql = re.sub(r"\s+NOT NULL", "", sql)
    out, i = [], 0
    while True:
        j = sql.find("CHECK (", i)
        if j < 0:
            out.append(sql[i:])
            break
        out.append(sql[i:j])
        depth, k = 0, j + len("CHECK ")
        while True:
            depth += {"(": 1, ")": -1}.get(sql[k], 0)
            k += 1
            if depth == 0:
                break
        i = k
    text = "".join(out)
    text = re.sub(r",\s*\n\s*\)", "\n)", text)  # a table-level CHECK that was last leaves a dangling comma
    return re.sub(r",\s*,", ",", text)


def drop_unique(path: Path, table: str) -> None:
    """Rebuild ``table`` without its UNIQUE constraints (and indexes): a file where duplicates can exist."""
    connection = sqlite3.connect(path)
    try:
        sql = connection.execute("SELECT sql FROM sqlite_master WHERE type = 'table' AND name = ?",
                                 (table,)).fetchone()[0]
        sql = re.sub(r"\s+UNIQUE\b", "", re.sub(r",\s*UNIQUE \([^)]*\)", "", strip_constraints(sql)))
        connection.execute(sql.replace(f"CREATE TABLE {table}", f"CREATE TABLE {table}_new", 1))
        connection.execute(f"INSERT INTO {table}_new SELECT * FROM {table}")
        connection.execute(f"DROP TABLE {table}")
        connection.execute(f"ALTER TABLE {table}_new RENAME TO {table}")
        connection.commit()
    finally:
        connection.close()


def execute(path: Path, *statements: tuple[str, tuple] | str) -> None:
    connection = sqlite3.connect(path)
    try:
        for statement in statements:
            sql, params = (statement, ()) if isinstance(statement, str) else statement
            connection.execute(sql, params)
        connection.commit()
    finally:
        connection.close()


@dataclass
class BaseMap:
    """What the generator knows about the intact map: its columns, primary keys, ids and rows."""

    path: Path
    columns: dict[str, list[tuple[str, str, bool]]]  # table -> [(column, declared type, nullable)]
    keys: dict[str, str]
    ids: dict[str, list[int]]  # table -> its primary key values, sorted
    kinds: dict[int, str]  # landmark id -> kind
    patch_png: dict[int, bytes] = field(default_factory=dict)
    referenced: dict[str, list[int]] = field(default_factory=dict)  # table -> its ids that another row refers to

    @classmethod
    def read(cls, path: Path) -> BaseMap:
        from export.topomap import _schema_columns

        connection = sqlite3.connect(path)
        try:
            ids = {t: [r[0] for r in connection.execute(f"SELECT {k} FROM {t} ORDER BY {k}")]
                   for t, k in schema.PRIMARY_KEYS.items() if t != "meta"}
            kinds = dict(connection.execute("SELECT landmark_id, kind FROM landmarks"))
            pngs = dict(connection.execute("SELECT patch_id, png FROM patches"))
            referenced: dict[str, set[int]] = defaultdict(set)
            for r in schema.REFERENCES:
                referenced[r.parent] |= {i for (i,) in connection.execute(f"SELECT {r.column} FROM {r.table}")
                                         if i is not None}  # a NULL (landmark_changes.partner_id) refers to nothing
        finally:
            connection.close()
        return cls(path=path, columns=_schema_columns(), keys=dict(schema.PRIMARY_KEYS), ids=ids, kinds=kinds,
                   patch_png=pngs, referenced={t: sorted(i) for t, i in referenced.items()})

    def landmark_of_kind(self, kind: str) -> int:
        return next(i for i, k in sorted(self.kinds.items()) if k == kind)


def update(table: str, column: str, value, row: int | str, key: str, typeless: bool = False) -> Callable[[Path], None]:
    def damage(path: Path) -> None:
        relax_schema(path)
        if typeless:
            untype(path, table, column)
        execute(path, (f"UPDATE {table} SET {column} = ? WHERE {key} = ?", (value, row)))
    return damage


def update_sql(table: str, assignment: str, row, key: str, params: tuple = ()) -> Callable[[Path], None]:
    def damage(path: Path) -> None:
        relax_schema(path)
        execute(path, (f"UPDATE {table} SET {assignment} WHERE {key} = ?", (*params, row)))
    return damage


def f64(*values: float) -> bytes:
    return struct.pack(f"<{len(values)}d", *values)


def png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def png_file(width: int, height: int, idat: bytes, *, bit_depth: int = 8, colour_type: int = 2) -> bytes:
    header = struct.pack(">IIBBBBB", width, height, bit_depth, colour_type, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + png_chunk(b"IHDR", header) + png_chunk(b"IDAT", idat)
            + png_chunk(b"IEND", b""))


def zeros_zlib(total: int, chunk: int = 1 << 20) -> bytes:
    """A zlib stream of ``total`` zero bytes, made in milliseconds whatever the size: one fully flushed deflate block
    of ``chunk`` zeros (it refers only to itself, so it can be repeated), repeated, the rest, an empty final block
    and the Adler-32 of ``total`` zeros ((total mod 65521) << 16 | 1)."""
    def block(n: int) -> bytes:
        compressor = zlib.compressobj(9)
        return (compressor.compress(b"\0" * n) + compressor.flush(zlib.Z_FULL_FLUSH))[2:]  # without the header
    count, rest = divmod(total, chunk)
    body = block(chunk) * count + (block(rest) if rest else b"")
    return b"\x78\xda" + body + b"\x03\x00" + struct.pack(">I", ((total % 65521) << 16) | 1)


def png_bomb(width: int, height: int, rows: int | None = None) -> bytes:
    """A valid black PNG whose header says ``width`` x ``height`` (``rows`` rows of data when given: cut short):
    30000 x 30000 is 2.7 MB that a decoder expands to 2.7 GB."""
    stride = 1 + 3 * width
    if rows is not None:
        compressor = zlib.compressobj(9)
        data = b"".join(compressor.compress(b"\0" * stride) for _ in range(rows)) + compressor.flush()
    else:
        data = zeros_zlib(stride * height)
    return png_file(width, height, data)


def valid_png(width: int, height: int, seed: int = 0, **kwargs) -> bytes:
    rng = random.Random(seed)
    channels = {0: 1, 2: 3, 6: 4}[kwargs.get("colour_type", 2)]
    raw = b"".join(b"\x00" + bytes(rng.randrange(256) for _ in range(channels * width)) for _ in range(height))
    return png_file(width, height, zlib.compress(raw), **kwargs)


def set_png(patch_id: int, png: bytes, *, set_size: bool) -> Callable[[Path], None]:
    def damage(path: Path) -> None:
        relax_schema(path)
        if set_size and png[12:16] == b"IHDR":
            width, height = struct.unpack(">II", png[16:24])
            execute(path, ("UPDATE patches SET png = ?, width = ?, height = ? WHERE patch_id = ?",
                           (png, width, height, patch_id)))
        else:
            execute(path, ("UPDATE patches SET png = ? WHERE patch_id = ?", (png, patch_id)))
    return damage


# Damage values per column, by kind: (label, value, expected rule or "accept"). Columns are named table.column.
BIG = 2**31
# child column -> parent table, from the schema: a reference that a later version adds gets its dangling variant
REFERENCES = {f"{r.table}.{r.column}": r.parent for r in schema.REFERENCES}
NON_NEGATIVE = {"landmarks.extent_x", "landmarks.extent_y", "landmarks.extent_z", "landmarks.size",
                "landmark_views.distance", "landmark_edges.distance", "landmark_edges.weight"}
COLOURS = {"landmark_points.red", "landmark_points.green", "landmark_points.blue"}
UNIT = {"landmarks.normal_x", "landmarks.normal_y", "landmarks.normal_z", "landmark_views.bearing_x",
        "landmark_views.bearing_y", "landmark_views.bearing_z"}
# REALs where a NULL (what SQLite stores for a NaN) is allowed and the base map's value is NULL or may be
NULL_REALS = {"keyframes.timestamp", "landmark_changes.displacement_x", "landmark_changes.displacement_y",
              "landmark_changes.displacement_z"}
BOXES = {"landmark_views.box_x0": "box_x1", "landmark_views.box_y0": "box_y1", "patches.box_x0": "box_x1",
         "patches.box_y0": "box_y1"}


def sql_variants(base: BaseMap, rng: random.Random) -> list[Variant]:
    variants: list[Variant] = []

    def add(category: str, table: str, column: str, label: str, damage, expect: str | None) -> None:
        variants.append(Variant(name=f"{table}.{column}:{category}:{label}", category=category,
                                target=f"{table}.{column}", damage=damage, expect=expect))

    for table, columns in base.columns.items():
        if table == "meta":
            continue
        key = base.keys[table]
        for column, declared, nullable in columns:
            name = f"{table}.{column}"
            rows = base.ids[table]
            if not rows:
                continue
            row = rng.choice(rows)
            if table == "landmarks":  # the rows differ by kind: damage a planar, a compact and the ground in turn
                kinds = ("planar", "ground") if column.startswith("normal_") else ("planar", "compact", "ground")
                row = base.landmark_of_kind(kinds[len(variants) % len(kinds)])
            is_key = column == key

            def upd(value, target_row=row, t=table, c=column, k=key):
                return update(t, c, value, target_row, k)

            # -- NULL. An INTEGER PRIMARY KEY is SQLite's rowid: SQLite itself refuses to store NULL, text, a real
            # or infinity in it ("datatype mismatch"), so those kinds exist only for a table without that key
            # (structural_variants: "keyframes without primary key").
            if is_key:
                null_expect = "skip"
            elif nullable and table == "landmarks" and column.startswith("normal_"):
                null_expect = "normals"  # one of three NULL
            elif nullable:
                null_expect = "accept"
            else:
                null_expect = "types"
            if null_expect != "skip":
                add("null", table, column, "NULL", upd(None), null_expect)
            # every normal component NULL on each kind: NULL normal refused for planar and ground, fine for compact
            if table == "landmarks" and column == "normal_x":
                for kind in ("planar", "compact", "ground"):
                    lid = base.landmark_of_kind(kind)
                    add("null", table, "normal_x", f"whole normal NULL on the {kind}",
                        update_sql("landmarks", "normal_x = NULL, normal_y = NULL, normal_z = NULL", lid, key),
                        "accept" if kind == "compact" else "normals")
            # -- wrong type
            if declared == "INTEGER":
                wrong = [("text", "abc"), ("real", 1.5), ("blob", b"\x01\x02")]
            elif declared == "REAL":
                wrong = [("text", "abc"), ("blob", b"\x00" * 8)]
            elif declared == "TEXT":
                wrong = [("integer", 7), ("blob", b"\xff\x00")]
            else:
                wrong = [("text", "abc"), ("integer", 7)]
            if not is_key:
                for label, value in wrong:
                    add("wrong-type", table, column, label,
                        update(table, column, value, row, key, typeless=declared == "TEXT"), "types")
            # -- out of range
            for label, value, expect in out_of_range(base, table, column, declared, row, rng):
                add("out-of-range", table, column, label, value if callable(value) else upd(value), expect)
            # -- NaN and infinity
            for label, value, expect in ([] if is_key else nan_inf(table, column, declared, null_expect)):
                add("nan-inf", table, column, label, value if callable(value) else upd(value), expect)
            # -- dangling references
            if name in REFERENCES:
                parent = REFERENCES[name]
                missing = max(base.ids[parent]) + 1000
                add("dangling", table, column, f"{missing} (no such {parent} row)", upd(missing), "references")
            elif is_key:
                children = [c for c, p in REFERENCES.items() if p == table]
                if children and table == "landmarks":
                    # renumbering a landmark leaves its points, views, patches and edges pointing at nothing
                    target = base.landmark_of_kind("planar")
                    add("dangling", table, column, "renumbered (children point at the old id)",
                        update(table, column, max(rows) + 1000, target, key), "references")
                elif children:
                    target = rng.choice(base.referenced[table])  # a row that another row refers to
                    add("dangling", table, column, "renumbered (children point at the old id)",
                        update(table, column, max(rows) + 1000, target, key), "references")
                else:
                    add("dangling", table, column, "renumbered (nothing refers to it)",
                        update(table, column, max(rows) + 1000, row, key), "accept")
    variants.extend(meta_variants())
    variants.extend(structural_variants(base))
    return variants


def out_of_range(base: BaseMap, table: str, column: str, declared: str, row: int, rng: random.Random):
    name = f"{table}.{column}"
    key = base.keys[table]
    if name in COLOURS:
        return [("300", 300, "colours"), ("-1", -1, "colours"), ("256", 256, "colours")]
    if name in ("cameras.width", "cameras.height"):
        return [("0", 0, "camera"), ("-5", -5, "integers"), ("2^31", BIG, "integers")]
    if name in ("patches.width", "patches.height"):
        return [("0", 0, "patches"), ("2^31", BIG, "integers")]
    if declared == "INTEGER":
        return [("-1", -1, "integers"), ("2^31", BIG, "integers"), ("2^63-1", 2**63 - 1, "integers")]
    if declared == "REAL":
        out = [("1e300", 1e300, "magnitudes")]
        if name == "keyframes.timestamp":
            return [("1e300", 1e300, "accept"), ("-5", -5.0, "accept")]
        if name in NON_NEGATIVE:
            out.append(("-1", -1.0, "non-negative"))
        if name in UNIT:
            out.append(("2 (not unit)", 2.0, "unit vectors"))
        if name in BOXES:
            out.append(("beyond its other side", 1e6, "boxes"))
        return out
    if declared == "TEXT":
        out = [("empty", "", "text"), ("newline", "a\nb", "text"),
               ("invalid UTF-8", update_sql(table, f"{column} = CAST(x'c328ff' AS TEXT)", row, key), "text")]
        if name == "cameras.model":
            out.append(("unknown model", "PINHOLE_X", "camera"))
        if name == "landmarks.kind":
            other = base.landmark_of_kind("planar")
            out.append(("second ground", update_sql(table, "kind = 'ground'", other, key), "ground"))
            out.append(("a new kind word", update_sql(table, "kind = 'tree'", base.landmark_of_kind("compact"), key),
                        "accept"))
        if name in ("landmarks.kind", "landmarks.colour_name", "landmark_edges.kind", "build_options.section",
                    "build_options.name", "walks.label", "landmark_changes.status"):
            out.append(("two words", "big red", "text"))
        if name == "keyframes.name":
            out.append(("with spaces", "frame 0001 left.jpg", "accept"))
            other = base.ids["keyframes"][0] if row != base.ids["keyframes"][0] else base.ids["keyframes"][1]

            def duplicate_name(path: Path, row=row, other=other) -> None:
                drop_unique(path, "keyframes")
                execute(path, ("UPDATE keyframes SET name = (SELECT name FROM keyframes WHERE keyframe_id = ?) "
                               "WHERE keyframe_id = ?", (other, row)))
            out.append(("another keyframe's name", duplicate_name, "unique"))
        return out
    # blobs
    return blob_out_of_range(base, table, column, row, rng)


def blob_out_of_range(base: BaseMap, table: str, column: str, row: int, rng: random.Random):
    key = base.keys[table]
    name = f"{table}.{column}"
    sizes = {"cameras.params": 32, "keyframes.world_from_cam": 128, "landmarks.axes": 72,
             "landmarks.hsv_histogram": 1024, "patches.hsv_histogram": 1024, "landmark_points.descriptor": 128,
             "point_descriptors.descriptor": 128}
    out = []
    if name in sizes:
        n = sizes[name]
        out += [("empty blob", b"", "blobs"), ("one byte short", b"\x01" * (n - 1), "blobs"),
                ("one element long", b"\x00" * (n + (8 if n % 8 == 0 and "hsv" not in name else 4)), "blobs")]
    if name == "cameras.params":
        out += [("fx = 0", f64(0.0, 495.5, 270.0, 170.0), "camera"), ("fy = -1", f64(495.5, -1.0, 270.0, 170.0),
                                                                        "camera"),
                ("1e300 centre", f64(495.5, 495.5, 1e300, 170.0), "magnitudes")]
    elif name == "keyframes.world_from_cam":
        def scaled(path, row=row):  # a rotation scaled by 2: not a rigid pose
            pose = read_blob(path, table, column, key, row, 16)
            pose[0:3], pose[4:7], pose[8:11] = ([2 * v for v in pose[i:i + 3]] for i in (0, 4, 8))
            write_blob(path, table, column, key, row, pose)
        def bottom(path, row=row):
            pose = read_blob(path, table, column, key, row, 16)
            pose[12] = 0.5
            write_blob(path, table, column, key, row, pose)
        def mirrored(path, row=row):
            pose = read_blob(path, table, column, key, row, 16)
            pose[2], pose[6], pose[10] = -pose[2], -pose[6], -pose[10]
            write_blob(path, table, column, key, row, pose)
        out += [("rotation scaled by 2", scaled, "poses"), ("bottom row not 0 0 0 1", bottom, "poses"),
                ("a reflection", mirrored, "poses"), ("1e300 translation", f64(*([1, 0, 0, 1e300, 0, 1, 0, 0, 0, 0, 1, 0,
                                                                                  0, 0, 0, 1])), "magnitudes")]
    elif name == "landmarks.axes":
        def left_handed(path, row=row):
            axes = read_blob(path, table, column, key, row, 9)
            axes[2], axes[5], axes[8] = -axes[2], -axes[5], -axes[8]
            write_blob(path, table, column, key, row, axes)
        out += [("left-handed", left_handed, "axes"), ("not orthonormal", f64(1, 0, 0, 0, 1, 0, 0, 0, 3), "axes"),
                ("all zero", f64(*[0.0] * 9), "axes")]
    elif name.endswith("hsv_histogram"):
        out += [("sums to 2", struct.pack("<256f", *([2 / 256] * 256)), "histograms"),
                ("a negative bin", struct.pack("<256f", *([-0.5] + [1.5 / 255] * 255)), "histograms"),
                ("all zero", struct.pack("<256f", *[0.0] * 256), "histograms")]
    elif name.endswith("descriptor"):
        out += [("all 255", b"\xff" * 128, "accept")]
    elif name == "patches.png":
        out += [("empty blob", b"", "patches"), ("not a PNG", b"JFIF" + bytes(200), "patches")]
    return out


def read_blob(path: Path, table: str, column: str, key: str, row: int, count: int) -> list[float]:
    connection = sqlite3.connect(path)
    try:
        blob = connection.execute(f"SELECT {column} FROM {table} WHERE {key} = ?", (row,)).fetchone()[0]
    finally:
        connection.close()
    return list(struct.unpack(f"<{count}d", blob))


def write_blob(path: Path, table: str, column: str, key: str, row: int, values: list[float]) -> None:
    relax_schema(path)
    execute(path, (f"UPDATE {table} SET {column} = ? WHERE {key} = ?", (f64(*values), row)))


def nan_inf(table: str, column: str, declared: str, null_expect: str):
    name = f"{table}.{column}"
    nan = float("nan")
    if declared == "REAL":
        stored_nan = "accept" if name in NULL_REALS else ("normals" if name.startswith("landmarks.normal")
                                                            else "types")
        # SQLite stores a NaN as NULL: the validator sees a NULL
        return [("NaN", nan, stored_nan), ("+inf", float("inf"), "finite"), ("-inf", float("-inf"), "finite")]
    if declared == "INTEGER":
        return [("NaN (stored as NULL)", nan, null_expect), ("+inf", float("inf"), "types")]
    if declared == "TEXT":
        # a build option's value is JSON text, and NaN is not JSON (Python's json reads it unless told not to)
        expect = {"cameras.model": "camera", "build_options.value": "options",
                  "landmark_changes.status": "changes"}.get(name, "accept")
        return [("the word NaN", "NaN", expect)]
    sizes = {"cameras.params": 4, "keyframes.world_from_cam": 16, "landmarks.axes": 9}
    if name in sizes:
        n = sizes[name]
        return [("NaN element", f64(*([nan] + [1.0] * (n - 1))), "finite"),
                ("inf element", f64(*([1.0] * (n - 1) + [float("inf")])), "finite")]
    if name.endswith("hsv_histogram"):
        return [("NaN bin", struct.pack("<256f", *([nan] + [1 / 255] * 255)), "finite"),
                ("inf bin", struct.pack("<256f", *([float("inf")] + [0.0] * 255)), "finite")]
    if name.endswith("descriptor"):
        return [("NaN bytes (float64 NaN pattern x16)", f64(*[nan] * 16), "accept")]
    if name == "patches.png":
        return [("NaN text", "NaN", "types")]
    return []


def meta_variants() -> list[Variant]:
    out = []

    def add(category, column, label, statements, expect):
        def damage(path: Path, statements=statements, column=column, category=category) -> None:
            relax_schema(path)
            if category in ("wrong-type", "nan-inf"):  # an integer or a real stays one (see untype)
                untype(path, "meta", column)
            execute(path, *statements)
        out.append(Variant(name=f"meta.{column}:{category}:{label}", category=category, target=f"meta.{column}",
                           damage=damage, expect=expect))

    add("null", "value", "units NULL", ["UPDATE meta SET value = NULL WHERE key = 'units'"], "meta")
    add("null", "key", "pose_convention key NULL", ["UPDATE meta SET key = NULL WHERE key = 'pose_convention'"], "meta")
    add("null", "value", "format NULL", ["UPDATE meta SET value = NULL WHERE key = 'format'"], "format")
    add("wrong-type", "value", "units integer", ["UPDATE meta SET value = 3 WHERE key = 'units'"], "meta")
    add("wrong-type", "value", "schema_version real", ["UPDATE meta SET value = 1.2 WHERE key = 'schema_version'"],
        "version")
    add("wrong-type", "key", "key blob", ["UPDATE meta SET key = x'00ff' WHERE key = 'source'"], "meta")
    add("wrong-type", "value", "tool_version blob", ["UPDATE meta SET value = x'00ff' WHERE key = 'tool_version'"],
        "meta")
    add("out-of-range", "value", "units feet", ["UPDATE meta SET value = 'feet' WHERE key = 'units'"], "meta")
    add("out-of-range", "value", "schema_version 1.x", ["UPDATE meta SET value = '1.x' WHERE key = 'schema_version'"],
        "version")
    add("out-of-range", "value", "schema_version 2.0 + user_version 2000",
        ["UPDATE meta SET value = '2.0' WHERE key = 'schema_version'", "PRAGMA user_version = 2000"], "version")
    add("out-of-range", "value", "user_version 1999", ["PRAGMA user_version = 1999"], "version")
    add("out-of-range", "value", "pixel_origin changed",
        ["UPDATE meta SET value = 'colmap' WHERE key = 'pixel_origin'"], "meta")
    add("out-of-range", "value", "format other", ["UPDATE meta SET value = 'other-map' WHERE key = 'format'"], "format")
    add("out-of-range", "value", "invalid UTF-8 source",
        ["UPDATE meta SET value = CAST(x'c328ff' AS TEXT) WHERE key = 'source'"], "text")
    add("out-of-range", "key", "meta key invalid UTF-8",
        ["INSERT INTO meta (key, value) VALUES (CAST(x'ff' AS TEXT), 'x')"], "text")
    add("nan-inf", "value", "units NaN", ["UPDATE meta SET value = 'NaN' WHERE key = 'units'"], "meta")
    add("nan-inf", "value", "schema_version inf", ["UPDATE meta SET value = 9e999 WHERE key = 'schema_version'"],
        "version")
    add("nan-inf", "key", "key inf", ["UPDATE meta SET key = 9e999 WHERE key = 'source'"], "meta")
    add("dangling", "key", "units key renamed", ["UPDATE meta SET key = 'unit' WHERE key = 'units'"], "meta")
    add("dangling", "value", "an unknown producer key", ["INSERT INTO meta (key, value) VALUES ('x-extra', 'y')"],
        "accept")
    return out


def relaxed_damage(statements: list):
    """A variant's damage: the schema's constraints dropped, then each statement (SQL text, or a (function,
    arguments...) tuple called with the path first)."""
    def damage(path: Path) -> None:
        relax_schema(path)
        for statement in statements:
            if isinstance(statement, tuple) and callable(statement[0]):
                statement[0](path, *statement[1:])
            else:
                execute(path, statement)
    return damage


def structural_variants(base: BaseMap) -> list[Variant]:
    """Whole-table damage that a hostile writer can make: the control (constraints dropped, nothing else),
    tables and columns missing, a table without its primary key, duplicate rows."""
    out = []

    def add(label, statements, expect, category="control", target=""):
        out.append(Variant(name=f"{category}:{label}", category=category, target=target,
                           damage=relaxed_damage(statements), expect=expect))

    add("constraints dropped, values intact", [], "accept")
    add("an extra unknown table", ["CREATE TABLE extra (x INTEGER)"], "accept")
    add("landmark_views dropped", ["DROP TABLE landmark_views"], "tables", "out-of-range", "landmark_views.view_id")
    add("patches.png column dropped", ["ALTER TABLE patches DROP COLUMN png"], "tables", "out-of-range", "patches.png")
    add("keyframes without primary key",
        ["CREATE TABLE k2 AS SELECT * FROM keyframes", "DROP TABLE keyframes", "ALTER TABLE k2 RENAME TO keyframes"],
        "tables", "out-of-range", "keyframes.keyframe_id")
    add("self edge", ["UPDATE landmark_edges SET landmark_b = landmark_a"], "references", "out-of-range",
        "landmark_edges.landmark_b")
    add("duplicate edge", [(drop_unique, "landmark_edges"), "INSERT INTO landmark_edges (kind, landmark_a, landmark_b, weight, offset_x, offset_y, "
                           "offset_z, offset_a_x, offset_a_y, offset_a_z, distance) SELECT kind, landmark_a, "
                           "landmark_b, weight, offset_x, offset_y, offset_z, offset_a_x, offset_a_y, offset_a_z, "
                           "distance FROM landmark_edges LIMIT 1"], "unique", "out-of-range", "landmark_edges.kind")
    ground = base.landmark_of_kind("ground")
    keyframe = base.ids["keyframes"][0]
    add("a view of the ground", [f"INSERT INTO landmark_views (landmark_id, keyframe_id, box_x0, box_y0, box_x1, "
                                 f"box_y1, num_points, bearing_x, bearing_y, bearing_z, distance) VALUES ({ground}, "
                                 f"{keyframe}, 1, 1, 5, 5, 1, 0, 0, 1, 2)"], "ground", "out-of-range",
        "landmark_views.landmark_id")
    add("empty map", [f"DELETE FROM {t}" for t in ("landmark_changes", "landmark_evidence", "landmark_walks",
                                                    "landmark_edges", "patches", "landmark_views",
                                                    "point_descriptors", "landmark_points", "landmarks", "keyframes",
                                                    "walks", "cameras")],
        "accept", "control")
    add("no landmark points", ["DELETE FROM point_descriptors", "DELETE FROM landmark_points"], "accept", "control")
    return out


# A second walk for the variants of a map of several walks (schema 1.4): its label and the SQL that adds it.
SECOND_WALK = "second"
ADD_SECOND_WALK = (f"INSERT INTO walks (walk_id, label, source, frames, component) VALUES "
                   f"((SELECT MAX(walk_id) + 1 FROM walks), '{SECOND_WALK}', '/data/{SECOND_WALK}', 40, 1)")
PREFIX_NAMES = "UPDATE keyframes SET name = (SELECT label FROM walks w WHERE w.walk_id = keyframes.walk_id) || '/' || name"
# The first keyframe that has a view, into the second walk (renamed SECOND/IMAGE)
MOVE_A_KEYFRAME = (f"UPDATE keyframes SET walk_id = (SELECT walk_id FROM walks WHERE label = '{SECOND_WALK}'), "
                   f"name = '{SECOND_WALK}/' || substr(name, instr(name, '/') + 1) "
                   "WHERE keyframe_id = (SELECT MIN(keyframe_id) FROM landmark_views)")
RECOUNT_LANDMARK_WALKS = ("DELETE FROM landmark_walks",
                          "INSERT INTO landmark_walks (landmark_id, walk_id, num_views) SELECT v.landmark_id, k.walk_id, "
                          "COUNT(*) FROM landmark_views v JOIN keyframes k USING (keyframe_id) GROUP BY 1, 2")


def walks_variants(base: BaseMap) -> list[Variant]:
    """The walks of schema 1.4 (table walks, keyframes.walk_id, table landmark_walks): labels, a second walk with
    and without LABEL/IMAGE names, landmark_walks out of step with the views, duplicates, missing parts, and the
    same file as a 1.3 file. The generic column damage (NULL, types, ranges, dangling ids) is in sql_variants."""
    out = []

    def add(label, statements, expect, category="out-of-range", target="walks.label"):
        out.append(Variant(name=f"walks:{category}:{label}", category=category, target=target,
                           damage=relaxed_damage(statements), expect=expect))

    walk = base.ids["walks"][0]
    add("a label with '/'", [f"UPDATE walks SET label = 'a/b' WHERE walk_id = {walk}"], "walks")
    add("a label 'a.b-c_9'", [f"UPDATE walks SET label = 'a.b-c_9' WHERE walk_id = {walk}"], "accept", "control")
    add("a second walk, keyframes with bare names", [ADD_SECOND_WALK], "walks", "control", "keyframes.name")
    add("a second walk, every keyframe LABEL/IMAGE", [ADD_SECOND_WALK, PREFIX_NAMES], "accept", "control",
        "keyframes.name")
    add("two walks, a name that is LABEL/ alone",
        [ADD_SECOND_WALK, PREFIX_NAMES, "UPDATE keyframes SET name = (SELECT label FROM walks w WHERE w.walk_id = "
         "keyframes.walk_id) || '/' WHERE keyframe_id = (SELECT MIN(keyframe_id) FROM keyframes)"], "walks",
        target="keyframes.name")
    add("two walks, a keyframe moved to the other walk without its name",
        [ADD_SECOND_WALK, PREFIX_NAMES, f"UPDATE keyframes SET walk_id = (SELECT walk_id FROM walks WHERE label = "
         f"'{SECOND_WALK}') WHERE keyframe_id = (SELECT MIN(keyframe_id) FROM keyframes)"], "walks",
        target="keyframes.walk_id")
    add("two walks, a keyframe with views moved, landmark_walks not updated", [ADD_SECOND_WALK, PREFIX_NAMES,
                                                                              MOVE_A_KEYFRAME],
        "walks", target="landmark_walks.walk_id")
    add("two walks, a keyframe with views moved, landmark_walks recounted",
        [ADD_SECOND_WALK, PREFIX_NAMES, MOVE_A_KEYFRAME, *RECOUNT_LANDMARK_WALKS], "accept", "control",
        "landmark_walks.walk_id")
    add("two walks, one label twice", [(drop_unique, "walks"), ADD_SECOND_WALK.replace(f"'{SECOND_WALK}',", "(SELECT "
                                                                                     "label FROM walks LIMIT 1),")],
        "unique")
    add("a landmark_walks row deleted", ["DELETE FROM landmark_walks WHERE landmark_walk_id = (SELECT "
                                         "MIN(landmark_walk_id) FROM landmark_walks)"], "walks", target="landmark_walks")
    for label, assignment in (("num_views + 1", "num_views + 1"), ("num_views 0", "0")):
        add(f"landmark_walks {label}", [f"UPDATE landmark_walks SET num_views = {assignment} WHERE landmark_walk_id = "
                                        "(SELECT MAX(landmark_walk_id) FROM landmark_walks)"], "walks",
            target="landmark_walks.num_views")
    add("a landmark_walks row for the ground", [f"INSERT INTO landmark_walks (landmark_id, walk_id, num_views) VALUES "
                                                f"({base.landmark_of_kind('ground')}, {walk}, 1)"], "walks",
        target="landmark_walks.landmark_id")
    add("a landmark_walks row for a walk without its views", [ADD_SECOND_WALK, PREFIX_NAMES,
                                                              "INSERT INTO landmark_walks (landmark_id, walk_id, "
                                                              "num_views) SELECT landmark_id, (SELECT MAX(walk_id) "
                                                              "FROM walks), 2 FROM landmark_walks LIMIT 1"],
        "walks", target="landmark_walks.walk_id")
    add("a landmark_walks row twice", [(drop_unique, "landmark_walks"),
                                       "INSERT INTO landmark_walks (landmark_id, walk_id, num_views) SELECT landmark_id, "
                                       "walk_id, num_views FROM landmark_walks LIMIT 1"], "unique",
        target="landmark_walks.landmark_id")
    add("table walks dropped", ["DROP TABLE walks"], "tables", target="walks.walk_id")
    add("table landmark_walks dropped", ["DROP TABLE landmark_walks"], "tables", target="landmark_walks")
    add("keyframes.walk_id dropped", ["DROP INDEX keyframes_by_walk", "ALTER TABLE keyframes DROP COLUMN walk_id"],
        "tables", target="keyframes.walk_id")
    as_1_3 = ["UPDATE meta SET value = '1.3' WHERE key = 'schema_version'", "PRAGMA user_version = 1003"]
    add("a 1.3 file (no walks, no landmark_walks, no keyframes.walk_id)",
        ["DROP TABLE landmark_walks", "DROP TABLE walks", "DROP INDEX keyframes_by_walk",
         "ALTER TABLE keyframes DROP COLUMN walk_id", *as_1_3], "accept", "control", "")
    add("a 1.3 file that still holds damaged walks (ignored)",
        ["UPDATE walks SET label = 'a/b'", "DELETE FROM landmark_walks", *as_1_3], "accept", "control", "")
    return out


# Two landmarks (the smallest non-ground ids) made a moved pair: statuses, partners and displacements consistent.
MOVED_PAIR = (
    "UPDATE landmark_changes SET status = 'moved', partner_id = (SELECT MAX(landmark_id) FROM (SELECT landmark_id "
    "FROM landmark_changes ORDER BY landmark_id LIMIT 2)) WHERE landmark_id = (SELECT MIN(landmark_id) FROM "
    "landmark_changes)",
    "UPDATE landmark_changes SET status = 'moved', partner_id = (SELECT MIN(landmark_id) FROM landmark_changes) "
    "WHERE landmark_id = (SELECT MAX(landmark_id) FROM (SELECT landmark_id FROM landmark_changes ORDER BY "
    "landmark_id LIMIT 2))",
    "UPDATE landmark_changes SET displacement_x = (SELECT p.center_x - l.center_x FROM landmarks l, landmarks p "
    "WHERE l.landmark_id = landmark_changes.landmark_id AND p.landmark_id = landmark_changes.partner_id), "
    "displacement_y = (SELECT p.center_y - l.center_y FROM landmarks l, landmarks p WHERE l.landmark_id = "
    "landmark_changes.landmark_id AND p.landmark_id = landmark_changes.partner_id), displacement_z = (SELECT "
    "p.center_z - l.center_z FROM landmarks l, landmarks p WHERE l.landmark_id = landmark_changes.landmark_id AND "
    "p.landmark_id = landmark_changes.partner_id) WHERE status = 'moved'",
)
FIRST_CHANGE = "(SELECT MIN(landmark_change_id) FROM landmark_changes)"
FIRST_EVIDENCE = "(SELECT MIN(landmark_evidence_id) FROM landmark_evidence)"


def changes_variants(base: BaseMap) -> list[Variant]:
    """The evidence and statuses of schema 1.5 (tables landmark_evidence and landmark_changes): found above
    expected, rows of the ground, two judgements in one file, unknown statuses, moved rows without or with a wrong
    partner or displacement, duplicates, missing tables, and the same file as a 1.4 file. The generic column damage
    (NULL, types, ranges, dangling ids) is in sql_variants."""
    out = []

    def add(label, statements, expect, category="out-of-range", target="landmark_changes.status"):
        out.append(Variant(name=f"changes:{category}:{label}", category=category, target=target,
                           damage=relaxed_damage(statements), expect=expect))

    ground = base.landmark_of_kind("ground")
    walk = base.ids["walks"][0]
    add("found = expected + 1", [f"UPDATE landmark_evidence SET found = expected + 1 WHERE landmark_evidence_id = "
                                 f"{FIRST_EVIDENCE}"], "changes", target="landmark_evidence.found")
    add("found = expected", [f"UPDATE landmark_evidence SET found = expected WHERE landmark_evidence_id = "
                             f"{FIRST_EVIDENCE}"], "accept", "control", "landmark_evidence.found")
    add("an evidence row for the ground", [f"INSERT INTO landmark_evidence (landmark_id, walk_id, expected, found) "
                                           f"VALUES ({ground}, {walk}, 3, 1)"], "changes",
        target="landmark_evidence.landmark_id")
    add("a status for the ground", [f"INSERT INTO landmark_changes (landmark_id, since_walk_id, status) VALUES "
                                    f"({ground}, {walk}, 'unknown')"], "changes", target="landmark_changes.landmark_id")
    add("status 'vanished'", [f"UPDATE landmark_changes SET status = 'vanished' WHERE landmark_change_id = "
                              f"{FIRST_CHANGE}"], "changes")
    for status in ("stable", "gone", "new"):
        add(f"status {status}", [f"UPDATE landmark_changes SET status = '{status}' WHERE landmark_change_id = "
                                 f"{FIRST_CHANGE}"], "accept", "control")
    add("moved without a partner", [f"UPDATE landmark_changes SET status = 'moved' WHERE landmark_change_id = "
                                    f"{FIRST_CHANGE}"], "changes")
    add("unknown with a partner", [*MOVED_PAIR, "UPDATE landmark_changes SET status = 'unknown' WHERE "
                                                f"landmark_change_id = {FIRST_CHANGE}"], "changes",
        target="landmark_changes.partner_id")
    add("a moved pair", list(MOVED_PAIR), "accept", "control", "landmark_changes.partner_id")
    add("a moved pair, one displacement_y NULL", [*MOVED_PAIR, "UPDATE landmark_changes SET displacement_y = NULL "
                                                               f"WHERE landmark_change_id = {FIRST_CHANGE}"],
        "changes", target="landmark_changes.displacement_y")
    add("a moved pair, a displacement 1 off", [*MOVED_PAIR, "UPDATE landmark_changes SET displacement_x = "
                                                            f"displacement_x + 1 WHERE landmark_change_id = "
                                                            f"{FIRST_CHANGE}"], "changes",
        target="landmark_changes.displacement_x")
    add("a moved pair, the displacement's sign flipped", [*MOVED_PAIR, "UPDATE landmark_changes SET displacement_x = "
                                                                       "-displacement_x, displacement_y = "
                                                                       "-displacement_y, displacement_z = "
                                                                       "-displacement_z WHERE landmark_change_id = "
                                                                       f"{FIRST_CHANGE}"], "changes",
        target="landmark_changes.displacement_x")
    add("a moved landmark its own partner", [*MOVED_PAIR, "UPDATE landmark_changes SET partner_id = landmark_id, "
                                                          "displacement_x = 0, displacement_y = 0, displacement_z = 0"],
        "changes", target="landmark_changes.partner_id")
    add("a moved partner not paired back", [*MOVED_PAIR, "UPDATE landmark_changes SET status = 'gone', partner_id = "
                                                         "NULL, displacement_x = NULL, displacement_y = NULL, "
                                                         "displacement_z = NULL WHERE landmark_change_id = "
                                                         f"{FIRST_CHANGE}"], "changes",
        target="landmark_changes.partner_id")
    add("two judgements (since_walk_id differs)",
        [ADD_SECOND_WALK, PREFIX_NAMES, "UPDATE landmark_changes SET since_walk_id = (SELECT MAX(walk_id) FROM walks) "
                                        f"WHERE landmark_change_id = {FIRST_CHANGE}"], "changes",
        target="landmark_changes.since_walk_id")
    add("a second walk judged", [ADD_SECOND_WALK, PREFIX_NAMES, "UPDATE landmark_changes SET since_walk_id = "
                                                                "(SELECT MAX(walk_id) FROM walks)"],
        "accept", "control", "landmark_changes.since_walk_id")
    add("an evidence row twice", [(drop_unique, "landmark_evidence"), "INSERT INTO landmark_evidence (landmark_id, "
                                  "walk_id, expected, found) SELECT landmark_id, walk_id, expected, found FROM "
                                  "landmark_evidence LIMIT 1"], "unique", target="landmark_evidence.landmark_id")
    add("a status row twice", [(drop_unique, "landmark_changes"), "INSERT INTO landmark_changes (landmark_id, "
                               "since_walk_id, status) SELECT landmark_id, since_walk_id, status FROM "
                               "landmark_changes LIMIT 1"], "unique", target="landmark_changes.landmark_id")
    add("no evidence, no statuses", ["DELETE FROM landmark_evidence", "DELETE FROM landmark_changes"], "accept",
        "control", "")
    add("table landmark_evidence dropped", ["DROP TABLE landmark_evidence"], "tables",
        target="landmark_evidence.landmark_evidence_id")
    add("table landmark_changes dropped", ["DROP TABLE landmark_changes"], "tables",
        target="landmark_changes.landmark_change_id")
    as_1_4 = ["UPDATE meta SET value = '1.4' WHERE key = 'schema_version'", "PRAGMA user_version = 1004"]
    add("a 1.4 file (no evidence, no statuses)", ["DROP TABLE landmark_changes", "DROP TABLE landmark_evidence",
                                                  *as_1_4], "accept", "control", "")
    add("a 1.4 file that still holds damaged evidence and statuses (ignored)",
        ["UPDATE landmark_evidence SET found = expected + 5", "UPDATE landmark_changes SET status = 'vanished'",
         *as_1_4], "accept", "control", "")
    return out


def options_variants() -> list[Variant]:
    """Hostile values in the table build_options (schema 1.3): what a reader takes into its detector and SIFT."""
    out = []

    def add(label, damage, expect, category="out-of-range"):
        out.append(Variant(name=f"build_options.value:{category}:{label}", category=category,
                           target="build_options.value", damage=damage, expect=expect))

    def set_option(section: str, name: str, value: str) -> Callable[[Path], None]:
        def damage(path: Path) -> None:
            relax_schema(path)
            execute(path, ("UPDATE build_options SET value = ? WHERE section = ? AND name = ?", (value, section, name)))
        return damage

    for label, text in (("not JSON", "{"), ("a JSON list", "[1, 2]"), ("a JSON object", '{"a": 1}'), ("null", "null"),
                        ("Infinity", "Infinity"), ("-Infinity", "-Infinity"), ("1e999 (inf as a float)", "1e999"),
                        ("a 5000-digit integer", "9" * 5000), ("nested 400 deep", "[" * 400 + "]" * 400),
                        ("a 2000-character string", '"' + "x" * 2000 + '"'), ("1e300", "1e300"),
                        ("an integer beyond 1e9", str(10**12))):
        add(label, set_option("detector", "min_cluster_cells", text), "options")
    for section, name, text, expect in (
            ("detector", "fast_threshold", "300", "options"), ("detector", "fast_threshold", '"30"', "options"),
            ("detector", "fast_threshold", "30.5", "options"), ("detector", "fast_threshold", "true", "options"),
            ("detector", "fast_threshold", "-1", "options"), ("detector", "fast_threshold", "31", "accept"),
            ("detector", "lk_window", "4", "options"), ("detector", "lk_window", "1001", "options"),
            ("detector", "fast_type", '"12_16"', "options"), ("detector", "fast_type", "10", "options"),
            ("detector", "saliency_threshold", "1", "options"), ("detector", "saliency_threshold", "0", "accept"),
            ("detector", "pyramid_min_size", "100000", "options"), ("detector", "cluster_merge", "1", "options"),
            ("detector", "pyramid_sigma", "1", "accept"),  # an integer where a float is recorded
            ("features", "sift_peak_threshold", "0", "options"), ("features", "max_num_features", "0", "options"),
            ("features", "max_num_features", "100000000", "options"), ("features", "max_num_features", "64", "accept"),
            ("patches", "patch_ncc_size", "1", "options"), ("patches", "patch_ncc_min", "0", "options"),
            ("patches", "patch_linkage", '"ward"', "options")):
        add(f"{section}.{name} = {text}", set_option(section, name, text), expect)
    # what a reader must tolerate: names and sections it does not know, and options or sections a map lacks
    add("an unknown option", lambda path: execute(
        path, "INSERT INTO build_options (section, name, value) VALUES ('detector', 'new_option', '1')"), "accept",
        "control")
    add("an unknown section", lambda path: execute(
        path, "INSERT INTO build_options (section, name, value) VALUES ('planner', 'speed', '\"fast\"')"), "accept",
        "control")
    add("the detector section deleted", lambda path: execute(path, "DELETE FROM build_options WHERE section = "
                                                                   "'detector'"), "accept", "control")
    add("every option deleted", lambda path: execute(path, "DELETE FROM build_options"), "accept", "control")
    add("table dropped", lambda path: execute(path, "DROP TABLE build_options"), "tables", "control")

    def older_minor(path: Path) -> None:  # a 1.2 file: no table, and none expected
        execute(path, "DROP TABLE build_options", "UPDATE meta SET value = '1.2' WHERE key = 'schema_version'",
                "PRAGMA user_version = 1002")
    add("a 1.2 file without the table", older_minor, "accept", "control")

    def every_detector_option_at_its_top(path: Path) -> None:
        for spec in schema.BUILD_OPTIONS:
            if spec.section == "detector" and spec.kind in ("int", "float"):
                top = spec.high - (1e-6 if spec.high_open else 0)
                top = int(top) - (1 if spec.odd and int(top) % 2 == 0 else 0) if spec.kind == "int" else top
                set_option("detector", spec.name, json.dumps(top))(path)
    add("every detector number at the top of its range", every_detector_option_at_its_top, "accept", "extreme")
    return out


def extreme_variants(base: BaseMap) -> list[Variant]:
    """Valid maps at the edges of the rules: every reader must cope (GLB's float32, the frusta, the report's
    figures, localization's geometry)."""
    out = []
    camera = base.ids["cameras"][0]
    keyframe = base.ids["keyframes"][0]
    planar = base.landmark_of_kind("planar")
    point = base.ids["landmark_points"][0]

    def add(label, damage):
        out.append(Variant(name=f"extreme:{label}", category="extreme", target="", damage=damage, expect="accept"))

    add("focal length 1e-300", update("cameras", "params", f64(1e-300, 1e-300, 270.0, 170.0), camera, "camera_id"))
    add("focal length 1e9", update("cameras", "params", f64(1e9, 1e9, 270.0, 170.0), camera, "camera_id"))
    add("camera 2^31-1 pixels wide", update("cameras", "width", 2**31 - 1, camera, "camera_id"))
    add("a keyframe 1e9 away", lambda path: write_blob(path, "keyframes", "world_from_cam", "keyframe_id", keyframe, [
        *read_blob(path, "keyframes", "world_from_cam", "keyframe_id", keyframe, 16)[:3], 1e9,
        *read_blob(path, "keyframes", "world_from_cam", "keyframe_id", keyframe, 16)[4:]]))
    add("a landmark centre at 1e9", update_sql("landmarks", "center_x = 1e9, center_y = -1e9", planar, "landmark_id"))
    add("a landmark 1e9 big", update_sql("landmarks", "extent_x = 1e9, extent_y = 1e9, extent_z = 1e9, size = 1e9",
                                         planar, "landmark_id"))
    add("a zero-size landmark", update_sql("landmarks", "extent_x = 0, extent_y = 0, extent_z = 0, size = 0", planar,
                                           "landmark_id"))
    add("a point at 1e9", update_sql("landmark_points", "x = 1e9, y = 1e9, z = -1e9", point, "point_id"))
    add("all points at one place", lambda path: execute(path, "UPDATE landmark_points SET x = 1, y = 2, z = 3"))

    def renumber(path: Path, new: int = 2**31 - 1) -> None:  # a landmark id at the top of the range, everywhere
        execute(path, *[(f"UPDATE {r.table} SET {r.column} = ? WHERE {r.column} = ?", (new, planar))
                        for r in schema.REFERENCES if r.parent == "landmarks"],
                ("UPDATE landmarks SET landmark_id = ? WHERE landmark_id = ?", (new, planar)))
    add("a landmark id of 2^31-1", renumber)
    return out


def png_variants(base: BaseMap) -> list[Variant]:
    patch_id = sorted(base.patch_png)[0]
    original = base.patch_png[patch_id]
    out = []

    def add(label, png, expect, set_size=True):
        out.append(Variant(name=f"patches.png:png:{label}", category="png", target="patches.png",
                           damage=set_png(patch_id, png, set_size=set_size), expect=expect))

    bomb_partial = png_bomb(30000, 30000, rows=40)
    add("bomb 30000x30000 complete (2.7 MB, 2.7 GB decoded)", png_bomb(30000, 30000), "patches")
    add("bomb 30000x30000 cut short (a few kB, the row says 30000)", bomb_partial, "patches")
    add("bomb 30000x30000, row size left as it was", bomb_partial, "patches", set_size=False)
    add("bomb 8000x8000 complete", png_bomb(8000, 8000), "patches")
    add("bomb 4097x1 just over the side limit", png_bomb(4097, 1), "patches")
    add("4096x2 at the side limit", png_bomb(4096, 2), "accept")
    # a header within the limits whose data inflates far beyond it: 64x64 that decompresses to 200 MB
    compressor = zlib.compressobj(9)
    inflating = b"".join(compressor.compress(b"\x00" * 1_000_000) for _ in range(200)) + compressor.flush()
    add("64x64 header, 200 MB of data", png_file(64, 64, inflating), "patches")
    add("garbage after the signature", b"\x89PNG\r\n\x1a\n" + bytes(random.Random(1).randrange(256) for _ in range(500)),
        "patches")
    add("random bytes", bytes(random.Random(2).randrange(256) for _ in range(800)), "patches", set_size=False)
    add("truncated to half", original[: len(original) // 2], "patches")
    add("truncated to 30 bytes", original[:30], "patches")
    flipped = bytearray(original)
    flipped[len(flipped) // 2] ^= 0xFF
    add("one byte flipped in its data (CRC)", bytes(flipped), "patches")
    add("IHDR width 0", png_file(0, 8, zlib.compress(b"")), "patches")
    add("16-bit", png_file(8, 8, zlib.compress(b"\x00" * (8 * 49)), bit_depth=16), "patches")
    add("grey (colour type 0)", valid_png(8, 8, colour_type=0), "patches")
    add("RGBA (colour type 6)", valid_png(8, 8, colour_type=6), "patches")
    add("bad filter byte", png_file(4, 4, zlib.compress(b"".join(b"\x07" + b"\x00" * 12 for _ in range(4)))),
        "patches")
    add("no IEND", original[: original.rfind(b"IEND") - 4], "patches")
    add("another valid 8x8 RGB PNG", valid_png(8, 8, seed=3), "accept")
    add("a JPEG", (SAMPLE / "images" / "00003.jpg").read_bytes()[:3000], "patches", set_size=False)
    add("empty", b"", "patches", set_size=False)
    return out


def file_variants(base_map: Path, rng: random.Random) -> list[Variant]:
    data = base_map.read_bytes()
    page = int.from_bytes(data[16:18], "big")
    out = []

    def truncate(n: int) -> Callable[[Path], None]:
        def damage(path: Path) -> None:
            path.write_bytes(data[:n])
        return damage

    offsets = {0, 1, 15, 16, 50, 99, 100, 101, 512, page - 1, page, page + 1, 2 * page, len(data) - 1,
               len(data) - page, len(data) - page - 1}
    offsets |= {k * page for k in range(3, len(data) // page, max(1, len(data) // page // 16))}
    while len(offsets) < 50:
        offsets.add(rng.randrange(1, len(data)))
    for n in sorted(offsets):
        out.append(Variant(name=f"truncate:{n}", category="truncate", target="", damage=truncate(n), expect="file"))

    def flip(positions: list[int], xor: int) -> Callable[[Path], None]:
        def damage(path: Path) -> None:
            mutable = bytearray(data)
            for p in positions:
                mutable[p] ^= xor
            path.write_bytes(bytes(mutable))
        return damage

    def overwrite_root_page(table: str) -> Callable[[Path], None]:
        def damage(path: Path) -> None:
            connection = sqlite3.connect(path)
            root = connection.execute("SELECT rootpage FROM sqlite_master WHERE name = ?", (table,)).fetchone()[0]
            connection.close()
            mutable = bytearray(data)
            mutable[(root - 1) * page:root * page] = random.Random(root).randbytes(page)
            path.write_bytes(bytes(mutable))
        return damage

    for table in ("landmark_points", "patches", "keyframes"):
        out.append(Variant(name=f"byteflip:root page of {table} overwritten", category="byteflip", target="",
                           damage=overwrite_root_page(table), expect="integrity"))
    header_fields = [0, 5, 16, 17, 18, 19, 21, 24, 28, 31, 40, 44, 48, 52, 56, 60, 63, 92, 96]
    for p in header_fields:
        out.append(Variant(name=f"byteflip:header:{p}", category="byteflip", target="", damage=flip([p], 0xFF)))
    for _ in range(60):
        p = rng.randrange(100, len(data))
        xor = rng.choice([0x01, 0x80, 0xFF, rng.randrange(1, 256)])
        out.append(Variant(name=f"byteflip:{p}^{xor:#04x}", category="byteflip", target="", damage=flip([p], xor)))
    for _ in range(10):
        positions = sorted(rng.sample(range(100, len(data)), 8))
        out.append(Variant(name=f"byteflip:8 bytes from {positions[0]}", category="byteflip", target="",
                           damage=flip(positions, 0xFF)))
    return out


def make_variants(base_map: Path, seed: int = 0) -> list[Variant]:
    rng = random.Random(seed)
    base = BaseMap.read(base_map)
    variants = (file_variants(base_map, rng) + sql_variants(base, rng) + png_variants(base) + extreme_variants(base)
                + options_variants() + walks_variants(base) + changes_variants(base))
    names = Counter(v.name for v in variants)
    for v in variants:  # unique names (two out-of-range labels may coincide)
        if names[v.name] > 1:
            names[v.name] -= 1
            v.name = f"{v.name}#{names[v.name]}"
    return variants


# ------------------------------------------------------------------------------------------- fork server


def serve() -> None:
    """Read one JSON case per line from stdin, run it in a forked child, answer one JSON line on stdout."""
    import matplotlib

    matplotlib.use("Agg")
    import export.convert  # noqa: F401
    import export.glb  # noqa: F401
    import export.report  # noqa: F401
    import mapper.evaluate  # noqa: F401
    import mapper.localize  # noqa: F401
    import mapper.sfm  # noqa: F401
    from mapper.cli import main as cli_main

    protocol = sys.stdout
    sys.stdout = sys.stderr  # nothing the imports or the children print may reach the protocol stream
    protocol.write(json.dumps({"ready": True, "maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024})
                   + "\n")
    protocol.flush()
    for line in sys.stdin:
        case = json.loads(line)
        protocol.write(json.dumps(run_forked(case, cli_main)) + "\n")
        protocol.flush()


def vm_size_bytes() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmSize:"):
            return int(line.split()[1]) * 1024
    return 0


def run_forked(case: dict, cli_main) -> dict:
    stdout_path, stderr_path = case["stdout"], case["stderr"]
    sys.stderr.flush()
    start = time.monotonic()
    pid = os.fork()
    if pid == 0:
        code = 70
        try:
            out = os.open(stdout_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
            err = os.open(stderr_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
            os.dup2(out, 1)
            os.dup2(err, 2)
            sys.stdout = os.fdopen(1, "w", closefd=False)
            sys.stderr = os.fdopen(2, "w", closefd=False)
            # A guard for the machine, well above the 1 GB the test allows: a bomb fails here, it does not swap.
            limit = vm_size_bytes() + 4 * 2**30
            resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
            signal.alarm(case.get("timeout", CASE_TIMEOUT_S))
            os.chdir(case["cwd"])
            code = child_main(case["argv"], cli_main)
        except BaseException:  # noqa: B036 - the child reports everything and exits
            import traceback

            traceback.print_exc()
            code = 70
        finally:
            try:
                sys.stdout.flush()
                sys.stderr.flush()
            finally:
                os._exit(code)
    _, status, usage = os.wait4(pid, 0)
    result = {"seconds": time.monotonic() - start, "maxrss_mb": usage.ru_maxrss / 1024}
    if os.WIFSIGNALED(status):
        result.update(code=None, signal=os.WTERMSIG(status))
    else:
        result.update(code=os.WEXITSTATUS(status), signal=None)
    return result


def child_main(argv: list[str], cli_main) -> int:
    import traceback

    if argv[0] == "<read_map>":
        from export.errors import MapFileError
        from export.topomap import read_map

        try:
            read_map(argv[1])
            return 0
        except MapFileError as error:
            print(f"error: {error}", file=sys.stderr)
            return 1
        except BaseException:  # noqa: B036
            traceback.print_exc()
            return 70
    try:
        cli_main.main(args=argv, prog_name="lmap", standalone_mode=True)
        return 0
    except SystemExit as exit_:
        if exit_.code is None:
            return 0
        if isinstance(exit_.code, int):
            return exit_.code
        print(exit_.code, file=sys.stderr)
        return 1
    except BaseException:  # noqa: B036
        traceback.print_exc()
        return 70


class ForkServer:
    def __init__(self) -> None:
        env = {**os.environ, "PYTHONPATH": str(ROOT), "MPLBACKEND": "Agg"}
        self.process = subprocess.Popen([sys.executable, "-m", "tests.mapfuzz", "--serve"], cwd=ROOT, env=env,
                                        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)
        ready = json.loads(self.process.stdout.readline() or "{}")
        if not ready.get("ready"):
            raise RuntimeError("the fuzz fork server did not start")
        self.baseline_mb = ready["maxrss_mb"]

    def run(self, argv: list[str], cwd: Path, stdout: Path, stderr: Path) -> dict:
        self.process.stdin.write(json.dumps({"argv": argv, "cwd": str(cwd), "stdout": str(stdout),
                                             "stderr": str(stderr)}) + "\n")
        self.process.stdin.flush()
        line = self.process.stdout.readline()
        if not line:
            raise RuntimeError("the fuzz fork server died")
        result = json.loads(line)
        result["stdout"] = stdout.read_text(errors="replace")
        result["stderr"] = stderr.read_text(errors="replace")
        return result

    def close(self) -> None:
        if self.process.poll() is None:
            self.process.stdin.close()
            self.process.wait(timeout=60)


# ----------------------------------------------------------------------------------------- classification


def classify(result: dict, rules: list[str]) -> tuple[str, str]:
    """("ok" | "refused" | "failure", the rule or the reason)."""
    text = result["stdout"] + result["stderr"]
    if result["signal"] is not None:
        what = "timeout" if result["signal"] == signal.SIGALRM else f"killed by signal {result['signal']}"
        return "failure", what
    if result["maxrss_mb"] > MAX_RSS_MB:
        return "failure", f"peak RSS {result['maxrss_mb']:.0f} MB"
    if "Traceback" in text:
        last = [line for line in result["stderr"].splitlines() if line.strip()][-1:] or ["?"]
        return "failure", f"traceback: {last[0][:160]}"
    if result["code"] == 0:
        return "ok", ""
    lines = [line for line in result["stderr"].splitlines() if line.strip()]
    if result["code"] != 1:
        return "failure", f"exit {result['code']}: {' | '.join(lines)[:160]}"
    if len(lines) != 1 or not lines[0].startswith("error: "):
        return "failure", f"{len(lines)} lines: {' | '.join(lines)[:200]}"
    match = re.search(r"\(rule: ([a-z][a-z -]*)\)$", lines[0])
    if not match:
        return "failure", f"no rule named: {lines[0][:200]}"
    if match.group(1) not in rules:
        return "failure", f"rule {match.group(1)!r} is not in docs/map-format.md: {lines[0][:160]}"
    return "refused", match.group(1)


@dataclass
class Outcome:
    variant: Variant
    outcome: str  # refused, accepted, failure
    rule: str  # the refusing rule (refused) or the reason (failure)
    runs: dict[str, dict]
    max_rss_mb: float


class FuzzRunner:
    """Runs the commands on variants of a base build folder (``lmap build`` output with its map.lmap)."""

    def __init__(self, base_build: Path, work: Path, commands: dict[str, list[str]] | None = None) -> None:
        self.base = base_build
        self.work = work
        self.commands = commands or COMMANDS
        self.rules = rules_of_the_document()
        self.server = ForkServer()
        self.work.mkdir(parents=True, exist_ok=True)
        self.query = SAMPLE / "images" / QUERY_NAME
        self.gt = SAMPLE / "poses.txt"
        self.results = self.work / "intact-results.jsonl"
        intact = self.run_command("localize", self.base / "map.lmap", self.base, self.work / "intact")
        if intact["code"] != 0 or not Path(intact["out"], "results.jsonl").is_file():
            raise RuntimeError(f"localize on the intact map failed: {intact['stderr'][-2000:]}")
        shutil.copy(Path(intact["out"], "results.jsonl"), self.results)

    def close(self) -> None:
        self.server.close()

    def run_command(self, name: str, map_path: Path, folder: Path, scratch: Path) -> dict:
        scratch.mkdir(parents=True, exist_ok=True)
        values = {"map": map_path, "dir": folder, "query": self.query, "results": self.results, "gt": self.gt,
                  "out": scratch}
        argv = [part.format(**values) for part in self.commands[name]]
        result = self.server.run(argv, scratch, scratch / f"{name}.out", scratch / f"{name}.err")
        result["out"] = str(scratch)
        return result

    def variant_folder(self, variant: Variant) -> Path:
        """A build folder that holds the damaged map: links to every other file of the base build."""
        folder = self.work / "variant"
        if folder.exists():
            shutil.rmtree(folder)
        folder.mkdir()
        for entry in self.base.iterdir():
            if entry.name not in ("map.lmap", "report.html"):
                (folder / entry.name).symlink_to(entry)
        shutil.copy(self.base / "map.lmap", folder / "map.lmap")
        variant.damage(folder / "map.lmap")
        return folder

    def run_variant(self, variant: Variant) -> Outcome:
        folder = self.variant_folder(variant)
        runs = {}
        for name in self.commands:
            result = self.run_command(name, folder / "map.lmap", folder, self.work / "scratch" / name)
            result["class"], result["detail"] = classify(result, self.rules)
            declines = DECLINES.get(name, ())
            if result["class"] == "failure" and result["code"] == 1 and result["detail"].startswith("no rule named") \
                    and any(words in result["detail"] for words in declines):
                result["class"], result["detail"] = "ok", "declined: " + result["detail"][len("no rule named: "):]
            runs[name] = result
        classes = {r["class"] for r in runs.values()}
        max_rss = max(r["maxrss_mb"] for r in runs.values())
        if classes == {"ok"}:
            outcome, rule = "accepted", ""
        elif classes == {"refused"} and len({r["detail"] for r in runs.values()}) == 1:
            outcome, rule = "refused", next(iter(runs.values()))["detail"]
        else:
            outcome = "failure"
            bad = [f"{n}: {r['class']} {r['detail']}" for n, r in runs.items() if r["class"] != "refused"
                   or len({x['detail'] for x in runs.values()}) > 1]
            rule = "; ".join(bad)[:600]
        if outcome != "failure" and variant.expect is not None:
            got = "accept" if outcome == "accepted" else rule
            if got != variant.expect:
                outcome, rule = "failure", f"expected {variant.expect}, got {got}: " + (
                    next(iter(runs.values()))["stderr"].strip()[:300])
        return Outcome(variant=variant, outcome=outcome, rule=rule, runs=runs, max_rss_mb=max_rss)


def summary_table(outcomes: list[Outcome]) -> str:
    counts: dict[str, Counter] = defaultdict(Counter)
    for o in outcomes:
        counts[o.variant.category][o.outcome] += 1
    lines = [f"{'category':<14} {'refused':>8} {'accepted':>9} {'failure':>8} {'total':>6}"]
    total = Counter()
    for category in sorted(counts):
        c = counts[category]
        total.update(c)
        lines.append(f"{category:<14} {c['refused']:>8} {c['accepted']:>9} {c['failure']:>8} {sum(c.values()):>6}")
    lines.append(f"{'all':<14} {total['refused']:>8} {total['accepted']:>9} {total['failure']:>8} "
                 f"{sum(total.values()):>6}")
    rules = Counter(o.rule for o in outcomes if o.outcome == "refused")
    lines.append("refused by rule: " + ", ".join(f"{r} {n}" for r, n in sorted(rules.items())))
    peak = max((o.max_rss_mb for o in outcomes), default=0.0)
    lines.append(f"peak RSS of any run: {peak:.0f} MB")
    return "\n".join(lines)


def build_base(out: Path) -> Path:
    """The base build: the sample's frames 0:14 (every table has rows: planar, compact and ground landmarks)."""
    if (out / "map.lmap").is_file():
        return out
    command = [str(Path(sys.executable).with_name("lmap")), "build", str(SAMPLE / "images"), "--calibration",
               str(SAMPLE / "K.txt"), "--frames", "0:14", "--align-to", str(SAMPLE / "poses.txt"), "-o", str(out),
               "--quiet"]
    subprocess.run(command, check=True, capture_output=True, text=True)
    return out


def main_cli(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Run the map fuzz set and print counts per category and outcome.")
    parser.add_argument("--serve", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--work", type=Path, default=Path("/tmp/mapfuzz"), help="scratch folder (kept)")
    parser.add_argument("--sample", type=int, default=0, help="run a seeded sample of this many variants (0 = all)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--only", default="", help="run only variants whose name contains this")
    parser.add_argument("--json", type=Path, default=None, help="write every outcome here")
    args = parser.parse_args(argv)
    if args.serve:
        serve()
        return 0
    base = build_base(args.work / "base")
    variants = [v for v in make_variants(base / "map.lmap", args.seed) if args.only in v.name]
    if args.sample:
        variants = random.Random(args.seed).sample(variants, min(args.sample, len(variants)))
    runner = FuzzRunner(base, args.work / "runs")
    outcomes = []
    start = time.monotonic()
    try:
        for i, variant in enumerate(variants):
            outcome = runner.run_variant(variant)
            outcomes.append(outcome)
            if outcome.outcome == "failure":
                print(f"FAILURE {variant.name}: {outcome.rule}", flush=True)
            if (i + 1) % 25 == 0:
                print(f"... {i + 1}/{len(variants)} variants, {time.monotonic() - start:.0f} s", flush=True)
    finally:
        runner.close()
    print(summary_table(outcomes))
    print(f"{len(variants)} variants x {len(COMMANDS)} commands in {time.monotonic() - start:.0f} s; "
          f"the fork server itself {runner.server.baseline_mb:.0f} MB")
    if args.json:
        args.json.write_text(json.dumps([{"name": o.variant.name, "category": o.variant.category,
                                          "target": o.variant.target, "expect": o.variant.expect,
                                          "outcome": o.outcome, "rule": o.rule, "max_rss_mb": o.max_rss_mb,
                                          "runs": {n: {k: r[k] for k in ("class", "detail", "code", "maxrss_mb",
                                                                         "seconds")}
                                                   for n, r in o.runs.items()}} for o in outcomes], indent=1))
    return 1 if any(o.outcome == "failure" for o in outcomes) else 0


if __name__ == "__main__":
    sys.exit(main_cli())
