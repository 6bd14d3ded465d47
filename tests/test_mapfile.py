"""The map file (export.topomap): round trip, the committed golden map, versioning, damaged files, the
validator's checks, the writer's refusals, and a writer killed mid-write."""

from __future__ import annotations

import os
import re
import shutil
import signal
import sqlite3
import stat
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from export import schema
from export.errors import MapFileError, MapFormatError, MapVersionError
from export.topomap import open_map, read_map, validate_map, write_map
from mapper.cli import main
from tests.make_golden import BLUE_BIN, GOLDEN, RED_BIN, build_golden_map, descriptor_of
from tests.mapdata import assert_maps_equal, make_landmark_map

ROOT = Path(__file__).resolve().parents[1]


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def assert_user_error(result, *fragments: str) -> str:
    """Exit 1, one ``error:`` line naming the problem, no traceback."""
    assert result.exit_code == 1, result.output
    assert isinstance(result.exception, SystemExit), repr(result.exception)
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), result.output
    assert "Traceback" not in result.output
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    return lines[0]


@pytest.fixture()
def map_path(tmp_path) -> Path:
    path = tmp_path / "map.lmap"
    write_map(make_landmark_map(seed=3), path)
    return path


def execute(path: Path, *statements: str) -> None:
    connection = sqlite3.connect(path)
    try:
        for statement in statements:
            connection.execute(statement)
        connection.commit()
    finally:
        connection.close()


# ----------------------------------------------------------------------------------------------- round trip


def test_round_trip_field_by_field(tmp_path):
    original = make_landmark_map(seed=1)
    path = tmp_path / "site" / "map.lmap"
    summary = write_map(original, path)
    back = read_map(path)
    assert_maps_equal(back, original)
    # The PNG bytes come back byte for byte and still decode to the same image.
    for patch, source in zip(back.patches, original.patches):
        assert patch.png == source.png
        np.testing.assert_array_equal(cv2.imdecode(np.frombuffer(patch.png, np.uint8), cv2.IMREAD_COLOR),
                                      cv2.imdecode(np.frombuffer(source.png, np.uint8), cv2.IMREAD_COLOR))
    assert (summary.n_landmarks, summary.n_keyframes, summary.n_points, summary.n_views, summary.n_patches,
            summary.n_edges) == (len(original.landmarks), len(original.keyframes), len(original.points),
                                 len(original.views), len(original.patches), len(original.edges))
    assert summary.bytes == path.stat().st_size
    assert [p.name for p in path.parent.iterdir()] == ["map.lmap"]  # no temporary left behind
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask


def test_round_trip_of_an_empty_and_an_unscaled_map(tmp_path):
    empty = replace(make_landmark_map(n_landmarks=0, seed=2), units="unscaled", meta={})
    assert not empty.landmarks and not empty.points and not empty.edges
    write_map(empty, tmp_path / "empty.lmap", tool_version="9.9.9")
    back = read_map(tmp_path / "empty.lmap")
    assert back.units == "unscaled" and back.meta == {"tool_version": "9.9.9"}
    back.meta = {}
    assert_maps_equal(back, empty)
    validate_map(tmp_path / "empty.lmap")


def test_reader_lists_and_point_arrays(map_path):
    original = make_landmark_map(seed=3)
    with open_map(map_path) as reader:
        arrays = reader.point_arrays()
        landmark = original.landmarks[2]
        own_points = reader.points(landmark.landmark_id)
        own_patches = reader.patches(landmark.landmark_id)
    assert arrays.descriptors.shape == (len(original.points), 128) and arrays.descriptors.dtype == np.uint8
    by_id = {p.point_id: p for p in original.points}
    for i, point_id in enumerate(arrays.point_ids):
        np.testing.assert_array_equal(arrays.descriptors[i], by_id[point_id].descriptor)
        np.testing.assert_array_equal(arrays.xyz[i], by_id[point_id].xyz)
        assert arrays.landmark_ids[i] == by_id[point_id].landmark_id
    assert [p.point_id for p in own_points] == sorted(landmark.point_ids)
    assert {p.patch_id for p in own_patches} == {p.patch_id for p in original.patches
                                                if p.landmark_id == landmark.landmark_id}


