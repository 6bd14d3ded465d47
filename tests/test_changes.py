"""What changed between walks (issue 15): the status rules on hand-made evidence, the evidence of a synthetic
two-walk scene (looked / did not look / blocked), and the map file's evidence and change tables."""

from __future__ import annotations

import json
import os
import re
import shutil
import sqlite3
import subprocess
import sys
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from export.errors import MapFormatError
from export.topomap import read_map, validate_map, write_map
from landmarks.changes import (CHANGE_GONE, CHANGE_MOVED, CHANGE_NEW, CHANGE_STABLE, CHANGE_UNKNOWN, ChangeOptions,
                               LandmarkEvidence, compute_evidence, default_later_walks, judge_changes, status_counts)
from landmarks.types import Keyframe, LandmarkMap, MapWalk, PointMap
from mapper.errors import InputError
from mapper.landmark_step import build_landmarks
from mapper.localize import Localizer, LocalizeOptions
from mapper.traversal import Frame, Traversal, open_traversal
from tests.landmark_scenes import HEIGHT, WIDTH, Scene, make_scene, project, render_frames, walk
from tests.mapdata import make_landmark_map
from tests.mapfuzz import drop_unique, execute, relax_schema

ROOT = Path(__file__).resolve().parents[1]
LAST_1_4_COMMIT = "2afe60d"  # the last commit whose writer and reader were schema 1.4

# ------------------------------------------------------------------------------------------- judging


def hand_map(n_landmarks: int = 7) -> LandmarkMap:
    """make_landmark_map's landmarks 10.. over two walks: keyframes 1-4 walk A (id 1), 5-8 walk B (id 2)."""
    m = make_landmark_map(n_landmarks=n_landmarks, seed=3)
    m.walks = [MapWalk(walk_id=1, label="A", frames=4), MapWalk(walk_id=2, label="B", frames=4)]
    for i, k in enumerate(m.keyframes):
        walk = m.walks[0] if i < 4 else m.walks[1]
        k.walk_id, k.name = walk.walk_id, f"{walk.label}/{k.name}"
    return m


def evidence(rows: dict[int, tuple[tuple[int, int], tuple[int, int]]]) -> list[LandmarkEvidence]:
    """landmark id -> ((A expected, A found), (B expected, B found))."""
    return [LandmarkEvidence(landmark_id=lid, walk_id=w + 1, expected=e, found=f)
            for lid, walks in rows.items() for w, (e, f) in enumerate(walks)]


def statuses(changes) -> dict[int, str]:
    return {c.landmark_id: c.status for c in changes}


def test_every_status_from_hand_made_evidence():
    m = hand_map()
    rows = {10: ((8, 7), (6, 5)),  # seen by both: stable
            11: ((8, 8), (6, 0)),  # B looked 6 times like A, never found: gone
            12: ((8, 8), (2, 0)),  # B looked only twice (min_expected 3): unknown, never gone
            13: ((0, 0), (5, 5)),  # A never looked where B found it: unknown, not new
            14: ((7, 0), (5, 4)),  # A looked 7 times, found nothing; B found it: new
            15: ((8, 6), (0, 0)),  # B did not pass: unknown
            16: ((6, 1), (6, 6))}  # A found it once (below min_found) and not nothing: not new, unknown
    changes = judge_changes(m, evidence(rows))
    assert statuses(changes) == {10: CHANGE_STABLE, 11: CHANGE_GONE, 12: CHANGE_UNKNOWN, 13: CHANGE_UNKNOWN,
                                 14: CHANGE_NEW, 15: CHANGE_UNKNOWN, 16: CHANGE_UNKNOWN}
    by_id = {c.landmark_id: c for c in changes}
    gone = by_id[11]
    assert (gone.expected, gone.found, gone.earlier_expected, gone.earlier_found) == (6, 0, 8, 8)
    assert gone.walks == ["A"] and by_id[10].walks == ["A", "B"] and by_id[14].walks == ["B"]
    assert gone.judged_walk_ids == (2,) and gone.partner_id is None and gone.displacement is None
    np.testing.assert_allclose(gone.center, next(lm.center for lm in m.landmarks if lm.landmark_id == 11))
    assert status_counts(changes) == {"stable": 1, "gone": 1, "new": 1, "moved": 0, "unknown": 4}


def test_gone_needs_a_comparable_view_however_many_frames_passed_by():
    m = hand_map(2)
    # B had 40 frames, none like A's views: expected 0 -> unknown; with exactly min_expected: gone
    assert statuses(judge_changes(m, evidence({10: ((9, 9), (0, 0)), 11: ((9, 9), (3, 1))}))) == {
        10: CHANGE_UNKNOWN, 11: CHANGE_GONE}
    strict = ChangeOptions(min_expected=4)
    assert statuses(judge_changes(m, evidence({10: ((9, 9), (0, 0)), 11: ((9, 9), (3, 1))}), options=strict)) == {
        10: CHANGE_UNKNOWN, 11: CHANGE_UNKNOWN}


