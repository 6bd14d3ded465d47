"""The whole live detector on rendered posters: every poster boxed, nothing on the plain wall."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from landmarks.detector import FrameDetections, LandmarkDetector
from landmarks.options import DetectorOptions
from tests.synthetic import render_posters


@pytest.fixture(scope="module")
def posters():
    return render_posters(n_frames=30)


def iou(a, b) -> float:
    w = min(a[2], b[2]) - max(a[0], b[0])
    h = min(a[3], b[3]) - max(a[1], b[1])
    if w <= 0 or h <= 0:
        return 0.0
    return w * h / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - w * h)


def share_inside(box, region) -> float:
    w = max(0.0, min(box[2], region[2]) - max(box[0], region[0]))
    h = max(0.0, min(box[3], region[3]) - max(box[1], region[1]))
    return w * h / ((box[2] - box[0]) * (box[3] - box[1]))


def run(frames, **changes) -> list[FrameDetections]:
    detector = LandmarkDetector(DetectorOptions(**changes))
    return [detector.process(frame) for frame in frames]


@pytest.mark.parametrize("changes", [{}, {"lk_weights": "log"}, {"fast_type": "9_16"}],
                         ids=["default", "log-weighted-lk", "opencv-fast9"])
def test_every_poster_is_boxed_on_90_percent_of_frames_and_the_wall_never(posters, changes):
    results = run(posters.frames, **changes)
    covered = np.zeros((len(results), len(posters.poster_corners)), bool)
    for index, result in enumerate(results):
        truth = posters.poster_boxes(index)
        for k, poster in enumerate(truth):
            covered[index, k] = any(iou(poster, box) >= 0.3 for box in result.boxes)
        for box in result.boxes:  # no box on the plain background: each lies mostly on a poster
            assert max(share_inside(box, poster) for poster in truth) >= 0.5, (index, box)
    assert covered.mean(axis=0).min() >= 0.9, covered.mean(axis=0)


def test_literal_sequential_clustering_splits_the_posters(posters):
    # The reason cluster_merge is on by default: the paper's rule read literally cuts each poster in strips.
    results = run(posters.frames, cluster_merge=False)
    covered = [[any(iou(p, b) >= 0.3 for b in r.boxes) for p in posters.poster_boxes(i)] for i, r in enumerate(results)]
    assert np.mean(covered) < 0.9


def test_plain_frames_give_no_points_and_no_boxes():
    blank = np.full((360, 540), 128, np.uint8)
    results = run([blank] * 7)
    assert all(len(r.points) == 0 and r.boxes == [] for r in results)
    assert [r.detected for r in results] == [True, False, False, False, False, True, False]


def test_frame_detections_fields(posters):
    detector = LandmarkDetector()
    first = detector.process(posters.frames[0])
    second = detector.process(posters.frames[1])
    assert (first.index, first.detected, second.index, second.detected) == (0, True, 1, False)
    assert first.points.ids.dtype == np.int64 and first.points.xy.dtype == np.float32
    assert first.points.xy.shape == (len(first.points), 2) and first.points.levels.dtype == np.int8
    for x0, y0, x1, y1 in first.boxes:
        assert -0.5 <= x0 < x1 <= 539.5 and -0.5 <= y0 < y1 <= 359.5
    detector.reset()
    again = detector.process(posters.frames[0])
    assert again.index == 0 and np.array_equal(again.points.ids, first.points.ids)
    assert again.boxes == first.boxes  # deterministic


def test_bgr_frames_are_converted(posters):
    grey = run(posters.frames[:6])
    colour = run([cv2.cvtColor(f, cv2.COLOR_GRAY2BGR) for f in posters.frames[:6]])
    for a, b in zip(grey, colour):
        assert a.boxes == b.boxes and np.array_equal(a.points.xy, b.points.xy)


def test_option_mistakes_are_refused():
    with pytest.raises(ValueError, match="fast_type"):
        LandmarkDetector(DetectorOptions(fast_type="12_16"))
    with pytest.raises(ValueError, match="box_shrink"):
        LandmarkDetector(DetectorOptions(box_shrink=1.0))
