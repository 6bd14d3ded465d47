"""Benchmark: a walk read from ROS bags against the same walk read from its image folder.

    .venv/bin/python benchmarks/bench_bags.py [--sample samples/hololens-000] [--work /tmp/bench-bags] [--keep]

``samples/hololens-000`` (80 JPEG frames, K.txt, poses.txt) is written to a ROS 1 bag, a ROS 2 sqlite3 bag and a
ROS 2 MCAP bag with rosbags' writers: CompressedImage frames (the JPEG files' own bytes) stamped 10 Hz from
1700000000 s, a CameraInfo from K.txt, nav_msgs/Odometry of base_link in odom (the ground-truth camera poses
moved by a known camera mounting, at every frame stamp and half-way between) and that mounting in /tf_static.
Then

  folder: lmap build images/ --calibration K.txt --align-to poses.txt
  bags:   lmap build BAG --align-to-topic /odom              (no --calibration: the bag's CameraInfo)

and `lmap evaluate-map OUT --gt GT` for each (GT: poses.txt, renamed SEC.NANOSEC.jpg for the bags). Prints
registered frames (and whether they are the same frames), ATE, the alignment residual, seconds and each
build's peak RSS (ru_maxrss of the build process, from wait4). Asserts nothing; deterministic (seed 0).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.bagfiles import BagSpec, write_bag  # noqa: E402

LMAP = [sys.executable, "-m", "mapper.cli"]
START_NS = 1_700_000_000_000_000_000
PERIOD_NS = 100_000_000  # 10 Hz


def base_from_cam() -> np.ndarray:
    """A camera 0.2 m ahead of and 0.5 m above base_link, optical axes (z forward, x right, y down) on a robot's
    (x forward, y left, z up), pitched 5 degrees down."""
    optical = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)  # columns: camera x, y, z in base axes
    pitch = Rotation.from_euler("y", 5, degrees=True).as_matrix()
    matrix = np.eye(4)
    matrix[:3, :3] = pitch @ optical
    matrix[:3, 3] = [0.2, 0.0, 0.5]
    return matrix


def read_poses(path: Path) -> dict[str, np.ndarray]:
    poses = {}
    for line in path.read_text().splitlines():
        parts = line.split()
        if len(parts) == 17 and not line.startswith("#"):
            poses[parts[0]] = np.array([float(v) for v in parts[1:]]).reshape(4, 4)
    return poses


def stem(ns: int) -> str:
    return f"{ns // 1_000_000_000}.{ns % 1_000_000_000:09d}"


def odometry(stamps: list[int], world_from_cam: list[np.ndarray]) -> list[tuple[int, np.ndarray]]:
    """odom_from_base at every frame stamp and half-way between (slerp), so the reader interpolates."""
    mount_inv = np.linalg.inv(base_from_cam())
    bases = [pose @ mount_inv for pose in world_from_cam]
    out = []
    for i, (ns, base) in enumerate(zip(stamps, bases)):
        out.append((ns, base))
        if i + 1 < len(stamps):
            slerp = Slerp([0, 1], Rotation.from_matrix([base[:3, :3], bases[i + 1][:3, :3]]))
            mid = np.eye(4)
            mid[:3, :3] = slerp(0.5).as_matrix()
            mid[:3, 3] = (base[:3, 3] + bases[i + 1][:3, 3]) / 2
            out.append((ns + PERIOD_NS // 2, mid))
    return out


def run(cmd: list[str], log: Path) -> tuple[float, float]:
    """Run ``cmd``; (seconds, peak RSS in MB of that process and its children it waited for)."""
    started = time.perf_counter()
    with open(log, "w") as handle:
        process = subprocess.Popen(cmd, cwd=ROOT, stdout=handle, stderr=subprocess.STDOUT)
        _, status, usage = os.wait4(process.pid, 0)
    process.returncode = os.waitstatus_to_exitcode(status)
    if process.returncode:
        sys.exit(f"{' '.join(cmd)} failed ({process.returncode}); see {log}:\n{log.read_text()[-2000:]}")
    return time.perf_counter() - started, usage.ru_maxrss / 1024


def evaluate(out: Path, gt: Path) -> dict:
    text = subprocess.run(LMAP + ["evaluate-map", str(out), "--gt", str(gt), "--json"], cwd=ROOT, check=True,
                          capture_output=True, text=True).stdout
    return json.loads(text)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sample", type=Path, default=ROOT / "samples" / "hololens-000")
    parser.add_argument("--work", type=Path, default=None, help="work folder (default: a new temp folder)")
    parser.add_argument("--keep", action="store_true", help="keep the work folder")
    args = parser.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="bench-bags-"))
    if work.exists() and args.work:
        shutil.rmtree(work)
    work.mkdir(parents=True, exist_ok=True)

    images = args.sample / "images"
    gt_poses = read_poses(args.sample / "poses.txt")
    names = sorted(p.name for p in images.iterdir() if p.name in gt_poses)
    stamps = [START_NS + i * PERIOD_NS for i in range(len(names))]
    K = np.loadtxt(args.sample / "K.txt")
    import cv2

    height, width = cv2.imread(str(images / names[0])).shape[:2]
    bag_gt = work / "gt-bag.txt"  # poses.txt under the bag frames' names
    bag_gt.write_text("".join(f"{stem(ns)}.jpg " + " ".join(f"{v:.9g}" for v in gt_poses[n].ravel()) + "\n"
                              for n, ns in zip(names, stamps)))
    spec = dict(images=[(ns, (images / n).read_bytes()) for n, ns in zip(names, stamps)],
                topic="/camera/image_raw/compressed", compressed=True,
                camera_info={"K": K, "D": [0.0] * 5, "model": "plumb_bob", "width": width, "height": height},
                odometry=odometry(stamps, [gt_poses[n] for n in names]),
                tf_static=[("base_link", "camera_optical", base_from_cam())])
    bags = {"ros1": write_bag(work / "walk.bag", BagSpec(storage="ros1", **spec)),
            "sqlite3": write_bag(work / "walk-sqlite3", BagSpec(storage="sqlite3", **spec)),
            "mcap": write_bag(work / "walk-mcap", BagSpec(storage="mcap", **spec))}
    folder_bytes = sum((images / n).stat().st_size for n in names)
    print(f"{len(names)} frames {width}x{height} ({folder_bytes / 1e6:.1f} MB of JPEG) from {args.sample}")
    for kind, bag in bags.items():
        size = bag.stat().st_size if bag.is_file() else sum(f.stat().st_size for f in bag.iterdir())
        print(f"  {kind:8s} bag {bag.name}: {size / 1e6:.1f} MB")

    rows = {}
    out = work / "out-folder"
    seconds, rss = run(LMAP + ["build", str(images), "--calibration", str(args.sample / "K.txt"), "--align-to",
                               str(args.sample / "poses.txt"), "--seed", "0", "--quiet", "-o", str(out)],
                       work / "folder.log")
    rows["folder"] = (out, seconds, rss, evaluate(out, args.sample / "poses.txt"))
    for kind, bag in bags.items():
        out = work / f"out-{kind}"
        seconds, rss = run(LMAP + ["build", str(bag), "--align-to-topic", "/odom", "--seed", "0", "--quiet",
                                   "-o", str(out)], work / f"{kind}.log")
        rows[kind] = (out, seconds, rss, evaluate(out, bag_gt))

    to_folder_name = {f"{stem(ns)}.jpg": n for n, ns in zip(names, stamps)}
    folder_poses = read_poses(rows["folder"][0] / "keyframes.txt")
    folder_ate = rows["folder"][3]["ate_rmse_m"]
    print(f"\n{'input':8s} {'registered':>10s} {'same frames':>11s} {'ATE m':>8s} {'dATE mm':>8s} "
          f"{'max dcentre mm':>14s} {'align RMSE m':>12s} {'seconds':>8s} {'peak RSS MB':>11s}")
    cameras = []
    for kind, (out, seconds, rss, result) in rows.items():
        manifest = json.loads((out / "manifest.json").read_text())
        poses = {to_folder_name.get(n, n): pose for n, pose in read_poses(out / "keyframes.txt").items()}
        same = set(poses) == set(folder_poses)
        moved = max(np.linalg.norm(pose[:3, 3] - folder_poses[n][:3, 3]) for n, pose in poses.items()
                    if n in folder_poses)  # camera centres against the folder build's, metres
        camera = manifest["camera"]
        cameras.append(f"  {kind:8s} {camera['model']} {', '.join(f'{p:.4f}' for p in camera['params'])} "
                       f"from {camera['source']}")
        print(f"{kind:8s} {result['registered']:>5d}/{result['frames']:<4d} {str(same):>11s} "
              f"{result['ate_rmse_m']:8.4f} {1000 * (result['ate_rmse_m'] - folder_ate):8.4f} {1000 * moved:14.4f} "
              f"{manifest['alignment']['residual_rmse']:12.4f} {seconds:8.1f} {rss:11.0f}")
    print("cameras (COLMAP convention):\n" + "\n".join(cameras))
    print(f"\nwork folder: {work}" + ("" if args.keep or args.work else " (removed)"))
    if not (args.keep or args.work):
        shutil.rmtree(work)


if __name__ == "__main__":
    main()
