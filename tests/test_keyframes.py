"""Keyframes from the live tracker's points (mapper.keyframes) and the registration of every other frame into the
keyframes' model (mapper.sfm.register)."""

from __future__ import annotations

import numpy as np
import pytest

from landmarks.tracker import TrackedPoints
from mapper import sfm
from mapper.camera import from_opencv
from mapper.detect import read_tracks, run_detection
from mapper.errors import InputError
from mapper.keyframes import (EVERY_FRAME, FIRST, LAST, MAX_GAP, PARALLAX, SURVIVAL, KeyframeOptions,
                              select_keyframes)
from mapper.poses import trajectory_error
from mapper.traversal import open_traversal
from tests.scenes import write_room_walk


def points(ids, xy) -> TrackedPoints:
    ids = np.asarray(ids, dtype=np.int64)
    return TrackedPoints(ids, np.asarray(xy, dtype=np.float32).reshape(-1, 2), np.zeros(len(ids), np.int8))


def walk(num_frames: int, shift_px: float = 0.0, replaced_per_frame: int = 0, num_points: int = 200,
         width: float = 640.0) -> tuple[list[str], dict[str, TrackedPoints]]:
    """Tracks of a camera panning ``shift_px`` per frame (points leave at the image edge and new ones with new ids
    enter at the other), with ``replaced_per_frame`` points lost and replaced by new ids in every frame."""
    rng = np.random.default_rng(0)
    ids = np.arange(num_points)
    xy = np.column_stack([rng.uniform(0, width, num_points), rng.uniform(0, 480, num_points)])
    next_id = num_points
    names, tracks = [], {}
    for i in range(num_frames):
        name = f"{i:04d}.png"
        names.append(name)
        tracks[name] = points(ids, xy)
        xy = xy + [shift_px, 0.0]
        lost = xy[:, 0] >= width
        lost[rng.choice(num_points, replaced_per_frame, replace=False)] = True
        xy[lost] = np.column_stack([rng.uniform(0, max(shift_px, 1.0), lost.sum()), rng.uniform(0, 480, lost.sum())])
        ids = ids.copy()
        ids[lost] = np.arange(next_id, next_id + lost.sum())
        next_id += int(lost.sum())
    return names, tracks


def test_a_still_camera_gives_keyframes_only_at_the_maximum_gap():
    names, tracks = walk(50)
    selection = select_keyframes(names, tracks, KeyframeOptions(max_gap=10, min_walk_frames=0))
    assert selection.names == [names[i] for i in (0, 10, 20, 30, 40, 49)]
    assert selection.choices[0].reasons == [FIRST] and selection.choices[-1].reasons == [LAST]
    assert all(c.reasons == [MAX_GAP] for c in selection.choices[1:-1])
    assert all(c.survival == 1.0 and c.parallax_px == 0.0 for c in selection.choices[1:-1])
    assert selection.gap_distribution() == {"min": 9, "median": 10.0, "max": 10, "histogram": {"9": 1, "10": 4}}


def test_a_fast_pan_gives_many_keyframes_and_a_slow_one_few():
    options = KeyframeOptions(max_parallax_px=40.0, min_survival=0.3, max_gap=30, min_walk_frames=0)
    names, fast = walk(60, shift_px=25.0)
    _, slow = walk(60, shift_px=2.0)
    fast_selection = select_keyframes(names, fast, options)
    slow_selection = select_keyframes(names, slow, options)
    assert fast_selection.gaps.count(2) >= 25  # 50 px after two frames: over 40 px every second frame
    assert PARALLAX in fast_selection.reason_counts() and fast_selection.reason_counts()[PARALLAX] >= 25
    assert len(slow_selection.choices) <= 4  # 40 px take 21 frames: frames 0, 21, 42 and the last
    assert len(fast_selection.choices) > 5 * len(slow_selection.choices)


def test_lost_points_make_a_keyframe_when_survival_drops():
    names, tracks = walk(40, replaced_per_frame=20)  # 10 % of the points lost per frame, no motion
    selection = select_keyframes(names, tracks, KeyframeOptions(min_survival=0.5, max_gap=100, min_walk_frames=0))
    middle = selection.choices[1:-1]
    assert middle and all(c.reasons == [SURVIVAL] and c.survival < 0.5 for c in middle)
    assert all(6 <= g <= 8 for g in selection.gaps[:-1])  # 0.9^7 = 0.48: about every 7th frame


def test_the_maximum_gap_and_the_first_and_last_frames_hold_whatever_the_motion():
    for shift, replaced in ((0.0, 0), (3.0, 5), (30.0, 40)):
        names, tracks = walk(37, shift_px=shift, replaced_per_frame=replaced)
        for max_gap in (1, 4, 7):
            selection = select_keyframes(names, tracks, KeyframeOptions(max_gap=max_gap, min_walk_frames=0))
            assert selection.names[0] == names[0] and selection.names[-1] == names[-1]
            assert max(selection.gaps) <= max_gap
            assert [c.index for c in selection.choices] == sorted({c.index for c in selection.choices})
    names, tracks = walk(5)
    assert select_keyframes(names, tracks, KeyframeOptions(max_gap=1)).names == names
    assert select_keyframes(names, tracks, KeyframeOptions(enabled=False)).names == names
    assert select_keyframes(names[:1], tracks).names == names[:1]
    names, tracks = walk(31)  # under min_walk_frames (32): every frame, said so
    short = select_keyframes(names, tracks, KeyframeOptions(max_gap=10))
    assert short.names == names and short.reason_counts()[EVERY_FRAME] == 30
    assert len(select_keyframes(names, tracks, KeyframeOptions(max_gap=10, min_walk_frames=31)).names) == 4


