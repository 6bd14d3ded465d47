"""landmarks.describe: oriented extent, colour names, views, edges."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from landmarks.describe import (BIN_COLOUR_NAMES, colour_name, covisibility_edges, landmark_view, max_baseline,
                                oriented_box, route_edges, sightings)
from landmarks.patches import hsv_histogram
from landmarks.types import EDGE_COVISIBILITY, EDGE_ROUTE, KIND_COMPACT, Keyframe, Landmark


def test_oriented_box_of_a_rotated_box():
    rng = np.random.default_rng(0)
    rotation = Rotation.from_euler("xyz", [20, -35, 50], degrees=True).as_matrix()
    sides = np.array([2.0, 1.0, 0.3])
    local = rng.uniform(-0.5, 0.5, (4000, 3)) * sides
    centre_true = np.array([1.0, -2.0, 3.0])
    xyz = local @ rotation.T + centre_true
    centre, axes, extent = oriented_box(xyz)
    np.testing.assert_allclose(axes.T @ axes, np.eye(3), atol=1e-9)
    assert np.linalg.det(axes) == pytest.approx(1.0)
    np.testing.assert_allclose(extent, sides, atol=0.05)  # PCA axes of a sampled box are off by ~1 degree
    np.testing.assert_allclose(centre, centre_true, atol=0.02)
    for i in range(3):  # axes = the box's own axes, up to sign, largest first
        assert abs(axes[:, i] @ rotation[:, i]) > 0.999
    # percentiles trim outliers
    with_outlier = np.vstack([xyz, centre_true + [10, 0, 0]])
    _, _, trimmed = oriented_box(with_outlier, percentile=2.0)
    assert trimmed.max() < 2.0


def test_oriented_box_keeps_a_given_normal():
    rng = np.random.default_rng(1)
    normal = np.array([0.0, 0.6, 0.8])
    u = np.array([1.0, 0, 0])
    v = np.cross(normal, u)
    xyz = np.outer(rng.uniform(-1, 1, 500), u) * 0.5 + np.outer(rng.uniform(-1, 1, 500), v)
    _, axes, extent = oriented_box(xyz, normal=normal)
    np.testing.assert_allclose(axes[:, 2], normal, atol=1e-12)
    assert np.linalg.det(axes) == pytest.approx(1.0)
    assert abs(axes[:, 0] @ v) > 0.99  # the longer in-plane side first
    assert extent[2] < 1e-9 and extent[0] == pytest.approx(2.0, abs=0.02)


@pytest.mark.parametrize("bgr, name", [((0, 0, 230), "red"), ((230, 60, 40), "blue"), ((40, 200, 40), "green"),
                                       ((128, 128, 128), "grey"), ((250, 250, 250), "white"), ((10, 10, 10), "black"),
                                       ((0, 220, 240), "yellow"), ((40, 90, 150), "brown")])
def test_colour_names(bgr, name):
    assert colour_name(hsv_histogram(np.full((8, 8, 3), bgr, np.uint8))) == name


def test_every_histogram_bin_has_a_colour_name():
    assert len(BIN_COLOUR_NAMES) == 16 * 4 * 4 and all(BIN_COLOUR_NAMES)


def keyframe(k: int, centre, yaw_deg: float = 0.0) -> Keyframe:
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler("y", yaw_deg, degrees=True).as_matrix()
    pose[:3, 3] = centre
    return Keyframe(keyframe_id=k, name=f"{k}.jpg", index=k, camera_id=1, world_from_cam=pose)


def test_landmark_view_bearing_and_distance_in_the_camera_frame():
    view = landmark_view(3, keyframe(7, [1.0, 0, 0], yaw_deg=90), (1, 2, 3, 4), 12, np.array([3.0, 0, 0]))
    # The camera at x=1 looks along world +x (z_cam rotated by 90 degrees about y): the landmark is straight ahead.
    np.testing.assert_allclose(view.bearing_cam, [0, 0, 1], atol=1e-12)
    assert view.distance == pytest.approx(2.0) and view.keyframe_id == 7 and view.num_points == 12
    side = landmark_view(3, keyframe(7, [0, 0, 0]), (1, 2, 3, 4), 1, np.array([1.0, 0, 1.0]))
    np.testing.assert_allclose(side.bearing_cam, np.array([1, 0, 1]) / np.sqrt(2))


def landmark(i: int, centre, keyframes) -> Landmark:
    return Landmark(landmark_id=i, kind=KIND_COMPACT, center=np.asarray(centre, float), axes=np.eye(3),
                    extent=np.ones(3), normal=None, colour_name="grey", hsv_histogram=np.zeros(256, np.float32),
                    size=1.0, num_views=len(keyframes), keyframe_ids=list(keyframes))


def test_covisibility_edges_weight_is_shared_keyframes():
    landmarks = [landmark(0, [0, 0, 0], [1, 2, 3]), landmark(1, [3, 4, 0], [2, 3, 4]), landmark(2, [9, 9, 9], [8])]
    edges = covisibility_edges(landmarks)
    assert [(e.kind, e.landmark_a, e.landmark_b, e.weight) for e in edges] == [(EDGE_COVISIBILITY, 0, 1, 2.0)]
    np.testing.assert_allclose(edges[0].offset, [3, 4, 0])
    assert edges[0].distance == pytest.approx(5.0)
    assert covisibility_edges(landmarks, min_keyframes=3) == []


def test_route_edges_follow_the_walk():
    landmarks = [landmark(i, [i, 0, 0], []) for i in range(4)]
    # 0 seen in frames 0-5, 1 from 4, 2 from 10, 3 only much later; 0 seen again at 40 right after 3 (at 38).
    frames = {0: [0, 1, 2, 5, 40, 41], 1: [4, 6], 2: [10, 11], 3: [38]}
    assert sightings(frames[0], 5) == [(0, 5), (40, 41)]
    edges = route_edges(landmarks, frames, max_gap=5)
    assert [(e.landmark_a, e.landmark_b) for e in edges] == [(0, 1), (0, 3)]
    assert all(e.kind == EDGE_ROUTE for e in edges)
    weights = {(e.landmark_a, e.landmark_b): e.weight for e in edges}
    assert weights[(0, 1)] == pytest.approx(1 / 4) and weights[(0, 3)] == pytest.approx(1 / 2)
    # 1 -> 2 is 6 frames apart: beyond max_gap 5, no edge; with a larger gap there is one.
    assert (1, 2) in {(e.landmark_a, e.landmark_b) for e in route_edges(landmarks, frames, max_gap=6)}
    assert route_edges(landmarks, frames, max_gap=0) == []


def test_max_baseline():
    centres = np.array([[0, 0, 0], [0.3, 0, 0], [0.1, 0.4, 0], [0.2, 0.1, 0.05]])
    assert max_baseline(centres) == pytest.approx(np.hypot(0.2, 0.4))
    assert max_baseline(centres[:1]) == 0.0
    assert max_baseline(np.array([[0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]])) == pytest.approx(2.0)  # collinear
