"""Every number of the landmark steps (paper section 3 steps 1-4 and 3.2), in one place.

Lengths are never absolute: they are multiples of the map's own point spacing (the median distance from a
point to its k-th nearest neighbour, measured on the filtered map), so one set of defaults works on a
metric map (``--align-to``) and on an unscaled SfM map alike. See docs/landmarks.md for how each default
was chosen on hololens-000.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Literal

Linkage = Literal["complete", "average", "single"]


@dataclass(kw_only=True)
class LandmarkOptions:
    """Options of :func:`mapper.landmark_step.build_landmarks` (labelling, grouping, patches, description)."""

    # --- point map filter (before anything is labelled) ------------------------------------------------
    max_reprojection_error: float = 2.0  # px, mean over the track; worse points are dropped; inf = off
    min_track_length: int = 3  # points seen by fewer frames are dropped (2-view points are the noisiest); 2 = off
    outlier_neighbors: int = 16  # statistical outlier removal: neighbours whose mean distance is compared; 0 = off
    outlier_std_ratio: float = 2.5  # ... a point is an outlier when its mean distance > mean + this x std
    spacing_neighbors: int = 6  # the map's point spacing = median distance to the k-th nearest neighbour
    isolation_radius: float = 3.0  # isolated-point removal: radius in spacings ...; 0 = off
    isolation_min_neighbors: int = 3  # ... a point with fewer neighbours inside that radius is dropped
    remove_ground: bool = True  # drop the floor's points (largest near-horizontal plane below the walk); False = keep
    ground_threshold: float = 1.5  # floor band: points this many spacings from the floor plane are floor (SfM floors bend a little)
    ground_max_tilt_deg: float = 15.0  # the floor's normal is within this of the walk's vertical (from the camera path)
    # A walk's camera height barely changes along its path: a plane that rises along the path's main direction by
    # more than this is not the floor (a 32-frame office walk: floor 0.2 degrees, a wrong plane of floor + table 13)
    ground_max_path_slope_deg: float = 8.0
    ground_min_share: float = 0.1  # no floor unless the plane holds this share of the points below the cameras

    # --- labelling (paper step 1) -----------------------------------------------------------------------
    box_grow: float = 0.0  # grow each detector box by this share of its size on every side before labelling; 0 = as detected
    min_view_points: int = 5  # a box holding fewer observed map points gives no view (nothing to place it); 1 = keep all

    # --- 3-D clustering of the labelled points (paper step 3) ---------------------------------------------
    cluster_eps: float = 2.0  # DBSCAN neighbourhood radius, in spacings; larger = coarser landmarks
    cluster_min_samples: int = 5  # DBSCAN core point: this many labelled points within eps (itself included)
    view_min_share: float = 0.2  # clusters holding less of a view's clustered points are stray points for that view; 0 = none are
    # A view over several clusters: when the clusters' gap is under this (spacings) they are fragments of one
    # object and the view joins them; otherwise the view straddles distinct objects and is split into one
    # view per cluster (box shrunk to that cluster's pixels) or rejected when no part keeps min_view_points.
    join_gap: float = 4.0
    split_straddling_views: bool = True  # False = reject a straddling view instead of splitting it
    min_landmark_views: int = 3  # landmarks with fewer views are dropped (a single glimpse is not "seen again"); 1 = off
    min_landmark_keyframes: int = 2  # ... and with fewer distinct keyframes; 1 = off
    # Landmarks are compact objects: a DBSCAN cluster larger than this (spacings) is clustered again with eps x
    # split_shrink (down to split_min_eps) so that thin bridges between touching objects break, and views never
    # join clusters into a landmark larger than this. 0 = no limit.
    max_landmark_size: float = 30.0
    split_shrink: float = 0.7  # eps factor per re-clustering of an oversized cluster
    split_min_eps: float = 0.5  # smallest eps (spacings) an oversized cluster is re-clustered with

    # --- planes (RANSAC) --------------------------------------------------------------------------------
    plane_threshold: float = 0.5  # RANSAC inlier distance, in spacings
    plane_min_inliers: float = 0.8  # share of a landmark's points on its best plane for it to be planar; >1 = never planar
    plane_max_thickness: float = 0.15  # planar also needs (smallest / middle) extent of the inliers under this
    plane_min_points: int = 12  # landmarks with fewer points are never called planar (a plane through 3 points is luck)
    plane_iterations: int = 500  # RANSAC iterations
    plane_seed: int = 0  # RANSAC seed: same map + same seed = same planes

    # --- patch combination (paper 3.2) --------------------------------------------------------------------
    patch_histogram_min: float = 0.3  # paper: distance is infinite when the HSV-histogram intersection is below this
    patch_ncc_min: float = 0.4  # paper: distance is infinite when NCC is below this, else 1 / NCC
    patch_ncc_size: int = 32  # patches are resized to this square (grey) before NCC
    # How NCC between two groups of patches is taken (the paper computes it between patches and clusters
    # without saying how a cluster compares): "complete" = the lowest pair (a group stays mutually similar: one
    # viewpoint), "average" = the mean pair, "single" = the highest pair (chains a walk into one group).
    patch_linkage: Linkage = "complete"
    max_patches: int = 6  # representative patches kept per landmark (largest groups first); 0 = keep one per group
    patch_max_side: int = 128  # stored patch PNGs are downscaled so their longer side is at most this; 0 = full size
    # Views of one landmark combined at most (evenly spaced along the walk beyond): the combination is quadratic
    # in them (1,000 views ~2 s, 300 ~0.2 s); a landmark of a short walk has tens. 0 = all.
    patch_max_views: int = 500

    # --- what localization matches ------------------------------------------------------------------------
    # Filtered (non-floor) points this many spacings from a landmark's points join its stored points (nearest
    # landmark wins). Boxes shrunk by 40 % label only an object's core; its surface around is what a robot's
    # query sees too. They are matched, not described: centre, extent and planarity use the labelled points
    # alone. hololens-000, map of the frames not multiples of 5: 0 -> 4 spacings raised localization from 52
    # to 59 of 60 queries. 0 = the labelled points only.
    match_point_radius: float = 4.0
    # More SIFT descriptors per stored point (159 bytes each): its track's descriptors farther than
    # extra_descriptor_min_distance from the medoid and from each other (farthest first; SIFT as COLMAP stores it,
    # uint8 with L2 norm 512: same-point matches lie ~150-250 apart), at most extra_descriptors of them. hololens-000
    # "return": 3 spread evenly along the track changed nothing (tripling the map); 200 apart gave 16 -> 18 of 47
    # for +1.2 MB (0.43 extra per point). 0 = the medoid alone.
    extra_descriptors: int = 16
    extra_descriptor_min_distance: float = 200.0
    # The floor's points (removed from the clustering above) are stored as one landmark of kind "ground": seen
    # from every direction, the floor is what a robot walking the route back still shares with the map.
    # hololens-000 "return" (map 3-150, queries 160-206): 5 -> 13 of 47 localized (the ground alone, no extra
    # descriptors). False = no ground landmark.
    store_ground: bool = True
    # ... only floor points seen by at least this many keyframes (3 = every floor point the filter kept). The
    # floor holds ~40 % of a walk's points; raise this to shrink the map. hololens-000 with the extra
    # descriptors above: return 3 -> 18, 6 -> 14 of 47 localized, at 8.7 % and 7.1 % of the full map's size.
    ground_min_track: int = 3

    # --- description and topology -----------------------------------------------------------------------
    extent_percentile: float = 2.0  # oriented extent spans percentiles [p, 100 - p] along each axis; 0 = min-max
    covisibility_min_keyframes: int = 1  # co-visibility edge when two landmarks share at least this many keyframes
    route_max_gap: int = 30  # route edge between consecutive landmark sightings at most this many frames apart; 0 = off
    baseline_metres: float = 0.5  # summary figure: share of landmarks seen from keyframes this far apart (metric maps)

    def validate(self) -> None:
        """Raise ValueError naming the first option that cannot work."""
        positive = {"spacing_neighbors": self.spacing_neighbors, "cluster_eps": self.cluster_eps,
                    "cluster_min_samples": self.cluster_min_samples, "min_view_points": self.min_view_points,
                    "plane_threshold": self.plane_threshold, "plane_iterations": self.plane_iterations,
                    "patch_ncc_size": self.patch_ncc_size, "min_landmark_views": self.min_landmark_views,
                    "min_landmark_keyframes": self.min_landmark_keyframes, "ground_min_track": self.ground_min_track}
        for name, value in positive.items():
            if not value > 0:
                raise ValueError(f"LandmarkOptions.{name} = {value}: must be > 0")
        non_negative = {"outlier_neighbors": self.outlier_neighbors, "isolation_radius": self.isolation_radius,
                        "box_grow": self.box_grow, "join_gap": self.join_gap,
                        "match_point_radius": self.match_point_radius, "max_patches": self.max_patches,
                        "extra_descriptors": self.extra_descriptors,
                        "extra_descriptor_min_distance": self.extra_descriptor_min_distance,
                        "max_landmark_size": self.max_landmark_size, "patch_max_side": self.patch_max_side,
                        "patch_max_views": self.patch_max_views,
                        "route_max_gap": self.route_max_gap, "covisibility_min_keyframes": self.covisibility_min_keyframes}
        for name, value in non_negative.items():
            if value < 0:
                raise ValueError(f"LandmarkOptions.{name} = {value}: must be >= 0")
        for name in ("view_min_share", "patch_histogram_min"):
            value = getattr(self, name)
            if not 0 <= value <= 1:
                raise ValueError(f"LandmarkOptions.{name} = {value}: must be in [0, 1]")
        if not -1 <= self.patch_ncc_min <= 1:
            raise ValueError(f"LandmarkOptions.patch_ncc_min = {self.patch_ncc_min}: NCC lies in [-1, 1]")
        if self.patch_ncc_min <= 0:
            raise ValueError(f"LandmarkOptions.patch_ncc_min = {self.patch_ncc_min}: must be > 0 (distance is 1 / NCC)")
        if not 0 <= self.extent_percentile < 50:
            raise ValueError(f"LandmarkOptions.extent_percentile = {self.extent_percentile}: must be in [0, 50)")
        if self.patch_linkage not in ("complete", "average", "single"):
            raise ValueError(f"LandmarkOptions.patch_linkage = {self.patch_linkage!r}: complete, average or single")

    def to_dict(self) -> dict:
        return asdict(self)
