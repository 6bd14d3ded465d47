"""The walks in the map file (schema 1.4, issue 14): the table ``walks``, ``keyframes.walk_id`` and the table
``landmark_walks``; older files read as one implicit walk, a 1.3 reader ignores the walks; the landmark step's walk
assignment; landmark ids carried over ``lmap extend``; each localization result names its walk."""

from __future__ import annotations

import json
import os
import re
import shutil
import sqlite3
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from export import schema
from export.errors import MapFormatError
from export.topomap import open_map, read_map, validate_map, write_map
from landmarks.carry import box_iou, carry_landmark_ids, frame_keys, match_landmark_ids
from landmarks.types import (
    EDGE_COVISIBILITY,
    KIND_COMPACT,
    KIND_GROUND,
    Edge,
    Keyframe,
    Landmark,
    LandmarkMap,
    LandmarkPoint,
    LandmarkView,
    MapCamera,
    MapWalk,
    Patch,
    walk_label_of_source,
)
from mapper.cli import main
from mapper.errors import InputError
from mapper.evaluate import read_results
from mapper.landmark_step import keyframes_in_walks, map_walks
from mapper.localize import LocalizationResult, Localizer, walks_by_keyframe_name
from tests.make_golden import GOLDEN, solid_png
from tests.mapdata import assert_maps_equal, make_landmark_map
from tests.mapfuzz import execute

ROOT = Path(__file__).resolve().parents[1]
# A 1.3 file from the 1.3 writer (at bbc26f0, before the walks): tests/make_golden.build_golden_map() with meta
# source "/data/site/walk-one" and build options detector {detection_interval 5, fast_type "9_16"}, features
# {max_num_features 4096}. Today's writer cannot make it again (it writes 1.4).
GOLDEN_1_3 = ROOT / "tests" / "data" / "golden_v1_3.lmap"


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def two_walk_map(seed: int = 5) -> LandmarkMap:
    """A valid map of two walks: the first four keyframes walk A, the others walk B, named LABEL/IMAGE."""
    m = make_landmark_map(seed=seed)
    m.walks = [MapWalk(walk_id=3, label="A", source="/data/A", frames=40, component=0),
               MapWalk(walk_id=7, label="B", source=None, frames=30, component=0)]
    for i, k in enumerate(m.keyframes):
        walk = m.walks[0] if i < 4 else m.walks[1]
        k.walk_id, k.name = walk.walk_id, f"{walk.label}/{k.name}"
    return m


def refusal(path: Path) -> MapFormatError:
    with pytest.raises(MapFormatError) as raised:
        validate_map(path)
    return raised.value


# ------------------------------------------------------------------------------------------- round trip


def test_two_walks_round_trip_with_their_landmark_walks(tmp_path):
    original = two_walk_map()
    path = tmp_path / "map.lmap"
    summary = write_map(original, path)
    back = read_map(path)
    assert_maps_equal(back, original)
    assert back.walks == original.walks
    assert [k.walk_id for k in back.keyframes] == [3] * 4 + [7] * 4
    assert summary.walks == {"A": 4, "B": 4} and "walks      2 (A 4, B 4 keyframes)" in summary.format_text()
    # landmark_walks is written from the views: each landmark's views counted per walk, both from the file and
    # derived from the map in memory
    with open_map(path) as reader:
        recorded = reader.landmark_walks()
    assert recorded == original.landmark_walks()
    walk_of = {k.keyframe_id: k.walk_id for k in original.keyframes}
    for landmark in original.landmarks:
        views = [v for v in original.views if v.landmark_id == landmark.landmark_id]
        assert recorded[landmark.landmark_id] == {w: sum(walk_of[v.keyframe_id] == w for v in views)
                                                  for w in sorted({walk_of[v.keyframe_id] for v in views})}
    assert any(len(walks) == 2 for walks in recorded.values())  # a landmark seen by both walks
    info = run("info", path, "--json")
    assert info.exit_code == 0 and json.loads(info.output)["walks"] == {"A": 4, "B": 4}


