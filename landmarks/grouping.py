"""Paper section 3, step 3: from labelled views to physical landmarks.

1. :func:`filter_point_map` drops unreliable map points (bad reprojection, short tracks, statistical outliers,
   isolated points) and measures the map's point spacing, the length unit of every threshold below.
2. :func:`cluster_labelled_points` clusters the labelled points in 3-D with DBSCAN (eps in spacings).
3. :func:`group_views` decides, for every view, which cluster(s) it sees. Views link clusters: a view over two
   clusters that nearly touch (gap < ``join_gap``) says they are fragments of one object; a view over clusters
   far apart is a box over several objects (the TLD weakness the paper names) and is split into one view per
   object, or rejected — it never merges them. Landmarks are the connected groups of clusters.
4. :func:`fit_plane` (RANSAC) tells planar landmarks (posters, signs) from compact ones, with a normal.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree
from sklearn.cluster import DBSCAN

from landmarks.labeling import Box, View
from landmarks.landmark_options import LandmarkOptions
from landmarks.types import PointMap


# ----------------------------------------------------------------------------------------- point filter

@dataclass
class PointFilter:
    """Which map points survive the filter, and why the others did not."""

    keep: np.ndarray  # (N,) bool
    spacing: float  # map units: median distance from a kept point to its k-th nearest kept neighbour
    dropped_reprojection: int
    dropped_short_track: int
    dropped_outliers: int
    dropped_isolated: int
    dropped_ground: int
    ground: GroundPlane | None = None  # the floor found, ``inliers`` over all N map points (None: not found / off)

    @property
    def kept(self) -> int:
        return int(self.keep.sum())


def point_spacing(xyz: np.ndarray, k: int) -> float:
    """Median distance from a point to its k-th nearest neighbour: the map's own length unit."""
    if len(xyz) <= k:
        raise ValueError(f"{len(xyz)} points: at least {k + 1} are needed to measure the point spacing")
    distances, _ = cKDTree(xyz).query(xyz, k=k + 1)  # column 0 is the point itself
    spacing = float(np.median(distances[:, k]))
    if not spacing > 0:
        raise ValueError("the map's points coincide (zero spacing): cannot set clustering distances")
    return spacing


def statistical_inliers(xyz: np.ndarray, neighbors: int, std_ratio: float) -> np.ndarray:
    """Mask of points whose mean distance to their ``neighbors`` nearest is within mean + std_ratio x std (PCL/Open3D rule)."""
    if neighbors <= 0 or len(xyz) <= neighbors:
        return np.ones(len(xyz), bool)
    distances, _ = cKDTree(xyz).query(xyz, k=neighbors + 1)
    mean_distance = distances[:, 1:].mean(1)
    return mean_distance <= mean_distance.mean() + std_ratio * mean_distance.std()


def filter_point_map(point_map: PointMap, options: LandmarkOptions) -> PointFilter:
    """Drop bad reprojection, short tracks, statistical outliers, isolated points and the ground; measure the spacing.

    The ground goes because the detector boxes textured floors (carpet, parquet) whenever the camera tilts down,
    and the floor then chains every object standing on it into one cluster; a floor is not a landmark.
    """
    n = len(point_map.xyz)
    track_length = np.bincount(point_map.obs_point, minlength=n)
    good_error = point_map.reprojection_error <= options.max_reprojection_error
    long_track = track_length >= options.min_track_length
    keep = good_error & long_track
    dropped_reprojection = int((~good_error).sum())
    dropped_short_track = int((good_error & ~long_track).sum())

    index = np.flatnonzero(keep)
    inliers = statistical_inliers(point_map.xyz[index], options.outlier_neighbors, options.outlier_std_ratio)
    keep[index[~inliers]] = False
    dropped_outliers = int((~inliers).sum())

    index = np.flatnonzero(keep)
    spacing = point_spacing(point_map.xyz[index], options.spacing_neighbors)
    dropped_isolated = 0
    if options.isolation_radius > 0:
        tree = cKDTree(point_map.xyz[index])
        counts = tree.query_ball_point(point_map.xyz[index], r=options.isolation_radius * spacing, return_length=True)
        isolated = counts - 1 < options.isolation_min_neighbors  # the point itself is in its ball
        keep[index[isolated]] = False
        dropped_isolated = int(isolated.sum())
    ground, dropped_ground = None, 0
    if options.remove_ground and len(point_map.keyframes) >= 2:
        world_from_cam = np.array([kf.world_from_cam for kf in point_map.keyframes])
        index = np.flatnonzero(keep)
        ground = find_ground(point_map.xyz[index], walk_down(world_from_cam), world_from_cam[:, :3, 3],
                             options.ground_threshold * spacing, options.ground_max_tilt_deg,
                             options.ground_min_share, options.plane_iterations, options.plane_seed,
                             options.ground_max_path_slope_deg)
        if ground is not None:
            on_ground = np.zeros(n, bool)
            on_ground[index[ground.inliers]] = True
            keep &= ~on_ground
            dropped_ground = int(on_ground.sum())
            ground.inliers = on_ground  # from here on, over all map points
    return PointFilter(keep=keep, spacing=spacing, dropped_reprojection=dropped_reprojection,
                       dropped_short_track=dropped_short_track, dropped_outliers=dropped_outliers,
                       dropped_isolated=dropped_isolated, dropped_ground=dropped_ground, ground=ground)


