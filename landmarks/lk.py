"""Pyramidal iterative Lucas-Kanade on our own pyramid (paper section 3.1, step 2).

The paper tracks "top down" through its pyramid (Gaussian sigma 0.6, see :mod:`landmarks.pyramid`) with a
*weighted* iterative LK: at most 4 iterations, precision 0.1, a 7x7 window, logarithmic weights. OpenCV's
``calcOpticalFlowPyrLK`` builds its own pyramid (a 5x5 binomial filter) and its window is unweighted, so:

* the top-down loop is ours: on each level, coarse to fine, every point still to be refined is tracked by one
  single-level LK call that starts from the flow found on the level above (x2);
* the single-level LK is either OpenCV's (``weights="uniform"``, the default: fast and well tested) or
  :class:`WeightedLK`, a vectorised numpy LK with logarithmic window weights (``weights="log"``).

As in OpenCV, a point that fails on an intermediate level keeps its current estimate; only the status on the
last level a point is refined on decides whether it is lost.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

# Remap (our bilinear sampler) refuses maps of 32767 rows or more: sample in chunks of this many points.
_REMAP_MAX_ROWS = 32000


@dataclass(frozen=True)
class LKSettings:
    window: int = 7
    max_iterations: int = 4
    epsilon: float = 0.1
    min_eigen_threshold: float = 1e-4
    weights: str = "uniform"  # "uniform" (OpenCV) | "log" (WeightedLK)
    refine_to_level0: bool = True  # False: stop each point at its own detection level

    @property
    def criteria(self) -> tuple[int, int, float]:
        return (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, self.max_iterations, self.epsilon)


def log_window_weights(window: int) -> np.ndarray:
    """Logarithmic window weights, (window*window,), row-major, scaled to mean 1.

    w(r) = ln(2 + r_max - r) with r the distance of the window pixel from the centre and r_max the corner's:
    the centre pixel weighs ln(2 + r_max) (1.9 for 7x7), the corners ln 2 (0.69).
    """
    half = (window - 1) / 2
    dy, dx = np.mgrid[-half:half + 1, -half:half + 1]
    distance = np.hypot(dx, dy).ravel()
    weights = np.log(2.0 + distance.max() - distance)
    return (weights / weights.mean()).astype(np.float32)


class LevelImages:
    """What the numpy LK needs of one pyramid level: float pixels and Scharr gradients (grey levels/pixel)."""

    def __init__(self, level: np.ndarray) -> None:
        self.image = level.astype(np.float32)
        grad_x = cv2.Scharr(self.image, cv2.CV_32F, 1, 0, scale=1 / 32)
        grad_y = cv2.Scharr(self.image, cv2.CV_32F, 0, 1, scale=1 / 32)
        self.stacked = cv2.merge([self.image, grad_x, grad_y])  # (H, W, 3): sampled in one remap


def _sample(image: np.ndarray, map_x: np.ndarray, map_y: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``image`` (one or more channels) at (map_x, map_y), both (N, K) float32; border
    pixels repeat."""
    if len(map_x) <= _REMAP_MAX_ROWS:
        return cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return np.concatenate([_sample(image, map_x[i:i + _REMAP_MAX_ROWS], map_y[i:i + _REMAP_MAX_ROWS])
                           for i in range(0, len(map_x), _REMAP_MAX_ROWS)])


