"""FAST corners on one pyramid level (paper section 3.1, step 1.2).

The paper (like PTAM, which it builds on) uses FAST-10: a pixel is a corner when 10 contiguous pixels of the
16-pixel Bresenham circle of radius 3 are all brighter than centre + threshold or all darker than centre -
threshold. OpenCV offers only 9-of-16, 7-of-12 and 5-of-8. Every FAST-10 corner is a FAST-9 corner, so
``"10_16"`` takes OpenCV's 9_16 corners (without non-max suppression), keeps those that pass the 10-arc
test, scores them with the FAST-10 score (the largest threshold at which the pixel is still a FAST-10 corner)
and applies OpenCV's non-max suppression rule (score strictly greater than all 8 neighbours) to that score.
"""

from __future__ import annotations

import cv2
import numpy as np

# The 16-pixel circle of radius 3, (dx, dy), in order around the circle (as OpenCV's fast.cpp lists it).
CIRCLE_16 = np.array([
    (0, 3), (1, 3), (2, 2), (3, 1), (3, 0), (3, -1), (2, -2), (1, -3),
    (0, -3), (-1, -3), (-2, -2), (-3, -1), (-3, 0), (-3, 1), (-2, 2), (-1, 3),
], dtype=np.intp)
FAST10_ARC = 10

_OPENCV_TYPES = {
    "9_16": cv2.FastFeatureDetector_TYPE_9_16,
    "7_12": cv2.FastFeatureDetector_TYPE_7_12,
    "5_8": cv2.FastFeatureDetector_TYPE_5_8,
}
# 3x3 neighbourhood without its centre: a corner survives non-max suppression when its score is greater than
# the largest score among its 8 neighbours.
_RING_3X3 = np.array([[1, 1, 1], [1, 0, 1], [1, 1, 1]], dtype=np.uint8)


class FastDetector:
    """FAST corners of one grey image as an (N, 2) float32 array of integer (x, y) pixel positions."""

    def __init__(self, threshold: int = 30, fast_type: str = "10_16", nonmax_suppression: bool = True) -> None:
        self.threshold = int(threshold)
        self.fast_type = fast_type
        self.nonmax_suppression = nonmax_suppression
        if fast_type == "10_16":
            # Candidates only: FAST-10 and its non-max suppression are applied below.
            self._opencv = cv2.FastFeatureDetector_create(self.threshold, False, cv2.FastFeatureDetector_TYPE_9_16)
        elif fast_type in _OPENCV_TYPES:
            self._opencv = cv2.FastFeatureDetector_create(self.threshold, nonmax_suppression,
                                                          _OPENCV_TYPES[fast_type])
        else:
            raise ValueError(f"fast_type {fast_type!r}: use one of 10_16, {', '.join(_OPENCV_TYPES)}")

    def detect(self, gray: np.ndarray) -> np.ndarray:
        keypoints = self._opencv.detect(gray)
        if not keypoints:
            return np.empty((0, 2), np.float32)
        xy = cv2.KeyPoint_convert(keypoints).reshape(-1, 2)
        if self.fast_type != "10_16":
            return xy
        xi = xy[:, 0].astype(np.intp)
        yi = xy[:, 1].astype(np.intp)
        score = fast10_score(gray, xi, yi)
        corner = score >= self.threshold
        xi, yi, score = xi[corner], yi[corner], score[corner]
        if self.nonmax_suppression and len(score):
            keep = nonmax_suppression(gray.shape, xi, yi, score)
            xi, yi = xi[keep], yi[keep]
        return np.stack([xi, yi], axis=1).astype(np.float32)


def fast10_score(gray: np.ndarray, xi: np.ndarray, yi: np.ndarray, arc: int = FAST10_ARC) -> np.ndarray:
    """Largest t such that ``arc`` contiguous circle pixels are all > centre + t or all < centre - t.

    A pixel is a FAST-``arc`` corner at threshold T exactly when its score is >= T (OpenCV's score). Points must be at least 3
    pixels from the border.
    """
    if arc != FAST10_ARC:
        raise ValueError("fast10_score computes 10-pixel arcs only")
    centre = gray[yi, xi].astype(np.int16)
    circle = gray[yi[None, :] + CIRCLE_16[:, 1, None], xi[None, :] + CIRCLE_16[:, 0, None]].astype(np.int16)
    diff = circle - centre[None, :]  # (16, N): circle pixel minus centre
    signed = np.stack([diff, -diff])  # (2, 16, N): brighter margins, darker margins
    # The circle is closed: append its first 9 pixels, then take the minimum over every run of 10 by doubling
    # runs of 2, 4, 8 (+2): far faster than a sliding-window reduction.
    ring = np.concatenate([signed, signed[:, :arc - 1]], axis=1)  # (2, 25, N)
    run2 = np.minimum(ring[:, :-1], ring[:, 1:])  # run2[k] = min ring[k..k+1]
    run4 = np.minimum(run2[:, :-2], run2[:, 2:])
    run8 = np.minimum(run4[:, :-4], run4[:, 4:])
    run10 = np.minimum(run8[:, :16], run2[:, 8:24])  # (2, 16, N): every arc of 10 starting at 0..15
    margin = run10.max(axis=1).max(axis=0)  # best arc, brighter or darker
    # Strict inequality (OpenCV's and the original FAST's "> centre + t"): the score is one less than the margin.
    return margin.astype(np.int32) - 1


def nonmax_suppression(shape: tuple[int, int], xi: np.ndarray, yi: np.ndarray, score: np.ndarray) -> np.ndarray:
    """Mask of the corners whose score is greater than every 8-neighbour's (non-corners score 0)."""
    score_image = np.zeros(shape, np.int16)
    score_image[yi, xi] = score  # corner scores are >= threshold; a threshold-0 corner ties with empty pixels
    neighbour_max = cv2.dilate(score_image, _RING_3X3, borderType=cv2.BORDER_CONSTANT, borderValue=0)
    return score_image[yi, xi] > neighbour_max[yi, xi]
