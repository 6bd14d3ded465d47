"""Paper section 3.2: combine the patches of one landmark into a compact set of distinct views.

Distance between two groups of patches (each patch starts as its own group):

* infinite when the intersection of the groups' mean colour HSV histograms is below 0.3;
* else infinite when their NCC is below 0.4;
* else 1 / NCC.

The closest pair with a finite distance is merged, the merged group's mean histogram recomputed, and this repeats
until no finite distance is left ("repeated until all the similar patches are combined"). One merge per round
with an exact recompute is the plain reading of steps 3-5; how NCC compares two groups is ``linkage`` (see
``LandmarkOptions.patch_linkage``). Each group keeps one representative patch: its medoid.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from landmarks.types import HSV_HISTOGRAM_BINS

HSV_RANGES = [0, 180, 0, 256, 0, 256]  # OpenCV 8-bit HSV: hue 0..179, saturation and value 0..255


def hsv_histogram(bgr: np.ndarray) -> np.ndarray:
    """Colour histogram of a BGR patch in HSV, ``HSV_HISTOGRAM_BINS`` bins (hue slowest), float32, sum 1."""
    hsv = cv2.cvtColor(np.ascontiguousarray(bgr), cv2.COLOR_BGR2HSV)
    hist = cv2.calcHist([hsv], [0, 1, 2], None, list(HSV_HISTOGRAM_BINS), HSV_RANGES).ravel()
    total = hist.sum()
    return (hist / total if total > 0 else hist).astype(np.float32)


def histogram_intersection(a: np.ndarray, b: np.ndarray) -> float:
    """Sum of bin-wise minima of two histograms normalised to sum 1: 1 = same colours, 0 = no colour in common."""
    return float(np.minimum(a, b).sum())


def ncc_vector(bgr: np.ndarray, size: int) -> np.ndarray:
    """The patch as grey ``size`` x ``size``, zero mean, unit norm, flattened: NCC of two patches = their dot product."""
    grey = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY) if bgr.ndim == 3 else bgr
    small = cv2.resize(grey, (size, size), interpolation=cv2.INTER_AREA).astype(np.float64).ravel()
    small -= small.mean()
    norm = np.linalg.norm(small)
    # A flat patch correlates with nothing: a zero vector gives NCC 0 with everything.
    return (small / norm if norm > 1e-9 else np.zeros_like(small)).astype(np.float32)


def ncc(a: np.ndarray, b: np.ndarray, size: int = 32) -> float:
    """Normalised cross-correlation of two BGR (or grey) patches after resizing both to ``size`` x ``size``."""
    return float(ncc_vector(a, size) @ ncc_vector(b, size))


def patch_distance(histogram_overlap: float, ncc_value: float, histogram_min: float = 0.3,
                   ncc_min: float = 0.4) -> float:
    """The paper's distance: inf if the histogram intersection < ``histogram_min``, inf if NCC < ``ncc_min``, else 1/NCC."""
    if histogram_overlap < histogram_min or ncc_value < ncc_min:
        return float("inf")
    return 1.0 / ncc_value


@dataclass
class PatchGroups:
    """The result of combining n patches."""

    labels: np.ndarray  # (n,) int: group of each patch, 0..g-1, groups numbered by first member
    members: list[np.ndarray]  # per group, its patch indices (sorted)
    histograms: list[np.ndarray]  # per group, its mean HSV histogram
    representatives: list[int]  # per group, the patch index of its medoid (highest mean NCC to the other members)
    merges: int  # merges made


