"""Step 3c, registration: the frames the keyframes' model lacks, registered into it, and their matches triangulated.

SfM maps the keyframes only (:mod:`mapper.keyframes`); every other frame, and every keyframe incremental SfM could not
map (retried here), is then put into the SAME ``pycolmap.Reconstruction``, so that the point map, ``keyframes.txt``
and the landmark labelling see every registered frame with its 2-D/3-D observations:

1. its SIFT is in the same database (``lmap build``'s features step extracts every frame; a frame missing there is
   extracted into it with ``extract_features(append=True)``: the model's one camera);
2. it is matched and verified with its ``neighbours`` nearest registered keyframes before and after it in
   recording order, and with the next ``frame_pairs`` frames to register (a bounded number of pairs per frame: the
   cost is linear in the walk);
3. the database is read once (``pycolmap.DatabaseCache``: keypoints and verified matches); each of its keypoints
   matched to a keyframe keypoint that holds a 3-D point gives a 2-D/3-D correspondence; the package's one PnP
   (:func:`mapper.sfm.pose.estimate_absolute_pose`) gives its pose;
4. it is added to the model with that pose and its inlier observations;
5. the registered frames' matches are triangulated with every pose fixed (:mod:`mapper.sfm.triangulate`): new
   points, longer tracks. The keyframes' poses never change.

Why this and not pycolmap's incremental mapping continued from the keyframe model with the keyframes fixed
(``IncrementalPipelineOptions.fix_existing_frames``): that registers the same frames but also runs local and global
bundle adjustments and retriangulation for every frame it adds, which is the per-frame cost keyframing removes.
Measured on hololens-000 (122 keyframes, the same database, docs/sfm.md "Keyframes"): the continued mapping took
53.3 s CPU, the PnP 1.3 s, both registered all 296 frames at the same ATE (0.0455 / 0.0454 m); the continued mapping
also triangulated new points (29,984 against 9,749), which step 5 now does for 1-3 s CPU. A frame that cannot be
registered stays out of the model and is reported with its figures and a reason (:class:`UnregisteredFrame`), never
dropped silently.
"""

from __future__ import annotations

import bisect
import contextlib
import time
from collections.abc import Callable, Collection, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pycolmap

from mapper.camera import CameraModel
from mapper.console import Stage, native_log_to
from mapper.traversal import Traversal
from mapper.sfm.features import extract_features
from mapper.sfm.matching import match_pairs
from mapper.sfm.options import SfmOptions
from mapper.sfm.pose import estimate_absolute_pose
from mapper.sfm.records import SfmReport, UnregisteredFrame
from mapper.sfm.triangulate import triangulate_registered


@dataclass(kw_only=True)
class RegistrationOptions:
    """How frames that are not keyframes are registered into the keyframes' model."""

    # Registered keyframes on each side (recording order) a frame is matched with: 2 + 2 pairs per frame. One per
    # side registered every hololens-000 frame too, but a second keeps a frame next to a blurred keyframe.
    neighbours: int = 2
    max_error_px: float = 4.0  # PnP inlier threshold, pixels (COLMAP's mapper: 12); the keyframes' points are BA-refined
    min_inliers: int = 25  # PnP inliers a frame needs (as SfmOptions.abs_pose_min_inliers)
    min_inlier_ratio: float = 0.2  # and this share of its 2-D/3-D correspondences (COLMAP's mapper: 0.25)
    # New points from the registered frames' matches (poses fixed): without them a keyframe walk kept a third of an
    # every-frame build's points and lost landmarks (hololens-000: 12,290 against 39,340 points, 17 against 24).
    triangulate: bool = True
    min_angle_deg: float = 1.5  # triangulation angle a new or extended point needs (COLMAP's mapper filter: 1.5)
    # Match chains followed to find a keypoint's other views (COLMAP's mapper: 1); 2 goes through the keyframes' own
    # matches: hololens-000 31,905 -> 34,582 points, 21 -> 22 landmarks, for 0.3 s CPU and no more matching.
    transitivity: int = 2
    # Pairs of each frame with the next this many other frames to register (0: keyframes only): 3-view tracks between
    # keyframes; hololens-000: 161 more pairs (+25 % of the registration's matching), 22 -> 25 landmarks.
    frame_pairs: int = 1
    # Ceres iterations of the changed points' own adjustment, poses fixed (0: none). Off: on hololens-000, 10 lowered
    # the mean reprojection error 0.60 -> 0.57 px for 1 s CPU but gave 23 landmarks instead of 25.
    ba_iterations: int = 0


