"""Benchmark: starting a map on recordings that move straight ahead (issue 12, item 7), lmap against plain pycolmap.

    .venv/bin/python benchmarks/bench_init.py            # the two rendered corridors, kitti00 0:10 when present

Recordings:
  corridor          16 rendered frames (320x240) straight down a textured 2 m corridor, 5 cm apart
  blank corridor    the same with 80 % of its tiles plain grey (~170 SIFT features a frame)
  kitti00 0:10      the first 10 frames of ../shared/data/kitti00 (forward driving, 0.86 m apart)

For each, registered frames (largest model) and ATE (RMSE after Sim3):
  lmap, no fallback   mapper.sfm with its own initial-pair rule only (--no-init-fallback; lmap before issue 12)
  lmap                mapper.sfm as `lmap build` runs it (the fallback on)
  plain on lmap's db  pycolmap.incremental_mapping with its defaults on lmap's features and verified matches
  plain               pycolmap called as a user first calls it: extract_features, match_sequential and
                      incremental_mapping, all with defaults, known calibration (intrinsics refined, as by default)

Prints figures; asserts nothing.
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
from mapper.traversal import FrameRange, TraversalOptions, open_traversal  # noqa: E402
from tests.test_failed_build import render_corridor  # noqa: E402


def figures(model: pycolmap.Reconstruction | None, truth: dict[str, np.ndarray]) -> str:
    if model is None or model.num_reg_images() == 0:
        return "   0 frames"
    poses = sfm.world_from_cam_poses(model)
    ate = trajectory_error(poses, truth).rmse if len(poses) >= 3 else float("nan")
    return f"{model.num_reg_images():>4} frames, ATE {ate:.3f} m"


def largest(models: dict) -> pycolmap.Reconstruction | None:
    return max(models.values(), key=lambda m: m.num_reg_images(), default=None)


def run_lmap(traversal, camera, work: Path, log: Path, fallback: bool):
    options = sfm.SfmOptions(init_fallback=fallback)
    database = work / "lmap.db"
    if not database.exists():
        sfm.extract_features(database, traversal, camera, options, log, progress=False)
        sfm.match_walk(database, traversal.names(), options, work / "lmap-work", log, progress=False)
    try:
        model, _ = sfm.reconstruct_walk(database, traversal, camera, work / f"lmap-{fallback}", options, log,
                                        progress=False)
    except sfm.ReconstructionError:
        model = None
    return model, database


def run_plain(images: Path, names: list[str], camera, work: Path, log: Path, database: Path | None = None):
    if database is None:
        database = work / "plain.db"
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = camera.model
        reader.camera_params = camera.colmap_params_text()
        with native_log_to(log):
            pycolmap.extract_features(database, images, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                                      reader_options=reader)
            pycolmap.match_sequential(database)
    else:
        shutil.copy(database, work / "copy.db")
        database = work / "copy.db"
    out = work / f"plain-{database.stem}"
    out.mkdir()
    options = pycolmap.IncrementalPipelineOptions()
    options.random_seed = 0
    with native_log_to(log):
        return largest(pycolmap.incremental_mapping(database, images, out, options))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench-init-"))
    log = work / "pycolmap.log"
    try:
        recordings = []
        for label, blank in (("corridor", 0.0), ("blank corridor", 0.8)):
            root = render_corridor(work / label.replace(" ", "-"), blank)
            recordings.append((label, root / "images", root / "K.txt", read_pose_file(root / "poses.txt"), None))
        kitti = args.data / "kitti00"
        if (kitti / "images").is_dir():
            recordings.append(("kitti00 0:10", kitti / "images", kitti / "K.txt", read_pose_file(kitti / "poses.txt"),
                               FrameRange.parse("0:10")))
        else:
            print(f"kitti00 skipped: {kitti} not found (the shared data)")
        for label, images, calibration, truth, frames in recordings:
            traversal = open_traversal(images, TraversalOptions(frames=frames or FrameRange()),
                                       frames_dir=work / "frames")
            camera = load_calibration(calibration, traversal.width, traversal.height)
            folder = work / f"run-{label.replace(' ', '-')}"
            folder.mkdir()
            start = time.perf_counter()
            strict, database = run_lmap(traversal, camera, folder, log, fallback=False)
            fallback, _ = run_lmap(traversal, camera, folder, log, fallback=True)
            on_db = run_plain(traversal.image_dir, traversal.names(), camera, folder, log, database)
            plain = run_plain(traversal.image_dir, traversal.names(), camera, folder, log)
            print(f"{label} ({len(traversal.names())} frames, {time.perf_counter() - start:.0f} s):\n"
                  f"  lmap, no fallback   {figures(strict, truth)}\n"
                  f"  lmap                {figures(fallback, truth)}\n"
                  f"  plain on lmap's db  {figures(on_db, truth)}\n"
                  f"  plain               {figures(plain, truth)}", flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
