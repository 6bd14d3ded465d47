"""A model's outputs: poses, the point map handed to the landmark step, Sim3, PLY, reading and writing."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap

from landmarks.types import Keyframe, MapCamera, PointMap



def world_from_cam_poses(reconstruction: pycolmap.Reconstruction) -> dict[str, np.ndarray]:
    """4x4 world_from_cam of every registered image, by name."""
    poses = {}
    for image in reconstruction.images.values():
        if image.has_pose:
            poses[image.name] = np.vstack([image.cam_from_world().inverse().matrix(), [0, 0, 0, 1]])
    return poses


def registered_keyframes(reconstruction: pycolmap.Reconstruction, names: list[str],
                          timestamps: dict[str, float | None] | None = None
                          ) -> tuple[list, list[Keyframe], MapCamera]:
    """The registered images in recording order (``names``), as Keyframes, and the model's camera."""
    order = {name: i for i, name in enumerate(names)}
    images = sorted((im for im in reconstruction.images.values() if im.has_pose), key=lambda im: order[im.name])
    camera = next(iter(reconstruction.cameras.values()))
    map_camera = MapCamera(camera_id=int(camera.camera_id), model=camera.model.name, width=int(camera.width),
                           height=int(camera.height), params=np.asarray(camera.params, dtype=np.float64))
    keyframes = [Keyframe(keyframe_id=k, name=im.name, index=order[im.name], camera_id=int(im.camera_id),
                          world_from_cam=np.vstack([im.cam_from_world().inverse().matrix(), [0, 0, 0, 1]]),
                          timestamp=(timestamps or {}).get(im.name)) for k, im in enumerate(images)]
    return images, keyframes, map_camera


def point_map(reconstruction: pycolmap.Reconstruction, database_path: Path, names: list[str],
              timestamps: dict[str, float | None] | None = None, extra_descriptors_per_point: int = 0,
              extra_min_distance: float = 0.0) -> PointMap:
    """The model as plain arrays for the landmark steps: points, tracks, descriptors.

    ``names`` gives the recording order; keyframes are the registered frames in that order. Each point's
    descriptor is the medoid of its track's SIFT descriptors (the observation closest to all others); up to
    ``extra_descriptors_per_point`` more are the track's appearances the stored ones do not cover
    (:func:`distinct_descriptors`, farther than ``extra_min_distance``): what localization later matches query
    features against.
    """
    images, keyframes, map_camera = registered_keyframes(reconstruction, names, timestamps)
    point_ids = np.array(sorted(reconstruction.point3D_ids()), dtype=np.int64)
    index_of = {int(pid): i for i, pid in enumerate(point_ids)}
    obs_frame, obs_point, obs_xy, obs_keypoint = [], [], [], []
    for k, image in enumerate(images):
        for idx, point2D in enumerate(image.points2D):
            if point2D.has_point3D():
                obs_frame.append(k)
                obs_point.append(index_of[int(point2D.point3D_id)])
                obs_xy.append(np.asarray(point2D.xy) - 0.5)  # COLMAP -> OpenCV pixel origin
                obs_keypoint.append(idx)
    obs_frame_a = np.asarray(obs_frame, dtype=np.int32)
    obs_point_a = np.asarray(obs_point, dtype=np.int32)
    descriptors = np.zeros((len(point_ids), 128), dtype=np.uint8)
    db = pycolmap.Database.open(database_path)
    try:
        per_frame = [np.asarray(db.read_descriptors(im.image_id).data) for im in images]
    finally:
        db.close()
    track_descriptors: list[list[np.ndarray]] = [[] for _ in point_ids]
    for k, p, kp in zip(obs_frame, obs_point, obs_keypoint):
        track_descriptors[p].append(per_frame[k][kp])
    extra, extra_point = [], []
    for p, track in enumerate(track_descriptors):
        stack = np.asarray(track, dtype=np.float32)
        medoid = 0
        if len(stack) > 2:
            medoid = int(np.argmin(np.linalg.norm(stack[:, None, :] - stack[None, :, :], axis=2).sum(1)))
        descriptors[p] = stack[medoid]
        for i in distinct_descriptors(stack, medoid, extra_descriptors_per_point, extra_min_distance):
            extra.append(stack[i])
            extra_point.append(p)
    points = [reconstruction.points3D[int(pid)] for pid in point_ids]
    return PointMap(point_ids=point_ids,
                    xyz=np.array([pt.xyz for pt in points], dtype=np.float64).reshape(-1, 3),
                    rgb=np.array([pt.color for pt in points], dtype=np.uint8).reshape(-1, 3),
                    reprojection_error=np.array([pt.error for pt in points], dtype=np.float64),
                    descriptors=descriptors,
                    extra_descriptors=np.asarray(extra, dtype=np.uint8).reshape(-1, 128),
                    extra_descriptor_point=np.asarray(extra_point, dtype=np.int32),
                    obs_frame=obs_frame_a, obs_point=obs_point_a,
                    obs_xy=np.asarray(obs_xy, dtype=np.float32).reshape(-1, 2), keyframes=keyframes,
                    camera=map_camera)


def distinct_descriptors(stack: np.ndarray, first: int, count: int, min_distance: float) -> list[int]:
    """Up to ``count`` rows of ``stack`` besides ``first``: each the farthest from those already chosen, while
    that distance exceeds ``min_distance`` (L2, in the descriptors' own units).

    Farthest-first in descriptor space keeps the appearances a point's medoid does not cover (a floor patch seen
    walking out and walking back) and skips the near-copies that neighbouring frames give.
    """
    chosen: list[int] = []
    if count <= 0 or len(stack) < 2:
        return chosen
    stack = np.asarray(stack, dtype=np.float32)
    nearest = np.linalg.norm(stack - stack[first], axis=1)
    nearest[first] = -1.0
    while len(chosen) < count:
        i = int(np.argmax(nearest))
        if nearest[i] <= min_distance or nearest[i] <= 0:
            break
        chosen.append(i)
        nearest = np.minimum(nearest, np.linalg.norm(stack - stack[i], axis=1))
        nearest[chosen + [first]] = -1.0
    return chosen


def apply_sim3(reconstruction: pycolmap.Reconstruction, new_from_old: np.ndarray) -> None:
    """Move the whole model (poses and points) by a 3x4 similarity ``s*R | t``."""
    reconstruction.transform(pycolmap.Sim3d(np.asarray(new_from_old, dtype=float)[:3]))


def export_ply(reconstruction: pycolmap.Reconstruction, path: Path) -> None:
    """The model's points as a binary PLY with colours (opens in MeshLab, CloudCompare, Open3D)."""
    reconstruction.export_PLY(str(path))


def write_model(reconstruction: pycolmap.Reconstruction, sparse_dir: Path) -> None:
    sparse_dir.mkdir(parents=True, exist_ok=True)
    reconstruction.write_binary(str(sparse_dir))


def read_model(sparse_dir: Path) -> pycolmap.Reconstruction:
    return pycolmap.Reconstruction(str(sparse_dir))


def versions() -> dict:
    return {"pycolmap": pycolmap.__version__, "colmap": getattr(pycolmap, "COLMAP_version", "unknown")}
