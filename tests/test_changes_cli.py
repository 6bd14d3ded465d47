"""``lmap changes`` and the report's changes section (issue 15, items 3 and 4), on build folders the tests make:
real rendered frames of a wall with posters (each walk shows the posters it holds), a real map file with each
landmark's evidence per walk and the statuses ``landmarks.changes.judge_changes`` gives, a real manifest.

The evidence here is written down, not computed from the frames (``compute_evidence`` and its scenes are
``tests/test_changes.py``'s): what these tests check is what the command and the report make of a map's evidence."""

from __future__ import annotations

import base64
import json
import re
import shutil
import sqlite3
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from export.changes_view import changes_of_map, frame_file, read_changes, walk_image_dirs
from export.report import write_report
from export.topomap import read_map, write_map
from landmarks.changes import ChangeOptions, judge_changes
from landmarks.patches import hsv_histogram
from landmarks.types import (KIND_PLANAR, Keyframe, Landmark, LandmarkEvidence, LandmarkMap, LandmarkPoint,
                             LandmarkView, MapCamera, MapWalk, Patch)
from mapper.cli import main
from tests.mapdata import make_landmark_map

ROOT = Path(__file__).resolve().parents[1]
MAP_1_4 = ROOT / "tests" / "data" / "two_walks_v1_4.lmap"  # two walks, written by the 1.4 writer (no evidence)

WIDTH, HEIGHT, FOCAL = 320, 240, 250.0
FRAMES_PER_WALK = 5
WALL_Z = 4.0  # the posters hang on the wall z = 4 m; the cameras walk along x at z = 0, looking down +z
POSTER_SIZE = (0.6, 0.45)  # metres
# landmark id -> (centre x, centre y on the wall, the object it shows): 4 and 5 are one object in two places.
POSTERS = {1: (-1.6, -0.6, "one"), 2: (0.0, -0.6, "two"), 3: (1.6, -0.6, "three"), 4: (-0.5, 0.6, "four"),
           5: (0.5, 0.6, "four"), 6: (-1.6, 0.6, "six")}
OBJECT_COLOURS = {"one": (40, 160, 230), "two": (200, 60, 60), "three": (60, 190, 60), "four": (30, 30, 210),
                  "six": (180, 60, 180)}  # BGR


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


@dataclass
class Scene:
    """Which posters each walk's frames show (``present``) and which places a walk did not look at (``blind``:
    its evidence says 0 frames expected)."""

    present: dict[str, set[int]]
    blind: dict[str, set[int]] = field(default_factory=dict)
    unjoined: set[str] = field(default_factory=set)  # walks of their own component: no frames in the map


# A: posters 1 2 4 6; B: 2 taken away, 3 put up, 4 moved to 5's place, 6 not looked at.
CHANGED = Scene(present={"A": {1, 2, 4, 6}, "B": {1, 3, 5, 6}}, blind={"B": {6}})
UNCHANGED = Scene(present={"A": {1, 2, 4}, "B": {1, 2, 4}})
# C takes 1 away; B still had it: judged alone (default) 1 is gone, judged with B (--since A) it is stable.
THREE_WALKS = Scene(present={"A": {1, 2, 4}, "B": {1, 2, 4}, "C": {2, 4}})


def camera() -> MapCamera:  # COLMAP pixels: the top-left pixel centre at (0.5, 0.5)
    return MapCamera(camera_id=1, model="PINHOLE", width=WIDTH, height=HEIGHT,
                     params=np.array([FOCAL, FOCAL, WIDTH / 2 + 0.5, HEIGHT / 2 + 0.5]))


def poster_texture(name: str) -> np.ndarray:
    """A poster: its colour with a dark checker and a white bar (texture for NCC), 120 x 90 texels."""
    texture = np.zeros((90, 120, 3), np.uint8)
    texture[:] = OBJECT_COLOURS[name]
    for row in range(6):
        for col in range(8):
            if (row + col) % 2:
                texture[row * 15:(row + 1) * 15, col * 15:(col + 1) * 15] //= 3
    texture[38:52, 10:110] = 255
    return texture


def poster_corners(landmark_id: int) -> np.ndarray:
    x, y, _ = POSTERS[landmark_id]
    half_w, half_h = POSTER_SIZE[0] / 2, POSTER_SIZE[1] / 2
    return np.array([[x - half_w, y - half_h, WALL_Z], [x + half_w, y - half_h, WALL_Z],
                     [x + half_w, y + half_h, WALL_Z], [x - half_w, y + half_h, WALL_Z]])


