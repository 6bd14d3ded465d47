"""What changed between walks of one site (issue 15): evidence per landmark and walk, and each landmark's status.

A site's landmarks are clustered over all its walks, so an object that stayed is one landmark with views from
every walk that boxed it; an object that left has views from the earlier walks only, one that arrived from the
later walks only. Views alone cannot tell "gone" from "not looked at", so every registered frame of every walk
is asked, per landmark:

* **expected** -- did it look at the landmark's place like the landmark's own views did? The centre in front and
  inside the frame (with a margin), enough of the projected oriented box inside the frame, the distance within
  [min / r, max * r] of the own views' distances, the ray within an angle of the nearest own view's ray, and not
  blocked (few of the frame's observed points in a narrow cone in front of it);
* **found** -- of those, did it find it? At least ``found_min_points`` of the landmark's points observed by the
  frame, and ``found_min_share`` of what its own views observe (a walk sees its own points of an object, or the
  other walk's where the site join merged their tracks), or a detector box of that frame over the projected box (with
  no such box: the box around its projected points) that passes the patch test (HSV-histogram intersection +
  NCC, paper 3.2) against one of the landmark's stored patches. A frame that found it also counts as expected (so
  ``found <= expected``), and a frame holding one of its own views both.

:func:`judge_changes` then judges the later walks against the earlier ones from the evidence alone (no images):
stable / gone / new / moved / unknown (the rules are in its docstring and docs/landmarks.md). Pure numpy,
OpenCV and scipy: no pycolmap, no ``mapper``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass

import numpy as np

from landmarks.patches import crop, decode_png, histogram_intersection, hsv_histogram, ncc_vector
from landmarks.types import (CHANGE_GONE, CHANGE_MOVED, CHANGE_NEW, CHANGE_STABLE, CHANGE_STATUSES, CHANGE_UNKNOWN,
                             Landmark, LandmarkChange, LandmarkEvidence, LandmarkMap, MapCamera, PointMap,
                             change_of_evidence)

__all__ = ["CHANGE_GONE", "CHANGE_MOVED", "CHANGE_NEW", "CHANGE_STABLE", "CHANGE_STATUSES", "CHANGE_UNKNOWN",
           "ChangeOptions", "LandmarkChange", "LandmarkEvidence", "compute_evidence", "judge_changes",
           "default_later_walks", "status_counts", "change_of_evidence"]

Box = tuple[float, float, float, float]
ImageReader = Callable[[str], "np.ndarray | None"]  # keyframe name -> its BGR image (None: not readable)


@dataclass(kw_only=True)
class ChangeOptions:
    """Thresholds of :func:`compute_evidence` and :func:`judge_changes` (docs/landmarks.md, Changes between walks).

    Lengths are relative (to the landmark's own views' distances, its size, the frame) so that one set works on
    metric and unscaled maps; the one absolute length, ``moved_max_distance``, is off by default.
    """

    # --- expected: a frame that looked at the landmark's place like its own views ---------------------------
    distance_ratio: float = 1.5  # distance to the centre within [min / r, max * r] of its own views' distances
    max_angle_deg: float = 30.0  # the ray to the centre within this of the nearest own view's ray (a poster's back: no)
    frame_margin: float = 0.05  # the projected centre at least this share of the width / height inside the frame
    min_box_inside: float = 0.5  # share of the projected oriented box's rectangle inside the frame (half out: no view)
    # Blocked: at least occlusion_min_points of the frame's observed points within occlusion_cone_deg of the ray and
    # nearer than occlusion_depth_share x the distance (and in front of the landmark's box): something stands between.
    occlusion_cone_deg: float = 2.0
    occlusion_min_points: int = 5
    occlusion_depth_share: float = 0.8
    box_grow: float = 0.1  # the landmark's oriented box grown by this share of its size on every side (its points)
    # --- found -----------------------------------------------------------------------------------------------
    found_min_points: int = 3  # the frame observes at least this many of the landmark's points (tracks across walks)
    # ... and at least this share of what its own views observe of them (median): the few points of the wall
    # around a board that was taken away are not the board (rendered scene: 3 stray points against ~100 a view;
    # hololens-000's walk B sees one of A's landmarks with 11-13 of its own points against A's ~100)
    found_min_share: float = 0.1
    # A detector box of the frame over the projected box (intersection / the smaller area at least this) is cut and
    # patch-tested against the landmark's stored patches (stricter than the paper's 0.3 / 0.4 combination: another
    # object of the same colours must not pass for it).
    box_min_overlap: float = 0.5
    found_histogram_min: float = 0.5  # HSV-histogram intersection at least this ...
    found_ncc_min: float = 0.5  # ... and NCC at least this with one stored patch
    # A frame with no detector box over the landmark: the box around its projected points (clipped to the frame) is
    # cut and tested the same way (the detector does not box every object in every frame). False = detector boxes
    # only.
    projected_patch_test: bool = True
    min_patch_side: float = 8.0  # px: a projected box smaller than this on a side is not tested (too few pixels)
    # ... that box grown by this share of its size on every side: detector boxes (what the stored patches were cut
    # from) hold a margin around the object, and NCC needs the same framing
    projected_box_grow: float = 0.08
    patch_ncc_size: int = 32  # patches resized to this square (grey) for NCC (LandmarkOptions.patch_ncc_size)
    # Frames per landmark and walk patch-tested at most (evenly spaced): reading images is the expensive part.
    max_patch_frames: int = 12
    # --- judging ---------------------------------------------------------------------------------------------
    min_expected: int = 3  # a walk group with fewer expected frames did not look: unknown, never gone or new
    min_found: int = 2  # found in at least this many frames = there (one frame can be a chance match)
    # --- moved: a gone and a new landmark that are one object ---------------------------------------------------
    moved_histogram_min: float = 0.5  # best stored-patch pair: HSV-histogram intersection at least this ...
    moved_ncc_min: float = 0.5  # ... and NCC at least this
    moved_min_matches: int = 6  # SIFT descriptors of the two landmarks' points matched (mutual nearest, ratio test)
    moved_ratio: float = 0.8  # Lowe's ratio for those matches
    moved_max_distance: float | None = None  # centres at most this far apart (map units); None = any distance

    def validate(self) -> None:
        """ValueError naming the first option out of its range."""
        checks = (("distance_ratio", self.distance_ratio >= 1), ("max_angle_deg", 0 < self.max_angle_deg <= 180),
                  ("frame_margin", 0 <= self.frame_margin < 0.5), ("min_box_inside", 0 <= self.min_box_inside <= 1),
                  ("occlusion_cone_deg", 0 <= self.occlusion_cone_deg < 90),
                  ("occlusion_min_points", self.occlusion_min_points >= 1),
                  ("occlusion_depth_share", 0 < self.occlusion_depth_share <= 1), ("box_grow", self.box_grow >= 0),
                  ("found_min_points", self.found_min_points >= 1), ("box_min_overlap", 0 < self.box_min_overlap <= 1),
                  ("found_min_share", 0 <= self.found_min_share <= 1),
                  ("found_histogram_min", 0 <= self.found_histogram_min <= 1),
                  ("found_ncc_min", -1 <= self.found_ncc_min <= 1), ("patch_ncc_size", 4 <= self.patch_ncc_size <= 64),
                  ("max_patch_frames", self.max_patch_frames >= 0), ("min_expected", self.min_expected >= 1),
                  ("min_found", self.min_found >= 1), ("moved_histogram_min", 0 <= self.moved_histogram_min <= 1),
                  ("moved_ncc_min", -1 <= self.moved_ncc_min <= 1), ("moved_min_matches", self.moved_min_matches >= 1),
                  ("moved_ratio", 0 < self.moved_ratio <= 1),
                  ("moved_max_distance", self.moved_max_distance is None or self.moved_max_distance > 0),
                  ("min_patch_side", self.min_patch_side >= 1),
                  ("projected_box_grow", 0 <= self.projected_box_grow <= 1))
        for name, ok in checks:
            if not ok:
                raise ValueError(f"ChangeOptions.{name} = {getattr(self, name)!r} is out of range "
                                 "(docs/landmarks.md, Changes between walks)")

    def to_dict(self) -> dict:
        return asdict(self)


# ----------------------------------------------------------------------------------------- judging

def default_later_walks(landmark_map: LandmarkMap) -> set[int]:
    """The walks judged by default: the last one added, i.e. the highest walk id (a build of several walks numbers
    them in label order; an extend's walks come after the earlier map's)."""
    walks = landmark_map.walks_or_implicit()
    return {max(w.walk_id for w in walks)}


def status_counts(changes: Iterable[LandmarkChange]) -> dict[str, int]:
    """status -> landmarks with it, every status listed (0 when none)."""
    counts = {status: 0 for status in CHANGE_STATUSES}
    for change in changes:
        counts[change.status] += 1
    return counts


def judge_changes(landmark_map: LandmarkMap, evidence: list[LandmarkEvidence], later_walk_ids: set[int] | None = None,
                  options: ChangeOptions | None = None) -> list[LandmarkChange]:
    """Each landmark's status (not the ground's), the later walks judged against the earlier ones; pure (no images).

    ``later_walk_ids`` None: :func:`default_later_walks` (the last walk added); else a non-empty set of the map's
    walk ids (ValueError otherwise). Per landmark, summed over the later walks (E_later expected, F_later found) and
    over the earlier ones (E_earlier, F_earlier); "there" means found >= ``min_found``; a landmark's own views count
    as found (the evidence holds them); a (landmark, walk) without an evidence row counts 0 and 0:

    * ``stable``: there in the earlier walks and there in the later walks;
    * ``gone``: there in the earlier walks, not in the later ones, and E_later >= ``min_expected`` (the later walks
      looked like the earlier ones did: never gone for want of a comparable view);
    * ``new``: there only in the later walks, F_earlier = 0 and E_earlier >= ``min_expected`` (the earlier walks
      looked, found nothing);
    * ``moved``: a gone and a new landmark whose stored patches (HSV histogram + NCC) and point descriptors match
      (``moved_*``), paired greedily best first; both get ``moved``, each the other as ``partner_id`` and
      ``displacement`` = partner's centre - own centre (on the gone one: where the object went);
    * ``unknown``: the rest (the walks that would have to say did not look).

    With nothing to compare (one walk, or ``later_walk_ids`` holding every walk) every landmark is ``unknown``.
    """
    options = options or ChangeOptions()
    options.validate()
    walks = landmark_map.walks_or_implicit()
    walk_ids = {w.walk_id for w in walks}
    later = set(default_later_walks(landmark_map) if later_walk_ids is None else later_walk_ids)
    if not later or not later <= walk_ids:
        raise ValueError(f"the walks to judge ({sorted(later)}) must be a non-empty set of the map's walks "
                         f"({sorted(walk_ids)})")
    earlier = walk_ids - later
    rows_of: dict[int, list[LandmarkEvidence]] = {}
    for row in evidence:
        rows_of.setdefault(row.landmark_id, []).append(row)
    changes = [change_of_evidence(landmark_map, lm, CHANGE_UNKNOWN, rows_of.get(lm.landmark_id, []), later)
               for lm in landmark_map.objects]
    if not earlier:
        return changes
    for change in changes:
        there_earlier, there_later = change.earlier_found >= options.min_found, change.found >= options.min_found
        if there_earlier and there_later:
            change.status = CHANGE_STABLE
        elif there_earlier and change.expected >= options.min_expected:
            change.status = CHANGE_GONE
        elif there_later and change.earlier_found == 0 and change.earlier_expected >= options.min_expected:
            change.status = CHANGE_NEW
    pair_moved(landmark_map, changes, options)
    return changes


def pair_moved(landmark_map: LandmarkMap, changes: list[LandmarkChange], options: ChangeOptions) -> None:
    """Turn matching (gone, new) pairs into ``moved`` (in place): best patch NCC first, each landmark once."""
    gone = [c for c in changes if c.status == CHANGE_GONE]
    new = [c for c in changes if c.status == CHANGE_NEW]
    if not gone or not new:
        return
    by_id = {lm.landmark_id: lm for lm in landmark_map.landmarks}
    looks = _Appearance(landmark_map, options)
    candidates = []
    for g in gone:
        for n in new:
            offset = by_id[n.landmark_id].center - by_id[g.landmark_id].center
            if options.moved_max_distance is not None and np.linalg.norm(offset) > options.moved_max_distance:
                continue
            ncc_value = looks.patch_similarity(g.landmark_id, n.landmark_id)
            if ncc_value is None:
                continue
            matches = looks.descriptor_matches(g.landmark_id, n.landmark_id)
            if matches < options.moved_min_matches:
                continue
            candidates.append((-ncc_value, -matches, g.landmark_id, n.landmark_id))
    used: set[int] = set()
    change_of = {c.landmark_id: c for c in changes}
    for _, _, g_id, n_id in sorted(candidates):
        if g_id in used or n_id in used:
            continue
        used |= {g_id, n_id}
        offset = by_id[n_id].center - by_id[g_id].center
        for own, partner, sign in ((g_id, n_id, 1.0), (n_id, g_id, -1.0)):
            change_of[own].status = CHANGE_MOVED
            change_of[own].partner_id = partner
            change_of[own].displacement = sign * np.asarray(offset, np.float64)


class _Appearance:
    """The stored look of landmarks for the moved test: patch histograms and NCC vectors, and the descriptors of
    the points inside each landmark's (grown) box; worked out once per landmark, on demand."""

    def __init__(self, landmark_map: LandmarkMap, options: ChangeOptions) -> None:
        self.options = options
        self.landmarks = {lm.landmark_id: lm for lm in landmark_map.landmarks}
        self.patches: dict[int, list] = {}
        for patch in landmark_map.patches:
            self.patches.setdefault(patch.landmark_id, []).append(patch)
        self.points: dict[int, list] = {}
        for point in landmark_map.points:
            self.points.setdefault(point.landmark_id, []).append(point)
        self._looks: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._descriptors: dict[int, np.ndarray] = {}

    def looks(self, landmark_id: int) -> tuple[np.ndarray, np.ndarray]:
        """(k, bins) histograms and (k, size^2) NCC vectors of its stored patches (undecodable ones skipped)."""
        if landmark_id not in self._looks:
            histograms, vectors = [], []
            for patch in self.patches.get(landmark_id, []):
                image = decode_png(patch.png)
                if image is None:
                    continue
                histograms.append(np.asarray(patch.hsv_histogram, np.float64).ravel())
                vectors.append(ncc_vector(image, self.options.patch_ncc_size))
            size = self.options.patch_ncc_size ** 2
            self._looks[landmark_id] = (np.array(histograms).reshape(-1, 256) if histograms else np.zeros((0, 256)),
                                        np.array(vectors).reshape(-1, size) if vectors else np.zeros((0, size)))
        return self._looks[landmark_id]

    def patch_similarity(self, a: int, b: int) -> float | None:
        """The best NCC among the stored patch pairs of a and b that pass the moved thresholds, or None."""
        (hist_a, vec_a), (hist_b, vec_b) = self.looks(a), self.looks(b)
        if not len(hist_a) or not len(hist_b):
            return None
        overlap = np.minimum(hist_a[:, None, :], hist_b[None, :, :]).sum(2)
        ncc_values = vec_a @ vec_b.T
        ok = (overlap >= self.options.moved_histogram_min) & (ncc_values >= self.options.moved_ncc_min)
        return float(ncc_values[ok].max()) if ok.any() else None

    def descriptors(self, landmark_id: int) -> np.ndarray:
        """(n, 128) float32: every descriptor (representative and extra) of its points inside its grown box."""
        if landmark_id not in self._descriptors:
            points = self.points.get(landmark_id, [])
            lm = self.landmarks[landmark_id]
            rows = []
            if points:
                inside = in_box(lm, np.array([p.xyz for p in points]), self.options.box_grow)
                for point, keep in zip(points, inside):
                    if keep:
                        rows.append(point.descriptor.reshape(1, 128))
                        rows.append(point.extra_descriptors.reshape(-1, 128))
            self._descriptors[landmark_id] = (np.vstack(rows).astype(np.float32) if rows
                                              else np.zeros((0, 128), np.float32))
        return self._descriptors[landmark_id]

    def descriptor_matches(self, a: int, b: int) -> int:
        """Mutual nearest neighbours between a's and b's descriptors whose a -> b match passes Lowe's ratio test
        (the ratio is tested on a's side only; mutuality is both ways)."""
        da, db = self.descriptors(a), self.descriptors(b)
        if len(da) < 2 or len(db) < 2:
            return 0
        squared = (da ** 2).sum(1)[:, None] + (db ** 2).sum(1)[None, :] - 2.0 * da @ db.T
        distance = np.sqrt(np.maximum(squared, 0.0))
        best_b = np.argmin(distance, axis=1)
        best_a = np.argmin(distance, axis=0)
        two_b = np.partition(distance, 1, axis=1)[:, :2]
        ratio_ok = two_b[:, 0] <= self.options.moved_ratio * two_b[:, 1]
        mutual = best_a[best_b] == np.arange(len(da))
        return int((mutual & ratio_ok).sum())


