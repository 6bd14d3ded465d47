"""Each rule of the paper's saliency, clustering and box steps, pinned by an input where that rule decides."""

from __future__ import annotations

import math

import numpy as np
import pytest

from landmarks.options import DetectorOptions
from landmarks.saliency import (cluster_boxes, cluster_cells, landmark_boxes, normalise_saliency, point_cells,
                                saliency_map, saliency_map_size, threshold_saliency)

FRAME = (540, 360)  # map 54 x 36


def reference_clusters(mask: np.ndarray, join_distance: float, distance: str) -> tuple[np.ndarray, int]:
    """The paper's clustering read literally: raster order, nearest cluster over all clusters, first on ties."""
    clusters: list[list[tuple[int, int]]] = []
    labels = np.full(mask.shape, -1)
    for r in range(mask.shape[0]):
        for c in range(mask.shape[1]):
            if not mask[r, c]:
                continue
            if clusters:
                if distance == "nearest_member":
                    gaps = [min(math.hypot(r - a, c - b) for a, b in members) for members in clusters]
                else:
                    gaps = [math.hypot(r - np.mean([a for a, _ in m]), c - np.mean([b for _, b in m])) for m in clusters]
                nearest = int(np.argmin(gaps))
                if gaps[nearest] < join_distance:
                    clusters[nearest].append((r, c))
                    labels[r, c] = nearest
                    continue
            clusters.append([(r, c)])
            labels[r, c] = len(clusters) - 1
    return labels, len(clusters)


def reference_single_linkage(mask: np.ndarray, join_distance: float) -> tuple[np.ndarray, int]:
    """Connected components of the cells under "closer than join_distance", numbered by first cell."""
    cells = list(zip(*np.nonzero(mask)))
    labels = np.full(mask.shape, -1)
    n = 0
    for start in cells:
        if labels[start] >= 0:
            continue
        labels[start] = n
        stack = [start]
        while stack:
            a = stack.pop()
            for b in cells:
                if labels[b] < 0 and math.hypot(a[0] - b[0], a[1] - b[1]) < join_distance:
                    labels[b] = n
                    stack.append(b)
        n += 1
    return labels, n


def mask_from(cells: list[tuple[int, int]], shape=(36, 54)) -> np.ndarray:
    mask = np.zeros(shape, bool)
    for r, c in cells:
        mask[r, c] = True
    return mask


def boxes_of(mask: np.ndarray, **changes) -> list:
    options = DetectorOptions(**changes)
    labels, n = cluster_cells(mask, options.cluster_join_distance, options.cluster_distance, options.cluster_merge)
    return cluster_boxes(labels, n, FRAME, options)


# --- saliency map ------------------------------------------------------------------------------------------

def test_map_is_ten_times_smaller_and_cells_follow_opencv_pixel_centres():
    assert saliency_map_size(FRAME, 10) == (54, 36)
    assert saliency_map_size((545, 361), 10) == (55, 37)  # every pixel falls in a cell
    xy = np.array([[9.4, 0.0], [9.6, 0.0], [-0.5, 19.4], [539.0, 359.0]], np.float32)
    row, col = point_cells(xy, FRAME, 10)
    assert col.tolist() == [0, 1, 0, 53]  # pixel 9 is in cell 0, pixel 10 in cell 1
    assert row.tolist() == [0, 0, 1, 35]


@pytest.mark.parametrize("level", [0, 1, 2, 3])
def test_point_adds_its_scale_to_a_window_of_radius_scale(level):
    options = DetectorOptions()
    xy = np.array([[205.0, 155.0]], np.float32)  # cell (row 15, col 20)
    saliency = saliency_map(xy, np.array([level], np.int8), FRAME, options)
    scale = level + 1  # default: levels count from 1 (saliency_scale_offset = 1)
    expected = np.zeros((36, 54), np.float32)
    expected[15 - scale:15 + scale + 1, 20 - scale:20 + scale + 1] = scale
    np.testing.assert_array_equal(saliency, expected)


def test_literal_reading_level_zero_adds_nothing():
    options = DetectorOptions(saliency_scale_offset=0)
    xy = np.array([[205.0, 155.0], [305.0, 155.0]], np.float32)
    saliency = saliency_map(xy, np.array([0, 2], np.int8), FRAME, options)
    assert saliency[:, :25].sum() == 0  # the level-0 point at column 20 adds 0
    assert saliency[15, 30] == 2 and saliency[13:18, 28:33].min() == 2 and saliency.sum() == 2 * 25


def test_windows_clip_at_the_map_border_and_points_add_up():
    options = DetectorOptions()
    xy = np.array([[0.0, 0.0], [3.0, 4.0]], np.float32)  # both in cell (0, 0), level 1: scale 2, radius 2
    saliency = saliency_map(xy, np.array([1, 1], np.int8), FRAME, options)
    assert saliency[:3, :3].tolist() == [[4.0] * 3] * 3
    assert saliency.sum() == 4 * 9


# --- normalisation and threshold -----------------------------------------------------------------------------

