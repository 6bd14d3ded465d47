"""The single-image localizer's fast path (issue 18): SIFT passes coarse to fine, faiss inverted lists, the ratio test.

Behaviour only (timings belong to benchmarks/bench_localize.py)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from landmarks.types import MapCamera
from mapper.errors import InputError
from mapper.localize import DescriptorIndex, Localizer, LocalizeOptions

CAMERA = MapCamera(camera_id=1, model="PINHOLE", width=540, height=360, params=np.array([400.0, 400.0, 270.0, 180.0]))


def tiny_localizer(descriptors: np.ndarray, owners: np.ndarray, **options) -> Localizer:
    xyz = np.random.default_rng(1).uniform(-1, 1, (int(owners.max()) + 1, 3)) + [0, 0, 5]
    return Localizer(point_xyz=xyz, descriptors=descriptors, descriptor_point=owners, point_landmark=None,
                     keyframes=[], camera=CAMERA, options=LocalizeOptions(**options))


def blob_image(centres: list[tuple[float, float]], sigma: float = 8.0) -> np.ndarray:
    """Bright Gaussian blobs on grey at sub-pixel centres (OpenCV pixels: the top-left pixel's centre is 0,0)."""
    y, x = np.mgrid[0:360, 0:540].astype(np.float64)
    image = np.full((360, 540), 60.0)
    for cx, cy in centres:
        image += 180.0 * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * sigma ** 2))
    return np.clip(image, 0, 255).astype(np.uint8)


@pytest.mark.parametrize("scale", [0.5, 0.6])
def test_a_coarse_pass_gives_keypoints_in_the_full_images_pixels(scale):
    centres = [(90.3, 80.7), (440.6, 85.2), (270.0, 180.4), (105.5, 280.1), (420.2, 270.8)]
    localizer = tiny_localizer(np.random.default_rng(0).integers(0, 255, (4, 128)).astype(np.uint8), np.arange(4))
    keypoints, descriptors = localizer.query_features(blob_image(centres), scale)
    assert len(keypoints) == len(descriptors) and descriptors.dtype == np.uint8
    for centre in centres:
        # Forgetting the pixel-centre offset would put the keypoint (1 / scale - 1) / 2 px (0.33-0.5) off.
        assert np.linalg.norm(keypoints - centre, axis=1).min() < 0.2, centre


def test_faiss_and_flann_give_l2_distances_to_the_right_rows():
    rng = np.random.default_rng(3)
    centres = rng.integers(0, 200, (40, 128))
    data = np.clip(np.repeat(centres, 25, axis=0) + rng.integers(-4, 5, (1000, 128)), 0, 255).astype(np.uint8)
    queries = np.clip(data[::37].astype(int) + rng.integers(-2, 3, (28, 128)), 0, 255).astype(np.uint8)
    exact = np.linalg.norm(queries[:, None].astype(float) - data[None].astype(float), axis=2)
    nearest = np.argsort(exact, axis=1)[:, :3]
    for matcher in ("ivf", "flann"):
        # Every cell probed / every leaf checked: the search is exact, so it must agree with numpy.
        index = DescriptorIndex(data, LocalizeOptions(matcher=matcher, ivf_probes=1000, flann_checks=-1))
        distances, rows = index.search(queries, 3)
        assert rows.shape == (28, 3) and rows.dtype == np.int64
        assert np.array_equal(rows[:, 0], nearest[:, 0]), matcher
        assert np.allclose(distances, np.take_along_axis(exact, rows, axis=1), rtol=1e-4), matcher
    with pytest.raises(InputError, match="matcher 'kd'"):
        DescriptorIndex(data, LocalizeOptions(matcher="kd"))