def in_box(landmark: Landmark, xyz: np.ndarray, grow: float) -> np.ndarray:
    """Mask of the (n, 3) points inside the landmark's oriented box grown by ``grow`` x its size on every side."""
    local = (np.asarray(xyz, np.float64).reshape(-1, 3) - landmark.center) @ landmark.axes
    half = np.asarray(landmark.extent, np.float64) / 2 + grow * max(float(landmark.size), 1e-12)
    return np.all(np.abs(local) <= half, axis=1)


# ----------------------------------------------------------------------------------------- evidence

BOX_CORNERS = np.array([[sx, sy, sz] for sx in (-0.5, 0.5) for sy in (-0.5, 0.5) for sz in (-0.5, 0.5)])


@dataclass
class Sightings:
    """Per (frame, landmark): what :func:`compute_evidence` counted (arrays (F, L), frames in ``point_map`` order,
    landmarks in ``landmark_map.objects`` order), for tests and for a caller that wants the frames themselves."""

    comparable: np.ndarray  # bool: in front, in the frame, distance and angle like its own views
    blocked: np.ndarray  # bool: comparable but something stands in front
    found_by_points: np.ndarray  # bool: at least found_min_points of its points observed
    found_by_patch: np.ndarray  # bool: a detector box there (or its projected points' box) passed the patch test
    own_view: np.ndarray  # bool: the frame holds one of the landmark's own views

    @property
    def expected(self) -> np.ndarray:
        return (self.comparable & ~self.blocked) | self.found_by_points | self.own_view

    @property
    def found(self) -> np.ndarray:
        return self.found_by_points | self.own_view | (self.found_by_patch & self.expected)


