"""Pyramid, FAST-10 and the LK tracker: each rule pinned, tracking accuracy on rendered frames."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from landmarks.fast import CIRCLE_16, FastDetector
from landmarks.lk import log_window_weights
from landmarks.options import DetectorOptions
from landmarks.pyramid import build_pyramid, pyramid_levels
from landmarks.tracker import PointTracker
from tests.synthetic import project, render_posters


@pytest.fixture(scope="module")
def posters():
    return render_posters(n_frames=30)


def brute_force_fast(gray: np.ndarray, threshold: int, arc: int = 10) -> tuple[set, np.ndarray]:
    """Every FAST-arc corner (x, y) of the image by the segment test on every pixel, and the score image
    (largest t still passing; -1 for non-corners)."""
    g = gray.astype(np.int16)
    h, w = g.shape
    centre = g[3:h - 3, 3:w - 3]
    diff = np.stack([g[3 + dy:h - 3 + dy, 3 + dx:w - 3 + dx] - centre for dx, dy in CIRCLE_16], axis=-1)
    best = np.full(centre.shape, -1000, np.int32)
    for sign in (1, -1):
        ring = np.concatenate([sign * diff, sign * diff[..., :arc - 1]], axis=-1)
        for start in range(16):
            best = np.maximum(best, ring[..., start:start + arc].min(axis=-1) - 1)
    score = np.full((h, w), -1, np.int32)
    score[3:h - 3, 3:w - 3] = np.where(best >= threshold, best, -1)
    ys, xs = np.nonzero(score >= 0)
    return set(zip(xs.tolist(), ys.tolist())), score


# --- pyramid ---------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("size, levels", [((540, 360), 4), ((400, 256), 4), ((400, 255), 3), ((512, 600), 5),
                                           ((511, 600), 4), ((32, 40), 1), ((31, 40), 1)])
def test_pyramid_size_is_floor_log2_of_min_side_over_16(size, levels):
    assert pyramid_levels(*size) == levels


def test_pyramid_refuses_frames_under_16_pixels_and_min_size_is_an_option():
    with pytest.raises(ValueError, match="too small"):
        pyramid_levels(15, 200)
    assert pyramid_levels(540, 360, min_size=8) == 5


def test_each_level_is_a_2x_decimation_after_gaussian_sigma_0_6():
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (360, 540), dtype=np.uint8)
    pyramid = build_pyramid(frame, 4, 0.6)
    assert [p.shape for p in pyramid] == [(360, 540), (180, 270), (90, 135), (45, 68)]
    assert pyramid[0] is frame
    np.testing.assert_array_equal(pyramid[1], cv2.GaussianBlur(frame, (0, 0), 0.6)[::2, ::2])
    np.testing.assert_array_equal(pyramid[2], cv2.GaussianBlur(pyramid[1], (0, 0), 0.6)[::2, ::2])
    np.testing.assert_array_equal(build_pyramid(frame, 2, 0.0)[1], frame[::2, ::2])


def test_level_pixel_i_sits_on_frame_pixel_2_power_level_times_i():
    frame = np.zeros((128, 128), np.uint8)
    frame[40, 24] = 255  # (x, y) = (24, 40)
    pyramid = build_pyramid(frame, 4, 0.6)
    for level, image in enumerate(pyramid):
        y, x = np.unravel_index(np.argmax(image), image.shape)
        assert (x * 2 ** level, y * 2 ** level) == (24, 40)


# --- FAST ------------------------------------------------------------------------------------------------------

def test_fast10_equals_the_brute_force_segment_test():
    rng = np.random.default_rng(1)
    image = cv2.GaussianBlur(rng.integers(0, 256, (120, 160), dtype=np.uint8), (0, 0), 1.0)
    image = cv2.normalize(image, None, 0, 255, cv2.NORM_MINMAX)
    expected, _ = brute_force_fast(image, 30)
    found = FastDetector(30, "10_16", nonmax_suppression=False).detect(image)
    assert len(expected) > 50
    assert set(map(tuple, found.astype(int).tolist())) == expected


def test_fast10_non_max_suppression_keeps_strict_3x3_maxima_of_the_fast10_score():
    rng = np.random.default_rng(2)
    image = cv2.GaussianBlur(rng.integers(0, 256, (120, 160), dtype=np.uint8), (0, 0), 1.0)
    image = cv2.normalize(image, None, 0, 255, cv2.NORM_MINMAX)
    corners, score = brute_force_fast(image, 30)
    padded = np.pad(score, 1, constant_values=-1)
    expected = set()
    for x, y in corners:
        window = np.maximum(padded[y:y + 3, x:x + 3], 0)  # OpenCV: non-corner neighbours score 0
        centre = window[1, 1]
        window[1, 1] = 0
        if centre > window.max():
            expected.add((x, y))
    found = FastDetector(30, "10_16", nonmax_suppression=True).detect(image)
    assert 0 < len(found) < len(corners)
    assert set(map(tuple, found.astype(int).tolist())) == expected


@pytest.mark.parametrize("arc, fast10_finds_it", [(9, False), (10, True), (11, True)])
def test_fast10_needs_10_contiguous_pixels_where_opencv_fast9_needs_9(arc, fast10_finds_it):
    image = np.full((21, 21), 100, np.uint8)
    for dx, dy in CIRCLE_16[:arc]:
        image[10 + dy, 10 + dx] = 200  # an arc of `arc` bright pixels around (10, 10)
    def finds(fast_type):
        return (10, 10) in set(map(tuple, FastDetector(30, fast_type, False).detect(image).astype(int).tolist()))
    assert finds("9_16")
    assert finds("10_16") == fast10_finds_it


def test_threshold_30_is_strict():
    image = np.full((21, 21), 100, np.uint8)
    for dx, dy in CIRCLE_16[:12]:
        image[10 + dy, 10 + dx] = 130  # exactly +30: not brighter than centre + 30
    def detect(img):
        return (10, 10) in set(map(tuple, FastDetector(30).detect(img).astype(int).tolist()))
    assert not detect(image)
    for dx, dy in CIRCLE_16[:12]:
        image[10 + dy, 10 + dx] = 131
    assert detect(image)


# --- tracker ---------------------------------------------------------------------------------------------------

def run_tracker(frames, **changes):
    tracker = PointTracker(DetectorOptions(**changes))
    return [tracker.process(frame) for frame in frames]


def test_fast_runs_on_frame_0_and_every_5th_frame(posters):
    flags = [detected for _, detected in run_tracker(posters.frames[:16])]
    assert flags == [i % 5 == 0 for i in range(16)]
    flags = [detected for _, detected in run_tracker(posters.frames[:7], detection_interval=3)]
    assert flags == [i % 3 == 0 for i in range(7)]


def test_detected_points_come_from_every_level_at_level_0_coordinates(posters):
    points, detected = run_tracker(posters.frames[:1])[0]
    assert detected and set(points.levels.tolist()) == {0, 1, 2, 3}
    for level in range(4):
        xy = points.xy[points.levels == level]
        np.testing.assert_array_equal(xy % 2 ** level, 0)  # FAST pixel (i, j) of level L is frame pixel 2^L (i, j)


def test_track_ids_are_unique_stable_and_never_reused(posters):
    results = run_tracker(posters.frames)
    seen_in: dict[int, list[int]] = {}
    for index, (points, detected) in enumerate(results):
        assert len(np.unique(points.ids)) == len(points.ids)
        if not detected:
            previous = results[index - 1][0]
            assert np.isin(points.ids, previous.ids).all()  # LK frames only keep or lose points
        for track in points.ids.tolist():
            seen_in.setdefault(track, []).append(index)
    for frames in seen_in.values():
        assert frames == list(range(frames[0], frames[-1] + 1))  # an id that disappears never comes back
    inherited = [np.isin(p.ids, results[i - 1][0].ids).mean() for i, (p, d) in enumerate(results) if d and i]
    assert np.mean(inherited) > 0.5  # re-detected corners keep their ids across detection frames
    fresh = run_tracker(posters.frames[:11], inherit_track_ids=False)
    assert not np.isin(fresh[5][0].ids, fresh[4][0].ids).any()


def tracking_errors(sequence, results) -> np.ndarray:
    """Per LK-tracked point: distance to where the homography takes its position on the last detection frame."""
    anchors: dict[int, tuple[int, np.ndarray]] = {}
    errors = []
    for index, (points, detected) in enumerate(results):
        if detected:
            anchors = {track: (index, xy) for track, xy in zip(points.ids.tolist(), points.xy)}
            continue
        for track, xy in zip(points.ids.tolist(), points.xy):
            start, start_xy = anchors[track]
            motion = sequence.frame_from_world[index] @ np.linalg.inv(sequence.frame_from_world[start])
            errors.append(np.hypot(*(xy - project(motion, start_xy)[0])))
    return np.array(errors)


@pytest.mark.parametrize("changes", [{}, {"lk_weights": "log"}, {"lk_refine_to_level0": False}],
                         ids=["opencv-lk", "log-weighted-lk", "stop-at-own-level"])
def test_median_tracking_error_under_half_a_pixel(posters, changes):
    results = run_tracker(posters.frames, **changes)
    errors = tracking_errors(posters, results)
    assert len(errors) > 5000
    assert np.median(errors) < 0.5
    lost = 1 - np.mean([len(results[i][0]) / len(results[i - 1][0]) for i in range(1, 30) if i % 5])
    assert lost < 0.05  # the posters stay in view: almost every point is kept


def test_pure_translation_is_recovered_to_a_tenth_of_a_pixel():
    rng = np.random.default_rng(4)
    texture = cv2.GaussianBlur(rng.integers(0, 256, (400, 600), dtype=np.uint8), (0, 0), 1.5)
    texture = cv2.normalize(texture, None, 0, 255, cv2.NORM_MINMAX)
    shift = np.array([2.3, -1.7])
    moved = cv2.warpAffine(texture, np.array([[1, 0, shift[0]], [0, 1, shift[1]]]), (600, 400),
                           flags=cv2.INTER_LINEAR)
    for weights in ("uniform", "log"):
        tracker = PointTracker(DetectorOptions(lk_weights=weights))
        first, _ = tracker.process(texture[50:350, 50:550])
        second, _ = tracker.process(moved[50:350, 50:550])
        kept = np.isin(first.ids, second.ids)
        error = np.hypot(*(second.xy - (first.xy[kept] + shift)).T)
        assert kept.mean() > 0.9
        assert np.median(error) < 0.1


def test_log_weights_fall_from_centre_to_corner():
    weights = log_window_weights(7).reshape(7, 7)
    assert weights.mean() == pytest.approx(1.0)
    assert weights[3, 3] == weights.max() and weights[0, 0] == weights.min()
    r_max = np.hypot(3, 3)
    assert weights[3, 3] / weights[0, 0] == pytest.approx(np.log(2 + r_max) / np.log(2), rel=1e-5)


def test_stream_errors_are_clear():
    tracker = PointTracker()
    tracker.process(np.zeros((100, 120), np.uint8))
    with pytest.raises(ValueError, match="reset"):
        tracker.process(np.zeros((100, 121), np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        PointTracker().process(np.zeros((100, 120), np.float32))
    with pytest.raises(ValueError, match="too small"):
        PointTracker().process(np.zeros((10, 120), np.uint8))
    with pytest.raises(ValueError, match="detection_interval"):
        PointTracker(DetectorOptions(detection_interval=0))
