"""Benchmark: cost growth of the landmark step, the report, track medoids and the map reader with walk length
(issue 13, deliverable 5: no quadratic leftovers).

    .venv/bin/python benchmarks/bench_scaling.py [--sizes 1000,3000,10000,30000] [--only NAME,...] [--no-old]

Every case builds a synthetic input of growing size (seeded, no files outside a temporary folder) and runs the
project's function on it, printing per size the seconds, the peak memory Python allocated (tracemalloc: numpy
arrays included) and the growth ratio of the seconds against the previous size (size x3.3 ~ x3.3 when linear,
x11 when quadratic). Where the previous algorithm was quadratic it is kept here, as the plain alternative, and
measured in the same run ("old"); it is skipped at the sizes where its previous figures project more than
``--old-budget`` seconds (the line then says so). Cases:

* ``medoid``: the medoid of one track's SIFT descriptors, track lengths 100 .. 2,000 (old: the (L, L, 128)
  difference array);
* ``medoids``: the medoids of every track of a walk of F frames (200 observed points a frame, tracks of 2 .. 60
  frames, a few of 2,000);
* ``report``: ``export.report.render_report`` on a synthetic build of F frames (manifest, keyframes.txt,
  detections.jsonl, points.ply; every 7th frame unregistered) (old: the registered set rebuilt per frame);
* ``grouping``: ``landmarks.grouping.group_views`` + ``surrounding_points`` on F frames' views (a landmark every
  10 frames, 3 views a frame) (old: one full scan of the cluster array per cluster, per root and per group);
* ``edges``: covisibility and route edges of F / 10 landmarks (old: every pair of landmarks; the tail of the run
  list copied per run);
* ``patches``: ``landmarks.patches.combine_patches`` on one landmark with F / 10 views (old: the whole pair
  matrix scanned once per merge);
* ``labeling``: ``landmarks.labeling.label_views`` on F frames;
* ``mapfile``: ``export.topomap.write_map`` then ``open_map(...).read()`` of a map of F keyframes and F / 10
  landmarks (the reader checks every rule on opening);
* ``gallery``: ``mapper.landmark_step.gallery_png`` of that map (at most ``GALLERY_MAX_ROWS`` rows drawn).

Asserts nothing beyond old and new giving the same result; deterministic (seed 0).
"""

from __future__ import annotations

import argparse
import gc
import json
import re
import sys
import tempfile
import time
import tracemalloc
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from export import report as report_module  # noqa: E402
from export.topomap import open_map, write_map  # noqa: E402
from landmarks import describe, grouping, labeling, patches  # noqa: E402
from landmarks.landmark_options import LandmarkOptions  # noqa: E402
from landmarks.types import (EDGE_COVISIBILITY, EDGE_ROUTE, HSV_HISTOGRAM_BINS, KIND_COMPACT, KIND_PLANAR,  # noqa: E402
                             Edge, Keyframe, Landmark, LandmarkMap, LandmarkPoint, LandmarkView, MapCamera, Patch,
                             PointMap)
from mapper.landmark_step import gallery_png  # noqa: E402
from mapper.sfm.model import track_medoid, track_medoids  # noqa: E402

DEFAULT_SIZES = (1000, 3000, 10000, 30000)
OLD_MEMORY_BUDGET = 1.5e9  # bytes: an old algorithm projected to need more is not run (a shared machine)
CAMERA = MapCamera(camera_id=1, model="PINHOLE", width=540, height=360,
                   params=np.array([495.57, 495.48, 270.5, 170.19]))


# ----------------------------------------------------------------------------------------- measuring

TRACE_MEMORY = True  # --no-memory: one untraced run per line, no peak


def measure(function: Callable[..., object], *args) -> tuple[float, int, object]:
    """(seconds, peak bytes allocated while it ran, its result): timed untraced (tracemalloc slows Python code
    several times), then run again under tracemalloc for the peak."""
    gc.collect()
    started = time.perf_counter()
    result = function(*args)
    seconds = time.perf_counter() - started
    peak = 0
    if TRACE_MEMORY:
        del result
        gc.collect()
        tracemalloc.start()
        result = function(*args)
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
    return seconds, peak, result


def megabytes(n: int) -> str:
    return f"{n / 1e6:8.1f} MB"