def compute_evidence(landmark_map: LandmarkMap, point_map: PointMap, boxes_by_frame: dict[str, list[Box]] | None,
                     read_image: ImageReader | None, options: ChangeOptions | None = None,
                     sightings: list | None = None) -> list[LandmarkEvidence]:
    """One :class:`LandmarkEvidence` per landmark (not the ground) and walk of the map, walks with 0 expected
    included, in (landmark id, walk id) order.

    ``point_map``: the model the landmarks were built from (its keyframes are ``landmark_map.keyframes``, by
    keyframe id). ``boxes_by_frame``: keyframe name -> detector boxes (``landmarks.labeling.boxes_by_frame``);
    ``read_image``: keyframe name -> BGR image, for the patch test (None: found by points alone; no boxes: the
    projected points' box alone, ``ChangeOptions.projected_patch_test``).
    A landmark is only asked of the walks of its own component (walks that share its map frame).
    ``sightings``: when a list, the :class:`Sightings` are appended to it.
    """
    options = options or ChangeOptions()
    options.validate()
    objects = landmark_map.objects
    walks = landmark_map.walks_or_implicit()
    frames = point_map.keyframes
    walk_by_keyframe = {k.keyframe_id: k.walk_id for k in landmark_map.keyframes}
    frame_walk = np.array([walk_by_keyframe.get(k.keyframe_id, k.walk_id) for k in frames], np.int64)
    if not objects or not frames:
        return [LandmarkEvidence(lm.landmark_id, w.walk_id, 0, 0) for lm in objects for w in walks]
    frame_of_keyframe = {k.keyframe_id: f for f, k in enumerate(frames)}
    seen = _sightings(landmark_map, point_map, frame_of_keyframe, frame_walk, boxes_by_frame, read_image, options)
    if sightings is not None:
        sightings.append(seen)
    expected, found = seen.expected, seen.found
    out = []
    for j, lm in enumerate(objects):
        for walk in sorted(walks, key=lambda w: w.walk_id):
            rows = frame_walk == walk.walk_id
            out.append(LandmarkEvidence(landmark_id=lm.landmark_id, walk_id=walk.walk_id,
                                        expected=int(expected[rows, j].sum()), found=int(found[rows, j].sum())))
    return sorted(out, key=lambda e: (e.landmark_id, e.walk_id))


