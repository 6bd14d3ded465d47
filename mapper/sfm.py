"""Structure from motion for one recorded walk, with pycolmap. The only module that calls pycolmap's
reconstruction API, so its API changes touch this file alone.

Steps (each a function taking options, inputs and an output location):

1. :func:`extract_features` — frames imported in recording order (deterministic image ids), SIFT.
2. :func:`match_walk` — sequential pairs (a window plus quadratic long links) and loop-closure pairs from
   retrieval (:mod:`mapper.retrieval`), matched and geometrically verified in blocks (one progress bar).
3. :func:`reconstruct_walk` — ONE model of the whole walk:

   * the initial pair is chosen, not left to COLMAP's "most inliers" rule: on a walk that rule picks the
     fastest, blurriest motion over a planar poster and the model never recovers (hololens-000: ATE 0.83 m
     on frames 3-60 against 0.02 m from a well-conditioned pair). We score verified pairs by inliers and
     triangulation angle, among pairs COLMAP itself judged non-planar and non-panoramic (CALIBRATED);
   * incremental mapping grows one fragment at a time (``multiple_models`` off); when it stops, the next
     fragment starts from the best pair among the frames left, with a margin of frames already mapped so
     that fragments overlap;
   * fragments are bridged by a robust Sim3 from 3-D point correspondences (shared images and verified
     matches across fragments), their poses joined in one frame, every point re-triangulated from the
     database's verified matches (loop pairs join the two passes here), then bundle-adjusted globally;
   * frames that still cannot be registered are reported with their counts, never dropped silently.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pycolmap

from landmarks.types import Keyframe, MapCamera, PointMap
from mapper.camera import CameraModel
from mapper.console import Stage, native_log_to, warn
from mapper.errors import ReconstructionError
from mapper.retrieval import RetrievalOptions, loop_candidates
from mapper.inputs import natural_key
from mapper.traversal import Traversal, longest_missing_run

CALIBRATED = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
UNCALIBRATED = pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED


@dataclass(kw_only=True)
class SfmOptions:
    """SfM of a walk. Defaults are tuned on indoor walks (hololens-000) and outdoor driving (kitti00)."""

    seed: int = 0  # seeds RANSAC, k-means and the mapper: same input + same seed = same map
    num_threads: int = -1  # features and matching; -1 = all cores
    # Mapping and bundle adjustment on one thread: Ceres' multithreaded sums depend on which thread finishes
    # first, so two runs differ (1e-15 at first, 1e-4 m after RANSAC and BA amplify it), and on walk-sized
    # problems two threads were slower anyway (hololens-000 sample: 13.2 s against 15.7 s). Same seed = same map.
    mapping_threads: int = 1
    # features
    max_num_features: int = 4096  # SIFT features kept per frame (matching cost grows with its square)
    sift_peak_threshold: float = 0.002  # COLMAP's default 0.0067 finds ~500 features on plain office walls; lower = more
    # matching
    sequential_overlap: int = 12  # each frame is matched with the next N frames
    quadratic_overlap: bool = True  # also frame i+2^k for 2^k > N (long links; cheap)
    retrieval: RetrievalOptions = field(default_factory=RetrievalOptions)  # loop closure; num_neighbors=0 turns it off
    min_pair_inliers: int = 15  # verified pairs with fewer inlier matches are discarded
    match_block_size: int = 150  # pairs per matching call (granularity of the progress bar)
    # mapping
    refine_intrinsics: bool | None = None  # None: refine only an estimated (uncalibrated) camera
    # initialisation: which verified pair may start a fragment (lmap's own rule, see choose_initial_pair)
    init_min_inliers: int = 100  # an initial pair needs at least this many verified inliers (COLMAP: 100)
    init_good_angle_deg: float = 16.0  # triangulation angle at which a pair scores fully (COLMAP's init_min_tri_angle)
    init_min_angle_deg: float = 3.0  # pairs under this angle are never used to start a fragment
    init_max_forward_motion: float = 1.0  # COLMAP's test on the chosen pair: |t_z| / |t| under this (COLMAP: 0.95); 1.0 = off
    # When lmap's rule starts no fragment at all, plain pycolmap's incremental mapping runs instead: its own
    # initial-pair search with its own limits (below), relaxed as it relaxes them (inliers halved, then the angle
    # halved, twice: down to 25 inliers and 4 degrees), several models bridged as fragments. A weak start, said
    # with a warning and in the manifest. False: stop with the diagnosis instead.
    init_fallback: bool = True
    fallback_min_inliers: int = 100  # pycolmap's init_min_num_inliers before it relaxes it
    fallback_min_angle_deg: float = 16.0  # pycolmap's init_min_tri_angle (degrees) before it relaxes it
    fallback_max_forward_motion: float = 0.95  # pycolmap's init_max_forward_motion
    abs_pose_min_inliers: int = 25  # PnP inliers needed to register a frame (COLMAP: 30)
    min_fragment_frames: int = 4  # fragments smaller than this are not kept
    bridge_margin: int = 8  # already mapped frames offered to the next fragment at each boundary (overlap)
    max_fragments: int = 30  # safety bound on fragment starts
    bridge_min_inliers: int = 20  # 3-D correspondences a Sim3 bridge needs
    global_ba_rounds: int = 2  # re-triangulate + global bundle adjustment rounds after merging
    max_reprojection_error: float = 4.0  # px; observations beyond are filtered after bundle adjustment


# --------------------------------------------------------------------------------------------- features

def extract_features(database_path: Path, traversal: Traversal, camera: CameraModel, options: SfmOptions,
                     log_path: Path | None = None, progress: bool = True) -> Stage:
    """Import the frames (one camera, ids in recording order) and extract SIFT into ``database_path``."""
    if database_path.exists():
        database_path.unlink()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera.model
    if camera.calibrated:
        reader.camera_params = camera.colmap_params_text()
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = options.num_threads
    extraction.sift.max_num_features = options.max_num_features
    extraction.sift.peak_threshold = options.sift_peak_threshold
    names = traversal.names()
    with native_log_to(log_path):
        pycolmap.Database.open(database_path).close()
        pycolmap.import_images(database_path, traversal.image_dir, pycolmap.CameraMode.SINGLE, names, reader)
    chunk = 16
    with Stage("features (SIFT)", len(names), quiet=not progress) as stage:
        for start in range(0, len(names), chunk):
            with native_log_to(log_path):
                pycolmap.extract_features(database_path, traversal.image_dir, image_names=names[start:start + chunk],
                                          camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                                          extraction_options=extraction, device=pycolmap.Device.cpu)
            stage.advance(len(names[start:start + chunk]))
    return stage


# --------------------------------------------------------------------------------------------- matching

def sequential_pairs(num_frames: int, overlap: int, quadratic: bool) -> list[tuple[int, int]]:
    """Pairs (i, j), i < j, of recording positions: the next ``overlap`` frames, plus i + 2^k beyond."""
    pairs = set()
    for i in range(num_frames):
        for j in range(i + 1, min(num_frames, i + overlap + 1)):
            pairs.add((i, j))
        if quadratic:
            step = 1
            while i + step < num_frames:
                if step > overlap:
                    pairs.add((i, i + step))
                step *= 2
    return sorted(pairs)


def match_walk(database_path: Path, names: list[str], options: SfmOptions, work_dir: Path,
               log_path: Path | None = None, progress: bool = True) -> tuple[Stage, dict]:
    """Sequential + loop-closure pairs, matched and verified. Returns the stage and pair counts."""
    sequential = sequential_pairs(len(names), options.sequential_overlap, options.quadratic_overlap)
    with native_log_to(log_path):
        descriptors = read_descriptors(database_path, names)
    loops = loop_candidates(descriptors, options.retrieval)
    pairs = sorted(set(sequential) | {(i, j) for i, j, _ in loops})
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = options.num_threads
    verification = pycolmap.TwoViewGeometryOptions()
    verification.min_num_inliers = options.min_pair_inliers
    verification.ransac.random_seed = options.seed
    pycolmap.set_random_seed(options.seed)
    work_dir.mkdir(parents=True, exist_ok=True)
    pairs_file = work_dir / "pairs.txt"
    with Stage("matching", len(pairs), quiet=not progress) as stage, \
            _pair_file_names(database_path, names) as listed:
        for start in range(0, len(pairs), options.match_block_size):
            block = pairs[start:start + options.match_block_size]
            pairs_file.write_text("".join(f"{listed[i]} {listed[j]}\n" for i, j in block), encoding="utf-8")
            pairing = pycolmap.ImportedPairingOptions()
            pairing.match_list_path = str(pairs_file)
            with native_log_to(log_path):
                pycolmap.match_image_pairs(database_path, matching_options=matching, pairing_options=pairing,
                                           verification_options=verification, device=pycolmap.Device.cpu)
            stage.advance(len(block))
    pairs_file.write_text("".join(f"{names[i]} {names[j]}\n" for i, j in pairs), encoding="utf-8")
    verified = read_pair_stats(database_path)
    position = {name: i for i, name in enumerate(names)}
    loop_set = {(i, j) for i, j, _ in loops}
    verified_loops = sum(1 for p in verified.values()
                         if (position[p.name1], position[p.name2]) in loop_set
                         or (position[p.name2], position[p.name1]) in loop_set)
    counts = {"sequential_pairs": len(sequential), "loop_candidates": len(loops), "pairs_matched": len(pairs),
              "verified_pairs": len(verified), "verified_loop_pairs": verified_loops}
    return stage, counts


def _needs_pair_alias(name: str) -> bool:
    """COLMAP's pairs file splits each line at spaces and skips lines that start with '#'."""
    return name.startswith("#") or any(c.isspace() for c in name)