def test_the_default_split_is_the_last_walk_and_since_takes_any_set():
    m = hand_map(1)
    m.walks.append(MapWalk(walk_id=3, label="C", frames=4))
    m.keyframes[-1].walk_id, m.keyframes[-1].name = 3, "C/" + m.keyframes[-1].name.split("/", 1)[1]
    assert default_later_walks(m) == {3}
    rows = [LandmarkEvidence(10, 1, 5, 5), LandmarkEvidence(10, 2, 5, 0), LandmarkEvidence(10, 3, 5, 4)]
    assert statuses(judge_changes(m, rows)) == {10: CHANGE_STABLE}  # C (the last) found it
    assert statuses(judge_changes(m, rows, later_walk_ids={2})) == {10: CHANGE_GONE}
    assert statuses(judge_changes(m, rows, later_walk_ids={2, 3})) == {10: CHANGE_STABLE}


def test_nothing_to_judge_with_one_walk_or_no_earlier_walk():
    m = make_landmark_map(n_landmarks=2)  # one implicit walk: every landmark unknown
    one = judge_changes(m, [LandmarkEvidence(10, 1, 5, 5)])
    assert statuses(one) == {10: CHANGE_UNKNOWN, 11: CHANGE_UNKNOWN}
    assert (one[0].expected, one[0].found, one[0].walks, one[0].judged_walk_ids) == (5, 5, ["mapdata"], (1,))  # labelled from meta source
    assert (one[1].expected, one[1].found, one[1].walks) == (0, 0, [])  # no evidence row: 0 and 0
    two = hand_map(2)
    rows = evidence({10: ((5, 5), (5, 5)), 11: ((5, 5), (5, 0))})
    assert set(statuses(judge_changes(two, rows, later_walk_ids={1, 2})).values()) == {CHANGE_UNKNOWN}
    for wrong in (set(), {3}):
        with pytest.raises(ValueError, match="walks to judge"):
            judge_changes(two, rows, later_walk_ids=wrong)


def make_twins(m: LandmarkMap, a: int, b: int) -> None:
    """Landmark b looks like landmark a: a's patches and point descriptors copied onto b's."""
    a_patches = [p for p in m.patches if p.landmark_id == a]
    b_patches = [p for p in m.patches if p.landmark_id == b]
    for source, target in zip(a_patches, b_patches):
        target.png, target.hsv_histogram = source.png, source.hsv_histogram
    a_points = [p for p in m.points if p.landmark_id == a]
    for source, target in zip(a_points, [p for p in m.points if p.landmark_id == b]):
        target.descriptor = source.descriptor.copy()


def test_a_gone_and_a_new_that_look_alike_are_one_moved_object():
    m = hand_map(4)
    make_twins(m, 10, 11)
    rows = {10: ((8, 8), (6, 0)),  # gone from its place ...
            11: ((7, 0), (5, 5)),  # ... new at another place, the same patches and descriptors: moved
            12: ((8, 8), (6, 0)),  # gone, looks like nothing new: stays gone
            13: ((7, 0), (5, 5))}  # new, looks like nothing gone: stays new
    changes = {c.landmark_id: c for c in judge_changes(m, evidence(rows))}
    assert {k: c.status for k, c in changes.items()} == {10: CHANGE_MOVED, 11: CHANGE_MOVED, 12: CHANGE_GONE,
                                                         13: CHANGE_NEW}
    centre = {lm.landmark_id: lm.center for lm in m.landmarks}
    assert changes[10].partner_id == 11 and changes[11].partner_id == 10
    np.testing.assert_allclose(changes[10].displacement, centre[11] - centre[10])
    np.testing.assert_allclose(changes[11].displacement, centre[10] - centre[11])
    # too far for moved_max_distance: a gone and a new
    far = ChangeOptions(moved_max_distance=0.5 * float(np.linalg.norm(centre[11] - centre[10])))
    assert statuses(judge_changes(m, evidence(rows), options=far))[10] == CHANGE_GONE
    # alike in patches but not in descriptors: not moved
    for p in m.points:
        if p.landmark_id == 11:
            p.descriptor = np.random.default_rng(p.point_id).integers(0, 256, 128).astype(np.uint8)
    assert statuses(judge_changes(m, evidence(rows)))[11] == CHANGE_NEW