def test_a_one_walk_map_has_one_walk_row(tmp_path):
    m = make_landmark_map(seed=2)
    assert m.walks == []  # one implicit walk: the writer writes it, labelled from meta source
    write_map(m, tmp_path / "map.lmap")
    back = read_map(tmp_path / "map.lmap")
    assert back.walks == [MapWalk(walk_id=1, label="mapdata", source="tests/mapdata.py", frames=8, component=0)]
    assert {k.walk_id for k in back.keyframes} == {1} and back.keyframes[0].name == "00003.jpg"  # bare names
    connection = sqlite3.connect(tmp_path / "map.lmap")
    assert connection.execute("SELECT COUNT(*) FROM walks").fetchone()[0] == 1
    assert connection.execute("SELECT SUM(num_views) FROM landmark_walks").fetchone()[0] == len(m.views)
    connection.close()


@pytest.mark.parametrize("source, label", [("/data/site/walk-one", "walk-one"), ("samples/hololens-000/images",
                                                                                 "hololens-000"),
                                           ("/rec/corridor 2.mp4", "corridor_2"), ("list/rgb.txt", "list"),
                                           (None, "walk"), ("/", "walk"), ("/data/run.2", "run.2")])
def test_the_implicit_walks_label(source, label):
    assert walk_label_of_source(source) == label


# ------------------------------------------------------------------------------------------- older files


@pytest.mark.parametrize("golden, label, version", [(GOLDEN, "make_golden", "1.0"), (GOLDEN_1_3, "walk-one", "1.3")])
def test_a_file_before_1_4_reads_as_one_implicit_walk(golden, label, version, tmp_path):
    """The committed 1.0 file and a 1.3 file that the 1.3 writer wrote (before this change): no walks table, no
    keyframes.walk_id, read as one walk labelled from meta source."""
    connection = sqlite3.connect(golden)
    tables = {t for (t,) in connection.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    columns = {row[1] for row in connection.execute("PRAGMA table_info(keyframes)")}
    connection.close()
    assert "walks" not in tables and "landmark_walks" not in tables and "walk_id" not in columns
    summary = validate_map(golden)
    assert summary.schema_version == version and summary.walks == {label: 3}
    old = read_map(golden)
    assert [(w.walk_id, w.label, w.frames, w.component) for w in old.walks] == [(1, label, 3, 0)]
    assert [k.walk_id for k in old.keyframes] == [1, 1, 1]
    with open_map(golden) as reader:
        assert reader.landmark_walks() == {1: {1: 3}, 2: {1: 2}}
    assert old.landmark_walks() == {1: {1: 3}, 2: {1: 2}}
    # rewritten by today's writer: a 1.4 file with that one walk
    write_map(old, tmp_path / "map.lmap")
    again = read_map(tmp_path / "map.lmap")
    assert again.walks == old.walks and validate_map(tmp_path / "map.lmap").schema_version == schema.SCHEMA_VERSION
    if version == "1.3":
        assert again.build_options == old.build_options and old.build_options


def test_a_1_3_reader_reads_a_1_4_file_and_ignores_its_walks(tmp_path, monkeypatch):
    """The reader of the previous minor (this reader with SCHEMA_MINOR 3: the tables and columns it checks are its
    version's) accepts a 1.4 file, even one whose walks a 1.4 reader refuses, and sees one walk."""
    path = tmp_path / "map.lmap"
    write_map(two_walk_map(), path)
    execute(path, "UPDATE walks SET label = 'A/x' WHERE label = 'A'", "DELETE FROM landmark_walks")
    assert refusal(path).rule == "walks"
    monkeypatch.setattr(schema, "SCHEMA_MINOR", 3)
    summary = validate_map(path)
    assert summary.schema_version == schema.SCHEMA_VERSION and len(summary.walks) == 1  # 1.4 or a later minor
    back = read_map(path)
    assert {k.walk_id for k in back.keyframes} == {1} and len(back.walks) == 1
    assert back.keyframes[0].name == "A/00003.jpg"


LAST_1_3_COMMIT = "bbc26f0"  # the last commit whose writer and reader were schema 1.3


def test_the_1_3_code_itself_reads_a_1_4_file(tmp_path):
    """The export and landmarks packages as they were at 1.3 (from git), in a child process: they open, validate and
    read a two-walk 1.4 file (their tables and columns are there; the walks are ignored)."""
    if shutil.which("git") is None:
        pytest.skip("git is not installed: the 1.3 code comes from the repository's history")
    old_code = tmp_path / "code-1.3"
    old_code.mkdir()
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", LAST_1_3_COMMIT, "export", "landmarks"],
                             capture_output=True, timeout=60)
    if archive.returncode != 0:
        pytest.skip(f"commit {LAST_1_3_COMMIT} is not in this checkout's history (a shallow clone?)")
    subprocess.run(["tar", "-x", "-C", str(old_code)], input=archive.stdout, check=True, timeout=60)
    path = tmp_path / "map.lmap"
    write_map(two_walk_map(), path)
    code = ("import sys; from export import schema; from export.topomap import read_map, validate_map; "
            f"m = read_map({str(path)!r}); s = validate_map({str(path)!r}); "
            "print(schema.SCHEMA_VERSION, s.schema_version, len(m.keyframes), m.keyframes[4].name, len(m.landmarks))")
    result = subprocess.run([sys.executable, "-c", code], cwd=old_code, capture_output=True, text=True, timeout=120,
                            env={**os.environ, "PYTHONPATH": str(old_code)})
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.split() == ["1.3", schema.SCHEMA_VERSION, "8", "B/00007.jpg", "5"]  # 1.4 or later