@contextlib.contextmanager
def _pair_file_names(database_path: Path, names: list[str]) -> Iterator[list[str]]:
    """The names to write in COLMAP's pairs file for ``names``, in their order.

    COLMAP reads that file as ``NAME1 NAME2`` split at spaces (colmap/feature/pairing.cc), so a frame named
    ``frame 1.png`` would match nothing and the build would end with "no verified pairs". While the block runs,
    such a frame's image in the database is renamed to an alias without spaces (``lmap-pair-alias-ID``); its
    real name is restored afterwards, also when matching fails. Names without spaces are used as they are.
    """
    if not any(_needs_pair_alias(n) for n in names):
        yield names
        return
    db = pycolmap.Database.open(database_path)
    try:
        images = {image.name: image for image in db.read_all_images()}
        taken = set(images)
        aliases: dict[str, str] = {}
        for name in names:
            if _needs_pair_alias(name):
                alias = f"lmap-pair-alias-{images[name].image_id}"
                while alias in taken:
                    alias += "_"
                taken.add(alias)
                aliases[name] = alias
                images[name].name = alias
                db.update_image(images[name])
    finally:
        db.close()
    try:
        yield [aliases.get(n, n) for n in names]
    finally:
        db = pycolmap.Database.open(database_path)
        try:
            for name, alias in aliases.items():
                image = db.read_image_with_name(alias)
                image.name = name
                db.update_image(image)
        finally:
            db.close()