@dataclass
class RegistrationReport:
    """What registration did: for the manifest, the console and the report."""

    frames: int = 0  # frames offered: the walk's frames the keyframes' model lacks (with retried keyframes)
    registered: int = 0
    retried_keyframes: int = 0  # keyframes incremental SfM did not map, offered here again
    recovered_keyframes: list[str] = field(default_factory=list)  # those of them registered now
    unregistered: list[UnregisteredFrame] = field(default_factory=list)
    pairs_matched: int = 0
    verified_pairs: int = 0
    median_correspondences: float = 0.0  # 2-D/3-D correspondences per registered frame
    median_inliers: float = 0.0  # PnP inliers per registered frame
    triangulation: dict = field(default_factory=dict)  # triangulate.TriangulationReport of the registered frames
    seconds: dict = field(default_factory=dict)  # wall: "features", "matching", "database", "pose", "triangulation"
    cpu_seconds: dict = field(default_factory=dict)  # the same parts' CPU seconds (on a shared machine, the cost)

    def to_dict(self) -> dict:
        data = asdict(self)
        data["unregistered"] = [asdict(u) for u in self.unregistered]
        data["seconds"] = {k: round(v, 3) for k, v in self.seconds.items()}
        data["cpu_seconds"] = {k: round(v, 3) for k, v in self.cpu_seconds.items()}
        return data


def _clock() -> tuple[float, float]:
    return time.perf_counter(), time.process_time()


def _lap(result: RegistrationReport, part: str, start: tuple[float, float]) -> None:
    """The wall and CPU seconds (every thread of the process: the matching's and Ceres') since ``start``."""
    wall, cpu = _clock()
    result.seconds[part] = wall - start[0]
    result.cpu_seconds[part] = cpu - start[1]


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


def _correspondences(neighbours: list[str], matches: dict[str, np.ndarray], point_ids: dict[int, np.ndarray],
                     keyframe_ids: dict[str, int]) -> tuple[np.ndarray, np.ndarray]:
    """(keypoint indices of a frame, their 3-D point ids): one point per keypoint and one keypoint per point (the
    first neighbour's match wins, nearest keyframe first). ``matches``: per neighbouring keyframe, its verified
    inlier matches with the frame as (keyframe keypoint, frame keypoint)."""
    keypoints, points = [], []
    for keyframe in neighbours:
        if keyframe not in matches:
            continue
        pairs = matches[keyframe].astype(np.int64)
        ids = point_ids[keyframe_ids[keyframe]][pairs[:, 0]]
        seen = ids >= 0
        keypoints.append(pairs[seen, 1])
        points.append(ids[seen])
    if not keypoints:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    keypoint_a, point_a = np.concatenate(keypoints), np.concatenate(points)
    _, first_keypoint = np.unique(keypoint_a, return_index=True)
    keep = np.sort(first_keypoint)
    keypoint_a, point_a = keypoint_a[keep], point_a[keep]
    _, first_point = np.unique(point_a, return_index=True)
    keep = np.sort(first_point)
    return keypoint_a[keep], point_a[keep]


