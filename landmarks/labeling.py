"""Paper section 3, step 1: the map points inside a detector box get that view's id.

"Inside" means observed: a point is labelled by a box of frame k only when the SfM model's track says frame k
sees it (``PointMap`` observations) at a pixel inside the box. A bare projection of every map point would also
label the points behind the object (the wall behind a plant, the room behind a window), which the frame never
saw; the track does not.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from landmarks.types import PointMap

Box = tuple[float, float, float, float]  # (x0, y0, x1, y1) frame pixels, OpenCV convention, x0 <= x < x1


@dataclass
class View:
    """One detector box of one registered frame, with the map points it labels."""

    view_id: int
    keyframe: int  # index into ``PointMap.keyframes``
    box: Box  # the box the points were labelled with (detector box, grown by ``box_grow``)
    detector_box: Box  # the box as the detector gave it
    points: np.ndarray  # (n,) int: indices into the point map arrays, unique, sorted
    xy: np.ndarray  # (n, 2) float32: where this frame observes them, pixels


@dataclass
class Labelling:
    """All views of a walk and what was left out."""

    views: list[View]
    boxes: int  # boxes read, over all frames
    boxes_unregistered: int  # boxes of frames SfM did not register (no pose, no tracks)
    boxes_too_few_points: int  # boxes holding fewer than ``min_view_points`` observed points

    def labelled_points(self) -> np.ndarray:
        """Indices of the points that carry at least one view id."""
        if not self.views:
            return np.zeros(0, np.int64)
        return np.unique(np.concatenate([v.points for v in self.views]))


def grow_box(box: Box, share: float, width: int, height: int) -> Box:
    """``box`` grown by ``share`` of its size on every side, clipped to the frame."""
    x0, y0, x1, y1 = box
    dx, dy = share * (x1 - x0), share * (y1 - y0)
    return (max(-0.5, x0 - dx), max(-0.5, y0 - dy), min(width - 0.5, x1 + dx), min(height - 0.5, y1 + dy))


def inside(xy: np.ndarray, box: Box) -> np.ndarray:
    """Mask of the (n, 2) pixels inside ``box`` (x0 <= x < x1 and y0 <= y < y1)."""
    x0, y0, x1, y1 = box
    return (xy[:, 0] >= x0) & (xy[:, 0] < x1) & (xy[:, 1] >= y0) & (xy[:, 1] < y1)


def label_views(point_map: PointMap, boxes_by_frame: dict[str, list[Box]], min_view_points: int = 5,
                box_grow: float = 0.0, point_mask: np.ndarray | None = None) -> Labelling:
    """Views of every registered frame's boxes: the points that frame observes inside each box.

    ``boxes_by_frame``: frame name -> its detector boxes. ``point_mask`` (N,) bool restricts labelling to the
    points kept by the map filter (None = all points). View ids count from 0 in keyframe order, then box order.
    """
    keyframe_of = {kf.name: k for k, kf in enumerate(point_map.keyframes)}
    width, height = point_map.camera.width, point_map.camera.height
    order = np.argsort(point_map.obs_frame, kind="stable")
    bounds = np.searchsorted(point_map.obs_frame[order], np.arange(len(point_map.keyframes) + 1))
    views: list[View] = []
    boxes = unregistered = too_few = 0
    for name, frame_boxes in boxes_by_frame.items():
        boxes += len(frame_boxes)
        k = keyframe_of.get(name)
        if k is None:
            unregistered += len(frame_boxes)
            continue
        rows = order[bounds[k]:bounds[k + 1]]
        points, xy = point_map.obs_point[rows], point_map.obs_xy[rows]
        if point_mask is not None:
            keep = point_mask[points]
            points, xy = points[keep], xy[keep]
        for detector_box in frame_boxes:
            detector_box = tuple(float(v) for v in detector_box)
            box = grow_box(detector_box, box_grow, width, height) if box_grow > 0 else detector_box
            hit = inside(xy, box)
            # One frame observes a point once; unique() guards against a model that says otherwise.
            ids, first = np.unique(points[hit], return_index=True)
            if len(ids) < min_view_points:
                too_few += 1
                continue
            views.append(View(view_id=len(views), keyframe=k, box=box, detector_box=detector_box,
                              points=ids.astype(np.int64), xy=xy[hit][first].astype(np.float32)))
    views.sort(key=lambda v: (v.keyframe, v.view_id))
    for i, view in enumerate(views):
        view.view_id = i
    return Labelling(views=views, boxes=boxes, boxes_unregistered=unregistered, boxes_too_few_points=too_few)


def boxes_by_frame(detections: list[dict]) -> dict[str, list[Box]]:
    """Frame name -> boxes, from the records of ``detections.jsonl`` (``mapper.detect.read_detections``)."""
    return {record["frame"]: [tuple(float(v) for v in box) for box in record["boxes"]] for record in detections}