# -------------------------------------------------------------------------------------------- the writer


def writer_case(case: str) -> LandmarkMap:
    m = two_walk_map()
    if case == "duplicate label":
        m.walks[1].label = "A"
        for k in m.keyframes[4:]:
            k.name = "A/" + k.name.split("/", 1)[1] + ".b"
    elif case == "duplicate walk id":
        m.walks[1].walk_id = 3
    elif case == "label with a slash":
        m.walks[0].label = "A/1"
    elif case == "label with a space":
        m.walks[0].label = "walk A"
    elif case == "dangling walk":
        m.keyframes[0].walk_id = 99
    elif case == "bare name":
        m.keyframes[5].name = "00099.jpg"
    elif case == "other walk's prefix":
        m.keyframes[0].name = "B/00003.jpg"
    elif case == "empty source":
        m.walks[0].source = ""
    elif case == "negative frames":
        m.walks[0].frames = -3
    elif case == "implicit walk, other id":
        m = make_landmark_map(seed=5)
        m.keyframes[2].walk_id = 2
    return m


@pytest.mark.parametrize("case, message", [
    ("duplicate label", "duplicate walk labels: ['A']"), ("duplicate walk id", "duplicate walk ids: [3]"),
    ("label with a slash", "a walk label holds no '/'"), ("label with a space", "a walk label is one word"),
    ("dangling walk", "keyframe A/00003.jpg: walk 99 is not in the map"),
    ("bare name", "keyframe 00099.jpg: a map of 2 walks names its keyframes LABEL/IMAGE"),
    ("other walk's prefix", "this one is in walk 3, so its name starts with 'A/'"),
    ("empty source", "must be None or a non-empty text"), ("negative frames", "frames -3 is not an integer"),
    ("implicit walk, other id", "walk 2 is not in the map (walks [1])"),
])
def test_the_writer_refuses_inconsistent_walks(tmp_path, case, message):
    path = tmp_path / "map.lmap"
    write_map(make_landmark_map(seed=1), path)
    before = path.read_bytes()
    with pytest.raises(ValueError, match=re.escape(message)):
        write_map(writer_case(case), path)
    assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["map.lmap"]


# ------------------------------------------------------------------------------------------ the validator


