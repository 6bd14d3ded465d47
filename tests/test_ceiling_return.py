"""benchmarks/ceiling_return.py's count of correct correspondences: near the projection, under the descriptor
distance, one to one (a made-up landmark map seen from a chosen pose)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import ceiling_return as ceiling  # noqa: E402

from mapper.localize import Localizer  # noqa: E402
from tests.mapdata import make_landmark_map  # noqa: E402

LOOKING_DOWN_Z = np.hstack([np.eye(3), np.zeros((3, 1))])  # cam_from_world: the made-up landmarks lie around z = 4


@pytest.fixture(scope="module")
def seen():
    localizer = Localizer.from_landmark_map(make_landmark_map(n_landmarks=6, points_per_landmark=20),
                                            map_options=False)
    point, xy = ceiling.visible_points(localizer, LOOKING_DOWN_Z)
    assert len(point) >= 20
    descriptors = localizer._descriptors[localizer._point_rows[localizer._point_row_start[point]]]
    return localizer, point, xy, descriptors


def count(localizer, xy, descriptors, radius=4.0, max_distance=200.0) -> int:
    return len(ceiling.correspondences(localizer, xy, descriptors, LOOKING_DOWN_Z, radius, max_distance)[1])


def test_features_on_the_projections_with_the_points_descriptors_all_count(seen):
    localizer, point, xy, descriptors = seen
    feature, matched, distance = ceiling.correspondences(localizer, xy, descriptors, LOOKING_DOWN_Z, 4.0, 200.0)
    assert len(matched) == len(point) and np.all(distance == 0)
    assert set(matched.tolist()) == set(point.tolist())


def test_a_feature_too_far_or_unlike_the_point_does_not_count(seen):
    localizer, point, xy, descriptors = seen
    assert count(localizer, xy + [6.0, 0.0], descriptors) == 0  # 6 px off: outside 4 px
    assert count(localizer, xy + [6.0, 0.0], descriptors, radius=8.0) >= len(point) - 2  # crowded spots may swap
    other = np.random.default_rng(5).integers(0, 256, size=descriptors.shape).astype(np.uint8)
    assert count(localizer, xy, other, max_distance=250.0) == 0  # random uint8 SIFT-size vectors are far apart


def test_each_feature_and_each_point_counts_once(seen):
    localizer, point, xy, descriptors = seen
    twice = count(localizer, np.vstack([xy, xy + 0.5]), np.vstack([descriptors, descriptors]))
    assert twice == len(point)