def register_frames(database_path: Path, reconstruction: pycolmap.Reconstruction, traversal: Traversal,
                    camera: CameraModel, keyframes: list[str], sfm_options: SfmOptions,
                    options: RegistrationOptions | None = None, work_dir: Path | None = None,
                    log_path: Path | None = None, progress: bool = True,
                    report: SfmReport | None = None, matched_frames: Collection[str] = ()) -> RegistrationReport:
    """Register every frame of ``traversal`` that the keyframes' model ``reconstruction`` lacks (the frames between
    keyframes and the keyframes SfM could not map) into it (changed in place), then triangulate their matches, as
    the module says. ``report``: the keyframes' SfM report, updated to cover the walk (registered frames,
    unregistered ones with their reasons, point and track figures). ``matched_frames``: frames whose verified
    matches the database holds already (tracked from the keyframes, :mod:`mapper.sfm.tracked`): no pair of theirs
    is matched here."""
    options = options or RegistrationOptions()
    names = traversal.names()
    keyframe_set = set(keyframes)
    images = {image.name: image for image in reconstruction.images.values() if image.has_pose}
    targets = [n for n in names if n not in images]  # in recording order
    result = RegistrationReport(frames=len(targets), retried_keyframes=sum(1 for n in targets if n in keyframe_set))
    if not targets:
        _update_report(report, reconstruction, names, result)
        return result
    work_dir = work_dir or database_path.parent / "work"
    work_dir.mkdir(parents=True, exist_ok=True)
    start = _clock()
    db = pycolmap.Database.open(database_path)
    try:
        camera_of = {image.name: image.camera_id for image in db.read_all_images()}  # a site: one camera per walk
        in_database = set(camera_of)
    finally:
        db.close()
    missing = [n for n in names if n not in in_database]  # a build's features step already extracted every frame
    if missing:
        extract_features(database_path, traversal, camera, sfm_options, log_path, progress, names=missing,
                         append=True)
    _lap(result, "features", start)

    start = _clock()
    registered_keyframes = [k for k in keyframes if k in images]
    neighbours = neighbour_keyframes(names, registered_keyframes, options.neighbours) if registered_keyframes else {}
    position = {name: i for i, name in enumerate(names)}
    chosen = {tuple(sorted((frame, k), key=position.__getitem__)) for frame, ks in neighbours.items() for k in ks}
    chosen |= {(a, b) for i, a in enumerate(targets) for b in targets[i + 1:i + 1 + options.frame_pairs]}
    matched = set(matched_frames)
    chosen = {p for p in chosen if p[0] not in matched and p[1] not in matched}
    pairs = sorted(chosen, key=lambda p: (position[p[0]], position[p[1]]))
    pairs_file = work_dir / "registration_pairs.txt"
    match_pairs(database_path, names, pairs, sfm_options, pairs_file, "matching (registration)", log_path, progress)
    pairs_file.unlink(missing_ok=True)
    result.pairs_matched = len(pairs)
    _lap(result, "matching", start)

    start = _clock()
    # The PnP reads the database one frame at a time (its keypoints, its verified matches with its neighbouring
    # keyframes): no correspondence graph of the whole walk while the frames are registered (docs/sfm.md "Memory").
    image_ids, verified_counts = _database_ids(database_path)
    result.verified_pairs = sum(1 for a, b in pairs if verified_counts.get(
        pycolmap.image_pair_to_pair_id(image_ids[a], image_ids[b]), 0) >= max(sfm_options.min_pair_inliers, 1))
    del verified_counts
    _lap(result, "database", start)

    start = _clock()
    point_ids = _point_ids(reconstruction, {images[k].image_id for k in registered_keyframes})
    first_camera = next(iter(reconstruction.cameras.values()))
    correspondences, inliers, added = [], [], []
    keyframe_ids = {k: images[k].image_id for k in registered_keyframes}
    # closing(): the reader's open database is closed also when the PnP loop raises
    frames = contextlib.closing(frames_from_database(
        database_path, targets, image_ids, lambda frame: [(k, keyframe_ids[k]) for k in neighbours.get(frame, [])],
        sfm_options.min_pair_inliers))
    with frames as frames, Stage("registration (PnP)", len(targets), quiet=not progress) as stage:
        for frame, frame_all_keypoints, matches in frames:
            frame_id = image_ids[frame]
            frame_keypoints, frame_points = _correspondences(neighbours.get(frame, []), matches, point_ids,
                                                             keyframe_ids)
            verified, best = len(matches), max((len(m) for m in matches.values()), default=0)
            failure = None
            pose = None
            model_camera = reconstruction.cameras[camera_of[frame]] if camera_of.get(frame) in \
                reconstruction.cameras else first_camera  # its walk's camera (a frame extracted here: the first)
            if not registered_keyframes:
                failure = "no registered keyframe to register against"
            elif len(frame_all_keypoints) < 100:
                failure = "too few features (blur or a textureless view)"
            elif not verified:
                failure = "no verified pair with its neighbouring keyframes"
            elif len(frame_points) < options.min_inliers:
                failure = (f"{len(frame_points)} of its keypoints match a 3-D point of its neighbouring keyframes "
                           f"(needs {options.min_inliers})")
            else:
                xyz = np.array([reconstruction.points3D[int(p)].xyz for p in frame_points])
                # OpenCV pixels for the shared PnP (it adds COLMAP's half pixel back: exact in float64).
                pose = estimate_absolute_pose(frame_all_keypoints[frame_keypoints] - 0.5, xyz, model_camera,
                                              options.max_error_px, sfm_options.seed, options.min_inlier_ratio)
                count = 0 if pose is None else pose.num_inliers
                if count < options.min_inliers:
                    failure = (f"pose estimation: {count} PnP inliers of {len(frame_points)} 2-D/3-D "
                               f"correspondences (needs {options.min_inliers})")
            if failure is not None:
                result.unregistered.append(UnregisteredFrame(frame, len(frame_all_keypoints), verified, best, failure))
                stage.advance()
                continue
            _add_frame(reconstruction, frame, frame_id, frame_all_keypoints, model_camera,
                       pycolmap.Rigid3d(pose.cam_from_world))
            for keypoint, point in zip(frame_keypoints[pose.inliers], frame_points[pose.inliers]):
                reconstruction.add_observation(int(point), pycolmap.TrackElement(frame_id, int(keypoint)))
            correspondences.append(len(frame_points))
            inliers.append(pose.num_inliers)
            added.append(frame_id)
            if frame in keyframe_set:
                result.recovered_keyframes.append(frame)
            stage.advance()
    reconstruction.update_point_3d_errors()
    result.registered = len(inliers)
    result.median_correspondences = float(np.median(correspondences)) if correspondences else 0.0
    result.median_inliers = float(np.median(inliers)) if inliers else 0.0
    _lap(result, "pose", start)

    if options.triangulate and added:
        start = _clock()
        in_model = {image.name for image in reconstruction.images.values()}
        # pycolmap's ObservationManager looks up every image of the graph's pairs in the model and every model
        # image in the graph (IndexError for a frame that has verified matches but no pose, in a site model for
        # another walk's frame, or for a frame the model holds without a verified match in this database: a
        # site's frames registered in their walk's own database): the one correspondence graph of the registration
        # is over exactly the frames the model holds, also those without matches.
        cache, _, _ = _read_walk(database_path, sorted(in_model), [], sfm_options.min_pair_inliers, log_path,
                                 load_all_images=True)
        triangulation = triangulate_registered(reconstruction, cache, added, max_error_px=options.max_error_px,
                                               min_angle_deg=options.min_angle_deg,
                                               ba_iterations=options.ba_iterations,
                                               transitivity=options.transitivity, seed=sfm_options.seed,
                                               log_path=log_path)
        result.triangulation = asdict(triangulation)
        _lap(result, "triangulation", start)
    _update_report(report, reconstruction, names, result)
    return result


