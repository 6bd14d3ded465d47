"""Benchmark: our walk mapper against plain pycolmap on the same recorded walk, in one run.

    .venv/bin/python benchmarks/bench_mapper.py --data ../shared/data            # hololens-000
    .venv/bin/python benchmarks/bench_mapper.py --data ../shared/data --dataset kitti00

Baselines (pycolmap called directly, as a user would first try it):
  plain       SIFT defaults, match_sequential defaults, incremental_mapping defaults, camera estimated
  plain+K     the same with the known calibration, intrinsics fixed
  global+K    pycolmap's global mapper (GLOMAP) on the plain+K database
  lmap        mapper.sfm as `lmap build` runs it (chosen initial pair, loop retrieval, bridging)

For each: models, frames in the largest model, frames in all models, ATE (RMSE after Sim3) of the largest
model and the seconds; then ratios of lmap to each baseline. Prints figures; asserts nothing.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pycolmap

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mapper import sfm  # noqa: E402
from mapper.camera import load_calibration  # noqa: E402
from mapper.console import native_log_to  # noqa: E402
from mapper.poses import read_pose_file, trajectory_error  # noqa: E402
from mapper.traversal import open_traversal  # noqa: E402


def model_figures(models: dict, truth: dict[str, np.ndarray]) -> dict:
    sizes = sorted(((m.num_reg_images(), k) for k, m in models.items()), reverse=True)
    if not sizes:
        return {"models": 0, "largest": 0, "all": 0, "ate": float("nan")}
    largest = models[sizes[0][1]]
    names = {im.name for m in models.values() for im in m.images.values() if im.has_pose}
    ate = trajectory_error(sfm.world_from_cam_poses(largest), truth).rmse if sizes[0][0] >= 3 else float("nan")
    return {"models": len(models), "largest": sizes[0][0], "all": len(names), "ate": ate}


def plain(images: Path, work: Path, camera, log: Path, use_global: bool = False, database: Path | None = None):
    database = database or work / "plain.db"
    if not database.exists():
        reader = pycolmap.ImageReaderOptions()
        if camera is not None:
            reader.camera_model = camera.model
            reader.camera_params = camera.colmap_params_text()
        with native_log_to(log):
            pycolmap.extract_features(database, images, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader)
            pycolmap.match_sequential(database)
    out = work / ("global" if use_global else "incremental") / database.stem
    out.mkdir(parents=True, exist_ok=True)
    with native_log_to(log):
        if use_global:
            return pycolmap.global_mapping(database, images, out), database
        options = pycolmap.IncrementalPipelineOptions()
        if camera is not None:
            options.ba_refine_focal_length = False
            options.ba_refine_extra_params = False
        return pycolmap.incremental_mapping(database, images, out, options), database


def ours(images: Path, work: Path, camera, log: Path):
    traversal = open_traversal(images)
    options = sfm.SfmOptions()
    database = work / "lmap.db"
    sfm.extract_features(database, traversal, camera, options, log, progress=False)
    sfm.match_walk(database, traversal.names(), options, work / "lmap-work", log, progress=False)
    model, report = sfm.reconstruct_walk(database, traversal, camera, work / "lmap", options, log, progress=False)
    return {0: model}, report


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    parser.add_argument("--dataset", default="hololens-000")
    parser.add_argument("--skip", nargs="*", default=[], help="baselines to skip: plain plain+K global+K")
    args = parser.parse_args()
    root = args.data / args.dataset
    if not (root / "images").is_dir():
        print(f"skipped: {root} not found (the shared data)")
        return
    images = root / "images"
    truth = read_pose_file(root / "poses.txt")
    frames = len(list(images.iterdir()))
    traversal = open_traversal(images)
    camera = load_calibration(root / "K.txt", traversal.width, traversal.height)
    work = Path(tempfile.mkdtemp(prefix="bench-mapper-"))
    log = work / "pycolmap.log"
    rows = {}
    for sub in ("a", "b", "c"):  # one work folder per database: plain, plain+K (shared with global+K), lmap
        (work / sub).mkdir()
    try:
        runs = [("plain", lambda: plain(images, work / "a", None, log)[0]),
                ("plain+K", lambda: plain(images, work / "b", camera, log)[0]),
                ("global+K", lambda: plain(images, work / "b", camera, log, use_global=True,
                                           database=work / "b" / "plain.db")[0]),
                ("lmap", lambda: ours(images, work / "c", camera, log)[0])]
        for name, run in runs:
            if name in args.skip:
                continue
            start = time.perf_counter()
            models = run()
            seconds = time.perf_counter() - start
            rows[name] = dict(model_figures(models, truth), seconds=seconds)
            r = rows[name]
            print(f"{name:<9} models {r['models']:>2}  largest {r['largest']:>4}/{frames}  all {r['all']:>4}/{frames}"
                  f"  ATE(largest) {r['ate']:.3f} m  {seconds:6.0f} s", flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    if "lmap" in rows:
        ours_row = rows["lmap"]
        print(f"\n{args.dataset}: {frames} frames")
        for name, r in rows.items():
            if name == "lmap":
                continue
            print(f"lmap vs {name:<9} frames in one model {ours_row['largest']}/{r['largest']} "
                  f"(x{ours_row['largest'] / max(r['largest'], 1):.2f}), ATE {ours_row['ate']:.3f}/{r['ate']:.3f} m "
                  f"(x{ours_row['ate'] / r['ate']:.2f}), time x{ours_row['seconds'] / r['seconds']:.2f}")
        # global+K reuses plain+K's database: its time is mapping only (note for the ratio)
        if "global+K" in rows:
            print("(global+K time is mapping only: it reuses plain+K's features and matches)")


if __name__ == "__main__":
    main()
