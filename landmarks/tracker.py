"""The paper's point tracker (section 3.1, steps 1-2): FAST on every pyramid level on detection frames,
pyramidal Lucas-Kanade on the others, with stable integer track ids.

Detection frames are frame 0 and every N-th frame (``detection_interval``, N = 5): the point list becomes the
FAST corners of every level, projected to level-0 coordinates. On the other frames every point of the previous
frame is tracked by LK; lost points are dropped. A track id names one point for as long as it is tracked and
is never reused. With ``inherit_track_ids`` a new FAST point that lands where an old point was tracked to
(same level, within ``track_id_match_radius`` pixels of that level) keeps the old id; the point *set* on a
detection frame is still exactly the FAST corners, as in the paper.

Coordinates are level-0 (frame) pixels in OpenCV's convention: the centre of the top-left pixel is (0, 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from landmarks.fast import FastDetector
from landmarks.lk import LevelImages, LKSettings, PyramidLK
from landmarks.options import DetectorOptions
from landmarks.pyramid import build_pyramid, pyramid_levels


@dataclass
class TrackedPoints:
    """The points of one frame."""

    ids: np.ndarray  # (N,) int64 track ids, unique within a frame, never reused
    xy: np.ndarray  # (N, 2) float32 frame pixels, OpenCV convention (top-left pixel centre at 0, 0)
    levels: np.ndarray  # (N,) int8 pyramid level the point was detected on, 0 = the frame itself

    def __len__(self) -> int:
        return len(self.ids)

    @classmethod
    def empty(cls) -> "TrackedPoints":
        return cls(np.empty(0, np.int64), np.empty((0, 2), np.float32), np.empty(0, np.int8))

    def subset(self, mask: np.ndarray) -> "TrackedPoints":
        return TrackedPoints(self.ids[mask], self.xy[mask], self.levels[mask])


def as_gray(frame: np.ndarray) -> np.ndarray:
    """A uint8 grey frame; BGR (3 channels) or BGRA frames are converted, anything else is refused."""
    if frame.dtype != np.uint8:
        raise ValueError(f"frames must be uint8 images, got {frame.dtype}")
    if frame.ndim == 2:
        return frame
    if frame.ndim == 3 and frame.shape[2] == 3:
        return cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    if frame.ndim == 3 and frame.shape[2] == 4:
        return cv2.cvtColor(frame, cv2.COLOR_BGRA2GRAY)
    raise ValueError(f"frames must be grey (H, W) or BGR (H, W, 3) images, got shape {frame.shape}")


class PointTracker:
    """Feed frames in recording order to :meth:`process`; one tracker per camera stream."""

    def __init__(self, options: DetectorOptions | None = None) -> None:
        self.options = options or DetectorOptions()
        self.options.validate()
        o = self.options
        self.fast = FastDetector(o.fast_threshold, o.fast_type, o.fast_nonmax_suppression)
        self.lk = PyramidLK(LKSettings(window=o.lk_window, max_iterations=o.lk_max_iterations,
                                       epsilon=o.lk_epsilon, min_eigen_threshold=o.lk_min_eigen_threshold,
                                       weights=o.lk_weights, refine_to_level0=o.lk_refine_to_level0))
        self.reset()

    def reset(self) -> None:
        """Forget the stream: the next frame is frame 0 (a detection frame) and ids restart at 0."""
        self.frame_index = 0
        self.frame_size: tuple[int, int] | None = None  # (width, height)
        self.n_levels = 0
        self._next_id = 0
        self._prev_pyramid: list[np.ndarray] | None = None
        self._prev_level_images: list[LevelImages] | None = None
        self._prev_points = TrackedPoints.empty()

    def is_detection_frame(self, index: int) -> bool:
        return index % self.options.detection_interval == 0

    def process(self, frame: np.ndarray) -> tuple[TrackedPoints, bool]:
        """The points of this frame and whether FAST ran on it (a detection frame)."""
        gray = as_gray(frame)
        height, width = gray.shape
        if self.frame_size is None:
            self.frame_size = (width, height)
            self.n_levels = pyramid_levels(width, height, self.options.pyramid_min_size)
        elif self.frame_size != (width, height):
            raise ValueError(f"frame {self.frame_index} is {width}x{height} but the stream started at "
                             f"{self.frame_size[0]}x{self.frame_size[1]}; call reset() for a new stream")
        pyramid = build_pyramid(gray, self.n_levels, self.options.pyramid_sigma)
        level_images = self.lk.level_images(pyramid)
        detected = self.is_detection_frame(self.frame_index)
        if detected:
            points = self._detect(pyramid, level_images)
        else:
            points = self._track(pyramid, level_images)
        self._prev_pyramid, self._prev_level_images, self._prev_points = pyramid, level_images, points
        self.frame_index += 1
        return points, detected

    # -- steps ----------------------------------------------------------------------------------------

    def _track(self, pyramid: list[np.ndarray], level_images: list[LevelImages] | None) -> TrackedPoints:
        prev = self._prev_points
        if len(prev) == 0:
            return TrackedPoints.empty()
        xy, found = self.lk.track(self._prev_pyramid, pyramid, prev.xy, prev.levels,
                                  self._prev_level_images, level_images)
        return TrackedPoints(prev.ids[found], xy[found], prev.levels[found])

    def _detect(self, pyramid: list[np.ndarray], level_images: list[LevelImages] | None) -> TrackedPoints:
        per_level = [self.fast.detect(image) for image in pyramid]
        xy = np.concatenate([corners * float(2 ** level) for level, corners in enumerate(per_level)])
        levels = np.concatenate([np.full(len(c), level, np.int8) for level, c in enumerate(per_level)])
        ids = np.full(len(xy), -1, np.int64)
        if self.options.inherit_track_ids and len(self._prev_points):
            tracked = self._track(pyramid, level_images)
            for level in range(len(pyramid)):
                new_index = np.nonzero(levels == level)[0]
                old_index = np.nonzero(tracked.levels == level)[0]
                if len(new_index) and len(old_index):
                    scale = float(2 ** level)
                    new_pos, old_pos = xy[new_index] / scale, tracked.xy[old_index] / scale
                    pairs_new, pairs_old = match_points(new_pos, old_pos, pyramid[level].shape,
                                                        self.options.track_id_match_radius)
                    ids[new_index[pairs_new]] = tracked.ids[old_index[pairs_old]]
        fresh = ids < 0
        ids[fresh] = np.arange(self._next_id, self._next_id + int(fresh.sum()))
        self._next_id += int(fresh.sum())
        return TrackedPoints(ids, xy.astype(np.float32), levels)


def match_points(new_xy: np.ndarray, old_xy: np.ndarray, shape: tuple[int, int],
                 radius: float) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one pairs (new index, old index) closer than ``radius`` in x and in y, closest pairs first.

    ``new_xy`` are integer FAST positions; ``old_xy`` are looked up through an index image of their rounded
    positions (two old points rounding to one pixel: the later one is kept).
    """
    height, width = shape
    reach = int(np.ceil(radius))
    lookup = np.full((height + 2 * reach, width + 2 * reach), -1, np.int64)
    old_round = np.rint(old_xy).astype(np.intp)
    inside = (old_round[:, 0] >= 0) & (old_round[:, 0] < width) & (old_round[:, 1] >= 0) & (old_round[:, 1] < height)
    inside_index = np.nonzero(inside)[0]
    lookup[old_round[inside, 1] + reach, old_round[inside, 0] + reach] = inside_index
    new_round = np.rint(new_xy).astype(np.intp)
    cand_new, cand_old = [], []
    for dy in range(-reach, reach + 1):
        for dx in range(-reach, reach + 1):
            rows = np.clip(new_round[:, 1] + dy + reach, 0, height + 2 * reach - 1)
            cols = np.clip(new_round[:, 0] + dx + reach, 0, width + 2 * reach - 1)
            hit = lookup[rows, cols]
            found = np.nonzero(hit >= 0)[0]
            cand_new.append(found)
            cand_old.append(hit[found])
    cand_new = np.concatenate(cand_new)
    cand_old = np.concatenate(cand_old)
    if len(cand_new) == 0:
        return cand_new, cand_old
    delta = np.abs(new_xy[cand_new] - old_xy[cand_old])
    close = (delta <= radius).all(axis=1)
    cand_new, cand_old = cand_new[close], cand_old[close]
    distance = np.hypot(*delta[close].T)
    order = np.argsort(distance, kind="stable")
    cand_new, cand_old = cand_new[order], cand_old[order]
    # Closest first: each old point goes to its closest new point, then each new point keeps its closest old one.
    _, first_per_old = np.unique(cand_old, return_index=True)
    keep = np.sort(first_per_old)
    cand_new, cand_old = cand_new[keep], cand_old[keep]
    _, first_per_new = np.unique(cand_new, return_index=True)
    keep = np.sort(first_per_new)
    return cand_new[keep], cand_old[keep]
