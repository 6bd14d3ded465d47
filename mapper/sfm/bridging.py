"""Step 3b, bridging: fragments joined by a robust Sim3 from 3-D point correspondences, every point
re-triangulated from the database's verified matches, then bundle-adjusted globally."""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from mapper.console import warn
from mapper.sfm.options import SfmOptions, pipeline_options
from mapper.sfm.matching import PairStat
from mapper.sfm.records import Fragment, SfmReport



def _point_ids(model: pycolmap.Reconstruction) -> dict[str, np.ndarray]:
    """Per registered frame of ``model``: the 3-D point id behind each keypoint (-1: none), from the tracks."""
    ids = {image.image_id: np.full(image.num_points2D(), -1, np.int64)
           for image in model.images.values() if image.has_pose}
    for point_id, point in model.points3D.items():
        for element in point.track.elements:
            if element.image_id in ids:
                ids[element.image_id][element.point2D_idx] = point_id
    return {model.images[image_id].name: point_ids for image_id, point_ids in ids.items()}


def _pairs_by_name(stats: dict[tuple[int, int], PairStat]) -> dict[str, list[int]]:
    """The verified pairs each frame takes part in, as positions in ``stats``' order."""
    index: dict[str, list[int]] = {}
    for position, pair in enumerate(stats.values()):
        index.setdefault(pair.name1, []).append(position)
        index.setdefault(pair.name2, []).append(position)
    return index


def _point_correspondences(source: dict[str, np.ndarray], target: dict[str, np.ndarray],
                           source_model: pycolmap.Reconstruction, target_model: pycolmap.Reconstruction,
                           pairs: list[PairStat], pairs_by_name: dict[str, list[int]]) -> tuple[np.ndarray, np.ndarray]:
    """3-D point pairs (source frame, target frame) seen through the same keypoint or a verified match.

    ``source`` / ``target``: :func:`_point_ids` of the two fragments; ``pairs``: the verified pairs, indexed by
    :func:`_pairs_by_name`. Only the pairs that touch a source frame are looked at, so the cost follows the two
    fragments, not the walk. Order (shared frames by name, then the pairs in their order, each pair's keypoints in order; first occurrence kept) is fixed, so the Sim3's
    RANSAC sees the same input in every run (a set's order changes with Python's string hashing)."""
    links = []
    for name in sorted(source.keys() & target.keys()):
        src_ids, tgt_ids = source[name], target[name]
        n = min(len(src_ids), len(tgt_ids))
        links.append(np.stack([src_ids[:n], tgt_ids[:n]], axis=1))
    for position in sorted({position for name in source for position in pairs_by_name.get(name, ())}):
        pair = pairs[position]
        for a, b, flip in ((pair.name1, pair.name2, False), (pair.name2, pair.name1, True)):
            if a in source and b in target and a != b:
                matches = pair.inliers[:, ::-1] if flip else pair.inliers
                links.append(np.stack([source[a][matches[:, 0]], target[b][matches[:, 1]]], axis=1))
    links = np.concatenate(links) if links else np.zeros((0, 2), np.int64)
    links = links[(links >= 0).all(axis=1)]
    if not len(links):
        return np.zeros((0, 3)), np.zeros((0, 3))
    _, first = np.unique(links, axis=0, return_index=True)
    links = links[np.sort(first)]
    src_points, tgt_points = source_model.points3D, target_model.points3D
    return (np.array([src_points[int(s)].xyz for s, _ in links]), np.array([tgt_points[int(t)].xyz for _, t in links]))


