"""Step 3b, bridging: fragments joined by a robust Sim3 from 3-D point correspondences, every point
re-triangulated from the database's verified matches, then bundle-adjusted globally."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pycolmap

from mapper.console import warn
from mapper.sfm.options import SfmOptions, pipeline_options
from mapper.sfm.matching import PairStat
from mapper.sfm.records import Fragment, SfmReport



def _point_correspondences(source: Fragment, target: Fragment,
                           stats: dict[tuple[int, int], PairStat]) -> tuple[np.ndarray, np.ndarray]:
    """3-D point pairs (source frame, target frame) seen through the same keypoint or a verified match."""
    src_images = {image.name: image for image in source.reconstruction.images.values() if image.has_pose}
    tgt_images = {image.name: image for image in target.reconstruction.images.values() if image.has_pose}
    links: dict[tuple[int, int], int] = {}

    def link(src_image, src_idx, tgt_image, tgt_idx):
        p_src = src_image.points2D[int(src_idx)]
        p_tgt = tgt_image.points2D[int(tgt_idx)]
        if p_src.has_point3D() and p_tgt.has_point3D():
            key = (p_src.point3D_id, p_tgt.point3D_id)
            links[key] = links.get(key, 0) + 1

    for name in src_images.keys() & tgt_images.keys():
        for idx in range(src_images[name].num_points2D()):
            link(src_images[name], idx, tgt_images[name], idx)
    for pair in stats.values():
        for a, b, flip in ((pair.name1, pair.name2, False), (pair.name2, pair.name1, True)):
            if a in src_images and b in tgt_images and a != b:
                matches = pair.inliers[:, ::-1] if flip else pair.inliers
                for ia, ib in matches:
                    link(src_images[a], ia, tgt_images[b], ib)
    if not links:
        return np.zeros((0, 3)), np.zeros((0, 3))
    src_points = source.reconstruction.points3D
    tgt_points = target.reconstruction.points3D
    keys = list(links)
    return (np.array([src_points[s].xyz for s, _ in keys]), np.array([tgt_points[t].xyz for _, t in keys]))


def _robust_sim3(src: np.ndarray, tgt: np.ndarray, target: Fragment, options: SfmOptions) -> tuple[pycolmap.Sim3d | None, int]:
    """tgt_from_src Sim3 by LO-RANSAC; the inlier threshold follows the target's scene depth."""
    if len(src) < options.bridge_min_inliers:
        return None, 0
    centers = np.array([image.projection_center() for image in target.reconstruction.images.values()
                        if image.has_pose])
    depth = np.median(np.linalg.norm(tgt[:, None, :] - centers[None, ::max(1, len(centers) // 20), :], axis=2))
    ransac = pycolmap.RANSACOptions()
    ransac.max_error = 0.05 * float(depth)
    ransac.random_seed = options.seed
    sim = pycolmap.estimate_sim3d_robust(src, tgt, ransac)
    if sim is None:
        return None, 0
    tgt_from_src = sim["tgt_from_src"] if isinstance(sim, dict) else sim
    moved = (tgt_from_src.matrix()[:, :3] @ src.T).T + tgt_from_src.matrix()[:, 3]
    inliers = int(np.sum(np.linalg.norm(moved - tgt, axis=1) < ransac.max_error))
    return tgt_from_src, inliers


def merge_fragments(fragments: list[Fragment], stats: dict, database_path: Path, options: SfmOptions,
                     report: SfmReport) -> pycolmap.Reconstruction:
    """Join every fragment that can be bridged into the frame of the largest; return poses-only model."""
    order = sorted(range(len(fragments)), key=lambda i: -len(fragments[i].names))
    base = fragments[order[0]]
    world_from_fragment: dict[int, pycolmap.Sim3d] = {order[0]: pycolmap.Sim3d()}
    pending = order[1:]
    while pending:
        best = None
        for i in pending:
            for j in world_from_fragment:
                src, tgt = _point_correspondences(fragments[i], fragments[j], stats)
                sim, inliers = _robust_sim3(src, tgt, fragments[j], options)
                if sim is not None and inliers >= options.bridge_min_inliers and (best is None or inliers > best[2]):
                    best = (i, j, inliers, sim, len(src))
        if best is None:
            break
        i, j, inliers, sim, candidates = best
        world_from_fragment[i] = _compose(world_from_fragment[j], sim)
        pending.remove(i)
        first, last = fragments[i].first_last
        report.bridges.append({"fragment": f"{first}..{last}", "joined_to": "{}..{}".format(*fragments[j].first_last),
                               "correspondences": candidates, "inliers": inliers})
    for i in pending:
        first, last = fragments[i].first_last
        warn(f"fragment {first}..{last} ({len(fragments[i].names)} frames) shares too few points with the "
             "rest of the map to be bridged; its frames are reported as unregistered")
        report.bridges.append({"fragment": f"{first}..{last}", "joined_to": None, "inliers": 0})
    # Poses of every bridged fragment in the base frame; where fragments overlap the larger one wins.
    world_from_cam: dict[str, np.ndarray] = {}
    for i in sorted(world_from_fragment, key=lambda k: len(fragments[k].names)):
        transform = world_from_fragment[i]
        for image in fragments[i].reconstruction.images.values():
            if image.has_pose:
                world_from_cam[image.name] = _world_from_cam_in(transform, image.cam_from_world())
    camera = next(iter(base.reconstruction.cameras.values()))
    return _poses_only_model(database_path, camera, world_from_cam)


def _compose(a: pycolmap.Sim3d, b: pycolmap.Sim3d) -> pycolmap.Sim3d:
    """a * b as 4x4 similarity matrices."""
    ma = np.vstack([a.matrix(), [0, 0, 0, 1]])
    mb = np.vstack([b.matrix(), [0, 0, 0, 1]])
    return pycolmap.Sim3d((ma @ mb)[:3])


def _world_from_cam_in(world_from_fragment: pycolmap.Sim3d, cam_from_fragment: pycolmap.Rigid3d) -> np.ndarray:
    """The camera's 4x4 world_from_cam after moving its fragment by a Sim3 (rigid: scale goes to the point)."""
    fragment_from_cam = np.vstack([cam_from_fragment.inverse().matrix(), [0, 0, 0, 1]])
    world_from_fragment_m = np.vstack([world_from_fragment.matrix(), [0, 0, 0, 1]])
    moved = world_from_fragment_m @ fragment_from_cam
    scale = world_from_fragment.scale
    moved[:3, :3] /= scale
    return moved


def _poses_only_model(database_path: Path, camera: pycolmap.Camera,
                      world_from_cam: dict[str, np.ndarray]) -> pycolmap.Reconstruction:
    reconstruction = pycolmap.Reconstruction()
    reconstruction.add_camera_with_trivial_rig(camera)
    db = pycolmap.Database.open(database_path)
    try:
        for db_image in sorted(db.read_all_images(), key=lambda im: im.image_id):
            if db_image.name not in world_from_cam:
                continue
            keypoints = np.asarray(db.read_keypoints(db_image.image_id))[:, :2].astype(np.float64)
            image = pycolmap.Image(name=db_image.name, keypoints=keypoints, camera_id=camera.camera_id,
                                   image_id=db_image.image_id)
            cam_from_world = np.linalg.inv(world_from_cam[db_image.name])[:3]
            reconstruction.add_image_with_trivial_frame(image, pycolmap.Rigid3d(cam_from_world))
    finally:
        db.close()
    return reconstruction


def triangulate_and_adjust(reconstruction: pycolmap.Reconstruction, database_path: Path, image_dir: Path,
                            work_dir: Path, options: SfmOptions, refine_intrinsics: bool) -> pycolmap.Reconstruction:
    """Re-triangulate every track from the verified matches, then a global BA with free poses."""
    if work_dir.exists():
        shutil.rmtree(work_dir)
    work_dir.mkdir(parents=True)
    pipeline = pipeline_options(options, refine_intrinsics)
    reconstruction = pycolmap.triangulate_points(reconstruction, database_path, image_dir, work_dir,
                                                 clear_points=True, options=pipeline,
                                                 refine_intrinsics=refine_intrinsics)
    ba = pycolmap.BundleAdjustmentOptions()
    ba.refine_focal_length = refine_intrinsics
    ba.refine_extra_params = refine_intrinsics
    ba.refine_principal_point = False
    ba.print_summary = False
    ba.ceres.solver_options.num_threads = options.mapping_threads
    # Plain squared loss: pycolmap 4.2's Cauchy loss with free poses diverged on hololens-000 (errors 1e154);
    # outliers are filtered by reprojection error between the two adjustments instead.
    pycolmap.bundle_adjustment(reconstruction, ba)
    pycolmap.ObservationManager(reconstruction).filter_all_points3D(options.max_reprojection_error, 1.5)
    pycolmap.bundle_adjustment(reconstruction, ba)
    return reconstruction
