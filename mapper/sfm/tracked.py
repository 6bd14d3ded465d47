"""The frames between keyframes as :mod:`mapper.frame_tracks` followed them, written into a COLMAP database: their
keypoints and descriptors (features step) and their matches as verified two-view geometries (registration step),
so that :func:`mapper.sfm.register.register_frames` registers and triangulates them as it does SIFT-matched frames.

A tracked keypoint's descriptor is the keyframe keypoint's it was tracked from (the keyframe before it when it
has one): the frame's appearance at that point is not described again. The map's point descriptors are medoids
over a track's observations (:func:`mapper.sfm.model.point_map`): a copied descriptor repeats the keyframe's, so
the medoid leans to the keyframes the frames were tracked from, and is always one of the keyframes' own.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap

from mapper.frame_tracks import FrameTracks
from mapper.sfm.options import UNCALIBRATED


def write_tracked_features(database_path: Path, tracks: FrameTracks) -> None:
    """Keypoints (the tracked positions, COLMAP pixels, with the source keypoint's affine shape) and descriptors
    (the source keypoint's) of every tracked frame, into the database that holds their images without features
    and the keyframes' SIFT."""
    db = pycolmap.Database.open(database_path)
    try:
        ids = {image.name: image.image_id for image in db.read_all_images()}
        sources: dict[str, tuple[np.ndarray, pycolmap.FeatureDescriptors]] = {}

        def source(name: str) -> tuple[np.ndarray, pycolmap.FeatureDescriptors]:
            if name not in sources:
                if len(sources) > 8:  # the runs go in recording order: the keyframes behind are done with
                    sources.pop(next(iter(sources)))
                sources[name] = (np.asarray(db.read_keypoints(ids[name]), np.float32), db.read_descriptors(ids[name]))
            return sources[name]

        for frame in tracks.frames.values():
            before, after = source(frame.keyframe_before), source(frame.keyframe_after)
            which, keypoint = frame.source()
            columns = max(before[0].shape[1], after[0].shape[1])
            keypoints = _gather(which, keypoint, before[0], after[0]).astype(np.float32).reshape(-1, columns)
            keypoints[:, :2] = frame.xy + 0.5  # OpenCV -> COLMAP pixels
            data = _gather(which, keypoint, np.asarray(before[1].data), np.asarray(after[1].data)).astype(np.uint8)
            image_id = ids[frame.name]
            if db.exists_keypoints(image_id) or db.exists_descriptors(image_id):
                raise ValueError(f"{database_path}: {frame.name} has features already; tracked frames have none")
            db.write_keypoints(image_id, keypoints)
            db.write_descriptors(image_id, pycolmap.FeatureDescriptors(before[1].type, np.ascontiguousarray(data)))
    finally:
        db.close()


def _gather(which: np.ndarray, index: np.ndarray, before: np.ndarray, after: np.ndarray) -> np.ndarray:
    """Row ``index[i]`` of ``before`` where ``which[i]`` is 0, of ``after`` where it is 1. A keyframe without
    keypoints (a blank frame) is the source of none of them, so it is never indexed."""
    out = np.zeros((len(which), max(before.shape[1], after.shape[1])), np.result_type(before, after))
    for side, rows in ((0, before), (1, after)):
        chosen = which == side
        if chosen.any():
            out[chosen] = rows[index[chosen]]
    return out


def write_tracked_matches(database_path: Path, matches: list[tuple[str, str, np.ndarray]],
                          min_matches: int = 1) -> int:
    """Each pair's tracked matches ((m, 2) keypoint indices, a -> b) as its verified inlier matches
    (UNCALIBRATED: RANSAC of a fundamental matrix checked every frame step); pairs under ``min_matches`` are left
    out. Returns the pairs written."""
    db = pycolmap.Database.open(database_path)
    written = 0
    try:
        ids = {image.name: image.image_id for image in db.read_all_images()}
        for a, b, pairs in matches:
            if len(pairs) < min_matches:
                continue
            geometry = pycolmap.TwoViewGeometry()
            geometry.config = UNCALIBRATED
            geometry.inlier_matches = np.ascontiguousarray(pairs, np.uint32).reshape(-1, 2)
            db.write_matches(ids[a], ids[b], np.ascontiguousarray(pairs, np.uint32).reshape(-1, 2))
            db.write_two_view_geometry(ids[a], ids[b], geometry)
            written += 1
    finally:
        db.close()
    return written
