"""Saliency map, normalisation, threshold, clustering and landmark boxes (paper section 3.1, steps 3-5).

The saliency map is ``saliency_downscale`` (10) times smaller than the frame: cell (row, col) covers frame pixels
[10 col, 10 col + 9] x [10 row, 10 row + 9], i.e. in OpenCV's continuous coordinates (top-left pixel centre at
0, 0) the square [10 col - 0.5, 10 col + 9.5) x [10 row - 0.5, 10 row + 9.5). The map has ceil(w / 10) x
ceil(h / 10) cells, so every pixel falls in one.

Boxes are (x0, y0, x1, y1) in the same continuous frame coordinates as the points: a point (x, y) lies in the
box when x0 <= x < x1 and y0 <= y < y1. A cluster's bounding box is the union of its cells' squares.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from landmarks.options import DetectorOptions

Box = tuple[float, float, float, float]


def saliency_map_size(frame_size: tuple[int, int], downscale: int) -> tuple[int, int]:
    """(columns, rows) of the map for a (width, height) frame."""
    width, height = frame_size
    return math.ceil(width / downscale), math.ceil(height / downscale)


def point_cells(xy: np.ndarray, frame_size: tuple[int, int], downscale: int) -> tuple[np.ndarray, np.ndarray]:
    """Map (row, col) of each frame point (N, 2) in OpenCV pixel coordinates."""
    cols, rows = saliency_map_size(frame_size, downscale)
    col = np.clip(np.floor((xy[:, 0] + 0.5) / downscale), 0, cols - 1).astype(np.intp)
    row = np.clip(np.floor((xy[:, 1] + 0.5) / downscale), 0, rows - 1).astype(np.intp)
    return row, col


def saliency_map(xy: np.ndarray, levels: np.ndarray, frame_size: tuple[int, int],
                 options: DetectorOptions) -> np.ndarray:
    """Every point adds ``scale`` to each cell of the (2 scale + 1)^2 window around its cell.

    scale = pyramid level + ``saliency_scale_offset``; cells of the window outside the map are skipped. Computed
    as one point-count image per scale, box-summed with a window of that scale (exact, no loop over points).
    """
    cols, rows = saliency_map_size(frame_size, options.saliency_downscale)
    saliency = np.zeros((rows, cols), np.float32)
    if len(xy) == 0:
        return saliency
    row, col = point_cells(xy, frame_size, options.saliency_downscale)
    scales = levels.astype(np.intp) + options.saliency_scale_offset
    for scale in np.unique(scales):
        if scale <= 0:
            continue  # a scale-0 point adds 0
        chosen = scales == scale
        counts = np.bincount(row[chosen] * cols + col[chosen], minlength=rows * cols)
        counts = counts.reshape(rows, cols).astype(np.float32)
        side = 2 * int(scale) + 1
        window_sums = cv2.boxFilter(counts, -1, (side, side), normalize=False, borderType=cv2.BORDER_CONSTANT)
        saliency += float(scale) * window_sums
    return saliency


def normalise_saliency(saliency: np.ndarray, outliers: int = 5) -> np.ndarray:
    """Min-max normalise to [0, 1] after dropping the ``outliers`` smallest and largest values.

    The range is [k-th smallest + 1, k-th largest + 1] of the sorted values (k = ``outliers``); the dropped values
    clip to 0 and 1. A map whose range is empty (flat, or no more than 2k cells) normalises to all zeros.
    """
    values = np.sort(saliency, axis=None)
    if values.size <= 2 * outliers:
        return np.zeros(saliency.shape, np.float32)
    low, high = float(values[outliers]), float(values[values.size - 1 - outliers])
    if high <= low:
        return np.zeros(saliency.shape, np.float32)
    return np.clip((saliency - low) / (high - low), 0.0, 1.0).astype(np.float32)


def threshold_saliency(normalised: np.ndarray, threshold: float = 0.3) -> np.ndarray:
    """Cells strictly above ``threshold`` (the paper's "bigger than 0.3" -> 1)."""
    return normalised > threshold


def _causal_offsets(join_distance: float) -> list[tuple[int, int, float]]:
    """(drow, dcol, squared distance) of the cells visited before a cell in raster order, closer than
    ``join_distance``, nearest first (only these can hold an already-clustered cell near enough to join)."""
    reach = math.ceil(join_distance)
    offsets = []
    for drow in range(-reach, 1):
        for dcol in range(-reach, reach + 1):
            if drow == 0 and dcol >= 0:
                continue
            squared = float(drow * drow + dcol * dcol)
            if squared < join_distance ** 2:
                offsets.append((drow, dcol, squared))
    return sorted(offsets, key=lambda o: o[2])


def cluster_cells(mask: np.ndarray, join_distance: float = 3.0, distance: str = "nearest_member",
                  merge: bool = False) -> tuple[np.ndarray, int]:
    """The paper's sequential clustering of the non-zero cells, visited in raster order (row by row).

    Each cell joins the nearest existing cluster when closer than ``join_distance`` (cells, Euclidean), else it
    starts a new one; ties go to the cluster created first. Returns a label image (-1 = no cluster; labels are
    in creation order) and the number of clusters. ``distance`` is "nearest_member" (distance to the cluster's
    nearest cell) or "centre" (to the mean of its cells so far).

    ``merge``: a cell closer than the join distance to several clusters merges them all (with "nearest_member"
    this is single-linkage clustering, independent of the scan order). Without it (the literal paper) the cell
    joins only the nearest, and a blob that widens by 3 cells or more from one row to the next splits into
    strips that never rejoin.

    "nearest_member" is computed without a Python loop over cells and gives exactly the sequential result: the
    nearest member of any cluster is one of the earlier cells within the join distance, so each cell's
    nearest cluster is the cluster of its nearest earlier neighbour. Cells point to that neighbour (a forest
    whose roots start clusters), labels follow by pointer jumping, and the rare cells with two neighbours of
    different clusters at the same distance are re-pointed to the older cluster until nothing changes. With
    ``merge`` the clusters are the connected components of the "closer than the join distance" graph
    (hook-and-jump union over the same neighbour table). "centre" is a plain loop over the cells.
    """
    if distance == "centre":
        return _cluster_by_centre(mask, join_distance, merge)
    if distance != "nearest_member":
        raise ValueError(f"cluster distance {distance!r}: use 'nearest_member' or 'centre'")
    rows, cols = mask.shape
    labels = np.full((rows, cols), -1, np.int32)
    cell_row, cell_col = np.nonzero(mask)  # raster order
    count = len(cell_row)
    if count == 0:
        return labels, 0
    offsets = _causal_offsets(join_distance)
    if not offsets:  # join distance <= 1: no two cells are close enough, every cell is a cluster
        labels[cell_row, cell_col] = np.arange(count)
        return labels, count
    reach = math.ceil(join_distance)
    cell_index = np.full((rows + 2 * reach, cols + 2 * reach), -1, np.int64)
    cell_index[cell_row + reach, cell_col + reach] = np.arange(count)
    # neighbour[k, i]: index of the cell at offset k before cell i (-1: none), offsets sorted by distance.
    neighbour = np.stack([cell_index[cell_row + reach + dr, cell_col + reach + dc] for dr, dc, _ in offsets])
    squared = np.array([o[2] for o in offsets])[:, None]
    present = neighbour >= 0
    if merge:
        labels[cell_row, cell_col] = _linked_components(count, neighbour, present)
        return labels, int(labels.max()) + 1
    nearest = np.where(present, squared, np.inf).min(axis=0)
    is_root = ~np.isfinite(nearest)
    candidate = present & (squared == nearest[None, :])  # every earlier neighbour at the nearest distance
    parent = np.arange(count)
    has_parent = np.nonzero(~is_root)[0]
    parent[has_parent] = neighbour[candidate.argmax(axis=0)[has_parent], has_parent]
    cluster_of_root = np.cumsum(is_root) - 1  # clusters numbered in creation (raster) order of their roots
    tie_cells = np.nonzero(candidate.sum(axis=0) > 1)[0]
    tie_candidates = np.where(candidate[:, tie_cells], neighbour[:, tie_cells], -1)
    for _ in range(count + 1):  # converges in a few rounds; count + 1 bounds it
        cluster = cluster_of_root[_jump_to_roots(parent)]
        if len(tie_cells) == 0:
            break
        candidate_cluster = np.where(tie_candidates >= 0, cluster[np.maximum(tie_candidates, 0)], np.iinfo(np.int64).max)
        best = tie_candidates[candidate_cluster.argmin(axis=0), np.arange(len(tie_cells))]
        if np.array_equal(best, parent[tie_cells]):
            break
        parent[tie_cells] = best
    labels[cell_row, cell_col] = cluster
    return labels, int(is_root.sum())


def _jump_to_roots(parent: np.ndarray) -> np.ndarray:
    """Follow parent pointers (each pointing to an earlier or the same cell) to the roots."""
    while True:
        jumped = parent[parent]
        if np.array_equal(jumped, parent):
            return parent
        parent = jumped


def _linked_components(count: int, neighbour: np.ndarray, present: np.ndarray) -> np.ndarray:
    """Cluster of every cell when any two cells closer than the join distance share a cluster (single
    linkage), numbered by each cluster's first cell in raster order. Hook-and-jump union of the neighbour pairs."""
    cell = np.broadcast_to(np.arange(count), neighbour.shape)[present]
    other = neighbour[present]
    root = np.arange(count)
    while True:
        root_a, root_b = root[cell], root[other]
        differ = root_a != root_b
        if not differ.any():
            break
        # Hook the larger root under the smaller, so every root stays the first cell of its cluster.
        np.minimum.at(root, np.maximum(root_a, root_b)[differ], np.minimum(root_a, root_b)[differ])
        root = _jump_to_roots(root)
    _, cluster = np.unique(root, return_inverse=True)
    return cluster.astype(np.int32)


def _cluster_by_centre(mask: np.ndarray, join_distance: float, merge: bool) -> tuple[np.ndarray, int]:
    """Sequential clustering by distance to the cluster centres (the mean of their cells so far)."""
    cell_row, cell_col = np.nonzero(mask)
    owner = np.full(len(cell_row), -1)  # cluster of each cell, by cell order
    sums = np.zeros((len(cell_row), 2))
    sizes = np.zeros(len(cell_row))
    alive = np.zeros(len(cell_row), bool)  # clusters not merged into an older one
    clusters = 0
    for i, (row, col) in enumerate(zip(cell_row.tolist(), cell_col.tolist())):
        target = -1
        if clusters:
            live = np.nonzero(alive[:clusters])[0]
            centres = sums[live] / sizes[live, None]
            gaps = np.hypot(centres[:, 0] - row, centres[:, 1] - col)
            near = live[gaps < join_distance]
            if len(near):
                target = int(live[gaps.argmin()]) if not merge else int(near.min())
                if merge and len(near) > 1:
                    for other in near[near != target].tolist():
                        owner[owner == other] = target
                        sums[target] += sums[other]
                        sizes[target] += sizes[other]
                        alive[other] = False
        if target < 0:
            target = clusters
            alive[target] = True
            clusters += 1
        owner[i] = target
        sums[target] += (row, col)
        sizes[target] += 1
    labels = np.full(mask.shape, -1, np.int32)
    if len(cell_row):
        _, renumbered = np.unique(owner, return_inverse=True)  # surviving clusters, in creation order
        labels[cell_row, cell_col] = renumbered
        clusters = int(renumbered.max()) + 1
    return labels, clusters


def cluster_boxes(labels: np.ndarray, n_clusters: int, frame_size: tuple[int, int],
                  options: DetectorOptions) -> list[Box]:
    """Boxes of the clusters with at least ``min_cluster_cells`` cells, shrunk, in frame pixels, big enough.

    Per cluster: the bounding box of its cells (union of the cell squares), shrunk to (1 - box_shrink) of its
    width and height about its centre, converted to frame pixels (x10, OpenCV convention), clipped to the
    frame, dropped when narrower or lower than ``min_box_size`` pixels. Sorted by cluster creation order.
    """
    cell_row, cell_col = np.nonzero(labels >= 0)
    if len(cell_row) == 0:
        return []
    label = labels[cell_row, cell_col]
    sizes = np.bincount(label, minlength=n_clusters)
    big = np.nonzero(sizes >= max(1, options.min_cluster_cells))[0]
    if len(big) == 0:
        return []
    row0 = np.full(n_clusters, np.iinfo(np.intp).max)
    col0 = row0.copy()
    row1 = np.full(n_clusters, -1)
    col1 = row1.copy()
    np.minimum.at(row0, label, cell_row)
    np.minimum.at(col0, label, cell_col)
    np.maximum.at(row1, label, cell_row)
    np.maximum.at(col1, label, cell_col)
    # Cell edges (map units): a cluster of columns c0..c1 spans [c0, c1 + 1).
    left, right = col0[big].astype(float), col1[big] + 1.0
    top, bottom = row0[big].astype(float), row1[big] + 1.0
    keep = 1.0 - options.box_shrink
    centre_x, centre_y = (left + right) / 2, (top + bottom) / 2
    half_w, half_h = (right - left) / 2 * keep, (bottom - top) / 2 * keep
    f = options.saliency_downscale
    width, height = frame_size
    x0 = np.clip((centre_x - half_w) * f - 0.5, -0.5, width - 0.5)
    x1 = np.clip((centre_x + half_w) * f - 0.5, -0.5, width - 0.5)
    y0 = np.clip((centre_y - half_h) * f - 0.5, -0.5, height - 0.5)
    y1 = np.clip((centre_y + half_h) * f - 0.5, -0.5, height - 0.5)
    large = (x1 - x0 >= options.min_box_size) & (y1 - y0 >= options.min_box_size)
    return [(float(a), float(b), float(c), float(d)) for a, b, c, d in zip(x0[large], y0[large], x1[large], y1[large])]


def landmark_boxes(xy: np.ndarray, levels: np.ndarray, frame_size: tuple[int, int],
                   options: DetectorOptions) -> list[Box]:
    """Steps 3-5 of the paper for one frame's points: saliency -> normalise -> threshold -> cluster -> boxes."""
    saliency = saliency_map(xy, levels, frame_size, options)
    salient = threshold_saliency(normalise_saliency(saliency, options.normalise_outliers),
                                 options.saliency_threshold)
    labels, n_clusters = cluster_cells(salient, options.cluster_join_distance, options.cluster_distance,
                                       options.cluster_merge)
    return cluster_boxes(labels, n_clusters, frame_size, options)
