"""Localization of a stream of frames in recording order (``lmap localize --sequence``, ``Localizer.track``).

A robot's frames follow each other; after a localized frame the next one is found near where the last one was,
at a small part of a single image's cost:

1. the previous frame's verified matches (map point, pixel, SIFT scale and orientation) are tracked into this
   frame by the paper's top-down pyramidal Lucas-Kanade (``landmarks.lk``, each level by its
   ``track_level_opencv``), started where the constant-velocity pose puts them;
2. the pose to search around: that prediction when the tracks landed where it put them, else a PnP on the
   tracks (they are not verified yet: a prior only), then the prediction if the PnP's finds nothing;
3. the map's points are projected with it and each is matched to this frame's features near its projection only
   (descriptor distance, ratio test among the nearby features). The features are SIFT descriptors computed IN
   THIS FRAME: at the tracked points (OpenCV's SIFT at given keypoints, converted to the map's RootSIFT uint8
   form); when those are or match too few, also at the frame's own SIFT keypoints, detected once on the halved
   frame (octave 0 and up of the full frame, a quarter of its cost);
4. PnP and the single-image acceptance checks (``Localizer._judge``: inliers, inlier ratio, landmarks, the
   lone-landmark rule, the height check) judge the matches, and once more the matches around the pose found.
   Every inlier is a map point whose descriptor matched a descriptor computed in this frame; nothing is inherited
   from the previous frame.

Global localization (``Localizer.localize``, the single-image path) runs on the first frame, on a frame whose
tracking failed (the same frame, at once), on the frame after a failure (while lost, on every
``global_retry_every``-th frame only, when that is above 1), and every ``recheck`` frames (where tracking still runs
when the single-image path finds nothing). A frame without enough verified map matches is not
localized: no pose is carried forward. Each result says how it was
obtained (``method``: ``global``, ``tracked``, or ``lost`` for a frame skipped while waiting for the global retry)
and, when tracking was dropped, why (``tracking_lost``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from landmarks.lk import LKSettings, track_level_opencv
from landmarks.pyramid import build_pyramid, pyramid_levels
from mapper import sfm
from mapper.errors import InputError
from mapper.localize import LocalizationResult, Localizer


@dataclass(kw_only=True)
class SequenceOptions:
    """Sequence mode. Pixel thresholds are for the frame's own resolution."""

    # Global localization every this many frames even while tracking holds (0: never; only when lost): the stream
    # is anchored again by the single-image path (its pose replaces the track's when it localizes; when it does not,
    # the frame is tracked), at the cost of one single-image localization in N. It does not compare the two poses.
    recheck: int = 30
    # Lucas-Kanade window (pixels of each pyramid level), chosen on hololens-000 mod5 as a stream (5 frames apart,
    # 50-200 px of motion): of 611 points tracked over 5 pairs, 86 (window 11), 105 (15), 110 (21), 92 (31) landed
    # within 4 px of where the next frame's pose projects them.
    lk_window: int = 21
    lk_max_iterations: int = 10  # per level; the detector's 4 leave large motions unconverged on the finest level
    lk_epsilon: float = 0.03  # stop iterating a point when its update is shorter than this (pixels of the level)
    pyramid_min_size: int = 16  # pyramid levels as the detector's (4 at 540x360)
    prior_min_tracks: int = 8  # PnP inliers among the tracked points to search around their pose first ...
    # ... unless the tracks landed (median) within this of where the motion model put them: the prediction is then
    # searched around, without that PnP (rendered stream: a tracked frame 3-5 ms cheaper, same poses; mod5: same
    # poses). 0: always the PnP.
    motion_model_tolerance_px: float = 3.0
    search_radius_px: float = 10.0  # a map point is matched to features this close to its predicted projection
    # After the first PnP, the map points are matched again around its pose within this radius and the checks judge
    # the new matches (kept when they pass): what a poor prior missed or took wrongly. Skipped when the pose moved
    # the matched points by less than a third of it from the prior (the same matches again). 0 turns it off.
    refine_radius_px: float = 6.0
    search_neighbours: int = 6  # features looked at around each projected point
    # L2 between uint8 RootSIFT descriptors (norm 512) under which a feature near a projection matches. A prior
    # off by 10 degrees (mod5 as a stream, 5 frames apart) found 22-27 look-alikes under the single-image guided
    # matching's 250 that PnP took as a pose 11 degrees off; at 200 no tracked frame of mod5 was off by more than
    # (0.25 m, 5 deg) (3 at 250, 0 at 180 and 200), the rendered streams kept every frame.
    max_distance: float = 200.0
    ratio: float = 0.85  # best / second-best descriptor distance among the features near a projection
    # SIFT keypoints are also detected around the projections (the map points tracking has not picked up yet)
    # when fewer points than detect_below_tracks were tracked, or when the tracked ones match fewer map points
    # than detect_below_matches. Detection is most of a tracked frame's cost.
    detect_below_tracks: int = 60
    detect_below_matches: int = 30
    # While lost (the start of a stream, or after a frame neither tracking nor the single-image path localized),
    # the single-image path runs on every this-many-th frame only; the frames between are `localized: false`
    # ("lost, waiting for the global retry", method "lost") at almost no cost. It cuts the median time of a stream
    # with long lost stretches but gives those frames up unseen. 1 (every frame): no frame is given up.
    global_retry_every: int = 1
    # Matches carried to the next frame (the best by descriptor distance). LK, descriptors and PnP grow with them:
    # 400 -> 150 took a tracked frame from 25-32 to 18-20 ms (CPU, loaded machine) on the rendered stream and from
    # 34-42 to 31-32 ms on mod5, with the same poses.
    max_tracked_points: int = 150

    def validate(self) -> None:
        checks = [(self.recheck >= 0, "recheck must be 0 (never) or more"),
                  (self.lk_window >= 3 and self.lk_window % 2 == 1, "lk_window must be odd and 3 or more"),
                  (self.lk_max_iterations >= 1, "lk_max_iterations must be 1 or more"),
                  (self.pyramid_min_size >= 8, "pyramid_min_size must be 8 or more"),
                  (self.search_radius_px > 0, "search_radius_px must be positive"),
                  (self.search_neighbours >= 1, "search_neighbours must be 1 or more"),
                  (self.max_tracked_points >= 1, "max_tracked_points must be 1 or more"),
                  (self.global_retry_every >= 1, "global_retry_every must be 1 (every frame) or more"),
                  (self.refine_radius_px >= 0, "refine_radius_px must be 0 (off) or more"),
                  (self.motion_model_tolerance_px >= 0, "motion_model_tolerance_px must be 0 or more"),
                  (self.max_distance > 0, "max_distance must be positive"),
                  (0 < self.ratio <= 1, "ratio must be in (0, 1]")]
        for ok, message in checks:
            if not ok:
                raise InputError(f"sequence options: {message}")


