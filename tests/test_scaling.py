"""Issue 13, deliverable 5: the bounded / linear versions of what was quadratic give the results the plain
algorithms give (track medoids, patch combination, landmark edges, cluster and surrounding-point lists), the
medoid's memory stays bounded on a 2,000-long track, and the report of a 10,000-frame build is written.
Timings are measured by benchmarks/bench_scaling.py, not asserted here."""

from __future__ import annotations

import json
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from export.report import REPORT_FILE, write_report
from landmarks.describe import covisibility_edges, route_edges, sightings
from landmarks.grouping import Group, points_by_cluster, surrounding_points
from landmarks.patches import PatchGroups, combine_patches
from landmarks.types import HSV_HISTOGRAM_BINS, KIND_COMPACT, Landmark
from mapper.sfm.model import MEDOID_EXACT_LIMIT, track_medoid, track_medoids


# ----------------------------------------------------------------------------------------- plain references

def brute_medoid(stack: np.ndarray) -> int:
    """The medoid as the point map computed it before: one (L, L, 128) float32 array."""
    stack = np.asarray(stack, dtype=np.float32)
    if len(stack) <= 2:
        return 0
    return int(np.argmin(np.linalg.norm(stack[:, None, :] - stack[None, :, :], axis=2).sum(1)))


def brute_combine(histograms, vectors, histogram_min=0.3, ncc_min=0.4, linkage="complete") -> PatchGroups:
    """Paper 3.2 read plainly: every round scans all pairs for the closest allowed one."""
    histograms, vectors = np.asarray(histograms, np.float64), np.asarray(vectors, np.float64)
    n = len(histograms)
    patch_ncc = np.clip(vectors @ vectors.T, -1.0, 1.0)
    groups = [[i] for i in range(n)]
    group_hist, group_ncc, alive = histograms.copy(), patch_ncc.copy(), np.ones(n, bool)
    overlap = np.array([np.minimum(h[None, :], group_hist).sum(1) for h in group_hist])
    merges = 0
    while True:
        finite = (overlap >= histogram_min) & (group_ncc >= ncc_min) & alive[:, None] & alive[None, :]
        np.fill_diagonal(finite, False)
        if not finite.any():
            break
        a, b = np.unravel_index(int(np.argmax(np.where(finite, group_ncc, -np.inf))), finite.shape)
        a, b = min(a, b), max(a, b)
        size_a, size_b = len(groups[a]), len(groups[b])
        if linkage == "complete":
            merged = np.minimum(group_ncc[a], group_ncc[b])
        elif linkage == "single":
            merged = np.maximum(group_ncc[a], group_ncc[b])
        else:
            merged = (size_a * group_ncc[a] + size_b * group_ncc[b]) / (size_a + size_b)
        group_ncc[a, :] = merged
        group_ncc[:, a] = merged
        groups[a], groups[b], alive[b] = sorted(groups[a] + groups[b]), [], False
        group_hist[a] = histograms[groups[a]].mean(0)
        row = np.minimum(group_hist[a][None, :], group_hist).sum(1)
        overlap[a, :] = row
        overlap[:, a] = row
        merges += 1
    kept = sorted((g for g in groups if g), key=lambda g: g[0])
    labels = np.empty(n, int)
    for label, members in enumerate(kept):
        labels[members] = label
    return PatchGroups(labels=labels, members=[np.array(g) for g in kept],
                       histograms=[histograms[g].mean(0).astype(np.float32) for g in kept],
                       representatives=[int(m[int(np.argmax(patch_ncc[np.ix_(m, m)].sum(1)))]) for m in kept],
                       merges=merges)


# ----------------------------------------------------------------------------------------- medoids