@pytest.mark.parametrize("matcher", ["ivf", "flann"])
def test_a_points_own_descriptors_never_veto_it_but_a_look_alike_does(matcher):
    rng = np.random.default_rng(5)
    base = rng.integers(10, 120, (3, 128))
    track = base[0] + rng.choice([-3, 3], 128)  # point 0 seen from another viewpoint
    delta = rng.choice([-2, 2], 128)
    look_alike = base[1] + delta  # point 3: as close to query 1 as point 1 is (repeated texture)
    others = rng.integers(120, 255, (60, 128))  # far from all three
    descriptors = np.vstack([base, track, look_alike, others]).astype(np.uint8)
    owners = np.concatenate([[0, 1, 2, 0, 3], np.arange(4, 64)])
    localizer = tiny_localizer(descriptors, owners, matcher=matcher, ivf_probes=100, flann_checks=-1)
    queries = (base + np.vstack([rng.choice([-1, 1], 128), delta // 2, rng.choice([-1, 1], 128)])).astype(np.uint8)
    query_idx, point_idx = localizer._match(queries)
    # Query 0 matches point 0 (its two descriptors agree), query 1 is vetoed by point 3, query 2 matches point 2.
    assert query_idx.tolist() == [0, 2] and point_idx.tolist() == [0, 2]
    # A second query feature on a point already matched does not take it (one match per map point: the first).
    query_idx, point_idx = localizer._match(np.vstack([queries[2], queries[2], queries[0]]))
    assert query_idx.tolist() == [0, 2] and point_idx.tolist() == [2, 0]


def counting_detector(monkeypatch) -> list:
    """Count the live detector's runs."""
    import mapper.localize as localize_module

    runs, original = [], localize_module.LandmarkDetector.process

    def counted(self, gray):
        runs.append(1)
        return original(self, gray)

    monkeypatch.setattr(localize_module.LandmarkDetector, "process", counted)
    return runs


def look_alike_free_scene():
    """120 landmark points (two landmarks) seen by a known camera, their true projections and descriptors."""
    rng = np.random.default_rng(7)
    points_cam = np.column_stack([rng.uniform(-2, 2, 120), rng.uniform(-1.2, 1.2, 120), rng.uniform(3, 8, 120)])
    from mapper import sfm

    xy = sfm.project_to_image(points_cam, CAMERA)
    descriptors = rng.integers(0, 255, (120, 128)).astype(np.uint8)
    localizer = Localizer(point_xyz=points_cam, descriptors=descriptors, descriptor_point=np.arange(120),
                          point_landmark=np.repeat([1, 2], 60), keyframes=[], camera=CAMERA,
                          options=LocalizeOptions(query_scales=(0.6, 1.0)))
    return localizer, xy, descriptors


def test_a_finer_pass_runs_only_for_a_query_the_coarser_could_not_localize(monkeypatch):
    localizer, xy, descriptors = look_alike_free_scene()
    image = np.random.default_rng(8).integers(0, 256, (360, 540), dtype=np.uint8)
    coarse_too_few = {0.6: (xy[:10], descriptors[:10]), 1.0: (xy, descriptors)}  # SIFT replaced, per pass
    asked, detector_runs = [], counting_detector(monkeypatch)
    localizer.query_features = lambda gray, scale=1.0: (asked.append(scale), coarse_too_few[scale])[1]
    result = localizer.localize(image, "q")
    assert result.localized and result.inliers >= 100, result.reason
    assert np.allclose(result.world_from_cam, np.eye(4), atol=1e-3)
    assert asked == [0.6, 1.0] and len(detector_runs) == 1  # the detector's boxes serve both passes

    asked.clear(), detector_runs.clear()
    localizer.query_features = lambda gray, scale=1.0: (asked.append(scale), (xy, descriptors))[1]
    assert localizer.localize(image, "q").localized and asked == [0.6]  # localized at once: no finer pass

    asked.clear()
    localizer.query_features = lambda gray, scale=1.0: (asked.append(scale), (xy[:5], descriptors[:5]))[1]
    failed = localizer.localize(image, "q")
    assert asked == [0.6, 1.0] and not failed.localized and failed.world_from_cam is None
    assert failed.reason == "too few features (5 < 20)"  # the last pass's reason


def test_a_real_image_is_localized_at_the_coarse_pass_where_the_full_one_would():
    """Features of a shrunk image, brought back to full-image pixels, give the full image's pose."""
    from mapper import sfm

    rng = np.random.default_rng(9)
    texture = cv2.GaussianBlur(rng.integers(0, 256, (360, 540)).astype(np.uint8), (0, 0), 2.0)
    full = sfm.QueryFeatureExtractor(max_num_features=4096, peak_threshold=0.002)
    xy, descriptors = full.extract(texture)
    assert len(xy) > 200
    # The map: the full image's features at depth 4, seen by the identity camera.
    rays = np.column_stack([(xy - [270.0, 180.0]) / 400.0, np.ones(len(xy))])
    map_localizer = Localizer(point_xyz=4.0 * rays, descriptors=descriptors, descriptor_point=np.arange(len(xy)),
                              point_landmark=None, keyframes=[], camera=CAMERA,
                              options=LocalizeOptions(query_scales=(0.6,), guided_radius_px=0.0))
    result = map_localizer.localize(texture, "q")
    assert result.localized, result.reason
    assert np.linalg.norm(result.world_from_cam[:3, 3]) < 0.02  # the coarse features' pixels are the full image's