def test_five_largest_values_are_dropped_before_normalising():
    saliency = np.zeros((36, 54), np.float32)
    saliency[20, :20] = 50  # a moderate region
    saliency[0, :5] = 1000  # five outliers: dropped, the region becomes the maximum
    normalised = normalise_saliency(saliency, 5)
    assert normalised[20, :20].min() == 1.0 and normalised[0, :5].min() == 1.0  # outliers clip to 1
    saliency[0, 5] = 1000  # a sixth large value is no outlier: the region falls under the threshold
    assert normalise_saliency(saliency, 5)[20, 0] == pytest.approx(0.05)
    assert threshold_saliency(normalise_saliency(saliency, 5), 0.3)[20].sum() == 0


def test_five_smallest_values_are_dropped_before_normalising():
    saliency = np.full((36, 54), 100, np.float32)
    saliency[35, :5] = 0  # five low outliers: the floor of the range is 100
    saliency[10:14, 10:20] = 120
    normalised = normalise_saliency(saliency, 5)
    assert normalised[0, 0] == 0.0 and normalised[10, 10] == 1.0
    assert threshold_saliency(normalised, 0.3).sum() == 40
    saliency[35, 5] = 0  # six zeros: the floor is 0 and the whole background (100/120) is salient
    assert threshold_saliency(normalise_saliency(saliency, 5), 0.3).sum() == 36 * 54 - 6


def test_plain_min_max_when_no_outliers_and_flat_maps_give_nothing():
    saliency = np.zeros((36, 54), np.float32)
    saliency[0, 0] = 200
    saliency[5, 5] = 100
    assert normalise_saliency(saliency, 0)[5, 5] == 0.5
    assert normalise_saliency(saliency, 5).max() == 0.0  # 6th largest = 0 = floor: empty range
    assert normalise_saliency(np.full((4, 2), 3.0, np.float32), 5).max() == 0.0  # 8 cells <= 2 x 5


def test_threshold_is_strictly_above_0_3():
    saliency = np.zeros((36, 54), np.float32)
    saliency[0, :6] = 100  # 6th largest = 100 (the 5 largest dropped are also 100)
    saliency[10, 10] = 30
    saliency[10, 20] = 31
    salient = threshold_saliency(normalise_saliency(saliency, 5), DetectorOptions().saliency_threshold)
    assert not salient[10, 10] and salient[10, 20]  # 0.30 -> 0, 0.31 -> 1


# --- clustering ----------------------------------------------------------------------------------------------

def test_join_distance_is_strictly_below_3():
    assert cluster_cells(mask_from([(5, 5), (5, 8)]), 3.0)[1] == 2  # distance 3.0: not joined
    assert cluster_cells(mask_from([(5, 5), (7, 7)]), 3.0)[1] == 1  # distance 2.83: joined
    assert cluster_cells(mask_from([(5, 5), (5, 8)]), 3.01)[1] == 1
    assert DetectorOptions().cluster_join_distance == 3.0


def test_literal_sequential_clustering_never_merges_two_clusters():
    # (0,0) and (0,5) start two clusters; (1,2) and (1,3) join the first, although (1,3) is within 2.3 cells
    # of the second: connected components would give one cluster, the paper's sequential rule gives two.
    labels, n = cluster_cells(mask_from([(0, 0), (0, 5), (1, 2), (1, 3)]), 3.0)
    assert n == 2
    assert labels[0, 0] == labels[1, 2] == labels[1, 3] == 0 and labels[0, 5] == 1
    labels, n = cluster_cells(mask_from([(0, 0), (0, 5), (1, 2), (1, 3)]), 3.0, merge=True)
    assert n == 1  # the default (cluster_merge): the bridging cell merges them


def test_literal_rule_splits_a_widening_blob_merge_keeps_it_whole():
    # A diamond: each row is 3+ cells wider than the one above on both sides, so the literal rule starts a new
    # cluster on the left of every widening row and the blob ends up in vertical strips.
    mask = np.zeros((20, 40), bool)
    for r, half in enumerate([1, 4, 7, 10, 10, 7, 4, 1]):
        mask[5 + r, 20 - half:20 + half + 1] = True
    assert cluster_cells(mask, 3.0, merge=False)[1] > 1
    assert cluster_cells(mask, 3.0, merge=True)[1] == 1
    assert DetectorOptions().cluster_merge


@pytest.mark.parametrize("join", [1.0, 1.5, 2.0, 3.0, 3.5])
def test_merged_clustering_equals_single_linkage(join):
    rng = np.random.default_rng(5)
    for _ in range(30):
        mask = rng.random((int(rng.integers(3, 20)), int(rng.integers(3, 20)))) < rng.uniform(0.05, 0.5)
        labels, n = cluster_cells(mask, join, "nearest_member", merge=True)
        ref_labels, ref_n = reference_single_linkage(mask, join)
        assert n == ref_n
        np.testing.assert_array_equal(labels, ref_labels)


def test_nearest_member_keeps_a_long_object_whole_centre_splits_it():
    mask = np.zeros((36, 54), bool)
    mask[10:14, 5:45] = True  # a poster 40 cells wide
    assert cluster_cells(mask, 3.0, "nearest_member")[1] == 1
    assert cluster_cells(mask, 3.0, "centre")[1] > 5


