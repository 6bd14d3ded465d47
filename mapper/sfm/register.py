"""Step 3c, registration: the frames that are not SfM keyframes, registered into the keyframes' model.

SfM maps the keyframes only (:mod:`mapper.keyframes`); every other frame is then put into the SAME
``pycolmap.Reconstruction``, so that the point map, ``keyframes.txt`` and the landmark labelling see every
registered frame with its 2-D/3-D observations:

1. its SIFT is in the same database (``lmap build``'s features step extracts every frame; a frame missing there is
   extracted into it with ``extract_features(append=True)``: the model's one camera);
2. it is matched and verified with its ``neighbours`` nearest registered keyframes before and after it in
   recording order (a bounded number of pairs per frame: the cost is linear in the walk);
3. each of its keypoints matched to a keyframe keypoint that holds a 3-D point gives a 2-D/3-D correspondence;
   LO-RANSAC PnP + non-linear refinement (``pycolmap.estimate_and_refine_absolute_pose``) gives its pose;
4. it is added to the model with that pose and its inlier observations (the model's points, its structure and
   the keyframes' poses are not changed).

Why this and not pycolmap's incremental mapping continued from the keyframe model with the keyframes fixed
(``IncrementalPipelineOptions.fix_existing_frames``): that registers the same frames but also triangulates,
runs local and global bundle adjustments and retriangulation for every frame it adds, which is the per-frame
cost keyframing removes. Measured on hololens-000 (122 keyframes, the same database, docs/sfm.md "Keyframes"): the
continued mapping took 53.3 s CPU, the PnP 1.3 s, both registered all 296 frames at the same ATE (0.0455 / 0.0454 m);
the continued mapping also triangulated new points from the other frames (29,984 against 9,749). A frame that cannot be registered stays out of the
model and is reported with its figures and a reason (:class:`UnregisteredFrame`), never dropped silently.
"""

from __future__ import annotations

import bisect
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pycolmap

from mapper.camera import CameraModel
from mapper.console import Stage, native_log_to
from mapper.traversal import Traversal
from mapper.sfm.features import extract_features, read_keypoints
from mapper.sfm.matching import match_pairs, read_pair_stats
from mapper.sfm.options import SfmOptions
from mapper.sfm.records import SfmReport, UnregisteredFrame


@dataclass(kw_only=True)
class RegistrationOptions:
    """How frames that are not keyframes are registered into the keyframes' model."""

    # Registered keyframes on each side (recording order) a frame is matched with: 2 + 2 pairs per frame. One per
    # side registered every hololens-000 frame too, but a second keeps a frame next to a blurred keyframe.
    neighbours: int = 2
    max_error_px: float = 4.0  # PnP inlier threshold, pixels (COLMAP's mapper: 12); the keyframes' points are BA-refined
    min_inliers: int = 25  # PnP inliers a frame needs (as SfmOptions.abs_pose_min_inliers)
    min_inlier_ratio: float = 0.2  # and this share of its 2-D/3-D correspondences (COLMAP's mapper: 0.25)


@dataclass
class RegistrationReport:
    """What registration did: for the manifest, the console and the report."""

    frames: int = 0  # frames offered (the walk's frames that are not keyframes)
    registered: int = 0
    unregistered: list[UnregisteredFrame] = field(default_factory=list)
    pairs_matched: int = 0
    verified_pairs: int = 0
    median_correspondences: float = 0.0  # 2-D/3-D correspondences per registered frame
    median_inliers: float = 0.0  # PnP inliers per registered frame
    seconds: dict = field(default_factory=dict)  # "features", "matching", "pose"

    def to_dict(self) -> dict:
        data = asdict(self)
        data["unregistered"] = [asdict(u) for u in self.unregistered]
        data["seconds"] = {k: round(v, 3) for k, v in self.seconds.items()}
        return data


def neighbour_keyframes(names: list[str], keyframes: list[str], count: int) -> dict[str, list[str]]:
    """Each frame of ``names`` that is not in ``keyframes``: up to ``count`` keyframes before it and ``count`` after
    it in recording order (``names``' order), nearest first."""
    position = {name: i for i, name in enumerate(names)}
    keyframe_positions = sorted(position[k] for k in keyframes)
    chosen = set(keyframes)
    neighbours = {}
    for i, name in enumerate(names):
        if name in chosen:
            continue
        at = bisect.bisect_left(keyframe_positions, i)
        before = keyframe_positions[max(0, at - count):at][::-1]
        after = keyframe_positions[at:at + count]
        neighbours[name] = [names[p] for p in before + after]
    return neighbours


