"""What lmap asks of pycolmap: :class:`SfmOptions` and its translation into pycolmap's pipeline options."""

from __future__ import annotations

from dataclasses import dataclass, field

import pycolmap

from mapper.errors import InputError
from mapper.frame_tracks import FrameTrackOptions
from mapper.retrieval import RetrievalOptions



CALIBRATED = pycolmap.TwoViewGeometryConfiguration.CALIBRATED


UNCALIBRATED = pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED


FRAME_MATCHING = ("sift", "tracks")  # SfmOptions.frame_matching's values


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
    # Frames that are not keyframes are registered by PnP against their neighbouring keyframes, then their matches
    # are triangulated into new points. 0 skips SIFT's 2x upsampled octave on them: 4x cheaper (hololens-000 67
    # against 275 ms a frame on one core, kitti00 223 against 852), ~400 features a frame instead of ~2,000, but
    # half the triangulated points and fewer landmarks (hololens-000: 18,785 points and 16 landmarks against
    # 37,489 and 25; an every-frame build has 24). The landmarks are the product, so COLMAP's -1 stays the default.
    frame_first_octave: int = -1
    frame_max_num_features: int = 4096  # at most this many SIFT features on a frame that is not a keyframe
    frame_min_features: int = 200  # fewer on such a frame: extracted again as a keyframe (registration needs 100)
    # How those frames are matched to the keyframes: "sift" (their own SIFT, matched with pycolmap), or "tracks"
    # (no SIFT of their own: the keyframes' keypoints followed into them by LK, mapper.frame_tracks; docs/sfm.md
    # "Keyframes"). "sift" stays the default until "tracks" is shown to keep the ATE and the landmarks.
    frame_matching: str = "sift"
    frame_tracks: FrameTrackOptions = field(default_factory=FrameTrackOptions)  # the LK tracking of "tracks"
    # matching
    # The matching budget: at most pairs_per_frame pairs per frame, so matching grows linearly with the walk
    # (about 20 ms a pair of 4096-feature frames on 2 cores): the window, the long links, and what remains for
    # loop candidates. On hololens-000's 122 keyframes: 1,791 pairs (the old N log N rule: 5,959 on its 296 frames).
    pairs_per_frame: int = 16  # window + long links + loop candidates per frame (its window and links must fit)
    sequential_overlap: int = 10  # each frame is matched with the next N frames (of those given: keyframes)
    long_links: int = 2  # also the first N of frame i + 2^k beyond the window (i+16, i+32); 0 turns them off
    retrieval: RetrievalOptions = field(default_factory=RetrievalOptions)  # loop closure; num_neighbors=0 turns it off
    min_pair_inliers: int = 15  # verified pairs with fewer inlier matches are discarded
    # Pairs per matching call (and progress-bar step). Each call loads (and indexes) the descriptors of every frame in
    # its block again: COLMAP's own block of imported pairs, 1225, took 14 % less CPU than 150 on hololens-000's
    # 1,986 pairs (79 against 91 s, the same verified pairs); memory stays bounded by the block's frames.
    match_block_size: int = 1225
    # mapping
    refine_intrinsics: bool | None = None  # None: refine only an estimated (uncalibrated) camera
    # initialisation: which verified pair may start a fragment (lmap's own rule, see choose_initial_pair)
    init_min_inliers: int = 100  # an initial pair needs at least this many verified inliers (COLMAP: 100)
    init_good_angle_deg: float = 16.0  # triangulation angle at which a pair scores fully (COLMAP's init_min_tri_angle)
    init_min_angle_deg: float = 3.0  # pairs under this angle are never used to start a fragment
    init_max_forward_motion: float = 1.0  # COLMAP's test on the chosen pair: |t_z| / |t| under this (COLMAP: 0.95); 1.0 = off
    # With a given calibration only CALIBRATED pairs (an essential matrix explains the matches as well as a
    # fundamental one) start a fragment: F beating E under a known K is the mark of wrong matches (a synthetic
    # walk's repeated wallpaper: median 27 % of such a pair's inliers right; a fragment started from one collapsed).
    init_calibrated_only: bool = True  # False: UNCALIBRATED pairs may start one too (always so, K estimated)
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
    # segments (long walks, docs/sfm.md "Segments"): more frames than segment_frames are split into overlapping
    # segments mapped independently, then joined by the bridging and one bounded global adjustment
    segment_frames: int = 300  # most frames per segment: incremental mapping's cost per frame grows with its model
    segment_overlap: int = 30  # frames two neighbouring segments share: the bridge's correspondences (10 % of 300)
    segment_workers: int = 2  # segments mapped at once, one process each (mapping itself is single-threaded)
    segment_ba_rounds: int = 2  # re-triangulate + global BA rounds after joining segments (1: ATE 0.051 m, not 0.037)
    segment_ba_max_iterations: int = 20  # Ceres iterations per global BA after joining (Ceres: 100; same ATE at 20)

    def tracked_frames(self) -> bool:
        """Whether the frames that are not keyframes are tracked from the keyframes (``frame_matching``
        "tracks") rather than given SIFT of their own ("sift")."""
        if self.frame_matching not in FRAME_MATCHING:
            raise InputError(f"frame_matching {self.frame_matching!r}: give one of {', '.join(FRAME_MATCHING)}")
        return self.frame_matching == "tracks"

    def cheaper_frame_sift(self) -> bool:
        """Whether the frames that are not keyframes get other SIFT options than the keyframes (then which frames
        are keyframes decides the features)."""
        return self.frame_first_octave != -1 or self.frame_max_num_features < self.max_num_features


def lmap_pipeline_basics(options: SfmOptions, refine_intrinsics: bool) -> pycolmap.IncrementalPipelineOptions:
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


def pipeline_options(options: SfmOptions, refine_intrinsics: bool) -> pycolmap.IncrementalPipelineOptions:
    pipeline = lmap_pipeline_basics(options, refine_intrinsics)
    pipeline.multiple_models = False
    pipeline.min_num_matches = options.min_pair_inliers
    pipeline.mapper.abs_pose_min_num_inliers = options.abs_pose_min_inliers
    pipeline.mapper.init_min_num_inliers = options.init_min_inliers
    # Global BA less often than COLMAP's every-10 %-growth: a walk is well held by local BA between rounds.
    pipeline.ba_global_frames_ratio = 1.25
    pipeline.ba_global_points_ratio = 1.25
    return pipeline