def test_moved_pairs_each_landmark_once_best_first():
    m = hand_map(3)
    make_twins(m, 10, 11)
    make_twins(m, 10, 12)
    rows = {10: ((8, 8), (6, 0)), 11: ((7, 0), (5, 5)), 12: ((7, 0), (5, 5))}
    result = statuses(judge_changes(m, evidence(rows)))
    assert result[10] == CHANGE_MOVED and sorted([result[11], result[12]]) == [CHANGE_MOVED, CHANGE_NEW]


def test_options_out_of_range_are_refused():
    with pytest.raises(ValueError, match="distance_ratio"):
        judge_changes(hand_map(1), [], options=replace(ChangeOptions(), distance_ratio=0.5))


# ------------------------------------------------------------------------------------------- evidence

CRATE, POSTER, PLANT, LAMP = 0, 1, 2, 3  # tests.landmark_scenes.default_objects()
NUM_FRAMES = 24
REMOVED = range(0, 12)  # B frames: walk A's poses, the crate taken away; the poster's points not tracked in 0-5
AWAY = range(12, 18)  # B frames: A's positions, facing the other way
BLOCKED = range(18, 24)  # B frames: A's poses, a screen of points between them and the plant


def turned_around(pose: np.ndarray) -> np.ndarray:
    out = pose.copy()
    out[:3, :3] = np.diag([-1.0, 1.0, -1.0]) @ pose[:3, :3]  # 180 degrees about the world's vertical (y)
    return out


def projected_box(pose: np.ndarray, xyz: np.ndarray, margin: float = 6.0):
    xy, visible = project(pose, xyz)
    if visible.sum() < 10:
        return None
    pts = xy[visible]
    return (max(0.0, pts[:, 0].min() - margin), max(0.0, pts[:, 1].min() - margin),
            min(WIDTH - 0.5, pts[:, 0].max() + margin), min(HEIGHT - 0.5, pts[:, 1].max() + margin))


@dataclass
class Site:
    scene: Scene
    landmark_map: LandmarkMap
    point_map: PointMap  # walks A and B, the screen observed by B
    unscreened: PointMap  # the same without the screen's observations
    boxes: dict[str, list]
    folder: Path
    landmark_of: dict[int, int]  # scene object -> landmark id

    def read_image(self, name: str) -> np.ndarray | None:
        return cv2.imread(str(self.folder / name))


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Site:
    """Walk A = tests.landmark_scenes' walk (its landmarks built by build_landmarks), walk B = REMOVED + AWAY +
    BLOCKED frames, with its rendered frames (the crate not painted) and detector boxes."""
    folder = tmp_path_factory.mktemp("changes")
    scene = make_scene(num_frames=NUM_FRAMES)
    render_frames(scene, folder / "A")
    landmark_map, _ = build_landmarks(scene.point_map, open_traversal(folder / "A"), scene.detections(),
                                      progress=False)
    pm = scene.point_map
    owner = scene.object_of_point
    landmark_of = {}
    for lm in landmark_map.objects:
        owners = set(owner[np.searchsorted(pm.point_ids, lm.point_ids)].tolist())
        assert len(owners) == 1
        landmark_of[owners.pop()] = lm.landmark_id
    assert sorted(landmark_of) == [CRATE, POSTER, PLANT, LAMP]
    # the screen: a disc of points 40 % of the way from the BLOCKED frames' middle camera to the plant
    rng = np.random.default_rng(7)
    poses = walk(NUM_FRAMES)
    middle = np.mean([poses[k][:3, 3] for k in BLOCKED], axis=0)
    plant = scene.objects[PLANT].centre
    screen_centre = middle + 0.4 * (plant - middle)
    screen = screen_centre + rng.uniform(-0.25, 0.25, (300, 3)) * [1.0, 1.0, 0.05]
    xyz = np.vstack([pm.xyz, screen])
    owner_all = np.concatenate([owner, np.full(len(screen), -4)])
    b_poses = [turned_around(p) if k in AWAY else p for k, p in enumerate(poses)]
    a_keyframes = [replace(k, name=f"A/{k.name}", walk_id=1) for k in pm.keyframes]
    b_keyframes = [Keyframe(keyframe_id=100 + k, name=f"B/{k:05d}.png", index=NUM_FRAMES + k, camera_id=1,
                            world_from_cam=pose, walk_id=2) for k, pose in enumerate(b_poses)]
    frames, points, pixels = [pm.obs_frame], [pm.obs_point], [pm.obs_xy]
    screen_rows = []
    boxes = {k.name: list(scene.boxes[k.name.split("/")[1]]) for k in a_keyframes}
    for k, pose in enumerate(b_poses):
        xy, visible = project(pose, xyz)
        visible &= owner_all != CRATE  # the crate is gone
        if k in BLOCKED:
            visible &= owner_all != PLANT  # behind the screen
        else:
            visible &= owner_all != -4
        if k in range(0, 6):
            visible &= owner_all != POSTER  # its tracks not joined: only the box and the patch test find it
        idx = np.flatnonzero(visible)
        frames.append(np.full(len(idx), NUM_FRAMES + k, np.int32))
        points.append(idx.astype(np.int32))
        pixels.append(xy[idx].astype(np.float32))
        screen_rows.append(np.flatnonzero(owner_all[idx] == -4) + sum(len(p) for p in points[:-1]))
        frame_boxes = [projected_box(pose, pm.xyz[owner == i]) for i in range(len(scene.objects))
                       if not (k in BLOCKED and i == PLANT)]  # the crate's box stays: a false box on the background
        boxes[b_keyframes[k].name] = [b for b in frame_boxes if b is not None]
    n = len(xyz)
    point_map = replace(pm, point_ids=np.concatenate([pm.point_ids, 10**6 + np.arange(len(screen))]), xyz=xyz,
                        rgb=np.full((n, 3), 128, np.uint8), reprojection_error=np.full(n, 0.5),
                        descriptors=np.zeros((n, 128), np.uint8), obs_frame=np.concatenate(frames),
                        obs_point=np.concatenate(points), obs_xy=np.concatenate(pixels),
                        keyframes=a_keyframes + b_keyframes)
    keep = np.ones(len(point_map.obs_frame), bool)
    keep[np.concatenate(screen_rows)] = False
    unscreened = replace(point_map, obs_frame=point_map.obs_frame[keep], obs_point=point_map.obs_point[keep],
                         obs_xy=point_map.obs_xy[keep])
    landmark_map.keyframes = a_keyframes + b_keyframes
    landmark_map.walks = [MapWalk(walk_id=1, label="A", frames=NUM_FRAMES), MapWalk(walk_id=2, label="B",
                                                                                      frames=NUM_FRAMES)]
    # walk B's frames as rendered: every object but the crate (object indices keep their textures)
    b_scene = replace(scene, point_map=replace(pm, keyframes=[replace(k, name=k.name.split("/")[1])
                                                             for k in b_keyframes]),
                      object_of_point=np.where(owner == CRATE, -3, owner))
    render_frames(b_scene, folder / "B", seed=1)
    return Site(scene, landmark_map, point_map, unscreened, boxes, folder, landmark_of)


