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
from mapper.traversal import Traversal, longest_missing_run

CALIBRATED = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
UNCALIBRATED = pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED


@dataclass(kw_only=True)
class SfmOptions:
    """SfM of a walk. Defaults are tuned on indoor walks (hololens-000) and outdoor driving (kitti00)."""

    seed: int = 0  # seeds RANSAC, k-means and the mapper: same input + same seed = same map
    num_threads: int = -1  # -1 = all cores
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
    init_min_inliers: int = 100  # an initial pair needs at least this many verified inliers
    init_good_angle_deg: float = 16.0  # triangulation angle at which a pair scores fully (COLMAP's init_min_tri_angle)
    init_min_angle_deg: float = 3.0  # pairs under this angle are never used to start a fragment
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


@dataclass
class PairStat:
    """A geometrically verified pair from the database."""

    image_id1: int
    image_id2: int
    name1: str
    name2: str
    inliers: np.ndarray  # (n, 2) keypoint indices
    config: int  # pycolmap.TwoViewGeometryConfiguration
    tri_angle_deg: float  # median triangulation angle of the verified relative pose (-1: none)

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
        stats[(id1, id2)] = PairStat(id1, id2, names[id1], names[id2], inliers, int(geometry.config), -1.0)
    return stats


def measure_triangulation_angles(stats: dict[tuple[int, int], PairStat], database_path: Path,
                                 camera: CameraModel, min_inliers: int) -> None:
    """Median triangulation angle (degrees) of each general pair with ``min_inliers``, from its relative pose.

    COLMAP does not store the angle in the database, so it is measured here with OpenCV's essential
    matrix + cheirality check on the verified inliers (the camera's intrinsics; a guess when uncalibrated).
    """
    import cv2  # only this measurement needs OpenCV

    K = camera.opencv_K()
    candidates = [p for p in stats.values() if p.config in (CALIBRATED, UNCALIBRATED) and p.num_inliers >= min_inliers]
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
        ordered = sorted(self.names)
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

    def to_dict(self) -> dict:
        data = asdict(self)
        data["unregistered"] = [asdict(u) for u in self.unregistered]
        return data

    def longest_gap(self, names: list[str]) -> int:
        return longest_missing_run(names, {u.name for u in self.unregistered})


def _pipeline_options(options: SfmOptions, refine_intrinsics: bool) -> pycolmap.IncrementalPipelineOptions:
    pipeline = pycolmap.IncrementalPipelineOptions()
    pipeline.multiple_models = False
    pipeline.min_model_size = options.min_fragment_frames
    pipeline.num_threads = options.num_threads
    pipeline.random_seed = options.seed
    pipeline.mapper.random_seed = options.seed
    pipeline.triangulation.random_seed = options.seed
    pipeline.min_num_matches = options.min_pair_inliers
    pipeline.ba_refine_focal_length = refine_intrinsics
    pipeline.ba_refine_extra_params = refine_intrinsics
    pipeline.ba_refine_principal_point = False
    pipeline.mapper.abs_pose_refine_focal_length = refine_intrinsics
    pipeline.mapper.abs_pose_refine_extra_params = refine_intrinsics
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
        if pair.tri_angle_deg < options.init_min_angle_deg:
            continue
        score = pair.num_inliers * min(pair.tri_angle_deg / options.init_good_angle_deg, 1.0)
        if score > best_score or (score == best_score and best is not None and key < (best.image_id1, best.image_id2)):
            best, best_score = pair, score
    return best


def _map_fragment(database_path: Path, image_dir: Path, work_dir: Path, pair: PairStat, image_names: list[str],
                  options: SfmOptions, refine_intrinsics: bool, on_image: Callable[[], None],
                  log_path: Path | None) -> pycolmap.Reconstruction | None:
    pipeline = _pipeline_options(options, refine_intrinsics)
    pipeline.init_image_id1 = pair.image_id1
    pipeline.init_image_id2 = pair.image_id2
    # The pair was screened here (general geometry, parallax), so COLMAP's own screening is relaxed: its
    # forward-motion test rejects exactly the pairs a walk or a drive offers, and a refused pair must fail
    # once, not be retried (with a fixed pair COLMAP otherwise loops init_num_trials x max_num_models times).
    pipeline.mapper.init_min_tri_angle = min(options.init_good_angle_deg, 0.5 * pair.tri_angle_deg)
    pipeline.mapper.init_max_forward_motion = 1.0
    pipeline.init_num_trials = 1
    pipeline.max_num_models = 1
    pipeline.image_names = image_names
    if work_dir.exists():
        shutil.rmtree(work_dir)
    work_dir.mkdir(parents=True)
    with native_log_to(log_path):
        models = pycolmap.incremental_mapping(database_path, image_dir, work_dir, pipeline,
                                              next_image_callback=on_image)
    if not models:
        return None
    return max(models.values(), key=lambda r: r.num_reg_images())


def _offered_names(names: list[str], registered: set[str], margin: int) -> list[str]:
    """Unregistered frames plus up to ``margin`` registered frames on each side of each unregistered run."""
    keep = set()
    for i, name in enumerate(names):
        if name not in registered:
            keep.update(names[max(0, i - margin):i + margin + 1])
    return [n for n in names if n in keep]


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
    with Stage("mapping", len(names), quiet=not progress) as stage:
        for attempt in range(options.max_fragments):
            allowed = {n for n in names if n not in registered}
            pair = choose_initial_pair(stats, allowed, options, tried)
            if pair is None:
                break
            tried.add((pair.image_id1, pair.image_id2))
            offered = _offered_names(names, registered, options.bridge_margin)
            counter = {"n": 0, "before": len(registered)}

            def on_image(counter=counter) -> None:  # called by pycolmap after each registered frame
                counter["n"] += 1
                stage.set(counter["before"] + counter["n"])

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
    if not fragments:
        raise ReconstructionError(_no_model_message(database_path, names, stats, options))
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


def _no_model_message(database_path: Path, names: list[str], stats: dict, options: SfmOptions) -> str:
    with native_log_to(None):
        keypoints = read_keypoints(database_path, names)
    features = [len(k) for k in keypoints]
    inliers = [p.num_inliers for p in stats.values()]
    general = [p for p in stats.values() if p.config in (CALIBRATED, UNCALIBRATED)]
    return (f"no model: none of the {len(stats)} verified pairs can start a reconstruction. "
            f"{len(names)} frames, median {int(np.median(features)) if features else 0} SIFT features per frame; "
            f"{len(general)} pairs with general (non-planar, non-rotation) geometry; "
            f"most inliers in a pair: {max(inliers) if inliers else 0} (needs {options.init_min_inliers}) and "
            f"widest triangulation angle {max((p.tri_angle_deg for p in general), default=0):.1f} deg "
            f"(needs {options.init_min_angle_deg}). Check the calibration, and that the camera moves "
            "(not only turns) and sees textured surfaces.")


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
    keypoints = dict(zip(names, (len(k) for k in read_keypoints(database_path, names))))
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
        with native_log_to(None):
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
    names = sorted(image.name for image in reconstruction.images.values())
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