@pytest.mark.parametrize("length", [1, 2, 3, 7, 40, 129, MEDOID_EXACT_LIMIT])
def test_chunked_medoid_is_the_brute_force_medoid(length):
    rng = np.random.default_rng(length)
    for trial in range(3):
        stack = rng.integers(0, 256, (length, 128)).astype(np.uint8)
        if trial == 2 and length > 3:  # ties: repeated rows
            stack[length // 2:] = stack[: length - length // 2]
        assert track_medoid(stack) == brute_medoid(stack)


def test_track_medoids_of_a_walk_equal_each_tracks_medoid():
    rng = np.random.default_rng(1)
    lengths = np.concatenate([rng.integers(1, 70, 300), [MEDOID_EXACT_LIMIT + 40, 2]])
    obs_point = np.repeat(np.arange(len(lengths) + 1), np.append(lengths, 0))  # the last point is never observed
    order = rng.permutation(len(obs_point))  # observations arrive by frame, not by point
    obs_point = obs_point[order]
    descriptors = rng.integers(0, 256, (len(obs_point), 128)).astype(np.uint8)
    descriptors[rng.random(len(obs_point)) < 0.1] = 7  # some identical rows across and within tracks
    rows = track_medoids(descriptors, obs_point, len(lengths) + 1)
    assert rows[-1] == -1
    for p in range(len(lengths)):
        track = np.flatnonzero(obs_point == p)  # in array order, as the point map's tracks are
        assert obs_point[rows[p]] == p
        expected = brute_medoid(descriptors[track]) if len(track) <= MEDOID_EXACT_LIMIT else track_medoid(
            descriptors[track])
        assert rows[p] == track[expected], p


def test_medoid_of_a_2000_long_track_is_bounded_in_memory_and_right():
    rng = np.random.default_rng(2)
    # 1,500 observations of one appearance (small noise) and 500 of others: the medoid is one of the 1,500.
    centre = rng.integers(60, 200, 128)
    stack = np.concatenate([centre + rng.integers(-8, 9, (1500, 128)), rng.integers(0, 256, (500, 128))])
    stack = stack.clip(0, 255).astype(np.uint8)[rng.permutation(2000)]
    tracemalloc.start()
    medoid = track_medoid(stack)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert peak < 200e6, f"{peak / 1e6:.0f} MB: the medoid must not build the (L, L, 128) array (4 GB here)"
    assert np.abs(stack[medoid].astype(int) - centre).max() <= 8  # one of the common appearance
    assert track_medoid(stack) == medoid  # the sample is seeded: the same map twice
    values = stack.astype(np.float64)
    squared = (values ** 2).sum(1)
    sums = np.sqrt(np.maximum(squared[:, None] + squared[None, :] - 2 * values @ values.T, 0)).sum(1)  # all rows
    assert sums[medoid] <= sums.min() * 1.01 and sums[medoid] < np.median(sums)


# ----------------------------------------------------------------------------------------- patches

def patch_inputs(n: int, seed: int, appearances: int = 5) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    bins = int(np.prod(HSV_HISTOGRAM_BINS))
    which = rng.integers(0, appearances, n)
    histograms = (rng.random((appearances, bins)) ** 4)[which] * (1 + 0.5 * rng.random((n, bins)))
    histograms /= histograms.sum(1, keepdims=True)
    vectors = rng.normal(size=(appearances, 64))[which] + 0.9 * rng.normal(size=(n, 64))
    vectors[n // 3: n // 3 + 4] = vectors[:4]  # exact ties between pairs
    vectors -= vectors.mean(1, keepdims=True)
    vectors /= np.linalg.norm(vectors, axis=1, keepdims=True)
    return histograms.astype(np.float32), vectors.astype(np.float32)


@pytest.mark.parametrize("linkage", ["complete", "average", "single"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_patch_combination_equals_the_all_pairs_rounds(linkage, seed):
    histograms, vectors = patch_inputs(60 + 30 * seed, seed)
    fast = combine_patches(histograms, vectors, linkage=linkage)
    plain = brute_combine(histograms, vectors, linkage=linkage)
    assert fast.merges == plain.merges > 0
    assert np.array_equal(fast.labels, plain.labels)
    assert [m.tolist() for m in fast.members] == [m.tolist() for m in plain.members]
    assert fast.representatives == plain.representatives
    assert all(np.array_equal(a, b) for a, b in zip(fast.histograms, plain.histograms))


# ----------------------------------------------------------------------------------------- edges, clusters

def random_landmarks(n: int, frames: int, seed: int) -> tuple[list[Landmark], dict[int, list[int]]]:
    rng = np.random.default_rng(seed)
    landmarks, frames_seen = [], {}
    for k in range(n):
        start = int(rng.integers(0, frames - 20))
        seen = sorted(set((start + rng.integers(0, 20 + 40 * (k % 3 == 0), 12)).tolist()))
        landmarks.append(Landmark(landmark_id=100 + 3 * k, kind=KIND_COMPACT, center=rng.normal(size=3),
                                  axes=np.eye(3), extent=np.ones(3), normal=None, colour_name="grey",
                                  hsv_histogram=np.zeros(256, np.float32), size=1.0, num_views=len(seen),
                                  keyframe_ids=[f + 1 for f in seen] + [seen[0] + 1], point_ids=[]))
        frames_seen[landmarks[-1].landmark_id] = seen
    return landmarks, frames_seen


def test_edges_equal_the_all_pairs_edges():
    landmarks, frames_seen = random_landmarks(120, 600, 3)
    for minimum in (1, 2, 4):
        expected = []
        for i, a in enumerate(landmarks):
            for b in landmarks[i + 1:]:
                shared = len(set(a.keyframe_ids) & set(b.keyframe_ids))
                if shared >= minimum:
                    expected.append((a.landmark_id, b.landmark_id, float(shared)))
        got = [(e.landmark_a, e.landmark_b, e.weight) for e in covisibility_edges(landmarks, minimum)]
        assert got == expected and expected
    runs = sorted((first, last, lid) for lid, frames in frames_seen.items() for first, last in sightings(frames, 15))
    expected_route: dict[tuple[int, int], float] = {}
    for i, (first, _, lid) in enumerate(runs):
        later = [(f, other) for f, _, other in runs[i + 1:] if f - first <= 15 and other != lid][:1]
        for f, other in later:
            key = (min(lid, other), max(lid, other))
            expected_route[key] = max(expected_route.get(key, 0.0), 1.0 / max(1, f - first))
    assert [((e.landmark_a, e.landmark_b), e.weight) for e in route_edges(landmarks, frames_seen, 15)] == \
        sorted(expected_route.items())


def test_cluster_lists_and_surrounding_points_equal_the_scans():
    rng = np.random.default_rng(4)
    point_cluster = rng.integers(-1, 40, 2000)
    point_cluster[point_cluster == 17] = -1  # a cluster id that no point has
    lists = points_by_cluster(point_cluster)
    assert sorted(lists) == sorted(set(point_cluster[point_cluster >= 0].tolist()))
    for c, points in lists.items():
        assert np.array_equal(points, np.flatnonzero(point_cluster == c))
    xyz = rng.random((2000, 3)) * 5
    groups = [Group(clusters=[c], points=lists[c], views=[]) for c in sorted(lists)[:25]]
    keep = rng.random(2000) < 0.8
    got = surrounding_points(xyz, keep, groups, 0.2)
    members = np.concatenate([g.points for g in groups])
    owner = np.concatenate([np.full(len(g.points), k) for k, g in enumerate(groups)])
    candidates = np.flatnonzero(keep & ~np.isin(np.arange(2000), members))
    distance = np.linalg.norm(xyz[candidates][:, None] - xyz[members][None], axis=2)
    nearest, near = distance.argmin(1), distance.min(1) <= 0.2
    for k in range(len(groups)):
        assert np.array_equal(got[k], np.sort(candidates[near & (owner[nearest] == k)]))
    assert sum(len(g) for g in got) > 100


# ----------------------------------------------------------------------------------------- the report

def long_build(folder: Path, frames: int) -> None:
    """A finished build's manifest and keyframes.txt for ``frames`` frames: every 7th unregistered (from frame 3),
    with the reason; a straight walk."""
    names = [f"{i:06d}.jpg" for i in range(frames)]
    unregistered = [{"name": n, "reason": "too few matches" if i % 2 else "no verified pair", "features": 100 + i % 50,
                     "verified_pairs": i % 3, "best_inliers": i % 30} for i, n in enumerate(names) if i % 7 == 3]
    skipped = {u["name"] for u in unregistered}
    rows = [f"{n} 1 0 0 {0.1 * i:.3f} 0 1 0 0 0 0 1 {0.002 * i:.4f} 0 0 0 1" for i, n in enumerate(names)
            if n not in skipped]
    folder.mkdir()
    (folder / "keyframes.txt").write_text("\n".join(rows) + "\n", encoding="utf-8")
    manifest = {"tool": "landmark-mapper", "version": "test", "units": "metres",
                "input": {"source": "/walks/long/images", "frame_names": names},
                "sfm": {"unregistered": unregistered, "num_points": 0},
                "seconds": {"features": 1.0, "total": 2.0}, "counts": {"longest_unregistered_run": 1}}
    (folder / "manifest.json").write_text(json.dumps(manifest), encoding="utf-8")


def test_report_of_a_10000_frame_build(tmp_path):
    folder = tmp_path / "out"
    long_build(folder, 10_000)
    page = (write_report(folder)).read_text(encoding="utf-8")
    assert (folder / REPORT_FILE).is_file()
    unregistered = len(range(3, 10_000, 7))
    assert f"{10_000 - unregistered}/10000</b>registered frames" in page
    # Gaps between registered runs: the last frame (9999) is unregistered, so one fewer than unregistered frames.
    assert f"{10_000 - unregistered} registered frames, {unregistered - 1} unregistered gap(s) dashed" in page
    # One row per unregistered frame (runs of one frame each), with its reason and its own figures.
    assert page.count("<td>too few matches</td>") + page.count("<td>no verified pair</td>") == unregistered
    assert "<td>000003.jpg</td><td class=num>1</td><td>too few matches</td>" in page
    assert "<td>000010.jpg</td><td class=num>1</td><td>no verified pair</td>" in page
    assert "<td>009999.jpg</td><td class=num>1</td><td>too few matches</td>" in page