class Case:
    """One function at growing sizes: prints a line per size and method."""

    def __init__(self, name: str, unit: str, old_budget: float):
        self.name, self.unit, self.old_budget = name, unit, old_budget
        self.previous: dict[str, tuple[int, float, int]] = {}

    def run(self, size: int, method: str, function: Callable[..., object], *args) -> object:
        """``function(*args)`` timed and traced, or None when an old algorithm is skipped at this size."""
        last = self.previous.get(method)
        if method == "old" and last is not None:
            projected = last[1] * (size / last[0]) ** 2  # the old algorithms are quadratic, in time ...
            projected_bytes = last[2] * (size / last[0]) ** 2  # ... and, for some, in memory
            if projected > self.old_budget or projected_bytes > OLD_MEMORY_BUDGET:
                print(f"  {self.name:9s} {size:>7d} {self.unit:9s} {method:3s}  skipped (projected {projected:.0f} s, "
                      f"{projected_bytes / 1e9:.1f} GB from {last[1]:.2f} s at {last[0]})", flush=True)
                return None
        seconds, peak, result = measure(function, *args)
        growth = f"x{seconds / last[1]:6.2f} for size x{size / last[0]:.1f}" if last and last[1] > 0 else ""
        print(f"  {self.name:9s} {size:>7d} {self.unit:9s} {method:3s} {seconds:9.3f} s {megabytes(peak)}  {growth}",
              flush=True)
        self.previous[method] = (size, seconds, peak)
        return result


# ----------------------------------------------------------------------------------------- the old algorithms

def old_track_medoid(stack: np.ndarray) -> int:
    """The medoid as mapper.sfm.model computed it before issue 13: one (L, L, 128) float32 array."""
    stack = np.asarray(stack, dtype=np.float32)
    if len(stack) <= 2:
        return 0
    return int(np.argmin(np.linalg.norm(stack[:, None, :] - stack[None, :, :], axis=2).sum(1)))


class OldBuildFolder(report_module.BuildFolder):
    """The report's build folder before issue 13: the registered set rebuilt at every use (once per frame in the
    unregistered-runs table)."""

    @property
    def registered(self) -> set[str]:
        if self.has_keyframes:
            return set(self.world_from_cam)
        unregistered = {u.get("name") for u in (self.manifest.get("sfm") or {}).get("unregistered", [])}
        return set(self.frame_names) - unregistered


def old_draw_trajectory(axis, positions: list[int], path: np.ndarray) -> None:
    """export.report.draw_trajectory before issue 13: two artists per registered run."""
    index_of = {position: i for i, position in enumerate(positions)}
    runs = report_module.recording_runs(positions)
    for k, run in enumerate(runs):
        xy = path[[index_of[p] for p in run]]
        axis.plot(xy[:, 0], xy[:, 1], "-", color="black", lw=1.2, label="trajectory" if k == 0 else None)
        if k + 1 < len(runs):
            jump = path[[index_of[run[-1]], index_of[runs[k + 1][0]]]]
            axis.plot(jump[:, 0], jump[:, 1], "--", color=report_module.UNREGISTERED_COLOUR, lw=1.2,
                      label="unregistered gap" if k == 0 else None)
    axis.plot(*path[0], "o", color=report_module.REGISTERED_COLOUR, ms=7, label="start")
    axis.plot(*path[-1], "s", color="black", ms=6, label="end")