def read_descriptors(database_path: Path, names: list[str]) -> list[np.ndarray]:
    """SIFT descriptors (uint8, n x 128) of each frame, in the order of ``names``."""
    db = pycolmap.Database.open(database_path)
    try:
        ids = {image.name: image.image_id for image in db.read_all_images()}
        return [np.asarray(db.read_descriptors(ids[name]).data) for name in names]
    finally:
        db.close()


def read_keypoints(database_path: Path, names: list[str]) -> list[np.ndarray]:
    """Keypoint positions (n x 2, COLMAP pixels: top-left pixel centre at 0.5, 0.5), in the order of ``names``."""
    db = pycolmap.Database.open(database_path)
    try:
        ids = {image.name: image.image_id for image in db.read_all_images()}
        return [np.asarray(db.read_keypoints(ids[name]))[:, :2].copy() for name in names]
    finally:
        db.close()


def feature_counts(database_path: Path, names: list[str]) -> list[int]:
    """SIFT features of each frame, in the order of ``names``."""
    return [len(k) for k in read_keypoints(database_path, names)]


@dataclass
class PairStat:
    """A geometrically verified pair from the database."""

    image_id1: int
    image_id2: int
    name1: str
    name2: str
    inliers: np.ndarray  # (n, 2) keypoint indices
    config: int  # pycolmap.TwoViewGeometryConfiguration
    tri_angle_deg: float | None  # median triangulation angle of the verified relative pose (None: not measured)

    @property
    def num_inliers(self) -> int:
        return len(self.inliers)


def read_pair_stats(database_path: Path) -> dict[tuple[int, int], PairStat]:
    """Every verified pair; the triangulation angle is filled in later, only for initial-pair candidates."""
    db = pycolmap.Database.open(database_path)
    try:
        names = {image.image_id: image.name for image in db.read_all_images()}
        pair_ids, geometries = db.read_two_view_geometries()
    finally:
        db.close()
    stats = {}
    for pair_id, geometry in zip(pair_ids, geometries):
        id1, id2 = pycolmap.pair_id_to_image_pair(pair_id)
        inliers = np.asarray(geometry.inlier_matches)
        if len(inliers) == 0:
            continue
        stats[(id1, id2)] = PairStat(id1, id2, names[id1], names[id2], inliers, int(geometry.config), None)
    return stats


def measure_triangulation_angles(stats: dict[tuple[int, int], PairStat], database_path: Path,
                                 camera: CameraModel, min_inliers: int) -> None:
    """Median triangulation angle (degrees) of each general pair with ``min_inliers``, from its relative pose.

    COLMAP does not store the angle in the database, so it is measured here with OpenCV's essential
    matrix + cheirality check on the verified inliers (the camera's intrinsics; a guess when uncalibrated).
    """
    import cv2  # only this measurement needs OpenCV

    K = camera.opencv_K()
    candidates = [p for p in stats.values() if p.config in (CALIBRATED, UNCALIBRATED) and p.num_inliers >= min_inliers
                  and p.tri_angle_deg is None]
    db = pycolmap.Database.open(database_path)
    try:
        keypoints: dict[int, np.ndarray] = {}
        for pair in candidates:
            for image_id in (pair.image_id1, pair.image_id2):
                if image_id not in keypoints:
                    keypoints[image_id] = np.asarray(db.read_keypoints(image_id))[:, :2] - 0.5  # to OpenCV pixels
            p1 = keypoints[pair.image_id1][pair.inliers[:, 0]]
            p2 = keypoints[pair.image_id2][pair.inliers[:, 1]]
            E, mask = cv2.findEssentialMat(p1, p2, K, cv2.RANSAC, 0.999, 1.0)
            if E is None or E.shape != (3, 3):
                continue
            _, R, t, good, X = cv2.recoverPose(E, p1, p2, K, distanceThresh=1e4, mask=mask.copy())
            front = good.ravel() > 0
            if front.sum() < 10:
                continue
            X = (X[:3] / X[3]).T[front]
            center2 = -R.T @ t.ravel()
            ray1 = X / np.linalg.norm(X, axis=1, keepdims=True)
            ray2 = X - center2
            ray2 /= np.linalg.norm(ray2, axis=1, keepdims=True)
            pair.tri_angle_deg = float(np.degrees(np.median(np.arccos(np.clip((ray1 * ray2).sum(1), -1, 1)))))
    finally:
        db.close()


# --------------------------------------------------------------------------------------------- mapping

@dataclass
class Fragment:
    """One incrementally mapped piece of the walk."""

    reconstruction: pycolmap.Reconstruction
    initial_pair: tuple[str, str]
    names: set[str]

    @property
    def first_last(self) -> tuple[str, str]:
        ordered = sorted(self.names, key=natural_key)  # recording order, as the traversal lists frames
        return ordered[0], ordered[-1]


@dataclass
class UnregisteredFrame:
    """A frame the map does not hold, and the numbers that say why."""

    name: str
    features: int
    verified_pairs: int  # verified pairs with any frame
    best_inliers: int  # most inlier matches with a registered frame
    reason: str


@dataclass
class SfmReport:
    """What SfM did, for the manifest, the console and the report."""

    num_frames: int
    registered: int = 0
    fragments: list[dict] = field(default_factory=list)
    bridges: list[dict] = field(default_factory=list)
    unregistered: list[UnregisteredFrame] = field(default_factory=list)
    counts: dict = field(default_factory=dict)
    seconds: dict = field(default_factory=dict)
    mean_reprojection_error_px: float = float("nan")
    num_points: int = 0
    mean_track_length: float = 0.0
    # Set when lmap's initial-pair rule started nothing and plain pycolmap's incremental mapping started the map:
    # its limits, the models it made (frames, points, initial pair, median triangulation angle at their points),
    # "frames" in them, "message" (the warning) and "diagnosis" (why lmap's rule refused).
    fallback: dict | None = None

    def to_dict(self) -> dict:
        data = asdict(self)
        data["unregistered"] = [asdict(u) for u in self.unregistered]
        return data

    def longest_gap(self, names: list[str]) -> int:
        return longest_missing_run(names, {u.name for u in self.unregistered})