def test_a_frame_without_tracks_and_bad_options_are_refused():
    names, tracks = walk(5)
    del tracks[names[2]]
    with pytest.raises(InputError, match="1 of 5 frames have no tracked points"):
        select_keyframes(names, tracks)
    with pytest.raises(InputError, match="max_gap must be 1 or more"):
        select_keyframes(names[:2], tracks, KeyframeOptions(max_gap=0))


def test_a_frame_that_loses_its_view_is_a_keyframe():
    """A frame where no point of the last keyframe survives (a cut, a blur): survival 0, no parallax."""
    names, tracks = walk(10)
    tracks[names[4]] = points(np.arange(1000, 1100), np.zeros((100, 2)))
    choice = next(c for c in select_keyframes(names, tracks, KeyframeOptions(max_gap=20, min_walk_frames=0)).choices
                  if c.index == 4)
    assert choice.reasons == [SURVIVAL] and choice.survival == 0.0 and choice.parallax_px is None


@pytest.mark.slow
def test_keyframes_then_registration_register_every_rendered_frame(tmp_path):
    """The tracker picks keyframes on rendered frames with known poses; SfM maps them, PnP registers the rest
    into the same model (with observations): every frame registered, close to the truth."""
    K, truth = write_room_walk(tmp_path / "images", num_frames=24)
    traversal = open_traversal(tmp_path / "images")
    camera = from_opencv(K, None, traversal.width, traversal.height, source="test")
    run_detection(traversal, tmp_path / "detect", progress=False)
    selection = select_keyframes(traversal.names(), read_tracks(tmp_path / "detect"),
                                 KeyframeOptions(max_gap=4, min_walk_frames=0))
    keyframes = selection.names
    assert 6 <= len(keyframes) <= 14 and max(selection.gaps) <= 4
    options = sfm.SfmOptions(seed=3)
    database, log = tmp_path / "db.db", tmp_path / "log.txt"
    sfm.extract_features(database, traversal, camera, options, log, progress=False, names=keyframes)
    sfm.match_walk(database, keyframes, options, tmp_path / "work", log, progress=False)
    model, report = sfm.reconstruct_walk(database, traversal, camera, tmp_path, options, log, progress=False,
                                         names=keyframes)
    assert report.registered == len(keyframes)
    keyframe_points = model.num_points3D()
    registration = sfm.register_frames(database, model, traversal, camera, keyframes, options,
                                       work_dir=tmp_path / "work", log_path=log, progress=False, report=report)
    assert registration.frames == 24 - len(keyframes) and registration.registered == registration.frames
    assert not registration.unregistered and report.registered == 24 and report.num_frames == 24
    assert registration.median_inliers >= 100
    poses = sfm.world_from_cam_poses(model)
    assert sorted(poses) == traversal.names()
    assert trajectory_error(poses, truth).rmse < 0.02  # metres, over a 2.8 m walk
    # The registered frames hold observations of the keyframes' points (what the landmark labelling projects), and
    # their own matches add points (triangulated with the poses fixed).
    assert model.num_points3D() > keyframe_points
    assert registration.triangulation["points_after"] == model.num_points3D()
    point_map = sfm.point_map(model, database, traversal.names())
    assert len(point_map.keyframes) == 24
    observed = np.bincount(point_map.obs_frame, minlength=24)
    assert observed.min() >= 100
    assert model.compute_mean_reprojection_error() < 1.0


def test_a_frame_that_cannot_be_registered_is_reported_with_a_reason(tmp_path):
    """A blank frame between keyframes: too few features, reported, not dropped; the others register."""
    import cv2

    K, truth = write_room_walk(tmp_path / "images", num_frames=8)
    cv2.imwrite(str(tmp_path / "images" / "00003.png"), np.full((360, 480), 128, np.uint8))
    traversal = open_traversal(tmp_path / "images")
    camera = from_opencv(K, None, traversal.width, traversal.height, source="test")
    names = traversal.names()
    keyframes = [names[i] for i in (0, 2, 4, 5, 7)]
    options = sfm.SfmOptions(seed=0)
    database, log = tmp_path / "db.db", tmp_path / "log.txt"
    sfm.extract_features(database, traversal, camera, options, log, progress=False, names=keyframes)
    sfm.match_walk(database, keyframes, options, tmp_path / "work", log, progress=False)
    model, report = sfm.reconstruct_walk(database, traversal, camera, tmp_path, options, log, progress=False,
                                         names=keyframes)
    registration = sfm.register_frames(database, model, traversal, camera, keyframes, options,
                                       work_dir=tmp_path / "work", log_path=log, progress=False, report=report)
    assert registration.frames == 3 and registration.registered == 2
    [failed] = registration.unregistered
    assert failed.name == "00003.png" and "too few features" in failed.reason
    assert [u.name for u in report.unregistered] == ["00003.png"] and report.registered == 7
    assert report.longest_gap(names) == 1
    poses = sfm.world_from_cam_poses(model)
    assert len(poses) == 7 and trajectory_error(poses, truth).rmse < 0.02  # metres, over a 0.84 m walk


def test_neighbour_keyframes_are_the_nearest_on_each_side():
    names = [f"{i}" for i in range(10)]
    neighbours = sfm.neighbour_keyframes(names, ["0", "3", "6", "9"], 2)
    assert neighbours["1"] == ["0", "3", "6"] and neighbours["4"] == ["3", "0", "6", "9"]
    assert neighbours["8"] == ["6", "3", "9"] and "3" not in neighbours