def _robust_sim3(src: np.ndarray, tgt: np.ndarray, target: pycolmap.Reconstruction, min_inliers: int,
                 seed: int) -> tuple[pycolmap.Sim3d | None, int]:
    """tgt_from_src Sim3 by LO-RANSAC; the inlier threshold follows the target's scene depth."""
    if len(src) < min_inliers:
        return None, 0
    centers = np.array([image.projection_center() for image in target.images.values() if image.has_pose])
    depth = np.median(np.linalg.norm(tgt[:, None, :] - centers[None, ::max(1, len(centers) // 20), :], axis=2))
    ransac = pycolmap.RANSACOptions()
    ransac.max_error = 0.05 * float(depth)
    ransac.random_seed = seed
    sim = pycolmap.estimate_sim3d_robust(src, tgt, ransac)
    if sim is None:
        return None, 0
    tgt_from_src = sim["tgt_from_src"] if isinstance(sim, dict) else sim
    moved = (tgt_from_src.matrix()[:, :3] @ src.T).T + tgt_from_src.matrix()[:, 3]
    inliers = int(np.sum(np.linalg.norm(moved - tgt, axis=1) < ransac.max_error))
    return tgt_from_src, inliers


@dataclass
class Placement:
    """What :func:`place_fragments` did: each placed model's Sim3 into the base's frame, the bridges that placed
    them (in the order they were accepted) and every bridge it tried."""

    world_from_fragment: dict[int, pycolmap.Sim3d]  # model index -> world_from_fragment (the base: identity)
    accepted: list[tuple[int, int, int, int]]  # (placed model, model it was bridged to, inliers, correspondences)
    attempts: dict[tuple[int, int], tuple[pycolmap.Sim3d | None, int, int]]  # (src, tgt) -> tgt_from_src, inliers, candidates


def place_fragments(models: list[pycolmap.Reconstruction], order: list[int], stats: dict, min_inliers: int, seed: int,
                    attempts: dict | None = None) -> Placement:
    """Place models greedily in the frame of ``models[order[0]]``: each round bridges the pending model (the rest
    of ``order``) with the most Sim3 inliers (at least ``min_inliers``) to one already placed (ties: the earlier
    in ``order``, then the earlier placed). A model no bridge reaches stays out.

    ``models`` are in their own gauges (a walk's fragments, a long walk's segments' fragments, or whole walks), image
    names unique across them; ``stats`` the verified pairs of one database holding them all. A bridge depends only
    on its two models (each in its own frame), so each pair's correspondence search and Sim3 run at most once,
    however many rounds follow; ``attempts`` (filled in place) carries them over to another call on other orders
    of the same models."""
    attempts = {} if attempts is None else attempts
    world_from_fragment: dict[int, pycolmap.Sim3d] = {order[0]: pycolmap.Sim3d()}
    pending = list(order[1:])
    point_ids: dict[int, dict[str, np.ndarray]] = {}
    pairs = list(stats.values())
    pairs_by_name = _pairs_by_name(stats)

    def bridge(i: int, j: int) -> tuple[pycolmap.Sim3d | None, int, int]:
        if (i, j) not in attempts:
            for k in (i, j):
                if k not in point_ids:
                    point_ids[k] = _point_ids(models[k])
            src, tgt = _point_correspondences(point_ids[i], point_ids[j], models[i], models[j], pairs, pairs_by_name)
            sim, inliers = _robust_sim3(src, tgt, models[j], min_inliers, seed)
            attempts[(i, j)] = (sim, inliers, len(src))
        return attempts[(i, j)]

    accepted = []
    while pending:
        best = None
        for i in pending:
            for j in world_from_fragment:
                sim, inliers, candidates = bridge(i, j)
                if sim is not None and inliers >= min_inliers and (best is None or inliers > best[2]):
                    best = (i, j, inliers, sim, candidates)
        if best is None:
            break
        i, j, inliers, sim, candidates = best
        world_from_fragment[i] = _compose(world_from_fragment[j], sim)
        pending.remove(i)
        accepted.append((i, j, inliers, candidates))
    return Placement(world_from_fragment, accepted, attempts)


def merge_fragments(fragments: list[Fragment], stats: dict, database_path: Path, options: SfmOptions,
                     report: SfmReport) -> pycolmap.Reconstruction:
    """Join every fragment that can be bridged into the frame of the largest (:func:`place_fragments`); return
    poses-only model.

    ``fragments`` are models in their own gauges: a walk's fragments, a long walk's segments' fragments, or
    whole walks (names unique across them; ``stats`` the verified pairs of one database holding them all)."""
    order = sorted(range(len(fragments)), key=lambda i: -len(fragments[i].names))
    base = fragments[order[0]]
    placement = place_fragments([f.reconstruction for f in fragments], order, stats, options.bridge_min_inliers,
                                options.seed)
    world_from_fragment = placement.world_from_fragment
    for i, j, inliers, candidates in placement.accepted:
        first, last = fragments[i].first_last
        report.bridges.append({"fragment": f"{first}..{last}", "joined_to": "{}..{}".format(*fragments[j].first_last),
                               "correspondences": candidates, "inliers": inliers})
    for i in order:
        if i in world_from_fragment:
            continue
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
                            work_dir: Path, options: SfmOptions, refine_intrinsics: bool,
                            max_ba_iterations: int | None = None) -> pycolmap.Reconstruction:
    """Re-triangulate every track from the verified matches, then a global BA with free poses.

    ``max_ba_iterations``: a cap on each of the two adjustments' Ceres iterations (None: Ceres' own, 100), so that
    the cost of a long walk's join is bounded by its size times the cap."""
    if work_dir.exists():
        shutil.rmtree(work_dir)
    work_dir.mkdir(parents=True)
    pipeline = pipeline_options(options, refine_intrinsics)
    reconstruction = pycolmap.triangulate_points(reconstruction, database_path, image_dir, work_dir,
                                                 clear_points=True, options=pipeline,
                                                 refine_intrinsics=refine_intrinsics)
    adjust_globally(reconstruction, options, refine_intrinsics, max_ba_iterations)
    return reconstruction


def adjust_globally(reconstruction: pycolmap.Reconstruction, options: SfmOptions, refine_intrinsics: bool,
                    max_ba_iterations: int | None = None, constant_frames: list[int] | None = None) -> None:
    """A global bundle adjustment with free poses, the reprojection filter, and a second adjustment (in place).

    ``max_ba_iterations``: a cap on each adjustment's Ceres iterations (None: Ceres' own, 100);
    ``constant_frames``: frame ids whose poses stay fixed, the gauge (None: pycolmap's own choice of gauge)."""
    ba = pycolmap.BundleAdjustmentOptions()
    ba.refine_focal_length = refine_intrinsics
    ba.refine_extra_params = refine_intrinsics
    ba.refine_principal_point = False
    ba.print_summary = False
    ba.ceres.solver_options.num_threads = options.mapping_threads
    if max_ba_iterations is not None:
        ba.ceres.solver_options.max_num_iterations = max_ba_iterations

    # Plain squared loss (the options' default): pycolmap 4.2's Cauchy loss with free poses diverged on
    # hololens-000 (errors 1e154); outliers are filtered by reprojection error between the two adjustments instead.
    def adjust() -> None:
        if constant_frames is None:
            pycolmap.bundle_adjustment(reconstruction, ba)
            return
        config = pycolmap.BundleAdjustmentConfig()
        for image_id in sorted(reconstruction.reg_image_ids()):
            config.add_image(image_id)
        for frame_id in constant_frames:
            config.set_constant_rig_from_world_pose(frame_id)
        pycolmap.create_default_bundle_adjuster(ba, config, reconstruction).solve()

    adjust()
    pycolmap.ObservationManager(reconstruction).filter_all_points3D(options.max_reprojection_error, 1.5)
    adjust()