@pytest.mark.parametrize("statements, rule, words", [
    (["UPDATE keyframes SET walk_id = 12 WHERE keyframe_id = 2"], "references",
     "keyframes row keyframe_id=2: walk_id 12 refers to no row of walks"),
    (["UPDATE landmark_walks SET walk_id = 12 WHERE landmark_walk_id = 1"], "references",
     "landmark_walks row landmark_walk_id=1: walk_id 12 refers to no row of walks"),
    (["UPDATE walks SET label = 'x/y' WHERE walk_id = 3"], "walks", "walks row walk_id=3: label 'x/y' holds '/'"),
    (["UPDATE walks SET label = 'C' WHERE walk_id = 3"], "walks",
     "keyframes row keyframe_id=1: name 'A/00003.jpg' does not start with its walk's label 'C/'"),
    (["UPDATE keyframes SET walk_id = 7 WHERE keyframe_id = 1"], "walks", "does not start with its walk's label 'B/'"),
    (["UPDATE landmark_walks SET num_views = num_views + 2 WHERE landmark_walk_id = 2"], "walks",
     "landmark_walks row landmark_walk_id=2: num_views = "),
    (["DELETE FROM landmark_walks WHERE landmark_walk_id = 1"], "walks", "landmark_walks has no row for landmark 10"),
    (["UPDATE walks SET label = 'two words' WHERE walk_id = 7"], "text", "label = 'two words' is not one word"),
    (["UPDATE walks SET source = '' WHERE walk_id = 3"], "text", "walks row walk_id=3: source = '' is empty"),
    (["UPDATE walks SET frames = -1 WHERE walk_id = 7"], "integers", "walks row walk_id=7: frames = -1"),
    (["DROP TABLE landmark_walks"], "tables", "table landmark_walks is missing"),
])
def test_the_validator_refuses_broken_walks_with_one_line(tmp_path, statements, rule, words):
    path = tmp_path / "map.lmap"
    write_map(two_walk_map(), path)
    from tests.mapfuzz import relax_schema

    relax_schema(path)  # what a hostile writer can store: no CHECK or NOT NULL stops it
    execute(path, *statements)
    error = refusal(path)
    assert error.rule == rule and words in str(error), str(error)
    result = run("validate", path)
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert result.exit_code == 1 and len(lines) == 1 and lines[0].startswith("error: ") and words in lines[0]
    assert lines[0].endswith(f"(rule: {rule})")


def test_a_null_source_is_allowed(tmp_path):
    path = tmp_path / "map.lmap"
    write_map(two_walk_map(), path)
    assert read_map(path).walks[1].source is None
    validate_map(path)


# ----------------------------------------------------------------------------------- the landmark step


class _Traversal:
    source = Path("/recordings/corridor/images")
    frames = [object()] * 12


def test_the_landmark_steps_walks():
    one = map_walks(None, _Traversal())
    assert one == [MapWalk(walk_id=1, label="corridor", source="/recordings/corridor/images", frames=12, component=0)]
    walks = map_walks([{"label": "A", "source": "/a", "frames": 5, "component": 0},
                       {"label": "B", "source": "/b", "frames": 6, "component": 1}], _Traversal())
    assert [(w.walk_id, w.label, w.frames, w.component) for w in walks] == [(1, "A", 5, 0), (2, "B", 6, 1)]
    keyframes = [Keyframe(keyframe_id=i, name=name, index=i, camera_id=1, world_from_cam=np.eye(4))
                 for i, name in enumerate(["A/0001.jpg", "B/0001.jpg", "A/sub/0002.jpg"])]
    assert [k.walk_id for k in keyframes_in_walks(keyframes, walks)] == [1, 2, 1]
    assert [k.walk_id for k in keyframes] == [1, 1, 1]  # copies: the point map's keyframes are left alone
    assert [k.walk_id for k in keyframes_in_walks(keyframes, [replace(walks[1], walk_id=4)])] == [4, 4, 4]
    bad = keyframes + [Keyframe(keyframe_id=9, name="0003.jpg", index=3, camera_id=1, world_from_cam=np.eye(4))]
    with pytest.raises(InputError, match=r"keyframe 0003.jpg: in a map of 2 walks every frame is named LABEL/IMAGE"):
        keyframes_in_walks(bad, walks)
    for walk_list, words in (([{"label": "a/b"}], "one word without '/'"), ([{"label": "A"}, {"label": "A"}],
                                                                            "a label is given twice"),
                             ([{"label": "A", "frames": -1}], "integers >= 0")):
        with pytest.raises(InputError, match=re.escape(words)):
            map_walks(walk_list, _Traversal())


# -------------------------------------------------------------------------------- landmark ids on extend

CAMERA = MapCamera(camera_id=1, model="PINHOLE", width=640, height=480, params=np.array([500.0, 500.0, 320.5, 240.5]))
HISTOGRAM = np.full(256, 1 / 256, np.float32)