def _point3D_ids(image: pycolmap.Image) -> np.ndarray:
    """Per keypoint of a registered image, the id of its 3-D point (-1: none)."""
    return np.array([p.point3D_id if p.has_point3D() else -1 for p in image.points2D], dtype=np.int64)


def _correspondences(frame: str, neighbours: list[str], pairs: list, point_ids: dict[str, np.ndarray],
                     ) -> tuple[np.ndarray, np.ndarray, int, int]:
    """(keypoint indices of ``frame``, their 3-D point ids): one point per keypoint and one keypoint per point (the
    first neighbour's match wins, nearest keyframe first); and the verified pairs and most inliers with them.
    ``pairs``: the verified pairs that hold ``frame``."""
    by_name = {}
    for pair in pairs:
        if pair.name1 == frame and pair.name2 in point_ids:
            by_name[pair.name2] = pair.inliers[:, ::-1]  # (keyframe keypoint, frame keypoint)
        elif pair.name2 == frame and pair.name1 in point_ids:
            by_name[pair.name1] = pair.inliers
    keypoints, points = [], []
    for keyframe in neighbours:
        if keyframe not in by_name:
            continue
        matches = by_name[keyframe]
        ids = point_ids[keyframe][matches[:, 0]]
        seen = ids >= 0
        keypoints.append(matches[seen, 1])
        points.append(ids[seen])
    best = max((len(m) for m in by_name.values()), default=0)
    if not keypoints:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), len(by_name), best
    keypoint_a, point_a = np.concatenate(keypoints), np.concatenate(points)
    _, first_keypoint = np.unique(keypoint_a, return_index=True)
    keep = np.sort(first_keypoint)
    keypoint_a, point_a = keypoint_a[keep], point_a[keep]
    _, first_point = np.unique(point_a, return_index=True)
    keep = np.sort(first_point)
    return keypoint_a[keep].astype(np.int64), point_a[keep], len(by_name), best


