"""New 3-D points from frames registered with fixed poses (the frames between keyframes), with pycolmap.

PnP registration (:mod:`mapper.sfm.register`) only adds observations to the keyframes' points, so a keyframe walk
had a quarter of an every-frame build's points (hololens-000: 9,749 against 39,340) and lost landmarks. Here every
registered frame's verified matches (with its neighbouring keyframes, and the keyframes' own matches) are
triangulated into new points and extend existing tracks, with every pose held fixed:

1. the database's correspondence graph over the registered frames (``pycolmap.DatabaseCache``, read once);
2. ``pycolmap.IncrementalTriangulator.triangulate_image`` for each newly registered frame, in recording order
   (creates points, continues tracks, merges tracks the frame bridges), then the tracks completed and merged;
3. the points created or changed are filtered by reprojection error and triangulation angle
   (``ObservationManager.filter_points3D``), then, optionally, refined by a bounded bundle adjustment of those
   points alone (poses and intrinsics constant: each point's problem is independent of the others), filtered
   again.

The poses and the camera are never changed, so the trajectory (and its ATE) is the registration's.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import pycolmap

from mapper.console import native_log_to


@dataclass
class TriangulationReport:
    """What the triangulation of the registered frames did."""

    points_before: int = 0
    points_after: int = 0
    created_observations: int = 0  # observations triangulate_image made (new points, continued and merged tracks)
    completed_observations: int = 0  # added by completing and merging tracks afterwards
    filtered_observations: int = 0  # removed by the reprojection-error / angle filters
    adjusted_points: int = 0  # points the bounded bundle adjustment refined (0: none ran)
    seconds: dict = field(default_factory=dict)  # "graph", "triangulation", "filter", "adjustment"


def triangulate_registered(reconstruction: pycolmap.Reconstruction, cache: pycolmap.DatabaseCache,
                           image_ids: list[int], *, max_error_px: float, min_angle_deg: float,
                           ba_iterations: int, transitivity: int, seed: int,
                           log_path: Path | None = None) -> TriangulationReport:
    """Triangulate the verified matches of the registered images ``image_ids`` into ``reconstruction`` (changed in
    place; every pose and the camera fixed), as the module says. ``cache``: the database's images and verified
    matches over every registered frame (``pycolmap.DatabaseCache``); ``max_error_px`` / ``min_angle_deg``: the
    filters of the created and changed points; ``ba_iterations``: the Ceres iterations of the points' bundle
    adjustment (0: none); ``transitivity``: how many match chains are followed to find a keypoint's other views
    (through the keyframes' own matches: longer tracks without more matching)."""
    report = TriangulationReport(points_before=reconstruction.num_points3D())
    start = time.perf_counter()
    graph = cache.correspondence_graph
    manager = pycolmap.ObservationManager(reconstruction, graph)
    triangulator = pycolmap.IncrementalTriangulator(graph, reconstruction, manager)
    options = pycolmap.IncrementalTriangulatorOptions()
    options.random_seed = seed
    options.complete_max_reproj_error = max_error_px
    options.merge_max_reproj_error = max_error_px
    options.max_transitivity = transitivity
    report.seconds["graph"] = time.perf_counter() - start

    start = time.perf_counter()
    with native_log_to(log_path):
        for image_id in image_ids:
            report.created_observations += triangulator.triangulate_image(options, image_id)
        report.completed_observations += triangulator.complete_all_tracks(options)
        report.completed_observations += triangulator.merge_all_tracks(options)
    changed = set(triangulator.get_modified_points3D())
    report.seconds["triangulation"] = time.perf_counter() - start

    start = time.perf_counter()
    report.filtered_observations += manager.filter_points3D(max_error_px, min_angle_deg, changed)
    report.seconds["filter"] = time.perf_counter() - start
    if ba_iterations > 0:
        start = time.perf_counter()
        changed = {p for p in changed if reconstruction.exists_point3D(p)}
        report.adjusted_points = _adjust_points(reconstruction, changed, ba_iterations, log_path)
        report.filtered_observations += manager.filter_points3D(max_error_px, min_angle_deg, changed)
        report.seconds["adjustment"] = time.perf_counter() - start
    reconstruction.update_point_3d_errors()
    report.points_after = reconstruction.num_points3D()
    return report


def _adjust_points(reconstruction: pycolmap.Reconstruction, point_ids: set[int], iterations: int,
                   log_path: Path | None) -> int:
    """A bundle adjustment of ``point_ids`` alone: only variable points in the configuration, so every observing
    image enters with its pose constant, and the camera constant. One thread (bitwise repeatable)."""
    if not point_ids:
        return 0
    config = pycolmap.BundleAdjustmentConfig()
    for point_id in sorted(point_ids):
        config.add_variable_point(point_id)
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = False
    options.refine_principal_point = False
    options.refine_extra_params = False
    options.refine_rig_from_world = False
    options.refine_sensor_from_rig = False
    options.print_summary = False
    options.ceres.solver_options.num_threads = 1
    options.ceres.solver_options.max_num_iterations = iterations
    with native_log_to(log_path):
        pycolmap.create_default_bundle_adjuster(options, config, reconstruction).solve()
    return len(point_ids)