def test_reading_needs_no_pycolmap_and_no_mapper(map_path):
    code = ("import sys; from export.topomap import read_map, validate_map; "
            f"m = read_map({str(map_path)!r}); validate_map({str(map_path)!r}); "
            "bad = [n for n in ('pycolmap', 'mapper', 'cv2', 'open3d') if n in sys.modules]; "
            "print(len(m.landmarks), bad)")
    result = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == ["5", "[]"]


# ------------------------------------------------------------------------------------------------- golden


def test_golden_map_reads_with_known_values():
    """The committed schema-1.0 file, read by the current code: literal values from tests/make_golden.py."""
    assert GOLDEN.is_file(), "tests/data/golden_v1.lmap is committed; regenerate with tests/make_golden.py"
    connection = sqlite3.connect(GOLDEN)
    assert connection.execute("PRAGMA user_version").fetchone()[0] == 1000
    connection.close()
    golden = read_map(GOLDEN)
    assert golden.units == "metres" and golden.meta == {"tool_version": "0.1.0", "source": "tests/make_golden.py"}
    camera = golden.cameras[0]
    assert (camera.model, camera.width, camera.height) == ("PINHOLE", 640, 480)
    np.testing.assert_array_equal(camera.params, [500.0, 500.0, 320.5, 240.5])
    assert [k.name for k in golden.keyframes] == ["00000.png", "00001.png", "00002.png"]
    assert [k.timestamp for k in golden.keyframes] == [0.0, 0.5, None]
    np.testing.assert_array_equal(golden.keyframes[2].world_from_cam[:3, 3], [1.0, 0.0, 0.0])
    poster, crate = golden.landmarks
    assert (poster.landmark_id, poster.kind, poster.colour_name, poster.num_views) == (1, "planar", "red", 3)
    np.testing.assert_array_equal(poster.center, [0.5, 0.0, 3.0])
    np.testing.assert_array_equal(poster.normal, [0.0, 0.0, -1.0])
    np.testing.assert_array_equal(poster.extent, [1.0, 0.6, 0.0])
    assert poster.keyframe_ids == [1, 2, 3] and poster.point_ids == [11, 12, 13]
    assert np.argmax(poster.hsv_histogram) == RED_BIN and poster.hsv_histogram.dtype == np.float32
    assert (crate.kind, crate.normal, crate.size, crate.keyframe_ids) == ("compact", None, 0.8, [2, 3])
    np.testing.assert_array_equal(crate.axes[:, 0], [0.0, 1.0, 0.0])  # first box axis along +y
    assert np.argmax(crate.hsv_histogram) == BLUE_BIN
    point_21 = next(p for p in golden.points if p.point_id == 21)
    np.testing.assert_array_equal(point_21.descriptor, descriptor_of(21))
    assert point_21.descriptor[0] == 21 and point_21.rgb.tolist() == [10, 10, 200]
    middle = golden.views[1]  # the poster seen straight ahead from the middle keyframe
    assert (middle.landmark_id, middle.keyframe_id, middle.box) == (1, 2, (140.0, 150.0, 340.0, 250.0))
    np.testing.assert_allclose(middle.bearing_cam, [0.0, 0.0, 1.0])
    assert middle.distance == pytest.approx(3.0)
    assert golden.views[0].distance == pytest.approx(np.sqrt(0.5**2 + 3.0**2))
    red = cv2.imdecode(np.frombuffer(golden.patches[0].png, np.uint8), cv2.IMREAD_COLOR)
    assert red.shape == (6, 8, 3) and red[0, 0].tolist() == [0, 0, 255]
    assert [(e.kind, e.landmark_a, e.landmark_b, e.weight, e.distance) for e in golden.edges] == [
        ("covisibility", 1, 2, 2.0, 1.5), ("route", 1, 2, 1.0, 1.5)]
    np.testing.assert_array_equal(golden.edges[0].offset, [1.0, 0.5, -1.0])
    assert_maps_equal(golden, build_golden_map(), exact=False)
    summary = validate_map(GOLDEN)
    assert (summary.n_landmarks, summary.n_points, summary.n_views, summary.n_edges) == (2, 5, 5, 2)


# ----------------------------------------------------------------------------------------------- versions


