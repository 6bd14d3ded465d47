"""Landmark maps made up for the map-file tests: random but valid (consistent ids, unit bearings, real PNG
patches with their HSV histograms), built the way the landmark step will build them."""

from __future__ import annotations

from itertools import combinations

import cv2
import numpy as np
import pytest

from landmarks.types import (
    EDGE_COVISIBILITY,
    EDGE_ROUTE,
    HSV_HISTOGRAM_BINS,
    KIND_COMPACT,
    KIND_PLANAR,
    Edge,
    Keyframe,
    Landmark,
    LandmarkMap,
    LandmarkPoint,
    LandmarkView,
    MapCamera,
    Patch,
)

COLOURS = ("red", "blue", "grey", "green", "yellow")


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 2] = -q[:, 2]
    return q


def hsv_histogram(bgr: np.ndarray) -> np.ndarray:
    hsv = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)
    hist = cv2.calcHist([hsv], [0, 1, 2], None, list(HSV_HISTOGRAM_BINS), [0, 180, 0, 256, 0, 256])
    return (hist / hist.sum()).astype(np.float32).reshape(-1)


def random_patch_image(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    base = rng.integers(0, 256, size=3)
    noise = rng.integers(-40, 41, size=(height, width, 3))
    return np.clip(base + noise, 0, 255).astype(np.uint8)


def make_landmark_map(*, n_keyframes: int = 8, n_landmarks: int = 5, points_per_landmark: int = 12,
                      patches_per_landmark: int = 2, seed: int = 0, units: str = "metres") -> LandmarkMap:
    rng = np.random.default_rng(seed)
    extra_rng = np.random.default_rng(seed + 1000)  # own stream: the other values do not depend on it
    camera = MapCamera(camera_id=1, model="PINHOLE", width=540, height=360,
                       params=np.array([495.57, 495.48, 270.5, 170.19]))
    keyframes = []
    for i in range(n_keyframes):
        pose = np.eye(4)
        pose[:3, :3] = random_rotation(rng)
        pose[:3, 3] = [0.1 * i, 0.02 * rng.normal(), 1.5 + 0.01 * rng.normal()]
        keyframes.append(Keyframe(keyframe_id=i + 1, name=f"{i + 3:05d}.jpg", index=i, camera_id=1,
                                  world_from_cam=pose, timestamp=None if i == 0 else 0.1 * i + 1e-9 * rng.random()))

    landmarks, points, views, patches = [], [], [], []
    point_id = 100
    for j in range(n_landmarks):
        landmark_id = 10 + j
        kind = KIND_PLANAR if j % 2 == 0 else KIND_COMPACT
        center = rng.normal(size=3) * 2.0 + [0.0, 0.0, 4.0]
        axes = random_rotation(rng)
        extent = np.abs(rng.normal(size=3)) + 0.1
        if kind == KIND_PLANAR:
            extent[2] = 0.0  # a flat poster: no thickness
        seen_by = sorted(rng.choice(n_keyframes, size=min(n_keyframes, 3 + j % 3), replace=False).tolist())
        own_points = []
        for _ in range(points_per_landmark):
            points.append(LandmarkPoint(
                point_id=point_id, landmark_id=landmark_id,
                xyz=center + axes @ ((rng.random(3) - 0.5) * extent),
                rgb=rng.integers(0, 256, size=3).astype(np.uint8),
                descriptor=rng.integers(0, 256, size=128).astype(np.uint8),
                num_observations=int(rng.integers(2, 30)),
                extra_descriptors=extra_rng.integers(0, 256, size=(int(extra_rng.integers(0, 4)), 128))
                .astype(np.uint8)))
            own_points.append(point_id)
            point_id += 1
        for k in seen_by:
            world_from_cam = keyframes[k].world_from_cam
            in_cam = world_from_cam[:3, :3].T @ (center - world_from_cam[:3, 3])
            x0, y0 = rng.uniform(0, 400), rng.uniform(0, 250)
            views.append(LandmarkView(landmark_id=landmark_id, keyframe_id=keyframes[k].keyframe_id,
                                      box=(x0, y0, x0 + rng.uniform(10, 130), y0 + rng.uniform(10, 100)),
                                      num_points=int(rng.integers(1, points_per_landmark + 1)),
                                      bearing_cam=in_cam / np.linalg.norm(in_cam),
                                      distance=float(np.linalg.norm(in_cam))))
        histograms = []
        for p in range(patches_per_landmark):
            width, height = int(rng.integers(8, 40)), int(rng.integers(8, 40))
            image = random_patch_image(rng, width, height)
            ok, png = cv2.imencode(".png", image)
            assert ok
            x0, y0 = rng.uniform(0, 400), rng.uniform(0, 250)
            histogram = hsv_histogram(image)
            histograms.append(histogram)
            patches.append(Patch(patch_id=1000 + landmark_id * 10 + p, landmark_id=landmark_id,
                                 keyframe_id=keyframes[seen_by[p % len(seen_by)]].keyframe_id,
                                 box=(x0, y0, x0 + width, y0 + height), png=png.tobytes(), hsv_histogram=histogram,
                                 num_merged=int(rng.integers(1, 4))))
        mean_histogram = (np.mean(histograms, axis=0) if histograms
                          else np.full(int(np.prod(HSV_HISTOGRAM_BINS)), 1 / 256)).astype(np.float32)
        normal = -axes[:, 2] if kind == KIND_PLANAR else None
        landmarks.append(Landmark(landmark_id=landmark_id, kind=kind, center=center, axes=axes, extent=extent,
                                  normal=normal, colour_name=COLOURS[j % len(COLOURS)], hsv_histogram=mean_histogram,
                                  size=float(extent.max()), num_views=len(seen_by) + int(rng.integers(0, 3)),
                                  keyframe_ids=[keyframes[k].keyframe_id for k in seen_by], point_ids=own_points))

    edges = []
    for a, b in combinations(landmarks, 2):
        shared = set(a.keyframe_ids) & set(b.keyframe_ids)
        if shared:
            offset = b.center - a.center
            edges.append(Edge(kind=EDGE_COVISIBILITY, landmark_a=a.landmark_id, landmark_b=b.landmark_id,
                              weight=float(len(shared)), offset=offset, distance=float(np.linalg.norm(offset))))
    for a, b in zip(landmarks, landmarks[1:]):
        offset = b.center - a.center
        edges.append(Edge(kind=EDGE_ROUTE, landmark_a=a.landmark_id, landmark_b=b.landmark_id,
                          weight=1.0 / (1 + abs(a.landmark_id - b.landmark_id)), offset=offset,
                          distance=float(np.linalg.norm(offset))))
    return LandmarkMap(units=units, cameras=[camera], keyframes=keyframes, landmarks=landmarks, points=points,
                       views=views, patches=patches, edges=edges,
                       meta={"tool_version": "0.1.0", "source": "tests/mapdata.py", "seed": str(seed)})


def assert_maps_equal(actual: LandmarkMap, expected: LandmarkMap, *, exact: bool = True) -> None:
    """Field by field; arrays exactly (the file stores float64 as float64, so nothing is rounded), or to 1e-12
    with ``exact=False`` (a committed file against values recomputed by today's numpy)."""
    assert actual.units == expected.units
    assert actual.meta == expected.meta
    for name in ("cameras", "keyframes", "landmarks", "points", "views", "patches", "edges"):
        got, want = getattr(actual, name), getattr(expected, name)
        assert len(got) == len(want), name
        for index, (a, b) in enumerate(zip(got, want)):
            assert type(a) is type(b)
            for field_name, value in vars(b).items():
                other = getattr(a, field_name)
                where = f"{name}[{index}].{field_name}"
                if isinstance(value, np.ndarray):
                    assert isinstance(other, np.ndarray), where
                    assert other.dtype == value.dtype, f"{where}: {other.dtype} != {value.dtype}"
                    assert other.shape == value.shape, where
                    if exact:
                        np.testing.assert_array_equal(other, value, err_msg=where)
                    else:
                        np.testing.assert_allclose(other, value, rtol=1e-12, atol=1e-12, err_msg=where)
                elif isinstance(value, tuple):
                    assert tuple(other) == value, where
                elif isinstance(value, float) and not exact:
                    assert other == pytest.approx(value, rel=1e-12, abs=1e-12), where
                else:
                    assert other == value, f"{where}: {other!r} != {value!r}"
                    assert type(other) is type(value) or value is None, f"{where}: {type(other)} vs {type(value)}"
