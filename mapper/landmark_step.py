"""Step: from the SfM point map and the detector's boxes to physical landmarks (issue 4; paper section 3 steps
1-4 and 3.2).

``build_landmarks`` runs, in order:

1. ``landmarks.grouping.filter_point_map`` -- drop unreliable points, measure the point spacing (the length unit);
2. ``landmarks.labeling.label_views`` -- every box's observed points get the view's id;
3. ``landmarks.grouping.cluster_labelled_points`` + ``group_views`` -- 3-D clusters, views linked into landmarks,
   straddling views split;
4. ``landmarks.grouping.fit_plane`` -- planar or compact, normal towards the cameras;
5. ``landmarks.patches`` -- every view's patch cut from its frame, combined (HSV + NCC), representatives kept;
6. ``landmarks.describe`` -- the descriptor of each landmark, its views and the landmark-landmark edges;
7. the floor found by step 1 becomes one more landmark, of kind "ground" (no views, no patches, no edges): its
   long-track points are what localization matches when the robot faces the other way,

and writes ``OUT/landmarks_gallery.png`` (one row of representative patches per landmark, like the paper's
Fig. 7), ``OUT/landmarks_topdown.png`` (landmarks over the trajectory, from above, like Fig. 2 and 4) and
``OUT/landmarks_summary.json``. It returns the :class:`LandmarkMap` and a :class:`LandmarkSummary`.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
from matplotlib.collections import PolyCollection

from export.figures import figure_png, new_figure
from export.files import write_bytes_atomic, write_text_atomic
from export.style import kind_hex
from landmarks.carry import carry_landmark_ids
from landmarks.changes import ChangeOptions, compute_evidence, judge_changes, status_counts
from landmarks.describe import (camera_centre, colour_name, covisibility_edges, landmark_view, max_baseline,
                                oriented_box, route_edges)
from landmarks.grouping import (Group, GroundPlane, Grouping, PointFilter, cluster_labelled_points, filter_point_map,
                                fit_plane, group_views, orient_towards, surrounding_points, walk_down)
from landmarks.labeling import Labelling, View, boxes_by_frame, label_views
from landmarks.landmark_options import LandmarkOptions
from landmarks.options import DetectorOptions
from landmarks.patches import (combine_patches, crop, decode_png, downscale, hsv_histogram, ncc_vector, png_bytes,
                               select_representatives)
from landmarks.types import (EDGE_COVISIBILITY, EDGE_ROUTE, KIND_COMPACT, KIND_GROUND, KIND_PLANAR, WALK_SEPARATOR,
                             Keyframe, Landmark, LandmarkMap, LandmarkPoint, MapWalk, Patch, PointMap,
                             walk_label_of_source)
from mapper.console import Stage
from mapper.errors import InputError
from mapper.traversal import Traversal

GALLERY_FILE = "landmarks_gallery.png"
TOPDOWN_FILE = "landmarks_topdown.png"
SUMMARY_FILE = "landmarks_summary.json"
UNITS = ("metres", "unscaled")
GALLERY_PATCH_HEIGHT = 72  # pixels of one patch in the gallery
# Landmarks drawn in the gallery PNG at most (those with the most views): one axes per row makes the figure's cost
# grow faster than its rows (800 rows: 96 s and a 20 MB PNG); the report's gallery lists every landmark.
GALLERY_MAX_ROWS = 100


@dataclass
class LandmarkSummary:
    """What :func:`build_landmarks` found, with the figures issue 4 asks for."""

    units: str
    sfm_points: int  # points of the SfM model
    filtered_points: int  # points left by the map filter
    point_spacing: float  # map units
    cluster_eps: float  # map units
    boxes: int  # detector boxes read
    boxes_unregistered: int
    boxes_too_few_points: int
    views: int  # views labelled (boxes with enough observed points)
    views_split: int  # views over several distant objects, split
    views_rejected: int  # views of DBSCAN noise or straddling views rejected
    landmarks: int  # the detector's landmarks (planar + compact; the ground is counted apart)
    planar: int
    compact: int
    ground_points: int  # points of the ground landmark (0: none stored)
    landmark_points: int  # 3-D points kept in landmarks, the ground's included (what the map file stores)
    landmark_views: int  # views kept in landmarks
    patches: int  # representative patches kept
    patches_in: int  # patches cut (one per kept view) before combination
    median_views: float  # per landmark
    median_keyframes: float  # distinct keyframes per landmark
    baseline_share: float | None  # share of landmarks seen from keyframes >= baseline apart (None: unscaled map or none)
    baseline: float  # that distance, metres (LandmarkOptions.baseline_metres)
    covisibility_edges: int
    route_edges: int
    seconds: float
    gallery_path: Path | None = None
    topdown_path: Path | None = None
    summary_path: Path | None = None
    filter_counts: dict[str, int] = field(default_factory=dict)
    # landmarks per change status, the last walk against the others ({} for a map of one walk)
    changes: dict[str, int] = field(default_factory=dict)
    changes_judged: str = ""  # the judged walk's label ("" for one walk)
    changes_seconds: float = 0.0  # the evidence and the judgement

    @property
    def points_kept_share(self) -> float:
        return self.landmark_points / self.sfm_points if self.sfm_points else 0.0

    def to_dict(self) -> dict:
        """Plain figures; written files by name (they sit in the output folder, which a build renames)."""
        out = {k: (v.name if isinstance(v, Path) else v) for k, v in self.__dict__.items()}
        out["points_kept_share"] = self.points_kept_share
        return out

    def format_summary(self) -> str:
        unit = "m" if self.units == "metres" else "units"
        baseline = ("baseline share n/a (unscaled map)" if self.baseline_share is None
                    else f"{100 * self.baseline_share:.0f} % seen from keyframes >= {self.baseline:.2f} m apart")
        lines = [
            f"landmarks: {self.landmarks} ({self.planar} planar, {self.compact} compact) from {self.views} views of "
            f"{self.boxes} boxes; median {self.median_views:g} views and {self.median_keyframes:g} keyframes per "
            f"landmark; {baseline}; ground: {self.ground_points} points",
            f"points: {self.landmark_points} landmark points of {self.sfm_points} SfM points "
            f"({100 * self.points_kept_share:.1f} %); spacing {self.point_spacing:.3f} {unit}, "
            f"DBSCAN eps {self.cluster_eps:.3f} {unit}",
            f"views: {self.views_split} split (box over distant objects), {self.views_rejected} rejected; "
            f"patches: {self.patches} kept of {self.patches_in}; edges: {self.covisibility_edges} co-visibility, "
            f"{self.route_edges} route",
        ]
        if self.changes:
            lines.append(f"changes (walk {self.changes_judged} against the earlier walks): "
                         + ", ".join(f"{n} {status}" for status, n in self.changes.items()))
        written = [p for p in (self.gallery_path, self.topdown_path, self.summary_path) if p]
        if written:
            lines.append("wrote: " + ", ".join(str(p) for p in written))
        return "\n".join(lines)


def build_landmarks(point_map: PointMap, traversal: Traversal, detections: list[dict],
                    options: LandmarkOptions | None = None, out_dir: str | os.PathLike | None = None,
                    units: str = "unscaled", progress: bool = True, detector_options: DetectorOptions | None = None,
                    sift_options: dict | None = None, walks: list[dict] | None = None,
                    carry_from: LandmarkMap | None = None,
                    change_options: ChangeOptions | None = None) -> tuple[LandmarkMap, LandmarkSummary]:
    """Landmarks of one walk or a site: (the landmark map, its summary); writes the gallery, top-down plot and summary.

    ``detections``: the records of ``detections.jsonl`` (``mapper.detect.read_detections``), frames named as in
    ``point_map.keyframes``. ``units``: "metres" for a map aligned to metric priors, else "unscaled".
    ``out_dir`` None writes nothing. ``detector_options`` (the detector that made ``detections``) and
    ``sift_options`` (``max_num_features``, ``sift_peak_threshold`` of the map's SIFT) are recorded in the map with
    the patch test's options, for the localizer to repeat (:func:`recorded_build_options`); None records none.
    ``walks``: the walks of the map (map file 1.4), each ``{"label", "source", "frames", "component"}`` (and
    optionally ``"walk_id"``, else its position + 1), whose frames are named ``LABEL/IMAGE`` when there are two or
    more; None: one walk, the traversal (:func:`map_walks`). ``carry_from``: the earlier map of an ``lmap extend``,
    whose landmarks keep their ids (``landmarks.carry.carry_landmark_ids``, before the figures are drawn).
    Every landmark gets its evidence per walk and its change status, the last walk against the others
    (:func:`judge_walk_changes`; ``change_options`` None: the defaults); in a map of one walk every status is
    "unknown" (nothing to compare).
    """
    started = time.perf_counter()
    map_walk_list = map_walks(walks, traversal)
    keyframes_with_walks = keyframes_in_walks(point_map.keyframes, map_walk_list)
    options = options or LandmarkOptions()
    try:
        options.validate()
    except ValueError as error:
        raise InputError(str(error)) from None
    if units not in UNITS:
        raise InputError(f"units {units!r}: expected one of {', '.join(UNITS)}")
    if len(point_map.xyz) <= options.spacing_neighbors:
        raise InputError(f"the SfM model has {len(point_map.xyz)} points: too few to find landmarks "
                         f"(at least {options.spacing_neighbors + 1})")

    try:
        point_filter = filter_point_map(point_map, options)
    except ValueError as error:
        raise InputError(f"landmarks: {error}") from None
    frame_boxes = boxes_by_frame(detections)
    labelling = label_views(point_map, frame_boxes, options.min_view_points, options.box_grow, point_filter.keep)
    spacing = point_filter.spacing
    point_cluster = cluster_labelled_points(point_map.xyz, labelling.labelled_points(), options.cluster_eps * spacing,
                                            options.cluster_min_samples, options.max_landmark_size * spacing,
                                            options.split_shrink, options.split_min_eps * spacing)
    grouping = group_views(labelling.views, point_cluster, point_map.xyz, point_filter.spacing, options)

    crops = cut_patches(traversal, point_map, grouping.groups, options.patch_ncc_size, progress,
                        max_side=options.patch_max_side)
    surroundings = surrounding_points(point_map.xyz, point_filter.keep, grouping.groups,
                                      options.match_point_radius * spacing)
    records = PointRecords(point_map, options.extra_descriptors)
    landmark_map = describe_groups(point_map, grouping, crops, point_filter.spacing, options, units, records,
                                   surroundings)
    if options.store_ground and point_filter.ground is not None:
        add_ground(landmark_map, records, point_filter.ground, options)
    landmark_map.walks, landmark_map.keyframes = map_walk_list, keyframes_with_walks
    if carry_from is not None:
        carry_landmark_ids(carry_from, landmark_map)
    landmark_map.build_options = recorded_build_options(options, detector_options, sift_options)
    evidence_started = time.perf_counter()
    judge_walk_changes(landmark_map, point_map, frame_boxes, traversal, change_options or ChangeOptions())
    evidence_seconds = time.perf_counter() - evidence_started
    summary = summarize(landmark_map, point_map, point_filter, labelling, grouping, options, units,
                        patches_in=len(crops), seconds=time.perf_counter() - started)
    summary.changes_seconds = evidence_seconds
    if out_dir is not None:
        out_dir = Path(out_dir)
        summary.gallery_path = out_dir / GALLERY_FILE
        summary.topdown_path = out_dir / TOPDOWN_FILE
        summary.summary_path = out_dir / SUMMARY_FILE
        write_bytes_atomic(summary.gallery_path, gallery_png(landmark_map))
        write_bytes_atomic(summary.topdown_path, topdown_png(landmark_map, point_map, point_filter.keep))
        write_text_atomic(summary.summary_path, json.dumps(summary.to_dict(), indent=2) + "\n")
    return landmark_map, summary


# ----------------------------------------------------------------------------------------- changes

def judge_walk_changes(landmark_map: LandmarkMap, point_map: PointMap, frame_boxes: dict, traversal: Traversal,
                       options: ChangeOptions) -> None:
    """``landmark_map.evidence`` (every landmark and walk) and ``landmark_map.changes`` (the last walk judged
    against the others), in place; the patch test reads the traversal's frames (``landmarks.changes``). A map of
    one walk has nothing to compare: its evidence comes from the points alone (no frame read again) and every
    landmark is "unknown"."""
    frames = {frame.name: frame for frame in traversal.frames}

    def read_image(name: str) -> np.ndarray | None:
        return traversal.read(frames[name]) if name in frames else None

    several = len(landmark_map.walks_or_implicit()) >= 2
    try:
        landmark_map.evidence = compute_evidence(landmark_map, point_map, frame_boxes,
                                                 read_image if several else None, options)
        landmark_map.changes = judge_changes(landmark_map, landmark_map.evidence, None, options)
    except ValueError as error:  # an option out of range
        raise InputError(str(error)) from None
    if several:  # what lmap changes --since judges again with (build_options section "changes"; None: not set)
        landmark_map.build_options["changes"] = {k: v for k, v in options.to_dict().items() if v is not None}


# ----------------------------------------------------------------------------------------- walks

def map_walks(walks: list[dict] | None, traversal: Traversal) -> list[MapWalk]:
    """The map's walks from ``build_landmarks``' ``walks`` (None: one walk, the traversal, labelled by
    ``landmarks.types.walk_label_of_source``), checked: labels one word without "/", unique; counts >= 0."""
    if walks is None:
        source = str(traversal.source)
        return [MapWalk(walk_id=1, label=walk_label_of_source(source), source=source, frames=len(traversal.frames),
                        component=0)]
    out = []
    for position, walk in enumerate(walks):
        label = walk.get("label")
        if not isinstance(label, str) or not label or WALK_SEPARATOR in label or any(ch.isspace() or ord(ch) < 32
                                                                                     for ch in label):
            raise InputError(f"walk {position + 1}: label {label!r} must be one word without '{WALK_SEPARATOR}'")
        numbers = {key: walk.get(key, default) for key, default in (("walk_id", position + 1), ("frames", 0),
                                                                    ("component", 0))}
        if any(isinstance(v, bool) or not isinstance(v, int) or v < 0 for v in numbers.values()):
            raise InputError(f"walk {label}: walk_id, frames and component must be integers >= 0, got {numbers}")
        source = walk.get("source")
        out.append(MapWalk(label=label, source=None if source is None else str(source), **numbers))
    for what in ("label", "walk_id"):
        values = [getattr(w, what) for w in out]
        if len(set(values)) != len(values):
            raise InputError(f"walks: a {what} is given twice ({', '.join(map(str, values))})")
    return out


def keyframes_in_walks(keyframes: list[Keyframe], walks: list[MapWalk]) -> list[Keyframe]:
    """Copies of ``keyframes`` with their walk: the only walk's, or (two or more walks) the walk whose label is the
    name's ``LABEL/`` prefix."""
    if len(walks) == 1:
        return [replace(k, walk_id=walks[0].walk_id) for k in keyframes]
    by_label = {w.label: w.walk_id for w in walks}
    out = []
    for keyframe in keyframes:
        label, separator, image = keyframe.name.partition(WALK_SEPARATOR)
        if not separator or not image or label not in by_label:
            raise InputError(f"keyframe {keyframe.name}: in a map of {len(walks)} walks every frame is named "
                             f"LABEL/IMAGE with one of the labels {', '.join(sorted(by_label))}")
        out.append(replace(keyframe, walk_id=by_label[label]))
    return out


# ----------------------------------------------------------------------------------------- patches

@dataclass
class ViewPatch:
    """The patch of one view, as the combination needs it."""

    image: np.ndarray  # BGR crop of the view's box, a copy at most the stored size (the frame is not kept alive)
    histogram: np.ndarray  # HSV histogram
    ncc: np.ndarray  # NCC vector (grey, resized, zero mean, unit norm)


def cut_patches(traversal: Traversal, point_map: PointMap, groups: list[Group], ncc_size: int,
                progress: bool = True, max_side: int = 0) -> dict[int, ViewPatch]:
    """view_id -> its patch, for every view of every group; each frame is read once.

    Each patch's image is kept downscaled to ``max_side`` (what :func:`png_bytes` would store, so the PNG is the
    same) and copied: a slice would keep its whole frame in memory, 0.6 MB a keyframe over a long walk.
    """
    frames = {frame.name: frame for frame in traversal.frames}
    views_by_keyframe: dict[int, list[View]] = {}
    for group in groups:
        for view in group.views:
            views_by_keyframe.setdefault(view.keyframe, []).append(view)
    patches: dict[int, ViewPatch] = {}
    with Stage("landmark patches", total=len(views_by_keyframe), quiet=not progress) as stage:
        for keyframe, views in sorted(views_by_keyframe.items()):
            name = point_map.keyframes[keyframe].name
            if name not in frames:
                raise InputError(f"keyframe {name} of the map is not a frame of the traversal {traversal.source}")
            image = traversal.read(frames[name])
            for view in views:
                patch = crop(image, view.box)
                patches[view.view_id] = ViewPatch(downscale(patch, max_side).copy(), hsv_histogram(patch),
                                                  ncc_vector(patch, ncc_size))
            stage.advance()
    return patches


# ----------------------------------------------------------------------------------------- description

def describe_groups(point_map: PointMap, grouping: Grouping, crops: dict[int, ViewPatch], spacing: float,
                    options: LandmarkOptions, units: str, records: "PointRecords",
                    surroundings: list[np.ndarray] | None = None) -> LandmarkMap:
    """The landmark map: landmarks with points, views, patches, and the edges between them.

    ``surroundings[k]``: more point indices stored with landmark k for matching (not used for its geometry).
    """
    keyframes = point_map.keyframes
    landmarks, points, views, patches = [], [], [], []
    frames_seen: dict[int, list[int]] = {}
    for landmark_id, group in enumerate(grouping.groups):
        xyz = point_map.xyz[group.points]
        kf_ids = group.keyframes
        camera_centres = np.array([camera_centre(keyframes[k]) for k in kf_ids])
        plane = None
        if len(xyz) >= options.plane_min_points:
            plane = fit_plane(xyz, options.plane_threshold * spacing, options.plane_iterations, options.plane_seed)
        planar = plane is not None and plane.is_planar(options.plane_min_inliers, options.plane_max_thickness)
        normal = orient_towards(plane.normal, plane.point, camera_centres) if planar else None
        centre, axes, extent = oriented_box(xyz, options.extent_percentile, normal)

        view_histograms = np.array([crops[v.view_id].histogram for v in group.views])
        mean_histogram = view_histograms.mean(0).astype(np.float32)
        lm_patches = combine_landmark_patches(landmark_id, group, crops, keyframes, options, len(patches))
        patches.extend(lm_patches)

        landmarks.append(Landmark(
            landmark_id=landmark_id, kind=KIND_PLANAR if planar else KIND_COMPACT, center=centre, axes=axes,
            extent=extent, normal=normal, colour_name=colour_name(mean_histogram), hsv_histogram=mean_histogram,
            size=float(extent.max()), num_views=len(group.views),
            keyframe_ids=[keyframes[k].keyframe_id for k in kf_ids],
            point_ids=[]))
        stored = np.union1d(group.points, surroundings[landmark_id]) if surroundings else group.points
        landmarks[-1].point_ids = [int(point_map.point_ids[i]) for i in stored]
        points.extend(records.point(i, landmark_id) for i in stored)
        in_landmark = set(group.points.tolist())
        for view in group.views:
            num_points = sum(int(p) in in_landmark for p in view.points)
            views.append(landmark_view(landmark_id, keyframes[view.keyframe], view.box, num_points, centre))
        frames_seen[landmark_id] = [keyframes[k].index for k in kf_ids]

    edges = covisibility_edges(landmarks, options.covisibility_min_keyframes)
    edges += route_edges(landmarks, frames_seen, options.route_max_gap)
    meta = {"landmark_options": json.dumps(options.to_dict(), sort_keys=True),
            "landmark_point_spacing": f"{spacing:.6g}"}
    return LandmarkMap(units=units, cameras=point_map.cameras or [point_map.camera], keyframes=list(keyframes), landmarks=landmarks,
                       points=points, views=views, patches=patches, edges=edges, meta=meta)


# The patch test's options (paper 3.2) that the localizer repeats on its query boxes; the map records them.
RECORDED_PATCH_OPTIONS = ("patch_histogram_min", "patch_ncc_min", "patch_ncc_size", "patch_linkage")


def recorded_build_options(options: LandmarkOptions, detector_options: DetectorOptions | None,
                           sift_options: dict | None) -> dict[str, dict]:
    """The map file's ``build_options``: section -> {option: value} (docs/map-format.md, Build options)."""
    recorded = {"patches": {name: getattr(options, name) for name in RECORDED_PATCH_OPTIONS}}
    if detector_options is not None:
        recorded["detector"] = detector_options.to_dict()
    if sift_options is not None:
        recorded["features"] = dict(sift_options)
    return recorded


class PointRecords:
    """The map file's point rows (:class:`LandmarkPoint`) from point-map indices; track lengths and each point's
    extra descriptor rows (at most ``extra_limit``) are worked out once for every landmark and the ground."""

    def __init__(self, point_map: PointMap, extra_limit: int) -> None:
        self.point_map = point_map
        self.track_length = np.bincount(point_map.obs_point, minlength=len(point_map.xyz))
        self.extras_of: dict[int, list[int]] = {}  # point index -> rows of point_map.extra_descriptors
        for row, point in enumerate(point_map.extra_descriptor_point.tolist()):
            rows = self.extras_of.setdefault(point, [])
            if len(rows) < extra_limit:
                rows.append(row)

    def point(self, i: int, landmark_id: int) -> LandmarkPoint:
        pm = self.point_map
        return LandmarkPoint(point_id=int(pm.point_ids[i]), landmark_id=landmark_id, xyz=pm.xyz[i].copy(),
                             rgb=pm.rgb[i].copy(), descriptor=pm.descriptors[i].copy(),
                             num_observations=int(self.track_length[i]),
                             extra_descriptors=pm.extra_descriptors[self.extras_of.get(int(i), [])])


def add_ground(landmark_map: LandmarkMap, records: PointRecords, ground: GroundPlane, options: LandmarkOptions) -> None:
    """Append the floor as one landmark of kind "ground": its points seen by >= ``ground_min_track`` keyframes.

    It has no views (the detector does not box a floor as an object, and the map file derives a landmark's
    keyframes from its views), no patches and no edges; its normal is the floor plane's (RANSAC), pointing up.
    Its colour is that of its points.
    """
    point_map = records.point_map
    members = np.flatnonzero(ground.inliers & (records.track_length >= options.ground_min_track))
    if len(members) < 3:
        return
    xyz = point_map.xyz[members]
    normal = np.asarray(ground.normal, dtype=np.float64)
    centre, axes, extent = oriented_box(xyz, options.extent_percentile, normal)
    colours_bgr = np.ascontiguousarray(point_map.rgb[members][None, :, ::-1])
    histogram = hsv_histogram(colours_bgr).astype(np.float32)
    landmark_id = max((lm.landmark_id for lm in landmark_map.landmarks), default=-1) + 1
    landmark_map.landmarks.append(Landmark(
        landmark_id=landmark_id, kind=KIND_GROUND, center=centre, axes=axes, extent=extent, normal=normal,
        colour_name=colour_name(histogram), hsv_histogram=histogram, size=float(extent.max()), num_views=0,
        keyframe_ids=[], point_ids=[int(point_map.point_ids[i]) for i in members]))
    landmark_map.points.extend(records.point(i, landmark_id) for i in members)


def combine_landmark_patches(landmark_id: int, group: Group, crops: dict[int, ViewPatch], keyframes: list,
                             options: LandmarkOptions, first_patch_id: int) -> list[Patch]:
    """Paper 3.2 on one landmark's view patches; one Patch per kept group (its medoid, the group's histogram).

    A landmark with more than ``options.patch_max_views`` views combines that many, evenly spaced along the walk
    (its views are in keyframe order): the combination is quadratic in the views.
    """
    group_views = [v for v in group.views if v.view_id in crops]
    if options.patch_max_views and len(group_views) > options.patch_max_views:
        spaced = np.unique(np.linspace(0, len(group_views) - 1, options.patch_max_views).round().astype(int))
        group_views = [group_views[i] for i in spaced]
    histograms = np.array([crops[v.view_id].histogram for v in group_views])
    vectors = np.array([crops[v.view_id].ncc for v in group_views])
    combined = combine_patches(histograms, vectors, options.patch_histogram_min, options.patch_ncc_min,
                               options.patch_linkage)
    view_keyframes = np.array([v.keyframe for v in group_views])
    patches = []
    for g in select_representatives(combined, view_keyframes, options.max_patches):
        view = group_views[combined.representatives[g]]
        patches.append(Patch(patch_id=first_patch_id + len(patches), landmark_id=landmark_id,
                             keyframe_id=keyframes[view.keyframe].keyframe_id, box=view.box,
                             png=png_bytes(crops[view.view_id].image, options.patch_max_side),
                             hsv_histogram=combined.histograms[g], num_merged=len(combined.members[g])))
    return patches


# ----------------------------------------------------------------------------------------- summary

def summarize(landmark_map: LandmarkMap, point_map: PointMap, point_filter: PointFilter, labelling: Labelling,
              grouping: Grouping, options: LandmarkOptions, units: str, patches_in: int,
              seconds: float) -> LandmarkSummary:
    keyframe_by_id = {kf.keyframe_id: kf for kf in landmark_map.keyframes}
    landmarks = landmark_map.objects
    ground = landmark_map.ground
    # A metric threshold means nothing on an unscaled map: the share is then not computed (None).
    metric = units == "metres"
    baselines = [max_baseline(np.array([camera_centre(keyframe_by_id[k]) for k in lm.keyframe_ids]))
                 for lm in landmarks]
    return LandmarkSummary(
        units=units, sfm_points=len(point_map.xyz), filtered_points=point_filter.kept,
        point_spacing=point_filter.spacing, cluster_eps=grouping.eps, boxes=labelling.boxes,
        boxes_unregistered=labelling.boxes_unregistered, boxes_too_few_points=labelling.boxes_too_few_points,
        views=len(labelling.views), views_split=grouping.views_split,
        views_rejected=grouping.views_rejected_noise + grouping.views_rejected_straddling,
        landmarks=len(landmarks), planar=sum(lm.kind == KIND_PLANAR for lm in landmarks),
        compact=sum(lm.kind == KIND_COMPACT for lm in landmarks),
        ground_points=len(ground.point_ids) if ground else 0, landmark_points=len(landmark_map.points),
        landmark_views=len(landmark_map.views), patches=len(landmark_map.patches), patches_in=patches_in,
        median_views=float(np.median([lm.num_views for lm in landmarks])) if landmarks else 0.0,
        median_keyframes=float(np.median([len(lm.keyframe_ids) for lm in landmarks])) if landmarks else 0.0,
        baseline_share=float(np.mean([b >= options.baseline_metres for b in baselines]))
        if landmarks and metric else None,
        baseline=options.baseline_metres,
        covisibility_edges=sum(e.kind == EDGE_COVISIBILITY for e in landmark_map.edges),
        route_edges=sum(e.kind == EDGE_ROUTE for e in landmark_map.edges), seconds=seconds,
        filter_counts={"reprojection": point_filter.dropped_reprojection,
                       "short_track": point_filter.dropped_short_track,
                       "outliers": point_filter.dropped_outliers, "isolated": point_filter.dropped_isolated,
                       "ground": point_filter.dropped_ground},
        changes=status_counts(landmark_map.changes) if len(landmark_map.walks_or_implicit()) >= 2 else {},
        changes_judged=judged_walk_label(landmark_map))


def judged_walk_label(landmark_map: LandmarkMap) -> str:
    """The label of the walk the map's changes were judged for ("" for one walk: nothing was compared)."""
    if not landmark_map.changes or len(landmark_map.walks_or_implicit()) < 2:
        return ""
    label_of = {w.walk_id: w.label for w in landmark_map.walks_or_implicit()}
    return ", ".join(label_of.get(w, str(w)) for w in landmark_map.changes[0].judged_walk_ids)


# ----------------------------------------------------------------------------------------- figures

def gallery_png(landmark_map: LandmarkMap) -> bytes:
    """One row per landmark: its representative patches left to right (largest group first), like Fig. 7.

    At most ``GALLERY_MAX_ROWS`` landmarks, those with the most views (in id order); the figure says so then.
    """
    patches_of: dict[int, list[Patch]] = {}
    for patch in landmark_map.patches:
        patches_of.setdefault(patch.landmark_id, []).append(patch)
    unit = "m" if landmark_map.units == "metres" else "u"
    shown = landmark_map.objects
    if len(shown) > GALLERY_MAX_ROWS:
        most_seen = sorted(shown, key=lambda lm: (-lm.num_views, lm.landmark_id))[:GALLERY_MAX_ROWS]
        shown = sorted(most_seen, key=lambda lm: lm.landmark_id)
    rows, labels = [], []
    for lm in shown:
        tiles = []
        for patch in patches_of.get(lm.landmark_id, []):
            image = decode_png(patch.png)
            scale = GALLERY_PATCH_HEIGHT / image.shape[0]
            tiles.append(cv2.resize(image, (max(1, round(image.shape[1] * scale)), GALLERY_PATCH_HEIGHT)))
            tiles.append(np.full((GALLERY_PATCH_HEIGHT, 4, 3), 255, np.uint8))
        rows.append(np.hstack(tiles) if tiles else np.full((GALLERY_PATCH_HEIGHT, 4, 3), 255, np.uint8))
        labels.append(f"#{lm.landmark_id} {lm.kind}, {lm.colour_name}, {lm.size:.2f} {unit}, {lm.num_views} views")
    if not rows:
        figure = new_figure(6, 1)
        figure.text(0.5, 0.5, "no landmarks", ha="center", va="center")
        return figure_png(figure)
    width = max(r.shape[1] for r in rows)
    row_height_in = (GALLERY_PATCH_HEIGHT + 18) / 100
    figure = new_figure(max(6.0, width / 100 + 0.2), row_height_in * len(rows) + 0.4)
    # One image of all rows (an 18-pixel strip for each label above its patches) placed pixel for pixel: an axes
    # per row cost 33 ms each, and an axes' resampling of one tall image 300 MB.
    canvas = np.full((len(rows) * (GALLERY_PATCH_HEIGHT + 18), width, 3), 255, np.uint8)
    for i, row in enumerate(rows):
        top = i * (GALLERY_PATCH_HEIGHT + 18) + 18
        canvas[top:top + GALLERY_PATCH_HEIGHT, :row.shape[1]] = row
    figure.figimage(cv2.cvtColor(canvas, cv2.COLOR_BGR2RGB), xo=round(0.01 * figure.get_figwidth() * 100), yo=40,
                    origin="upper")
    for i, label in enumerate(labels):
        bottom = 1 - (i + 1) * row_height_in / (row_height_in * len(rows) + 0.4)
        figure.text(0.01, bottom + GALLERY_PATCH_HEIGHT / 100 / figure.get_figheight() + 0.002, label, fontsize=8,
                    va="bottom")
    if len(shown) < len(landmark_map.objects):
        figure.text(0.01, 0.1 / figure.get_figheight(), f"{len(shown)} of {len(landmark_map.objects)} landmarks shown "
                    "(those with the most views); the report's gallery lists them all", fontsize=8, va="bottom")
    return figure_png(figure)


def ground_axes(world_from_cam: np.ndarray) -> np.ndarray:
    """(3, 2): the plane spanned by the two largest principal axes of the camera centres (the walk's floor plane),
    ordered so that the plot is seen from above (right-handed with "up" towards the viewer)."""
    centres = world_from_cam[:, :3, 3]
    centred = centres - centres.mean(0)
    values, vectors = np.linalg.eigh(centred.T @ centred)
    axes = vectors[:, np.argsort(values)[::-1][:2]]
    up = -walk_down(world_from_cam)
    if np.cross(axes[:, 0], axes[:, 1]) @ up < 0:
        axes[:, 1] = -axes[:, 1]
    return axes


def topdown_png(landmark_map: LandmarkMap, point_map: PointMap, keep: np.ndarray) -> bytes:
    """Map points (grey), the trajectory, each landmark's footprint and id coloured by kind (red planar, blue compact)."""
    world_from_cam = np.array([kf.world_from_cam for kf in landmark_map.keyframes]).reshape(-1, 4, 4)
    centres = world_from_cam[:, :3, 3]
    plane = ground_axes(world_from_cam) if len(centres) >= 3 else np.eye(3)[:, [0, 2]]
    origin = centres.mean(0) if len(centres) else np.zeros(3)

    def flat(xyz: np.ndarray) -> np.ndarray:
        return (np.asarray(xyz).reshape(-1, 3) - origin) @ plane

    figure = new_figure(10, 10)
    axis = figure.add_subplot(1, 1, 1)
    background = flat(point_map.xyz[keep])
    axis.scatter(background[:, 0], background[:, 1], s=0.2, c="0.82", linewidths=0, rasterized=True)
    path = flat(centres)
    axis.plot(path[:, 0], path[:, 1], "-", color="black", lw=1.0, label="trajectory")
    if len(path):
        axis.plot(*path[0], "o", color="black", ms=5)
    xyz_of = {p.point_id: p.xyz for p in landmark_map.points}
    if landmark_map.ground is not None:  # the stored floor points, under everything else
        floor = flat(np.array([xyz_of[i] for i in landmark_map.ground.point_ids]))
        axis.scatter(floor[:, 0], floor[:, 1], s=0.6, c="tan", linewidths=0, rasterized=True,
                     label="ground points (stored)")
    # All landmarks' points in one scatter and all outlines in one collection: matplotlib's cost is per artist
    # (an artist or two per landmark took 13 ms a landmark, 17 s for 1,000).
    corners = np.array([[sx, sy, sz] for sx in (-0.5, 0.5) for sy in (-0.5, 0.5) for sz in (-0.5, 0.5)])
    point_xy, point_colours, outlines, outline_colours = [np.zeros((0, 2))], [], [], []
    for lm in landmark_map.objects:
        colour = kind_hex(lm.kind)
        pts = flat(np.array([xyz_of[i] for i in lm.point_ids]))
        point_xy.append(pts)
        point_colours += [colour] * len(pts)
        footprint = flat(lm.center + (corners * lm.extent) @ lm.axes.T)
        outlines.append(footprint[_hull_order(footprint)])
        outline_colours.append(colour)
        c = flat(lm.center)[0]
        if lm.normal is not None:
            arrow = flat(lm.center + lm.normal * 0.5 * max(lm.size, 1e-9))[0] - c
            axis.arrow(c[0], c[1], arrow[0], arrow[1], color=colour, width=0.0, head_width=0.04 * max(lm.size, 1e-9))
        axis.text(c[0], c[1], str(lm.landmark_id), fontsize=7, color="black")
    points_xy = np.concatenate(point_xy)
    if len(points_xy):
        axis.scatter(points_xy[:, 0], points_xy[:, 1], s=1.5, c=point_colours, linewidths=0, alpha=0.5)
    if outlines:
        axis.add_collection(PolyCollection(outlines, facecolors="none", edgecolors=outline_colours, linewidths=1.0))
    axis.plot([], [], "s", color=kind_hex(KIND_PLANAR), label="planar (arrow = normal)")
    axis.plot([], [], "s", color=kind_hex(KIND_COMPACT), label="compact")
    axis.legend(loc="upper right", fontsize=8)
    axis.set_aspect("equal")
    unit = "m" if landmark_map.units == "metres" else "map units"
    axis.set_xlabel(f"first principal axis of the walk ({unit})")
    axis.set_ylabel(f"second principal axis of the walk ({unit})")
    axis.set_title(f"{len(landmark_map.objects)} landmarks over the walk, seen from above")
    figure.tight_layout()
    return figure_png(figure)


def _hull_order(xy: np.ndarray) -> np.ndarray:
    """Indices of the 2-D convex hull of ``xy``, in order (all points when the hull is degenerate)."""
    hull = cv2.convexHull(xy.astype(np.float32), returnPoints=False)
    return hull.ravel() if hull is not None and len(hull) >= 3 else np.arange(len(xy))
