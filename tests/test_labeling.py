"""landmarks.labeling: a box labels the points its frame observes inside it, and only those."""

from __future__ import annotations

import numpy as np

from landmarks.labeling import boxes_by_frame, grow_box, inside, label_views
from landmarks.types import Keyframe, MapCamera, PointMap
from tests.landmark_scenes import make_scene


def tiny_map(obs: list[tuple[int, int, float, float]], num_points: int = 6, frames: int = 2) -> PointMap:
    """A hand-made map: ``obs`` = (frame, point, x, y) observations."""
    frame, point, x, y = (np.array(v) for v in zip(*obs))
    return PointMap(point_ids=np.arange(num_points, dtype=np.int64) + 100,
                    xyz=np.random.default_rng(0).normal(size=(num_points, 3)),
                    rgb=np.zeros((num_points, 3), np.uint8), reprojection_error=np.zeros(num_points),
                    descriptors=np.zeros((num_points, 128), np.uint8), obs_frame=frame.astype(np.int32),
                    obs_point=point.astype(np.int32), obs_xy=np.column_stack([x, y]).astype(np.float32),
                    keyframes=[Keyframe(k, f"{k:03d}.jpg", k, 1, np.eye(4)) for k in range(frames)],
                    camera=MapCamera(1, "PINHOLE", 100, 80, np.array([50.0, 50.0, 50.5, 40.5])))


def test_only_observed_points_inside_the_box_are_labelled():
    # Frame 0 observes points 0, 1, 2 inside the box and 3 outside. Point 4 would project into the box too
    # (frame 1 sees it there) but frame 0's track does not hold it: occluded in frame 0, so not labelled there.
    point_map = tiny_map([(0, 0, 20, 20), (0, 1, 25, 22), (0, 2, 29.9, 29.9), (0, 3, 60, 60),
                          (1, 4, 22, 22), (1, 0, 21, 21), (1, 1, 26, 23)])
    labelling = label_views(point_map, {"000.jpg": [(10, 10, 30, 30)], "001.jpg": [(10, 10, 30, 30)]},
                            min_view_points=1)
    assert len(labelling.views) == 2
    first, second = labelling.views
    assert first.keyframe == 0 and first.points.tolist() == [0, 1, 2]
    np.testing.assert_allclose(first.xy, [[20, 20], [25, 22], [29.9, 29.9]], atol=1e-5)
    assert second.keyframe == 1 and second.points.tolist() == [0, 1, 4]
    assert labelling.labelled_points().tolist() == [0, 1, 2, 4]


def test_box_edges_follow_the_pixel_convention():
    xy = np.array([[10.0, 10.0], [30.0, 15.0], [15.0, 30.0], [29.999, 29.999], [9.999, 12.0]])
    assert inside(xy, (10, 10, 30, 30)).tolist() == [True, False, False, True, False]


def test_unregistered_frames_small_boxes_and_the_point_mask_are_counted():
    point_map = tiny_map([(0, 0, 20, 20), (0, 1, 25, 22), (0, 2, 28, 28), (0, 3, 12, 12)])
    boxes = {"000.jpg": [(10, 10, 30, 30), (50, 50, 60, 60)], "missing.jpg": [(0, 0, 5, 5)]}
    labelling = label_views(point_map, boxes, min_view_points=3)
    assert labelling.boxes == 3 and labelling.boxes_unregistered == 1 and labelling.boxes_too_few_points == 1
    assert labelling.views[0].points.tolist() == [0, 1, 2, 3]
    mask = np.array([True, False, True, True, True, True])
    masked = label_views(point_map, boxes, min_view_points=3, point_mask=mask)
    assert masked.views[0].points.tolist() == [0, 2, 3]
    assert label_views(point_map, boxes, min_view_points=5).views == []


def test_box_grow_labels_points_just_outside_the_detector_box():
    point_map = tiny_map([(0, 0, 20, 20), (0, 1, 31, 20)])
    plain = label_views(point_map, {"000.jpg": [(10, 10, 30, 30)]}, min_view_points=1)
    grown = label_views(point_map, {"000.jpg": [(10, 10, 30, 30)]}, min_view_points=1, box_grow=0.1)
    assert plain.views[0].points.tolist() == [0]
    assert grown.views[0].points.tolist() == [0, 1]
    assert grown.views[0].detector_box == (10, 10, 30, 30) and grown.views[0].box == (8, 8, 32, 32)
    assert grow_box((0, 0, 100, 80), 0.5, 100, 80) == (-0.5, -0.5, 99.5, 79.5)  # clipped to the frame


def test_synthetic_scene_views_hold_their_objects_points():
    scene = make_scene()
    labelling = label_views(scene.point_map, scene.boxes, min_view_points=5)
    assert len(labelling.views) == sum(len(b) for b in scene.boxes.values())
    for view in labelling.views:
        name = scene.point_map.keyframes[view.keyframe].name
        objects = scene.box_objects[name][scene.boxes[name].index(view.detector_box)]
        # Every point of the object that the frame observes is labelled (with background seen around it).
        observed, _ = scene.point_map.observations_of_frame(view.keyframe)
        of_object = observed[np.isin(scene.object_of_point[observed], objects)]
        assert set(of_object.tolist()) <= set(view.points.tolist())


def test_boxes_by_frame_reads_detection_records():
    records = [{"frame": "a.jpg", "index": 0, "detected": True, "points": 3, "boxes": [[1, 2, 3, 4]]},
               {"frame": "b.jpg", "index": 1, "detected": False, "points": 0, "boxes": []}]
    assert boxes_by_frame(records) == {"a.jpg": [(1.0, 2.0, 3.0, 4.0)], "b.jpg": []}