@pytest.mark.parametrize("distance", ["nearest_member", "centre"])
def test_fast_clustering_equals_the_literal_paper_loop(distance):
    rng = np.random.default_rng(3)
    for trial in range(60):
        shape = (int(rng.integers(4, 20)), int(rng.integers(4, 20)))
        mask = rng.random(shape) < rng.uniform(0.05, 0.5)
        join = float(rng.choice([1.5, 2.0, 2.3, 3.0, 3.5]))
        labels, n = cluster_cells(mask, join, distance)
        ref_labels, ref_n = reference_clusters(mask, join, distance)
        assert n == ref_n, (trial, join)
        np.testing.assert_array_equal(labels, ref_labels)


def test_ties_go_to_the_older_cluster():
    # (2,2) is at distance 2 from (0,2) (cluster 0) and from (2,0) (cluster 1): it joins cluster 0.
    labels, n = cluster_cells(mask_from([(0, 2), (2, 0), (2, 2)]), 2.5)
    assert n == 2 and labels[2, 2] == 0
    # (0,0) starts cluster 0, (0,3) cluster 1, (2,1) joins 0. (2,3) is at distance 2 from (0,3) above it and from
    # (2,1) on its left: it joins cluster 0, the older one, although the cell above is looked up first.
    labels, n = cluster_cells(mask_from([(0, 0), (0, 3), (2, 1), (2, 3)]), 2.5)
    assert n == 2 and labels[2, 1] == 0 and labels[2, 3] == 0 and labels[0, 3] == 1


# --- boxes ---------------------------------------------------------------------------------------------------

def test_clusters_under_8_cells_are_dropped():
    eight = [(r, c) for r in (10, 11) for c in range(20, 24)]  # 2 x 4 cells: a 40 x 20 px box, 24 x 12 shrunk
    assert len(boxes_of(mask_from(eight))) == 1
    assert boxes_of(mask_from(eight[:-1])) == []  # same bounding box, 7 cells
    assert len(boxes_of(mask_from(eight[:-1]), min_cluster_cells=7)) == 1


def test_box_is_the_cells_bounding_box_shrunk_by_40_percent_in_frame_pixels():
    mask = np.zeros((36, 54), bool)
    mask[5:15, 10:20] = True  # cells cols 10..19, rows 5..14: frame x [99.5, 199.5), y [49.5, 149.5)
    mask[9, 10:20] = False  # holes do not change the bounding box
    (box,) = boxes_of(mask)
    assert box == pytest.approx((119.5, 69.5, 179.5, 129.5))  # 60 x 60 around (149.5, 99.5)
    (box,) = boxes_of(mask, box_shrink=0.0)
    assert box == pytest.approx((99.5, 49.5, 199.5, 149.5))


def test_boxes_under_7_px_are_dropped():
    one_row = mask_from([(10, c) for c in range(20, 32)])  # 120 x 10 px -> 72 x 6 px after the shrink
    assert boxes_of(one_row) == []
    assert len(boxes_of(one_row, min_box_size=6.0)) == 1
    two_rows = mask_from([(r, c) for r in (10, 11) for c in range(20, 32)])  # 72 x 12 px
    (box,) = boxes_of(two_rows)
    assert box[3] - box[1] == pytest.approx(12.0)
    one_col = mask_from([(r, 20) for r in range(10, 22)])
    assert boxes_of(one_col) == []  # the rule holds in x too


def test_boxes_are_clipped_to_the_frame():
    options = DetectorOptions(box_shrink=0.0)
    mask = np.zeros((37, 55), bool)
    mask[30:37, 45:55] = True  # a 545 x 361 frame: the last cells run past the frame
    labels, n = cluster_cells(mask)
    (box,) = cluster_boxes(labels, n, (545, 361), options)
    assert box == pytest.approx((449.5, 299.5, 544.5, 360.5))


def test_points_to_boxes_end_to_end():
    # A textured patch: points every 5 px on all four levels over 120 x 100 px, plus a few scattered points.
    grid_x, grid_y = np.meshgrid(np.arange(200, 320, 5), np.arange(100, 200, 5))
    patch = np.stack([grid_x.ravel(), grid_y.ravel()], axis=1).astype(np.float32)
    scattered = np.array([[20, 20], [500, 40], [60, 330], [450, 300], [30, 200]], np.float32)
    xy = np.vstack([patch, scattered])
    levels = np.concatenate([np.arange(len(patch)) % 4, np.zeros(len(scattered), int)]).astype(np.int8)
    boxes = landmark_boxes(xy, levels, FRAME, DetectorOptions())
    assert len(boxes) == 1
    x0, y0, x1, y1 = boxes[0]
    assert 200 < x0 < 260 < x1 < 320 and 100 < y0 < 150 < y1 < 200  # inside the patch, around its centre
    assert landmark_boxes(np.empty((0, 2), np.float32), np.empty(0, np.int8), FRAME, DetectorOptions()) == []
