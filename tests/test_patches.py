"""landmarks.patches: the paper's patch combination rules (3.2), pinned."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from landmarks.patches import (combine_patches, crop, histogram_intersection, hsv_histogram, ncc, ncc_vector,
                               patch_distance, png_bytes, select_representatives)
from landmarks.types import HSV_HISTOGRAM_BINS


def solid(bgr: tuple[int, int, int], size: int = 16) -> np.ndarray:
    return np.full((size, size, 3), bgr, np.uint8)


def textured(seed: int, colour: tuple[int, int, int] = (200, 200, 200), size: int = 48) -> np.ndarray:
    pattern = cv2.resize(np.random.default_rng(seed).uniform(0.3, 1.0, (6, 6)), (size, size),
                         interpolation=cv2.INTER_NEAREST)
    return (pattern[..., None] * np.array(colour)[None, None, :]).astype(np.uint8)


def one_hot(index: int) -> np.ndarray:
    h = np.zeros(int(np.prod(HSV_HISTOGRAM_BINS)), np.float32)
    h[index] = 1
    return h


def test_hsv_histogram_layout():
    bins = int(np.prod(HSV_HISTOGRAM_BINS))
    hue_stride = HSV_HISTOGRAM_BINS[1] * HSV_HISTOGRAM_BINS[2]
    red = hsv_histogram(solid((0, 0, 255)))  # hue 0, saturation 255, value 255
    assert red.shape == (bins,) and red.dtype == np.float32 and red.sum() == pytest.approx(1)
    assert red.argmax() == 0 * hue_stride + 3 * HSV_HISTOGRAM_BINS[2] + 3
    blue = hsv_histogram(solid((255, 0, 0)))  # OpenCV hue 120 of 180 = 240 degrees -> hue bin 10 of 16
    assert blue.argmax() // hue_stride == 10
    grey = hsv_histogram(solid((128, 128, 128)))  # saturation 0, value 128 -> value bin 2
    assert grey.argmax() == 0 * hue_stride + 0 + 2


def test_histogram_intersection():
    a, b = hsv_histogram(solid((0, 0, 255))), hsv_histogram(solid((255, 0, 0)))
    assert histogram_intersection(a, a) == pytest.approx(1)
    assert histogram_intersection(a, b) == pytest.approx(0)
    half = np.vstack([solid((0, 0, 255)), solid((255, 0, 0))])
    assert histogram_intersection(hsv_histogram(half), a) == pytest.approx(0.5)


def test_patch_distance_rules_are_the_papers():
    # 2.1: histogram intersection < 0.3 -> infinite, whatever the NCC.
    assert patch_distance(0.29, 1.0) == math.inf
    assert patch_distance(0.0, 0.99) == math.inf
    # 2.3: NCC < 0.4 -> infinite; else 1 / NCC.
    assert patch_distance(0.3, 0.39) == math.inf
    assert patch_distance(0.9, -0.5) == math.inf
    assert patch_distance(0.3, 0.4) == pytest.approx(2.5)
    assert patch_distance(1.0, 0.8) == pytest.approx(1.25)
    assert patch_distance(1.0, 1.0) == pytest.approx(1.0)
    # the thresholds are parameters
    assert patch_distance(0.29, 1.0, histogram_min=0.2) == pytest.approx(1.0)
    assert patch_distance(0.5, 0.39, ncc_min=0.3) == pytest.approx(1 / 0.39)


def test_ncc():
    a = textured(1)
    assert ncc(a, a) == pytest.approx(1, abs=1e-5)
    assert ncc(a, 255 - a) == pytest.approx(-1, abs=1e-5)
    assert ncc(a, solid((90, 90, 90), 48)) == 0.0  # a flat patch correlates with nothing
    assert abs(ncc(textured(1), textured(2))) < 0.4
    # resizing: the same patch at another size still correlates
    assert ncc(a, cv2.resize(a, (80, 60))) > 0.9
    vector = ncc_vector(a, 32)
    assert vector.shape == (32 * 32,) and np.linalg.norm(vector) == pytest.approx(1, abs=1e-5)


def vectors_of(images: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    return np.array([hsv_histogram(i) for i in images]), np.array([ncc_vector(i, 32) for i in images])


def test_similar_patches_merge_and_dissimilar_ones_stay_apart():
    red, blue = (40, 40, 220), (220, 40, 40)
    images = [textured(1, red), textured(1, red), textured(1, blue), textured(7, red)]
    images[1] = np.clip(images[1].astype(int) + 8, 0, 255).astype(np.uint8)  # a brighter copy: same patch
    groups = combine_patches(*vectors_of(images))
    # 0 and 1 merge; 2 has the same texture but no colour in common (histogram gate); 3 has the colour but
    # another texture (NCC gate).
    assert groups.labels.tolist() == [0, 0, 1, 2]
    assert groups.merges == 1
    assert [m.tolist() for m in groups.members] == [[0, 1], [2], [3]]


def test_mean_histograms_are_recomputed_after_each_merge():
    # Same texture everywhere (NCC 1), histograms A = bin 0, B = half bin 0 / half bin 1, C = bin 1.
    # Pairwise, B-C intersect by 0.5 (>= 0.3) and would merge; once A and B are one group, its mean histogram
    # (0.75 / 0.25) meets C by only 0.25 < 0.3, so C stays alone.
    histograms = np.array([one_hot(0), 0.5 * one_hot(0) + 0.5 * one_hot(1), one_hot(1)])
    vectors = np.repeat(ncc_vector(textured(3), 32)[None], 3, axis=0)
    groups = combine_patches(histograms, vectors)
    assert groups.labels.tolist() == [0, 0, 1]
    np.testing.assert_allclose(groups.histograms[0], 0.75 * one_hot(0) + 0.25 * one_hot(1))
    # With a lower histogram threshold the three merge.
    assert combine_patches(histograms, vectors, histogram_min=0.2).labels.tolist() == [0, 0, 0]


def test_linkage_decides_whether_a_chain_of_views_stays_one_group():
    # A chain: each patch correlates 0.8 with its neighbours, 0.28 with the ones two steps away (and less
    # further): single linkage chains them all, complete linkage keeps groups of mutually similar patches.
    n = 6
    rng = np.random.default_rng(0)
    base = rng.normal(size=(n + 2, 1024))
    vectors = np.array([base[i] + base[i + 1] + base[i + 2] for i in range(n)])
    vectors -= vectors.mean(1, keepdims=True)
    vectors /= np.linalg.norm(vectors, axis=1, keepdims=True)
    similarity = vectors @ vectors.T
    assert similarity[0, 1] > 0.6 and similarity[0, 2] < 0.4 and similarity[0, 3] < 0.1
    histograms = np.repeat(one_hot(5)[None], n, axis=0)
    assert len(combine_patches(histograms, vectors, linkage="single").members) == 1
    complete = combine_patches(histograms, vectors, linkage="complete")
    assert len(complete.members) >= 2
    for members in complete.members:  # every pair inside a group passes the NCC gate
        sub = similarity[np.ix_(members, members)]
        assert sub.min() >= 0.4
    with pytest.raises(ValueError):
        combine_patches(histograms, vectors, linkage="ward")


def test_representatives_are_medoids_largest_groups_first_one_per_keyframe():
    images = [textured(1), textured(1), textured(1), textured(5), textured(9)]
    images[1] = cv2.GaussianBlur(images[1], (3, 3), 0)
    groups = combine_patches(*vectors_of(images))
    assert [m.tolist() for m in groups.members] == [[0, 1, 2], [3], [4]]
    assert groups.representatives[0] in (0, 2)  # an unblurred copy is closer to the others than the blurred one
    keyframes = np.array([10, 11, 12, 20, 20])  # patches 3 and 4 come from the same frame
    assert select_representatives(groups, keyframes, max_patches=0) == [0, 1]
    assert select_representatives(groups, np.array([10, 11, 12, 20, 21]), max_patches=2) == [0, 1]
    assert select_representatives(groups, np.array([10, 11, 12, 20, 21]), max_patches=0) == [0, 1, 2]


def test_combine_nothing():
    groups = combine_patches(np.zeros((0, 256)), np.zeros((0, 1024)))
    assert groups.members == [] and groups.labels.shape == (0,)


def test_crop_and_png():
    image = np.arange(20 * 30 * 3, dtype=np.uint8).reshape(20, 30, 3)
    # pixel centres x in [x0, x1): box (2.0, 3.0, 5.0, 7.5) -> columns 2..4, rows 3..7
    patch = crop(image, (2.0, 3.0, 5.0, 7.5))
    assert patch.shape == (5, 3, 3) and (patch == image[3:8, 2:5]).all()
    assert crop(image, (-0.5, -0.5, 29.5, 19.5)).shape == (20, 30, 3)
    assert crop(image, (10.2, 10.2, 10.4, 10.4)).shape[:2] == (1, 1)
    big = textured(2, size=300)
    decoded = cv2.imdecode(np.frombuffer(png_bytes(big, max_side=128), np.uint8), cv2.IMREAD_COLOR)
    assert decoded.shape == (128, 128, 3)
    same = cv2.imdecode(np.frombuffer(png_bytes(big), np.uint8), cv2.IMREAD_COLOR)
    assert (same == big).all()
