"""Localization against a prebuilt map: what a robot runs with the map file and a camera.

    localizer = Localizer.from_map("out/site/map.lmap")          # the landmark map (the product)
    result = localizer.localize(gray_or_bgr_image, name="q.jpg")  # LocalizationResult

Landmark-guided (default):

1. the robot's live detector runs on the query (its landmark boxes, paper 3.1);
2. query SIFT features (on the image shrunk by ``query_scales[0]``, coarse to fine: a finer pass only for a query the
   coarser could not localize) are matched (faiss inverted lists, ratio test) to the points of the map's landmarks;
3. landmarks are recognised by their votes: matches that land on a landmark's points, counted twice when the
   query keypoint lies inside one of the detector's boxes whose patch resembles the landmark's stored patches
   (HSV-histogram intersection + NCC, paper 3.2: the same object found again by the same detector);
4. the pose is estimated with pycolmap's LO-RANSAC PnP + refinement on the matches of the recognised landmarks;
5. it is accepted only when the inliers are enough AND come from at least ``min_landmarks`` distinct
   landmarks (or one holding ``single_landmark_min_inliers``, seen from where the map saw it) that all lie in front
   of the camera: a consistent view of landmarks, not a patch of repeated texture;
6. and, when the map holds the ground, only when the camera sits at the height above it that the map's keyframes
   had (the robot's camera does not fly nor sink into the floor), moved by ``height_offset`` for a query camera
   mounted higher or lower than the survey's (metric maps only; ``height_check=False`` turns it off). Otherwise
   the query is "not localized", with the reason; a pose is never guessed.
7. A query refused by 4-6 whose PnP still found ``guided_seed_inliers`` gets a second chance: every map point is
   projected with that first pose and matched to the query features near it (guided matching), and 4-6 judge
   the new matches with the same checks.

``Localizer.from_full_model`` is the plain point-map baseline: every SfM point with every descriptor of its
track, the same matcher and PnP, accepted on inliers alone (no landmarks), without guided matching unless
its options ask for it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial import cKDTree

from export.buildfiles import build_output
from landmarks.detector import LandmarkDetector
from landmarks.options import DetectorOptions
from landmarks.labeling import inside
from landmarks.patches import (crop, decode_png, histogram_intersection, hsv_histogram, ncc_vector,
                               patch_distance)
from landmarks.changes import ChangeOptions
from landmarks.types import CHANGE_GONE, CHANGE_MOVED, Keyframe, LandmarkChange, LandmarkMap, MapCamera
from mapper import sfm
from mapper.errors import InputError
from mapper.outdir import read_manifest_tool
from mapper.inputs import MAX_IMAGE_PIXELS


RESULTS_SIGNATURE = b'{"image": '  # how every line of a results file starts (LocalizationResult.to_record)


@dataclass(kw_only=True)
class LocalizeOptions:
    """Localization. Every threshold is in pixels or counts, so it works on metric and unscaled maps."""

    ratio: float = 0.8  # Lowe's ratio test on the two nearest map descriptors (1.0 turns it off)
    # Nearest map descriptors: "ivf" (faiss inverted lists: the map's descriptors in sqrt(count) k-means cells, a
    # query descriptor compared with those of the ivf_probes nearest cells) or "flann" (OpenCV's randomized
    # kd-trees, flann_checks leaves). On hololens-000 mod5 (11,663 descriptors, one core) ivf with 8 of 128 cells
    # found the exact nearest neighbour of 94 % of the query descriptors in 9.5 ms a query, flann with 64 checks
    # of 65 % in 19.5 ms (its kd-trees are poor in 128 dimensions); 16 probes: 98 % in 20 ms.
    matcher: str = "ivf"
    ivf_probes: int = 8  # cells searched per query descriptor (more = slower, more exact)
    flann_checks: int = 64  # FLANN kd-tree leaves visited per query descriptor (more = slower, more exact)
    max_features: int = 4096  # SIFT features per query
    # SIFT passes, coarse to fine: the query resized by each factor in turn until one pass localizes it (SIFT's
    # cost goes with the pixels: 540x360 at 0.6 costs 26 ms of one core, at 1.0 62 ms). hololens-000 mod5: 53 of 60
    # localized at 0.6 (median error 5.9 cm, as at 1.0), 2 more at 1.0, the same 55 as 1.0 alone; median 41 ms
    # against 94. A last pass at 2.0 (the map's own upsampled octave) localized 58 of 60, but a query that fails
    # everywhere then costs ~400 ms (hololens-000 return: median 329 ms): not the default for a live robot.
    query_scales: tuple[float, ...] = (0.6, 1.0)
    sift_peak_threshold: float = 0.002  # SIFT contrast threshold for queries (the map used the same)
    pnp_max_error_px: float = 8.0  # RANSAC inlier threshold of the PnP
    min_inliers: int = 20  # PnP inliers needed to accept a pose
    min_inlier_ratio: float = 0.4  # inliers / matches used needed to accept a pose
    min_landmarks: int = 2  # distinct landmarks the inliers must come from (landmark map only; 0 turns it off) ...
    single_landmark_min_inliers: int = 20  # ... unless one landmark alone holds this many inliers AND the query
    # sees it from no farther than lone_landmark_max_range x the farthest keyframe that saw it: PnP on one
    # landmark seen from afar can take a mirrored solution (hololens-000 "return": 1.6 m off, 36 inliers on
    # the poster from 3.5 m where the map saw it from at most 2.4 m). It was 30 before the height check below
    # existed; with it, 20 localized return 13 -> 16 of 47 and mod5 58 -> 59 of 60, with no gross error.
    lone_landmark_max_range: float = 1.25
    # The same range where the height check guards the pose (a map with a ground, height_check on): the mirrored
    # pose above (3.5 / 2.4 = 1.46 x the range) sat 0.82 m above the floor, which the height check refuses. Chosen
    # on mod5: 1.5 localized 59/60 (98.3 %) against 58/60 at 1.25, 0 gross errors; return (not tuned on) 20/47
    # against 18/47, 0 gross.
    lone_landmark_max_range_height_checked: float = 1.5
    # Maps with a ground landmark: the camera's height above the floor must lie within the keyframes' heights
    # widened by this share of their median height on each side (hololens-000: 1.55-1.70 m widened by 0.24 m).
    # It is what catches the mirrored lone-landmark solution above (0.82 m above the floor). 0 turns it off.
    height_tolerance: float = 0.15
    # The query camera's height minus the survey camera's, in metres (a robot's camera at 0.5 m on a map a person
    # walked with the camera at 1.6 m: -1.1); the height check expects the keyframes' heights moved by it. Metric
    # maps only (built with --align-to): on an unscaled map a non-zero offset is refused. 0: the survey's height.
    height_offset: float = 0.0
    height_check: bool = True  # False (--no-height-check) accepts a pose at any height above the ground
    # Guided matching: the first pose projects every map point into the query, and each is matched to the query
    # features within guided_radius_px (descriptor distance under guided_max_distance, ratio test among those
    # features only); PnP then runs again on all matches and the checks above judge the result. Matches the
    # global ratio test dropped (a look-alike elsewhere in the map was almost as close) come back where the geometry
    # says they must be. Tried when the first pose has guided_seed_inliers; 0 px turns it off.
    guided_radius_px: float = 8.0
    guided_seed_inliers: int = 12
    guided_neighbours: int = 6  # query features looked at around each projected point
    guided_ratio: float = 0.8
    guided_max_distance: float = 250.0  # L2 between uint8 SIFT descriptors (they have norm 512)
    min_inliers_per_landmark: int = 5  # inliers that make a landmark "seen" in the query
    min_votes: int = 2  # matches a landmark needs to be a recognition candidate (stray single matches are dropped)
    max_candidate_landmarks: int = 30  # landmarks (by votes) whose matches go into the PnP
    box_vote_weight: float = 2.0  # a match inside a detector box whose patch resembles its landmark counts this much
    # A query box resembles a landmark when it passes the paper's patch test (section 3.2, as the build combines
    # views) with one of the landmark's stored patches: HSV-histogram intersection >= patch_histogram_min and
    # NCC (grey, patch_ncc_size square) >= patch_ncc_min. Grey queries have no colour: any box then counts.
    patch_histogram_min: float = 0.3
    patch_ncc_min: float = 0.4
    patch_ncc_size: int = 32
    min_image_std: float = 2.0  # grey-level standard deviation under which an image is "blank" (black, white)
    seed: int = 0  # RANSAC seed
    # Landmarks the map's last walk judged "gone", and the old place of a "moved" pair (map file 1.5,
    # landmark_changes), are left out: their points describe what is no longer there. True (--keep-gone) matches
    # them like every other landmark.
    keep_gone: bool = False


@dataclass
class LocalizationResult:
    image: str
    localized: bool
    world_from_cam: np.ndarray | None  # (4, 4) in the map's frame, or None
    landmarks: list[int] = field(default_factory=list)  # ids recognised (with >= min_inliers_per_landmark)
    nearest_keyframe: str | None = None
    inliers: int = 0
    matches: int = 0
    time_ms: float = 0.0
    reason: str | None = None  # why not localized
    walk: str | None = None  # the label of nearest_keyframe's walk (map file 1.4; an older map: its one walk)

    def to_record(self) -> dict:
        return {"image": self.image, "localized": self.localized,
                "world_from_cam": None if self.world_from_cam is None
                else [float(v) for v in self.world_from_cam.reshape(-1)],
                "landmarks": [int(i) for i in self.landmarks], "nearest_keyframe": self.nearest_keyframe,
                "walk": self.walk, "inliers": int(self.inliers), "matches": int(self.matches), "time_ms": round(self.time_ms, 2),
                "reason": self.reason}


@dataclass
class GroundReference:
    """The map's floor plane and the heights above it that the map's keyframes had."""

    landmark_id: int
    point: np.ndarray  # (3,) on the floor
    normal: np.ndarray  # (3,) unit, up
    keyframe_heights: np.ndarray  # (K,) map units

    @classmethod
    def from_landmark_map(cls, landmark_map: LandmarkMap) -> "GroundReference | None":
        ground = landmark_map.ground
        if ground is None or ground.normal is None or not landmark_map.keyframes:
            return None
        normal = np.asarray(ground.normal, dtype=np.float64)
        centres = np.array([k.world_from_cam[:3, 3] for k in landmark_map.keyframes])
        return cls(landmark_id=ground.landmark_id, point=np.asarray(ground.center, dtype=np.float64), normal=normal,
                   keyframe_heights=(centres - ground.center) @ normal)

    def height(self, world_from_cam: np.ndarray) -> float:
        return float((world_from_cam[:3, 3] - self.point) @ self.normal)

    def implausible(self, world_from_cam: np.ndarray, tolerance: float, offset: float = 0.0) -> str | None:
        """Why the camera's height is not one the map's keyframes had, moved by ``offset`` (the query camera's
        height minus the survey camera's, map units), widened by ``tolerance`` x their median height on each side
        (None when it is)."""
        low, high = float(self.keyframe_heights.min()), float(self.keyframe_heights.max())
        margin = tolerance * abs(float(np.median(self.keyframe_heights)))
        height = self.height(world_from_cam)
        if low + offset - margin <= height <= high + offset + margin:
            return None
        if offset:
            return (f"camera would be {height:.2f} above the ground; expected {low + offset:.2f}-{high + offset:.2f} "
                    f"(+-{margin:.2f}): the map's keyframes were {low:.2f}-{high:.2f}, height offset {offset:+.2f}")
        return (f"camera would be {height:.2f} above the ground; the map's keyframes were {low:.2f}-{high:.2f} "
                f"(+-{margin:.2f} allowed; a camera at another height: --height-offset or --no-height-check)")


class Localizer:
    """Localize single images against one map (landmark points, or every SfM point for the baseline)."""

    def __init__(self, *, point_xyz: np.ndarray, descriptors: np.ndarray, descriptor_point: np.ndarray,
                 point_landmark: np.ndarray | None, keyframes: list[Keyframe], camera: MapCamera,
                 options: LocalizeOptions | None = None, detector_options: DetectorOptions | None = None,
                 kind: str = "landmarks", landmark_range: dict[int, tuple[np.ndarray, float]] | None = None,
                 ground: GroundReference | None = None,
                 landmark_patches: dict[int, tuple[np.ndarray, np.ndarray]] | None = None,
                 units: str | None = None, keyframe_walks: list[str | None] | None = None) -> None:
        self.options = options or LocalizeOptions()
        scales = self.options.query_scales
        if not scales or not all(math.isfinite(v) and 0.05 <= v <= 4 for v in scales):
            raise InputError(f"query scales {', '.join(map(str, scales)) or '(none)'}: give one or more factors "
                             "between 0.05 and 4 (the query image resized for SIFT), e.g. 0.6,1.0")
        check_height_options(self.options, units)  # units: the map's ("metres", "unscaled"); None = not known
        self.kind = kind
        self.camera = camera
        self.point_xyz = np.asarray(point_xyz, dtype=np.float64)
        self.descriptor_point = np.asarray(descriptor_point, dtype=np.int64)
        self.point_landmark = point_landmark  # (N,) landmark id per point, or None (full baseline)
        self.landmark_range = landmark_range or {}  # landmark id -> (centre, farthest distance the map saw it from)
        self.ground = ground  # the floor and the keyframes' heights above it (None: the map has no ground)
        # landmark id -> (HSV histograms (P, B), NCC vectors (P, size^2)) of its stored patches
        self.landmark_patches = landmark_patches or {}
        self.keyframes = keyframes
        # the walk label of each keyframe (what a result names); None when not known
        self.keyframe_walks = list(keyframe_walks) if keyframe_walks is not None else [None] * len(keyframes)
        self._keyframe_centres = np.array([k.world_from_cam[:3, 3] for k in keyframes]).reshape(-1, 3)
        self._keyframe_axes = np.array([k.world_from_cam[:3, 2] for k in keyframes]).reshape(-1, 3)
        if len(descriptors) < 2:
            raise InputError(f"the map holds {len(descriptors)} descriptors: nothing to localize against")
        self._descriptors = np.asarray(descriptors, dtype=np.uint8)  # uint8: a quarter of the float copy FLANN holds
        # Each point's descriptor rows, for guided matching: rows _point_rows[start:start + count].
        self._point_rows = np.argsort(self.descriptor_point, kind="stable")
        self._point_row_count = np.bincount(self.descriptor_point, minlength=len(self.point_xyz))
        self._point_row_start = np.cumsum(self._point_row_count) - self._point_row_count
        self._matcher = DescriptorIndex(self._descriptors, self.options)
        multiple = len(self.descriptor_point) > len(np.unique(self.descriptor_point))
        self._neighbours = 6 if multiple else 2  # enough to find another point's descriptor behind a track
        self._features = sfm.QueryFeatureExtractor(max_num_features=self.options.max_features,
                                                   peak_threshold=self.options.sift_peak_threshold)
        self._detector_options = detector_options or DetectorOptions()

    def set_camera(self, camera) -> None:
        """Use another query camera (a mapper.camera.CameraModel or a MapCamera)."""
        if not isinstance(camera, MapCamera):
            camera = MapCamera(camera_id=1, model=camera.model, width=camera.width, height=camera.height,
                               params=np.asarray(camera.params, dtype=np.float64))
        self.camera = camera

    # ---------------------------------------------------------------------------------------- constructors

    @classmethod
    def from_landmark_map(cls, landmark_map: LandmarkMap, options: LocalizeOptions | None = None,
                          camera: MapCamera | None = None, *, detector_options: DetectorOptions | None = None,
                          map_options: bool = True) -> "Localizer":
        """The query detector, SIFT and patch test repeat the options the map was built with (its
        ``build_options``; mapper.map_options): ``detector_options``, or an ``options`` field set to other than its
        default, overrides them; ``map_options=False`` takes the options as given. A map that records none (before
        schema 1.3) falls back to the defaults with one warning line."""
        from mapper.map_options import query_options_from_map

        if not landmark_map.points:
            raise InputError("the map holds no landmark points: rebuild it, or localize --against full")
        if not (options or LocalizeOptions()).keep_gone:
            landmark_map = without_gone_landmarks(landmark_map)
            if not landmark_map.points:
                raise InputError("every landmark point of the map belongs to a landmark its last walk judged gone: "
                                 "localize --keep-gone to use them anyway, or --against full")
        options, detector_options = query_options_from_map(landmark_map.build_options, options or LocalizeOptions(),
                                                           detector_options, map_options)
        xyz = np.array([p.xyz for p in landmark_map.points])
        # Every stored descriptor of a point (its representative and the extra viewpoints) points to it.
        descriptors = np.concatenate([np.vstack([p.descriptor[None], p.extra_descriptors]) for p in landmark_map.points]
                                     ).astype(np.uint8)
        owners = np.repeat(np.arange(len(xyz)), [1 + len(p.extra_descriptors) for p in landmark_map.points])
        point_landmark = np.array([p.landmark_id for p in landmark_map.points], dtype=np.int64)
        label_of = {w.walk_id: w.label for w in landmark_map.walks_or_implicit()}
        return cls(point_xyz=xyz, descriptors=descriptors, descriptor_point=owners, point_landmark=point_landmark,
                   keyframes=landmark_map.keyframes, camera=camera or landmark_map.cameras[0], options=options,
                   kind="landmarks", landmark_range=landmark_ranges(landmark_map),
                   ground=GroundReference.from_landmark_map(landmark_map), units=landmark_map.units,
                   landmark_patches=landmark_patch_vectors(landmark_map, options.patch_ncc_size),
                   detector_options=detector_options,
                   keyframe_walks=[label_of.get(k.walk_id) for k in landmark_map.keyframes])

    @classmethod
    def from_map(cls, map_path: str | Path, options: LocalizeOptions | None = None,
                 camera: MapCamera | None = None, *, detector_options: DetectorOptions | None = None,
                 map_options: bool = True) -> "Localizer":
        from export.topomap import read_map

        return cls.from_landmark_map(read_map(map_path), options, camera, detector_options=detector_options,
                                     map_options=map_options)

    @classmethod
    def from_full_model(cls, build_dir: str | Path, options: LocalizeOptions | None = None,
                        camera: MapCamera | None = None) -> "Localizer":
        """The plain baseline: OUT/sparse + OUT/database.db of a build, every point and descriptor.

        Without ``options`` guided matching is off: the plain point-map localization the landmark map is
        compared with (pass options to run the baseline with it)."""
        build_dir = Path(build_dir)
        database = build_output(build_dir, read_manifest_tool(build_dir), "database")  # walks/LABEL/database.db
        if not (build_dir / "sparse").is_dir() or not database.is_file():
            raise InputError(f"--against full needs the build folder's sparse/ and its COLMAP database "
                             f"({database.relative_to(build_dir)}) beside the map; {build_dir} has not both")
        index = sfm.full_point_index(build_dir / "sparse", database)
        walk_of = walks_by_keyframe_name(build_dir / "map.lmap")
        return cls(point_xyz=index.xyz, descriptors=index.descriptors, descriptor_point=index.descriptor_point,
                   point_landmark=None, keyframes=index.keyframes, camera=camera or index.camera,
                   options=options or LocalizeOptions(guided_radius_px=0.0), kind="full",
                   keyframe_walks=[walk_of.get(k.name) for k in index.keyframes])

    # ---------------------------------------------------------------------------------------- localize

    def localize(self, image: np.ndarray, name: str = "") -> LocalizationResult:
        start = time.perf_counter()
        result = self._localize(image, name)
        result.time_ms = 1000.0 * (time.perf_counter() - start)
        return result

    def track(self, image: np.ndarray, name: str = "") -> LocalizationResult:
        """Localize the next frame of a stream, in recording order (mapper.sequence): tracked from the frames before
        it, the single-image path only at the start, when tracking is lost and every ``recheck`` frames. The result
        also says its ``method`` and why tracking was dropped; ``start_sequence`` begins a new stream."""
        if getattr(self, "_sequence", None) is None:
            self.start_sequence()
        return self._sequence.track(image, name)

    def lose_track(self) -> None:
        """A frame of the stream is missing (unreadable): the next one is localized globally, not tracked from a
        frame that is no longer the previous one."""
        if getattr(self, "_sequence", None) is not None:
            self._sequence.reset()

    def start_sequence(self, options=None) -> None:
        """Begin a new stream for :meth:`track` (``options``: a mapper.sequence.SequenceOptions)."""
        from mapper.sequence import SequenceTracker

        self._sequence = SequenceTracker(self, options)

    def _fail(self, name: str, reason: str, **figures) -> LocalizationResult:
        return LocalizationResult(image=name, localized=False, world_from_cam=None, reason=reason, **figures)

    def _localize(self, image: np.ndarray, name: str) -> LocalizationResult:
        o = self.options
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        colour = image if image.ndim == 3 else None
        height, width = gray.shape
        if (width, height) != (self.camera.width, self.camera.height):
            return self._fail(name, f"image is {width}x{height} but the camera is {self.camera.width}x"
                                    f"{self.camera.height}: give the query camera's calibration")
        if float(gray.std()) < o.min_image_std:
            return self._fail(name, f"blank image (grey-level std {gray.std():.1f})")
        boxes = _QueryBoxes(self, gray, colour)  # the detector runs once, whatever the number of passes
        result = None
        # Coarse to fine: a pass on SIFT of a smaller image (most queries end here), a finer one only for a query
        # the coarser could not localize. Every pass is judged by the same checks.
        for scale in o.query_scales:
            result = self._localize_features(name, boxes, *self.query_features(gray, scale))
            if result.localized:
                break
        return result

    def _localize_features(self, name: str, boxes: "_QueryBoxes", keypoints: np.ndarray,
                           descriptors: np.ndarray) -> LocalizationResult:
        """Matching, recognition, PnP and the checks on one set of query features (keypoints in full-image pixels)."""
        o = self.options
        if len(keypoints) < o.min_inliers:
            return self._fail(name, f"too few features ({len(keypoints)} < {o.min_inliers})")
        query_idx_a, point_idx_a = self._match(descriptors)
        guided = o.guided_radius_px > 0
        needed = min(o.min_inliers, o.guided_seed_inliers) if guided else o.min_inliers  # for a first pose
        if len(query_idx_a) < needed:
            return self._fail(name, f"too few matches with the map ({len(query_idx_a)} < {needed})",
                              matches=len(query_idx_a))
        if self.point_landmark is not None:
            keep, candidates = self._recognise(boxes, keypoints[query_idx_a], self.point_landmark[point_idx_a])
            query_idx_a, point_idx_a = query_idx_a[keep], point_idx_a[keep]
            if len(query_idx_a) < needed:
                return self._fail(name, f"too few matches on recognised landmarks ({len(query_idx_a)} on "
                                        f"{len(candidates)} candidates)", matches=len(query_idx_a))
        result, pose = self._judge(name, keypoints, query_idx_a, point_idx_a)
        # A second chance for a query the first pass could not localize: guided matching around its first pose.
        if not result.localized and guided and pose is not None and pose.num_inliers >= o.guided_seed_inliers:
            query_idx_a, point_idx_a = self._add_guided_matches(keypoints, descriptors, pose.cam_from_world,
                                                                query_idx_a, point_idx_a)
            result, _ = self._judge(name, keypoints, query_idx_a, point_idx_a)
            if not result.localized:
                result.reason = f"after guided matching: {result.reason}"
        return result

    def query_features(self, gray: np.ndarray, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """SIFT of a grey query on the image resized by ``scale``: keypoints (n, 2) in the full image's OpenCV
        pixels, descriptors (n, 128) uint8."""
        if scale == 1.0:
            return self._features.extract(gray)
        height, width = gray.shape
        small = cv2.resize(gray, (max(1, round(width * scale)), max(1, round(height * scale))),
                           interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
        keypoints, descriptors = self._features.extract(small)
        # Pixel centres: x_small + 0.5 = (x + 0.5) * small_width / width (OpenCV's resize geometry).
        factors = np.array([small.shape[1] / width, small.shape[0] / height])
        return (keypoints + 0.5) / factors - 0.5, descriptors

    def _match(self, descriptors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(query feature, map point) matches: the nearest map descriptor, kept when the ratio test passes against
        the nearest descriptor of ANOTHER point (several descriptors of one point, its track, must not veto each
        other); one match per map point, the first query feature's."""
        distances, rows = self._matcher.search(descriptors, self._neighbours)
        found = rows >= 0
        owners = np.where(found, self.descriptor_point[np.maximum(rows, 0)], -1)
        best_point = owners[:, 0]
        other = found & (owners != best_point[:, None])
        second = np.where(other, distances, np.inf).min(axis=1)
        keep = found[:, 0] & (distances[:, 0] < self.options.ratio * second)  # no other point: second is inf
        query_idx = np.flatnonzero(keep)
        point_idx = best_point[query_idx]
        _, unique = np.unique(point_idx, return_index=True)
        unique = np.sort(unique)
        return query_idx[unique].astype(np.int64), point_idx[unique].astype(np.int64)

    def _judge(self, name: str, keypoints: np.ndarray, query_idx: np.ndarray, point_idx: np.ndarray
               ) -> tuple[LocalizationResult, "sfm.AbsolutePose | None"]:
        """PnP on the matches and the acceptance checks: the result, and the PnP pose even when refused."""
        o = self.options
        pose = sfm.estimate_absolute_pose(keypoints[query_idx], self.point_xyz[point_idx], self.camera,
                                          o.pnp_max_error_px, o.seed)
        matches = len(query_idx)
        if pose is None:
            return self._fail(name, "no pose: PnP RANSAC found no consistent solution", matches=matches), None
        inliers = pose.num_inliers

        def refuse(reason: str, landmarks: list[int] | None = None):
            return self._fail(name, reason, inliers=inliers, matches=matches, landmarks=landmarks or []), pose

        if inliers < o.min_inliers:
            return refuse(f"too few PnP inliers ({inliers} < {o.min_inliers})")
        if inliers < o.min_inlier_ratio * matches:
            return refuse(f"inlier ratio {inliers / matches:.2f} < {o.min_inlier_ratio}")
        world_from_cam = pose.world_from_cam()
        if self.ground is not None and o.height_check and o.height_tolerance > 0:
            problem = self.ground.implausible(world_from_cam, o.height_tolerance, o.height_offset)
            if problem:
                return refuse(problem)
        seen: list[int] = []
        if self.point_landmark is not None:
            inlier_landmarks = self.point_landmark[point_idx[pose.inliers]]
            ids, counts = np.unique(inlier_landmarks, return_counts=True)
            seen = [int(i) for i, c in zip(ids, counts) if c >= o.min_inliers_per_landmark]
            # The ground has no "seen from" range: the height check above is its plausibility test.
            lone_trusted = (len(seen) == 1 and inliers >= o.single_landmark_min_inliers
                            and (self._is_ground(seen[0]) or self._within_seen_range(seen[0], world_from_cam)))
            if len(seen) < o.min_landmarks and not lone_trusted:
                return refuse(f"inliers on {len(seen)} landmark(s) with >= {o.min_inliers_per_landmark} "
                              f"inliers; {o.min_landmarks} needed for a consistent view (or one with "
                              f">= {o.single_landmark_min_inliers} seen from where the map saw it)", seen)
            problem = self._landmarks_inconsistent(seen, pose.cam_from_world)
            if problem:
                return refuse(problem, seen)
        nearest = self._nearest_keyframe_index(world_from_cam)
        return LocalizationResult(image=name, localized=True, world_from_cam=world_from_cam, landmarks=seen,
                                  nearest_keyframe=None if nearest is None else self.keyframes[nearest].name,
                                  walk=None if nearest is None else self.keyframe_walks[nearest], inliers=inliers,
                                  matches=matches), pose

    def _add_guided_matches(self, keypoints: np.ndarray, descriptors: np.ndarray, cam_from_world: np.ndarray,
                            query_idx: np.ndarray, point_idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The matches plus those found by projecting every map point with ``cam_from_world`` (one per feature
        and per point; a guided match replaces a first-pass match of the same feature or point)."""
        o = self.options
        points_cam = self.point_xyz @ cam_from_world[:, :3].T + cam_from_world[:, 3]
        front = np.flatnonzero(points_cam[:, 2] > 1e-6)
        xy = sfm.project_to_image(points_cam[front], self.camera)
        in_image = inside(xy, (0, 0, self.camera.width, self.camera.height))
        visible, xy = front[in_image], xy[in_image]
        if not len(visible):
            return query_idx, point_idx
        k = min(o.guided_neighbours, len(keypoints))
        _, near = cKDTree(keypoints).query(xy, k=k, distance_upper_bound=o.guided_radius_px)
        near = near.reshape(len(visible), k)
        valid = (near < len(keypoints)) & (self._point_row_count[visible] > 0)[:, None]
        pair_point, pair_feature = np.repeat(visible, k)[valid.ravel()], near[valid]
        distance = np.full(near.shape, np.inf)
        distance[valid] = self._descriptor_distances(pair_point, descriptors[pair_feature])
        order = np.argsort(distance, axis=1)
        best = np.take_along_axis(distance, order[:, :1], axis=1)[:, 0]
        second = np.take_along_axis(distance, order[:, 1:2], axis=1)[:, 0] if k > 1 else np.full(len(best), np.inf)
        good = (best < o.guided_max_distance) & (best < o.guided_ratio * second)
        new_point = visible[good]
        new_feature = np.take_along_axis(near, order[:, :1], axis=1)[good, 0]
        by_distance = np.argsort(best[good], kind="stable")
        new_point, new_feature = new_point[by_distance], new_feature[by_distance]
        _, first = np.unique(new_feature, return_index=True)  # one point per feature: the closest descriptor
        new_point, new_feature = new_point[first], new_feature[first]
        old = ~np.isin(query_idx, new_feature) & ~np.isin(point_idx, new_point)
        return (np.concatenate([new_feature, query_idx[old]]).astype(np.int64),
                np.concatenate([new_point, point_idx[old]]).astype(np.int64))

    def _descriptor_distances(self, pair_point: np.ndarray, pair_descriptors: np.ndarray) -> np.ndarray:
        """Per (map point, query descriptor) pair: the smallest L2 distance over the point's stored descriptors
        (each pair's point must have at least one)."""
        rows_per_pair = self._point_row_count[pair_point]
        rows = self._point_rows[np.repeat(self._point_row_start[pair_point], rows_per_pair) + _ranges(rows_per_pair)]
        row_distance = np.linalg.norm(self._descriptors[rows].astype(np.float32)
                                      - np.repeat(pair_descriptors, rows_per_pair, axis=0).astype(np.float32), axis=1)
        return np.minimum.reduceat(row_distance, np.cumsum(rows_per_pair) - rows_per_pair)

    def _recognise(self, boxes: "_QueryBoxes", query_xy: np.ndarray, match_landmark: np.ndarray):
        """Votes per landmark (box-weighted); keep the matches of the best ``max_candidate_landmarks``.

        A match counts ``box_vote_weight`` when its keypoint lies in a detector box whose patch resembles the
        landmark it votes for (the same object found again by the same detector, and it looks the same)."""
        o = self.options
        weights = np.ones(len(query_xy))
        for number, box in enumerate(boxes.boxes()):
            in_box = inside(query_xy, box)
            if boxes.colour is not None and in_box.any():
                in_box &= np.isin(match_landmark, boxes.resembling(number))
            weights[in_box] = o.box_vote_weight
        ids, inverse = np.unique(match_landmark, return_inverse=True)
        votes = np.bincount(inverse, weights=weights)
        counts = np.bincount(inverse)
        order = np.argsort(-votes, kind="stable")
        candidates = [ids[i] for i in order[:o.max_candidate_landmarks] if counts[i] >= o.min_votes]
        return np.isin(match_landmark, candidates), candidates

    def _landmarks_resembling(self, patch: np.ndarray) -> list[int]:
        """Landmarks with a stored patch that passes the paper's patch test against this query patch."""
        o = self.options
        histogram, vector = hsv_histogram(patch), ncc_vector(patch, o.patch_ncc_size)

        def alike(stored_histogram: np.ndarray, stored_vector: np.ndarray) -> bool:
            return np.isfinite(patch_distance(histogram_intersection(stored_histogram, histogram),
                                              float(stored_vector @ vector), o.patch_histogram_min, o.patch_ncc_min))

        return [landmark_id for landmark_id, (histograms, vectors) in self.landmark_patches.items()
                if any(alike(h, v) for h, v in zip(histograms, vectors))]

    def _is_ground(self, landmark_id: int) -> bool:
        return self.ground is not None and landmark_id == self.ground.landmark_id

    def _within_seen_range(self, landmark_id: int, world_from_cam: np.ndarray) -> bool:
        """The query is no farther from the landmark than lone_landmark_max_range x the map's farthest view
        (lone_landmark_max_range_height_checked where the height check has judged the pose)."""
        seen_from = self.landmark_range.get(landmark_id)
        if seen_from is None:
            return False
        centre, farthest = seen_from
        o = self.options
        height_checked = self.ground is not None and o.height_check and o.height_tolerance > 0
        factor = o.lone_landmark_max_range_height_checked if height_checked else o.lone_landmark_max_range
        return float(np.linalg.norm(world_from_cam[:3, 3] - centre)) <= factor * farthest

    def _landmarks_inconsistent(self, landmark_ids: list[int], cam_from_world: np.ndarray) -> str | None:
        """Every seen landmark must lie in front of the camera (its points' median depth > 0).

        Its inliers reproject by construction; a pose that explains them while putting the landmark's body
        behind the camera is the mirrored solution of a near-planar configuration. The ground is left out: it
        spans the whole walk (kitti00: 89 m of road), so half of it is behind any camera past its middle, and the
        height check already judges the camera against it.
        """
        for landmark_id in landmark_ids:
            if self._is_ground(landmark_id):
                continue
            xyz = self.point_xyz[self.point_landmark == landmark_id]
            depth = xyz @ cam_from_world[2, :3] + cam_from_world[2, 3]
            if np.median(depth) <= 0:
                return f"landmark {landmark_id} would be behind the camera"
        return None

    def _nearest_keyframe_index(self, world_from_cam: np.ndarray) -> int | None:
        """The keyframe closest in position among those looking within 60 degrees of the query's direction."""
        if not len(self.keyframes):
            return None
        facing = self._keyframe_axes @ world_from_cam[:3, 2] > np.cos(np.radians(60))
        if not facing.any():
            return None
        distances = np.linalg.norm(self._keyframe_centres - world_from_cam[:3, 3], axis=1)
        distances[~facing] = np.inf
        return int(np.argmin(distances))


class _QueryBoxes:
    """The live detector's boxes on one query and, per box, the landmarks whose stored patches it resembles (the
    patch test): each computed once, when first asked, however many feature passes ask."""

    def __init__(self, localizer: Localizer, gray: np.ndarray, colour: np.ndarray | None) -> None:
        self.localizer, self.gray, self.colour = localizer, gray, colour
        self._boxes: list | None = None
        self._resembling: dict[int, list[int]] = {}

    def boxes(self) -> list:
        if self._boxes is None:
            self._boxes = list(LandmarkDetector(self.localizer._detector_options).process(self.gray).boxes)
        return self._boxes

    def resembling(self, number: int) -> list[int]:
        if number not in self._resembling:
            self._resembling[number] = self.localizer._landmarks_resembling(crop(self.colour, self.boxes()[number]))
        return self._resembling[number]


class DescriptorIndex:
    """The map's descriptors for nearest-neighbour search (``LocalizeOptions.matcher``): faiss inverted lists or
    OpenCV's FLANN kd-trees. ``search`` gives L2 distances and rows (n, k) nearest first, row -1 where none."""

    def __init__(self, descriptors: np.ndarray, options: LocalizeOptions) -> None:
        self.kind = options.matcher
        data = np.ascontiguousarray(descriptors, dtype=np.float32)
        if self.kind == "ivf":
            import faiss

            cells = min(math.isqrt(len(data)), len(data) // 39)  # faiss wants >= 39 training points a cell
            quantizer = faiss.IndexFlatL2(data.shape[1])
            if cells < 2:  # a map this small is searched exhaustively
                self._index = quantizer
            else:
                self._index = faiss.IndexIVFFlat(quantizer, data.shape[1], cells)
                self._index.cp.seed = options.seed  # the same map gives the same cells
                self._index.cp.max_points_per_centroid = 64  # k-means on a sample: a point map's 10**5+ rows in ~1 s
                self._index.train(data)
                self._index.nprobe = max(1, min(options.ivf_probes, cells))
            self._index.add(data)
            self._quantizer = quantizer  # faiss holds the quantizer by pointer: keep it alive with the index
        elif self.kind == "flann":
            self._index = cv2.FlannBasedMatcher(dict(algorithm=1, trees=4), dict(checks=options.flann_checks))
            self._index.add([data])
            self._index.train()
        else:
            raise InputError(f"matcher {self.kind!r}: use 'ivf' or 'flann'")

    def search(self, descriptors: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        queries = np.ascontiguousarray(descriptors, dtype=np.float32)
        if self.kind == "ivf":
            squared, rows = self._index.search(queries, k)
            return np.sqrt(np.maximum(squared, 0)), rows.astype(np.int64)
        distances, rows = np.full((len(queries), k), np.inf), np.full((len(queries), k), -1, dtype=np.int64)
        for i, neighbours in enumerate(self._index.knnMatch(queries, k=k)):
            for j, match in enumerate(neighbours):
                distances[i, j], rows[i, j] = match.distance, match.trainIdx
        return distances, rows


def check_height_options(options: LocalizeOptions, units: str | None) -> None:
    """Refuse a height offset that cannot mean anything: not a finite number, or given for a map whose ``units``
    are not metres (an unscaled map's heights are in SfM units). ``units`` None (not known) skips the second test."""
    offset = options.height_offset
    if not math.isfinite(offset):
        raise InputError(f"height offset {offset}: give the query camera's height minus the survey camera's in metres")
    if offset and units is not None and units != "metres":
        raise InputError(f"--height-offset {offset:g} needs a metric map (built with --align-to), but this map is in "
                         f"{units} SfM units, where a height in metres means nothing; rebuild it with --align-to, or "
                         "localize a camera at another height with --no-height-check")


def _ranges(counts: np.ndarray) -> np.ndarray:
    """0..c-1 for each count c, concatenated: [2, 3] -> [0, 1, 0, 1, 2]."""
    starts = np.cumsum(counts) - counts
    return np.arange(int(counts.sum())) - np.repeat(starts, counts)


def landmark_patch_vectors(landmark_map: LandmarkMap, ncc_size: int) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """landmark id -> (HSV histograms, NCC vectors) of its stored patches (decoded once, when the map is read)."""
    by_landmark: dict[int, list] = {}
    for patch in landmark_map.patches:
        image = decode_png(patch.png)
        if image is not None:
            by_landmark.setdefault(patch.landmark_id, []).append((patch.hsv_histogram, ncc_vector(image, ncc_size)))
    return {lid: (np.array([h for h, _ in rows], dtype=np.float32), np.array([v for _, v in rows]))
            for lid, rows in by_landmark.items()}


def no_longer_there(change: LandmarkChange, there: int | None = None) -> bool:
    """A landmark the judged walks say is no longer where the map has it: ``gone``, or the old place of a ``moved``
    pair (the earlier walks found it there, the judged walks did not; its new place is the pair's other half).
    ``there``: judge_changes' "there", found in at least this many frames (the build's ``min_found``)."""
    there = ChangeOptions().min_found if there is None else there
    return change.status == CHANGE_GONE or (change.status == CHANGE_MOVED and change.earlier_found >= there
                                            and change.found < there)


def without_gone_landmarks(landmark_map: LandmarkMap) -> LandmarkMap:
    """The map without the landmarks no longer where it has them (:func:`no_longer_there`: gone, and the old place of
    a moved pair), their points, views and patches; the map itself when it has none."""
    walk_ids = sorted(w.walk_id for w in landmark_map.walks_or_implicit())
    # A judgement of every walk compared nothing: its statuses say nothing (lmap writes only unknown then)
    compared = [c for c in landmark_map.changes if c.judged_walk_ids and min(c.judged_walk_ids) > walk_ids[0]]
    if not compared:
        return landmark_map
    from export.changes_view import recorded_options

    there = recorded_options(landmark_map, Path("the map")).min_found  # as the build judged it
    gone = {c.landmark_id for c in compared if no_longer_there(c, there)}
    if not gone:
        return landmark_map
    return replace(
        landmark_map, landmarks=[lm for lm in landmark_map.landmarks if lm.landmark_id not in gone],
        points=[p for p in landmark_map.points if p.landmark_id not in gone],
        views=[v for v in landmark_map.views if v.landmark_id not in gone],
        patches=[p for p in landmark_map.patches if p.landmark_id not in gone])


def walks_by_keyframe_name(map_path: Path) -> dict[str, str]:
    """keyframe name -> its walk's label, from a map file (checked on opening); {} when there is none (the full
    baseline of a build folder without its map)."""
    from export.topomap import open_map

    if not map_path.is_file():
        return {}
    with open_map(map_path) as reader:
        label_of = {w.walk_id: w.label for w in reader.walks()}
        return {k.name: label_of.get(k.walk_id) for k in reader.keyframes()}


def landmark_ranges(landmark_map: LandmarkMap) -> dict[int, tuple[np.ndarray, float]]:
    """landmark id -> (its centre, the farthest distance a keyframe saw it from), from the map's views."""
    centres = {lm.landmark_id: lm.center for lm in landmark_map.landmarks}
    farthest: dict[int, float] = {}
    for view in landmark_map.views:
        farthest[view.landmark_id] = max(farthest.get(view.landmark_id, 0.0), float(view.distance))
    return {lid: (centres[lid], d) for lid, d in farthest.items() if lid in centres}


# -------------------------------------------------------------------------------------------- many queries

def query_images(sources: list[str], frames_dir: Path, max_pixels: int | None = MAX_IMAGE_PIXELS,
                 topic: str | None = None) -> list[tuple[str, Path]]:
    """(name, path) of every query: image files, image folders (natural name order, as ``build``), videos
    (decoded) or ROS bags (``topic``, or the bag's only image topic; written one message at a time). A FIFO or other non-regular file named directly is refused without being opened; one in a
    folder is skipped with a warning, as is a folder's image that is cut short or above ``max_pixels``."""
    from mapper.bags import is_bag
    from mapper.inputs import require_regular_file
    from mapper.traversal import IMAGE_EXTENSIONS, TraversalOptions, list_image_folder, open_traversal

    queries: list[tuple[str, Path]] = []
    for number, source in enumerate(sources):
        path = Path(source)
        if not path.exists():
            raise InputError(f"query {path} does not exist")
        if is_bag(path):  # a ROS 2 bag is a folder: before the image-folder case
            traversal = open_traversal(path, TraversalOptions(max_pixels=max_pixels, topic=topic),
                                       frames_dir=frames_dir / f"{number}-{path.name}")
            queries.extend((frame.name, traversal.path(frame)) for frame in traversal.frames)
            continue
        if path.is_dir():
            names, skipped = list_image_folder(path, max_pixels)
            if not names:
                raise InputError(f"query folder {path} holds no usable images"
                                 + (f": {len(skipped)} skipped, the first because {skipped[0]}" if skipped else ""))
            queries.extend((name, path / name) for name in names)
            continue
        require_regular_file(path, "query")
        if path.suffix.lower() in IMAGE_EXTENSIONS:
            queries.append((path.name, path))  # its header is checked before it is read, so a bad file fails alone
            continue
        traversal = open_traversal(path, TraversalOptions(max_pixels=max_pixels), frames_dir=frames_dir / path.stem)
        queries.extend((frame.name, traversal.path(frame)) for frame in traversal.frames)
    return queries


def localize_queries(localizer: Localizer, queries: list[tuple[str, Path]], progress: bool = True,
                     max_pixels: int | None = MAX_IMAGE_PIXELS, sequence: bool = False) -> list[LocalizationResult]:
    """Localize every query in order; an unreadable or unusable query fails alone, with its reason. Each
    query's header is read first: one cut short or above ``max_pixels`` is never decoded. ``sequence``: the
    queries are one stream in recording order (``Localizer.track``; ``start_sequence`` sets its options)."""
    from mapper.console import Stage
    from mapper.inputs import ImageFileError, ImageTooLargeError, read_image_header

    results = []
    with Stage(f"localize ({localizer.kind})", len(queries), quiet=not progress) as stage:
        for name, path in queries:
            try:
                read_image_header(path, max_pixels)
            except ImageFileError as error:
                verb = "refused" if isinstance(error, ImageTooLargeError) else "cannot read"
                results.append(LocalizationResult(image=name, localized=False, world_from_cam=None,
                                                  reason=f"{verb} {path} as an image: {error.detail}"))
                if sequence:
                    localizer.lose_track()  # the next frame is not the one after the last tracked
                stage.advance()
                continue
            image = cv2.imread(str(path), cv2.IMREAD_COLOR)  # colour for the patch test; grey for the rest
            if image is None:
                results.append(LocalizationResult(image=name, localized=False, world_from_cam=None,
                                                  reason=f"cannot read {path} as an image"))
                if sequence:
                    localizer.lose_track()
            else:
                results.append(localizer.track(image, name) if sequence else localizer.localize(image, name))
            stage.advance()
    return results


def format_results_summary(results: list[LocalizationResult]) -> str:
    localized = [r for r in results if r.localized]
    times = [r.time_ms for r in results if r.reason is None or "image" not in (r.reason or "")]
    return (f"localized {len(localized)}/{len(results)} queries; median {np.median(times) if times else 0:.0f} ms "
            f"per query; failures: " + (", ".join(sorted({(r.reason or '').split(' (')[0] for r in results
                                                         if not r.localized})) or "none"))
