"""The live landmark detector: what a robot runs on every camera frame (paper section 3.1, Fig. 5).

    detector = LandmarkDetector(DetectorOptions())
    for gray in camera:
        result = detector.process(gray)   # FrameDetections: points with track ids, landmark boxes

It is a pure function of the frames seen so far, in order: the map builder runs this same class over the
recording, so what the map stores is what the robot's own detector finds again.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from landmarks.options import DetectorOptions
from landmarks.saliency import Box, landmark_boxes
from landmarks.tracker import PointTracker, TrackedPoints, as_gray


@dataclass
class FrameDetections:
    """What the detector found on one frame."""

    index: int  # 0-based position of the frame in the stream given to the detector
    detected: bool  # True: FAST ran on this frame (a detection frame); False: points were tracked by LK
    points: TrackedPoints  # ids, xy (frame pixels, OpenCV convention), pyramid levels
    boxes: list[Box] = field(default_factory=list)  # landmark boxes (x0, y0, x1, y1), frame pixels


class LandmarkDetector:
    """FAST + pyramidal LK tracker, then saliency map, clustering and boxes on every frame."""

    def __init__(self, options: DetectorOptions | None = None) -> None:
        self.options = options or DetectorOptions()
        self.tracker = PointTracker(self.options)  # validates the options

    def reset(self) -> None:
        """Start a new stream: the next frame is a detection frame with index 0."""
        self.tracker.reset()

    def process(self, frame: np.ndarray) -> FrameDetections:
        """Detect landmarks on the next frame of the stream (grey uint8, or BGR which is converted)."""
        gray = as_gray(frame)
        index = self.tracker.frame_index
        points, detected = self.tracker.process(gray)
        height, width = gray.shape
        boxes = landmark_boxes(points.xy, points.levels, (width, height), self.options)
        return FrameDetections(index=index, detected=detected, points=points, boxes=boxes)