def _lmap_pipeline_basics(options: SfmOptions, refine_intrinsics: bool) -> pycolmap.IncrementalPipelineOptions:
    """pycolmap's defaults with what every lmap mapping sets: smallest model, threads, seeds, intrinsics."""
    pipeline = pycolmap.IncrementalPipelineOptions()
    pipeline.min_model_size = options.min_fragment_frames
    pipeline.num_threads = options.mapping_threads
    pipeline.random_seed = options.seed
    pipeline.mapper.random_seed = options.seed
    pipeline.triangulation.random_seed = options.seed
    pipeline.ba_refine_focal_length = refine_intrinsics
    pipeline.ba_refine_extra_params = refine_intrinsics
    pipeline.ba_refine_principal_point = False
    pipeline.mapper.abs_pose_refine_focal_length = refine_intrinsics
    pipeline.mapper.abs_pose_refine_extra_params = refine_intrinsics
    return pipeline


def _pipeline_options(options: SfmOptions, refine_intrinsics: bool) -> pycolmap.IncrementalPipelineOptions:
    pipeline = _lmap_pipeline_basics(options, refine_intrinsics)
    pipeline.multiple_models = False
    pipeline.min_num_matches = options.min_pair_inliers
    pipeline.mapper.abs_pose_min_num_inliers = options.abs_pose_min_inliers
    pipeline.mapper.init_min_num_inliers = options.init_min_inliers
    # Global BA less often than COLMAP's every-10 %-growth: a walk is well held by local BA between rounds.
    pipeline.ba_global_frames_ratio = 1.25
    pipeline.ba_global_points_ratio = 1.25
    return pipeline


def choose_initial_pair(stats: dict[tuple[int, int], PairStat], names_allowed: set[str],
                        options: SfmOptions, tried: set[tuple[int, int]]) -> PairStat | None:
    """The verified pair best suited to start a fragment, among frames in ``names_allowed``.

    Score = inliers x min(angle / good angle, 1): many matches AND enough parallax. Only pairs that
    COLMAP's verification classified as general (not planar, not pure rotation) qualify.
    """
    best, best_score = None, 0.0
    for key, pair in stats.items():
        if key in tried or pair.name1 not in names_allowed or pair.name2 not in names_allowed:
            continue
        if pair.config not in (CALIBRATED, UNCALIBRATED) or pair.num_inliers < options.init_min_inliers:
            continue
        if pair.tri_angle_deg is None or pair.tri_angle_deg < options.init_min_angle_deg:
            continue
        score = pair.num_inliers * min(pair.tri_angle_deg / options.init_good_angle_deg, 1.0)
        if score > best_score or (score == best_score and best is not None and key < (best.image_id1, best.image_id2)):
            best, best_score = pair, score
    return best


@dataclass
class InitLimits:
    """Limits of pycolmap's initial-pair search."""

    min_inliers: int
    min_angle_deg: float
    max_forward_motion: float

    def to_dict(self) -> dict:
        return asdict(self)


def _map_fragment(database_path: Path, image_dir: Path, work_dir: Path, pair: PairStat, image_names: list[str],
                  options: SfmOptions, refine_intrinsics: bool, on_image: Callable[[], None],
                  log_path: Path | None) -> pycolmap.Reconstruction | None:
    """Incremental mapping of ``image_names`` from ``pair`` (one lmap's rule chose)."""
    pipeline = _pipeline_options(options, refine_intrinsics)
    pipeline.init_image_id1 = pair.image_id1
    pipeline.init_image_id2 = pair.image_id2
    # The pair was screened here (general geometry, parallax), so COLMAP's own screening is relaxed: its
    # forward-motion test rejects exactly the pairs a walk or a drive offers.
    pipeline.mapper.init_min_tri_angle = min(options.init_good_angle_deg, 0.5 * (pair.tri_angle_deg or 0.0))
    pipeline.mapper.init_max_forward_motion = options.init_max_forward_motion
    # A refused pair must fail once, not be retried (with a fixed pair COLMAP otherwise loops
    # init_num_trials x max_num_models times).
    pipeline.init_num_trials = 1
    pipeline.max_num_models = 1
    models = _run_incremental(database_path, image_dir, work_dir, pipeline, image_names, on_image, log_path)
    if not models:
        return None
    return max(models.values(), key=lambda r: r.num_reg_images())


def _run_incremental(database_path: Path, image_dir: Path, work_dir: Path, pipeline, image_names: list[str],
                     on_image: Callable[[], None], log_path: Path | None) -> dict:
    """pycolmap's incremental mapping of ``image_names`` into a fresh ``work_dir`` (lmap's own scratch folder
    inside the staging folder), its log into ``log_path``; the models by index."""
    pipeline.image_names = image_names
    if work_dir.exists():
        shutil.rmtree(work_dir)
    work_dir.mkdir(parents=True)
    with native_log_to(log_path):
        return pycolmap.incremental_mapping(database_path, image_dir, work_dir, pipeline, next_image_callback=on_image)


def _offered_names(names: list[str], registered: set[str], margin: int) -> list[str]:
    """Unregistered frames plus up to ``margin`` registered frames on each side of each unregistered run."""
    keep = set()
    for i, name in enumerate(names):
        if name not in registered:
            keep.update(names[max(0, i - margin):i + margin + 1])
    return [n for n in names if n in keep]