def old_registration_png(build: report_module.BuildFolder) -> bytes:
    """export.report.registration_png before issue 13: one artist per run."""
    names = build.frame_names
    position_of = {name: i for i, name in enumerate(names)}
    registered = build.registered
    fragments = [f for f in (build.manifest.get("sfm") or {}).get("fragments", [])
                 if f.get("first") in position_of and f.get("last") in position_of]
    figure = report_module.new_figure(10, 1.9 if fragments else 1.3)
    axis = figure.add_subplot(1, 1, 1)
    for run in report_module.recording_runs([position_of[n] for n in names if n in registered]):
        axis.broken_barh([(run[0] - 0.5, len(run))], (1.1, 0.8), color=report_module.REGISTERED_COLOUR)
    for run in report_module.recording_runs([position_of[n] for n in names if n not in registered]):
        axis.broken_barh([(run[0] - 0.5, len(run))], (1.1, 0.8), color=report_module.UNREGISTERED_COLOUR)
    ticks, labels = [1.5], ["registered"]
    for k, fragment in enumerate(fragments):
        start, stop = position_of[fragment["first"]], position_of[fragment["last"]]
        axis.broken_barh([(start - 0.5, stop - start + 1)], (0.1 + 0.8 * k / len(fragments), 0.8 / len(fragments)),
                         color=f"C{k % 10}", alpha=0.7)
    if fragments:
        ticks, labels = [0.5, 1.5], [f"{len(fragments)} fragment(s)", "registered"]
    axis.set_yticks(ticks, labels)
    axis.set_ylim(0 if fragments else 1.0, 2.0)
    axis.set_xlim(-0.5, max(len(names), 1) - 0.5)
    axis.set_xlabel("frame (recording order); green registered, red unregistered")
    figure.tight_layout()
    return report_module.figure_png(figure)


def old_cluster_points(point_cluster: np.ndarray) -> dict[int, np.ndarray]:
    """group_views' cluster -> points before issue 13: one scan of the whole array per cluster."""
    return {int(c): np.flatnonzero(point_cluster == c) for c in np.unique(point_cluster[point_cluster >= 0])}


def old_surrounding_split(candidates: np.ndarray, owner: np.ndarray, groups: int) -> list[np.ndarray]:
    """surrounding_points' last loop before issue 13: one scan of every near candidate per group."""
    return [np.sort(candidates[owner == k]) for k in range(groups)]


def old_covisibility_edges(landmarks: list[Landmark], min_keyframes: int = 1) -> list[Edge]:
    edges = []
    keyframe_sets = [set(lm.keyframe_ids) for lm in landmarks]
    for i, a in enumerate(landmarks):
        for j in range(i + 1, len(landmarks)):
            shared = len(keyframe_sets[i] & keyframe_sets[j])
            if shared >= max(1, min_keyframes):
                edges.append(describe._edge(EDGE_COVISIBILITY, a, landmarks[j], shared))
    return edges


def old_route_edges(landmarks: list[Landmark], frames_seen: dict[int, list[int]], max_gap: int) -> list[Edge]:
    by_id = {lm.landmark_id: lm for lm in landmarks}
    runs = sorted((first, last, lid) for lid, frames in frames_seen.items() if lid in by_id
                  for first, last in describe.sightings(frames, max_gap))
    best: dict[tuple[int, int], float] = {}
    for i, (first, _, lid) in enumerate(runs):
        for next_first, _, next_lid in runs[i + 1:]:
            if next_first - first > max_gap:
                break
            if next_lid == lid:
                continue
            key = (min(lid, next_lid), max(lid, next_lid))
            best[key] = max(best.get(key, 0.0), 1.0 / max(1, next_first - first))
            break
    return [describe._edge(EDGE_ROUTE, by_id[a], by_id[b], w) for (a, b), w in sorted(best.items())]


def old_combine_patches(histograms: np.ndarray, ncc_vectors: np.ndarray, histogram_min: float = 0.3,
                        ncc_min: float = 0.4, linkage: str = "complete") -> patches.PatchGroups:
    """landmarks.patches.combine_patches before issue 13: every merge scans the whole (n, n) pair matrix."""
    histograms = np.asarray(histograms, np.float64)
    vectors = np.asarray(ncc_vectors, np.float64)
    n = len(histograms)
    patch_ncc = np.clip(vectors @ vectors.T, -1.0, 1.0)
    groups: list[list[int]] = [[i] for i in range(n)]
    group_hist = histograms.copy()
    group_ncc = patch_ncc.copy()
    alive = np.ones(n, bool)
    overlap = np.array([np.minimum(h[None, :], group_hist).sum(1) for h in group_hist])
    merges = 0
    while True:
        finite = (overlap >= histogram_min) & (group_ncc >= ncc_min) & alive[:, None] & alive[None, :]
        np.fill_diagonal(finite, False)
        if not finite.any():
            break
        scores = np.where(finite, group_ncc, -np.inf)
        a, b = np.unravel_index(int(np.argmax(scores)), scores.shape)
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
        groups[a] = sorted(groups[a] + groups[b])
        groups[b] = []
        alive[b] = False
        group_hist[a] = histograms[groups[a]].mean(0)
        row = np.minimum(group_hist[a][None, :], group_hist).sum(1)
        overlap[a, :] = row
        overlap[:, a] = row
        merges += 1
    kept = sorted((g for g in groups if g), key=lambda g: g[0])
    labels = np.empty(n, int)
    for label, members in enumerate(kept):
        labels[members] = label
    representatives = [int(m[int(np.argmax(patch_ncc[np.ix_(m, m)].sum(1)))]) for m in kept]
    return patches.PatchGroups(labels=labels, members=[np.array(g) for g in kept],
                               histograms=[histograms[g].mean(0).astype(np.float32) for g in kept],
                               representatives=representatives, merges=merges)