def combine_patches(histograms: np.ndarray, ncc_vectors: np.ndarray, histogram_min: float = 0.3,
                    ncc_min: float = 0.4, linkage: str = "complete") -> PatchGroups:
    """Paper 3.2 on n patches given as (n, bins) histograms and (n, d) vectors from :func:`ncc_vector`."""
    histograms = np.asarray(histograms, np.float64)
    vectors = np.asarray(ncc_vectors, np.float64)
    n = len(histograms)
    if n == 0:
        return PatchGroups(np.zeros(0, int), [], [], [], 0)
    patch_ncc = np.clip(vectors @ vectors.T, -1.0, 1.0)
    groups: list[list[int]] = [[i] for i in range(n)]
    group_hist = histograms.copy()
    group_ncc = patch_ncc.copy()  # linkage NCC between groups, kept up to date by Lance-Williams updates
    alive = np.ones(n, bool)
    # Histogram intersections, row by row (an (n, n, bins) array would not fit for landmarks with many views).
    overlap = np.array([np.minimum(h[None, :], group_hist).sum(1) for h in group_hist])
    everyone = np.arange(n)

    def scores(rows: np.ndarray) -> np.ndarray:
        """(len(rows), n): the NCC of every allowed pair (a finite paper distance), -inf for the others."""
        allowed = (overlap[rows] >= histogram_min) & (group_ncc[rows] >= ncc_min) & alive[None, :]
        allowed[np.arange(len(rows)), rows] = False
        return np.where(allowed, group_ncc[rows], -np.inf)

    # Each row's best partner, kept up to date: a merge changes two rows and two columns, so a round costs O(n)
    # plus the rows whose best was one of the two, not a scan of all n^2 pairs (cubic over the n - 1 merges).
    # Ties go to the lowest (row, column), as one argmax over the whole matrix would break them.
    row_scores = scores(everyone)
    best_column = np.argmax(row_scores, axis=1)
    best_score = row_scores[everyone, best_column]
    del row_scores
    merges = 0
    while True:
        # Smallest 1/NCC = largest NCC among the allowed pairs.
        a = int(np.argmax(best_score))
        if not best_score[a] > -np.inf:
            break
        a, b = min(a, int(best_column[a])), max(a, int(best_column[a]))
        size_a, size_b = len(groups[a]), len(groups[b])
        if linkage == "complete":
            merged = np.minimum(group_ncc[a], group_ncc[b])
        elif linkage == "single":
            merged = np.maximum(group_ncc[a], group_ncc[b])
        elif linkage == "average":
            merged = (size_a * group_ncc[a] + size_b * group_ncc[b]) / (size_a + size_b)
        else:
            raise ValueError(f"linkage {linkage!r}: complete, average or single")
        group_ncc[a, :] = merged
        group_ncc[:, a] = merged
        groups[a] = sorted(groups[a] + groups[b])
        groups[b] = []
        alive[b] = False
        # Step 4: the merged group's mean histogram (mean over its patches), and its overlap with every group.
        group_hist[a] = histograms[groups[a]].mean(0)
        row = np.minimum(group_hist[a][None, :], group_hist).sum(1)
        overlap[a, :] = row
        overlap[:, a] = row
        merges += 1
        best_score[b] = -np.inf
        column_a = scores(np.array([a]))[0]  # row a = column a (both matrices stay symmetric)
        stale = alive & ((best_column == a) | (best_column == b))
        stale[a] = True
        fresh = alive & ~stale
        better = fresh & ((column_a > best_score) | ((column_a == best_score) & (a < best_column)))
        best_score[better], best_column[better] = column_a[better], a
        rows = np.flatnonzero(stale)
        if len(rows):
            recomputed = scores(rows)
            best_column[rows] = np.argmax(recomputed, axis=1)
            best_score[rows] = recomputed[np.arange(len(rows)), best_column[rows]]
    kept = [g for g in groups if g]
    kept.sort(key=lambda g: g[0])
    labels = np.empty(n, int)
    for label, members in enumerate(kept):
        labels[members] = label
    representatives = []
    for members in kept:
        sub = patch_ncc[np.ix_(members, members)]
        representatives.append(int(members[int(np.argmax(sub.sum(1)))]))
    return PatchGroups(labels=labels, members=[np.array(g) for g in kept],
                       histograms=[histograms[g].mean(0).astype(np.float32) for g in kept],
                       representatives=representatives, merges=merges)


def select_representatives(groups: PatchGroups, keyframes: np.ndarray, max_patches: int) -> list[int]:
    """Group indices to keep: the largest groups first, one patch per keyframe, at most ``max_patches`` (0 = all).

    ``keyframes`` (n,) gives each patch's keyframe: two groups whose medoids come from the same frame are two boxes
    of one viewpoint, so only the larger is kept (the landmark's set should be "from different points of view").
    """
    order = sorted(range(len(groups.members)), key=lambda g: (-len(groups.members[g]), g))
    chosen, used = [], set()
    for g in order:
        keyframe = int(keyframes[groups.representatives[g]])
        if keyframe in used:
            continue
        chosen.append(g)
        used.add(keyframe)
        if max_patches and len(chosen) >= max_patches:
            break
    return chosen


def crop(image: np.ndarray, box: tuple[float, float, float, float]) -> np.ndarray:
    """The pixels of ``image`` whose centres lie in ``box`` (x0 <= x < x1), at least one pixel."""
    height, width = image.shape[:2]
    x0, y0, x1, y1 = box
    c0, r0 = int(np.clip(np.ceil(x0), 0, width - 1)), int(np.clip(np.ceil(y0), 0, height - 1))
    c1, r1 = int(np.clip(np.ceil(x1), c0 + 1, width)), int(np.clip(np.ceil(y1), r0 + 1, height))
    return image[r0:r1, c0:c1]


def downscale(bgr: np.ndarray, max_side: int = 0) -> np.ndarray:
    """``bgr`` shrunk so its longer side is at most ``max_side`` (0 = as is; a smaller image is returned as is)."""
    if max_side and max(bgr.shape[:2]) > max_side:
        scale = max_side / max(bgr.shape[:2])
        size = (max(1, round(bgr.shape[1] * scale)), max(1, round(bgr.shape[0] * scale)))
        bgr = cv2.resize(bgr, size, interpolation=cv2.INTER_AREA)
    return bgr


def png_bytes(bgr: np.ndarray, max_side: int = 0) -> bytes:
    """The patch as PNG, downscaled so its longer side is at most ``max_side`` (0 = as is)."""
    ok, encoded = cv2.imencode(".png", downscale(bgr, max_side))
    if not ok:
        raise ValueError(f"could not encode a {bgr.shape} patch as PNG")
    return encoded.tobytes()


def decode_png(png: bytes) -> np.ndarray | None:
    """A stored patch PNG as BGR (None when the bytes are not an image)."""
    return cv2.imdecode(np.frombuffer(png, dtype=np.uint8), cv2.IMREAD_COLOR)