def hand_map(walks: list[tuple[int, str]], frames: list[tuple[int, str]], landmarks: dict[int, list],
             ground_id: int | None = None) -> LandmarkMap:
    """A small valid map: ``frames`` (walk id, image name), ``landmarks`` id -> [(frame position, box)]; each
    landmark gets one point, one patch from its first view and a covisibility edge to the next landmark."""
    several = len(walks) > 1
    label = dict(walks)
    keyframes = [Keyframe(keyframe_id=i + 1, name=f"{label[w]}/{image}" if several else image, index=i, camera_id=1,
                          world_from_cam=np.eye(4), walk_id=w) for i, (w, image) in enumerate(frames)]
    lms, points, views, patches, edges = [], [], [], [], []
    for lid, seen in landmarks.items():
        kf_ids = sorted({keyframes[f].keyframe_id for f, _ in seen})
        lms.append(Landmark(landmark_id=lid, kind=KIND_COMPACT, center=np.array([0.0, 0.0, 3.0 + lid]), axes=np.eye(3),
                            extent=np.ones(3), normal=None, colour_name="grey", hsv_histogram=HISTOGRAM, size=1.0,
                            num_views=len(seen), keyframe_ids=kf_ids, point_ids=[100 + lid]))
        points.append(LandmarkPoint(point_id=100 + lid, landmark_id=lid, xyz=np.array([0.0, 0.0, 3.0 + lid]),
                                    rgb=np.zeros(3, np.uint8), descriptor=np.zeros(128, np.uint8), num_observations=2))
        for f, box in seen:
            views.append(LandmarkView(landmark_id=lid, keyframe_id=keyframes[f].keyframe_id, box=box, num_points=1,
                                      bearing_cam=np.array([0.0, 0.0, 1.0]), distance=3.0 + lid))
        patches.append(Patch(patch_id=500 + lid, landmark_id=lid, keyframe_id=keyframes[seen[0][0]].keyframe_id,
                             box=seen[0][1], png=solid_png(4, 4, (90, 90, 90)), hsv_histogram=HISTOGRAM,
                             num_merged=1))
    ids = list(landmarks)
    for a, b in zip(ids, ids[1:]):
        edges.append(Edge(kind=EDGE_COVISIBILITY, landmark_a=a, landmark_b=b, weight=1.0, offset=np.array([0, 0, b - a]),
                          distance=float(abs(b - a))))
    if ground_id is not None:
        lms.append(Landmark(landmark_id=ground_id, kind=KIND_GROUND, center=np.zeros(3), axes=np.eye(3),
                            extent=np.ones(3), normal=np.array([0.0, -1.0, 0.0]), colour_name="grey",
                            hsv_histogram=HISTOGRAM, size=1.0, num_views=0, keyframe_ids=[], point_ids=[999]))
        points.append(LandmarkPoint(point_id=999, landmark_id=ground_id, xyz=np.zeros(3), rgb=np.zeros(3, np.uint8),
                                    descriptor=np.zeros(128, np.uint8), num_observations=5))
    lms.sort(key=lambda lm: lm.landmark_id)
    return LandmarkMap(units="metres", cameras=[CAMERA], keyframes=keyframes, landmarks=lms, points=points,
                       views=views, patches=patches, edges=edges, meta={"tool_version": "0.1.0"},
                       walks=[MapWalk(walk_id=w, label=name, source=f"/data/{name}", frames=10) for w, name in walks])


BOX = (100.0, 100.0, 200.0, 200.0)
NEAR = (110.0, 105.0, 210.0, 205.0)  # IoU 0.74 with BOX
FAR = (150.0, 150.0, 250.0, 250.0)  # IoU 0.14 with BOX
OTHER = (400.0, 300.0, 450.0, 360.0)


def old_site() -> LandmarkMap:
    """The old build: one walk A (bare names), landmarks 4 and 9, the ground 11."""
    frames = [(1, "0001.jpg"), (1, "0002.jpg"), (1, "0003.jpg")]
    return hand_map([(1, "A")], frames, {4: [(0, BOX), (1, BOX)], 9: [(1, OTHER), (2, OTHER)]}, ground_id=11)