@dataclass
class SequenceResult(LocalizationResult):
    """A frame of a sequence: how its pose was obtained and, when tracking was dropped on it, why."""

    method: str = "global"  # "global" (the single-image path), "tracked", or "lost" (skipped: global_retry_every)
    tracking_lost: str | None = None  # why tracking was dropped on this frame (None: it held, or there was none)
    tracked_points: int = 0  # previous matches tracked into this frame by LK (tracked frames)

    def to_record(self) -> dict:
        record = super().to_record()
        record.update(method=self.method, tracking_lost=self.tracking_lost, tracked_points=int(self.tracked_points))
        return record

    @classmethod
    def of(cls, result: LocalizationResult, **fields) -> "SequenceResult":
        return cls(image=result.image, localized=result.localized, world_from_cam=result.world_from_cam,
                   landmarks=result.landmarks, nearest_keyframe=result.nearest_keyframe, inliers=result.inliers,
                   matches=result.matches, time_ms=result.time_ms, reason=result.reason, walk=result.walk, **fields)


@dataclass
class _Track:
    """What a localized frame hands to the next: its image pyramid, pose and verified matches."""

    index: int  # frame number in the stream
    pyramid: list[np.ndarray]
    cam_from_world: np.ndarray  # (3, 4)
    previous_cam_from_world: np.ndarray | None  # the localized frame before it, when it was index - 1
    xy: np.ndarray  # (n, 2) float32 OpenCV pixels of the verified matches
    size: np.ndarray  # (n,) SIFT keypoint diameters (OpenCV's KeyPoint.size)
    angle: np.ndarray  # (n,) SIFT orientations, degrees (OpenCV's KeyPoint.angle)
    point: np.ndarray  # (n,) map point index


