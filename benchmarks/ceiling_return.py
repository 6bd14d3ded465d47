"""How many map correspondences each query of a protocol could have at all (issue 18's `return` ceiling).

    .venv/bin/python benchmarks/ceiling_return.py --build WORK/return/build --queries WORK/return/queries \
        [--gt ../shared/data/hololens-000/poses.txt] [--json ceiling.json]

WORK is bench_localize.py's --work (its `return` protocol: the map of hololens-000 frames 3-150, the queries
160-206). The map is built with --align-to the ground truth, so a query's ground-truth pose is already in the
map's frame (as bench_localize and lmap evaluate compare them).

Per query and per map content:
  landmarks  the landmark map's points (map.lmap: every descriptor it stores of a point)
  full       every point of the build's SfM model (sparse/ + the database: every descriptor of its track)
and per set of query features:
  own        the localizer's own SIFT (Localizer.query_features at each of its query scales, together)
  8k         a generous SIFT: 8192 features, the map's upsampled first octave (-1), the map's peak threshold
  cv-up      OpenCV's SIFT on the full frame (it doubles its input: octave -1, as the map's), as RootSIFT uint8: what
             the sequence mode can compute (mapper.sequence.FrameSift, its contrast threshold and cap)
the map's points are projected with a pose near the truth; a CORRECT correspondence is a query feature within
RADIUS px of a point's projection (in front of the camera, inside the frame) whose descriptor is within
MAX_DISTANCE of one of the point's stored descriptors, one to one (the closest descriptors first).

The pose: the ground truth is itself only good to a few cm (the map's alignment residual, HoloLens tracking), a few
px at 1-3 m. So the candidates within 25 px of the ground-truth projection go through PnP (8 px); when its pose lies
within (0.25 m, 5 deg) of the truth, that pose ("refined") is the one projected; else the ground truth is.
Counts: at the pose used, within 4 and 8 px, at descriptor distance 200 (the sequence's) and 250 (the
single-image guided matching's); and the landmarks holding >= 5 of them (the landmark map).

A query is reachable by a localizer that never carries a pose without map support only if it has at least the
PnP inliers the acceptance needs (min_inliers 20; 12 is the guided-matching seed).

Then the ceiling under the acceptance rules: each query matched as a tracked frame is (mapper.sequence's matching
near the projections: 10 px, ratio 0.85 among the nearby features, distance 200 / 250) with the pose used above as
its prior (the best prior a tracker could have), and judged by the single-image checks (Localizer._judge: 20
inliers, inlier ratio, >= 2 landmarks or the lone-landmark rule, the height check): within (0.25 m, 5 deg), off,
gross, or the check that refused it. Prints both tables; --json writes every figure. Runs on one core; about a
minute for 47 queries.
"""

from __future__ import annotations

import os

if __name__ == "__main__":
    for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[_variable] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from export.files import write_text_atomic  # noqa: E402

SEARCH_PX = 25.0  # candidates for the refined pose, around the ground-truth projection
RADII = (4.0, 8.0)
DISTANCES = (200.0, 250.0)
WITHIN = (0.25, 5.0)  # the recall threshold: a refined pose this close to the truth is used


def visible_points(localizer, cam_from_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Map points in front of the camera that project inside the frame: (index, OpenCV pixel), as the sequence's
    guided matching sees them."""
    from mapper.sequence import SequenceTracker

    return SequenceTracker(localizer)._visible(cam_from_world)


def correspondences(localizer, keypoints: np.ndarray, descriptors: np.ndarray, cam_from_world: np.ndarray,
                    radius: float, max_distance: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One-to-one (feature, point, distance) pairs: feature within ``radius`` of the point's projection, smallest
    descriptor distance over the point's descriptors under ``max_distance``; the closest pairs first."""
    from scipy.spatial import cKDTree

    none = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))
    point, xy = visible_points(localizer, cam_from_world)
    if not len(point) or not len(keypoints):
        return none
    pairs = cKDTree(xy).query_ball_point(keypoints, r=radius)
    pair_feature = np.repeat(np.arange(len(keypoints)), [len(p) for p in pairs])
    if not len(pair_feature):
        return none
    pair_point = point[np.concatenate([np.asarray(p, np.int64) for p in pairs])]
    distance = localizer._descriptor_distances(pair_point, descriptors[pair_feature])
    good = distance < max_distance
    pair_feature, pair_point, distance = pair_feature[good], pair_point[good], distance[good]
    order = np.argsort(distance, kind="stable")
    used_feature, used_point, chosen = set(), set(), []
    for i in order:  # greedy one to one, closest first
        f, p = int(pair_feature[i]), int(pair_point[i])
        if f in used_feature or p in used_point:
            continue
        used_feature.add(f)
        used_point.add(p)
        chosen.append(i)
    chosen = np.asarray(chosen, np.int64)
    return pair_feature[chosen], pair_point[chosen], distance[chosen]