def new_site() -> LandmarkMap:
    """The extended build: walks A (the same frames, now A/IMAGE) and B. New landmark 0 is old 9 (its two views, and
    one in B), 1 is old 4 (boxes moved a little), 2 is new (in B only), 3 is the ground; 5 overlaps old 4's box in one
    frame but too little (IoU 0.14)."""
    frames = [(1, "0001.jpg"), (1, "0002.jpg"), (1, "0003.jpg"), (2, "0001.jpg"), (2, "0002.jpg")]
    return hand_map([(1, "A"), (2, "B")], frames, {0: [(1, OTHER), (2, OTHER), (3, OTHER)], 1: [(0, NEAR), (1, NEAR)],
                                                   2: [(3, BOX), (4, BOX)], 5: [(0, FAR)]}, ground_id=3)


def test_frame_keys_and_box_iou():
    assert set(frame_keys(old_site()).values()) == {("A", "0001.jpg"), ("A", "0002.jpg"), ("A", "0003.jpg")}
    assert frame_keys(new_site())[4] == ("B", "0001.jpg")
    assert box_iou(BOX, NEAR) == pytest.approx(90 * 95 / (2 * 10000 - 90 * 95))
    assert box_iou(BOX, FAR) < 0.5 and box_iou(BOX, OTHER) == 0.0 and box_iou(BOX, BOX) == 1.0


def test_landmark_ids_are_carried_over_an_extend(tmp_path):
    old, new = old_site(), new_site()
    mapping = carry_landmark_ids(old, new)
    # shared views: (0 -> 9) 2, (1 -> 4) 2; the ground keeps its id; 2 and 5 get ids above the old maximum 11
    assert mapping == {0: 9, 1: 4, 3: 11, 2: 12, 5: 13}
    assert [lm.landmark_id for lm in new.landmarks] == [4, 9, 11, 12, 13]
    by_id = {lm.landmark_id: lm for lm in new.landmarks}
    assert by_id[11].kind == KIND_GROUND and by_id[9].num_views == 3 and by_id[4].point_ids == [101]
    assert {(p.point_id, p.landmark_id) for p in new.points} == {(100, 9), (101, 4), (102, 12), (105, 13), (999, 11)}
    assert sorted({(v.landmark_id, v.keyframe_id) for v in new.views}) == [(4, 1), (4, 2), (9, 2), (9, 3), (9, 4),
                                                                          (12, 4), (12, 5), (13, 1)]
    assert {(p.patch_id, p.landmark_id) for p in new.patches} == {(500, 9), (501, 4), (502, 12), (505, 13)}
    assert [(e.landmark_a, e.landmark_b) for e in new.edges] == [(9, 4), (4, 12), (12, 13)]
    # the renumbered map is a valid map, and the old landmarks keep their ids in the file
    summary = write_map(new, tmp_path / "map.lmap")
    assert summary.n_landmarks == 5 and summary.walks == {"A": 3, "B": 2}
    with open_map(tmp_path / "map.lmap") as reader:
        assert reader.landmark_walks() == {4: {1: 2}, 9: {1: 2, 2: 1}, 12: {2: 2}, 13: {1: 1}}


def test_the_matching_is_one_to_one_greedy_and_deterministic():
    old = old_site()
    frames = [(1, "0001.jpg"), (1, "0002.jpg"), (1, "0003.jpg")]
    # new 7 and 8 both overlap old 4: 8 shares two views, 7 one; the tie between 20 and 21 (one view of old 9 each)
    # goes to the smaller new id
    new = hand_map([(1, "A")], frames, {7: [(0, BOX)], 8: [(0, NEAR), (1, BOX)], 20: [(1, OTHER)], 21: [(2, OTHER)]})
    assert match_landmark_ids(old, new) == {8: 4, 20: 9, 7: 12, 21: 13}
    assert match_landmark_ids(old, new) == match_landmark_ids(old_site(), new)  # the same answer every time
    # with min_iou above NEAR's overlap, 8 shares only its exact view (1) with 4: the tie 7-8 goes to 7
    assert match_landmark_ids(old, new, min_iou=0.8)[7] == 4
    # a walk whose label the old map does not have shares nothing
    renamed = hand_map([(1, "Z")], frames, {7: [(0, BOX)]})
    assert match_landmark_ids(old, renamed) == {7: 12}
    empty = hand_map([(1, "A")], frames, {})
    assert match_landmark_ids(empty, new) == {7: 0, 8: 1, 20: 2, 21: 3}


# ------------------------------------------------------------------------------------------- localization