@dataclass
class _Features:
    """Keypoints of one frame (OpenCV pixels, SIFT size and angle) and the descriptors computed so far (the first
    rows: the rest are still to be described)."""

    xy: np.ndarray
    size: np.ndarray
    angle: np.ndarray
    descriptors: np.ndarray
    frame: int = -1  # the stream's frame number they belong to
    detected: bool = False  # the frame's own SIFT keypoints are among them

    def add(self, xy: np.ndarray, size: np.ndarray, angle: np.ndarray) -> None:
        self.xy = np.vstack([self.xy, xy])
        self.size, self.angle = np.concatenate([self.size, size]), np.concatenate([self.angle, angle])


def _homogeneous(cam_from_world: np.ndarray) -> np.ndarray:
    return np.vstack([cam_from_world, [0.0, 0.0, 0.0, 1.0]])


class FrameSift:
    """SIFT descriptors of one frame at given keypoints (OpenCV), in the map's form (pycolmap: RootSIFT as uint8)."""

    def __init__(self, contrast_threshold: float = 0.04, max_features: int = 4096) -> None:
        # capped: the map's recorded peak threshold can be tiny, and detection runs on the whole halved frame
        self._sift = cv2.SIFT_create(nfeatures=max_features, contrastThreshold=contrast_threshold)

    @staticmethod
    def _keypoints(xy: np.ndarray, size: np.ndarray, angle: np.ndarray) -> list:
        # The octave a keypoint of this size was found on (OpenCV: size = 3.2 x 2^(octave + layer / 3)): the
        # descriptor is sampled on that octave's image, as detection would, instead of a large window on the frame.
        level = np.log2(np.maximum(size, 3.2) / 3.2)
        octave = np.clip(np.floor(level), 0, 4).astype(int)
        layer = np.clip(np.rint(3 * (level - octave)), 0, 3).astype(int)
        return [cv2.KeyPoint(float(x), float(y), float(s), float(a), 0, int(o + (la << 8)))
                for (x, y), s, a, o, la in zip(xy, size, angle, octave, layer)]

    def describe(self, gray: np.ndarray, xy: np.ndarray, size: np.ndarray, angle: np.ndarray) -> np.ndarray:
        """(n, 128) uint8 descriptors at the keypoints, the n given."""
        if not len(xy):
            return np.zeros((0, 128), np.uint8)
        _, descriptors = self._sift.compute(gray, self._keypoints(xy, size, angle))
        return self.root_sift(descriptors)

    @staticmethod
    def root_sift(descriptors: np.ndarray) -> np.ndarray:
        """OpenCV SIFT descriptors (float) in the map's form: RootSIFT (L1, then sqrt) scaled to uint8 (norm 512)."""
        root = np.sqrt(descriptors / np.maximum(descriptors.sum(axis=1, keepdims=True), 1e-9))
        return np.minimum(np.rint(512.0 * root), 255).astype(np.uint8)

    def detect_full(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """SIFT keypoints and descriptors of the whole frame from its upsampled octave on (OpenCV doubles its input:
        the octave -1 the map's SIFT has; ~47 ms of one core at 540x360). Not used by tracking (see docs/localize.md,
        "Sequence mode": on hololens-000 mod5 as a stream it cost a gross error and doubled the median for no frame
        gained on `return`); benchmarks/ceiling_return.py counts what it would find. (xy (n, 2), size (n,),
        angle (n,), descriptors (n, 128) uint8)."""
        keypoints, descriptors = self._sift.detectAndCompute(gray, None)
        if not keypoints:
            return np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros((0, 128), np.uint8)
        return (np.array([k.pt for k in keypoints], dtype=np.float64), np.array([k.size for k in keypoints]),
                np.array([k.angle for k in keypoints]), self.root_sift(descriptors))

    def detect(self, gray: np.ndarray, half_mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray,
                                                                                   np.ndarray]:
        """SIFT keypoints of the frame at octave 0 and up: OpenCV's detector (which doubles its input) on the frame
        halved, where ``half_mask`` (the halved frame's size) is set. (xy (n, 2) full-frame pixels, size (n,),
        angle (n,))."""
        half = cv2.resize(gray, (gray.shape[1] // 2, gray.shape[0] // 2), interpolation=cv2.INTER_AREA)
        keypoints = self._sift.detect(half, half_mask)
        if not keypoints:
            return np.zeros((0, 2)), np.zeros(0), np.zeros(0)
        xy = np.array([k.pt for k in keypoints], dtype=np.float64) * 2.0 + 0.5  # half pixel i covers 2i, 2i + 1
        return (xy, np.array([2.0 * k.size for k in keypoints]), np.array([k.angle for k in keypoints]))


class SequenceTracker:
    """Feed the frames of one stream in recording order to :meth:`track` (one tracker per stream)."""

    def __init__(self, localizer: Localizer, options: SequenceOptions | None = None) -> None:
        self.localizer = localizer
        self.options = options or SequenceOptions()
        self.options.validate()
        o = self.options
        self._lk = LKSettings(window=o.lk_window, max_iterations=o.lk_max_iterations, epsilon=o.lk_epsilon)
        # OpenCV's contrast threshold is 2 x layers (3) x a DoG peak threshold like pycolmap's (the map's queries').
        self._sift = FrameSift(contrast_threshold=6.0 * localizer.options.sift_peak_threshold,
                               max_features=localizer.options.max_features)
        self.reset()

    def reset(self) -> None:
        """Forget the stream: the next frame is localized globally."""
        self._index = -1
        self._track: _Track | None = None
        self._lost_frames = 0  # unlocalized frames since the stream was last localized (global_retry_every)
        self._last_global = 0  # the stream's frame number of the last global localization
        self._features: _Features | None = None  # the current frame's keypoints and descriptors
        self._levels: int | None = None

    # ------------------------------------------------------------------------------------------------ frames

    def track(self, image: np.ndarray, name: str = "") -> SequenceResult:
        """Localize the next frame of the stream; ``time_ms`` covers all of it, from the decoded image on."""
        start = time.perf_counter()
        self._index += 1
        result = self._frame(image, name)
        result.time_ms = 1000.0 * (time.perf_counter() - start)
        return result

    def _frame(self, image: np.ndarray, name: str) -> SequenceResult:
        o = self.options
        if self._track is None and self._lost_frames % o.global_retry_every:  # before any work on the frame
            self._lost_frames += 1
            return SequenceResult(image=name, localized=False, world_from_cam=None, method="lost",
                                  reason=f"lost, waiting for the global retry (every {o.global_retry_every} frames "
                                         "while lost)")
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        camera = self.localizer.camera
        if gray.shape != (camera.height, camera.width):  # not the stream's size: this frame alone, no track
            self._track = None
            result = SequenceResult.of(self.localizer.localize(image, name), method="global")
            self._last_global = self._index
            self._lost_frames = 0 if result.localized else self._lost_frames + 1
            return result
        pyramid = build_pyramid(gray, self._pyramid_levels(gray), 0.6)
        lost = None
        recheck = self._track is not None and o.recheck and self._index - self._last_global >= o.recheck
        if recheck:
            lost = f"recheck: global localization every {o.recheck} frames"
        elif self._track is not None:
            tracked, state = self._tracked(gray, pyramid, name)
            if tracked.localized:
                self._track = state
                return tracked
            lost = tracked.reason
        result = SequenceResult.of(self.localizer.localize(image, name), method="global", tracking_lost=lost)
        self._last_global = self._index
        if recheck and not result.localized:  # the check found nothing: tracking still may
            tracked, state = self._tracked(gray, pyramid, name)
            if tracked.localized:
                self._track = state
                return tracked
            result.tracking_lost = tracked.reason
        previous = self._track.cam_from_world if self._track is not None and self._track.index == self._index - 1 \
            else None
        self._track = self._seed(gray, pyramid, result, previous) if result.localized else None
        self._lost_frames = 0 if result.localized else self._lost_frames + 1
        return result

    def _pyramid_levels(self, gray: np.ndarray) -> int:
        if self._levels is None:
            self._levels = pyramid_levels(gray.shape[1], gray.shape[0], self.options.pyramid_min_size)
        return self._levels

    # ------------------------------------------------------------------------------------------------ steps

    def _seed(self, gray: np.ndarray, pyramid: list[np.ndarray], result: LocalizationResult,
              previous: np.ndarray | None) -> _Track | None:
        """The verified matches of a globally localized frame: map points matched near their projection with its
        pose (what the next frame tracks)."""
        cam_from_world = np.linalg.inv(result.world_from_cam)[:3]
        features = self._features if self._features is not None and self._features.frame == self._index else \
            _Features(np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros((0, 128), np.uint8), frame=self._index)
        features, feature, point = self._match_near(gray, cam_from_world, features, detect_always=True)
        if not len(point):
            return None
        xy = features.xy[feature]
        error = np.linalg.norm(self._project(self.localizer.point_xyz[point], cam_from_world) - xy, axis=1)
        keep = np.flatnonzero(error <= self.localizer.options.pnp_max_error_px)[:self.options.max_tracked_points]
        kept = feature[keep]
        return _Track(index=self._index, pyramid=pyramid, cam_from_world=cam_from_world,
                      previous_cam_from_world=previous, xy=xy[keep].astype(np.float32), size=features.size[kept],
                      angle=features.angle[kept], point=point[keep])

    def _tracked(self, gray: np.ndarray, pyramid: list[np.ndarray], name: str) -> tuple[SequenceResult, _Track]:
        localizer, last = self.localizer, self._track
        predicted = self._predicted()
        guess = self._project(localizer.point_xyz[last.point], predicted)
        guess = np.where(guess > -1e5, guess, last.xy).astype(np.float32)
        xy, found = self._lk_track(last.pyramid, pyramid, last.xy, guess)
        tracks = {"xy": xy[found].astype(np.float64), "size": last.size[found], "angle": last.angle[found],
                  "point": last.point[found]}
        figures = {"method": "tracked", "tracked_points": int(found.sum())}
        result = None
        # The pose from the tracks first (they follow this frame's image), the motion model when it finds nothing.
        # Tracks that landed where the motion model put them: the prediction is as good as a PnP on them.
        agrees = found.any() and float(np.median(np.linalg.norm(xy[found] - guess[found], axis=1))) \
            <= self.options.motion_model_tolerance_px
        priors = [predicted] if agrees else self._priors(tracks, predicted)
        # The features are made once for every prior: the tracked keypoints, their scale following their point's
        # depth from the first prior, and (when needed) the frame's own SIFT keypoints.
        depth_before = self._depth(localizer.point_xyz[tracks["point"]], last.cam_from_world)
        depth_now = self._depth(localizer.point_xyz[tracks["point"]], priors[0])
        ok = depth_now > 1e-6
        scale = np.clip(np.where(ok, depth_before / np.where(ok, depth_now, 1.0), 1.0), 0.5, 2.0)
        self._features = _Features(tracks["xy"], tracks["size"] * scale, tracks["angle"], np.zeros((0, 128), np.uint8),
                                   frame=self._index)
        for cam_from_world in priors:
            attempt, state = self._attempt(gray, pyramid, name, self._features, cam_from_world, figures)
            if attempt.localized:
                return attempt, state
            result = result or attempt
        return result, last

    def _attempt(self, gray: np.ndarray, pyramid: list[np.ndarray], name: str, features: _Features,
                 cam_from_world: np.ndarray, figures: dict) -> tuple[SequenceResult, _Track | None]:
        """Match near the projections with ``cam_from_world``, PnP and the single-image checks; then once more
        around the pose found (matches a poor prior missed or took wrongly), kept when the checks pass."""
        o, localizer, last = self.options, self.localizer, self._track
        features, feature, point = self._match_near(gray, cam_from_world, features)
        if len(point) < localizer.options.min_inliers:
            return SequenceResult(image=name, localized=False, world_from_cam=None, matches=len(point),
                                  reason=f"tracking: too few verified map matches ({len(point)} < "
                                         f"{localizer.options.min_inliers})", **figures), None
        judged, pose = localizer._judge(name, features.xy, feature, point)
        if pose is not None and o.refine_radius_px > 0 and self._moved_px(cam_from_world, pose.cam_from_world,
                                                                          point) > o.refine_radius_px / 3:
            visible, projected = self._visible(pose.cam_from_world)
            refined_feature, refined_point, _ = self._guided(features, visible, projected, o.refine_radius_px)
            if len(refined_point) >= localizer.options.min_inliers:
                again, refined = localizer._judge(name, features.xy, refined_feature, refined_point)
                if again.localized:
                    judged, pose, feature, point = again, refined, refined_feature, refined_point
        result = SequenceResult.of(judged, **figures)
        if not judged.localized:
            result.reason = f"tracking: {judged.reason}"
            return result, None
        inliers = np.flatnonzero(pose.inliers)[:o.max_tracked_points]  # the matches come best first
        kept = feature[inliers]
        state = _Track(index=self._index, pyramid=pyramid, cam_from_world=pose.cam_from_world,
                       previous_cam_from_world=last.cam_from_world, xy=features.xy[kept].astype(np.float32),
                       size=features.size[kept], angle=features.angle[kept], point=point[inliers])
        return result, state

    def _lk_track(self, prev_pyramid: list[np.ndarray], next_pyramid: list[np.ndarray], xy: np.ndarray,
                  guess: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The paper's top-down pyramidal LK (landmarks.lk, each level by track_level_opencv), started from
        ``guess`` (where the predicted pose puts the points) instead of no motion: (new xy, found)."""
        flow = (guess - xy).astype(np.float32)
        found = np.zeros(len(xy), bool)
        for level in range(len(prev_pyramid) - 1, -1, -1):
            scale = float(2 ** level)
            new_xy, ok = track_level_opencv(prev_pyramid[level], next_pyramid[level], (xy / scale).astype(np.float32),
                                            ((xy + flow) / scale).astype(np.float32), self._lk)
            flow[ok] = new_xy[ok] * scale - xy[ok]
            found = ok
        new_xy = xy + flow
        height, width = next_pyramid[0].shape
        inside = (new_xy[:, 0] >= 0) & (new_xy[:, 0] <= width - 1) & (new_xy[:, 1] >= 0) & (new_xy[:, 1] <= height - 1)
        return new_xy, found & inside

    def _predicted(self) -> np.ndarray:
        """cam_from_world by constant velocity (the last frame-to-frame motion again), else the last pose."""
        last = self._track
        if last.previous_cam_from_world is None:
            return last.cam_from_world
        motion = _homogeneous(last.cam_from_world) @ np.linalg.inv(_homogeneous(last.previous_cam_from_world))
        return (motion @ _homogeneous(last.cam_from_world))[:3]

    def _priors(self, tracks: dict, predicted: np.ndarray) -> list[np.ndarray]:
        """The poses to search around, in turn: PnP on the tracked points when enough of them agree (they are not
        verified: a prior only), then ``predicted``."""
        o, loc = self.options, self.localizer
        priors = []
        if len(tracks["point"]) >= o.prior_min_tracks:
            pose = sfm.estimate_absolute_pose(tracks["xy"], loc.point_xyz[tracks["point"]], loc.camera,
                                              loc.options.pnp_max_error_px, loc.options.seed)
            if pose is not None and pose.num_inliers >= o.prior_min_tracks:
                priors.append(pose.cam_from_world)
        return priors + [predicted]

    def _moved_px(self, before: np.ndarray, after: np.ndarray, point: np.ndarray) -> float:
        """Median image motion of the matched map points between two poses (pixels): how far the pose found is
        from the one searched around."""
        xyz = self.localizer.point_xyz[point]
        return float(np.median(np.linalg.norm(self._project(xyz, after) - self._project(xyz, before), axis=1)))

    def _depth(self, xyz: np.ndarray, cam_from_world: np.ndarray) -> np.ndarray:
        return xyz @ cam_from_world[2, :3] + cam_from_world[2, 3]

    def _project(self, xyz: np.ndarray, cam_from_world: np.ndarray) -> np.ndarray:
        points_cam = xyz @ cam_from_world[:, :3].T + cam_from_world[:, 3]
        out = np.full((len(xyz), 2), -1e6)
        front = points_cam[:, 2] > 1e-6
        out[front] = sfm.project_to_image(points_cam[front], self.localizer.camera)
        return out

    def _visible(self, cam_from_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Map points in front of the camera that project into the frame: (index, pixel)."""
        camera = self.localizer.camera
        xy = self._project(self.localizer.point_xyz, cam_from_world)
        inside = (xy[:, 0] >= 0) & (xy[:, 0] <= camera.width - 1) & (xy[:, 1] >= 0) & (xy[:, 1] <= camera.height - 1)
        index = np.flatnonzero(inside & (self.localizer._point_row_count > 0))
        return index, xy[index]

    def _match_near(self, gray: np.ndarray, cam_from_world: np.ndarray, features: _Features,
                    detect_always: bool = False) -> tuple[_Features, np.ndarray, np.ndarray]:
        """Map points matched to descriptors computed in this frame near their projection with ``cam_from_world``:
        the given keypoints (the tracked ones), and the frame's own SIFT keypoints when those are fewer than
        ``detect_below_tracks`` or match fewer than ``detect_below_matches`` points (detected once a frame, for
        every prior). The features, and per match (best first) its feature and map point."""
        o = self.options
        visible, projected = self._visible(cam_from_world)
        if not len(visible):
            return features, np.zeros(0, np.int64), np.zeros(0, np.int64)
        detect = detect_always or len(features.xy) < o.detect_below_tracks
        while True:
            if detect and not features.detected:
                features.add(*self._detect_new(gray, features.xy))
                features.detected = True
            # One descriptor pass over the keypoints not described yet (OpenCV builds its pyramid per call).
            done = len(features.descriptors)
            if done < len(features.xy):
                features.descriptors = np.vstack([features.descriptors, self._sift.describe(
                    gray, features.xy[done:], features.size[done:], features.angle[done:])])
            feature, point, distance = self._guided(features, visible, projected, o.search_radius_px)
            if features.detected or len(point) >= o.detect_below_matches:
                break
            detect = True
        order = np.argsort(distance, kind="stable")  # best first
        return features, feature[order], point[order]

    def _detect_new(self, gray: np.ndarray, known_xy: np.ndarray):
        """The frame's SIFT keypoints that are not on a known (tracked) keypoint."""
        xy, size, angle = self._sift.detect(gray)
        if len(known_xy) and len(xy):  # a detected keypoint on a tracked one is the same feature
            fresh = cKDTree(known_xy).query(xy, k=1)[0] > 2.0
            xy, size, angle = xy[fresh], size[fresh], angle[fresh]
        return xy, size, angle

    def _guided(self, features: "_Features", visible: np.ndarray, projected: np.ndarray, radius: float):
        """One-to-one matches (feature, map point, descriptor distance) of features within ``radius`` of a
        point's projection: the smallest distance over the point's stored descriptors, under max_distance and
        ratio x that of the nearest other feature (features at one spot, SIFT's several orientations, are one)."""
        o, loc = self.options, self.localizer
        xy, descriptors = features.xy, features.descriptors
        none = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))
        if not len(xy) or not len(visible):
            return none
        k = min(o.search_neighbours, len(xy))
        _, near = cKDTree(xy).query(projected, k=k, distance_upper_bound=radius)
        near = near.reshape(len(visible), k)
        valid = near < len(xy)
        pair_point, pair_feature = np.repeat(visible, k)[valid.ravel()], near[valid]
        if not len(pair_point):
            return none
        distance = np.full(near.shape, np.inf)
        distance[valid] = loc._descriptor_distances(pair_point, descriptors[pair_feature])
        order = np.argsort(distance, axis=1)
        best_col = order[:, 0]
        rows_all = np.arange(len(visible))
        best = distance[rows_all, best_col]
        best_feature = near[rows_all, best_col]
        # The second best: the nearest other feature that is not at the best one's spot.
        safe_near = np.where(valid, near, 0)
        spot = np.linalg.norm(xy[safe_near] - xy[np.where(best < np.inf, best_feature, 0)][:, None], axis=2)
        other = np.where(valid & (spot > 2.0), distance, np.inf)
        second = other.min(axis=1)
        good = (best < o.max_distance) & (best < o.ratio * second)
        point, feature, best = visible[good], best_feature[good], best[good]
        by_distance = np.argsort(best, kind="stable")
        point, feature, best = point[by_distance], feature[by_distance], best[by_distance]
        _, first = np.unique(feature, return_index=True)  # one point per feature: the closest descriptor
        first = np.sort(first)
        return feature[first], point[first], best[first]
