"""What changed between walks (issue 15): the status rules on hand-made evidence, the evidence of a synthetic
two-walk scene (looked / did not look / blocked), and the map file's evidence and change tables."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from landmarks.changes import (CHANGE_GONE, CHANGE_MOVED, CHANGE_NEW, CHANGE_STABLE, CHANGE_UNKNOWN, ChangeOptions,
                               LandmarkEvidence, default_later_walks, judge_changes, status_counts)
from landmarks.types import LandmarkMap, MapWalk
from tests.mapdata import make_landmark_map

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
    m = make_landmark_map(n_landmarks=2)  # one implicit walk
    assert judge_changes(m, [LandmarkEvidence(10, 1, 5, 5)]) == []
    two = hand_map(2)
    assert judge_changes(two, evidence({10: ((5, 5), (5, 5))}), later_walk_ids={1, 2}) == []
    assert judge_changes(two, evidence({10: ((5, 5), (5, 5))}), later_walk_ids=set()) == []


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