def test_version_is_stored_twice_with_the_conventions(map_path):
    connection = sqlite3.connect(map_path)
    user_version = connection.execute("PRAGMA user_version").fetchone()[0]
    meta = dict(connection.execute("SELECT key, value FROM meta"))
    connection.close()
    assert user_version == schema.SCHEMA_MAJOR * 1000 + schema.SCHEMA_MINOR
    assert meta["format"] == "landmark-map" and meta["schema_version"] == schema.SCHEMA_VERSION
    assert meta["pose_convention"] == "world_from_cam" and meta["units"] == "metres"
    assert meta["byte_order"] == "little" and meta["hsv_histogram_bins"] == "16,4,4"
    assert re.match(r"^opencv", meta["pixel_origin"]) and meta["tool_version"] == "0.1.0"


def set_version(path: Path, major: int, minor: int) -> None:
    execute(path, f"UPDATE meta SET value = '{major}.{minor}' WHERE key = 'schema_version'",
            f"PRAGMA user_version = {major * 1000 + minor}")


def test_a_newer_minor_version_is_read_and_its_additions_ignored(map_path):
    original = read_map(map_path)
    set_version(map_path, 1, 7)
    execute(map_path, "ALTER TABLE landmarks ADD COLUMN semantic_label TEXT",
            "CREATE TABLE landmark_labels (landmark_id INTEGER, label TEXT)",
            "INSERT INTO meta (key, value) VALUES ('labeller', 'v2')")
    back = read_map(map_path)
    assert back.meta.pop("labeller") == "v2"
    assert_maps_equal(back, original)
    assert validate_map(map_path).schema_version == "1.7"


def test_an_unknown_major_version_is_refused(map_path):
    set_version(map_path, 2, 0)
    with pytest.raises(MapVersionError, match=r"schema version 2\.0 is not supported.*major version 1"):
        read_map(map_path)
    for command in (["info"], ["validate"], ["export", "--format", "json", "-o", map_path.with_suffix(".json")]):
        assert_user_error(run(command[0], map_path, *command[1:]), "2.0 is not supported", "update landmark-mapper")
    assert not map_path.with_suffix(".json").exists()


def test_versions_that_disagree_are_an_error(map_path):
    execute(map_path, "PRAGMA user_version = 1009")
    with pytest.raises(MapFormatError, match="disagrees with PRAGMA user_version 1009"):
        open_map(map_path)


# -------------------------------------------------------------------------------------- damaged files, CLI


@pytest.mark.parametrize("keep", [0.5, 0.9, 60, 5])
def test_a_truncated_map_is_a_clear_error(map_path, keep):
    data = map_path.read_bytes()
    map_path.write_bytes(data[: int(len(data) * keep) if keep < 1 else keep])
    for command in (["info"], ["info", "--json"], ["validate"],
                    ["export", "--format", "glb", "-o", map_path.with_suffix(".glb")]):
        assert_user_error(run(command[0], map_path, *command[1:]), str(map_path), "truncated")
    with pytest.raises(MapFormatError, match="truncated"):
        read_map(map_path)


def test_a_corrupted_page_is_a_clear_error(map_path):
    """Garbage over the root page of the points table: SQLite's integrity check names it."""
    connection = sqlite3.connect(map_path)
    root_page = connection.execute("SELECT rootpage FROM sqlite_master WHERE name = 'landmark_points'").fetchone()[0]
    page_size = connection.execute("PRAGMA page_size").fetchone()[0]
    connection.close()
    with open(map_path, "r+b") as f:
        f.seek((root_page - 1) * page_size)
        f.write(np.random.default_rng(0).integers(0, 256, page_size, dtype=np.uint8).tobytes())
    line = assert_user_error(run("validate", map_path), str(map_path))
    assert re.search(r"damaged|malformed", line), line
    assert_user_error(run("export", map_path, "--format", "ply", "-o", map_path.with_suffix(".ply")),
                      "damaged")
    with pytest.raises(MapFormatError):
        read_map(map_path)


def test_files_that_are_not_maps(tmp_path):
    text = tmp_path / "notes.lmap"
    text.write_text("hello, not a map\n" * 10)
    assert_user_error(run("info", text), "not a landmark map (not an SQLite file)")
    empty = tmp_path / "empty.lmap"
    empty.write_bytes(b"")
    assert_user_error(run("validate", empty), "empty file")
    other = tmp_path / "database.db"  # an SQLite file of another tool (a COLMAP database, say)
    execute(other, "CREATE TABLE cameras (camera_id INTEGER PRIMARY KEY)")
    assert_user_error(run("info", other), "not a landmark map (an SQLite file without a meta table)")
    execute(other, "CREATE TABLE meta (key TEXT, value TEXT)", "INSERT INTO meta VALUES ('format', 'other-map')")
    assert_user_error(run("info", other), "meta format is 'other-map'")
    with pytest.raises(MapFileError, match="no such map file"):
        open_map(tmp_path / "missing.lmap")


