"""mapper.landmark_step.build_landmarks on a synthetic scene with rendered frames: the whole step, its files,
its map (readable by the export format)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from export.topomap import read_map, write_map
from landmarks.landmark_options import LandmarkOptions
from landmarks.types import EDGE_COVISIBILITY, EDGE_ROUTE, KIND_COMPACT, KIND_GROUND, KIND_PLANAR
from mapper.errors import InputError
from mapper.landmark_step import GALLERY_FILE, SUMMARY_FILE, TOPDOWN_FILE, build_landmarks, ground_axes
from mapper.traversal import open_traversal
from tests.landmark_scenes import make_scene, render_frames


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    folder = tmp_path_factory.mktemp("landmark_step")
    scene = make_scene(merged_boxes={k: (0, 2) for k in range(8, 16)})
    render_frames(scene, folder / "frames")
    traversal = open_traversal(folder / "frames")
    landmark_map, summary = build_landmarks(scene.point_map, traversal, scene.detections(), LandmarkOptions(),
                                            folder / "out", units="metres", progress=False)
    return scene, traversal, landmark_map, summary, folder


def owner_of(scene, landmark) -> int:
    index = np.searchsorted(scene.point_map.point_ids, landmark.point_ids)
    owners = set(scene.object_of_point[index].tolist())
    assert len(owners) == 1, owners
    return owners.pop()


def test_each_object_is_one_landmark_with_its_kind(built):
    scene, _, landmark_map, summary, _ = built
    owners = [owner_of(scene, lm) for lm in landmark_map.objects]
    assert sorted(owners) == [0, 1, 2, 3]
    for lm, owner in zip(landmark_map.objects, owners):
        obj = scene.objects[owner]
        assert lm.kind == (KIND_PLANAR if obj.kind == "plane" else KIND_COMPACT)
        assert np.linalg.norm(lm.center - obj.centre) < 0.05
        if obj.kind == "plane":
            truth = obj.normal / np.linalg.norm(obj.normal)
            assert np.degrees(np.arccos(lm.normal @ truth)) < 2
            assert lm.extent[:2].min() > 0.7 * obj.size and lm.extent[2] < 0.05
        else:
            assert lm.normal is None
            assert 3 * obj.size < lm.size < 6 * obj.size  # a Gaussian blob: +-2 sigma or so
        # The landmark's colour is the texture painted for the object.
        expected = {(30, 30, 200): "red", (200, 60, 30): "blue", (40, 180, 40): "green", (40, 200, 230): "yellow"}
        assert lm.colour_name == expected[obj.colour], obj.name
    assert summary.landmarks == 4 and summary.planar == 1 and summary.compact == 3
    assert summary.views_split >= 5


def test_map_is_consistent_and_round_trips_through_the_map_file(built, tmp_path):
    scene, _, landmark_map, _, _ = built
    assert landmark_map.units == "metres"
    ids = {lm.landmark_id for lm in landmark_map.landmarks}
    point_map = scene.point_map
    for point in landmark_map.points:
        i = int(np.searchsorted(point_map.point_ids, point.point_id))
        assert point.landmark_id in ids
        np.testing.assert_array_equal(point.descriptor, point_map.descriptors[i])  # what localization matches
        np.testing.assert_array_equal(point.xyz, point_map.xyz[i])
        assert point.num_observations == int((point_map.obs_point == i).sum())
    for lm in landmark_map.objects:
        views = [v for v in landmark_map.views if v.landmark_id == lm.landmark_id]
        assert lm.num_views == len(views)
        assert lm.keyframe_ids == sorted({v.keyframe_id for v in views})
        for view in views:
            kf = landmark_map.keyframes[view.keyframe_id]
            in_cam = kf.world_from_cam[:3, :3].T @ (lm.center - kf.world_from_cam[:3, 3])
            np.testing.assert_allclose(view.bearing_cam * view.distance, in_cam, atol=1e-9)
        patches = [p for p in landmark_map.patches if p.landmark_id == lm.landmark_id]
        assert 1 <= len(patches) <= LandmarkOptions().max_patches
        assert sum(p.num_merged for p in patches) <= lm.num_views
        assert len({p.keyframe_id for p in patches}) == len(patches)  # distinct viewpoints
        for patch in patches:
            image = cv2.imdecode(np.frombuffer(patch.png, np.uint8), cv2.IMREAD_COLOR)
            assert image is not None and max(image.shape[:2]) <= LandmarkOptions().patch_max_side
            assert patch.hsv_histogram.sum() == pytest.approx(1, abs=1e-5)
    kinds = {e.kind for e in landmark_map.edges}
    assert kinds == {EDGE_COVISIBILITY, EDGE_ROUTE}
    path = tmp_path / "scene.lmap"
    write_map(landmark_map, path)
    back = read_map(path)
    assert [lm.landmark_id for lm in back.landmarks] == [lm.landmark_id for lm in landmark_map.landmarks]
    assert len(back.points) == len(landmark_map.points) and len(back.patches) == len(landmark_map.patches)
    assert json.loads(back.meta["landmark_options"])["patch_ncc_min"] == 0.4


def test_files_written(built):
    _, _, landmark_map, summary, folder = built
    out = folder / "out"
    for name in (GALLERY_FILE, TOPDOWN_FILE):
        image = cv2.imread(str(out / name))
        assert image is not None and image.shape[0] > 100 and image.shape[1] > 100
    record = json.loads((out / SUMMARY_FILE).read_text())
    assert record["landmarks"] == 4 and record["landmark_points"] == len(landmark_map.points)
    assert record["gallery_path"] == GALLERY_FILE  # by name: a build renames its output folder
    assert summary.gallery_path == out / GALLERY_FILE
    assert summary.baseline_share is not None and 0 <= summary.baseline_share <= 1
    assert "landmarks: 4 (1 planar, 3 compact)" in summary.format_summary()


def test_unscaled_map_and_no_output_folder(built):
    scene, traversal, _, _, _ = built
    landmark_map, summary = build_landmarks(scene.point_map, traversal, scene.detections(), units="unscaled",
                                            progress=False)
    assert landmark_map.units == "unscaled" and summary.baseline_share is None and summary.gallery_path is None
    assert summary.landmarks == 4


def test_bad_input_is_an_input_error(built, tmp_path):
    scene, traversal, _, _, _ = built
    with pytest.raises(InputError, match="units"):
        build_landmarks(scene.point_map, traversal, scene.detections(), units="feet", progress=False)
    with pytest.raises(InputError, match="cluster_eps"):
        build_landmarks(scene.point_map, traversal, scene.detections(), LandmarkOptions(cluster_eps=0),
                        progress=False)
    # frames of the map missing from the traversal
    render_frames(make_scene(num_frames=3), tmp_path / "few")
    with pytest.raises(InputError, match="not a frame of the traversal"):
        build_landmarks(scene.point_map, open_traversal(tmp_path / "few"), scene.detections(), progress=False)


def test_topdown_plane_is_seen_from_above(built):
    scene, _, _, _, _ = built
    poses = np.array([kf.world_from_cam for kf in scene.point_map.keyframes])
    poses[:, 2, 3] += np.sin(np.linspace(0, np.pi, len(poses)))  # a walk that spans the floor plane
    axes = ground_axes(poses)
    np.testing.assert_allclose(np.cross(axes[:, 0], axes[:, 1]), [0, 1, 0], atol=1e-9)  # up = world +y


def test_no_boxes_gives_an_empty_map_not_an_error(built, tmp_path):
    scene, traversal, _, _, _ = built
    empty = [dict(record, boxes=[]) for record in scene.detections()]
    landmark_map, summary = build_landmarks(scene.point_map, traversal, empty, out_dir=tmp_path, units="metres",
                                            progress=False)
    assert landmark_map.objects == [] and landmark_map.edges == []
    assert [p.landmark_id for p in landmark_map.points] == [landmark_map.ground.landmark_id] * summary.ground_points
    assert summary.landmarks == 0 and summary.median_views == 0 and summary.baseline_share is None
    assert cv2.imread(str(tmp_path / GALLERY_FILE)) is not None and cv2.imread(str(tmp_path / TOPDOWN_FILE)) is not None


def test_the_floor_is_stored_as_one_ground_landmark(built):
    scene, traversal, landmark_map, summary, _ = built
    ground = landmark_map.ground
    assert ground is not None and ground.kind == KIND_GROUND
    assert [lm.landmark_id for lm in landmark_map.landmarks if lm.kind == KIND_GROUND] == [ground.landmark_id]
    assert np.degrees(np.arccos(ground.normal @ [0.0, 1.0, 0.0])) < 2  # the floor y = 0, normal up
    index = np.searchsorted(scene.point_map.point_ids, ground.point_ids)
    assert np.mean(scene.object_of_point[index] == -1) > 0.9  # floor points (a wall's foot lies in the band)
    assert summary.ground_points == len(ground.point_ids) > 100
    track_length = np.bincount(scene.point_map.obs_point, minlength=len(scene.point_map.xyz))
    assert track_length[index].min() >= LandmarkOptions().ground_min_track
    # Not an object: no views, patches or edges, and not counted with the detector's landmarks.
    assert ground.num_views == 0 and ground.keyframe_ids == []
    assert not any(p.landmark_id == ground.landmark_id for p in landmark_map.patches)
    assert not any(ground.landmark_id in (e.landmark_a, e.landmark_b) for e in landmark_map.edges)
    assert summary.landmarks == len(landmark_map.objects) == len(landmark_map.landmarks) - 1

    without, summary_without = build_landmarks(scene.point_map, traversal, scene.detections(),
                                               LandmarkOptions(store_ground=False), None, units="metres",
                                               progress=False)
    assert without.ground is None and summary_without.ground_points == 0
    assert len(without.points) == len(landmark_map.points) - len(ground.point_ids)