PYCOLMAP_RELAXATIONS = 2  # pycolmap's incremental pipeline relaxes its initialisation limits this often (fixed in C++)


def fallback_levels(options: SfmOptions) -> list[InitLimits]:
    """pycolmap's initialisation limits and its relaxations: inliers halved, then the angle halved, per round."""
    inliers, angle, forward = options.fallback_min_inliers, options.fallback_min_angle_deg, options.fallback_max_forward_motion
    levels = [InitLimits(inliers, angle, forward)]
    for _ in range(PYCOLMAP_RELAXATIONS):
        inliers //= 2
        levels.append(InitLimits(inliers, angle, forward))
        angle /= 2
        levels.append(InitLimits(inliers, angle, forward))
    return levels


def _map_with_pycolmap_init(database_path: Path, image_dir: Path, work_dir: Path, image_names: list[str],
                            options: SfmOptions, refine_intrinsics: bool, on_image: Callable[[], None],
                            log_path: Path | None) -> list[pycolmap.Reconstruction]:
    """Plain pycolmap's incremental mapping of ``image_names``: its own initial-pair search (its trials, its
    limits from ``fallback_*``, relaxed as it relaxes them), several models, its mapper options; only the seed,
    the threads, the intrinsics' refinement and the smallest model kept are lmap's. (lmap's own mapper options,
    tuned for a well-started walk, gave 0.5-3x the ATE on blank corridors: 4 renders, 16 frames.) The models with
    at least ``min_fragment_frames`` frames, largest first."""
    pipeline = _lmap_pipeline_basics(options, refine_intrinsics)
    pipeline.mapper.init_min_num_inliers = options.fallback_min_inliers
    pipeline.mapper.init_min_tri_angle = options.fallback_min_angle_deg
    pipeline.mapper.init_max_forward_motion = options.fallback_max_forward_motion
    models = _run_incremental(database_path, image_dir, work_dir, pipeline, image_names, on_image, log_path)
    kept = [m for m in models.values() if m.num_reg_images() >= options.min_fragment_frames]
    return sorted(kept, key=lambda m: -m.num_reg_images())


def initial_pair_of(model: pycolmap.Reconstruction) -> tuple[str, str] | None:
    """The first two frames pycolmap registered in ``model``: its initial pair (registration order is kept)."""
    ids = list(model.reg_image_ids())[:2]
    return (model.images[ids[0]].name, model.images[ids[1]].name) if len(ids) == 2 else None


def median_point_angle(model: pycolmap.Reconstruction, max_points: int = 3000, seed: int = 0) -> float | None:
    """Median over the model's points (a seeded sample of ``max_points``) of the widest angle between two of the
    rays that observe it, in degrees: how much parallax holds the model's structure."""
    point_ids = sorted(model.point3D_ids())
    if not point_ids:
        return None
    if len(point_ids) > max_points:
        point_ids = list(np.random.default_rng(seed).choice(point_ids, max_points, replace=False))
    centres = {image_id: image.projection_center() for image_id, image in model.images.items() if image.has_pose}
    angles = []
    for point_id in point_ids:
        point = model.points3D[int(point_id)]
        rays = np.array([point.xyz - centres[e.image_id] for e in point.track.elements if e.image_id in centres][:12])
        if len(rays) < 2:
            continue
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        angles.append(np.degrees(np.arccos(np.clip((rays @ rays.T).min(), -1.0, 1.0))))
    return float(np.median(angles)) if angles else None


def geometry_name(config: int) -> str:
    """A verified pair's two-view configuration in words."""
    if config in (CALIBRATED, UNCALIBRATED):
        return "general"
    names = {pycolmap.TwoViewGeometryConfiguration.PLANAR: "planar",
             pycolmap.TwoViewGeometryConfiguration.PANORAMIC: "pure rotation",
             pycolmap.TwoViewGeometryConfiguration.PLANAR_OR_PANORAMIC: "planar or pure rotation"}
    try:
        return names.get(pycolmap.TwoViewGeometryConfiguration(config),
                         pycolmap.TwoViewGeometryConfiguration(config).name.lower().replace("_", " "))
    except ValueError:
        return f"configuration {config}"


def _rounded(value: float | None, digits: int = 2) -> float | None:
    return None if value is None else round(float(value), digits)


