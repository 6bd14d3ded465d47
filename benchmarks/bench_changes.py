"""Benchmark: what changed between two surveys, on real data (issue 15, "Must show"): hololens-000 as two walks
with no change, then the same two walks with one landmark painted out of the second.

    .venv/bin/python benchmarks/bench_changes.py --data ../shared/data --work /tmp/bench-changes
    .venv/bin/python benchmarks/bench_changes.py --data ../shared/data --work /tmp/bench-changes --runs same --json c.json

Walks (``benchmarks/bench_walks.py``'s ``split_walks``): ``A`` = frames 00003..00150, ``B`` = 00150..00300, symlinks
of the shared files in ``WORK/walks/``. Both builds are aligned to hololens-000's ``poses.txt`` (``--align-to``), so
centres and distances are metres; each is a cold subprocess (``bench_walks.run_one``: empty cache, ``--fresh``).

Runs (``--runs``, in this order):

  same     ``lmap build A B -o WORK/runs/same/out``, then ``lmap changes OUT --json``: every landmark that is not
           ``stable`` is a false alarm (nothing changed between the walks). Each is printed with its id, status,
           centre, size, expected / found per walk, its own views' frames per walk and the frames of the judged walk
           that looked at its place (centre in the frame, distance and angle like its views; the occlusion test is
           not repeated here), so that each can be explained by eye.
  painted  picks a landmark of ``same``'s map that both walks saw from similar distances (``choose_landmark``,
           below; ``--landmark ID`` paints another that passes its tests), and writes ``WORK/painted/B/``: walk B's
           frames, those where the landmark appears covered with a flat colour: the landmark's own 3-D points (the
           map's landmark points, those within 5-95 % of their spread along its axes: no stray match stretches the
           hull) projected with that frame's pose from the map; a frame with at least 3 of them inside the image and
           in front is one where it appears (not only the frames with detector views); the convex hull of those is
           filled, grown by ``--margin`` of its diagonal; the colour is the median of a ring around it; a frame where
           the map's points inside the hull are mostly nearer than the landmark is occluded there and left alone; a
           frame without a pose in the map is left unpainted and listed), every other frame a symlink of the
           original. ``--same-out`` reuses an earlier no-change build (another work folder's). Then
           ``lmap build A WORK/painted/B -o WORK/runs/painted/out`` and ``lmap changes``: the painted landmark (the
           new map's landmark nearest its old centre) must be ``gone``, nothing else flagged. Prints which landmark
           and which frames were painted; ``WORK/painted/side_by_side.png`` shows one painted frame beside its original.

Which landmark (the rule since session 23; before it, the ratio of the two walks' median view distances nearest 1,
within 1.5, picked #17 and #1 of the no-change map, and both broke B's mapping when painted): stable, at least 3
views in each walk, and at least MIN_COMPARABLE frames of B that look at it the way A's views did (the frames the
judgement will ask once B's views of it are painted away: "seen from similar distances" in the judgement's own
terms; B's median distance may differ, as B also walks closer). Those candidates go in order of ``harm``, the share
of the inlier matches of B's own verified pairs touching a painted frame that the cover removes, least first: a
landmark B's frames stand on breaks B's mapping or its join when painted, and the frames to be asked lose their
poses. Each candidate is printed with its harm, the B pairs it drops under 15 inliers and the cross-walk inlier
matches it leaves, so the order can be checked.

``--json FILE`` keeps every figure. Prints; asserts nothing. Never writes outside ``--work``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
for path in (ROOT, ROOT / "benchmarks"):
    if str(path) not in sys.path:
        sys.path.insert(0, str(path))

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from bench_walks import SPLIT, manifest_walks, run_one, split_walks  # noqa: E402
from export.files import write_text_atomic  # noqa: E402

RUNS = ("same", "painted")
MARKER = ".bench-changes"  # marks a work folder as this script's: only then are its old runs replaced
DISTANCE_RATIO = 1.5  # ChangeOptions.distance_ratio: "looked like its views" for the listing of frames
MAX_ANGLE_DEG = 30.0  # ChangeOptions.max_angle_deg
FRAME_MARGIN = 0.05  # ChangeOptions.frame_margin
MIN_COMPARABLE = 5  # frames of B that look at the painted landmark like A's views (ChangeOptions.min_expected 3)
CORE_PERCENTILES = (5.0, 95.0)  # the painted points: within these percentiles along each of the landmark's axes
NEAR = 0.05  # metres: a landmark point nearer the camera than this (or behind it) is not painted from
MIN_PAINT_POINTS = 3  # a frame with fewer of the landmark's points inside and in front has no hull to paint


# ---------------------------------------------------------------- preparation


def prepare(data: Path, work: Path) -> dict:
    work.mkdir(parents=True, exist_ok=True)
    if any(work.iterdir()) and not (work / MARKER).exists():
        raise SystemExit(f"--work {work} holds files this script did not write; give an empty or new folder")
    (work / MARKER).write_text("bench_changes.py work folder: its runs/ and painted/ are replaced by the next run\n")
    hololens = data / "hololens-000"
    return {"walks": split_walks(hololens, work / "walks"), "calibration": hololens / "K.txt",
            "poses": hololens / "poses.txt"}


def build_arguments(walk_a: Path, walk_b: Path, out: Path, prepared: dict, seed: int) -> list:
    return ["build", walk_a, walk_b, "-o", out, "--calibration", prepared["calibration"], "--align-to",
            prepared["poses"], "--seed", seed, "--quiet", "--fresh"]


def lmap_changes(out: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    result = subprocess.run([sys.executable, "-m", "mapper.cli", "changes", str(out), "--json"], capture_output=True,
                            text=True, env=env, cwd=ROOT)
    if result.returncode != 0:
        return {"error": (result.stderr.strip().splitlines() or ["(no output)"])[-1]}
    return json.loads(result.stdout)


# ---------------------------------------------------------------- the map


class SiteMap:
    """What the listing and the painting read from a build: keyframes (by name), cameras, landmarks, views."""

    def __init__(self, out: Path):
        from export.topomap import MapReader

        with MapReader(out / "map.lmap") as reader:
            self.walks = {w.walk_id: w.label for w in reader.walks()}
            self.keyframes = {k.keyframe_id: k for k in reader.keyframes()}
            self.cameras = {c.camera_id: c for c in reader.cameras()}
            self.landmarks = {lm.landmark_id: lm for lm in reader.landmarks() if lm.kind != "ground"}
            self.views: dict[int, list] = {}
            for view in reader.views():
                self.views.setdefault(view.landmark_id, []).append(view)
        self.by_name = {k.name: k for k in self.keyframes.values()}

    def label(self, keyframe) -> str:
        return self.walks.get(keyframe.walk_id, "?")

    def views_by_walk(self, landmark_id: int) -> dict[str, list]:
        out: dict[str, list] = {}
        for view in self.views.get(landmark_id, []):
            out.setdefault(self.label(self.keyframes[view.keyframe_id]), []).append(view)
        return out

    def core_points(self, landmark_id: int, xyz: np.ndarray) -> np.ndarray:
        """The landmark's own 3-D points without its outliers: those within the CORE_PERCENTILES of the points'
        spread along each of the landmark's axes (a stray match far off would stretch the painted hull)."""
        lm = self.landmarks[landmark_id]
        local = (xyz - lm.center) @ lm.axes
        low, high = np.percentile(local, CORE_PERCENTILES, axis=0)
        return xyz[np.all((local >= low) & (local <= high), axis=1)]

    def project(self, keyframe, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(pixels (n, 2), depths (n,)) of world points in a keyframe (OpenCV pixels)."""
        cam_from_world = np.linalg.inv(keyframe.world_from_cam)
        cam = xyz @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
        K = self.cameras[keyframe.camera_id].opencv_K()
        with np.errstate(divide="ignore", invalid="ignore"):
            pixels = (cam @ K.T)[:, :2] / cam[:, 2:3]
        return pixels, cam[:, 2]

    def looked(self, landmark_id: int, label: str, like_walk: str | None = None) -> list[str]:
        """Frames of walk ``label`` that looked at the landmark's place like its own views (centre in the frame,
        distance within DISTANCE_RATIO of its views' range, ray within MAX_ANGLE_DEG of an own view's; only the
        views of walk ``like_walk`` when given); no occlusion test."""
        lm = self.landmarks[landmark_id]
        views = [v for v in self.views.get(landmark_id, [])
                 if like_walk is None or self.label(self.keyframes[v.keyframe_id]) == like_walk]
        if not views:
            return []
        distances = np.array([v.distance for v in views])
        low, high = distances.min() / DISTANCE_RATIO, distances.max() * DISTANCE_RATIO
        own = np.array([lm.center - self.keyframes[v.keyframe_id].world_from_cam[:3, 3] for v in views])
        own /= np.linalg.norm(own, axis=1, keepdims=True)
        out = []
        for k in sorted(self.keyframes.values(), key=lambda k: k.name):
            if self.label(k) != label:
                continue
            ray = lm.center - k.world_from_cam[:3, 3]
            distance = float(np.linalg.norm(ray))
            if not low <= distance <= high or (own @ (ray / distance)).max() < np.cos(np.radians(MAX_ANGLE_DEG)):
                continue
            (x, y), depth = (a[0] for a in self.project(k, lm.center[None]))
            camera = self.cameras[k.camera_id]
            mx, my = FRAME_MARGIN * camera.width, FRAME_MARGIN * camera.height
            if depth > 0 and mx <= x < camera.width - mx and my <= y < camera.height - my:
                out.append(k.name)
        return out


def frame_ranges(names: list[str]) -> str:
    """'B/00160-00175, B/00180' from frame names LABEL/NNNNN.ext (consecutive numbers joined)."""
    numbered = []
    for name in sorted(set(names)):
        label, _, image = name.rpartition("/")
        stem = Path(image).stem
        numbered.append((label, int(stem)) if stem.isdigit() else (label, None, name))
    parts, run = [], []
    for item in numbered + [(None, None)]:
        if run and len(item) == 2 and item[1] is not None and item[0] == run[-1][0] and item[1] == run[-1][1] + 1:
            run.append(item)
            continue
        if run:
            first, last = run[0], run[-1]
            parts.append(f"{first[0]}/{first[1]:05d}" + (f"-{last[1]:05d}" if len(run) > 1 else ""))
            run = []
        if len(item) == 3:
            parts.append(item[2])
        elif item[1] is not None:
            run = [item]
    return ", ".join(parts) if parts else "-"


def flagged_details(out: Path, report: dict) -> list[dict]:
    """Every landmark ``lmap changes`` lists, with what an eye needs to explain it."""
    site = SiteMap(out)
    judged = report.get("judged") or []
    details = []
    for entry in report.get("landmarks", []):
        lid = entry["id"]
        lm = site.landmarks.get(lid)
        views = site.views_by_walk(lid)
        details.append({
            **{k: entry.get(k) for k in ("id", "status", "walks", "center", "expected", "found", "earlier_expected",
                                        "earlier_found", "distance", "partner", "place")},
            "kind": lm.kind if lm else None, "colour": lm.colour_name if lm else None,
            "size": round(float(lm.size), 3) if lm else None,
            "views": {label: {"count": len(v), "median_distance": round(float(np.median([x.distance for x in v])), 2),
                              "frames": frame_ranges([site.keyframes[x.keyframe_id].name for x in v])}
                      for label, v in sorted(views.items())},
            "looked": {label: frame_ranges(site.looked(lid, label)) for label in judged} if lm else {},
        })
    return details


# ---------------------------------------------------------------- painting a landmark out of walk B


def choose_landmark(out: Path, report: dict, only: int | None = None, margin: float = 0.05) -> dict | None:
    """The landmark of a no-change build to paint out of B (the module's docstring, "Which landmark"): stable, at
    least 3 views in A and 3 in B, at least MIN_COMPARABLE frames of B that look at it like A's own views did,
    least ``harm`` first (:func:`cover_harm`), ties by more such frames; every candidate listed in ``candidates``.
    ``only``: that landmark (it must still pass the tests)."""
    site = SiteMap(out)
    flagged = {entry["id"] for entry in report.get("landmarks", [])}
    candidates = []
    for lid in site.landmarks:
        views = site.views_by_walk(lid)
        if (only is not None and lid != only) or lid in flagged or len(views.get("A", [])) < 3 \
                or len(views.get("B", [])) < 3:
            continue
        comparable = site.looked(lid, "B", like_walk="A")
        if len(comparable) >= MIN_COMPARABLE:
            median = {label: float(np.median([v.distance for v in views[label]])) for label in ("A", "B")}
            candidates.append({"id": lid, "median": median, "comparable": comparable, **cover_harm(out, site, lid, margin)})
    if not candidates:
        return None
    candidates.sort(key=lambda c: (c["harm"], -len(c["comparable"]), c["id"]))
    best = candidates[0]
    lm = site.landmarks[best["id"]]
    views = site.views_by_walk(best["id"])
    return {"id": best["id"], "kind": lm.kind, "colour": lm.colour_name, "size": round(float(lm.size), 3),
            "center": [round(float(c), 3) for c in lm.center],
            "distance_ratio": round(max(best["median"].values()) / min(best["median"].values()), 3),
            "median_distance": {k: round(v, 2) for k, v in best["median"].items()},
            "comparable_b_frames": frame_ranges(best["comparable"]),
            "candidates": [{"id": c["id"], "size": round(float(site.landmarks[c["id"]].size), 3),
                            "distance_ratio": round(max(c["median"].values()) / min(c["median"].values()), 3),
                            "comparable": len(c["comparable"]), "harm": c["harm"], "pairs_broken": c["pairs_broken"],
                            "cross_kept": c["cross_kept"]} for c in candidates],
            "views": {label: frame_ranges([site.keyframes[v.keyframe_id].name for v in views[label]])
                      for label in ("A", "B")}}


def cover_masks(out: Path, site: SiteMap, landmark_id: int, margin: float = 0.05) -> dict[str, np.ndarray]:
    """B frame name -> the cover paint_landmark would paint (bool mask; occlusion not tested)."""
    from export.topomap import MapReader

    with MapReader(out / "map.lmap") as reader:
        core = site.core_points(landmark_id, np.array([p.xyz for p in reader.points(landmark_id)]))
    lm = site.landmarks[landmark_id]
    masks = {}
    for name, keyframe in site.by_name.items():
        if site.label(keyframe) != "B" or (lm.normal is not None and
                                           float(lm.normal @ (keyframe.world_from_cam[:3, 3] - lm.center)) <= 0):
            continue
        cover = landmark_cover(site, keyframe, core, margin)
        if cover is not None:
            masks[name] = cover[1].astype(bool)
    return masks


def cover_harm(out: Path, site: SiteMap, landmark_id: int, margin: float = 0.05) -> dict:
    """What the cover takes from B's own verified pairs (WALK database of the build) and from the cross-walk pairs
    (site database): see choose_landmark."""
    import sqlite3

    masks = cover_masks(out, site, landmark_id, margin)  # the cover that will be painted (--margin)

    def kept(name: str, xy: np.ndarray) -> np.ndarray:
        mask = masks.get(name)
        if mask is None:
            return np.ones(len(xy), bool)
        pixel = np.clip(np.round(xy - 0.5).astype(int), 0, [mask.shape[1] - 1, mask.shape[0] - 1])  # COLMAP -> OpenCV
        return ~mask[pixel[:, 1], pixel[:, 0]]

    def pairs(database: Path, prefix: str):
        with contextlib.closing(sqlite3.connect(f"file:{database}?mode=ro", uri=True)) as db:
            names = {i: prefix + n for i, n in db.execute("SELECT image_id, name FROM images")}
            keypoints = {i: np.frombuffer(blob, np.float32).reshape(rows, cols)[:, :2]
                         for i, rows, cols, blob in db.execute("SELECT image_id, rows, cols, data FROM keypoints")
                         if rows}
            for pair_id, rows, blob in db.execute("SELECT pair_id, rows, data FROM two_view_geometries WHERE rows > 0"):
                j = pair_id % 2147483647
                i = (pair_id - j) // 2147483647
                matches = np.frombuffer(blob, np.uint32).reshape(rows, 2)
                yield names[i], names[j], keypoints[i][matches[:, 0]], keypoints[j][matches[:, 1]]

    touched = lost = 0
    broken = []
    for a, b, xy_a, xy_b in pairs(out / "walks" / "B" / "database.db", "B/"):
        if a not in masks and b not in masks:
            continue
        keep = int((kept(a, xy_a) & kept(b, xy_b)).sum())
        touched, lost = touched + len(xy_a), lost + len(xy_a) - keep
        if len(xy_a) >= 15 > keep:
            broken.append(f"{Path(a).stem}-{Path(b).stem}")
    cross = cross_kept = 0
    for a, b, xy_a, xy_b in pairs(out / "site" / "database.db", ""):
        if a.split("/")[0] == b.split("/")[0]:
            continue
        name, xy = (a, xy_a) if a.startswith("B/") else (b, xy_b)
        cross, cross_kept = cross + len(xy), cross_kept + int(kept(name, xy).sum())
    return {"harm": round(lost / max(touched, 1), 3), "pairs_broken": len(broken),
            "cross_kept": f"{cross_kept}/{cross}", "painted_frames": len(masks)}


def landmark_cover(site: SiteMap, keyframe, core: np.ndarray, margin: float):
    """(hull mask, cover mask, depths of the points inside) of the landmark's core points in a frame: their convex
    hull, grown by ``margin`` of its diagonal (at least 3 px); None with fewer than MIN_PAINT_POINTS inside the frame
    and in front."""
    camera = site.cameras[keyframe.camera_id]
    pixels, depth = site.project(keyframe, core)
    inside = (depth > NEAR) & (pixels[:, 0] >= 0) & (pixels[:, 0] < camera.width) & (pixels[:, 1] >= 0) \
        & (pixels[:, 1] < camera.height)
    if inside.sum() < MIN_PAINT_POINTS:
        return None
    hull = cv2.convexHull(pixels[inside].astype(np.float32)).reshape(-1, 2)
    x0, y0 = hull.min(axis=0)
    x1, y1 = hull.max(axis=0)
    grow = int(round(max(3.0, margin * float(np.hypot(x1 - x0, y1 - y0)))))
    mask = np.zeros((camera.height, camera.width), np.uint8)
    cv2.fillConvexPoly(mask, np.round(hull).astype(np.int32), 1)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * grow + 1, 2 * grow + 1))
    return mask, cv2.dilate(mask, kernel), depth[inside]


def occluded_share(reconstruction, keyframe, hull_mask: np.ndarray, near_depth: float, site: SiteMap,
                   landmark_points: set[int]) -> tuple[float, int]:
    """Of the frame's observed map points inside the hull, the share (and count) nearer than 0.9 x the landmark's
    nearest corner and not its own points: something in front of it."""
    image = next((im for im in reconstruction.images.values() if im.name == keyframe.name), None)
    if image is None:
        return 0.0, 0
    ids, pixels = [], []
    for p in image.points2D:
        if p.has_point3D():
            ids.append(p.point3D_id)
            pixels.append(np.asarray(p.xy) - 0.5)  # COLMAP's pixel origin to OpenCV's
    if not ids:
        return 0.0, 0
    pixels = np.round(np.array(pixels)).astype(int)
    h, w = hull_mask.shape
    inside = [(i, pid) for i, (pid, (x, y)) in enumerate(zip(ids, pixels)) if 0 <= x < w and 0 <= y < h and hull_mask[y, x]]
    if not inside:
        return 0.0, 0
    xyz = np.array([reconstruction.points3D[pid].xyz for _, pid in inside])
    _, depth = site.project(keyframe, xyz)
    in_front = [(d < 0.9 * near_depth) and pid not in landmark_points for d, (_, pid) in zip(depth, inside)]
    return float(np.mean(in_front)), int(np.sum(in_front))


def paint_landmark(out: Path, landmark_id: int, walk_b: Path, target: Path, margin: float) -> dict:
    """``target``: walk B's frames with the landmark covered where it appears (see the module's docstring)."""
    from export.topomap import MapReader
    from mapper.sfm import read_model

    site = SiteMap(out)
    reconstruction = read_model(out / "sparse")
    sample = next(iter(site.by_name.values()))
    image = next((im for im in reconstruction.images.values() if im.name == sample.name), None)
    if image is None:
        raise SystemExit(f"{out}/sparse does not hold {sample.name}: not the model of this map")
    model_pose = np.vstack([image.cam_from_world().matrix(), [0, 0, 0, 1]])
    if np.abs(np.linalg.inv(model_pose) - sample.world_from_cam).max() > 1e-3:
        raise SystemExit(f"{out}/sparse is not in the map's frame ({sample.name}'s pose differs)")
    with MapReader(out / "map.lmap") as reader:
        own = reader.points(landmark_id)
    landmark_points = {p.point_id for p in own}
    core = site.core_points(landmark_id, np.array([p.xyz for p in own]))
    lm = site.landmarks[landmark_id]
    if target.exists():
        for entry in target.iterdir():  # this script's own earlier copy (the work folder carries its marker)
            entry.unlink()
    target.mkdir(parents=True, exist_ok=True)
    painted, occluded, partial, unregistered = [], [], [], []
    pairs, cover_share = {}, {}
    for source in sorted(walk_b.iterdir()):
        name = f"B/{source.name}"
        keyframe = site.by_name.get(name)
        frame = None
        if keyframe is None:
            unregistered.append(name)  # no pose in the map: left unpainted (said in the output)
        elif lm.normal is not None and float(lm.normal @ (keyframe.world_from_cam[:3, 3] - lm.center)) <= 0:
            pass  # a planar landmark seen from behind: not there to see
        else:
            found = landmark_cover(site, keyframe, core, margin)
            if found is not None:
                mask, cover, depth_inside = found
                share, count = occluded_share(reconstruction, keyframe, mask.astype(bool), float(depth_inside.min()),
                                              site, landmark_points)
                if share > 0.3 and count >= 8:
                    occluded.append(name)
                else:
                    ring = cv2.dilate(cover, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (17, 17))) & ~cover & 1
                    frame = cv2.imread(str(source))
                    original = frame.copy()
                    colour = np.median(frame[ring > 0], axis=0) if ring.any() else np.array([128, 128, 128])
                    frame[cover > 0] = colour.astype(np.uint8)
                    cover_share[name] = round(float(cover.mean()), 4)
                    pairs[name] = (original, frame, cover_share[name])
                    painted.append(name)
                    if len(depth_inside) < len(core):
                        partial.append(name)
        if frame is not None:
            jpeg = source.suffix.lower() in (".jpg", ".jpeg")
            cv2.imwrite(str(target / source.name), frame, [cv2.IMWRITE_JPEG_QUALITY, 98] if jpeg else [])
        else:
            (target / source.name).symlink_to(source.resolve())
    figure = None
    if pairs:  # the painted frame where the cover is largest, beside its original
        name = max(pairs, key=lambda n: pairs[n][2])
        original, frame, _ = pairs[name]
        figure = target.parent / "side_by_side.png"
        side = np.hstack([original, np.full((original.shape[0], 8, 3), 255, np.uint8), frame])
        cv2.putText(side, f"{name} original", (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2)
        cv2.putText(side, f"painted (landmark {landmark_id})", (original.shape[1] + 16, 22), cv2.FONT_HERSHEY_SIMPLEX,
                    0.6, (255, 255, 255), 2)
        cv2.imwrite(str(figure), side)
    return {"landmark": landmark_id, "points": len(own), "core_points": len(core), "painted": painted,
            "painted_frames": frame_ranges(painted), "cover_share": cover_share,
            "occluded": frame_ranges(occluded), "partial": frame_ranges(partial),
            "unregistered": frame_ranges(unregistered), "figure": str(figure) if figure else None}


def nearest_landmark(out: Path, center: list[float]) -> dict | None:
    """The landmark of another build nearest a centre (metres: both builds are aligned to the same poses)."""
    site = SiteMap(out)
    if not site.landmarks:
        return None
    from export.topomap import MapReader

    with MapReader(out / "map.lmap") as reader:
        status = {c.landmark_id: c.status for c in reader.changes()}
        evidence: dict[int, dict] = {}
        for row in reader.evidence():
            evidence.setdefault(row.landmark_id, {})[site.walks.get(row.walk_id, "?")] = f"{row.expected}/{row.found}"
    offset = {i: float(np.linalg.norm(lm.center - np.asarray(center))) for i, lm in site.landmarks.items()}
    near = sorted(offset, key=offset.get)[:3]

    def entry(lid: int) -> dict:
        lm = site.landmarks[lid]
        views = site.views_by_walk(lid)
        return {"id": lid, "offset": round(offset[lid], 3), "size": round(float(lm.size), 3),
                "status": status.get(lid), "expected/found": evidence.get(lid, {}),
                "views": {label: frame_ranges([site.keyframes[v.keyframe_id].name for v in vs])
                          for label, vs in sorted(views.items())}}

    return {**entry(near[0]), "next": [entry(i) for i in near[1:]]}


# ---------------------------------------------------------------- printing


def format_build(name: str, result: dict) -> list[str]:
    lines = [f"== {name}: {result['command']}", f"   wall {result['seconds']:.1f} s, CPU {result['cpu_seconds']:.1f} s, "
                                                 f"exit {result['exit']}"]
    if result.get("error"):
        return lines + [f"   failed: {result['error']}"]
    for walk in result.get("walks", []):
        lines.append(f"   walk {walk['label']}: {walk['registered']}/{walk['frames']} frames, component "
                     f"{walk['component']}, joined {walk['joined']}" + (f" ({walk['reason']})" if walk['reason'] else ""))
    return lines


def format_changes(report: dict, details: list[dict]) -> list[str]:
    if "error" in report:
        return [f"   lmap changes failed: {report['error']}"]
    summary = report["summary"]
    lines = [f"   lmap changes: {', '.join(report['judged'])} judged against {', '.join(report['against'])}: "
             + ", ".join(f"{n} {status}" for status, n in summary.items())
             + f"; flagged (not stable) {len(report['landmarks'])}"]
    for d in details:
        centre = ", ".join(f"{c:.2f}" for c in d["center"])
        moved = f", moved {d['distance']:.2f} m ({d['place']} place, partner #{d['partner']})" if d["distance"] else ""
        lines.append(f"   #{d['id']} {d['status']}{moved}: {d['kind']} {d['colour']} {d['size']} m at ({centre}); "
                     f"expected/found: judged {d['expected']}/{d['found']}, earlier {d['earlier_expected']}/"
                     f"{d['earlier_found']}")
        for label, v in d["views"].items():
            lines.append(f"      views {label}: {v['count']} at median {v['median_distance']} m: {v['frames']}")
        for label, frames in d["looked"].items():
            lines.append(f"      {label} looked at its place (no occlusion test): {frames}")
    return lines


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data",
                        help="the shared data folder (hololens-000/)")
    parser.add_argument("--work", type=Path, required=True, help="a folder for the walks, the painted walk and the runs")
    parser.add_argument("--runs", default=",".join(RUNS), help=f"comma-separated runs of {', '.join(RUNS)}")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--margin", type=float, default=0.05,
                        help="the painted cover (the hull of the landmark's points) grows by this share of the hull's "
                             "diagonal (at least 3 px)")
    parser.add_argument("--same-out", type=Path, default=None,
                        help="the painted run reuses this no-change build (an earlier run same's runs/same/out, same "
                             "walks, seed and options) instead of WORK/runs/same/out")
    parser.add_argument("--landmark", type=int, default=None,
                        help="paint this landmark of the same run's map (it must pass the choice's tests)")
    parser.add_argument("--json", type=Path, default=None, help="write every figure into this file")
    args = parser.parse_args(argv)
    runs = [r for r in args.runs.split(",") if r]
    if any(r not in RUNS for r in runs):
        parser.error(f"unknown runs in {args.runs} (known: {', '.join(RUNS)})")
    work = args.work.resolve()
    same_out = args.same_out.resolve() if args.same_out else work / "runs" / "same" / "out"
    if args.same_out and "same" in runs:
        parser.error("--same-out reuses a no-change build: give --runs painted")
    if "painted" in runs and "same" not in runs and not (same_out / "map.lmap").is_file():
        parser.error(f"the painted run needs run same (its map picks the landmark) first: no {same_out / 'map.lmap'}")
    prepared = prepare(args.data.resolve(), work)
    walks = prepared["walks"]
    print(f"walks: A = {SPLIT['A'][0]:05d}..{SPLIT['A'][1]:05d}, B = {SPLIT['B'][0]:05d}..{SPLIT['B'][1]:05d} "
          f"({work / 'walks'})", flush=True)
    results: dict = {}
    if "same" in runs:
        result = run_one("same", build_arguments(walks["A"], walks["B"], same_out, prepared, args.seed), work)
        results["same"] = finish(result, same_out)
    elif same_out.is_dir():
        results["same"] = {"reused": str(same_out), "changes": lmap_changes(same_out)}
    if "painted" in runs:
        report = results["same"]["changes"]
        chosen = choose_landmark(same_out, report, args.landmark, args.margin)
        if chosen is None:
            print("painted: no landmark both walks saw from similar distances (views >= 3 in each, "
                  f">= {MIN_COMPARABLE} frames of B looking at it like A's views)")
        else:
            print(f"painted: landmark #{chosen['id']} ({chosen['kind']} {chosen['colour']} {chosen['size']} m at "
                  f"{chosen['center']}), median view distance A {chosen['median_distance']['A']} m, "
                  f"B {chosen['median_distance']['B']} m; its views A: {chosen['views']['A']}; B: "
                  f"{chosen['views']['B']}", flush=True)
            print(f"   frames of B that look at it like A's views: {chosen['comparable_b_frames']}; candidates (id, "
                  "size m, median distance ratio, such frames, harm = share of B's own inlier matches in painted "
                  "frames the cover removes, B pairs dropping under 15, cross-walk matches kept): " + "; ".join(
                      f"#{c['id']} {c['size']} {c['distance_ratio']} {c['comparable']} harm {c['harm']} "
                      f"{c['pairs_broken']} {c['cross_kept']}" for c in chosen["candidates"])
                  + (f"; chosen #{chosen['id']}: given by --landmark (it passes the tests)" if args.landmark is not None
                     else f"; chosen #{chosen['id']}: the least harm of those with >= {MIN_COMPARABLE} such frames"),
                  flush=True)
            paint = paint_landmark(same_out, chosen["id"], walks["B"], work / "painted" / "B", args.margin)
            print(f"   painted from {paint['core_points']} of its {paint['points']} points (5-95 % along its axes): "
                  f"{len(paint['painted'])} frames of B: {paint['painted_frames']}; of them with part of the points "
                  f"outside the frame or behind the camera {paint['partial']}; left alone: occluded "
                  f"{paint['occluded']}, not in the map (no pose) {paint['unregistered']}; share of each frame "
                  f"covered: median {np.median(list(paint['cover_share'].values())) if paint['painted'] else 0:.3f}, "
                  f"max {max(paint['cover_share'].values(), default=0):.3f}; figure {paint['figure']}", flush=True)
            out = work / "runs" / "painted" / "out"
            result = run_one("painted", build_arguments(walks["A"], work / "painted" / "B", out, prepared, args.seed),
                             work)
            result = finish(result, out)
            result.update(chosen=chosen, paint=paint)
            if result["exit"] == 0:
                match = nearest_landmark(out, chosen["center"])
                flagged = {d["id"]: d["status"] for d in result.get("details", [])}
                result["painted_landmark"] = match
                status = flagged.get(match["id"], "stable") if match else None
                others = {i: s for i, s in flagged.items() if not match or i != match["id"]}
                print(f"   the painted landmark in this map: #{match['id'] if match else None} "
                      f"({match['offset'] if match else '-'} m from its old centre, views {match['views'] if match else '-'}"
                      f"): {status}; others flagged: {len(others)} {others}")
                for near in [match, *match["next"]] if match else []:
                    print(f"      near its old centre: #{near['id']} {near['offset']} m off, {near['size']} m, "
                          f"{near['status']}, expected/found per walk {near['expected/found']}, views {near['views']}")
            results["painted"] = result
    if args.json:
        write_text_atomic(args.json, json.dumps(results, indent=2, default=str))


def finish(result: dict, out: Path) -> dict:
    """A build's figures: its walks, ``lmap changes``' report and the details of every flagged landmark; printed."""
    if result["exit"] == 0:
        manifest = json.loads((out / "manifest.json").read_text(encoding="utf-8"))
        result["walks"] = manifest_walks(manifest)
        result["changes"] = lmap_changes(out)
        result["details"] = flagged_details(out, result["changes"]) if "error" not in result["changes"] else []
    print("\n".join(format_build(result["run"], result)), flush=True)
    if result["exit"] == 0:
        print("\n".join(format_changes(result["changes"], result["details"])), flush=True)
    return result


if __name__ == "__main__":
    main()