def project(world_from_cam: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    cam = (xyz - world_from_cam[:3, 3]) @ world_from_cam[:3, :3]
    return cam[:, :2] / cam[:, 2:] * FOCAL + [WIDTH / 2, HEIGHT / 2]


def walk_poses(walk_index: int) -> list[np.ndarray]:
    poses = []
    for x in np.linspace(-0.6, 0.6, FRAMES_PER_WALK):
        pose = np.eye(4)
        pose[:3, 3] = [x, 0.0, -0.1 * walk_index]  # B walks 0.1 m further from the wall
        poses.append(pose)
    return poses


def render(world_from_cam: np.ndarray, posters: set[int], rng: np.random.Generator) -> np.ndarray:
    image = np.clip(128 + rng.normal(0, 6, (HEIGHT, WIDTH, 3)), 0, 255).astype(np.uint8)
    for landmark_id in sorted(posters):
        texture = poster_texture(POSTERS[landmark_id][2])
        h, w = texture.shape[:2]
        source = np.float32([[0, 0], [w, 0], [w, h], [0, h]])
        target = project(world_from_cam, poster_corners(landmark_id)).astype(np.float32)
        homography = cv2.getPerspectiveTransform(source, target)
        warped = cv2.warpPerspective(texture, homography, (WIDTH, HEIGHT))
        mask = cv2.warpPerspective(np.full((h, w), 255, np.uint8), homography, (WIDTH, HEIGHT)) > 127
        image[mask] = warped[mask]
    return image


def make_build(root: Path, scene: Scene, *, manifest_walks: bool = True) -> Path:
    """A build folder ``root/out`` (manifest.json, map.lmap) of the scene's walks, their frames in ``root/LABEL``."""
    rng = np.random.default_rng(7)
    labels = list(scene.present)
    walks = [MapWalk(walk_id=i + 1, label=label, source=str(root / label), frames=FRAMES_PER_WALK,
                     component=int(label in scene.unjoined)) for i, label in enumerate(labels)]
    keyframes, images = [], {}
    for walk_index, walk in enumerate(walks):
        folder = root / walk.label
        folder.mkdir(parents=True)
        for i, pose in enumerate(walk_poses(walk_index)):
            name = f"{i:05d}.png"
            image = render(pose, scene.present[walk.label], rng)
            cv2.imwrite(str(folder / name), image)
            if walk.label in scene.unjoined:
                continue
            keyframe = Keyframe(keyframe_id=len(keyframes) + 1, name=f"{walk.label}/{name}", index=i, camera_id=1,
                                world_from_cam=pose, walk_id=walk.walk_id)
            keyframes.append(keyframe)
            images[keyframe.keyframe_id] = image
    landmarks, points, views, patches = [], [], [], []
    present_anywhere = sorted(set().union(*scene.present.values()))
    for landmark_id in present_anywhere:
        x, y, name = POSTERS[landmark_id]
        centre = np.array([x, y, WALL_Z])
        own = [k for k in keyframes if landmark_id in scene.present[labels[k.walk_id - 1]]
               and landmark_id not in scene.blind.get(labels[k.walk_id - 1], set())]
        object_rng = np.random.default_rng(sum(map(ord, name)))  # one object, one look: 4 and 5 share it
        point_ids = []
        for p in range(8):
            local = object_rng.uniform(-0.5, 0.5, 2) * POSTER_SIZE
            point_id = landmark_id * 100 + p
            points.append(LandmarkPoint(point_id=point_id, landmark_id=landmark_id,
                                        xyz=centre + [local[0], local[1], 0.0],
                                        rgb=np.array(OBJECT_COLOURS[name][::-1], np.uint8),
                                        descriptor=object_rng.integers(0, 256, 128).astype(np.uint8),
                                        num_observations=len(own)))
            point_ids.append(point_id)
        for keyframe in own:
            pixels = project(keyframe.world_from_cam, poster_corners(landmark_id))
            box = (float(pixels[:, 0].min()), float(pixels[:, 1].min()), float(pixels[:, 0].max()),
                   float(pixels[:, 1].max()))
            in_cam = centre - keyframe.world_from_cam[:3, 3]
            views.append(LandmarkView(landmark_id=landmark_id, keyframe_id=keyframe.keyframe_id, box=box,
                                      num_points=8, bearing_cam=in_cam / np.linalg.norm(in_cam),
                                      distance=float(np.linalg.norm(in_cam))))
            if keyframe.index in (0, FRAMES_PER_WALK - 1):  # two patches per walk that saw it
                x0, y0, x1, y1 = (int(round(v)) for v in box)
                cut = images[keyframe.keyframe_id][y0:y1, x0:x1]
                ok, png = cv2.imencode(".png", cut)
                assert ok
                patches.append(Patch(patch_id=len(patches) + 1, landmark_id=landmark_id,
                                     keyframe_id=keyframe.keyframe_id, box=(x0, y0, x1, y1), png=png.tobytes(),
                                     hsv_histogram=hsv_histogram(cut), num_merged=2))
        mean_histogram = np.mean([p.hsv_histogram for p in patches if p.landmark_id == landmark_id], axis=0)
        landmarks.append(Landmark(landmark_id=landmark_id, kind=KIND_PLANAR, center=centre, axes=np.eye(3),
                                  extent=np.array([*POSTER_SIZE, 0.0]), normal=np.array([0.0, 0.0, -1.0]),
                                  colour_name=name, hsv_histogram=mean_histogram.astype(np.float32),
                                  size=POSTER_SIZE[0], num_views=len(own),
                                  keyframe_ids=[k.keyframe_id for k in own], point_ids=point_ids))
    evidence = []
    for landmark_id in present_anywhere:  # every walk looked at every place, unless blind to it
        for walk in walks:
            blind = landmark_id in scene.blind.get(walk.label, set()) or walk.label in scene.unjoined
            expected = 0 if blind else FRAMES_PER_WALK
            found = expected if landmark_id in scene.present[walk.label] else 0
            evidence.append(LandmarkEvidence(landmark_id=landmark_id, walk_id=walk.walk_id, expected=expected,
                                             found=found))
    landmark_map = LandmarkMap(units="metres", cameras=[camera()], keyframes=keyframes, landmarks=landmarks,
                               points=points, views=views, patches=patches, edges=[],
                               meta={"tool_version": "0.1.0", "source": "tests/test_changes_cli.py"}, walks=walks,
                               evidence=evidence)
    landmark_map.changes = judge_changes(landmark_map, evidence)
    out = root / "out"
    out.mkdir()
    write_map(landmark_map, out / "map.lmap")
    manifest = {"tool": "landmark-mapper", "version": "0.1.0", "units": "metres",  # what the report reads
                "input": {"source": str(root), "frame_names": [k.name for k in keyframes]}}
    if manifest_walks:
        manifest["walks"] = [{"label": w.label, "folder": f"walks/{w.label}", "source": w.source, "kind": "images",
                              "frames": FRAMES_PER_WALK, "registered": FRAMES_PER_WALK, "component": 0,
                              "joined": True, "reason": "test scene"} for w in walks]
    (out / "manifest.json").write_text(json.dumps(manifest), encoding="utf-8")
    return out


@pytest.fixture(scope="module")
def changed(tmp_path_factory) -> Path:
    return make_build(tmp_path_factory.mktemp("changed"), CHANGED)


# ------------------------------------------------------------------------------------------- lmap changes


def test_changes_lists_each_change_once_with_its_figures(changed):
    result = run("changes", changed)
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    assert lines[0] == f"{changed / 'map.lmap'}: B judged against A (the latest walk, as the build judged it)"
    listed = {int(m.group(1)): m.group(2) for m in (re.match(r"\s+#(\d+)\s+(\w+)", line) for line in lines) if m}
    assert listed == {2: "gone", 3: "new", 4: "moved", 5: "moved", 6: "unknown"}  # 1 is stable: not listed
    gone = next(line for line in lines if line.lstrip().startswith("#2 "))
    assert "walks A " in gone and "centre (0.00, -0.60, 4.00) m" in gone and "expected 5  found 0" in gone
    old_place = next(line for line in lines if line.lstrip().startswith("#4 "))
    assert old_place.endswith("moved 1.00 m to #5")
    assert next(line for line in lines if line.lstrip().startswith("#5 ")).endswith("moved 1.00 m from #4")
    assert lines[-1] == "summary: 1 stable, 1 gone, 1 new, 2 moved, 1 unknown"
    # a map file gives the same lines as its build folder
    assert run("changes", changed / "map.lmap").output == result.output


def test_changes_come_before_the_landmarks_not_looked_at(tmp_path):
    out = make_build(tmp_path, Scene(present={"A": {1, 2}, "B": {1}}, blind={"B": {1}}))
    lines = run("changes", out).output.splitlines()
    assert [line.split()[:3] for line in lines[1:3]] == [["#2", "gone", "planar"], ["#1", "unknown", "planar"]]
    assert "planar two 0.60 m" in lines[1]  # what it looks like: kind, colour, size
    assert [item["id"] for item in json.loads(run("changes", out, "--json").output)["landmarks"]] == [2, 1]


def test_changes_json(changed):
    result = run("changes", changed / "map.lmap", "--json")
    assert result.exit_code == 0, result.output
    document = json.loads(result.output)
    assert document["walks"] == ["A", "B"] and document["judged"] == ["B"] and document["against"] == ["A"]
    assert document["since"] is None and document["comparable"] is True and document["units"] == "metres"
    assert document["summary"] == {"stable": 1, "gone": 1, "new": 1, "moved": 2, "unknown": 1}
    by_id = {item["id"]: item for item in document["landmarks"]}
    assert sorted(by_id) == [2, 3, 4, 5, 6]
    keys = {"id", "status", "walks", "center", "expected", "found", "displacement"}
    assert all(keys <= set(item) for item in by_id.values())
    assert by_id[2] == {**by_id[2], "status": "gone", "walks": ["A"], "center": [0.0, -0.6, 4.0], "expected": 5,
                        "found": 0, "displacement": None, "earlier_found": 5}
    assert by_id[3]["status"] == "new" and by_id[3]["walks"] == ["B"] and by_id[3]["found"] == 5
    assert by_id[4]["status"] == "moved" and by_id[4]["partner"] == 5 and by_id[4]["place"] == "old"
    assert by_id[4]["displacement"] == pytest.approx([1.0, 0.0, 0.0]) and by_id[4]["distance"] == pytest.approx(1.0)
    assert by_id[5]["displacement"] == pytest.approx([-1.0, 0.0, 0.0]) and by_id[5]["place"] == "new"
    assert by_id[6]["status"] == "unknown" and by_id[6]["expected"] == 0


def test_since_judges_the_later_walks_again(tmp_path):
    out = make_build(tmp_path, THREE_WALKS)
    stored = json.loads(run("changes", out, "--json").output)  # C against A, B: poster 1 is gone
    assert stored["judged"] == ["C"] and {i["id"]: i["status"] for i in stored["landmarks"]} == {1: "gone"}
    since_b = json.loads(run("changes", out, "--json", "--since", "B").output)
    assert since_b["landmarks"] == stored["landmarks"] and since_b["since"] == "B"
    since_a = run("changes", out, "--json", "--since", "A")
    assert since_a.exit_code == 0, since_a.output
    document = json.loads(since_a.output)  # B and C against A: B found poster 1, so it is not gone
    assert document["judged"] == ["B", "C"] and document["against"] == ["A"]
    assert document["landmarks"] == [] and document["summary"]["stable"] == 3
    text = run("changes", out, "--since", "A")
    assert "B, C judged against A (--since A)" in text.output and "no changes: every landmark is stable" in text.output


def test_since_uses_the_change_options_the_map_records(tmp_path):
    out = make_build(tmp_path, THREE_WALKS)
    landmark_map = read_map(out / "map.lmap")
    as_built = {k: v for k, v in ChangeOptions().to_dict().items() if v is not None}  # what the landmark step records
    for recorded, words in (({**as_built, "min_expected": 11}, None),  # C's 5 expected frames no longer say gone
                            ({"distance_ratio": 0.5}, "ChangeOptions.distance_ratio = 0.5 is out of range"),
                            ({"min_found": "two"}, "the change option min_found it records is 'two', not a value"),
                            ({"min_found": 2.5}, "the change option min_found it records is 2.5")):
        landmark_map.build_options = {"changes": recorded}
        write_map(landmark_map, tmp_path / "options.lmap")
        result = run("changes", tmp_path / "options.lmap", "--since", "B", "--json")
        if words is None:
            assert result.exit_code == 0, result.output
            assert {i["id"]: i["status"] for i in json.loads(result.output)["landmarks"]} == {1: "unknown"}
        else:
            assert result.exit_code == 1 and result.output.startswith("error: ") and words in result.output, \
                result.output
            assert len(result.output.splitlines()) == 1


def test_an_unknown_label_is_a_usage_error_listing_the_labels(changed):
    result = run("changes", changed, "--since", "monday")
    assert result.exit_code == 2
    assert "'monday' is not a walk of this map; its walks are: A, B" in result.output
    last = run("changes", changed, "--since", "B")  # nothing was added after the last walk
    assert last.exit_code == 2 and "no walk was added after it; give one of: A" in last.output


def test_a_judged_walk_without_frames_in_the_map_says_so(tmp_path):
    out = make_build(tmp_path, Scene(present={"A": {1, 2}, "B": {1, 2}, "C": {1}}, unjoined={"C"}))
    result = run("changes", out)
    assert result.exit_code == 0, result.output
    assert result.output.splitlines()[1] == "  note: walk C has no frames in the map (component 1: not joined to the " \
                                            "map), so it looked at nothing here"
    assert result.output.splitlines()[-1] == "summary: 0 stable, 0 gone, 0 new, 0 moved, 2 unknown"
    assert json.loads(run("changes", out, "--json").output)["notes"] == [result.output.splitlines()[1][8:]]
    assert "not joined to the map" in section(write_report(out).read_text(encoding="utf-8"), "changes")


def test_a_one_walk_map_has_nothing_to_compare(tmp_path):
    path = tmp_path / "one.lmap"
    write_map(make_landmark_map(seed=3), path)
    result = run("changes", path)
    assert result.exit_code == 0, result.output
    assert result.output.strip() == f"{path}: one walk (mapdata): nothing to compare (changes need a map of two or " \
                                    "more walks)"
    document = json.loads(run("changes", path, "--json").output)
    assert document["comparable"] is False and document["landmarks"] == [] and document["summary"] == {}
    assert run("changes", path, "--since", "mapdata").output == result.output  # its one walk: the same answer
    other = run("changes", path, "--since", "monday")
    assert other.exit_code == 2 and "its walks are: mapdata" in other.output


def test_a_1_4_map_says_it_predates_change_evidence(tmp_path):
    result = run("changes", MAP_1_4)
    assert result.exit_code == 1
    assert result.output.startswith(f"error: {MAP_1_4}: this map predates change evidence (map file 1.4")
    assert "rebuild it with this version of lmap" in result.output and len(result.output.splitlines()) == 1
    # its walks are still there to name: a bad --since is a usage error first
    assert run("changes", MAP_1_4, "--since", "Z").exit_code == 2


def test_a_damaged_or_hostile_map_is_one_error_line(changed, tmp_path):
    truncated = tmp_path / "cut.lmap"
    data = (changed / "map.lmap").read_bytes()
    truncated.write_bytes(data[:len(data) // 2])
    not_a_map = tmp_path / "notes.lmap"
    not_a_map.write_text("not a map\n")
    hostile = tmp_path / "hostile.lmap"
    shutil.copy(changed / "map.lmap", hostile)
    with sqlite3.connect(hostile) as db:  # a status the format does not know
        table = next(name for (name,) in db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")
                     if name.startswith("landmark_change"))
        db.execute(f"UPDATE {table} SET status = 'exploded'")
    db.close()
    for path in (truncated, not_a_map, hostile):
        result = run("changes", path)
        assert result.exit_code == 1, (path, result.output)
        assert result.output.startswith("error: ") and len(result.output.splitlines()) == 1, result.output
        assert "unexpected" not in result.output, result.output
    folder = tmp_path / "no-map"
    folder.mkdir()
    result = run("changes", folder)
    assert result.exit_code == 1
    assert result.output == f"error: {folder} holds no map.lmap: give a map file or the folder `lmap build -o OUT` " \
                            "wrote (a build without a landmark map has nothing to compare)\n"


def test_changes_help_teaches_the_statuses():
    result = run("changes", "--help")
    assert result.exit_code == 0
    for words in ("stable", "gone", "new", "moved", "unknown", "the latest walk added", "--since LABEL",
                  "JSON keys", "lmap changes out/site --since 2026-03-02", "as plain text sorts"):
        assert words in result.output, words


def test_the_stored_judgement_is_what_judge_changes_gives(changed):
    """Without --since the command prints what the map stores; judging the stored evidence again agrees."""
    landmark_map = read_map(changed / "map.lmap")
    stored = read_changes(changed)
    again = changes_of_map(landmark_map, changed / "map.lmap", "A")  # --since A on two walks: the same split
    assert [(c.landmark_id, c.status) for c in again.changes] == [(c.landmark_id, c.status) for c in stored.changes]


# ------------------------------------------------------------------------------------------- the report


def data_images(fragment: str) -> list[tuple[str, np.ndarray]]:
    """(alt, decoded image) of every embedded image of an HTML fragment; each must decode."""
    out = []
    for _mime, payload, alt in re.findall(r'src="data:image/(png|jpeg);base64,([^"]+)" alt="([^"]*)"', fragment):
        image = cv2.imdecode(np.frombuffer(base64.b64decode(payload), np.uint8), cv2.IMREAD_COLOR)
        assert image is not None, alt
        out.append((alt, image))
    return out


def section(page: str, anchor: str) -> str:
    match = re.search(rf'<section id="{anchor}">(.*?)</section>', page, re.S)
    assert match, f"no section {anchor}"
    return match.group(1)


def colour_share(image: np.ndarray, bgr: tuple[int, int, int]) -> float:
    """Share of pixels within 40 grey levels of a poster's colour (its light checks)."""
    return float(np.mean(np.all(np.abs(image.astype(int) - bgr) < 40, axis=2)))


def test_report_shows_each_change_beside_the_latest_walks_view(changed):
    page = write_report(changed).read_text(encoding="utf-8")
    assert "<div><b>1 gone, 1 new, 2 moved</b>changed landmarks</div>" in page  # at a glance, at the top
    changes = section(page, "changes")
    assert "Walk <b>B</b> judged against A" in changes
    assert "1 stable, 1 gone, 1 new, 2 moved, 1 unknown" in changes
    rows = {int(m.group(1)): m.group(0) for m in re.finditer(r'<div class="landmark"><b>#(\d+)</b>.*?</div>', changes,
                                                             re.S)}
    assert sorted(rows) == [2, 3, 4, 5]  # gone, new, moved twice; unknown and stable get no row
    images = dict(data_images(changes))
    assert any(alt == "changes from above" for alt in images)
    # gone: A's patches show the red poster, B's frame at its place shows the bare wall
    gone = data_images(rows[2])
    crop = next(image for alt, image in gone if alt.startswith("B/"))
    assert colour_share(crop, OBJECT_COLOURS["two"]) < 0.01
    assert all(colour_share(image, OBJECT_COLOURS["two"]) > 0.2 for alt, image in gone if alt.startswith("patch"))
    assert crop.shape[0] == 96  # downscaled: the page stays small
    # new: A's frame at its place is bare (A never saw it), B's view holds the green poster
    new = data_images(rows[3])
    assert colour_share(next(image for alt, image in new if alt.startswith("A/")), OBJECT_COLOURS["three"]) < 0.01
    assert colour_share(next(image for alt, image in new if alt.startswith("B/")), OBJECT_COLOURS["three"]) > 0.05
    assert "moved 1.00 m to #5" in rows[4] and "moved 1.00 m from #4" in rows[5]
    assert "<p>Not looked at by B (unknown, 1): #6.</p>" in changes
    assert len(page.encode()) < 1_500_000


def test_report_with_changes_renders_in_chromium(changed, tmp_path):
    from tests.test_report import open_in_chromium

    data, _ = open_in_chromium(write_report(changed), tmp_path)
    changes = section((changed / "report.html").read_text(encoding="utf-8"), "changes")
    assert len(data_images(changes)) > 10  # the plot, 4 rows of patches and crops
    assert json.loads(data["broken"]) == [], "images that did not render"
    assert json.loads(data["errors"]) == [] and json.loads(data["external"]) == []


def test_report_says_no_changes_in_one_line(tmp_path):
    out = make_build(tmp_path, UNCHANGED)
    page = write_report(out).read_text(encoding="utf-8")
    assert "<div><b>none</b>changed landmarks</div>" in page
    changes = section(page, "changes")
    assert re.fullmatch(r'<h2>Changes between walks</h2><p class="ok">No changes: walk B against A \(3 stable, 0 gone, '
                        r'0 new, 0 moved, 0 unknown\)\.</p>', changes), changes


def test_report_without_the_recording_still_renders(tmp_path):
    """The frames moved away since the build: each place says so instead of a crop; the patches are in the map."""
    out = make_build(tmp_path, CHANGED)
    shutil.rmtree(tmp_path / "B")
    changes = section(write_report(out).read_text(encoding="utf-8"), "changes")
    assert re.search(r"\(B/\d{5}\.png: not found where the build read it\)", changes)
    alts = [alt for alt, _ in data_images(changes)]
    assert not any(alt.startswith("B/") for alt in alts)  # no crop of the judged walk
    assert any(alt.startswith("A/") for alt in alts) and any(alt.startswith("patch") for alt in alts)


def test_report_of_a_1_4_map_of_two_walks_says_it_predates_the_evidence(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    shutil.copy(MAP_1_4, out / "map.lmap")
    (out / "manifest.json").write_text(json.dumps({"tool": "landmark-mapper"}), encoding="utf-8")
    changes = section(write_report(out).read_text(encoding="utf-8"), "changes")
    assert "predates change evidence" in changes


def test_report_reads_only_the_frames_the_map_was_made_from(tmp_path):
    """A frame replaced by an image of another size is not cropped; a keyframe name that climbs out of its walk's
    folder is never read."""
    out = make_build(tmp_path, CHANGED)
    for name in (tmp_path / "B").iterdir():
        cv2.imwrite(str(name), np.zeros((HEIGHT // 2, WIDTH // 2, 3), np.uint8))
    changes = section(write_report(out).read_text(encoding="utf-8"), "changes")
    assert re.search(rf"\(B/\d{{5}}\.png: {re.escape(str(tmp_path / 'B'))}/\d{{5}}\.png is not a readable 320x240 "
                     r"image\)", changes), changes
    assert not any(alt.startswith("B/") for alt, _ in data_images(changes))
    dirs = walk_image_dirs(out, json.loads((out / "manifest.json").read_text()))
    assert frame_file(dirs, "A/00001.png", "A") == tmp_path / "A" / "00001.png"
    (tmp_path / "secret.png").write_bytes((tmp_path / "A" / "00001.png").read_bytes())
    assert frame_file(dirs, "A/../secret.png", "A") is None and frame_file(dirs, "A//etc/passwd", "A") is None


# ------------------------------------------------------------------------------------------- a real build


@pytest.mark.slow
def test_a_real_two_walk_build_reports_what_lmap_changes_lists(tmp_path):
    """The rendered room of tests/change_scenes.py (one board moved, one taken away, one put up), built with
    ``lmap build A B``: the report's changes section shows exactly the landmarks ``lmap changes`` lists as gone,
    new or moved, and finds every walk's frames where the build read them (a real manifest's walks)."""
    from export.report import load_build, place_html
    from tests.change_scenes import write_change_scene

    scene = write_change_scene(tmp_path / "scene", change="three")
    out = tmp_path / "out"
    built = CliRunner().invoke(main, ["build", str(scene.walks["A"]), str(scene.walks["B"]), "--calibration",
                                      str(scene.calibration), "--align-to", str(scene.priors), "-o", str(out),
                                      "--serial", "--quiet"])
    assert built.exit_code == 0, built.output
    listed = run("changes", out, "--json")
    assert listed.exit_code == 0, listed.output
    document = json.loads(listed.output)
    landmark_map = read_map(out / "map.lmap")
    assert document["judged"] == ["B"] and document["against"] == ["A"] and document["notes"] == []
    assert sum(document["summary"].values()) == len(landmark_map.objects)
    changed = sorted(item["id"] for item in document["landmarks"] if item["status"] in ("gone", "new", "moved"))
    page = (out / "report.html").read_text(encoding="utf-8")  # the build's own report
    changes = section(page, "changes")
    shown = sorted(int(i) for i in re.findall(r'<div class="landmark"><b>#(\d+)</b>', changes))
    # the scene's gone, new and moved pair (tests/test_changes_scene.py): an empty list would compare nothing
    assert len(changed) == 4 and shown == changed, document["landmarks"]
    assert all(image is not None for _, image in data_images(changes))
    build = load_build(out)
    crops = 0
    for lm in landmark_map.objects:  # the places are cropped from the walks' recordings, where the build read them
        for walk_id, label in ((1, "A"), (2, "B")):
            crop = place_html(build, lm, {walk_id})
            assert "not found where the build read it" not in crop and "not a readable" not in crop, crop
            crops += crop.startswith('<img src="data:image/jpeg;base64,') and f'alt="{label}/' in crop
    assert crops >= len(landmark_map.objects)


def test_frames_are_looked_up_where_each_kind_of_walk_keeps_them(tmp_path):
    """An image folder's frames in the folder, a list file's beside it, a video's or a bag's decoded into the
    build's walks/LABEL/frames/."""
    out = tmp_path / "out"
    (out / "walks" / "V" / "frames").mkdir(parents=True)
    (out / "walks" / "V" / "frames" / "000001.png").write_bytes(b"png")
    (tmp_path / "lists" / "rgb").mkdir(parents=True)
    (tmp_path / "lists" / "rgb" / "1.png").write_bytes(b"png")
    (tmp_path / "images").mkdir()
    (tmp_path / "images" / "a.jpg").write_bytes(b"jpg")
    manifest = {"walks": [{"label": "V", "folder": "walks/V", "source": str(tmp_path / "run.mp4"), "kind": "video"},
                          {"label": "L", "folder": "walks/L", "source": str(tmp_path / "lists" / "rgb.txt"),
                           "kind": "list"},
                          {"label": "I", "folder": "walks/I", "source": str(tmp_path / "images"), "kind": "images"}]}
    dirs = walk_image_dirs(out, manifest)
    assert frame_file(dirs, "V/000001.png", "V") == out / "walks" / "V" / "frames" / "000001.png"
    assert frame_file(dirs, "L/rgb/1.png", "L") == tmp_path / "lists" / "rgb" / "1.png"
    assert frame_file(dirs, "I/a.jpg", "I") == tmp_path / "images" / "a.jpg"
    assert frame_file(dirs, "I/missing.jpg", "I") is None


def test_a_stored_judgement_of_every_walk_compares_nothing(changed, tmp_path):
    """A valid map whose landmark_changes judge the walks from the first one on (since_walk_id 1): no walk is
    earlier, so its stored statuses say nothing; the command and the report say so instead of listing them as
    changes of a map of "one walk"."""
    out = tmp_path / "out"
    shutil.copytree(changed, out)
    with sqlite3.connect(out / "map.lmap") as db:
        db.execute("UPDATE landmark_changes SET since_walk_id = 1")
    db.close()
    # Statuses other than unknown with no earlier walk are refused (localization would drop 'gone' on no evidence)
    refused = run("validate", out / "map.lmap")
    assert refused.exit_code == 1 and "with no earlier walk to compare, every status is unknown" in refused.output
    with sqlite3.connect(out / "map.lmap") as db:
        db.execute("UPDATE landmark_changes SET status = 'unknown', partner_id = NULL, displacement_x = NULL, "
                   "displacement_y = NULL, displacement_z = NULL")
    db.close()
    assert run("validate", out / "map.lmap").exit_code == 0  # the format allows a judgement of every walk
    result = run("changes", out)
    assert result.exit_code == 0, result.output
    assert result.output.strip() == (f"{out / 'map.lmap'}: 2 walks, but its stored judgement judges all of them "
                                     "(A, B) against no earlier walk: nothing to compare; --since LABEL judges the "
                                     "walks after LABEL")
    document = json.loads(run("changes", out, "--json").output)
    assert document["comparable"] is False and document["landmarks"] == [] and document["summary"] == {}
    assert document["judged"] == ["A", "B"] and document["against"] == []
    assert run("changes", out, "--since", "A").output.splitlines()[-1] == \
        "summary: 1 stable, 1 gone, 1 new, 2 moved, 1 unknown"  # judged again from the evidence
    page = write_report(out).read_text(encoding="utf-8")
    changes = section(page, "changes")
    assert "against no earlier walk: nothing to compare" in changes and '<div class="landmark">' not in changes
    assert "changed landmarks</div>" not in page


def test_many_walks_without_frames_are_named_ten_at_most(changed, tmp_path):
    """A map may list any number of walks (a damaged or hostile one a million): walks without frames in the map are
    named ten at most, then counted, so the output stays a screen whatever the file holds."""
    path = tmp_path / "walks.lmap"
    shutil.copy(changed / "map.lmap", path)
    with sqlite3.connect(path) as db:
        db.executemany("INSERT INTO walks (walk_id, label, source, frames, component) VALUES (?, ?, NULL, 0, 0)",
                       [(i, f"W{i}") for i in range(3, 503)])
        db.execute("UPDATE landmark_changes SET since_walk_id = 502")
    db.close()
    result = run("changes", path)
    assert result.exit_code == 0, result.output
    notes = [line for line in result.output.splitlines() if line.startswith("  note: ")]
    assert len(notes) == 11 and notes[0].startswith("  note: walk W502 has no frames in the map")
    assert notes[-1] == "  note: 490 more walks have no frames in the map either"
    assert len(json.loads(run("changes", path, "--json").output)["notes"]) == 11


def test_frames_are_never_looked_up_beside_a_video_or_a_bag(tmp_path, monkeypatch):
    """A video's or a bag's frames exist only where the build decoded them (walks/LABEL/frames): an image of the
    frame's name in the recording's folder is none of the build's inputs, nor is the working folder that a site's
    joined source text ("A; B") names."""
    out = tmp_path / "out"
    out.mkdir()
    for name in ("000001.png", "1700000000.100000000.jpg"):
        (tmp_path / name).write_bytes(b"not this frame")
    manifest = {"walks": [{"label": "V", "folder": "walks/V", "source": str(tmp_path / "run.mp4"), "kind": "video"},
                          {"label": "R", "folder": "walks/R", "source": str(tmp_path / "run.bag"), "kind": "bag"}],
                "input": {"source": "A; B", "kind": "site"}}
    monkeypatch.chdir(tmp_path)  # "A; B" is relative: its folder is the working one
    dirs = walk_image_dirs(out, manifest)
    assert frame_file(dirs, "V/000001.png", "V") is None
    assert frame_file(dirs, "R/1700000000.100000000.jpg", "R") is None
    one = walk_image_dirs(out, {"input": {"source": str(tmp_path / "run.mp4"), "kind": "video"},
                                "outputs": {"frames": "frames/"}})
    assert frame_file(one, "000001.png", "") is None
    (out / "frames").mkdir()
    (out / "frames" / "000001.png").write_bytes(b"png")
    assert frame_file(one, "000001.png", "") == out / "frames" / "000001.png"


def test_a_frame_is_decoded_only_when_its_header_says_the_cameras_size(tmp_path):
    """The report crops a frame only after its header said the camera's size, in every format a traversal reads
    (a JPEG's frame header after 128 kB of other segments too); a 130 kB JPEG that declares 12000 x 12000 pixels
    behind such segments is never decoded (it took 0.8 GB), nor is a file whose header does not say its size."""
    import resource
    import struct

    from export.changes_view import header_size, read_frame

    class Camera:
        width, height = 64, 48

    image = np.random.default_rng(0).integers(0, 255, (48, 64, 3), np.uint8)
    for suffix in (".png", ".jpg", ".bmp", ".tif", ".ppm", ".pgm"):
        path = tmp_path / f"frame{suffix}"
        assert cv2.imwrite(str(path), image[:, :, 0] if suffix == ".pgm" else image)
        assert header_size(path) == (64, 48), suffix
        assert read_frame(path, Camera) is not None, suffix
    jpeg = (tmp_path / "frame.jpg").read_bytes()
    padding = b"".join(b"\xff\xef" + struct.pack(">H", 65535) + bytes(65533) for _ in range(2))  # APP15 x 2
    far = tmp_path / "far.jpg"
    far.write_bytes(jpeg[:2] + padding + jpeg[2:])
    assert header_size(far) == (64, 48) and read_frame(far, Camera) is not None
    bomb = bytearray(jpeg[:2] + padding + jpeg[2:])
    at = bomb.find(b"\xff\xc0")
    bomb[at + 5:at + 9] = struct.pack(">HH", 12000, 12000)
    (tmp_path / "bomb.jpg").write_bytes(bytes(bomb))
    (tmp_path / "frame.gif").write_bytes(b"GIF89a" + bytes(100))
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    assert header_size(tmp_path / "bomb.jpg") == (12000, 12000)
    assert read_frame(tmp_path / "bomb.jpg", Camera) is None and read_frame(tmp_path / "frame.gif", Camera) is None
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 100_000  # kB: nothing near 0.4 GB


def test_a_landmark_without_a_stored_status_is_not_called_stable(changed, tmp_path):
    """landmark_changes emptied (or some rows deleted: the format allows a map without statuses): the command said
    "no changes: every landmark is stable" with a summary of 0 stable; now the stored split is judged again from
    the evidence, with a note, and the report's glance and section agree with it."""
    stored = json.loads(run("changes", changed, "--json").output)
    for where in ("", " WHERE status = 'gone'"):
        out = tmp_path / f"out{len(where)}"
        shutil.copytree(changed, out)
        with sqlite3.connect(out / "map.lmap") as db:
            db.execute(f"DELETE FROM landmark_changes{where}")
        db.close()
        assert run("validate", out / "map.lmap").exit_code == 0
        document = json.loads(run("changes", out, "--json").output)
        assert document["landmarks"] == stored["landmarks"] and document["summary"] == stored["summary"]
        missing = 6 if not where else 1
        assert document["notes"] == [f"the map stores no status for {missing} of its 6 landmarks: every status "
                                     "judged again from its evidence"]
        page = write_report(out).read_text(encoding="utf-8")
        assert "<div><b>1 gone, 1 new, 2 moved</b>changed landmarks</div>" in page
        assert sorted(int(i) for i in re.findall(r'<div class="landmark"><b>#(\d+)</b>', section(page, "changes"))) \
            == [2, 3, 4, 5]


def test_many_walks_are_counted_not_listed_in_lines_and_the_report(changed, tmp_path):
    """500 walks (without frames: a damaged or hostile map may list a million): the first line and the report name
    20 labels and count the rest (the report's changes section was 44 MB for a million walks); --json still lists
    every one."""
    out = tmp_path / "out"
    shutil.copytree(changed, out)
    with sqlite3.connect(out / "map.lmap") as db:
        db.executemany("INSERT INTO walks (walk_id, label, source, frames, component) VALUES (?, ?, NULL, 0, 0)",
                       [(i, f"W{i}") for i in range(3, 503)])
        db.execute("UPDATE landmark_changes SET since_walk_id = 502")
    db.close()
    first = run("changes", out).output.splitlines()[0]
    assert first.endswith(": W502 judged against A, B, W3, W4, W5, W6, W7, W8, W9, W10, W11, W12, W13, W14, W15, "
                          "W16, W17, W18, W19, W20 and 481 more (the latest walk, as the build judged it)"), first
    assert len(json.loads(run("changes", out, "--json").output)["against"]) == 501
    changes = section(write_report(out).read_text(encoding="utf-8"), "changes")
    assert "W20 and 481 more" in changes and "W21," not in changes
    assert len(re.sub(r"data:image/[a-z]+;base64,[^\"]+", "", changes)) < 20_000