def b_frames(site: Site, frames: range) -> np.ndarray:
    return np.array([NUM_FRAMES + k for k in frames])


def test_evidence_of_a_second_walk_that_looks_turns_away_and_is_blocked(site):
    seen = []
    rows = compute_evidence(site.landmark_map, site.point_map, site.boxes, site.read_image, ChangeOptions(), seen)
    s = seen[0]
    column = {lm.landmark_id: j for j, lm in enumerate(site.landmark_map.objects)}
    crate, poster, plant, lamp = (column[site.landmark_of[i]] for i in (CRATE, POSTER, PLANT, LAMP))
    assert len(rows) == 2 * 4 and {(r.landmark_id, r.walk_id) for r in rows} == {
        (lid, w) for lid in site.landmark_of.values() for w in (1, 2)}
    # walk A: its own views, every one found
    for r in rows:
        if r.walk_id == 1:
            assert r.found == r.expected > 0
    # facing away: looked at nothing
    assert not s.comparable[b_frames(site, AWAY)].any() and not s.expected[b_frames(site, AWAY)].any()
    # the crate's place looked at like A did, the crate not there: expected, never found (its false box fails)
    removed = b_frames(site, REMOVED)
    assert s.expected[removed, crate].sum() >= 5 and not s.found[removed, crate].any()
    # the poster's points not tracked in B 0-5: found by its box and the patch test
    untracked = b_frames(site, range(0, 6))
    assert not s.found_by_points[untracked, poster].any()
    assert s.found_by_patch[untracked, poster][s.comparable[untracked, poster]].all()
    assert s.comparable[untracked, poster].sum() >= 4
    # the plant behind the screen: comparable, blocked, not expected
    blocked = b_frames(site, BLOCKED)
    assert s.comparable[blocked, plant].all() and s.blocked[blocked, plant].all()
    assert not s.expected[blocked, plant].any()
    assert not s.blocked[blocked, lamp].any()  # the screen is not in front of the lamp
    by_key = {(r.landmark_id, r.walk_id): r for r in rows}
    assert by_key[site.landmark_of[PLANT], 2].expected == by_key[site.landmark_of[PLANT], 2].found > 0  # B 9-11
    changes = {c.landmark_id: c.status for c in judge_changes(site.landmark_map, rows)}
    assert changes == {site.landmark_of[CRATE]: CHANGE_GONE, site.landmark_of[POSTER]: CHANGE_STABLE,
                       site.landmark_of[PLANT]: CHANGE_STABLE, site.landmark_of[LAMP]: CHANGE_STABLE}