class WeightedLK:
    """Single-level iterative LK with a weighted window, vectorised over points.

    Forward-additive LK with the template's gradient (like OpenCV): G = sum w grad grad^T is fixed per point;
    each iteration solves G d = sum w (I_prev - I_next) grad and moves the point by d, until |d| < epsilon or
    ``max_iterations``. A point is lost when the smallest eigenvalue of G (OpenCV's normalisation: per window
    pixel, gradients x32 and /2^20) is below ``min_eigen_threshold`` or it leaves the level.
    """

    def __init__(self, settings: LKSettings) -> None:
        self.settings = settings
        half = (settings.window - 1) / 2
        dy, dx = np.mgrid[-half:half + 1, -half:half + 1]
        self.offset_x = dx.ravel().astype(np.float32)
        self.offset_y = dy.ravel().astype(np.float32)
        self.weights = log_window_weights(settings.window) if settings.weights == "log" else \
            np.ones(settings.window ** 2, np.float32)

    def track(self, prev: LevelImages, next_image: np.ndarray, prev_pts: np.ndarray,
              guess: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """New positions (N, 2) float32 and a found mask (N,) for ``prev_pts`` starting from ``guess``."""
        s = self.settings
        height, width = next_image.shape
        map_x = prev_pts[:, 0:1] + self.offset_x
        map_y = prev_pts[:, 1:2] + self.offset_y
        # One bilinear pass over [image, grad_x, grad_y] stacked as channels: (N, K, 3).
        template, gx, gy = np.ascontiguousarray(_sample(prev.stacked, map_x, map_y).transpose(2, 0, 1))
        w = self.weights
        weighted_gx, weighted_gy = w * gx, w * gy
        gxx = np.einsum("ij,ij->i", weighted_gx, gx)
        gxy = np.einsum("ij,ij->i", weighted_gx, gy)
        gyy = np.einsum("ij,ij->i", weighted_gy, gy)
        det = gxx * gyy - gxy * gxy
        min_eigen = (gxx + gyy - np.sqrt((gxx - gyy) ** 2 + 4 * gxy ** 2)) / 2
        # OpenCV's scale: Scharr derivatives x32 squared, times 2^-20, per window pixel.
        found = (min_eigen * (32.0 ** 2 / 2 ** 20) / len(w) >= s.min_eigen_threshold) & (np.abs(det) > 1e-6)
        pts = guess.astype(np.float32).copy()
        active = np.nonzero(found)[0]
        # Per active point: the template, weighted gradients and inverse of G, compressed as points converge.
        template, weighted_gx, weighted_gy = template[active], weighted_gx[active], weighted_gy[active]
        inv_xx, inv_xy, inv_yy = gyy[active] / det[active], -gxy[active] / det[active], gxx[active] / det[active]
        for _ in range(s.max_iterations):
            if len(active) == 0:
                break
            q = pts[active]
            moved = _sample(next_image, q[:, 0:1] + self.offset_x, q[:, 1:2] + self.offset_y)
            error = template - moved
            bx = np.einsum("ij,ij->i", error, weighted_gx)
            by = np.einsum("ij,ij->i", error, weighted_gy)
            step_x = inv_xx * bx + inv_xy * by
            step_y = inv_xy * bx + inv_yy * by
            pts[active, 0] += step_x
            pts[active, 1] += step_y
            moving = step_x ** 2 + step_y ** 2 > s.epsilon ** 2
            active = active[moving]
            template, weighted_gx, weighted_gy = template[moving], weighted_gx[moving], weighted_gy[moving]
            inv_xx, inv_xy, inv_yy = inv_xx[moving], inv_xy[moving], inv_yy[moving]
        inside = (pts[:, 0] >= 0) & (pts[:, 0] <= width - 1) & (pts[:, 1] >= 0) & (pts[:, 1] <= height - 1)
        return pts, found & inside


def track_level_opencv(prev: np.ndarray, next_image: np.ndarray, prev_pts: np.ndarray, guess: np.ndarray,
                       settings: LKSettings) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's LK on one level only (maxLevel 0), started from ``guess``: positions (N, 2), found (N,)."""
    new_pts, status, _ = cv2.calcOpticalFlowPyrLK(
        prev, next_image, prev_pts.reshape(-1, 1, 2), guess.reshape(-1, 1, 2).copy(),
        winSize=(settings.window, settings.window), maxLevel=0, criteria=settings.criteria,
        flags=cv2.OPTFLOW_USE_INITIAL_FLOW, minEigThreshold=settings.min_eigen_threshold)
    return new_pts.reshape(-1, 2), status.reshape(-1).astype(bool)


class PyramidLK:
    """Top-down pyramidal LK between two pyramids built by :func:`landmarks.pyramid.build_pyramid`."""

    def __init__(self, settings: LKSettings) -> None:
        self.settings = settings
        self._weighted = WeightedLK(settings) if settings.weights == "log" else None

    def level_images(self, pyramid: list[np.ndarray]) -> list[LevelImages] | None:
        """Per-level float images and gradients, needed by the weighted LK only (None for OpenCV's)."""
        if self._weighted is None:
            return None
        return [LevelImages(level) for level in pyramid]

    def track(self, prev_pyramid: list[np.ndarray], next_pyramid: list[np.ndarray], xy: np.ndarray,
              levels: np.ndarray, prev_level_images: list[LevelImages] | None = None,
              next_level_images: list[LevelImages] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Track level-0 positions ``xy`` (N, 2) of points detected on ``levels`` (N,) into the next frame.

        Returns the new level-0 positions (N, 2) float32 and a mask of the points found (inside the frame).
        The weighted LK reuses ``*_level_images`` when given (see :meth:`level_images`).
        """
        count = len(xy)
        flow = np.zeros((count, 2), np.float32)  # level-0 pixels
        found = np.zeros(count, bool)
        if count == 0:
            return xy.astype(np.float32), found
        if self._weighted is not None:
            prev_level_images = prev_level_images or self.level_images(prev_pyramid)
            next_level_images = next_level_images or self.level_images(next_pyramid)
        top = len(prev_pyramid) - 1
        # With per-level stopping, a point detected on level L is refined on levels top..L.
        last_level = np.zeros(count, np.intp) if self.settings.refine_to_level0 else \
            np.minimum(levels.astype(np.intp), top)
        for level in range(top, -1, -1):
            todo = np.nonzero(last_level <= level)[0]
            if len(todo) == 0:
                continue
            scale = float(2 ** level)
            start = (xy[todo] / scale).astype(np.float32)
            guess = ((xy[todo] + flow[todo]) / scale).astype(np.float32)
            if self._weighted is None:
                new_pts, ok = track_level_opencv(prev_pyramid[level], next_pyramid[level], start, guess,
                                                 self.settings)
            else:
                new_pts, ok = self._weighted.track(prev_level_images[level], next_level_images[level].image,
                                                   start, guess)
            flow[todo[ok]] = new_pts[ok] * scale - xy[todo[ok]]
            finishing = last_level[todo] == level
            found[todo[finishing]] = ok[finishing]
        new_xy = (xy + flow).astype(np.float32)
        height, width = next_pyramid[0].shape
        inside = (new_xy[:, 0] >= 0) & (new_xy[:, 0] <= width - 1) & (new_xy[:, 1] >= 0) & (new_xy[:, 1] <= height - 1)
        return new_xy, found & inside