# ----------------------------------------------------------------------------------------- ground

def walk_down(world_from_cam: np.ndarray) -> np.ndarray:
    """Unit "down" of a walk, from its (n, 4, 4) camera poses: no gravity sensor needed.

    The mean of the cameras' y axes (OpenCV: y points down in the image) gives the sign; when the camera centres
    span a plane (a walk on one floor), that plane's normal is the direction, since camera pitch (often tilted to
    the floor) biases the mean y axis but not the plane of the path; on a straight path, the mean y axis without
    its component along the path (what pitch adds while walking forward).
    """
    mean_y = world_from_cam[:, :3, 1].mean(0)
    down = mean_y / np.linalg.norm(mean_y)
    axes = path_axes(world_from_cam[:, :3, 3])
    if axes is not None:
        spread, vectors = axes
        if spread[1] > 3 * spread[0] and spread[1] > 0.05 * spread[2]:  # the path spans a plane: its normal is vertical
            normal = vectors[:, 0]
            down = normal if normal @ down >= 0 else -normal
        elif spread[2] > 3 * spread[1]:  # a straight path: pitch towards the floor tilts y along it, so drop that part
            along = vectors[:, 2]
            level = down - (down @ along) * along
            if np.linalg.norm(level) > 0.5:  # y axes not (nearly) along the path
                down = level / np.linalg.norm(level)
    return down


@dataclass
class GroundPlane:
    """The floor (or road): the largest plane near-perpendicular to ``down``, below the cameras."""

    normal: np.ndarray  # (3,) unit, pointing up (towards the cameras)
    point: np.ndarray  # (3,) a point on it
    inliers: np.ndarray  # (N,) bool over the points given: the ground's points