def test_without_the_screen_the_plant_is_expected_and_without_images_the_poster_only_by_points(site):
    seen = []
    compute_evidence(site.landmark_map, site.unscreened, None, None, ChangeOptions(), seen)
    s = seen[0]
    column = {lm.landmark_id: j for j, lm in enumerate(site.landmark_map.objects)}
    plant, poster = column[site.landmark_of[PLANT]], column[site.landmark_of[POSTER]]
    blocked = b_frames(site, BLOCKED)
    assert not s.blocked[blocked, plant].any() and s.expected[blocked, plant].all()
    assert not s.found[blocked, plant].any()  # hidden points, no patch test: expected, not found
    untracked = b_frames(site, range(0, 6))
    assert not s.found_by_patch.any() and not s.found[untracked, poster].any()


def test_a_view_unlike_the_landmarks_own_is_not_expected(site):
    seen = []
    near = ChangeOptions(distance_ratio=1.0, max_angle_deg=1.0)
    compute_evidence(site.landmark_map, site.unscreened, None, None, near, seen)
    wide = []
    compute_evidence(site.landmark_map, site.unscreened, None, None, ChangeOptions(), wide)
    assert seen[0].comparable.sum() < wide[0].comparable.sum()
    # A's and B's REMOVED frames share poses: an angle of 1 degree still takes them, B's turned frames never
    removed = b_frames(site, REMOVED)
    assert seen[0].comparable[removed].sum() > 0


# ------------------------------------------------------------------------------------------- the map file

def judged_map() -> LandmarkMap:
    """hand_map with evidence and the statuses judge_changes gives: 10 stable, 11 + 12 moved (twins), 13 gone,
    14 unknown; 15 and 16 have no evidence row in walk B."""
    m = hand_map(7)
    make_twins(m, 11, 12)
    m.evidence = evidence({10: ((8, 7), (6, 5)), 11: ((8, 8), (6, 0)), 12: ((7, 0), (5, 5)), 13: ((8, 8), (6, 0)),
                           14: ((0, 0), (0, 0))})
    m.evidence += [LandmarkEvidence(15, 1, 4, 4), LandmarkEvidence(16, 1, 3, 0)]
    m.changes = judge_changes(m, m.evidence)
    return m


def test_evidence_and_changes_round_trip_through_the_map_file(tmp_path):
    m = judged_map()
    assert statuses(m.changes) == {10: CHANGE_STABLE, 11: CHANGE_MOVED, 12: CHANGE_MOVED, 13: CHANGE_GONE,
                                   14: CHANGE_UNKNOWN, 15: CHANGE_UNKNOWN, 16: CHANGE_UNKNOWN}
    path = tmp_path / "map.lmap"
    summary = write_map(m, path)
    assert summary.changes == {"stable": 1, "gone": 1, "new": 0, "moved": 2, "unknown": 3}
    assert "changes    1 stable, 1 gone, 0 new, 2 moved, 3 unknown" in summary.format_text()
    back = read_map(path)
    assert back.evidence == sorted(m.evidence, key=lambda e: (e.landmark_id, e.walk_id))
    assert len(back.changes) == len(m.changes)
    for got, want in zip(back.changes, sorted(m.changes, key=lambda c: c.landmark_id)):
        assert (got.landmark_id, got.status, got.walks, got.expected, got.found, got.earlier_expected,
                got.earlier_found, got.partner_id, got.judged_walk_ids) == (
            want.landmark_id, want.status, want.walks, want.expected, want.found, want.earlier_expected,
            want.earlier_found, want.partner_id, want.judged_walk_ids)
        np.testing.assert_allclose(got.center, want.center)
        if want.displacement is None:
            assert got.displacement is None
        else:
            np.testing.assert_allclose(got.displacement, want.displacement)
    # the stored evidence judges any split again: the same statuses as the build's
    assert statuses(judge_changes(back, back.evidence)) == statuses(m.changes)
    connection = sqlite3.connect(path)
    assert connection.execute("SELECT DISTINCT since_walk_id FROM landmark_changes").fetchall() == [(2,)]
    connection.close()


def test_a_one_walk_map_and_a_map_without_evidence(tmp_path):
    m = make_landmark_map(n_landmarks=3)
    path = tmp_path / "none.lmap"
    summary = write_map(m, path)  # no evidence, no statuses: valid, and read back as such
    assert summary.changes == {} and "  changes  " not in summary.format_text()
    back = read_map(path)
    assert back.evidence == [] and back.changes == []
    m.evidence = [LandmarkEvidence(lm.landmark_id, 1, 4, 3) for lm in m.objects]
    m.changes = judge_changes(m, m.evidence)
    summary = write_map(m, tmp_path / "one.lmap")
    assert summary.changes["unknown"] == 3 and "  changes  " not in summary.format_text()  # one walk: nothing compared
    assert [c.status for c in read_map(tmp_path / "one.lmap").changes] == [CHANGE_UNKNOWN] * 3