def _database_ids(database_path: Path) -> tuple[dict[str, int], dict[int, int]]:
    """The database's image ids by name and its verified pairs' inlier counts by pair id."""
    db = pycolmap.Database.open(database_path)
    try:
        image_ids = {image.name: image.image_id for image in db.read_all_images()}
        pair_ids, counts = db.read_two_view_geometry_num_inliers()
    finally:
        db.close()
    return image_ids, dict(zip(pair_ids, counts))


def frames_from_database(database_path: Path, frames: list[str], image_ids: dict[str, int],
                         partners: Callable[[str], list[tuple[str, int]]], min_num_matches: int
                         ) -> Iterator[tuple[str, np.ndarray, dict[str, np.ndarray]]]:
    """Per frame of ``frames``, in that order: (its name, its keypoints (n x 2, COLMAP pixels), its verified inlier
    matches with each of ``partners(frame)`` ((name, image id) pairs) as (partner keypoint, frame keypoint) rows).
    The matches are those the correspondence graph of ``pycolmap.DatabaseCache`` would give
    (``extract_matches_between_images(partner, frame)``): pairs with fewer than ``min_num_matches`` inliers left
    out, rows in the partner's keypoint order. Read from the database one frame at a time: it holds one frame's
    keypoints and matches whatever the walk's length."""
    db = pycolmap.Database.open(database_path)
    try:
        for frame in frames:
            frame_id = image_ids[frame]
            keypoints = np.asarray(db.read_keypoints(frame_id))[:, :2].astype(np.float64)
            matches = {}
            for partner, partner_id in partners(frame):
                if not db.exists_two_view_geometry(partner_id, frame_id):
                    continue
                rows = np.asarray(db.read_two_view_geometry(partner_id, frame_id).inlier_matches).reshape(-1, 2)
                if len(rows) >= max(min_num_matches, 1):
                    matches[partner] = rows[np.argsort(rows[:, 0], kind="stable")]
            yield frame, keypoints, matches
            del keypoints, matches
    finally:
        db.close()