def reconstruct_walk(database_path: Path, traversal: Traversal, camera: CameraModel, out_dir: Path,
                     options: SfmOptions, log_path: Path | None = None,
                     progress: bool = True) -> tuple[pycolmap.Reconstruction, SfmReport]:
    """ONE model of the walk: fragments mapped incrementally, bridged, merged, bundle-adjusted."""
    names = traversal.names()
    report = SfmReport(num_frames=len(names))
    refine = (not camera.calibrated) if options.refine_intrinsics is None else options.refine_intrinsics
    stats = read_pair_stats(database_path)
    import cv2
    cv2.setRNGSeed(options.seed)
    measure_triangulation_angles(stats, database_path, camera, options.init_min_inliers)
    pycolmap.set_random_seed(options.seed)
    fragments: list[Fragment] = []
    registered: set[str] = set()
    tried: set[tuple[int, int]] = set()
    work = out_dir / "fragments"
    start = time.perf_counter()
    fallback_outcome = (None if options.init_fallback else
                        "plain pycolmap's incremental mapping was not tried (init_fallback off: --no-init-fallback)")
    with Stage("mapping", len(names), quiet=not progress) as stage:
        for attempt in range(options.max_fragments):
            allowed = {n for n in names if n not in registered}
            pair = choose_initial_pair(stats, allowed, options, tried)
            offered = _offered_names(names, registered, options.bridge_margin)
            counter = {"n": 0, "before": len(registered)}

            def on_image(counter=counter) -> None:  # called by pycolmap after each registered frame
                counter["n"] += 1
                stage.set(counter["before"] + counter["n"])

            if pair is None:
                # lmap's rule starts nothing at all: plain pycolmap's incremental mapping, once (a weak start).
                if fragments or fallback_outcome is not None:
                    break
                models = _map_with_pycolmap_init(database_path, traversal.image_dir, work / f"{attempt:02d}", offered,
                                                 options, refine, on_image, log_path)
                lowest = fallback_levels(options)[-1]
                how = (f"its own initial-pair search, limits relaxed down to {lowest.min_inliers} inliers and "
                       f"{lowest.min_angle_deg:g} deg")
                if not models:
                    fallback_outcome = (f"plain pycolmap's incremental mapping ({how}) mapped no model of "
                                        f"{options.min_fragment_frames} frames either")
                    break
                for model in models:  # bridged below like lmap's own fragments
                    model_names = {image.name for image in model.images.values() if image.has_pose}
                    fragments.append(Fragment(model, initial_pair_of(model) or (min(model_names), max(model_names)),
                                              model_names))
                    registered |= model_names
                stage.set(len(registered))
                report.fallback = {
                    "how": how, "limits": fallback_levels(options)[0].to_dict(), "lowest_limits": lowest.to_dict(),
                    "frames": len(registered),
                    "models": [{"frames": m.num_reg_images(), "points": m.num_points3D(),
                                "initial_pair": list(initial_pair_of(m) or []),
                                "median_point_angle_deg": _rounded(median_point_angle(m, seed=options.seed))}
                               for m in models]}
                fallback_outcome = f"plain pycolmap's incremental mapping ({how}) started the map"
                continue
            tried.add((pair.image_id1, pair.image_id2))
            model = _map_fragment(database_path, traversal.image_dir, work / f"{attempt:02d}", pair, offered,
                                  options, refine, on_image, log_path)
            if model is None or model.num_reg_images() < options.min_fragment_frames:
                continue
            fragment_names = {image.name for image in model.images.values() if image.has_pose}
            new = fragment_names - registered
            if len(new) < 1:
                continue
            fragments.append(Fragment(model, (pair.name1, pair.name2), fragment_names))
            registered |= fragment_names
            stage.set(len(registered))
    report.seconds["incremental_mapping"] = time.perf_counter() - start
    if not fragments or report.fallback is not None:
        diagnosis = initialisation_diagnosis(database_path, names, stats, camera, options, fallback_outcome)
        if not fragments:
            raise InitialisationError(diagnosis["message"], diagnosis)
        report.fallback["message"] = fallback_warning(diagnosis, report.fallback, len(names))
        report.fallback["diagnosis"] = diagnosis
        warn(report.fallback["message"])
    for fragment in fragments:
        first, last = fragment.first_last
        report.fragments.append({"frames": len(fragment.names), "first": first, "last": last,
                                 "initial_pair": list(fragment.initial_pair),
                                 "points": fragment.reconstruction.num_points3D()})
    if len(fragments) == 1:
        merged = fragments[0].reconstruction  # incremental mapping already used every verified match
    else:
        start = time.perf_counter()
        with native_log_to(log_path):
            merged = _merge_fragments(fragments, stats, database_path, options, report)
        report.seconds["merge_fragments"] = time.perf_counter() - start
        start = time.perf_counter()
        with Stage("bundle adjustment", options.global_ba_rounds, quiet=not progress) as stage:
            for _ in range(options.global_ba_rounds):
                with native_log_to(log_path):
                    merged = _triangulate_and_adjust(merged, database_path, traversal.image_dir,
                                                     out_dir / "triangulated", options, refine)
                stage.advance()
        report.seconds["global_bundle_adjustment"] = time.perf_counter() - start
    shutil.rmtree(work, ignore_errors=True)
    shutil.rmtree(out_dir / "triangulated", ignore_errors=True)
    _fill_report(report, merged, names, stats, database_path)
    return merged, report


class InitialisationError(ReconstructionError):
    """No pair of frames could start a reconstruction. ``diagnosis`` (a dict for the manifest and the report)
    holds every figure of the message, each with the pair it belongs to."""

    def __init__(self, message: str, diagnosis: dict) -> None:
        super().__init__(message)
        self.diagnosis = diagnosis


def _unique(pairs: list[PairStat]) -> list[PairStat]:
    seen: set[tuple[int, int]] = set()
    return [p for p in pairs if not ((p.image_id1, p.image_id2) in seen or seen.add((p.image_id1, p.image_id2)))]


def _angle_text(angle: float | None) -> str:
    return "not measured" if angle is None else f"{angle:.1f} deg"


def _below(value: float, limit: float) -> str:
    """``value`` with one decimal, rounded down when it lies under ``limit`` (2.98 under 3 reads 2.9, not 3.0)."""
    return f"{np.floor(value * 10) / 10:.1f}" if value < limit else f"{value:.1f}"


def _pair_record(pair: PairStat) -> dict:
    return {"pair": [pair.name1, pair.name2], "inliers": pair.num_inliers, "geometry": geometry_name(pair.config),
            "angle_deg": _rounded(pair.tri_angle_deg)}