# ----------------------------------------------------------------------------------------- synthetic inputs

def walk_poses(frames: int) -> np.ndarray:
    """(F, 4, 4) world_from_cam along a rectangular loop 10 cm a frame, camera looking along the walk."""
    poses = np.tile(np.eye(4), (frames, 1, 1))
    for i in range(frames):
        angle = 2 * np.pi * i / max(frames, 1)
        poses[i, :3, 3] = [8 * np.cos(angle) * frames / 600, 0.0, 8 * np.sin(angle) * frames / 600]
        heading = angle + np.pi / 2
        poses[i, :3, 0] = [np.cos(heading + np.pi / 2), 0, np.sin(heading + np.pi / 2)]
        poses[i, :3, 1] = [0, 1, 0]
        poses[i, :3, 2] = np.cross(poses[i, :3, 0], poses[i, :3, 1])
    return poses


def synthetic_point_map(frames: int, points_per_frame: int = 200, seed: int = 0) -> PointMap:
    """A walk's point map: every frame observes ``points_per_frame`` points, each point seen by 2 .. 60
    consecutive frames (a few by 2,000), pixels spread over the image."""
    rng = np.random.default_rng(seed)
    poses = walk_poses(frames)
    keyframes = [Keyframe(keyframe_id=k + 1, name=f"{k:06d}.jpg", index=k, camera_id=1, world_from_cam=poses[k])
                 for k in range(frames)]
    lengths, starts, total = [], [], 0
    while total < frames * points_per_frame:
        length = 2000 if rng.random() < 1e-4 else int(rng.integers(2, 61))
        length = min(length, frames)
        lengths.append(length)
        starts.append(int(rng.integers(0, frames - length + 1)))
        total += length
    lengths_a, starts_a = np.array(lengths), np.array(starts)
    n = len(lengths)
    obs_point = np.repeat(np.arange(n, dtype=np.int32), lengths_a)
    obs_frame = (np.repeat(starts_a, lengths_a) + (np.arange(total) - np.repeat(np.cumsum(lengths_a) - lengths_a,
                                                                                  lengths_a))).astype(np.int32)
    centre_frame = starts_a + lengths_a // 2
    xyz = poses[centre_frame, :3, 3] + rng.normal(size=(n, 3)) * 1.5
    return PointMap(point_ids=np.arange(n, dtype=np.int64) + 1, xyz=xyz,
                    rgb=rng.integers(0, 256, (n, 3)).astype(np.uint8),
                    reprojection_error=rng.random(n) * 2, descriptors=rng.integers(0, 256, (n, 128)).astype(np.uint8),
                    obs_frame=obs_frame, obs_point=obs_point,
                    obs_xy=(rng.random((total, 2)) * [540, 360]).astype(np.float32), keyframes=keyframes,
                    camera=CAMERA)


