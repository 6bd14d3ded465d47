"""Benchmark of the landmark step (issue 4) on a finished build of hololens-000 (``lmap build ... --align-to``).

Reads BUILD/sparse, the walk's database.db and detections.jsonl (manifest outputs) and the traversal the
manifest names, runs ``mapper.landmark_step.build_landmarks`` and prints the issue's figures:

* number of landmarks (planar / compact); median views and median distinct keyframes per landmark; share of
  landmarks seen from keyframes at least 0.5 m apart; landmark points kept against SfM points;
* the two passes along the corridor (frames ~40-120 out, ~160-206 back, facing the other way): landmarks with
  views from both passes; landmarks whose SfM points are observed from both passes at all (the most that could
  have views from both); and pass-1-only / pass-2-only landmark pairs closer than 0.5 m (duplicates a failed
  merge would leave);
* the poster check: the landmark with the most views in frames 3-20, its kind, the angle of its normal to the
  true wall normal, and its centre's distance to the true wall plane (data README: the plane fitted to the
  HoloLens depth of frame 3).

Frame numbers are the numbers in the frame names (00003.jpg = 3). With ``--variants`` it also prints the main
figures for a few option changes (the choices docs/landmarks.md discusses).

    .venv/bin/python benchmarks/bench_landmarks.py BUILD [--out DIR] [--variants]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from export.buildfiles import build_output  # noqa: E402
from landmarks.landmark_options import LandmarkOptions  # noqa: E402
from landmarks.types import KIND_PLANAR, LandmarkMap, PointMap  # noqa: E402
from mapper import sfm  # noqa: E402
from mapper.detect import read_detections  # noqa: E402
from mapper.landmark_step import build_landmarks  # noqa: E402
from mapper.traversal import open_traversal  # noqa: E402

WALL_NORMAL = np.array([-0.894, 0.003, -0.448])  # hololens-000 README: the poster's wall, frame of poses.txt
WALL_POINT = np.array([0.06, -0.42, 3.46])
POSTER_FRAMES = (3, 20)
PASS_OUT = (40, 120)
PASS_BACK = (160, 206)
DUPLICATE_DISTANCE = 0.5  # metres

VARIANTS = {
    "default": {},
    "cluster_eps=1.0": {"cluster_eps": 1.0},
    "cluster_eps=3.0": {"cluster_eps": 3.0},
    "join_gap=0 (no joining of fragments)": {"join_gap": 0.0},
    "max_landmark_size=0 (no oversize split)": {"max_landmark_size": 0.0},
    "remove_ground=False": {"remove_ground": False},
    "split_straddling_views=False": {"split_straddling_views": False},
    "patch_linkage=single": {"patch_linkage": "single"},
}


def frame_number(name: str) -> int:
    digits = "".join(c for c in Path(name).stem if c.isdigit())
    return int(digits) if digits else -1


def in_range(number: int, span: tuple[int, int]) -> bool:
    return span[0] <= number <= span[1]


def load_build(build: Path) -> tuple[PointMap, list[dict], str, Path]:
    manifest = json.loads((build / "manifest.json").read_text())
    detections = read_detections(build_output(build, manifest, "detections").parent)  # walks/LABEL/ (or older: OUT/)
    names = [record["frame"] for record in detections]
    reconstruction = sfm.read_model(build / "sparse")
    point_map = sfm.point_map(reconstruction, build_output(build, manifest, "database"), names)
    units = "metres" if manifest.get("units") == "metres" else "unscaled"
    return point_map, detections, units, Path(manifest["input"]["source"])


def pass_figures(landmark_map: LandmarkMap, point_map: PointMap) -> dict:
    number_of = {kf.keyframe_id: frame_number(kf.name) for kf in landmark_map.keyframes}
    index_of = {int(pid): i for i, pid in enumerate(point_map.point_ids)}
    obs_number = np.array([frame_number(kf.name) for kf in point_map.keyframes])[point_map.obs_frame]
    both_views, both_observed, only_out, only_back = [], [], [], []
    for lm in landmark_map.objects:
        numbers = [number_of[k] for k in lm.keyframe_ids]
        out = any(in_range(n, PASS_OUT) for n in numbers)
        back = any(in_range(n, PASS_BACK) for n in numbers)
        if out and back:
            both_views.append(lm.landmark_id)
        elif out:
            only_out.append(lm)
        elif back:
            only_back.append(lm)
        seen = obs_number[np.isin(point_map.obs_point, [index_of[p] for p in lm.point_ids])]
        if any(in_range(n, PASS_OUT) for n in seen) and any(in_range(n, PASS_BACK) for n in seen):
            both_observed.append(lm.landmark_id)
    duplicates = [(a.landmark_id, b.landmark_id, float(np.linalg.norm(a.center - b.center)))
                  for a in only_out for b in only_back
                  if np.linalg.norm(a.center - b.center) < DUPLICATE_DISTANCE]
    return {"both_passes": len(both_views), "both_passes_ids": both_views,
            "points_observed_from_both_passes": len(both_observed), "observed_ids": both_observed,
            "only_out": len(only_out), "only_back": len(only_back), "duplicate_pairs": duplicates}


def poster_figures(landmark_map: LandmarkMap) -> dict:
    number_of = {kf.keyframe_id: frame_number(kf.name) for kf in landmark_map.keyframes}
    counts = {}
    for view in landmark_map.views:
        if in_range(number_of[view.keyframe_id], POSTER_FRAMES):
            counts[view.landmark_id] = counts.get(view.landmark_id, 0) + 1
    if not counts:
        return {"found": False}
    best = max(counts, key=counts.get)
    lm = next(lm for lm in landmark_map.landmarks if lm.landmark_id == best)
    angle = None if lm.normal is None else float(np.degrees(np.arccos(np.clip(lm.normal @ WALL_NORMAL, -1, 1))))
    frames = sum(1 for n in range(POSTER_FRAMES[0], POSTER_FRAMES[1] + 1)
                 if any(number_of[v.keyframe_id] == n for v in landmark_map.views if v.landmark_id == best))
    return {"found": True, "landmark_id": best, "kind": lm.kind, "normal_angle_deg": angle,
            "centre_to_wall_m": float((lm.center - WALL_POINT) @ WALL_NORMAL), "size": lm.size,
            "views_in_frames": counts[best], "frames_covered": frames,
            "landmarks_in_frames": len(counts), "views_total": lm.num_views}


def report(name: str, landmark_map: LandmarkMap, summary, point_map: PointMap, seconds: float) -> None:
    passes = pass_figures(landmark_map, point_map)
    poster = poster_figures(landmark_map)
    share = "n/a" if summary.baseline_share is None else f"{100 * summary.baseline_share:.0f} %"
    print(f"== {name}")
    print(f"landmarks                      {summary.landmarks} ({summary.planar} planar, {summary.compact} compact)")
    print(f"median views / keyframes       {summary.median_views:g} / {summary.median_keyframes:g} per landmark")
    print(f"seen from >= {summary.baseline:.1f} m apart       {share}")
    print(f"landmark points / SfM points   {summary.landmark_points} / {summary.sfm_points} "
          f"({100 * summary.points_kept_share:.1f} %)")
    print(f"views                          {summary.views} labelled of {summary.boxes} boxes, "
          f"{summary.landmark_views} in landmarks, {summary.views_split} split, {summary.views_rejected} rejected")
    print(f"patches                        {summary.patches} kept of {summary.patches_in}")
    print(f"both passes ({PASS_OUT[0]}-{PASS_OUT[1]} / {PASS_BACK[0]}-{PASS_BACK[1]})     "
          f"{passes['both_passes']} landmarks with views from both {passes['both_passes_ids']}; "
          f"{passes['points_observed_from_both_passes']} whose points SfM observes from both "
          f"{passes['observed_ids']}; {passes['only_out']} out only, {passes['only_back']} back only; "
          f"{len(passes['duplicate_pairs'])} out-only/back-only pairs < {DUPLICATE_DISTANCE} m apart "
          f"{[(a, b, round(d, 2)) for a, b, d in passes['duplicate_pairs']]}")
    if poster["found"]:
        angle = "no normal" if poster["normal_angle_deg"] is None else f"{poster['normal_angle_deg']:.1f} deg"
        print(f"poster (frames {POSTER_FRAMES[0]}-{POSTER_FRAMES[1]})           landmark {poster['landmark_id']}: "
              f"{poster['kind']}, normal {angle} from the true wall normal, centre {poster['centre_to_wall_m']:+.3f} m "
              f"from the wall plane, size {poster['size']:.2f} m, {poster['views_in_frames']} views on "
              f"{poster['frames_covered']} of {POSTER_FRAMES[1] - POSTER_FRAMES[0] + 1} frames "
              f"({poster['landmarks_in_frames']} landmark(s) seen in those frames), {poster['views_total']} views in all; "
              f"{'PASS' if poster['kind'] == KIND_PLANAR and (poster['normal_angle_deg'] or 99) < 20 else 'FAIL'}")
    else:
        print("poster                         no landmark seen in frames 3-20: FAIL")
    print(f"seconds                        {seconds:.1f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("build", type=Path, help="a finished `lmap build` folder of hololens-000 (with --align-to)")
    parser.add_argument("--images", type=Path, help="the traversal (default: the manifest's input source)")
    parser.add_argument("--out", type=Path, help="where the gallery and top-down PNGs go (default: BUILD)")
    parser.add_argument("--variants", action="store_true", help="also run a few option variants")
    args = parser.parse_args()
    point_map, detections, units, source = load_build(args.build)
    traversal = open_traversal(args.images or source)
    if units != "metres":
        print("warning: the build is not aligned to metric priors (--align-to): metre figures do not apply")
    variants = VARIANTS if args.variants else {"default": {}}
    for name, changes in variants.items():
        options = replace(LandmarkOptions(), **changes)
        started = time.perf_counter()
        out = (args.out or args.build) if name == "default" else None
        landmark_map, summary = build_landmarks(point_map, traversal, detections, options, out, units,
                                                progress=False)
        report(name, landmark_map, summary, point_map, time.perf_counter() - started)
        if out is not None:
            print(f"wrote                          {summary.gallery_path}, {summary.topdown_path}")


if __name__ == "__main__":
    main()
