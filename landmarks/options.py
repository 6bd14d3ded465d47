"""Every parameter of the paper's landmark detector (Smirnova et al. 2015, section 3.1), in one place.

Each default is the paper's number (see GUIDE.md section 3 and docs/detector.md). Where the paper is
ambiguous the option says which reading is the default, why, and how to switch to the other one.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Literal

FastType = Literal["10_16", "9_16", "7_12", "5_8"]
LKWeights = Literal["uniform", "log"]
ClusterDistance = Literal["nearest_member", "centre"]


@dataclass(kw_only=True)
class DetectorOptions:
    """Options of :class:`landmarks.detector.LandmarkDetector` (tracker + saliency + clustering + boxes)."""

    # --- 1. detection frames -------------------------------------------------------------------------
    detection_interval: int = 5  # FAST runs on frame 0 and every N-th frame, LK tracks on the others; 1 = FAST on every frame

    # --- 1.1 image pyramid ---------------------------------------------------------------------------
    pyramid_min_size: int = 16  # number of levels = floor(log2(min(w, h) / this)), level 0 = the frame; smaller = more levels
    pyramid_sigma: float = 0.6  # Gaussian sigma (pixels of the finer level) before each 2x decimation; 0 = no smoothing

    # --- 1.2 FAST on every level -----------------------------------------------------------------------
    # "10_16" = the paper's FAST-10 (and PTAM's): 10 contiguous of the 16 circle pixels, implemented exactly as
    # OpenCV's 9_16 candidates kept only when a 10-arc passes, with our own FAST-10 score for non-max suppression.
    # "9_16" / "7_12" / "5_8" = OpenCV's detector as is (9_16 is a superset of FAST-10: a few more corners).
    fast_type: FastType = "10_16"
    fast_threshold: int = 30  # segment-test threshold (grey levels); higher = fewer, stronger corners
    fast_nonmax_suppression: bool = True  # keep only 3x3 local score maxima (OpenCV's rule); False = every corner pixel

    # --- 2. pyramidal Lucas-Kanade tracking ----------------------------------------------------------
    lk_window: int = 7  # least-squares window side (pixels of the level), odd
    lk_max_iterations: int = 4  # Gauss-Newton iterations per level at most
    lk_epsilon: float = 0.1  # stop iterating a point when its update is shorter than this (pixels of the level)
    # The paper's LK is "weighted, logarithmic weights" (undefined); OpenCV's is unweighted. The top-down loop over
    # the paper's pyramid is ours either way. "uniform" (default) = OpenCV's single-level LK on each level: same
    # accuracy as "log" on rendered frames (0.053 vs 0.056 px median) at twice the speed. "log" = our numpy LK
    # with window weights w(r) = ln(2 + r_max - r), r = distance from the window centre (centre 1.9, corner 0.69).
    lk_weights: LKWeights = "uniform"
    lk_min_eigen_threshold: float = 1e-4  # lose a point whose window is flat (OpenCV's minEigThreshold); 0 = never
    # True: every point is refined top-down through all levels to level 0 (the paper's "for each pyramid level (top
    # down)"; on rendered frames level-3 points track to 0.12 px instead of 0.8 px). False: a point stops on the
    # level it was detected on and its frame position is that level's estimate x 2^level.
    lk_refine_to_level0: bool = True

    # --- track ids (not in the paper; ids only, never positions) -------------------------------------
    # On a detection frame the paper replaces the points by the new FAST points. True: the previous points are also
    # tracked to this frame and a new FAST point of the same level within `track_id_match_radius` inherits the old
    # id, so ids live longer than one detection interval. False: every detection frame starts fresh ids.
    inherit_track_ids: bool = True
    track_id_match_radius: float = 1.0  # pixels of the point's own level (Chebyshev distance)

    # --- 3. saliency map -------------------------------------------------------------------------------
    saliency_downscale: int = 10  # the map is this many times smaller than the frame (one cell = 10x10 px)
    # scale = pyramid level of the point + this offset (the paper's "scale = level" leaves level-0 points adding 0).
    # 1 (default, levels counted from 1): a level-0 point adds 1 to a 3x3 window, a level-3 point 4 to a 9x9 one.
    # 0: the literal reading, frame-resolution corners ignored.
    saliency_scale_offset: int = 1
    # Window of a point = (2*scale + 1) x (2*scale + 1) cells centred on the point's cell (radius = scale): our
    # reading of the paper's "(scale x scale + 1)"; cells outside the map are skipped.

    # --- 3.2-3.3 normalisation and threshold ---------------------------------------------------------
    normalise_outliers: int = 5  # drop this many smallest and largest values before min-max normalising (they clip to [0, 1]); 0 = plain min-max
    saliency_threshold: float = 0.3  # normalised cells > this become 1, the rest 0

    # --- 4. clustering ---------------------------------------------------------------------------------
    cluster_join_distance: float = 3.0  # a cell joins the nearest cluster if closer than this (cells), else starts one
    # Distance from a cell to a cluster (the paper does not say): "nearest_member" (default) = to the cluster's
    # nearest cell, so a poster of any size can stay one cluster. "centre" = to the cluster's mean cell: clusters
    # cannot grow beyond ~3 cells from their centre and posters break into many small boxes.
    cluster_distance: ClusterDistance = "nearest_member"
    # True: a cell closer than the join distance to several clusters merges them (single linkage: one blob = one
    # cluster, whatever the scan order). False: the paper read literally, the cell joins only the nearest cluster;
    # a blob that widens by >= 3 cells from one row to the next then splits into strips (on rendered posters only
    # 10-27 % of frames get a box with IoU >= 0.3 per poster, see docs/detector.md).
    cluster_merge: bool = True

    # --- 5. boxes --------------------------------------------------------------------------------------
    min_cluster_cells: int = 8  # drop clusters with fewer cells; 0 = keep all
    box_shrink: float = 0.4  # shrink the cluster's bounding box to (1 - this) of its width and height, same centre; 0 = no shrink
    min_box_size: float = 7.0  # drop boxes narrower or lower than this (frame pixels, after shrinking); 0 = keep all

    def validate(self) -> None:
        """Raise ValueError naming the option and the allowed values when an option is out of range."""
        checks = [
            (self.detection_interval >= 1, "detection_interval must be 1 or more"),
            (self.pyramid_min_size >= 8, "pyramid_min_size must be 8 or more (FAST and LK need a few pixels)"),
            (self.pyramid_sigma >= 0, "pyramid_sigma must be 0 or more"),
            (self.fast_type in ("10_16", "9_16", "7_12", "5_8"), "fast_type must be one of 10_16, 9_16, 7_12, 5_8"),
            (0 <= self.fast_threshold <= 255, "fast_threshold must be in 0..255"),
            (self.lk_window >= 3 and self.lk_window % 2 == 1, "lk_window must be odd and 3 or more"),
            (self.lk_max_iterations >= 1, "lk_max_iterations must be 1 or more"),
            (self.lk_epsilon >= 0, "lk_epsilon must be 0 or more"),
            (self.lk_weights in ("uniform", "log"), "lk_weights must be 'uniform' or 'log'"),
            (self.lk_min_eigen_threshold >= 0, "lk_min_eigen_threshold must be 0 or more"),
            (self.track_id_match_radius >= 0, "track_id_match_radius must be 0 or more"),
            (self.saliency_downscale >= 1, "saliency_downscale must be 1 or more"),
            (self.saliency_scale_offset >= 0, "saliency_scale_offset must be 0 or more"),
            (self.normalise_outliers >= 0, "normalise_outliers must be 0 or more"),
            (0 <= self.saliency_threshold < 1, "saliency_threshold must be in [0, 1)"),
            (self.cluster_join_distance > 0, "cluster_join_distance must be positive"),
            (self.cluster_distance in ("nearest_member", "centre"),
             "cluster_distance must be 'nearest_member' or 'centre'"),
            (self.min_cluster_cells >= 0, "min_cluster_cells must be 0 or more"),
            (0 <= self.box_shrink < 1, "box_shrink must be in [0, 1)"),
            (self.min_box_size >= 0, "min_box_size must be 0 or more"),
        ]
        problems = [message for ok, message in checks if not ok]
        if problems:
            raise ValueError("detector options: " + "; ".join(problems))

    def to_dict(self) -> dict:
        """Plain dict, for manifests."""
        return asdict(self)