def initialisation_diagnosis(database_path: Path, names: list[str], stats: dict[tuple[int, int], PairStat],
                             camera: CameraModel, options: SfmOptions, fallback_outcome: str | None) -> dict:
    """Why lmap's initial-pair rule found no pair: the pair behind each limit, what to record differently.

    Angles are measured here for every general pair (the rule itself measures only pairs with enough inliers),
    so that no figure is a placeholder."""
    with native_log_to(None):
        features = feature_counts(database_path, names)
        measure_triangulation_angles(stats, database_path, camera, options.min_pair_inliers)
    pairs = sorted(stats.values(), key=lambda p: (-p.num_inliers, p.image_id1, p.image_id2))
    general = [p for p in pairs if p.config in (CALIBRATED, UNCALIBRATED)]
    enough = [p for p in general if p.num_inliers >= options.init_min_inliers]
    measured = [p for p in general if p.tri_angle_deg is not None]
    median_features = int(np.median(features)) if features else 0
    widest = max((p for p in enough if p.tri_angle_deg is not None), key=lambda p: p.tri_angle_deg, default=None)
    widest_any = max(measured, key=lambda p: p.tri_angle_deg, default=None)
    parts = [f"no model: no pair of frames can start a reconstruction. {len(names)} frames, median "
             f"{median_features} SIFT features per frame; {len(stats)} verified pairs, {len(general)} of them with "
             "general (non-planar, non-rotation) geometry."]
    advice = []
    if not pairs:
        parts.append("No two frames share enough verified matches.")
    elif widest is not None:
        parts.append(f"Best pair {widest.name1}-{widest.name2}: {widest.num_inliers} inliers, triangulation angle "
                     f"{_below(widest.tri_angle_deg, options.init_min_angle_deg)} deg (needs "
                     f"{options.init_min_angle_deg:g} deg).")
    elif general:
        best = general[0]
        parts.append(f"Best pair {best.name1}-{best.name2}: {best.num_inliers} inliers (needs "
                     f"{options.init_min_inliers}), triangulation angle {_angle_text(best.tri_angle_deg)}.")
    if widest_any is not None and widest_any is not widest and widest_any.tri_angle_deg >= options.init_min_angle_deg:
        parts.append(f"Widest angle {widest_any.name1}-{widest_any.name2}: {widest_any.tri_angle_deg:.1f} deg, but "
                     f"{widest_any.num_inliers} inliers (needs {options.init_min_inliers}).")
    if pairs and pairs[0].config not in (CALIBRATED, UNCALIBRATED):
        parts.append(f"Most inliers {pairs[0].name1}-{pairs[0].name2}: {pairs[0].num_inliers}, but "
                     f"{geometry_name(pairs[0].config)} (lmap starts only from general geometry).")
    if fallback_outcome:
        parts.append(fallback_outcome + ".")  # it starts with "pycolmap", lower case
    # What to record differently, from the limit that stopped it.
    if median_features < 300 or not pairs:
        advice.append("aim at textured surfaces (plain walls, floors and sky give few features) and avoid blur "
                      "(move slower, more light)")
    if not general and pairs:
        advice.append("every pair's matches fit one plane or a pure rotation (the camera turned on the spot, faced one "
                      "flat surface, or moved straight ahead with little parallax): move past the scene, sideways as "
                      "well as forward, so that near and far things shift against each other")
    if general and (widest is None or widest.tri_angle_deg < options.init_min_angle_deg) and \
            (widest is not None or (widest_any is not None and widest_any.tri_angle_deg < options.init_min_angle_deg)):
        advice.append("add sideways motion: a camera moving straight ahead (a corridor, a road) sees almost no "
                      "parallax near the centre of its view; walk a gentle zig-zag or sidestep, or keep fewer frames "
                      "(--every 2) so that the frames of a pair are farther apart")
    if general and not enough:
        advice.append("move slower or record more frames per second, so that neighbouring frames share more matches")
    advice.append("or lower --init-min-angle / --init-min-inliers to accept a weaker start")
    message = " ".join(parts) + " To record it again: " + "; ".join(advice) + "."
    return {"message": message, "frames": len(names), "median_features": median_features,
            "verified_pairs": len(stats), "general_pairs": len(general),
            "limits": {"min_inliers": options.init_min_inliers, "min_angle_deg": options.init_min_angle_deg,
                       "good_angle_deg": options.init_good_angle_deg},
            "best_pair": _pair_record(widest) if widest is not None else (_pair_record(general[0]) if general else None),
            "widest_angle": _pair_record(widest_any) if widest_any is not None else None,
            "most_inliers": _pair_record(pairs[0]) if pairs else None,
            # For the report's table: the pairs with most inliers, then the general pairs with the widest angles.
            "candidates": [_pair_record(p) for p in _unique(pairs[:8] + sorted(
                measured, key=lambda p: -p.tri_angle_deg)[:8])],
            "fallback": fallback_outcome, "advice": advice}


def fallback_warning(diagnosis: dict, fallback: dict, num_frames: int) -> str:
    """The warning of a map started by plain pycolmap's incremental mapping: why lmap's rule refused, what
    pycolmap started from and how weak it is, what to record differently."""
    best = diagnosis.get("best_pair")
    min_angle = diagnosis["limits"]["min_angle_deg"]
    angle = "not measured" if best is None or best["angle_deg"] is None else f"{_below(best['angle_deg'], min_angle)} deg"
    refused = (f"best pair {best['pair'][0]}-{best['pair'][1]}: {best['inliers']} inliers, triangulation angle "
               f"{angle}, needs {min_angle:g} deg and "
               f"{diagnosis['limits']['min_inliers']} inliers of general geometry") if best else "no pair of general geometry"
    largest = fallback["models"][0]
    start = ("from " + "-".join(largest["initial_pair"])) if largest["initial_pair"] else ""
    spread = f" in {len(fallback['models'])} models" if len(fallback["models"]) > 1 else ""
    advice = [a for a in diagnosis["advice"] if not a.startswith("or lower")] or [
        "add sideways motion (a gentle zig-zag or a sidestep) and aim at textured surfaces"]
    return (f"no pair passes lmap's initial-pair limits ({refused}); plain pycolmap's incremental mapping "
            f"({fallback['how']}) started the map {start} instead: {fallback['frames']} of {num_frames} frames"
            f"{spread}, median triangulation angle at its points {_angle_text(largest['median_point_angle_deg'])}. "
            "WEAK GEOMETRY: check the map (lmap evaluate-map, the report) before relying on it. To record it again: "
            + "; ".join(advice) + ".")


