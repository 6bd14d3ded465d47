"""The landmark map's data types, shared by the builder (``landmarks``), the map file (``export``) and
localization (``mapper.localize``). Plain dataclasses of numpy arrays: no pycolmap, no I/O.

Conventions (the map file documents the same):

* poses are 4x4 ``world_from_cam`` (camera-to-world), row-major when flattened;
* pixels: OpenCV convention, the centre of the top-left pixel is (0, 0); boxes are ``(x0, y0, x1, y1)`` with a
  point inside when ``x0 <= x < x1`` and ``y0 <= y < y1``;
* camera intrinsics are stored as COLMAP writes them (model name, parameter order, top-left pixel centre at
  (0.5, 0.5)) because that is what every SfM tool reads; ``MapCamera.opencv_K`` converts;
* lengths are in map units: metres when ``LandmarkMap.units == "metres"`` (built with ``--align-to``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import PurePath

import numpy as np

KIND_PLANAR = "planar"  # a poster, sign, facade element: points on one plane, with a normal
KIND_COMPACT = "compact"  # a 3-D object: furniture, a plant, a crate
# The floor of the walk: no detector view, its points kept for localization (seen from every direction, it is what
# a robot facing the other way still shares with the map). At most one per map; its normal points up.
KIND_GROUND = "ground"

# The walk of a one-walk map, and the one implicit walk of a map file older than schema 1.4 (no walks table).
SINGLE_WALK_ID = 1
IMPLICIT_WALK_LABEL = "walk"  # that walk's label when the map says nothing about its source
WALK_SEPARATOR = "/"  # a map of two or more walks names every keyframe LABEL/IMAGE (a label holds no "/")
# A folder name that says nothing about the walk: the label is then its parent's (samples/hololens-000/images ->
# hololens-000), as lmap build labels a walk.
GENERIC_FOLDER_NAMES = frozenset({"images", "image", "frames", "rgb", "color", "colour", "imgs", "img", "cam0", "data"})

EDGE_COVISIBILITY = "covisibility"  # two landmarks seen from the same keyframes; weight = shared keyframes
EDGE_ROUTE = "route"  # consecutive landmarks along the recorded walk; weight = 1 / frames between them


@dataclass
class MapCamera:
    camera_id: int
    model: str  # COLMAP model name, e.g. PINHOLE
    width: int
    height: int
    params: np.ndarray  # float64, COLMAP order and pixel convention

    def opencv_K(self) -> np.ndarray:
        """3x3 K in OpenCV pixels (pinhole part only)."""
        p = self.params
        if self.model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE"):
            fx = fy = p[0]
            cx, cy = p[1], p[2]
        else:
            fx, fy, cx, cy = p[0], p[1], p[2], p[3]
        return np.array([[fx, 0.0, cx - 0.5], [0.0, fy, cy - 0.5], [0.0, 0.0, 1.0]])


@dataclass
class MapWalk:
    """One recording (traversal) of the site that went into the map (map file 1.4+; an older file is one walk)."""

    walk_id: int
    label: str  # unique in the map, one word without "/"; a map of several walks names its keyframes LABEL/IMAGE
    source: str | None = None  # the traversal as the build was given it (a path); None when not known
    frames: int = 0  # frames the build took from the walk (after --frames/--every), registered or not
    component: int = 0  # the joined component it belongs to: walks of one component share one map frame


def walk_label_of_source(source: str | None) -> str:
    """The label of a walk that only its source names (a map file before 1.4): the source's last name without its
    extension (a generic folder name such as ``images`` takes its parent's), every character but letters, digits,
    '.', '_' and '-' as '_', at most 64 characters; ``IMPLICIT_WALK_LABEL`` when nothing is left."""
    if not source:
        return IMPLICIT_WALK_LABEL
    path = PurePath(source)
    name = path.stem if path.suffix and not path.suffix[1:].isdigit() else path.name
    if name.lower() in GENERIC_FOLDER_NAMES and path.parent.name:
        name = path.parent.name
    label = re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._-")[:64]
    return label or IMPLICIT_WALK_LABEL


def implicit_walk(source: str | None, frames: int) -> MapWalk:
    """The one walk of a map that lists none (a file before 1.4, or a ``LandmarkMap`` with ``walks == []``)."""
    return MapWalk(walk_id=SINGLE_WALK_ID, label=walk_label_of_source(source), source=source or None,
                   frames=int(frames), component=0)


@dataclass
class Keyframe:
    """An observation point: a registered frame of the walk."""

    keyframe_id: int
    name: str  # frame name in the traversal; LABEL/IMAGE in a map of two or more walks
    index: int  # position in recording order
    camera_id: int
    world_from_cam: np.ndarray  # (4, 4) float64
    timestamp: float | None = None  # seconds, when the recording says
    walk_id: int = SINGLE_WALK_ID  # the MapWalk it was recorded in


@dataclass
class LandmarkPoint:
    """A 3-D point of a landmark, with what localization matches against."""

    point_id: int  # the SfM point id (stable within one build)
    landmark_id: int
    xyz: np.ndarray  # (3,) float64, map frame
    rgb: np.ndarray  # (3,) uint8
    descriptor: np.ndarray  # (128,) uint8 SIFT descriptor (one representative observation's)
    num_observations: int  # frames that observe it in the SfM model
    # (k, 128) uint8: more of its track's descriptors, from other viewpoints (what a query from another angle
    # matches); empty when only the representative is kept.
    extra_descriptors: np.ndarray = field(default_factory=lambda: np.zeros((0, 128), np.uint8))


@dataclass
class LandmarkView:
    """One detector box of one keyframe that belongs to a landmark: the landmark-observation edge."""

    landmark_id: int
    keyframe_id: int
    box: tuple[float, float, float, float]  # detector box in that frame, pixels (OpenCV convention)
    num_points: int  # landmark points observed inside the box
    bearing_cam: np.ndarray  # (3,) unit vector from the camera to the landmark centre, camera frame
    distance: float  # camera centre to landmark centre, map units


@dataclass
class Patch:
    """A representative image patch of a landmark (paper 3.2), from one keyframe."""

    patch_id: int
    landmark_id: int
    keyframe_id: int
    box: tuple[float, float, float, float]  # where it was cut, pixels of that keyframe
    png: bytes  # the patch image, PNG (BGR order inside the PNG as OpenCV writes it: standard RGB PNG)
    hsv_histogram: np.ndarray  # float32, normalised to sum 1; layout in ``HSV_HISTOGRAM_BINS``
    num_merged: int  # views of the landmark this patch stands for


HSV_HISTOGRAM_BINS = (16, 4, 4)  # hue x saturation x value bins, flattened row-major (hue slowest)


@dataclass
class Landmark:
    """A physical landmark: one spatial cluster of labelled map points and all its views."""

    landmark_id: int
    kind: str  # KIND_PLANAR, KIND_COMPACT or KIND_GROUND
    center: np.ndarray  # (3,) map frame
    axes: np.ndarray  # (3, 3) columns = the oriented box's axes (unit, right-handed), map frame
    extent: np.ndarray  # (3,) full side lengths along ``axes``, map units
    normal: np.ndarray | None  # (3,) unit normal for planar landmarks, pointing towards the cameras that saw it
    colour_name: str  # dominant colour, a plain word ("red", "blue", "grey", ...)
    hsv_histogram: np.ndarray  # float32 mean HSV histogram of its views (``HSV_HISTOGRAM_BINS``)
    size: float  # largest extent, map units (metres on a metric map)
    num_views: int  # detector boxes merged into this landmark
    keyframe_ids: list[int] = field(default_factory=list)  # keyframes that see it (sorted)
    point_ids: list[int] = field(default_factory=list)  # its LandmarkPoint ids


@dataclass
class Edge:
    """A landmark-landmark edge of the topology, with relative geometry so a robot can go from a to b."""

    kind: str  # EDGE_COVISIBILITY or EDGE_ROUTE
    landmark_a: int
    landmark_b: int
    weight: float
    offset: np.ndarray  # (3,) center_b - center_a, map frame, map units
    distance: float  # |offset|


# The change status of a landmark between walks (landmarks.changes, docs/landmarks.md "Changes between walks").
CHANGE_STABLE = "stable"  # found by the later walks where they looked, and seen before
CHANGE_GONE = "gone"  # seen by the earlier walks; the later walks looked like them and did not find it
CHANGE_NEW = "new"  # found only by the later walks, where the earlier walks looked
CHANGE_MOVED = "moved"  # a gone and a new landmark that look alike (patches, descriptors): one object, displaced
CHANGE_UNKNOWN = "unknown"  # the walks that would have to say did not look (too few comparable views)
CHANGE_STATUSES = (CHANGE_STABLE, CHANGE_GONE, CHANGE_NEW, CHANGE_MOVED, CHANGE_UNKNOWN)


@dataclass
class LandmarkEvidence:
    """What one walk's frames say about one landmark (not the ground): map file 1.5 table ``landmark_evidence``.

    ``found <= expected`` always: a frame that found the landmark also counts as having looked at it.
    """

    landmark_id: int
    walk_id: int
    expected: int  # frames of that walk that looked at the landmark's place like its own views, not blocked
    found: int  # of those, frames where it was found (its points observed, or a detector box passed the patch test)


@dataclass
class LandmarkChange:
    """A landmark's status, judged for the later walks (``judged_walk_ids``) against the earlier ones."""

    landmark_id: int
    status: str  # one of CHANGE_STATUSES
    walks: list[str]  # labels of the walks that found it (evidence found > 0), in walk id order
    center: np.ndarray  # (3,) its centre, map frame
    expected: int  # summed over the judged (later) walks
    found: int  # summed over the judged (later) walks
    displacement: np.ndarray | None = None  # moved: the partner's centre minus this one's (map units), else None
    partner_id: int | None = None  # moved: the landmark it is paired with (the same object's other place), else None
    earlier_expected: int = 0  # summed over the earlier walks
    earlier_found: int = 0  # summed over the earlier walks
    judged_walk_ids: tuple[int, ...] = ()  # the later walks it was judged for (the rest are the earlier ones)


@dataclass
class LandmarkMap:
    """Everything the map file holds."""

    units: str  # "metres" or "unscaled"
    cameras: list[MapCamera]
    keyframes: list[Keyframe]
    landmarks: list[Landmark]
    points: list[LandmarkPoint]
    views: list[LandmarkView]
    patches: list[Patch]
    edges: list[Edge]
    meta: dict[str, str] = field(default_factory=dict)  # tool version, source, build options, ...
    # The options the map was built with that a reader must repeat (map file 1.3+): section ("detector", "features",
    # "patches") -> {option name: JSON scalar}; {} when not recorded (an older map).
    build_options: dict[str, dict] = field(default_factory=dict)
    # The walks the map was built from (map file 1.4+), by walk_id. [] means one implicit walk (SINGLE_WALK_ID,
    # labelled from meta["source"]): what the writer writes then, and what a file before 1.4 reads as.
    walks: list[MapWalk] = field(default_factory=list)
    # Per landmark (not the ground) and walk, what the walk's frames said (map file 1.5+; [] for one walk or an
    # older file), and each landmark's status for the default split, the last walk against the others ([] likewise).
    evidence: list[LandmarkEvidence] = field(default_factory=list)
    changes: list[LandmarkChange] = field(default_factory=list)

    def walks_or_implicit(self) -> list[MapWalk]:
        """``walks``, or the one implicit walk when the list is empty."""
        return self.walks or [implicit_walk(self.meta.get("source"), len(self.keyframes))]

    def landmark_walks(self) -> dict[int, dict[int, int]]:
        """landmark id -> {walk id: its views in that walk's keyframes}, derived from the views (the one source of
        truth; the map file's ``landmark_walks`` table is written from it). The ground (no views) has none."""
        walk_of = {k.keyframe_id: k.walk_id for k in self.keyframes}
        out: dict[int, dict[int, int]] = {}
        for view in self.views:
            walks = out.setdefault(view.landmark_id, {})
            walk_id = walk_of[view.keyframe_id]
            walks[walk_id] = walks.get(walk_id, 0) + 1
        return {lid: dict(sorted(walks.items())) for lid, walks in sorted(out.items())}

    @property
    def objects(self) -> list[Landmark]:
        """The landmarks the detector found (planar and compact): every landmark but the ground."""
        return [lm for lm in self.landmarks if lm.kind != KIND_GROUND]

    @property
    def ground(self) -> Landmark | None:
        return next((lm for lm in self.landmarks if lm.kind == KIND_GROUND), None)


@dataclass
class PointMap:
    """The SfM model as plain arrays: what the landmark steps read (no pycolmap in ``landmarks``).

    Observations are the model's tracks: observation k says frame ``obs_frame[k]`` sees point
    ``obs_point[k]`` (an index into the point arrays) at pixel ``obs_xy[k]`` (OpenCV convention).
    """

    point_ids: np.ndarray  # (N,) int64 SfM point ids
    xyz: np.ndarray  # (N, 3) float64, map frame
    rgb: np.ndarray  # (N, 3) uint8
    reprojection_error: np.ndarray  # (N,) float64 px, mean over the track
    descriptors: np.ndarray  # (N, 128) uint8: the medoid of the track's SIFT descriptors
    obs_frame: np.ndarray  # (M,) int32 keyframe index (position in ``keyframes``)
    obs_point: np.ndarray  # (M,) int32 index into the point arrays
    obs_xy: np.ndarray  # (M, 2) float32 pixels, OpenCV convention
    keyframes: list[Keyframe]  # registered frames in recording order
    camera: MapCamera
    # More track descriptors (other viewpoints), spread along each track: (E, 128) uint8 and (E,) point index.
    extra_descriptors: np.ndarray = field(default_factory=lambda: np.zeros((0, 128), np.uint8))
    extra_descriptor_point: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    # every camera the keyframes use (a site of walks with different cameras); empty: ``camera`` alone
    cameras: list[MapCamera] = field(default_factory=list)

    def observations_of_frame(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """(point indices, pixel positions) observed in keyframe ``frame``."""
        mask = self.obs_frame == frame
        return self.obs_point[mask], self.obs_xy[mask]


def change_of_evidence(landmark_map: LandmarkMap, landmark: Landmark, status: str, rows: list[LandmarkEvidence],
                       later_walk_ids: set[int], partner_id: int | None = None,
                       displacement: np.ndarray | None = None) -> LandmarkChange:
    """A :class:`LandmarkChange` of ``status`` with its counts and walks from the landmark's evidence ``rows`` (what
    the map file's reader rebuilds from the tables ``landmark_changes`` and ``landmark_evidence``)."""
    label_of = {w.walk_id: w.label for w in landmark_map.walks_or_implicit()}
    return LandmarkChange(
        landmark_id=landmark.landmark_id, status=status,
        walks=[label_of[r.walk_id] for r in sorted(rows, key=lambda r: r.walk_id) if r.found > 0 and r.walk_id in label_of],
        center=np.asarray(landmark.center, np.float64).copy(),
        expected=sum(r.expected for r in rows if r.walk_id in later_walk_ids),
        found=sum(r.found for r in rows if r.walk_id in later_walk_ids),
        displacement=displacement, partner_id=partner_id,
        earlier_expected=sum(r.expected for r in rows if r.walk_id not in later_walk_ids),
        earlier_found=sum(r.found for r in rows if r.walk_id not in later_walk_ids),
        judged_walk_ids=tuple(sorted(later_walk_ids)))