def _camera_arrays(point_map: PointMap) -> dict[int, tuple[np.ndarray, int, int]]:
    cameras: list[MapCamera] = point_map.cameras or [point_map.camera]
    return {c.camera_id: (c.opencv_K(), c.width, c.height) for c in cameras}


class _FrameGeometry:
    """Every frame's pose and pinhole camera as arrays, for projecting one landmark into all frames at once."""

    def __init__(self, point_map: PointMap) -> None:
        cameras = _camera_arrays(point_map)
        default = cameras.get(point_map.camera.camera_id, next(iter(cameras.values())))
        of_frame = [cameras.get(k.camera_id, default) for k in point_map.keyframes]
        self.K = np.array([c[0] for c in of_frame]).reshape(-1, 3, 3)
        self.size = np.array([[c[1], c[2]] for c in of_frame], np.float64).reshape(-1, 2)  # width, height
        world_from_cam = np.array([k.world_from_cam for k in point_map.keyframes]).reshape(-1, 4, 4)
        self.rotation, self.centre = world_from_cam[:, :3, :3], world_from_cam[:, :3, 3]

    def to_camera(self, xyz: np.ndarray, frames: np.ndarray | slice = slice(None)) -> np.ndarray:
        """(F, ..., 3) camera coordinates of world points (..., 3) in the frames."""
        rotation, centre = self.rotation[frames], self.centre[frames]
        shifted = xyz[None] - centre.reshape((len(centre),) + (1,) * (xyz.ndim - 1) + (3,))
        return np.einsum("fji,f...j->f...i", rotation, shifted)

    def to_pixels(self, cam: np.ndarray, frames: np.ndarray | slice = slice(None)) -> np.ndarray:
        """(F, ..., 2) pixels (OpenCV convention) of camera points (F, ..., 3); NaN behind the camera."""
        K = self.K[frames]
        z = np.where(cam[..., 2] > 1e-9, cam[..., 2], np.nan)
        shape = (len(K),) + (1,) * (cam.ndim - 2)
        fx, fy, cx, cy = (K[:, r, c].reshape(shape) for r, c in ((0, 0), (1, 1), (0, 2), (1, 2)))
        return np.stack([fx * cam[..., 0] / z + cx, fy * cam[..., 1] / z + cy], axis=-1)

    def box_rectangles(self, landmark: Landmark, frames: np.ndarray | slice = slice(None)) -> np.ndarray:
        """(F, 4) the rectangle around the landmark's 8 box corners in each frame; NaN when a corner is behind."""
        corners = landmark.center + (BOX_CORNERS * np.asarray(landmark.extent)) @ np.asarray(landmark.axes).T
        pixels = self.to_pixels(self.to_camera(corners, frames), frames)  # (F, 8, 2); NaN propagates
        return np.concatenate([pixels.min(axis=1), pixels.max(axis=1)], axis=-1)


