"""Absolute pose against a built model (localization): projection, PnP with pycolmap, the full point index."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from landmarks.types import Keyframe, MapCamera
from mapper.inputs import natural_key
from mapper.sfm.model import registered_keyframes, read_model



def project_to_image(points_cam: np.ndarray, camera: MapCamera) -> np.ndarray:
    """(n, 2) OpenCV pixels of camera-frame points (in front of the camera), with the camera's distortion."""
    colmap_camera = pycolmap.Camera(model=camera.model, width=camera.width, height=camera.height,
                                    params=list(camera.params))
    if not len(points_cam):
        return np.zeros((0, 2))
    return np.asarray(colmap_camera.img_from_cam(np.asarray(points_cam, dtype=np.float64))) - 0.5


@dataclass
class AbsolutePose:
    cam_from_world: np.ndarray  # (3, 4)
    inliers: np.ndarray  # (n,) bool over the given correspondences

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum())

    def world_from_cam(self) -> np.ndarray:
        pose = np.vstack([self.cam_from_world, [0, 0, 0, 1]])
        return np.linalg.inv(pose)


def estimate_absolute_pose(points2D: np.ndarray, points3D: np.ndarray, camera: MapCamera | pycolmap.Camera,
                           max_error_px: float = 8.0, seed: int = 0,
                           min_inlier_ratio: float | None = None) -> AbsolutePose | None:
    """LO-RANSAC PnP + non-linear refinement of the pose alone (pycolmap; intrinsics fixed); 2-D points in OpenCV
    pixels. ``camera``: the map's (a ``MapCamera``) or a model's own ``pycolmap.Camera``; ``min_inlier_ratio``: the
    share of correspondences RANSAC expects to be inliers (None: pycolmap's 0.1). None: no pose. The one PnP of the
    package: localization and the registration of the frames between keyframes both call it."""
    if len(points2D) < 4:
        return None
    if isinstance(camera, pycolmap.Camera):
        colmap_camera = camera
    else:
        colmap_camera = pycolmap.Camera(model=camera.model, width=camera.width, height=camera.height,
                                        params=list(camera.params))
    estimation = pycolmap.AbsolutePoseEstimationOptions()
    estimation.ransac.max_error = max_error_px
    estimation.ransac.random_seed = seed
    if min_inlier_ratio is not None:
        estimation.ransac.min_inlier_ratio = min_inlier_ratio
    refinement = pycolmap.AbsolutePoseRefinementOptions()
    refinement.refine_focal_length = False
    refinement.refine_extra_params = False
    result = pycolmap.estimate_and_refine_absolute_pose(np.asarray(points2D, dtype=np.float64) + 0.5,
                                                        np.asarray(points3D, dtype=np.float64), colmap_camera,
                                                        estimation, refinement)
    if result is None:
        return None
    return AbsolutePose(cam_from_world=np.asarray(result["cam_from_world"].matrix()),
                        inliers=np.asarray(result["inlier_mask"], dtype=bool))


@dataclass
class FullPointIndex:
    """Every point of a model with EVERY descriptor of its track: the plain point-map baseline."""

    xyz: np.ndarray  # (N, 3) per point
    descriptors: np.ndarray  # (M, 128) uint8
    descriptor_point: np.ndarray  # (M,) index into xyz
    keyframes: list[Keyframe]  # registered frames, in name order
    camera: MapCamera


def full_point_index(sparse_dir: Path, database_path: Path) -> FullPointIndex:
    """The baseline's index, read from a build's ``sparse/`` and ``database.db`` (the model is read once)."""
    reconstruction = read_model(sparse_dir)
    point_ids = sorted(reconstruction.point3D_ids())
    index_of = {pid: i for i, pid in enumerate(point_ids)}
    xyz = np.array([reconstruction.points3D[pid].xyz for pid in point_ids]).reshape(-1, 3)
    descriptors, owners = [], []
    db = pycolmap.Database.open(database_path)
    try:
        for image in reconstruction.images.values():
            if not image.has_pose:
                continue
            image_descriptors = np.asarray(db.read_descriptors(image.image_id).data, dtype=np.uint8)
            for idx, point2D in enumerate(image.points2D):
                if point2D.has_point3D():
                    descriptors.append(image_descriptors[idx])
                    owners.append(index_of[point2D.point3D_id])
    finally:
        db.close()
    names = sorted((image.name for image in reconstruction.images.values()), key=natural_key)
    _, keyframes, camera = registered_keyframes(reconstruction, names)
    return FullPointIndex(xyz=xyz, descriptors=np.asarray(descriptors, dtype=np.uint8).reshape(-1, 128),
                          descriptor_point=np.asarray(owners, dtype=np.int64), keyframes=keyframes, camera=camera)