@pytest.mark.parametrize("case, message", [
    ("found above expected", "found 5 > expected 4"),
    ("evidence of the ground", "not a landmark"),
    ("evidence of a walk not in the map", "not a landmark (the ground has none) or not a walk"),
    ("evidence twice", "duplicate evidence rows"),
    ("status of the ground", "not a landmark of the map"),
    ("unknown status", "status 'vanished'"),
    ("moved without partner", "a moved landmark has a partner and a displacement"),
    ("partner not paired back", "is not a moved landmark paired with it"),
    ("wrong displacement", "is not its partner's centre minus its own"),
    ("not a suffix of the walks", "the map file stores the walks from one walk on"),
    ("two judgements", "judged for several sets of walks"),
])
def test_the_writer_refuses_inconsistent_evidence_and_changes(tmp_path, case, message):
    m = judged_map()
    from landmarks.types import KIND_GROUND, Landmark
    m.landmarks.append(Landmark(landmark_id=99, kind=KIND_GROUND, center=np.zeros(3), axes=np.eye(3),
                                extent=np.ones(3), normal=np.array([0.0, 0.0, 1.0]), colour_name="grey",
                                hsv_histogram=np.full(256, 1 / 256, np.float32), size=1.0, num_views=0))
    change = {c.landmark_id: c for c in m.changes}
    if case == "found above expected":
        m.evidence.append(LandmarkEvidence(15, 2, 4, 5))
    elif case == "evidence of the ground":
        m.evidence.append(LandmarkEvidence(99, 1, 4, 1))
    elif case == "evidence of a walk not in the map":
        m.evidence.append(LandmarkEvidence(15, 7, 4, 1))
    elif case == "evidence twice":
        m.evidence.append(LandmarkEvidence(10, 1, 4, 1))
    elif case == "status of the ground":
        m.changes.append(replace(change[10], landmark_id=99))
    elif case == "unknown status":
        change[10].status = "vanished"
    elif case == "moved without partner":
        change[10].status = CHANGE_MOVED
    elif case == "partner not paired back":
        change[12].partner_id = 10
    elif case == "wrong displacement":
        change[11].displacement = change[11].displacement + 0.01
    elif case == "not a suffix of the walks":
        for c in m.changes:
            c.judged_walk_ids = (1,)
    elif case == "two judgements":
        change[10].judged_walk_ids = (1, 2)
    with pytest.raises(ValueError, match=re.escape(message)):
        write_map(m, tmp_path / "map.lmap")
    assert not (tmp_path / "map.lmap").exists()


@pytest.mark.parametrize("statements, rule, words", [
    (["UPDATE landmark_evidence SET found = expected + 1 WHERE landmark_id = 10 AND walk_id = 2"], "changes",
     "found = 7 > expected = 6"),
    (["UPDATE landmark_changes SET status = 'vanished' WHERE landmark_id = 10"], "changes", "status 'vanished'"),
    (["UPDATE landmark_changes SET since_walk_id = 1 WHERE landmark_id = 10"], "changes", "a map stores one judgement"),
    (["UPDATE landmark_changes SET partner_id = NULL WHERE landmark_id = 11"], "changes",
     "a moved landmark has a partner_id"),
    (["UPDATE landmark_changes SET displacement_z = displacement_z + 0.5 WHERE landmark_id = 12"], "changes",
     "is not its partner's centre minus its own"),
    (["UPDATE landmark_changes SET status = 'gone', partner_id = NULL, displacement_x = NULL, displacement_y = NULL, "
      "displacement_z = NULL WHERE landmark_id = 12"], "changes", "which is not a moved landmark paired with it"),
    (["UPDATE landmark_changes SET partner_id = 77 WHERE landmark_id = 11"], "references",
     "partner_id 77 refers to no row of landmarks"),
    (["UPDATE landmark_evidence SET walk_id = 9 WHERE landmark_evidence_id = 1"], "references",
     "walk_id 9 refers to no row of walks"),
    (["INSERT INTO landmark_changes (landmark_id, since_walk_id, status) VALUES (10, 2, 'stable')"], "unique",
     "have the same landmark_id (10)"),
    (["DROP TABLE landmark_evidence"], "tables", "table landmark_evidence is missing"),
])
def test_the_validator_refuses_damaged_evidence_and_changes(tmp_path, statements, rule, words):
    path = tmp_path / "map.lmap"
    write_map(judged_map(), path)
    relax_schema(path)
    if rule == "unique":
        drop_unique(path, "landmark_changes")
    execute(path, *statements)
    with pytest.raises(MapFormatError) as raised:
        validate_map(path)
    assert raised.value.rule == rule and words in str(raised.value)