# ---------------------------------------------------------------------------------------------- validator


@pytest.mark.parametrize("statements, problem", [
    (["UPDATE landmark_points SET descriptor = zeroblob(100) WHERE point_id = (SELECT MIN(point_id) FROM "
      "landmark_points)"], "descriptor has 100 bytes, expected 128 (u1 128)"),
    (["UPDATE keyframes SET world_from_cam = zeroblob(120) WHERE keyframe_id = 3"],
     "keyframes row keyframe_id=3: world_from_cam has 120 bytes, expected 128"),
    (["UPDATE landmarks SET hsv_histogram = zeroblob(1020) WHERE landmark_id = 12"], "hsv_histogram has 1020 bytes"),
    (["UPDATE cameras SET params = zeroblob(24)"], "params has 24 bytes, expected 32 (4 float64 for PINHOLE)"),
    (["UPDATE patches SET png = zeroblob(300) WHERE patch_id = (SELECT MIN(patch_id) FROM patches)"],
     "png is not a PNG file"),
    (["UPDATE patches SET width = width + 1"], "the row says"),
    (["UPDATE landmark_views SET keyframe_id = 99 WHERE view_id = 4"],
     "landmark_views row view_id=4: keyframe_id 99 refers to no row of keyframes"),
    (["UPDATE landmark_points SET landmark_id = 77 WHERE point_id = 105"],
     "landmark_points row point_id=105: landmark_id 77 refers to no row of landmarks"),
    (["DELETE FROM landmarks WHERE landmark_id = 10"], "refers to no row of landmarks"),
    (["UPDATE landmarks SET center_y = 'left' WHERE landmark_id = 11"],
     "landmarks row landmark_id=11: center_y is text, expected real or integer"),
    (["UPDATE landmark_edges SET distance = 9e999 WHERE edge_id = 0"], "distance is infinite"),
    (["ALTER TABLE landmark_views DROP COLUMN distance"], "table landmark_views has no column distance"),
    (["DROP TABLE landmark_edges"], "table landmark_edges is missing"),
    (["DELETE FROM meta WHERE key = 'pose_convention'"], "meta has no 'pose_convention'"),
    (["UPDATE meta SET value = 'cam_from_world' WHERE key = 'pose_convention'"],
     "fixes it to 'world_from_cam'"),
    (["UPDATE meta SET value = 'feet' WHERE key = 'units'"], "meta units 'feet'"),
])
def test_validate_names_the_first_problem(map_path, statements, problem):
    assert run("validate", map_path).exit_code == 0
    execute(map_path, *statements)
    with pytest.raises(MapFormatError) as raised:
        validate_map(map_path)
    assert problem in str(raised.value)
    assert_user_error(run("validate", map_path), problem)


def test_validate_ok_output(map_path, tmp_path):
    second = tmp_path / "second.lmap"
    shutil.copy(map_path, second)
    result = run("validate", map_path, second)
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    assert len(lines) == 2 and all(line.startswith("ok ") for line in lines)
    assert "5 landmarks, 8 keyframes, 60 points" in lines[0]


# ------------------------------------------------------------------------------------------------- writer


def broken(case: str):
    m = make_landmark_map(seed=4)
    if case == "duplicate landmark":
        m.landmarks.append(m.landmarks[0])
    elif case == "point of no landmark":
        m.points[0].landmark_id = 999
    elif case == "keyframe_ids":
        m.landmarks[0].keyframe_ids = m.landmarks[0].keyframe_ids[:-1]
    elif case == "nan center":
        m.landmarks[1].center = np.array([0.0, np.nan, 1.0])
    elif case == "not a png":
        m.patches[0].png = b"JFIF...."
    elif case == "reserved meta":
        m.meta["units"] = "metres"
    elif case == "axes shape":
        m.landmarks[0].axes = np.eye(2)
    elif case == "camera params":
        m.cameras[0].params = np.array([1.0, 2.0, 3.0])
    elif case == "self edge":
        m.edges[0].landmark_b = m.edges[0].landmark_a
    elif case == "descriptor values":
        m.points[3].descriptor = np.full(128, 300)
    return m


