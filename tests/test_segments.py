"""Long walks in segments: the plan (a pure function), tasks in processes, the join's correspondence cache, and a
walk split into 3 segments joined into one model, against pycolmap's synthetic ground truth."""

from __future__ import annotations

import time

import numpy as np
import pytest

from mapper import sfm
from mapper.camera import parse_camera_string
from mapper.console import native_log_to
from mapper.errors import InputError
from mapper.poses import trajectory_error
from mapper.sfm import bridging
from mapper.traversal import open_traversal
from tests.test_sfm import CAMERA, synthetic_scene


def test_plan_segments_sizes_overlaps_and_last_segment():
    assert sfm.plan_segments(296, 300, 30) == [(0, 296)]  # fits: one segment, the single-sequence path
    assert sfm.plan_segments(300, 300, 30) == [(0, 300)]
    for frames, size, overlap in [(296, 100, 30), (301, 300, 30), (3000, 300, 30), (1000, 250, 0), (17, 8, 3)]:
        plan = sfm.plan_segments(frames, size, overlap)
        assert plan[0][0] == 0 and plan[-1][1] == frames
        assert all(b - a <= size for a, b in plan), plan
        lengths = [b - a for a, b in plan]
        assert max(lengths) - min(lengths) <= 1, plan  # no short last segment
        for (a1, b1), (a2, b2) in zip(plan, plan[1:]):
            assert b1 - a2 == overlap and a1 < a2 and b1 < b2, plan  # neighbours share exactly `overlap` frames
        # the fewest segments: one fewer could not hold the frames
        assert (len(plan) - 1) * (size - overlap) + overlap < frames
    assert sfm.plan_segments(296, 100, 30) == [(0, 96), (66, 163), (133, 230), (200, 296)]
    with pytest.raises(InputError, match="segment_overlap"):
        sfm.plan_segments(500, 100, 100)
    with pytest.raises(InputError, match="segment_frames"):
        sfm.plan_segments(500, 1, 0)


def test_run_tasks_keeps_task_order_whatever_finishes_first():
    finished = []
    results = sfm.run_tasks(time.sleep, [(1.5,), (0.0,)], workers=2,
                            on_done=lambda index, result: finished.append(index))
    assert results == [None, None]
    assert finished == [1, 0]  # the short task finished first, its result still second
    assert sfm.run_tasks(divmod, [(7, 2), (9, 4)], workers=1) == [(3, 1), (2, 1)]


def _fragments(tmp_path, truth, images, database_path, subsets, options):
    camera = parse_camera_string(CAMERA)
    stats = sfm.read_pair_stats(database_path)
    sfm.measure_triangulation_angles(stats, database_path, camera, options.init_min_inliers)
    fragments = []
    for k, subset in enumerate(subsets):
        pair = sfm.choose_initial_pair(stats, set(subset), options, set())
        with native_log_to(tmp_path / "log.txt"):
            model = sfm.map_fragment(database_path, images, tmp_path / f"frag{k}", pair, subset, options, False,
                                      lambda: None, tmp_path / "log.txt")
        assert model is not None and model.num_reg_images() == len(subset)
        fragments.append(sfm.Fragment(model, (pair.name1, pair.name2), set(subset)))
    return fragments, stats


def test_each_fragment_pairs_correspondences_are_searched_once(tmp_path, monkeypatch):
    """Three fragments bridged in two rounds: the second round reuses the first round's searches."""
    truth, images, database_path = synthetic_scene(tmp_path, frames=12, points=400, with_database=True)
    names = sorted(image.name for image in truth.images.values())
    options = sfm.SfmOptions(seed=0, init_min_inliers=50)
    fragments, stats = _fragments(tmp_path, truth, images, database_path, [names[:5], names[4:9], names[8:]],
                                  options)
    calls = []
    search = bridging._point_correspondences

    def counted(source, target, *args):
        calls.append((id(source), id(target)))
        return search(source, target, *args)

    monkeypatch.setattr(bridging, "_point_correspondences", counted)
    report = sfm.SfmReport(num_frames=12)
    with native_log_to(tmp_path / "log.txt"):
        merged = sfm.merge_fragments(fragments, stats, database_path, options, report)
    assert merged.num_reg_images() == 12 and all(b["joined_to"] for b in report.bridges)
    assert len(calls) == len(set(calls)) == 3  # round 1: 2 pending x 1 placed; round 2: 1 new pair, 1 reused


def test_walk_in_three_segments_joins_into_one_model(tmp_path):
    """15 frames, segments of 7 sharing 3: three segments mapped (here; in two processes: the slow test), joined,
    against the truth."""
    truth, images, database_path = synthetic_scene(tmp_path, frames=15, points=250, with_database=True)
    traversal = open_traversal(images)
    camera = parse_camera_string(CAMERA)
    options = sfm.SfmOptions(seed=0, init_min_inliers=50, segment_frames=7, segment_overlap=3, segment_workers=1)
    assert len(sfm.plan_segments(len(traversal.names()), 7, 3)) == 3
    model, report = sfm.reconstruct_walk(database_path, traversal, camera, tmp_path / "out", options,
                                         tmp_path / "log.txt", progress=False)
    assert report.counts["segments"] == 3
    assert sorted({f["segment"] for f in report.fragments}) == [0, 1, 2]
    assert report.registered == 15 and model.num_reg_images() == 15 and not report.unregistered
    assert len(report.bridges) == len(report.fragments) - 1 and all(b["joined_to"] for b in report.bridges)
    error = trajectory_error(sfm.world_from_cam_poses(model), sfm.world_from_cam_poses(truth))
    assert error.rmse < 0.01 * 5.0
    assert not (tmp_path / "out" / "segments").exists()  # scratch models removed


@pytest.mark.slow
def test_segmented_walk_is_the_same_in_one_process_or_two(tmp_path):
    """Same input and seed: segments mapped in this process one after the other, or two at once in processes,
    give the same map bit for bit."""
    truth, images, database_path = synthetic_scene(tmp_path, frames=18, points=400, with_database=True)
    traversal = open_traversal(images)
    camera = parse_camera_string(CAMERA)
    poses = []
    for workers in (1, 2):
        options = sfm.SfmOptions(seed=0, init_min_inliers=50, segment_frames=8, segment_overlap=3,
                                 segment_workers=workers)
        model, _ = sfm.reconstruct_walk(database_path, traversal, camera, tmp_path / f"out{workers}", options,
                                        tmp_path / "log.txt", progress=False)
        poses.append(sfm.world_from_cam_poses(model))
    assert poses[0].keys() == poses[1].keys() and len(poses[0]) == 18
    for name in poses[0]:
        np.testing.assert_array_equal(poses[0][name], poses[1][name])