def test_a_1_4_file_reads_with_no_evidence_and_the_1_4_code_reads_a_1_5_file(tmp_path):
    path = tmp_path / "map.lmap"
    write_map(judged_map(), path)
    older = tmp_path / "older.lmap"
    shutil.copy(path, older)
    execute(older, "DROP TABLE landmark_changes", "DROP TABLE landmark_evidence",
            "UPDATE meta SET value = '1.4' WHERE key = 'schema_version'", "PRAGMA user_version = 1004")
    back = read_map(older)
    assert back.evidence == [] and back.changes == [] and validate_map(older).changes == {}
    if shutil.which("git") is None:
        pytest.skip("git is not installed: the 1.4 code comes from the repository's history")
    old_code = tmp_path / "code-1.4"
    old_code.mkdir()
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", LAST_1_4_COMMIT, "export", "landmarks"],
                             capture_output=True, timeout=60)
    if archive.returncode != 0:
        pytest.skip(f"commit {LAST_1_4_COMMIT} is not in this checkout's history (a shallow clone?)")
    subprocess.run(["tar", "-x", "-C", str(old_code)], input=archive.stdout, check=True, timeout=60)
    code = ("from export import schema; from export.topomap import read_map, validate_map; "
            f"m = read_map({str(path)!r}); s = validate_map({str(path)!r}); "
            "print(schema.SCHEMA_VERSION, s.schema_version, len(m.landmarks), len(m.walks))")
    result = subprocess.run([sys.executable, "-c", code], cwd=old_code, capture_output=True, text=True, timeout=120,
                            env={**os.environ, "PYTHONPATH": str(old_code)})
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.split() == ["1.4", "1.5", "7", "2"]


# ------------------------------------------------------------------------------------------- localization

def test_localization_leaves_out_gone_landmarks_unless_kept():
    m = judged_map()
    # 13 is gone; 11 is the old place of the moved pair 11 + 12 (A found it, B did not): both left out, 12 (its new
    # place) kept
    gone = {c.landmark_id for c in m.changes if c.status == CHANGE_GONE} | {11}
    assert gone == {11, 13}
    default = Localizer.from_landmark_map(m)
    assert 12 in set(default.point_landmark.tolist())
    assert gone.isdisjoint(set(default.point_landmark.tolist()))
    assert set(default.point_landmark.tolist()) == {p.landmark_id for p in m.points} - gone
    kept = Localizer.from_landmark_map(m, LocalizeOptions(keep_gone=True))
    assert gone <= set(kept.point_landmark.tolist()) and len(kept.point_xyz) == len(m.points)
    for c in m.changes:
        c.status = CHANGE_GONE if c.landmark_id in {lm.landmark_id for lm in m.objects} else c.status
        c.partner_id = c.displacement = None
    with pytest.raises(InputError, match="--keep-gone"):
        Localizer.from_landmark_map(m)


def test_localization_judges_a_moved_old_place_with_the_builds_min_found():
    """The old place of a moved pair is left out when the judged walks found it fewer than min_found times: the
    build's min_found, recorded in the map, not the default (2)."""
    m = judged_map()
    old_place = next(c for c in m.changes if c.landmark_id == 11)
    old_place.found = 2  # found twice by the judged walk: "there" by the default min_found 2, not by 3
    assert 11 in set(Localizer.from_landmark_map(m).point_landmark.tolist())
    m.build_options = {**m.build_options, "changes": {**(m.build_options.get("changes") or {}), "min_found": 3}}
    assert 11 not in set(Localizer.from_landmark_map(m).point_landmark.tolist())


def test_without_detector_boxes_the_projected_box_is_patch_tested(site):
    column = {lm.landmark_id: j for j, lm in enumerate(site.landmark_map.objects)}
    poster, crate = column[site.landmark_of[POSTER]], column[site.landmark_of[CRATE]]
    untracked, removed = b_frames(site, range(0, 6)), b_frames(site, REMOVED)
    seen = []
    rows = compute_evidence(site.landmark_map, site.point_map, None, site.read_image, ChangeOptions(), seen)
    s = seen[0]
    comparable = s.comparable[untracked, poster]
    assert comparable.sum() >= 4 and s.found_by_patch[untracked, poster][comparable].all()
    assert not s.found[removed, crate].any()  # the background where the crate stood does not pass for it
    assert statuses(judge_changes(site.landmark_map, rows))[site.landmark_of[CRATE]] == CHANGE_GONE
    off = []
    compute_evidence(site.landmark_map, site.point_map, None, site.read_image,
                     ChangeOptions(projected_patch_test=False), off)
    assert not off[0].found_by_patch.any()