def _sightings(landmark_map: LandmarkMap, point_map: PointMap, frame_of_keyframe: dict[int, int],
               frame_walk: np.ndarray, boxes_by_frame: dict[str, list[Box]] | None, read_image: ImageReader | None,
               options: ChangeOptions) -> Sightings:
    objects = landmark_map.objects
    frames = point_map.keyframes
    num_frames, num_landmarks = len(frames), len(objects)
    geometry = _FrameGeometry(point_map)
    width, height = geometry.size[:, 0], geometry.size[:, 1]
    margin_x, margin_y = options.frame_margin * width, options.frame_margin * height
    cos_max = np.cos(np.radians(options.max_angle_deg))
    walk_component = {w.walk_id: w.component for w in landmark_map.walks_or_implicit()}
    frame_component = np.array([walk_component.get(int(w), 0) for w in frame_walk])
    views_of: dict[int, list] = {}
    for view in landmark_map.views:
        views_of.setdefault(view.landmark_id, []).append(view)
    own_view = np.zeros((num_frames, num_landmarks), bool)
    comparable = np.zeros((num_frames, num_landmarks), bool)
    same_component = np.zeros((num_frames, num_landmarks), bool)
    # One landmark at a time over every frame: memory in O(frames), whatever the number of landmarks.
    for j, lm in enumerate(objects):
        own_frames = np.unique(np.array([frame_of_keyframe[v.keyframe_id] for v in views_of.get(lm.landmark_id, [])
                                         if v.keyframe_id in frame_of_keyframe], np.int64))
        if not len(own_frames):
            continue
        own_view[own_frames, j] = True
        same_component[:, j] = frame_component == np.bincount(frame_component[own_frames]).argmax()
        cam = geometry.to_camera(np.asarray(lm.center, np.float64))  # (F, 3)
        distance = np.linalg.norm(cam, axis=1)
        pixel = geometry.to_pixels(cam)
        with np.errstate(invalid="ignore"):
            centre_inside = ((cam[:, 2] > 0) & (pixel[:, 0] >= margin_x - 0.5) & (pixel[:, 0] < width - 0.5 - margin_x)
                             & (pixel[:, 1] >= margin_y - 0.5) & (pixel[:, 1] < height - 0.5 - margin_y))
        # Like its own views: the distance range, and the ray's angle to the nearest own view's ray.
        own_distance = np.array([v.distance for v in views_of[lm.landmark_id]])
        low, high = own_distance.min() / options.distance_ratio, own_distance.max() * options.distance_ratio
        ray = (lm.center - geometry.centre) / np.maximum(distance, 1e-12)[:, None]  # (F, 3) world
        own_rays = ray[own_frames]
        nearest = np.full(num_frames, -1.0)
        step = max(1, (1 << 22) // max(len(own_rays), 1))  # (F, views) dot products in bounded blocks
        for start in range(0, num_frames, step):
            nearest[start:start + step] = (ray[start:start + step] @ own_rays.T).max(axis=1)
        candidates = np.flatnonzero(centre_inside & (distance >= low) & (distance <= high) & (nearest >= cos_max)
                                    & same_component[:, j])
        # The projected oriented box's share inside the frame, for the frames that passed the rest.
        rect = geometry.box_rectangles(lm, candidates)  # (n, 4)
        w, h = width[candidates], height[candidates]
        clipped_w = np.clip(rect[:, 2], -0.5, w - 0.5) - np.clip(rect[:, 0], -0.5, w - 0.5)
        clipped_h = np.clip(rect[:, 3], -0.5, h - 0.5) - np.clip(rect[:, 1], -0.5, h - 0.5)
        area = np.maximum(rect[:, 2] - rect[:, 0], 1e-9) * np.maximum(rect[:, 3] - rect[:, 1], 1e-9)
        with np.errstate(invalid="ignore"):
            box_share = np.nan_to_num(np.maximum(clipped_w, 0) * np.maximum(clipped_h, 0) / area, nan=0.0)
        comparable[candidates[box_share >= options.min_box_inside], j] = True

    found_by_points = _found_by_points(landmark_map, point_map, objects, own_view, options) & same_component
    blocked = _blocked(point_map, objects, comparable & ~found_by_points & ~own_view, geometry, options)
    found_by_patch = np.zeros_like(comparable)
    if read_image is not None and options.max_patch_frames > 0 and (boxes_by_frame or options.projected_patch_test):
        wanted = comparable & ~blocked & ~found_by_points & ~own_view
        found_by_patch = _found_by_patch(landmark_map, frames, frame_walk, objects, wanted, geometry,
                                         boxes_by_frame or {}, read_image, options)
    return Sightings(comparable=comparable, blocked=blocked, found_by_points=found_by_points,
                     found_by_patch=found_by_patch, own_view=own_view)


def _found_by_points(landmark_map: LandmarkMap, point_map: PointMap, objects: list[Landmark], own_view: np.ndarray,
                     options: ChangeOptions) -> np.ndarray:
    """(F, L) bool: the frame observes at least ``found_min_points`` of the landmark's stored points inside its
    grown box (its own points, not the surroundings stored for matching), and at least ``found_min_share`` of the
    median its own views' frames observe."""
    num_frames = len(point_map.keyframes)
    out = np.zeros((num_frames, len(objects)), bool)
    index_of = {int(pid): i for i, pid in enumerate(point_map.point_ids.tolist())}
    column = {lm.landmark_id: j for j, lm in enumerate(objects)}
    by_landmark: dict[int, list] = {}
    for point in landmark_map.points:
        if point.landmark_id in column and int(point.point_id) in index_of:
            by_landmark.setdefault(point.landmark_id, []).append(point)
    member_point, member_landmark = [], []
    for landmark_id, points in by_landmark.items():
        lm = objects[column[landmark_id]]
        inside = in_box(lm, np.array([p.xyz for p in points]), options.box_grow)
        for point, keep in zip(points, inside):
            if keep:
                member_point.append(index_of[int(point.point_id)])
                member_landmark.append(column[landmark_id])
    if not member_point:
        return out
    from scipy.sparse import csr_matrix

    num_points = len(point_map.xyz)
    membership = csr_matrix((np.ones(len(member_point)), (member_point, member_landmark)),
                            shape=(num_points, len(objects)))
    observed = csr_matrix((np.ones(len(point_map.obs_frame)), (point_map.obs_frame, point_map.obs_point)),
                          shape=(num_frames, num_points))
    observed.data[:] = 1.0  # a point observed twice in one frame counts once
    counts = (observed @ membership).tocoo()  # sparse: (frames, landmarks) would be dense only where observed
    own_counts: dict[int, list[float]] = {}
    for row, col, value in zip(counts.row.tolist(), counts.col.tolist(), counts.data.tolist()):
        if own_view[row, col]:
            own_counts.setdefault(col, []).append(value)
    typical = np.zeros(len(objects))
    for col, values in own_counts.items():
        # an own view's frame that observes none of them is not in the sparse counts: pad with its zeros
        values = values + [0.0] * (int(own_view[:, col].sum()) - len(values))
        typical[col] = float(np.median(values))
    threshold = np.maximum(options.found_min_points, options.found_min_share * typical)
    hit = counts.data >= threshold[counts.col]
    out[counts.row[hit], counts.col[hit]] = True
    return out


def _blocked(point_map: PointMap, objects: list[Landmark], asked: np.ndarray, geometry: _FrameGeometry,
             options: ChangeOptions) -> np.ndarray:
    """(F, L) bool, for the asked pairs: at least ``occlusion_min_points`` of the frame's observed points lie within
    ``occlusion_cone_deg`` of the ray to the centre, nearer than ``occlusion_depth_share`` x the distance and than
    the landmark's near side, outside its grown box. The frame's observed points are what it really saw."""
    out = np.zeros_like(asked)
    if not asked.any():
        return out
    tan_cone = np.tan(np.radians(options.occlusion_cone_deg))
    order = np.argsort(point_map.obs_frame, kind="stable")
    bounds = np.searchsorted(point_map.obs_frame[order], np.arange(len(point_map.keyframes) + 1))
    half_diagonal = np.array([np.linalg.norm(lm.extent) / 2 + options.box_grow * lm.size for lm in objects])
    lm_centre = np.array([lm.center for lm in objects]).reshape(-1, 3)
    for f in np.flatnonzero(asked.any(axis=1)):
        rows = order[bounds[f]:bounds[f + 1]]
        if len(rows) < options.occlusion_min_points:
            continue
        landmarks_asked = np.flatnonzero(asked[f])
        keyframe = point_map.keyframes[f]
        xyz = point_map.xyz[point_map.obs_point[rows]]
        depth = np.linalg.norm(xyz - keyframe.world_from_cam[:3, 3], axis=1)  # (n,)
        xy = point_map.obs_xy[rows].astype(np.float64)  # (n, 2)
        frame = np.array([f])
        cam = geometry.to_camera(lm_centre[landmarks_asked], frame)  # (1, a, 3)
        pixel = geometry.to_pixels(cam, frame)[0]  # (a, 2): in front (asked pairs are comparable)
        distance = np.linalg.norm(cam[0], axis=1)
        # The cone as a pixel radius around the projected centre: focal length x tan(cone) (pinhole part).
        radius = geometry.K[f, 0, 0] * tan_cone
        offsets = xy[:, None, :] - pixel[None, :, :]  # (n, a, 2)
        near_ray = (offsets ** 2).sum(-1) <= radius ** 2
        limit = np.minimum(options.occlusion_depth_share * distance, distance - half_diagonal[landmarks_asked])
        in_front = depth[:, None] < limit[None, :]
        candidates = near_ray & in_front
        for a in np.flatnonzero(candidates.sum(0) >= options.occlusion_min_points):
            j = landmarks_asked[a]
            outside = ~in_box(objects[j], xyz[candidates[:, a]], options.box_grow)
            out[f, j] = outside.sum() >= options.occlusion_min_points
    return out


# The share of a landmark's projected points left out on each side of the box the projected patch test cuts: the
# box of the middle 96 % (a stray point does not widen it), as tight as a detector box around the object.
PROJECTED_BOX_PERCENTILE = 2.0


def _projected_points_box(xyz: np.ndarray, keyframe, K: np.ndarray, size: np.ndarray,
                          grow: float) -> tuple[float, float, float, float] | None:
    """The box around the projections of the points in front of the camera (OpenCV ``K``), grown by ``grow`` x
    its size on every side and clipped to the frame, or None."""
    if len(xyz) < 3:
        return None
    world_from_cam = keyframe.world_from_cam
    cam = (xyz - world_from_cam[:3, 3]) @ world_from_cam[:3, :3]
    cam = cam[cam[:, 2] > 1e-9]
    if len(cam) < 3:
        return None
    u = K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2]
    v = K[1, 1] * cam[:, 1] / cam[:, 2] + K[1, 2]
    low, high = PROJECTED_BOX_PERCENTILE, 100 - PROJECTED_BOX_PERCENTILE
    width, height = float(size[0]), float(size[1])
    (x0, x1), (y0, y1) = np.percentile(u, [low, high]), np.percentile(v, [low, high])
    dx, dy = grow * (x1 - x0), grow * (y1 - y0)
    x0, x1 = np.clip([x0 - dx, x1 + dx], -0.5, width - 0.5)
    y0, y1 = np.clip([y0 - dy, y1 + dy], -0.5, height - 0.5)
    return (float(x0), float(y0), float(x1), float(y1))