@pytest.mark.parametrize("case, message", [
    ("duplicate landmark", "duplicate landmark ids"), ("point of no landmark", "landmark 999 is not in the map"),
    ("keyframe_ids", "differ from the keyframes of its views"), ("nan center", "non-finite"),
    ("not a png", "not a PNG"), ("reserved meta", "written by the map format itself"),
    ("axes shape", "expected (3, 3)"), ("camera params", "PINHOLE has 4 parameters"),
    ("self edge", "an edge joins two landmarks"), ("descriptor values", "integers 0..255"),
])
def test_the_writer_refuses_an_inconsistent_map_and_leaves_the_old_one(map_path, case, message):
    before = map_path.read_bytes()
    with pytest.raises(ValueError, match=re.escape(message)):
        write_map(broken(case), map_path)
    assert map_path.read_bytes() == before
    assert sorted(p.name for p in map_path.parent.iterdir()) == ["map.lmap"]


def test_writing_replaces_an_earlier_map(map_path):
    newer = make_landmark_map(seed=9, n_landmarks=3)
    write_map(newer, map_path)
    assert_maps_equal(read_map(map_path), newer)
    assert sorted(p.name for p in map_path.parent.iterdir()) == ["map.lmap"]


KILLED_WRITER = """
import sys
import numpy as np
from export.topomap import write_map
from landmarks.types import LandmarkPoint
from tests.mapdata import make_landmark_map

big = make_landmark_map(n_landmarks=1, points_per_landmark=1, seed=5)
landmark = big.landmarks[0]
rng = np.random.default_rng(0)
xyz = rng.normal(size=(N, 3))
descriptors = rng.integers(0, 256, size=(N, 128), dtype=np.uint8)
big.points = [LandmarkPoint(point_id=i, landmark_id=landmark.landmark_id, xyz=xyz[i], rgb=descriptors[i, :3],
                            descriptor=descriptors[i], num_observations=2) for i in range(N)]
landmark.point_ids = list(range(N))
print("writing", flush=True)
write_map(big, sys.argv[1])
print("finished", flush=True)
"""


def test_a_writer_killed_mid_write_leaves_the_previous_map_intact(map_path):
    before = map_path.read_bytes()
    script = "N = 150_000\n" + KILLED_WRITER  # ~28 MB of points: a write of about a second
    process = subprocess.Popen([sys.executable, "-c", script, str(map_path)], cwd=ROOT, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
    try:
        assert process.stdout.readline().strip() == "writing", process.stderr.read()
        deadline = time.monotonic() + 60
        temporary = None
        while time.monotonic() < deadline and process.poll() is None:
            candidates = list(map_path.parent.glob(".map.lmap.*.tmp"))
            if candidates and candidates[0].stat().st_size > 512 * 1024:  # well into the points table
                temporary = candidates[0]
                break
            time.sleep(0.005)
        assert temporary is not None, "the writer finished before it could be killed; make the map bigger"
        process.send_signal(signal.SIGKILL)
        process.wait(timeout=30)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    assert process.returncode == -signal.SIGKILL
    assert map_path.read_bytes() == before  # the previous map, byte for byte
    assert_maps_equal(read_map(map_path), make_landmark_map(seed=3))
    assert validate_map(map_path).n_landmarks == 5
    assert temporary.exists()  # what a crash leaves: a hidden temporary, never a half map under the name
    with pytest.raises(MapFileError):
        validate_map(temporary)


# --------------------------------------------------------------------------------------------------- docs


def test_the_format_document_covers_every_table_column_and_blob():
    text = (ROOT / "docs" / "map-format.md").read_text()
    connection = sqlite3.connect(":memory:")
    connection.executescript(schema.SCHEMA_SQL)
    for table in schema.TABLES:
        assert f"### `{table}`" in text, table
        section = text.split(f"### `{table}`", 1)[1].split("\n### ", 1)[0]
        for row in connection.execute(f"PRAGMA table_info({table})"):
            assert f"| `{row[1]}` |" in section, f"{table}.{row[1]} is not documented"
    for layout in schema.BLOBS:
        assert f"`{layout.table}.{layout.column}`" in text, layout
    for key, value in schema.CONVENTIONS.items():
        assert f"`{key}`" in text and value in text, key
    assert "user_version" in text and "MAJOR * 1000 + MINOR" in text