def synthetic_build(folder: Path, frames: int, seed: int = 0) -> Path:
    """A finished build's files for the report: manifest, keyframes.txt, detections.jsonl, points.ply."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    names = [f"{i:06d}.jpg" for i in range(frames)]
    unregistered = [{"name": n, "reason": "too few matches", "features": int(rng.integers(50, 500)),
                     "verified_pairs": int(rng.integers(0, 3)), "best_inliers": int(rng.integers(0, 30))}
                    for i, n in enumerate(names) if i % 7 == 3]
    skipped = {u["name"] for u in unregistered}
    poses = walk_poses(frames)
    lines = [n + " " + " ".join(f"{v:.6f}" for v in poses[i].ravel()) for i, n in enumerate(names) if n not in skipped]
    (folder / "keyframes.txt").write_text("\n".join(lines) + "\n", encoding="utf-8")
    records = [{"frame": n, "boxes": [[10.0, 10.0, 90.0, 80.0]] * int(rng.integers(0, 4)),
                "points": int(rng.integers(50, 400)), "detected": i % 5 == 0} for i, n in enumerate(names)]
    (folder / "detections.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records), encoding="utf-8")
    xyz = (poses[rng.integers(0, frames, 20 * frames), :3, 3] + rng.normal(size=(20 * frames, 3))).astype("<f4")
    header = f"ply\nformat binary_little_endian 1.0\nelement vertex {len(xyz)}\nproperty float x\n" \
             "property float y\nproperty float z\nend_header\n"
    (folder / "points.ply").write_bytes(header.encode("ascii") + xyz.tobytes())
    fragments = [{"first": names[a], "last": names[min(a + 499, frames - 1)], "frames": 500, "points": 9000,
                  "initial_pair": [names[a], names[a + 1]]} for a in range(0, frames - 1, 500)]
    manifest = {"tool": "landmark-mapper", "version": "bench", "units": "metres",
                "input": {"source": "/synthetic/walk/images", "frame_names": names},
                "sfm": {"unregistered": unregistered, "fragments": fragments, "num_points": len(xyz),
                        "mean_track_length": 5.0, "mean_reprojection_error_px": 0.8},
                "seconds": {"features": 1.0, "matching": 2.0, "mapping": 3.0, "total": 6.5},
                "counts": {"longest_unregistered_run": 1},
                "detection": {"frames": frames, "boxes": sum(len(r["boxes"]) for r in records)}}
    (folder / "manifest.json").write_text(json.dumps(manifest), encoding="utf-8")
    return folder


def synthetic_views(point_map: PointMap, seed: int = 0) -> tuple[list[labeling.View], np.ndarray]:
    """3 views a frame over landmark clusters of 40 points spaced along the walk (a new landmark every 10
    frames, each seen for 30 frames); (views, (N,) cluster per point, -1 for most points)."""
    rng = np.random.default_rng(seed)
    frames = len(point_map.keyframes)
    n_landmarks = max(1, frames // 10)
    point_cluster = np.full(len(point_map.xyz), -1, np.int64)
    members = rng.permutation(len(point_map.xyz))[:n_landmarks * 40].reshape(n_landmarks, 40)
    centres = walk_poses(frames)[np.arange(n_landmarks) * 10, :3, 3] + [0.0, 0.0, 3.0]
    for k in range(n_landmarks):
        point_cluster[members[k]] = k
        point_map.xyz[members[k]] = centres[k] + rng.normal(size=(40, 3)) * 0.1
    views = []
    for frame in range(frames):
        seen = [k for k in range(max(0, (frame - 30) // 10), min(n_landmarks, frame // 10 + 1))
                if k * 10 <= frame < k * 10 + 30][:3]
        for k in seen:
            points = np.sort(members[k][rng.random(40) < 0.7])
            views.append(labeling.View(view_id=len(views), keyframe=frame, box=(0.0, 0.0, 100.0, 100.0),
                                       detector_box=(0.0, 0.0, 100.0, 100.0), points=points.astype(np.int64),
                                       xy=(rng.random((len(points), 2)) * 100).astype(np.float32)))
    return views, point_cluster


def synthetic_landmarks(frames: int, seed: int = 0) -> tuple[list[Landmark], dict[int, list[int]]]:
    """F / 10 landmarks, each seen by 30 consecutive keyframes; (landmarks, landmark id -> frames seen)."""
    rng = np.random.default_rng(seed)
    landmarks, frames_seen = [], {}
    for k in range(max(1, frames // 10)):
        seen = list(range(k * 10, min(frames, k * 10 + 30)))
        landmarks.append(Landmark(landmark_id=k, kind=KIND_COMPACT, center=rng.normal(size=3), axes=np.eye(3),
                                  extent=np.ones(3), normal=None, colour_name="grey",
                                  hsv_histogram=np.full(256, 1 / 256, np.float32), size=1.0, num_views=len(seen),
                                  keyframe_ids=[f + 1 for f in seen], point_ids=[]))
        frames_seen[k] = seen
    return landmarks, frames_seen


def synthetic_patch_inputs(views: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(histograms, NCC vectors) of one landmark's ``views`` patches: 8 appearances, each seen many times with noise."""
    rng = np.random.default_rng(seed)
    bins = int(np.prod(HSV_HISTOGRAM_BINS))
    base_hist = rng.random((8, bins)) ** 4
    base_vec = rng.normal(size=(8, 32 * 32))
    which = rng.integers(0, 8, views)
    hist = base_hist[which] * (1 + 0.3 * rng.random((views, bins)))
    hist /= hist.sum(1, keepdims=True)
    vectors = base_vec[which] + 0.8 * rng.normal(size=(views, 32 * 32))
    vectors -= vectors.mean(1, keepdims=True)
    vectors /= np.linalg.norm(vectors, axis=1, keepdims=True)
    return hist.astype(np.float32), vectors.astype(np.float32)


