"""Benchmark of the live landmark detector on a real traversal (default: ../shared/data/hololens-000).

Frames are decoded once before timing (grey, as the detector reads them), so the figures are the marginal
throughput of the detector in one process: the full detector (FAST + LK + saliency + clustering + boxes) beside
FAST + LK alone (landmarks.tracker.PointTracker with the same options) on the same frames, and their ratio. Each
is run ``--repeat`` times after one warm-up pass; the median is reported. Also prints the box repeatability
(share of boxes in frame t overlapped by a box of frame t+1 with IoU >= 0.5) and, with ``--variants``, how each
ambiguity switch of docs/detector.md changes boxes per frame, repeatability and speed.

    .venv/bin/python benchmarks/bench_detect.py [TRAVERSAL] [--repeat 5] [--variants]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import cv2

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from landmarks.detector import LandmarkDetector  # noqa: E402
from landmarks.options import DetectorOptions  # noqa: E402
from landmarks.tracker import PointTracker  # noqa: E402
from mapper.detect import box_repeatability  # noqa: E402
from mapper.traversal import open_traversal  # noqa: E402

DEFAULT_TRAVERSAL = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "hololens-000" / "images"

VARIANTS = {
    "default": {},
    "fast_type=9_16 (OpenCV FAST-9)": {"fast_type": "9_16"},
    "lk_weights=log (numpy weighted LK)": {"lk_weights": "log"},
    "lk_refine_to_level0=False": {"lk_refine_to_level0": False},
    "saliency_scale_offset=0 (level 0 adds 0)": {"saliency_scale_offset": 0},
    "cluster_merge=False (literal sequential)": {"cluster_merge": False},
    "cluster_distance=centre": {"cluster_distance": "centre"},
    "inherit_track_ids=False": {"inherit_track_ids": False},
}


def time_runs(make, frames, repeat: int) -> tuple[float, list]:
    """Median seconds of ``repeat`` full passes (after one warm-up pass) and the last pass's outputs."""
    runner = make()
    for frame in frames[:10]:
        runner.process(frame)
    times, outputs = [], []
    for _ in range(repeat):
        runner = make()
        start = time.perf_counter()
        outputs = [runner.process(frame) for frame in frames]
        times.append(time.perf_counter() - start)
    return statistics.median(times), outputs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("traversal", nargs="?", default=str(DEFAULT_TRAVERSAL))
    parser.add_argument("--repeat", type=int, default=5, help="timed passes per figure (median reported)")
    parser.add_argument("--variants", action="store_true", help="also run each ambiguity switch once")
    args = parser.parse_args()

    traversal = open_traversal(args.traversal)
    frames = [traversal.read(frame, grayscale=True) for frame in traversal.frames]
    options = DetectorOptions()
    print(f"{traversal.source}: {len(frames)} frames, {traversal.width}x{traversal.height}, "
          f"OpenCV {cv2.__version__}, {cv2.getNumThreads()} OpenCV threads, median of {args.repeat} passes")

    detector_s, detections = time_runs(lambda: LandmarkDetector(options), frames, args.repeat)
    tracker_s, _ = time_runs(lambda: PointTracker(options), frames, args.repeat)
    repeated, compared = box_repeatability([d.boxes for d in detections])
    n = len(frames)
    print(f"detector (FAST+LK+saliency+clustering+boxes): {n / detector_s:7.1f} frames/s  ({1e3 * detector_s / n:.2f} ms/frame)")
    print(f"FAST+LK alone (PointTracker):                 {n / tracker_s:7.1f} frames/s  ({1e3 * tracker_s / n:.2f} ms/frame)")
    print(f"ratio detector / FAST+LK throughput:          {tracker_s / detector_s:7.3f}   "
          f"(saliency..boxes add {1e3 * (detector_s - tracker_s) / n:.2f} ms/frame)")
    print(f"boxes per frame: {sum(len(d.boxes) for d in detections) / n:.2f}, points per frame: "
          f"{sum(len(d.points) for d in detections) / n:.0f}")
    print(f"repeatability (IoU >= 0.5, frame t -> t+1): {100 * repeated / max(1, compared):.1f} % "
          f"({repeated} of {compared} boxes)")

    if args.variants:
        print("\nvariant                                      frames/s  boxes/frame  repeatability")
        for name, change in VARIANTS.items():
            seconds, outputs = time_runs(lambda change=change: LandmarkDetector(replace(options, **change)), frames, 1)
            rep, comp = box_repeatability([d.boxes for d in outputs])
            print(f"{name:<44} {n / seconds:8.1f}  {sum(len(d.boxes) for d in outputs) / n:11.2f}  "
                  f"{100 * rep / max(1, comp):12.1f} %")


if __name__ == "__main__":
    main()
