"""Paper section 3, step 4: the compact description of each landmark, and the map's topology.

A landmark is described by where it is (centre, oriented box), what shape it has (planar with a normal, or
compact), what it looks like (mean HSV histogram, a dominant colour name, representative patches), how big it is,
who saw it (views, keyframes) and what localization matches against (its 3-D points with SIFT descriptors).
The topology links landmarks to the keyframes that see them (bearing and distance) and landmarks to each other
(co-visibility and route adjacency along the walk, with the offset between them).
"""

from __future__ import annotations

import numpy as np

from landmarks.types import (EDGE_COVISIBILITY, EDGE_ROUTE, HSV_HISTOGRAM_BINS, Edge, Keyframe, Landmark,
                             LandmarkView)

# Hue names per hue bin of HSV_HISTOGRAM_BINS (16 bins of 22.5 degrees, starting at 0 = red).
HUE_NAMES = ("red", "orange", "yellow", "green", "green", "green", "green", "green",
             "cyan", "blue", "blue", "blue", "purple", "purple", "pink", "red")


def bin_colour_names() -> list[str]:
    """The colour word of every bin of an HSV histogram (``HSV_HISTOGRAM_BINS`` layout, hue slowest).

    Value bin 0 (darkest quarter) is black; saturation bin 0 (least saturated quarter) is white in the brightest
    value bin and grey otherwise; the rest is named by hue, with dark-to-mid orange called brown (wood, cardboard).
    """
    hue_bins, saturation_bins, value_bins = HSV_HISTOGRAM_BINS
    names = []
    for h in range(hue_bins):
        hue = HUE_NAMES[h * len(HUE_NAMES) // hue_bins]
        for s in range(saturation_bins):
            for v in range(value_bins):
                if v == 0:
                    names.append("black")
                elif s == 0:
                    names.append("white" if v == value_bins - 1 else "grey")
                elif hue == "orange" and v < value_bins - 1:
                    names.append("brown")
                else:
                    names.append(hue)
    return names


BIN_COLOUR_NAMES = bin_colour_names()


def colour_name(histogram: np.ndarray) -> str:
    """The colour word holding the most mass of an HSV histogram."""
    mass: dict[str, float] = {}
    for name, value in zip(BIN_COLOUR_NAMES, np.asarray(histogram, np.float64)):
        mass[name] = mass.get(name, 0.0) + value
    return max(mass, key=lambda name: (mass[name], name))


def oriented_box(xyz: np.ndarray, percentile: float = 0.0,
                 normal: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(centre, axes, extent) of the points' oriented box.

    Axes are the principal axes (largest spread first; for a planar landmark the two in-plane axes and then
    ``normal``), unit columns, right-handed. Extent spans percentiles [p, 100 - p] of the points along each axis
    (``percentile`` 0 = min to max), and the centre is that box's centre.
    """
    mean = xyz.mean(0)
    centred = xyz - mean
    if normal is None:
        axes = principal_axes(centred)
    else:
        normal = normal / np.linalg.norm(normal)
        in_plane = centred - np.outer(centred @ normal, normal)
        first = principal_axes(in_plane)[:, 0]
        first = first - (first @ normal) * normal
        if np.linalg.norm(first) < 1e-9:  # no in-plane spread: any in-plane direction
            first = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
        first /= np.linalg.norm(first)
        axes = np.column_stack([first, np.cross(normal, first), normal])
    axes[:, 2] = np.cross(axes[:, 0], axes[:, 1])  # right-handed (keeps ``normal`` when given)
    projected = centred @ axes
    low = np.percentile(projected, percentile, axis=0)
    high = np.percentile(projected, 100 - percentile, axis=0)
    centre = mean + axes @ ((low + high) / 2)
    return centre, axes, high - low


def principal_axes(centred: np.ndarray) -> np.ndarray:
    """(3, 3) columns = principal directions of centred (n, 3) points, largest spread first."""
    values, vectors = np.linalg.eigh(centred.T @ centred)
    return vectors[:, np.argsort(values)[::-1]]


def camera_centre(keyframe: Keyframe) -> np.ndarray:
    return keyframe.world_from_cam[:3, 3]


def landmark_view(landmark_id: int, keyframe: Keyframe, box: tuple[float, float, float, float], num_points: int,
                  centre: np.ndarray) -> LandmarkView:
    """The landmark-keyframe observation: the box, and where the landmark's centre is from that camera."""
    world_from_cam = keyframe.world_from_cam
    in_cam = world_from_cam[:3, :3].T @ (centre - world_from_cam[:3, 3])
    distance = float(np.linalg.norm(in_cam))
    bearing = in_cam / distance if distance > 0 else np.array([0.0, 0.0, 1.0])
    return LandmarkView(landmark_id=landmark_id, keyframe_id=keyframe.keyframe_id, box=tuple(float(v) for v in box),
                        num_points=int(num_points), bearing_cam=bearing, distance=distance)


def max_baseline(centres: np.ndarray) -> float:
    """Largest distance between two of the (n, 3) camera centres (0 for fewer than two)."""
    if len(centres) < 2:
        return 0.0
    from scipy.spatial import ConvexHull, QhullError  # the hull's vertices are enough for the diameter
    try:
        centres = centres[ConvexHull(centres).vertices]
    except (QhullError, ValueError):
        pass  # flat or tiny sets: use every centre
    differences = centres[:, None, :] - centres[None, :, :]
    return float(np.sqrt((differences ** 2).sum(2)).max())


def _edge(kind: str, a: Landmark, b: Landmark, weight: float) -> Edge:
    offset = b.center - a.center
    return Edge(kind=kind, landmark_a=a.landmark_id, landmark_b=b.landmark_id, weight=float(weight),
                offset=offset, distance=float(np.linalg.norm(offset)))


def covisibility_edges(landmarks: list[Landmark], min_keyframes: int = 1) -> list[Edge]:
    """An edge between every two landmarks seen from at least ``min_keyframes`` common keyframes (weight = shared)."""
    # Pairs counted through the keyframes (keyframe -> the landmarks it sees), not by comparing every two landmarks:
    # the work is the pairs that share a keyframe, which a walk's length does not multiply.
    seen_by: dict[int, list[int]] = {}
    for i, lm in enumerate(landmarks):
        for keyframe in set(lm.keyframe_ids):
            seen_by.setdefault(keyframe, []).append(i)
    shared: dict[tuple[int, int], int] = {}
    for members in seen_by.values():
        for x, i in enumerate(members):
            for j in members[x + 1:]:
                shared[(i, j)] = shared.get((i, j), 0) + 1
    return [_edge(EDGE_COVISIBILITY, landmarks[i], landmarks[j], n) for (i, j), n in sorted(shared.items())
            if n >= max(1, min_keyframes)]


def sightings(frame_indices: list[int], max_gap: int) -> list[tuple[int, int]]:
    """Runs (first, last) of the sorted frame indices, a new run where consecutive frames are > max_gap apart."""
    runs: list[tuple[int, int]] = []
    for f in sorted(set(frame_indices)):
        if runs and f - runs[-1][1] <= max_gap:
            runs[-1] = (runs[-1][0], f)
        else:
            runs.append((f, f))
    return runs


def route_edges(landmarks: list[Landmark], frames_seen: dict[int, list[int]], max_gap: int) -> list[Edge]:
    """Edges between landmarks sighted one after the other along the walk.

    ``frames_seen``: landmark id -> recording indices of the frames that see it. Each landmark's sightings are
    runs of frames (a new run after ``max_gap`` frames unseen); runs of all landmarks are ordered by their first
    frame and each is linked to the next one of another landmark starting at most ``max_gap`` frames later.
    Weight = 1 / frames between the two starts (1 for the same frame); a pair met several times keeps its best.
    """
    if max_gap <= 0:
        return []
    by_id = {lm.landmark_id: lm for lm in landmarks}
    runs = sorted((first, last, lid) for lid, frames in frames_seen.items() if lid in by_id
                  for first, last in sightings(frames, max_gap))
    best: dict[tuple[int, int], float] = {}
    for i, (first, _, lid) in enumerate(runs):
        for j in range(i + 1, len(runs)):  # indices, not runs[i + 1:]: a copy of the tail per run is quadratic
            next_first, _, next_lid = runs[j]
            if next_first - first > max_gap:
                break
            if next_lid == lid:
                continue
            key = (min(lid, next_lid), max(lid, next_lid))
            best[key] = max(best.get(key, 0.0), 1.0 / max(1, next_first - first))
            break  # only the next landmark along the walk
    return [_edge(EDGE_ROUTE, by_id[a], by_id[b], w) for (a, b), w in sorted(best.items())]