# --------------------------------------------------------------------------------------------- merging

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


def _merge_fragments(fragments: list[Fragment], stats: dict, database_path: Path, options: SfmOptions,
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


def _triangulate_and_adjust(reconstruction: pycolmap.Reconstruction, database_path: Path, image_dir: Path,
                            work_dir: Path, options: SfmOptions, refine_intrinsics: bool) -> pycolmap.Reconstruction:
    """Re-triangulate every track from the verified matches, then a global BA with free poses."""
    if work_dir.exists():
        shutil.rmtree(work_dir)
    work_dir.mkdir(parents=True)
    pipeline = _pipeline_options(options, refine_intrinsics)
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


def _fill_report(report: SfmReport, reconstruction: pycolmap.Reconstruction, names: list[str],
                 stats: dict[tuple[int, int], PairStat], database_path: Path) -> None:
    registered = {image.name for image in reconstruction.images.values() if image.has_pose}
    report.registered = len(registered)
    report.num_points = reconstruction.num_points3D()
    report.mean_reprojection_error_px = float(reconstruction.compute_mean_reprojection_error())
    report.mean_track_length = float(reconstruction.compute_mean_track_length()) if report.num_points else 0.0
    missing = [n for n in names if n not in registered]
    if not missing:
        return
    keypoints = dict(zip(names, feature_counts(database_path, names)))
    for name in missing:
        pairs = [p for p in stats.values() if name in (p.name1, p.name2)]
        to_registered = [p.num_inliers for p in pairs if (p.name2 if p.name1 == name else p.name1) in registered]
        best = max(to_registered, default=0)
        if keypoints[name] < 100:
            reason = "too few features (blur or a textureless view)"
        elif not pairs:
            reason = "no verified pair with any frame"
        elif best < 30:
            reason = "too few inlier matches with registered frames"
        else:
            reason = "matches exist but pose estimation failed (too few 3-D points seen, or inconsistent)"
        report.unregistered.append(UnregisteredFrame(name, keypoints[name], len(pairs), best, reason))


# --------------------------------------------------------------------------------------------- outputs

def world_from_cam_poses(reconstruction: pycolmap.Reconstruction) -> dict[str, np.ndarray]:
    """4x4 world_from_cam of every registered image, by name."""
    poses = {}
    for image in reconstruction.images.values():
        if image.has_pose:
            poses[image.name] = np.vstack([image.cam_from_world().inverse().matrix(), [0, 0, 0, 1]])
    return poses


def _registered_keyframes(reconstruction: pycolmap.Reconstruction, names: list[str],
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
    images, keyframes, map_camera = _registered_keyframes(reconstruction, names, timestamps)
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


class QueryFeatureExtractor:
    """SIFT on a query image, with the map's descriptor (pycolmap's, uint8) for localization.

    ``first_octave=0`` skips the 2x upsampled octave the map was built with: 5x faster on one core
    (60 vs 300 ms at 540x360), losing only the smallest-scale features.
    """

    def __init__(self, max_num_features: int = 4096, peak_threshold: float = 0.002, first_octave: int = 0,
                 num_threads: int = 1) -> None:
        options = pycolmap.FeatureExtractionOptions()
        options.num_threads = num_threads
        options.sift.max_num_features = max_num_features
        options.sift.peak_threshold = peak_threshold
        options.sift.first_octave = first_octave
        with native_log_to(Path(os.devnull)):  # glog's "Creating SIFT CPU feature extractor" is not for the console
            self._extractor = pycolmap.FeatureExtractor.create(options, pycolmap.Device.cpu)

    def extract(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(keypoints (n, 2) float64 in OpenCV pixels, descriptors (n, 128) uint8)."""
        keypoints, descriptors = self._extractor.extract_from_uint8_array(np.ascontiguousarray(gray))
        xy = pycolmap.keypoints_to_matrix(keypoints)[:, :2].astype(np.float64) - 0.5  # COLMAP -> OpenCV origin
        return xy, np.asarray(descriptors.data, dtype=np.uint8).reshape(-1, 128)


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


def estimate_absolute_pose(points2D: np.ndarray, points3D: np.ndarray, camera: MapCamera,
                           max_error_px: float = 8.0, seed: int = 0) -> AbsolutePose | None:
    """LO-RANSAC PnP + non-linear refinement (pycolmap); 2-D points in OpenCV pixels. None: no pose."""
    if len(points2D) < 4:
        return None
    colmap_camera = pycolmap.Camera(model=camera.model, width=camera.width, height=camera.height,
                                    params=list(camera.params))
    estimation = pycolmap.AbsolutePoseEstimationOptions()
    estimation.ransac.max_error = max_error_px
    estimation.ransac.random_seed = seed
    result = pycolmap.estimate_and_refine_absolute_pose(np.asarray(points2D, dtype=np.float64) + 0.5,
                                                        np.asarray(points3D, dtype=np.float64), colmap_camera,
                                                        estimation)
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
    _, keyframes, camera = _registered_keyframes(reconstruction, names)
    return FullPointIndex(xyz=xyz, descriptors=np.asarray(descriptors, dtype=np.uint8).reshape(-1, 128),
                          descriptor_point=np.asarray(owners, dtype=np.int64), keyframes=keyframes, camera=camera)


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