def test_the_landmark_step_of_two_walks_stores_evidence_and_changes(site, tmp_path):
    """build_landmarks on both walks at once (landmarks clustered over A and B): the crate that only A saw is gone,
    every other object stable; the counts reach the summary and the map file."""
    frames = [Frame(index=i, name=k.name, source_index=i, timestamp=None)
              for i, k in enumerate(site.point_map.keyframes)]
    traversal = Traversal(source=site.folder, kind="images", image_dir=site.folder, frames=frames, width=WIDTH,
                          height=HEIGHT)
    detections = [{"frame": name, "index": i, "detected": True, "points": 0, "boxes": [list(b) for b in boxes]}
                  for i, (name, boxes) in enumerate(site.boxes.items())]
    walks = [{"label": "A", "frames": NUM_FRAMES}, {"label": "B", "frames": NUM_FRAMES}]
    landmark_map, summary = build_landmarks(site.point_map, traversal, detections, out_dir=tmp_path, units="metres",
                                            progress=False, walks=walks)
    by_status = {}
    for change in landmark_map.changes:
        by_status.setdefault(change.status, []).append(change)
    assert sorted(by_status) == [CHANGE_GONE, CHANGE_STABLE] and len(by_status[CHANGE_GONE]) == 1
    crate = np.asarray(site.scene.objects[CRATE].centre)
    assert np.linalg.norm(by_status[CHANGE_GONE][0].center - crate) < 0.2
    assert summary.changes == {"stable": len(landmark_map.objects) - 1, "gone": 1, "new": 0, "moved": 0, "unknown": 0}
    assert summary.changes_judged == "B" and "changes (walk B against the earlier walks): " in summary.format_summary()
    assert json.loads((tmp_path / "landmarks_summary.json").read_text())["changes"] == summary.changes
    assert len(landmark_map.evidence) == 2 * len(landmark_map.objects)
    # the options it was judged with, for lmap changes --since (None, moved_max_distance's default, is not recorded)
    recorded = {k: v for k, v in ChangeOptions().to_dict().items() if v is not None}
    assert landmark_map.build_options["changes"] == recorded
    write_map(landmark_map, tmp_path / "map.lmap")
    back = read_map(tmp_path / "map.lmap")
    assert back.evidence == landmark_map.evidence and back.build_options["changes"] == recorded


def test_a_few_stray_points_of_a_removed_object_do_not_find_it(site):
    """Walk B's REMOVED frames observe 3 of the crate's points (what the wall around a board that was taken away
    gives: points of the old cluster's edge): fewer than found_min_share of what its own views observe."""
    pm = site.point_map
    crate_points = np.flatnonzero(site.scene.object_of_point == CRATE)[:3]
    frames, points, pixels = [pm.obs_frame], [pm.obs_point], [pm.obs_xy]
    for k in REMOVED:
        f = NUM_FRAMES + k
        xy, visible = project(pm.keyframes[f].world_from_cam, pm.xyz[crate_points])
        frames.append(np.full(len(crate_points), f, np.int32))
        points.append(crate_points.astype(np.int32))
        pixels.append(np.clip(xy, 0, [WIDTH - 1, HEIGHT - 1]).astype(np.float32))
    strays = replace(pm, obs_frame=np.concatenate(frames), obs_point=np.concatenate(points),
                     obs_xy=np.concatenate(pixels))
    column = {lm.landmark_id: j for j, lm in enumerate(site.landmark_map.objects)}
    crate, removed = column[site.landmark_of[CRATE]], b_frames(site, REMOVED)
    for options, expect_found in ((ChangeOptions(), False), (ChangeOptions(found_min_share=0.0), True)):
        seen = []
        rows = compute_evidence(site.landmark_map, strays, None, None, options, seen)
        assert seen[0].found_by_points[removed, crate].any() == expect_found
        status = statuses(judge_changes(site.landmark_map, rows, options=options))[site.landmark_of[CRATE]]
        assert status == (CHANGE_STABLE if expect_found else CHANGE_GONE)


def test_the_writer_refuses_a_change_where_nothing_was_compared(tmp_path):
    """A judgement of every walk (no earlier walk) can only say unknown: the writer refuses another status, as the
    validator does (rule changes), so localization never drops a 'gone' landmark that nothing was compared for."""
    m = judged_map()
    every = tuple(sorted(w.walk_id for w in m.walks_or_implicit()))
    for c in m.changes:
        c.judged_walk_ids = every
    with pytest.raises(Exception, match="no earlier walk"):
        write_map(m, tmp_path / "map.lmap")
    for c in m.changes:
        c.status, c.partner_id, c.displacement = CHANGE_UNKNOWN, None, None
    write_map(m, tmp_path / "map.lmap")
    assert {c.status for c in read_map(tmp_path / "map.lmap").changes} == {CHANGE_UNKNOWN}
