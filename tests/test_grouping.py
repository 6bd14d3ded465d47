"""landmarks.grouping: map filter, 3-D clustering, views -> physical landmarks, planes."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from landmarks.grouping import (cluster_labelled_points, filter_point_map, find_ground, fit_plane, group_views,
                                largest_extent, orient_towards, point_spacing, statistical_inliers, walk_down)
from landmarks.labeling import label_views
from landmarks.landmark_options import LandmarkOptions
from tests.landmark_scenes import SceneObject, make_scene, walk


def run_grouping(scene, options: LandmarkOptions | None = None):
    options = options or LandmarkOptions()
    point_map = scene.point_map
    point_filter = filter_point_map(point_map, options)
    labelling = label_views(point_map, scene.boxes, options.min_view_points, options.box_grow, point_filter.keep)
    spacing = point_filter.spacing
    clusters = cluster_labelled_points(point_map.xyz, labelling.labelled_points(), options.cluster_eps * spacing,
                                       options.cluster_min_samples, options.max_landmark_size * spacing,
                                       options.split_shrink, options.split_min_eps * spacing)
    return group_views(labelling.views, clusters, point_map.xyz, spacing, options), point_filter


def objects_of(scene, grouping) -> list[set[int]]:
    """Per landmark, the scene objects its points belong to (background points ignored)."""
    out = []
    for group in grouping.groups:
        owners = scene.object_of_point[group.points]
        out.append(set(owners[owners >= 0].tolist()))
    return out


def test_each_object_becomes_exactly_one_landmark():
    scene = make_scene()
    grouping, _ = run_grouping(scene)
    assert sorted(map(sorted, objects_of(scene, grouping))) == [[0], [1], [2], [3]]
    for group in grouping.groups:
        obj = scene.object_of_point[group.points]
        # Nearly all of the object's points are in its landmark, and the landmark holds no background.
        assert (obj >= 0).all()
        assert len(group.points) >= 0.9 * scene.objects[obj[0]].num_points
        # Every box of that object is one of the landmark's views.
        boxes = sum(obj[0] in objects for objects_list in scene.box_objects.values() for objects in objects_list)
        assert len(group.views) == boxes
    assert grouping.views_split == 0


def straddling_boxes(scene, a: int, b: int, min_share: float) -> tuple[int, int]:
    """(boxes over objects a and b, those where each holds at least ``min_share`` of the box's object points)."""
    total = both = 0
    for name, lists in scene.box_objects.items():
        k = [kf.name for kf in scene.point_map.keyframes].index(name)
        observed, xy = scene.point_map.observations_of_frame(k)
        for objects, box in zip(lists, scene.boxes[name]):
            if objects != [a, b]:
                continue
            total += 1
            inside = (xy[:, 0] >= box[0]) & (xy[:, 0] < box[2]) & (xy[:, 1] >= box[1]) & (xy[:, 1] < box[3])
            owners = scene.object_of_point[observed[inside]]
            counts = np.array([(owners == a).sum(), (owners == b).sum()])
            both += bool((counts >= min_share * counts.sum()).all())
    return total, both


def test_one_box_over_two_distant_objects_does_not_merge_them():
    # In frames 8-15 one box covers the crate and the plant, 3.5 m apart (when both are in view).
    scene = make_scene(merged_boxes={k: (0, 2) for k in range(8, 16)})
    options = LandmarkOptions()
    total, straddling = straddling_boxes(scene, 0, 2, options.view_min_share)
    assert total >= 6 and straddling >= 5
    grouping, _ = run_grouping(scene, options)
    assert sorted(map(sorted, objects_of(scene, grouping))) == [[0], [1], [2], [3]]
    # A box where both objects hold a real share is split in two; one where the second object barely enters
    # (under view_min_share of the points) is a view of the first, its box shrunk to it.
    assert grouping.views_split == straddling and grouping.views_from_splits == 2 * straddling
    for group in grouping.groups:
        owner = scene.object_of_point[group.points][0]
        for view in group.views:
            assert (scene.object_of_point[view.points] == owner).mean() > 0.9
            assert view.box[0] >= view.detector_box[0] and view.box[2] <= view.detector_box[2]


def test_straddling_views_are_rejected_when_splitting_is_off():
    scene = make_scene(merged_boxes={k: (0, 2) for k in range(8, 16)})
    options = LandmarkOptions(split_straddling_views=False)
    _, straddling = straddling_boxes(scene, 0, 2, options.view_min_share)
    grouping, _ = run_grouping(scene, options)
    assert sorted(map(sorted, objects_of(scene, grouping))) == [[0], [1], [2], [3]]
    assert grouping.views_rejected_straddling == straddling and grouping.views_split == 0


def test_grouping_does_not_depend_on_the_map_scale():
    merged = {k: (0, 2) for k in range(8, 16)}
    metric, filter_metric = run_grouping(make_scene(merged_boxes=merged, scale=1.0))
    scaled, filter_scaled = run_grouping(make_scene(merged_boxes=merged, scale=37.0))
    assert filter_scaled.spacing == pytest.approx(37.0 * filter_metric.spacing, rel=1e-6)
    assert [g.points.tolist() for g in metric.groups] == [g.points.tolist() for g in scaled.groups]
    assert [[v.view_id for v in g.views] for g in metric.groups] == [[v.view_id for v in g.views] for g in scaled.groups]


def test_two_fragments_of_one_object_are_joined_by_the_views_that_cover_both():
    # One object made of two blobs 0.32 m apart, always boxed together. With a small eps DBSCAN sees two clusters;
    # the boxes that cover both join them (their gap is under join_gap), so the object is one landmark.
    objects = [SceneObject("left", "blob", np.array([-0.16, 1.0, 4.0]), 0.04),
               SceneObject("right", "blob", np.array([0.16, 1.0, 4.0]), 0.04)]
    scene = make_scene(objects=objects, merged_boxes={k: (0, 1) for k in range(24)})
    options = LandmarkOptions(cluster_eps=0.3, join_gap=4.0)
    grouping, point_filter = run_grouping(scene, options)
    assert 0.3 * point_filter.spacing < 0.08  # eps is under the gap between the blobs: two DBSCAN clusters
    assert len(grouping.groups) == 1 and len(grouping.groups[0].clusters) >= 2
    assert objects_of(scene, grouping) == [{0, 1}]
    # With no joining the boxes straddle two clusters: they are split, and the blobs stay two landmarks.
    apart, _ = run_grouping(scene, replace(options, join_gap=0.0))
    assert sorted(map(sorted, objects_of(scene, apart))) == [[0], [1]]


def test_planar_normal_is_recovered_and_points_to_the_cameras():
    scene = make_scene()
    options = LandmarkOptions()
    grouping, point_filter = run_grouping(scene, options)
    centres = np.array([kf.world_from_cam[:3, 3] for kf in scene.point_map.keyframes])
    for group in grouping.groups:
        obj = scene.objects[scene.object_of_point[group.points][0]]
        xyz = scene.point_map.xyz[group.points]
        plane = fit_plane(xyz, options.plane_threshold * point_filter.spacing, options.plane_iterations)
        planar = plane.is_planar(options.plane_min_inliers, options.plane_max_thickness)
        assert planar == (obj.kind == "plane"), obj.name
        if planar:
            normal = orient_towards(plane.normal, plane.point, centres)
            truth = obj.normal / np.linalg.norm(obj.normal)
            assert np.degrees(np.arccos(np.clip(normal @ truth, -1, 1))) < 2.0


def test_fit_plane_on_a_noisy_plane_with_outliers():
    rng = np.random.default_rng(3)
    normal = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    u = np.cross(normal, [0, 0, 1.0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    a, b = rng.uniform(-1, 1, (2, 400))
    plane = np.outer(a, u) + np.outer(b, v) + np.outer(rng.normal(0, 0.005, 400), normal) + [1, 2, 3]
    outliers = rng.uniform(-1, 1, (40, 3)) + [1, 2, 3]
    fit = fit_plane(np.vstack([plane, outliers]), threshold=0.02, iterations=200, seed=1)
    assert abs(fit.normal @ normal) > np.cos(np.radians(0.5))
    assert fit.inliers[:400].mean() > 0.99 and fit.inlier_share < 0.99
    assert fit.thickness < 0.02
    assert not fit.is_planar(0.8, 0.15) or fit.inlier_share >= 0.8
    blob = rng.normal(0, 0.1, (300, 3))
    assert not fit_plane(blob, threshold=0.01, iterations=200).is_planar(0.8, 0.15)
    assert fit_plane(blob[:2], 0.01) is None


def test_orient_towards_flips_to_the_cameras():
    cameras = np.array([[0, 0, -2.0], [1, 0, -3.0]])
    assert orient_towards(np.array([0, 0, 1.0]), np.zeros(3), cameras).tolist() == [0, 0, -1.0]
    assert orient_towards(np.array([0, 0, -1.0]), np.zeros(3), cameras).tolist() == [0, 0, -1.0]


def test_filter_drops_bad_points_and_the_floor():
    scene = make_scene()
    point_map = scene.point_map
    rng = np.random.default_rng(0)
    # Make some points bad in known ways: high reprojection error, and far outliers.
    bad_error = rng.choice(np.flatnonzero(scene.object_of_point == 0), 10, replace=False)
    point_map.reprojection_error[bad_error] = 5.0
    far = np.flatnonzero(scene.object_of_point == 2)[:3]
    point_map.xyz[far] += [0.0, 30.0, 0.0]
    point_filter = filter_point_map(point_map, LandmarkOptions())
    assert not point_filter.keep[bad_error].any() and point_filter.dropped_reprojection == 10
    assert not point_filter.keep[far].any()
    floor = scene.object_of_point == -1
    assert point_filter.ground is not None and point_filter.ground.normal[1] > 0.99  # up = world +y
    assert (~point_filter.keep[floor]).mean() > 0.95
    objects = scene.object_of_point >= 0
    assert point_filter.keep[objects].mean() > 0.85
    kept_floor = filter_point_map(point_map, LandmarkOptions(remove_ground=False))
    assert kept_floor.dropped_ground == 0 and kept_floor.ground is None
    assert kept_floor.keep[floor].sum() > 10 * point_filter.keep[floor].sum()


def test_short_tracks_are_dropped():
    scene = make_scene()
    point_map = scene.point_map
    seen_once = np.flatnonzero(np.bincount(point_map.obs_point, minlength=len(point_map.xyz)) < 3)
    point_filter = filter_point_map(point_map, LandmarkOptions())
    assert not point_filter.keep[seen_once].any()
    assert point_filter.dropped_short_track >= len(seen_once) - point_filter.dropped_reprojection


def test_walk_down_from_the_camera_path():
    poses = np.array(walk(12))  # a straight path, cameras pitched ~8.5 degrees down: the mean y axis
    assert np.degrees(np.arccos(walk_down(poses) @ [0, -1, 0])) == pytest.approx(8.5, abs=0.2)
    # A path that spans a plane gives the direction, even when every camera pitches down a lot.
    tilted = poses.copy()
    pitch = np.radians(40)
    rotation = np.array([[1, 0, 0], [0, np.cos(pitch), -np.sin(pitch)], [0, np.sin(pitch), np.cos(pitch)]])
    tilted[:, :3, :3] = tilted[:, :3, :3] @ rotation
    tilted[:, 2, 3] = np.sin(np.linspace(0, np.pi, 12))  # a walk that spans a plane
    np.testing.assert_allclose(walk_down(tilted), [0, -1, 0], atol=1e-6)


def test_find_ground_ignores_steep_planes():
    rng = np.random.default_rng(1)
    wall = np.column_stack([rng.uniform(-3, 3, 800), rng.uniform(-1.5, 1, 800), np.full(800, 4.0)])
    floor = np.column_stack([rng.uniform(-3, 3, 300), np.full(300, -1.5), rng.uniform(0, 4, 300)])
    cameras = np.array([[0, 0, 0], [1, 0, 0.5]], float)
    ground = find_ground(np.vstack([wall, floor]), np.array([0, -1.0, 0]), cameras, 0.02, 15, 0.1)
    assert ground is not None and ground.normal[1] > 0.99 and ground.inliers[800:].all()
    assert find_ground(wall, np.array([0, -1.0, 0]), cameras, 0.02, 15, 0.1) is None


def test_an_oversized_cluster_is_split_at_its_thin_bridge():
    rng = np.random.default_rng(2)
    left = rng.normal(0, 0.05, (300, 3)) + [-0.6, 0, 0]
    right = rng.normal(0, 0.05, (300, 3)) + [0.6, 0, 0]
    bridge = np.column_stack([np.linspace(-0.5, 0.5, 21), np.zeros(21), np.zeros(21)])  # 5 cm steps
    xyz = np.vstack([left, right, bridge])
    everything = np.arange(len(xyz))
    chained = cluster_labelled_points(xyz, everything, eps=0.06, min_samples=3)
    assert len(set(chained[:600]) - {-1}) == 1  # DBSCAN chains the two blobs through the bridge
    split = cluster_labelled_points(xyz, everything, eps=0.06, min_samples=3, max_size=1.0, shrink=0.7,
                                    min_eps=0.04)  # one re-clustering at eps 0.042: the bridge breaks
    left_label = np.bincount(split[:300][split[:300] >= 0]).argmax()
    right_label = np.bincount(split[300:600][split[300:600] >= 0]).argmax()
    assert left_label != right_label
    assert (split[:300] == left_label).mean() > 0.9 and (split[300:600] == right_label).mean() > 0.9
    assert largest_extent(xyz[split == left_label]) < 1.0


def test_spacing_and_statistical_outliers():
    grid = np.stack(np.meshgrid(np.arange(10), np.arange(10), np.arange(10)), -1).reshape(-1, 3) * 0.1
    assert point_spacing(grid, 6) == pytest.approx(0.1)
    assert point_spacing(grid * 5, 6) == pytest.approx(0.5)
    with pytest.raises(ValueError):
        point_spacing(grid[:3], 6)
    with_outlier = np.vstack([grid, [[5.0, 5.0, 5.0]]])
    inliers = statistical_inliers(with_outlier, 8, 2.0)
    assert not inliers[-1] and inliers[:-1].all()


def test_surrounding_points_go_to_the_nearest_landmark_within_the_radius():
    from landmarks.grouping import Group, surrounding_points

    xyz = np.array([[0, 0, 0], [0.1, 0, 0],  # group 0
                    [5, 0, 0], [5.1, 0, 0],  # group 1
                    [0.5, 0, 0],  # 0.4 from group 0: joins it
                    [4.3, 0, 0],  # 0.7 from group 1: joins it
                    [2.5, 0, 0],  # 2.4 from both: too far
                    [0.3, 0, 0]], dtype=float)  # near group 0 but filtered out (floor, outlier)
    keep = np.array([True] * 7 + [False])
    groups = [Group(clusters=[0], points=np.array([0, 1]), views=[]),
              Group(clusters=[1], points=np.array([2, 3]), views=[])]
    near = surrounding_points(xyz, keep, groups, radius=1.0)
    assert near[0].tolist() == [4] and near[1].tolist() == [5]
    assert [n.tolist() for n in surrounding_points(xyz, keep, groups, radius=0.0)] == [[], []]