def synthetic_map(frames: int, seed: int = 0) -> LandmarkMap:
    """A map of F keyframes and F / 10 landmarks (40 points, 30 views, 3 patches each) with their edges."""
    rng = np.random.default_rng(seed)
    poses = walk_poses(frames)
    keyframes = [Keyframe(keyframe_id=k + 1, name=f"{k:06d}.jpg", index=k, camera_id=1, world_from_cam=poses[k],
                          timestamp=0.1 * k) for k in range(frames)]
    landmarks, frames_seen = synthetic_landmarks(frames, seed)
    points, views, patch_rows = [], [], []
    ok, png = cv2.imencode(".png", rng.integers(0, 256, (24, 32, 3)).astype(np.uint8))
    histogram = np.full(int(np.prod(HSV_HISTOGRAM_BINS)), 1 / 256, np.float32)
    for lm in landmarks:
        lm.kind = KIND_PLANAR if lm.landmark_id % 2 == 0 else KIND_COMPACT
        lm.normal = np.array([0.0, 0.0, 1.0]) if lm.kind == KIND_PLANAR else None
        lm.hsv_histogram = histogram
        lm.point_ids = [lm.landmark_id * 40 + j + 1 for j in range(40)]
        for pid in lm.point_ids:
            points.append(LandmarkPoint(point_id=pid, landmark_id=lm.landmark_id, xyz=lm.center + rng.normal(size=3),
                                        rgb=np.array([1, 2, 3], np.uint8),
                                        descriptor=rng.integers(0, 256, 128).astype(np.uint8), num_observations=5,
                                        extra_descriptors=rng.integers(0, 256, (1, 128)).astype(np.uint8)))
        for kid in lm.keyframe_ids:
            views.append(LandmarkView(landmark_id=lm.landmark_id, keyframe_id=kid, box=(1.0, 2.0, 50.0, 60.0),
                                      num_points=10, bearing_cam=np.array([0.0, 0.0, 1.0]), distance=2.0))
        for p in range(3):
            patch_rows.append(Patch(patch_id=len(patch_rows) + 1, landmark_id=lm.landmark_id,
                                    keyframe_id=lm.keyframe_ids[p], box=(1.0, 2.0, 33.0, 26.0), png=png.tobytes(),
                                    hsv_histogram=histogram, num_merged=3))
    edges = describe.covisibility_edges(landmarks, 1) + describe.route_edges(landmarks, frames_seen, 10)
    return LandmarkMap(units="metres", cameras=[CAMERA], keyframes=keyframes, landmarks=landmarks, points=points,
                       views=views, patches=patch_rows, edges=edges, meta={"source": "bench_scaling"})


# ----------------------------------------------------------------------------------------- the cases

def case_medoid(sizes: list[int], old: bool, budget: float) -> None:
    case = Case("medoid", "track obs", budget)
    rng = np.random.default_rng(0)
    for length in [100, 300, 1000, 2000]:
        stack = rng.integers(0, 256, (length, 128)).astype(np.uint8)
        new = case.run(length, "new", track_medoid, stack)
        if old:
            before = case.run(length, "old", old_track_medoid, stack)
            if before is not None and length <= 256:
                assert before == new, (before, new)