def _read_walk(database_path: Path, names: list[str], targets: list[str], min_num_matches: int,
               log_path: Path | None = None, load_all_images: bool = False
               ) -> tuple[pycolmap.DatabaseCache, dict[str, int], dict[str, np.ndarray]]:
    """The walk's correspondence cache (every frame's keypoints and verified matches), its image ids by name and the
    targets' keypoints (n x 2, COLMAP pixels), from one opening of the database."""
    cache_options = pycolmap.DatabaseCacheOptions()
    cache_options.min_num_matches = min_num_matches
    cache_options.image_names = set(names)
    cache_options.load_all_images = load_all_images  # also the frames without verified matches
    db = pycolmap.Database.open(database_path)
    try:
        with native_log_to(log_path):  # its glog lines ("Building correspondence graph...") go to the log
            cache = pycolmap.DatabaseCache.create(db, cache_options)
        # Ids from the database, not DatabaseCache.find_image_with_name: pycolmap 4.2.1 frees its result twice.
        image_ids = {image.name: image.image_id for image in db.read_all_images()}
        keypoints = {name: np.asarray(db.read_keypoints(image_ids[name]))[:, :2].astype(np.float64)
                     for name in targets}
    finally:
        db.close()
    return cache, image_ids, keypoints


def _point_ids(reconstruction: pycolmap.Reconstruction, image_ids: set[int]) -> dict[int, np.ndarray]:
    """Per image of ``image_ids``: the 3-D point id behind each keypoint (-1: none), from the tracks."""
    ids = {image_id: np.full(reconstruction.images[image_id].num_points2D(), -1, np.int64) for image_id in image_ids}
    for point_id, point in reconstruction.points3D.items():
        for element in point.track.elements:
            if element.image_id in ids:
                ids[element.image_id][element.point2D_idx] = point_id
    return ids


def _add_frame(reconstruction: pycolmap.Reconstruction, name: str, image_id: int, keypoints: np.ndarray,
               camera: pycolmap.Camera, cam_from_world: pycolmap.Rigid3d) -> None:
    """The frame into the model with its pose: a new image, or a keyframe the model holds without a pose."""
    if image_id in reconstruction.images:
        frame = reconstruction.frames[reconstruction.images[image_id].frame_id]
        frame.set_cam_from_world(camera.camera_id, cam_from_world)
        reconstruction.register_frame(frame.frame_id)
        return
    image = pycolmap.Image(name=name, keypoints=keypoints, camera_id=camera.camera_id, image_id=image_id)
    reconstruction.add_image_with_trivial_frame(image, cam_from_world)


def _update_report(report: SfmReport | None, reconstruction: pycolmap.Reconstruction, names: list[str],
                   result: RegistrationReport) -> None:
    """The keyframes' SfM report, now over the whole walk."""
    if report is None:
        return
    report.num_frames = len(names)
    registered = {image.name for image in reconstruction.images.values() if image.has_pose}
    report.registered = len(registered)
    order = {n: i for i, n in enumerate(names)}
    # A keyframe SfM left out is listed once: with SfM's reason if PnP failed too, not at all if PnP registered it.
    listed = {u.name for u in report.unregistered}
    unregistered = report.unregistered + [u for u in result.unregistered if u.name not in listed]
    report.unregistered = sorted((u for u in unregistered if u.name not in registered),
                                 key=lambda u: order.get(u.name, -1))
    report.num_points = reconstruction.num_points3D()
    report.mean_reprojection_error_px = float(reconstruction.compute_mean_reprojection_error())
    report.mean_track_length = float(reconstruction.compute_mean_track_length()) if report.num_points else 0.0
    report.counts["registration"] = {k: v for k, v in result.to_dict().items() if k not in ("unregistered",)}