def find_ground(xyz: np.ndarray, down: np.ndarray, camera_centres: np.ndarray, threshold: float,
                max_tilt_deg: float, min_share: float, iterations: int = 500, seed: int = 0,
                max_path_slope_deg: float = 90.0) -> GroundPlane | None:
    """RANSAC over the points below the cameras, keeping only planes within ``max_tilt_deg`` of horizontal and,
    when the camera path has a main direction (its largest spread over 3x its smallest), within
    ``max_path_slope_deg`` of parallel to it: a walk's camera keeps its height over the floor.

    None when the best such plane holds less than ``min_share`` of those points (no visible ground).
    """
    below = np.flatnonzero((xyz - camera_centres.mean(0)) @ down > 0)
    if len(below) < 3:
        return None
    rng = np.random.default_rng(seed)
    candidates = xyz[below]
    min_cos = np.cos(np.radians(max_tilt_deg))
    path_direction = _main_direction(camera_centres)
    max_slope_sin = np.sin(np.radians(max_path_slope_deg)) if path_direction is not None else 1.0
    best_count, best = 0, None
    for _ in range(iterations):
        sample = candidates[rng.choice(len(candidates), 3, replace=False)]
        normal = np.cross(sample[1] - sample[0], sample[2] - sample[0])
        length = np.linalg.norm(normal)
        if length < 1e-12 or abs(normal @ down) / length < min_cos:
            continue
        normal /= length
        if path_direction is not None and abs(normal @ path_direction) > max_slope_sin:
            continue
        count = int((np.abs((candidates - sample[0]) @ normal) < threshold).sum())
        if count > best_count:
            best_count, best = count, (normal, sample[0])
    if best is None or best_count < min_share * len(candidates):
        return None
    normal, point = best
    for _ in range(2):  # least-squares refinement on the inliers
        inliers = np.abs((candidates - point) @ normal) < threshold
        point = candidates[inliers].mean(0)
        _, _, vt = np.linalg.svd(candidates[inliers] - point, full_matrices=False)
        normal = vt[-1]
    normal = -normal if normal @ down > 0 else normal
    return GroundPlane(normal=normal, point=point, inliers=np.abs((xyz - point) @ normal) < threshold)