def case_medoids(sizes: list[int], old: bool, budget: float) -> None:
    case = Case("medoids", "frames", budget)
    for frames in sizes:
        point_map = synthetic_point_map(frames, points_per_frame=100)
        rng = np.random.default_rng(1)
        obs_descriptors = rng.integers(0, 256, (len(point_map.obs_point), 128)).astype(np.uint8)
        case.run(frames, "new", track_medoids, obs_descriptors, point_map.obs_point, len(point_map.xyz))
        del obs_descriptors


def render_old_report(fields: dict) -> str:
    """The report as it was drawn before issue 13 (the old registered set, trajectory and registration strip)."""
    new_functions = report_module.draw_trajectory, report_module.registration_png
    report_module.draw_trajectory, report_module.registration_png = old_draw_trajectory, old_registration_png
    try:
        return report_module.render_report(OldBuildFolder(**fields))
    finally:
        report_module.draw_trajectory, report_module.registration_png = new_functions


def report_text(page: str) -> str:
    """A report page without its figures (old and new draw them differently) and its footer (the time)."""
    return re.sub(r'src="data:[^"]*"', "", page.split('<section id="versions">')[0])


def case_report(sizes: list[int], old: bool, budget: float) -> None:
    case = Case("report", "frames", budget)
    with tempfile.TemporaryDirectory(prefix="bench-scaling-") as work:
        for frames in sizes:
            folder = synthetic_build(Path(work) / f"build-{frames}", frames)
            build = report_module.load_build(folder)
            if frames == sizes[0]:
                report_module.render_report(build)  # warm-up: matplotlib's first figure costs a second
            fields = {k: getattr(build, k) for k in build.__dataclass_fields__}
            print(f"  {'':9s} {'':7s} {'':9s} reading the build's files: "
                  f"{measure(report_module.load_build, folder)[0]:.3f} s")
            page = case.run(frames, "new", lambda fields: report_module.render_report(
                report_module.BuildFolder(**fields)), fields)
            if old:
                before = case.run(frames, "old", render_old_report, fields)
                if before is not None:
                    same = report_text(before) == report_text(page)
                    print(f"  {'':9s} {'':7s} {'':9s} old and new pages' text {'identical' if same else 'DIFFER'}")


def new_grouping(views, point_cluster, xyz, keep, options):
    result = grouping.group_views(views, point_cluster, xyz, 0.05, options)
    return result, grouping.surrounding_points(xyz, keep, result.groups, 0.3)


def old_grouping_scans(point_cluster, candidates, owner, groups):
    return old_cluster_points(point_cluster), old_surrounding_split(candidates, owner, groups)


def case_grouping(sizes: list[int], old: bool, budget: float) -> None:
    case = Case("grouping", "frames", budget)
    old_case = Case("clusters", "frames", budget)
    options = LandmarkOptions()
    for frames in sizes:
        point_map = synthetic_point_map(frames, points_per_frame=400)
        views, point_cluster = synthetic_views(point_map)
        keep = np.ones(len(point_map.xyz), bool)
        result, surroundings = case.run(frames, "new", new_grouping, views, point_cluster, point_map.xyz, keep,
                                        options)
        if old:
            # The two scans over all points the old code made: one per cluster (cluster -> points) and one per
            # group (surrounding points); group_views' per-root scan was over the clusters (fewer).
            candidates = np.arange(len(point_map.xyz))
            owner = np.random.default_rng(2).integers(0, len(result.groups), len(candidates))
            old_case.run(frames, "old", old_grouping_scans, point_cluster, candidates, owner, len(result.groups))
        print(f"  {'':9s} {'':7s} {'':9s} {len(views)} views -> {len(result.groups)} landmarks, "
              f"{sum(len(s) for s in surroundings)} surrounding points")


def edge_key(edges: list[Edge]) -> list[tuple]:
    return [(e.kind, e.landmark_a, e.landmark_b, e.weight) for e in edges]


def case_edges(sizes: list[int], old: bool, budget: float) -> None:
    case = Case("edges", "frames", budget)
    for frames in sizes:
        landmarks, frames_seen = synthetic_landmarks(frames)
        new = case.run(frames, "new", lambda lms, seen: (describe.covisibility_edges(lms, 1),
                                                         describe.route_edges(lms, seen, 10)), landmarks, frames_seen)
        if old:
            before = case.run(frames, "old", lambda lms, seen: (old_covisibility_edges(lms, 1),
                                                                old_route_edges(lms, seen, 10)), landmarks, frames_seen)
            if before is not None:
                assert edge_key(before[0]) == edge_key(new[0]) and edge_key(before[1]) == edge_key(new[1])


