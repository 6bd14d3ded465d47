"""Landmark ids kept across ``lmap extend``: a landmark of the new map takes the id of the old landmark it shares
the most views with, so that what a robot (or issue 15's change detection) knows as landmark 12 stays 12.

Two views are the same view when they are of the same frame of the same walk and their boxes overlap with IoU >=
``min_iou`` (the extend reuses the old walks' detections, so an unchanged landmark's views come back box for box).
Frames are compared as (walk label, image name): a one-walk map names a frame IMAGE, a map of several walks
LABEL/IMAGE, and the old map of an extend often has one walk while the new one has several.

The matching is one-to-one and greedy by shared views (ties: the smaller new id, then the smaller old id), so it
is deterministic; the ground takes the old ground's id. Every other new landmark gets an id above the old maximum,
in the order of its own id. numpy-free and pycolmap-free: plain dataclasses in, plain dicts out.
"""

from __future__ import annotations

from collections import defaultdict

from landmarks.types import WALK_SEPARATOR, LandmarkMap

MIN_IOU = 0.5  # two boxes of one frame are the same view at or above this intersection over union


def frame_keys(landmark_map: LandmarkMap) -> dict[int, tuple[str, str]]:
    """keyframe id -> (walk label, image name): the frame whatever the map's naming (bare or LABEL/IMAGE)."""
    walks = landmark_map.walks_or_implicit()
    label_of = {w.walk_id: w.label for w in walks}
    keys = {}
    for keyframe in landmark_map.keyframes:
        label = label_of.get(keyframe.walk_id, "")
        prefix = label + WALK_SEPARATOR
        image = keyframe.name[len(prefix):] if len(walks) > 1 and keyframe.name.startswith(prefix) else keyframe.name
        keys[keyframe.keyframe_id] = (label, image)
    return keys


def box_iou(a: tuple[float, float, float, float], b: tuple[float, float, float, float]) -> float:
    """Intersection over union of two (x0, y0, x1, y1) boxes; 0 when they do not overlap or both are empty."""
    width = min(a[2], b[2]) - max(a[0], b[0])
    height = min(a[3], b[3]) - max(a[1], b[1])
    if width <= 0 or height <= 0:
        return 0.0
    inter = width * height
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def shared_views(old: LandmarkMap, new: LandmarkMap, min_iou: float = MIN_IOU) -> dict[tuple[int, int], int]:
    """(new landmark id, old landmark id) -> how many of the new landmark's views are views of the old one (same
    frame, IoU >= ``min_iou`` with one of its views there)."""
    old_keys, new_keys = frame_keys(old), frame_keys(new)
    old_views = defaultdict(list)  # frame -> [(old landmark id, box)]
    for view in old.views:
        old_views[old_keys[view.keyframe_id]].append((view.landmark_id, tuple(view.box)))
    shared: dict[tuple[int, int], int] = defaultdict(int)
    for view in new.views:
        matched = {old_id for old_id, box in old_views.get(new_keys[view.keyframe_id], ())
                   if box_iou(tuple(view.box), box) >= min_iou}
        for old_id in matched:
            shared[view.landmark_id, old_id] += 1
    return dict(shared)


def match_landmark_ids(old: LandmarkMap, new: LandmarkMap, min_iou: float = MIN_IOU) -> dict[int, int]:
    """new landmark id -> its id in the extended map (every new landmark, one-to-one; see the module)."""
    shared = shared_views(old, new, min_iou)
    mapping: dict[int, int] = {}
    taken: set[int] = set()
    for (new_id, old_id), _count in sorted(shared.items(), key=lambda item: (-item[1], item[0][0], item[0][1])):
        if new_id not in mapping and old_id not in taken:
            mapping[new_id] = old_id
            taken.add(old_id)
    if old.ground is not None and new.ground is not None and new.ground.landmark_id not in mapping \
            and old.ground.landmark_id not in taken:
        mapping[new.ground.landmark_id] = old.ground.landmark_id
        taken.add(old.ground.landmark_id)
    next_id = max((lm.landmark_id for lm in old.landmarks), default=-1) + 1
    for landmark in sorted(new.landmarks, key=lambda lm: lm.landmark_id):
        if landmark.landmark_id not in mapping:
            mapping[landmark.landmark_id] = next_id
            next_id += 1
    return mapping


def renumber_landmarks(landmark_map: LandmarkMap, mapping: dict[int, int]) -> None:
    """Give every landmark of ``landmark_map`` its id in ``mapping`` (in place): the landmarks (then sorted by id, as
    the reader lists them), their points, views, patches and edges. ``mapping`` must be one-to-one and cover every
    landmark."""
    ids = [lm.landmark_id for lm in landmark_map.landmarks]
    missing = [i for i in ids if i not in mapping]
    if missing:
        raise ValueError(f"renumber_landmarks: no new id for landmarks {missing[:10]}")
    targets = [mapping[i] for i in ids]
    if len(set(targets)) != len(targets):
        raise ValueError("renumber_landmarks: two landmarks would get the same id")
    for landmark in landmark_map.landmarks:
        landmark.landmark_id = mapping[landmark.landmark_id]
    landmark_map.landmarks.sort(key=lambda lm: lm.landmark_id)
    for item in (*landmark_map.points, *landmark_map.views, *landmark_map.patches):
        item.landmark_id = mapping[item.landmark_id]
    for edge in landmark_map.edges:
        edge.landmark_a, edge.landmark_b = mapping[edge.landmark_a], mapping[edge.landmark_b]


def carry_landmark_ids(old: LandmarkMap, new: LandmarkMap, min_iou: float = MIN_IOU) -> dict[int, int]:
    """Renumber ``new``'s landmarks (in place) so that those it shares with ``old`` keep their old ids; returns the
    mapping (new map's landmark id before -> after)."""
    mapping = match_landmark_ids(old, new, min_iou)
    renumber_landmarks(new, mapping)
    return mapping