def _overlap(box: np.ndarray, rect: np.ndarray) -> float:
    """Intersection of two (x0, y0, x1, y1) rectangles over the smaller one's area."""
    w = min(box[2], rect[2]) - max(box[0], rect[0])
    h = min(box[3], rect[3]) - max(box[1], rect[1])
    if w <= 0 or h <= 0:
        return 0.0
    smaller = min((box[2] - box[0]) * (box[3] - box[1]), (rect[2] - rect[0]) * (rect[3] - rect[1]))
    return float(w * h / smaller) if smaller > 0 else 0.0


def _found_by_patch(landmark_map: LandmarkMap, frames: list, frame_walk: np.ndarray, objects: list[Landmark],
                    wanted: np.ndarray, geometry: _FrameGeometry, boxes_by_frame: dict[str, list[Box]],
                    read_image: ImageReader, options: ChangeOptions) -> np.ndarray:
    """(F, L) bool: a detector box of the frame over the projected box (or, with ``projected_patch_test`` and no
    such box, the projected box itself) passes the patch test against one of the landmark's stored patches; at
    most ``max_patch_frames`` frames per landmark and walk (evenly spaced), each image read once."""
    out = np.zeros_like(wanted)
    looks = _Appearance(landmark_map, options)
    tests: dict[int, list[tuple[int, tuple]]] = {}  # frame -> [(landmark column, box)]
    core: dict[int, np.ndarray] = {}
    points_of: dict[int, list] = {}
    for point in landmark_map.points:
        points_of.setdefault(point.landmark_id, []).append(point.xyz)

    def core_points(j: int) -> np.ndarray:
        """The landmark's stored points inside its grown box (its own, not the surroundings)."""
        if j not in core:
            xyz = np.array(points_of.get(objects[j].landmark_id, [])).reshape(-1, 3)
            core[j] = xyz[in_box(objects[j], xyz, options.box_grow)]
        return core[j]

    for j, lm in enumerate(objects):
        if not len(looks.looks(lm.landmark_id)[0]) or not wanted[:, j].any():
            continue
        candidates = np.flatnonzero(wanted[:, j])
        rect = dict(zip(candidates.tolist(), geometry.box_rectangles(lm, candidates)))
        for walk_id in np.unique(frame_walk):
            chosen = []
            for f in np.flatnonzero(wanted[:, j] & (frame_walk == walk_id)):
                overlapping = [b for b in boxes_by_frame.get(frames[f].name, ())
                               if _overlap(np.asarray(b, np.float64), rect[int(f)]) >= options.box_min_overlap]
                if not overlapping and options.projected_patch_test:
                    box = _projected_points_box(core_points(j), frames[f], geometry.K[f], geometry.size[f],
                                                options.projected_box_grow)
                    if box is not None and min(box[2] - box[0], box[3] - box[1]) >= options.min_patch_side:
                        overlapping = [box]
                if overlapping:
                    chosen.append((f, overlapping))
            if len(chosen) > options.max_patch_frames:
                spaced = np.unique(np.linspace(0, len(chosen) - 1, options.max_patch_frames).round().astype(int))
                chosen = [chosen[i] for i in spaced]
            for f, overlapping in chosen:
                tests.setdefault(int(f), []).extend((j, tuple(b)) for b in overlapping)
    for f in sorted(tests):
        image = read_image(frames[f].name)
        if image is None:
            continue
        for j, box in tests[f]:
            if out[f, j]:
                continue
            patch = crop(image, box)
            histograms, vectors = looks.looks(objects[j].landmark_id)
            histogram = hsv_histogram(patch)
            overlap = np.array([histogram_intersection(histogram, h) for h in histograms])
            ncc_values = vectors @ ncc_vector(patch, options.patch_ncc_size)
            out[f, j] = bool(((overlap >= options.found_histogram_min) & (ncc_values >= options.found_ncc_min)).any())
    return out