def register_frames(database_path: Path, reconstruction: pycolmap.Reconstruction, traversal: Traversal,
                    camera: CameraModel, keyframes: list[str], sfm_options: SfmOptions,
                    options: RegistrationOptions | None = None, work_dir: Path | None = None,
                    log_path: Path | None = None, progress: bool = True,
                    report: SfmReport | None = None) -> RegistrationReport:
    """Register every frame of ``traversal`` that is not in ``keyframes`` into ``reconstruction`` (the keyframes'
    model, changed in place), as the module says. ``report``: the keyframes' SfM report, updated to cover the walk
    (registered frames, unregistered ones with their reasons, point and track figures)."""
    options = options or RegistrationOptions()
    names = traversal.names()
    keyframe_set = set(keyframes)
    rest = [n for n in names if n not in keyframe_set]
    result = RegistrationReport(frames=len(rest))
    if not rest:
        _update_report(report, reconstruction, names, result)
        return result
    work_dir = work_dir or database_path.parent / "work"
    work_dir.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    db = pycolmap.Database.open(database_path)
    try:
        in_database = {image.name for image in db.read_all_images()}
    finally:
        db.close()
    missing = [n for n in rest if n not in in_database]  # a build's features step already extracted every frame
    if missing:
        extract_features(database_path, traversal, camera, sfm_options, log_path, progress, names=missing,
                         append=True)
    result.seconds["features"] = time.perf_counter() - start

    start = time.perf_counter()
    images = {image.name: image for image in reconstruction.images.values() if image.has_pose}
    registered_keyframes = [k for k in keyframes if k in images]
    neighbours = neighbour_keyframes(names, registered_keyframes, options.neighbours) if registered_keyframes else {}
    position = {name: i for i, name in enumerate(names)}
    pairs = sorted({tuple(sorted((frame, k), key=position.__getitem__)) for frame, ks in neighbours.items()
                    for k in ks}, key=lambda p: (position[p[0]], position[p[1]]))
    pairs_file = work_dir / "registration_pairs.txt"
    match_pairs(database_path, names, pairs, sfm_options, pairs_file, "matching (registration)", log_path, progress)
    pairs_file.unlink(missing_ok=True)
    stats = read_pair_stats(database_path)
    pairs_of: dict[str, list] = {}  # frame -> its verified pairs, indexed once (not a scan of every pair per frame)
    for pair in stats.values():
        pairs_of.setdefault(pair.name1, []).append(pair)
        pairs_of.setdefault(pair.name2, []).append(pair)
    result.pairs_matched = len(pairs)
    result.verified_pairs = sum(1 for p in stats.values() if (p.name1 in keyframe_set) != (p.name2 in keyframe_set))
    result.seconds["matching"] = time.perf_counter() - start

    start = time.perf_counter()
    point_ids = {k: _point3D_ids(images[k]) for k in registered_keyframes}
    model_camera = next(iter(reconstruction.cameras.values()))
    estimation = pycolmap.AbsolutePoseEstimationOptions()
    estimation.ransac.max_error = options.max_error_px
    estimation.ransac.min_inlier_ratio = options.min_inlier_ratio
    estimation.ransac.random_seed = sfm_options.seed
    refinement = pycolmap.AbsolutePoseRefinementOptions()
    refinement.refine_focal_length = False
    refinement.refine_extra_params = False
    db = pycolmap.Database.open(database_path)
    try:
        db_images = {image.name: image for image in db.read_all_images()}
    finally:
        db.close()
    with native_log_to(log_path):
        keypoints = dict(zip(rest, read_keypoints(database_path, rest)))  # COLMAP pixels
    correspondences, inliers = [], []
    with Stage("registration (PnP)", len(rest), quiet=not progress) as stage:
        for frame in rest:
            frame_keypoints, frame_points, verified, best = _correspondences(frame, neighbours.get(frame, []),
                                                                             pairs_of.get(frame, []), point_ids)
            failure = None
            pose = None
            if not registered_keyframes:
                failure = "no registered keyframe to register against"
            elif len(keypoints[frame]) < 100:
                failure = "too few features (blur or a textureless view)"
            elif not verified:
                failure = "no verified pair with its neighbouring keyframes"
            elif len(frame_points) < options.min_inliers:
                failure = (f"{len(frame_points)} of its keypoints match a 3-D point of its neighbouring keyframes "
                           f"(needs {options.min_inliers})")
            else:
                xy = keypoints[frame][frame_keypoints].astype(np.float64)
                xyz = np.array([reconstruction.points3D[int(p)].xyz for p in frame_points])
                pose = pycolmap.estimate_and_refine_absolute_pose(xy, xyz, model_camera, estimation, refinement)
                count = 0 if pose is None else int(np.sum(pose["inlier_mask"]))
                if count < options.min_inliers:
                    failure = (f"pose estimation: {count} PnP inliers of {len(frame_points)} 2-D/3-D "
                               f"correspondences (needs {options.min_inliers})")
            if failure is not None:
                result.unregistered.append(UnregisteredFrame(frame, len(keypoints[frame]), verified, best, failure))
                stage.advance()
                continue
            mask = np.asarray(pose["inlier_mask"], dtype=bool)
            image = pycolmap.Image(name=frame, keypoints=keypoints[frame].astype(np.float64),
                                   camera_id=model_camera.camera_id, image_id=db_images[frame].image_id)
            reconstruction.add_image_with_trivial_frame(image, pose["cam_from_world"])
            image_id = db_images[frame].image_id
            for keypoint, point in zip(frame_keypoints[mask], frame_points[mask]):
                reconstruction.add_observation(int(point), pycolmap.TrackElement(image_id, int(keypoint)))
            correspondences.append(len(frame_points))
            inliers.append(int(mask.sum()))
            stage.advance()
    reconstruction.update_point_3d_errors()
    result.registered = len(inliers)
    result.median_correspondences = float(np.median(correspondences)) if correspondences else 0.0
    result.median_inliers = float(np.median(inliers)) if inliers else 0.0
    result.seconds["pose"] = time.perf_counter() - start
    _update_report(report, reconstruction, names, result)
    return result


def _update_report(report: SfmReport | None, reconstruction: pycolmap.Reconstruction, names: list[str],
                   result: RegistrationReport) -> None:
    """The keyframes' SfM report, now over the whole walk."""
    if report is None:
        return
    report.num_frames = len(names)
    report.registered = sum(1 for image in reconstruction.images.values() if image.has_pose)
    order = {n: i for i, n in enumerate(names)}
    report.unregistered = sorted(report.unregistered + result.unregistered, key=lambda u: order.get(u.name, -1))
    report.num_points = reconstruction.num_points3D()
    report.mean_reprojection_error_px = float(reconstruction.compute_mean_reprojection_error())
    report.mean_track_length = float(reconstruction.compute_mean_track_length()) if report.num_points else 0.0
    report.counts["registration"] = {k: v for k, v in result.to_dict().items() if k not in ("unregistered",)}