def case_patches(sizes: list[int], old: bool, budget: float) -> None:
    case = Case("patches", "views", budget)
    for frames in sizes:
        views = max(10, frames // 10)
        histograms, vectors = synthetic_patch_inputs(views)
        new = case.run(views, "new", patches.combine_patches, histograms, vectors)
        if old:
            before = case.run(views, "old", old_combine_patches, histograms, vectors)
            if before is not None:
                assert np.array_equal(before.labels, new.labels) and before.representatives == new.representatives
        print(f"  {'':9s} {'':7s} {'':9s} {views} patches -> {len(new.members)} groups")


def case_labeling(sizes: list[int], old: bool, budget: float) -> None:
    case = Case("labeling", "frames", budget)
    for frames in sizes:
        point_map = synthetic_point_map(frames)
        boxes = {kf.name: [(20.0 + 30 * b, 20.0, 200.0 + 30 * b, 300.0) for b in range(3)]
                 for kf in point_map.keyframes}
        case.run(frames, "new", labeling.label_views, point_map, boxes, 5, 0.05)


def read_whole_map(path: Path) -> LandmarkMap:
    with open_map(path) as reader:
        return reader.read()


def case_mapfile(sizes: list[int], old: bool, budget: float) -> None:
    case_write = Case("map write", "frames", budget)
    case_read = Case("map read", "frames", budget)
    with tempfile.TemporaryDirectory(prefix="bench-scaling-") as work:
        for frames in sizes:
            landmark_map = synthetic_map(frames)
            path = Path(work) / f"map-{frames}.lmap"
            case_write.run(frames, "new", lambda m, p: write_map(m, p, tool_version="bench"), landmark_map, path)
            back = case_read.run(frames, "new", read_whole_map, path)
            print(f"  {'':9s} {'':7s} {'':9s} {len(back.keyframes)} keyframes, {len(back.landmarks)} landmarks, "
                  f"{len(back.points)} points, {len(back.views)} views, {len(back.edges)} edges, "
                  f"{path.stat().st_size / 1e6:.1f} MB")


def case_gallery(sizes: list[int], old: bool, budget: float) -> None:
    case = Case("gallery", "frames", budget)
    for frames in sizes:
        landmark_map = synthetic_map(frames)
        png = case.run(frames, "new", gallery_png, landmark_map)
        print(f"  {'':9s} {'':7s} {'':9s} {len(landmark_map.objects)} landmarks, PNG {len(png) / 1e6:.1f} MB")


CASES = {"medoid": case_medoid, "medoids": case_medoids, "report": case_report, "grouping": case_grouping,
         "edges": case_edges, "patches": case_patches, "labeling": case_labeling, "mapfile": case_mapfile,
         "gallery": case_gallery}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", default=",".join(map(str, DEFAULT_SIZES)), help="walk lengths in frames")
    parser.add_argument("--only", default="", help=f"comma-separated cases of {', '.join(CASES)}")
    parser.add_argument("--no-old", action="store_true", help="skip the old (quadratic) algorithms")
    parser.add_argument("--no-memory", action="store_true", help="time only (no second, traced run per line)")
    parser.add_argument("--old-budget", type=float, default=60.0,
                        help="skip an old algorithm at a size its quadratic projection puts above this (s)")
    args = parser.parse_args()
    sizes = [int(s) for s in args.sizes.split(",") if s]
    global TRACE_MEMORY
    TRACE_MEMORY = not args.no_memory
    chosen = [c for c in args.only.split(",") if c] or list(CASES)
    unknown = [c for c in chosen if c not in CASES]
    if unknown:
        parser.error(f"unknown case(s) {', '.join(unknown)}: choose from {', '.join(CASES)}")
    print(f"bench_scaling: sizes {sizes}; seconds, peak traced memory, growth against the previous size")
    for name in chosen:
        print(f"{name}:", flush=True)
        CASES[name](sizes, not args.no_old, args.old_budget)


if __name__ == "__main__":
    main()