def test_each_localization_result_names_its_walk(tmp_path):
    path = tmp_path / "map.lmap"
    write_map(two_walk_map(), path)
    localizer = Localizer.from_map(path)
    assert localizer.keyframe_walks == ["A"] * 4 + ["B"] * 4
    for index in (1, 6):  # a query exactly at a keyframe's pose: that keyframe is the nearest, its walk named
        pose = localizer.keyframes[index].world_from_cam
        assert localizer._nearest_keyframe_index(pose) == index
    assert walks_by_keyframe_name(path) == {k.name: k.name.split("/")[0] for k in localizer.keyframes}
    assert walks_by_keyframe_name(tmp_path / "none.lmap") == {}
    old = Localizer.from_map(GOLDEN_1_3)  # a map before 1.4: its one implicit walk
    assert old.keyframe_walks == ["walk-one"] * 3
    # the record carries it; lmap evaluate reads results files that hold it
    records = [LocalizationResult(image="00005.jpg", localized=True, world_from_cam=np.eye(4), landmarks=[10],
                                  nearest_keyframe="B/00007.jpg", walk="B", inliers=40, matches=50),
               LocalizationResult(image="00006.jpg", localized=False, world_from_cam=None, reason="no pose")]
    results = tmp_path / "results.jsonl"
    results.write_text("".join(json.dumps(r.to_record()) + "\n" for r in records))
    assert [r["walk"] for r in read_results(results)] == ["B", None]
    from mapper.sequence import SequenceResult

    assert SequenceResult.of(records[0], method="tracked").to_record()["walk"] == "B"



def test_the_landmark_step_carries_an_earlier_maps_ids(tmp_path):
    """build_landmarks(carry_from=...) on a rendered scene: the earlier map's landmarks (renumbered here 40, 41, ...
    in reverse) come back with those ids, and the landmark step writes the map's walk."""
    from landmarks.carry import renumber_landmarks
    from landmarks.landmark_options import LandmarkOptions
    from mapper.landmark_step import build_landmarks
    from mapper.traversal import open_traversal
    from tests.landmark_scenes import make_scene, render_frames

    scene = make_scene()
    render_frames(scene, tmp_path / "frames")
    traversal = open_traversal(tmp_path / "frames")
    earlier, _ = build_landmarks(scene.point_map, traversal, scene.detections(), LandmarkOptions(), progress=False)
    label = walk_label_of_source(str(traversal.source))  # "frames" says nothing: its parent folder's name
    assert label != "frames" and label in tmp_path.name.replace("[", "_")
    assert earlier.walks == [MapWalk(walk_id=1, label=label, source=str(traversal.source),
                                     frames=len(traversal.frames), component=0)]
    ids = [lm.landmark_id for lm in earlier.landmarks]
    assert len(ids) >= 3
    renumber_landmarks(earlier, {old: 40 + len(ids) - 1 - i for i, old in enumerate(ids)})
    points_of = {lm.landmark_id: lm.point_ids for lm in earlier.landmarks}
    again, _ = build_landmarks(scene.point_map, traversal, scene.detections(), LandmarkOptions(), progress=False,
                               carry_from=earlier)
    assert {lm.landmark_id: lm.point_ids for lm in again.landmarks} == points_of
    write_map(again, tmp_path / "map.lmap")
    assert sorted(read_map(tmp_path / "map.lmap").landmark_walks()) == sorted(
        lm.landmark_id for lm in again.objects)


def test_exports_name_each_keyframes_walk_and_never_link_two_walks():
    from export.graph import map_graph
    from export.json_export import map_to_json

    landmark_map = two_walk_map()
    graph = map_graph(landmark_map)
    walk_of = {n: d["walk"] for n, d in graph.nodes(data=True) if d["node_type"] == "keyframe"}
    assert set(walk_of.values()) == {w.label for w in landmark_map.walks}
    walk_edges = [(a, b) for a, b, k in graph.edges(keys=True) if k == "walk"]
    assert walk_edges and all(walk_of[a] == walk_of[b] for a, b in walk_edges)
    document = map_to_json(landmark_map)
    assert [w["label"] for w in document["walks"]] == [w.label for w in landmark_map.walks]
    assert {k["walk_id"] for k in document["keyframes"]} == {w.walk_id for w in landmark_map.walks}