def pose_error(world_from_cam: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    from mapper.evaluate import rotation_error_deg

    return float(np.linalg.norm(world_from_cam[:3, 3] - truth[:3, 3])), rotation_error_deg(world_from_cam, truth)


def frame_figures(localizer, keypoints: np.ndarray, descriptors: np.ndarray, truth: np.ndarray) -> dict:
    from mapper import sfm

    truth_cam_from_world = np.linalg.inv(truth)[:3]
    feature, point, _ = correspondences(localizer, keypoints, descriptors, truth_cam_from_world, SEARCH_PX,
                                        max(DISTANCES))
    figures = {"visible_points": int(len(visible_points(localizer, truth_cam_from_world)[0])),
               "candidates_25px": int(len(point)), "pose": "truth"}
    cam_from_world = truth_cam_from_world
    if len(point) >= 6:
        pose = sfm.estimate_absolute_pose(keypoints[feature], localizer.point_xyz[point], localizer.camera, 8.0, 0)
        if pose is not None:
            error_m, error_deg = pose_error(pose.world_from_cam(), truth)
            figures.update(pnp_inliers=pose.num_inliers, pnp_error_m=round(error_m, 3),
                           pnp_error_deg=round(error_deg, 2))
            if error_m <= WITHIN[0] and error_deg <= WITHIN[1]:
                cam_from_world, figures["pose"] = pose.cam_from_world, "refined"
    for radius in RADII:
        for max_distance in DISTANCES:
            f, p, _ = correspondences(localizer, keypoints, descriptors, cam_from_world, radius, max_distance)
            key = f"{radius:g}px_{max_distance:g}"
            figures[key] = int(len(p))
            if localizer.point_landmark is not None and len(p):
                ids, counts = np.unique(localizer.point_landmark[p], return_counts=True)
                figures[f"landmarks_{key}"] = int((counts >= 5).sum())
    for max_distance in DISTANCES:
        figures[f"judged_{max_distance:g}"] = judged(localizer, keypoints, descriptors, cam_from_world, truth,
                                                     max_distance)
    return figures


# What stopped a judged frame: the first of these found in the localizer's reason.
REFUSALS = [("too few verified", "matches"), ("too few PnP inliers", "inliers"), ("inlier ratio", "ratio"),
            ("landmark(s) with", "landmarks"), ("above the ground", "height"), ("behind the camera", "behind"),
            ("no pose", "no pose")]


def judged(localizer, keypoints: np.ndarray, descriptors: np.ndarray, cam_from_world: np.ndarray,
           truth: np.ndarray, max_distance: float) -> str:
    """The frame matched as a tracked frame is with ``cam_from_world`` as its prior (mapper.sequence: features
    within search_radius_px of the projections, ratio test among them, descriptor distance < ``max_distance``) and
    judged by the single-image checks (Localizer._judge): "within" (0.25 m, 5 deg), "off", "gross" (> 0.5 m or
    > 10 deg), or what refused it (REFUSALS)."""
    from mapper.evaluate import GROSS_ERROR
    from mapper.sequence import SequenceOptions, SequenceTracker, _Features

    tracker = SequenceTracker(localizer, SequenceOptions(max_distance=max_distance))
    features = _Features(keypoints, np.zeros(len(keypoints)), np.zeros(len(keypoints)), descriptors)
    visible, projected = tracker._visible(cam_from_world)
    feature, point, distance = tracker._guided(features, visible, projected, tracker.options.search_radius_px)
    if len(point) < localizer.options.min_inliers:
        return "matches"
    order = np.argsort(distance, kind="stable")
    result, _ = localizer._judge("", keypoints, feature[order], point[order])
    if not result.localized:
        return next((label for text, label in REFUSALS if text in (result.reason or "")), "refused")
    error_m, error_deg = pose_error(result.world_from_cam, truth)
    if error_m > GROSS_ERROR[0] or error_deg > GROSS_ERROR[1]:
        return "gross"
    return "within" if error_m <= WITHIN[0] and error_deg <= WITHIN[1] else "off"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--build", type=Path, required=True, help="the build folder (map.lmap, sparse/, database)")
    parser.add_argument("--queries", type=Path, required=True, help="the query images (their names in --gt)")
    parser.add_argument("--gt", type=Path, default=ROOT.parent / "shared" / "data" / "hololens-000" / "poses.txt")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()

    import cv2

    from export.topomap import read_map
    from mapper import sfm
    from mapper.localize import Localizer, LocalizeOptions
    from mapper.poses import read_pose_file
    from mapper.sequence import FrameSift

    cv2.setNumThreads(1)
    truth = read_pose_file(args.gt)
    landmark_localizer = Localizer.from_landmark_map(read_map(args.build / "map.lmap"), LocalizeOptions())
    maps = {"landmarks": landmark_localizer, "full": Localizer.from_full_model(args.build, LocalizeOptions())}
    generous = sfm.QueryFeatureExtractor(max_num_features=8192,
                                         peak_threshold=landmark_localizer.options.sift_peak_threshold, first_octave=-1)
    frame_sift = FrameSift(contrast_threshold=6.0 * landmark_localizer.options.sift_peak_threshold,
                           max_features=landmark_localizer.options.max_features)
    print(f"map points: landmarks {len(maps['landmarks'].point_xyz)}, full {len(maps['full'].point_xyz)}", flush=True)
    rows = []
    for path in sorted(args.queries.iterdir()):
        if path.name not in truth:
            continue
        gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        passes = [landmark_localizer.query_features(gray, s) for s in landmark_localizer.options.query_scales]
        feature_sets = {"own": (np.vstack([k for k, _ in passes]), np.vstack([d for _, d in passes])),
                        "8k": generous.extract(gray)}
        start = time.process_time()
        xy, _, _, cv_descriptors = frame_sift.detect_full(gray)
        feature_sets["cv-up"] = (xy, cv_descriptors)
        cv_ms = 1000 * (time.process_time() - start)
        row = {"image": path.name, "features": {k: int(len(v[0])) for k, v in feature_sets.items()},
               "cv_up_ms": round(cv_ms, 1)}
        for map_name, localizer in maps.items():
            for set_name, (keypoints, descriptors) in feature_sets.items():
                row[f"{map_name}/{set_name}"] = frame_figures(localizer, keypoints, descriptors, truth[path.name])
        rows.append(row)
        print(path.name, " ".join(f"{k}:{row[k]['4px_200']}/{row[k]['8px_250']}({row[k]['pose'][0]})"
                                  for k in row if "/" in k), flush=True)

    if not rows:
        raise SystemExit(f"error: no query of {args.queries} has a pose in --gt: give the queries' ground truth")
    columns = [k for k in rows[0] if "/" in k]
    print("\ncorrect correspondences per query (4 px & distance 200 / 8 px & 250; pose r = refined, t = truth)")
    print("image      " + "  ".join(f"{c:>16}" for c in columns))
    for row in rows:
        print(f"{row['image']:<10} " + "  ".join(
            f"{row[c]['4px_200']:>7}/{row[c]['8px_250']:<5}{row[c]['pose'][0]:>3}" for c in columns))
    summary = {}
    for c in columns:
        for key in ("4px_200", "8px_250"):
            values = np.array([row[c][key] for row in rows])
            summary[f"{c} {key}"] = {f">={n}": int((values >= n).sum()) for n in (12, 20, 30)}
    print("\njudged as a tracked frame with the pose used as its prior (mapper.sequence's matching, the single-image "
          "checks): per query, distance 200 / 250")
    for row in rows:
        print(f"{row['image']:<10} " + "  ".join(f"{c}: {row[c]['judged_200']}/{row[c]['judged_250']}"
                                               for c in columns))
    for c in columns:
        for max_distance in DISTANCES:
            outcomes = [row[c][f"judged_{max_distance:g}"] for row in rows]
            tally = {o: outcomes.count(o) for o in sorted(set(outcomes))}
            summary[f"{c} judged {max_distance:g}"] = tally
            print(f"  {c} distance {max_distance:g}: " + ", ".join(f"{k} {v}" for k, v in tally.items()))
    print(f"\nqueries with at least N correct correspondences (of {len(rows)}; 70 % = {int(np.ceil(0.7 * len(rows)))})")
    for name, counts in summary.items():
        if "judged" not in name:
            print(f"  {name:<28} " + "  ".join(f"{k} {v:>2}" for k, v in counts.items()))
    if args.json:
        write_text_atomic(args.json, json.dumps({"rows": rows, "summary": summary}, indent=1))
        print(f"figures: {args.json}")


if __name__ == "__main__":
    main()