def path_axes(centres: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The principal axes of camera centres: (spread (3,) ascending, the square roots of their scatter matrix's
    eigenvalues; vectors (3, 3), one axis a column); None for fewer than 3 centres."""
    if len(centres) < 3:
        return None
    centred = centres - centres.mean(0)
    values, vectors = np.linalg.eigh(centred.T @ centred)  # ascending
    return np.sqrt(np.maximum(values, 0)), vectors


def _main_direction(centres: np.ndarray) -> np.ndarray | None:
    """Unit direction of the largest spread of camera centres, when it clearly exceeds the smallest (a path that
    goes somewhere, not a camera turning on the spot)."""
    axes = path_axes(centres)
    if axes is None:
        return None
    spread, vectors = axes
    return vectors[:, 2] if spread[2] > 3 * spread[0] and spread[2] > 0 else None


# ----------------------------------------------------------------------------------------- clustering

def cluster_labelled_points(xyz: np.ndarray, labelled: np.ndarray, eps: float, min_samples: int,
                            max_size: float = 0.0, shrink: float = 0.7, min_eps: float = 0.0) -> np.ndarray:
    """(N,) cluster of every point: DBSCAN over the ``labelled`` point indices; -1 = noise or not labelled.

    DBSCAN chains objects that touch (crates on a table, a bag on a sofa) through thin bridges of points. A
    cluster whose largest extent exceeds ``max_size`` (0 = no limit) is clustered again with eps x ``shrink``, down
    to ``min_eps``: bridges break before the objects do. A cluster still too large at ``min_eps`` stays whole.
    """
    clusters = np.full(len(xyz), -1, np.int64)
    pending = [(np.asarray(labelled, np.int64), eps)]
    next_label = 0
    while pending:
        indices, radius = pending.pop()
        if len(indices) < min_samples:
            continue
        labels = DBSCAN(eps=radius, min_samples=min_samples).fit(xyz[indices]).labels_
        for label in range(labels.max() + 1):
            members = indices[labels == label]
            smaller = radius * shrink
            if max_size > 0 and smaller >= min_eps and largest_extent(xyz[members]) > max_size:
                pending.append((members, smaller))
                continue
            clusters[members] = next_label
            next_label += 1
    return _renumber_by_first_point(clusters)


def _renumber_by_first_point(clusters: np.ndarray) -> np.ndarray:
    """Cluster ids 0..k-1 in the order of their lowest point index (independent of the split order)."""
    out = np.full_like(clusters, -1)
    valid = clusters >= 0
    _, first = np.unique(clusters[valid], return_index=True)
    old_ids = clusters[valid][np.sort(first)]
    mapping = {int(old): new for new, old in enumerate(old_ids)}
    out[valid] = [mapping[int(c)] for c in clusters[valid]]
    return out


def largest_extent(xyz: np.ndarray) -> float:
    """Largest side of the points' principal-axis box (0 for a single point)."""
    if len(xyz) < 2:
        return 0.0
    centred = xyz - xyz.mean(0)
    values, vectors = np.linalg.eigh(centred.T @ centred)
    return float(np.ptp(centred @ vectors, axis=0).max())


@dataclass
class Group:
    """One physical landmark before description: its clusters, points and views."""

    clusters: list[int]
    points: np.ndarray  # point indices (sorted): every point of its clusters
    views: list[View]

    @property
    def keyframes(self) -> list[int]:
        return sorted({v.keyframe for v in self.views})


@dataclass
class Grouping:
    """The landmarks found and what happened to every view."""

    groups: list[Group]
    point_cluster: np.ndarray  # (N,) DBSCAN cluster per point, -1 = none
    eps: float  # map units
    views_in: int  # views given
    views_assigned: int  # views of one object, as detected
    views_split: int  # views over several distant objects, split ...
    views_from_splits: int  # ... into this many views
    views_rejected_straddling: int  # views over several distant objects, rejected (split off or parts too small)
    views_rejected_noise: int  # views whose points are mostly DBSCAN noise
    groups_dropped_small: int  # landmarks with too few views or keyframes
    joins_refused: int  # cluster joins a view asked for that would exceed max_landmark_size
    cluster_gaps: dict[tuple[int, int], float] = field(default_factory=dict, repr=False)


def points_by_cluster(point_cluster: np.ndarray) -> dict[int, np.ndarray]:
    """Cluster id -> its point indices (ascending), for every cluster >= 0: one sort, not a scan per cluster."""
    clustered = np.flatnonzero(point_cluster >= 0)
    order = clustered[np.argsort(point_cluster[clustered], kind="stable")]
    ids, first = np.unique(point_cluster[order], return_index=True)
    return {int(c): part for c, part in zip(ids, np.split(order, first[1:]))}


def cluster_gap(xyz: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Shortest distance between two point sets (indices into ``xyz``)."""
    small, large = (a, b) if len(a) <= len(b) else (b, a)
    distances, _ = cKDTree(xyz[large]).query(xyz[small], k=1)
    return float(distances.min())


def _components(nodes: list[int], linked) -> list[list[int]]:
    """Connected components of ``nodes`` under the symmetric predicate ``linked(a, b)``."""
    remaining = list(nodes)
    components = []
    while remaining:
        stack, component = [remaining.pop(0)], []
        while stack:
            node = stack.pop()
            component.append(node)
            for other in [o for o in remaining if linked(node, o)]:
                remaining.remove(other)
                stack.append(other)
        components.append(sorted(component))
    return components


def _sub_view(view: View, mask: np.ndarray, view_id: int) -> View:
    """The part of ``view`` whose points are in ``mask``; its box shrunk to those points' pixels (within the box)."""
    xy = view.xy[mask]
    x0, y0, x1, y1 = view.box
    # The points' bounding box, grown by half a point spacing in pixels so edge points stay inside (x < x1).
    margin = 0.5 * max(1.0, np.sqrt((np.ptp(xy[:, 0]) + 1) * (np.ptp(xy[:, 1]) + 1) / max(1, len(xy))))
    box: Box = (max(x0, float(xy[:, 0].min()) - margin), max(y0, float(xy[:, 1].min()) - margin),
                min(x1, float(xy[:, 0].max()) + margin), min(y1, float(xy[:, 1].max()) + margin))
    return View(view_id=view_id, keyframe=view.keyframe, box=box, detector_box=view.detector_box,
                points=view.points[mask], xy=xy)


def group_views(views: list[View], point_cluster: np.ndarray, xyz: np.ndarray, spacing: float,
                options: LandmarkOptions) -> Grouping:
    """Landmarks = clusters linked by the views that see them (see the module docstring).

    Views are taken in order (keyframe order), so the result is deterministic. A view joins the near clusters it
    covers unless the joined landmark would exceed ``max_landmark_size``; it then keeps only the clusters it could
    join (the rest of its points are dropped from it, and its box shrinks to what is left).
    """
    cluster_points = points_by_cluster(point_cluster)
    gaps: dict[tuple[int, int], float] = {}
    max_size = options.max_landmark_size * spacing

    def near(a: int, b: int) -> bool:
        key = (min(a, b), max(a, b))
        if key not in gaps:
            gaps[key] = cluster_gap(xyz, cluster_points[a], cluster_points[b])
        return gaps[key] < options.join_gap * spacing

    parent = {c: c for c in cluster_points}  # union-find over clusters
    root_points = dict(cluster_points)  # root -> all points of its clusters
    refused = 0

    def find(c: int) -> int:
        while parent[c] != c:
            parent[c] = parent[parent[c]]
            c = parent[c]
        return c

    def join(component: list[int]) -> list[int]:
        """Union the component's clusters into one landmark as far as the size limit allows; the joined ones."""
        nonlocal refused
        joined = [component[0]]
        for c in component[1:]:
            a, b = find(component[0]), find(c)
            if a != b:
                union = np.concatenate([root_points[a], root_points[b]])
                if max_size > 0 and largest_extent(xyz[union]) > max_size:
                    refused += 1
                    continue
                parent[b] = a
                root_points[a] = union
                del root_points[b]
            joined.append(c)
        return joined

    assigned: list[tuple[View, int]] = []  # (view, one of its clusters)
    counts = dict(assigned=0, split=0, from_splits=0, straddling=0, noise=0)
    next_id = max((v.view_id for v in views), default=-1) + 1
    for view in views:
        labels = point_cluster[view.points]
        clustered = labels >= 0
        if clustered.sum() < options.min_view_points:
            counts["noise"] += 1
            continue
        ids, sizes = np.unique(labels[clustered], return_counts=True)
        significant = [int(c) for c, n in zip(ids, sizes) if n >= options.view_min_share * clustered.sum()]
        parts = [component for component in _components(significant, near)
                 if np.isin(labels, component).sum() >= options.min_view_points]
        if not parts:
            counts["noise"] += 1
            continue
        if len(parts) > 1 and not options.split_straddling_views:
            counts["straddling"] += 1  # several distant objects under one box: rejected, never merged
            continue
        # One part: the view's object (stray clusters dropped). Several: one view per object, never merged.
        pieces = []
        for component in parts:
            mask = np.isin(labels, join(component))
            if mask.sum() >= options.min_view_points:
                pieces.append((mask, component[0]))
        if not pieces:
            counts["noise"] += 1
            continue
        if len(parts) == 1:
            mask, cluster = pieces[0]
            assigned.append((view if mask.all() else _sub_view(view, mask, view.view_id), cluster))
            counts["assigned"] += 1
            continue
        counts["split"] += 1
        for mask, cluster in pieces:
            assigned.append((_sub_view(view, mask, next_id), cluster))
            next_id += 1
            counts["from_splits"] += 1

    by_root: dict[int, list[View]] = {}
    for view, c in assigned:
        by_root.setdefault(find(c), []).append(view)
    clusters_of: dict[int, list[int]] = {}  # root -> its clusters, ascending (one pass, not one per root)
    for c in sorted(cluster_points):
        clusters_of.setdefault(find(c), []).append(c)
    groups, dropped_small = [], 0
    for root, root_views in by_root.items():
        clusters = clusters_of[root]
        group = Group(clusters=clusters, points=np.sort(root_points[root]),
                      views=sorted(root_views, key=lambda v: (v.keyframe, v.view_id)))
        if len(group.views) < options.min_landmark_views or len(group.keyframes) < options.min_landmark_keyframes:
            dropped_small += 1
            continue
        groups.append(group)
    # Recording order of first sighting: landmark ids follow the walk.
    groups.sort(key=lambda g: (g.views[0].keyframe, g.clusters[0]))
    return Grouping(groups=groups, point_cluster=point_cluster, eps=options.cluster_eps * spacing,
                    views_in=len(views), views_assigned=counts["assigned"], views_split=counts["split"],
                    views_from_splits=counts["from_splits"], views_rejected_straddling=counts["straddling"],
                    views_rejected_noise=counts["noise"], groups_dropped_small=dropped_small,
                    joins_refused=refused, cluster_gaps=gaps)


# ----------------------------------------------------------------------------------------- planes

@dataclass
class PlaneFit:
    """The best RANSAC plane of a landmark's points, refined by least squares on its inliers."""

    normal: np.ndarray  # (3,) unit
    point: np.ndarray  # (3,) centroid of the inliers
    inliers: np.ndarray  # (n,) bool over the points given
    inlier_share: float
    thickness: float  # smallest / middle principal extent (std) of the inliers: ~0 for a flat patch

    def is_planar(self, min_inliers: float, max_thickness: float) -> bool:
        return self.inlier_share >= min_inliers and self.thickness <= max_thickness


def fit_plane(xyz: np.ndarray, threshold: float, iterations: int = 500, seed: int = 0) -> PlaneFit | None:
    """RANSAC plane through (n, 3) points (inlier distance ``threshold``, map units); None for fewer than 3 points."""
    if len(xyz) < 3:
        return None
    rng = np.random.default_rng(seed)
    centred = xyz - xyz.mean(0)
    best_count, best_normal, best_point = -1, None, None
    for _ in range(iterations):
        sample = xyz[rng.choice(len(xyz), 3, replace=False)]
        normal = np.cross(sample[1] - sample[0], sample[2] - sample[0])
        length = np.linalg.norm(normal)
        if length < 1e-12:
            continue
        normal /= length
        count = int((np.abs((xyz - sample[0]) @ normal) < threshold).sum())
        if count > best_count:
            best_count, best_normal, best_point = count, normal, sample[0]
    if best_normal is None:  # every sample degenerate: the points lie on a line
        _, _, vt = np.linalg.svd(centred, full_matrices=False)
        best_normal, best_point = vt[-1], xyz.mean(0)
    inliers = np.abs((xyz - best_point) @ best_normal) < threshold
    # Least-squares refinement on the inliers (the smallest principal axis), then the final inlier set.
    for _ in range(2):
        subset = xyz[inliers] if inliers.sum() >= 3 else xyz
        centroid = subset.mean(0)
        _, singular, vt = np.linalg.svd(subset - centroid, full_matrices=False)
        best_normal, best_point = vt[-1], centroid
        inliers = np.abs((xyz - best_point) @ best_normal) < threshold
    thickness = float(singular[2] / singular[1]) if singular[1] > 0 else 1.0
    return PlaneFit(normal=best_normal / np.linalg.norm(best_normal), point=best_point, inliers=inliers,
                    inlier_share=float(inliers.mean()), thickness=thickness)


def orient_towards(normal: np.ndarray, center: np.ndarray, camera_centres: np.ndarray) -> np.ndarray:
    """``normal`` or its opposite, whichever points towards most of the cameras that saw the landmark."""
    votes = np.sign((camera_centres - center) @ normal)
    return normal if votes.sum() >= 0 else -normal


def surrounding_points(xyz: np.ndarray, keep: np.ndarray, groups: list[Group], radius: float) -> list[np.ndarray]:
    """Per group, the kept points outside every group within ``radius`` of one of its points (sorted indices).

    Each such point goes to the group of its nearest group point, so no point is given twice.
    """
    from scipy.spatial import cKDTree

    result = [np.zeros(0, dtype=np.int64) for _ in groups]
    if radius <= 0 or not groups:
        return result
    members = np.concatenate([g.points for g in groups])
    owner = np.concatenate([np.full(len(g.points), k) for k, g in enumerate(groups)])
    candidates = np.nonzero(keep)[0]
    candidates = candidates[~np.isin(candidates, members)]
    if not len(candidates) or not len(members):
        return result
    distance, nearest = cKDTree(xyz[members]).query(xyz[candidates], distance_upper_bound=radius)
    near = np.isfinite(distance)
    # One sort by owner, then slices: a scan of every candidate per group is quadratic in a long walk.
    near_candidates, near_owner = candidates[near], owner[nearest[near]]
    order = np.lexsort((near_candidates, near_owner))
    bounds = np.searchsorted(near_owner[order], np.arange(len(groups) + 1))
    for k in range(len(groups)):
        result[k] = near_candidates[order[bounds[k]:bounds[k + 1]]]
    return result
