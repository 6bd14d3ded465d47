"""Benchmark: the walks' steps as Dask tasks (issue 16, "Must show"): wall time of ``lmap build A B`` for the two
hololens-000 walks ``--serial`` against the embedded cluster, and the cost of Dask itself on the 80-frame sample.

    .venv/bin/python benchmarks/bench_cluster.py --data ../shared/data --work /tmp/bench-cluster
    .venv/bin/python benchmarks/bench_cluster.py --part sample --work /tmp/bench-cluster --json c.json

Parts (``--part``, default both):

  walks   A = hololens-000 frames 00003..00150, B = 00150..00300 (``bench_walks.split_walks``: symlinks):
          ``lmap build A B --serial`` against ``lmap build A B`` (the embedded cluster, one worker per core);
  sample  samples/hololens-000 (80 frames): ``--serial`` against ``--workers 1`` (one worker holding every core,
          as the serial build does: what is left is Dask's own cost, its start, the workers' imports, the
          scheduling) and ``--workers 2`` (a worker per core; a lone walk has nothing to run beside it).

Every run is a cold subprocess (an empty ``XDG_CACHE_HOME``, ``--fresh``, ``--seed 0``, ``--quiet``). Figures per
run: wall and CPU seconds (user + system of the whole process tree: the local cluster's workers are its children,
``wait4``), registered frames, ATE (RMSE of camera centres after one Sim3) against poses.txt; then each cluster
run against its serial run: the wall-time ratio, the same registered frames, the largest camera-centre difference
after a Sim3 (metres, both aligned to poses.txt). Timings on a shared machine are only comparable within one run.
Prints; asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from benchmarks.bench_walks import run_one as walk_run  # noqa: E402
from benchmarks.bench_walks import split_walks  # noqa: E402

MARKER = ".bench-cluster"  # marks a work folder as this script's: only then are its old runs replaced


def runs(part: str, data: Path, work: Path, seed: int) -> list[tuple[str, list, Path, str | None]]:
    """(name, lmap arguments, ground truth, the serial run it is compared with) of each run of ``part``."""
    common = ["--seed", seed, "--quiet", "--fresh"]
    if part == "walks":
        hololens = data / "hololens-000"
        walks = split_walks(hololens, work / "walks")
        build = ["build", walks["A"], walks["B"], "--calibration", hololens / "K.txt", *common]
        truth = hololens / "poses.txt"
        return [("walks-serial", [*build, "--serial"], truth, None),
                ("walks-cluster", build, truth, "walks-serial")]
    sample = ROOT / "samples" / "hololens-000"
    build = ["build", sample / "images", "--calibration", sample / "K.txt", *common]
    truth = sample / "poses.txt"
    return [("sample-serial", [*build, "--serial"], truth, None),
            ("sample-workers1", [*build, "--workers", "1"], truth, "sample-serial"),
            ("sample-workers2", [*build, "--workers", "2"], truth, "sample-serial")]


def run_one(name: str, arguments: list, work: Path) -> dict:
    """bench_walks' cold subprocess run, into WORK/runs/NAME/out (the figures read it from ``out``)."""
    out = work / "runs" / name / "out"
    result = walk_run(name, [*arguments, "-o", out], work)
    result.update(seconds=round(result["seconds"], 2), cpu_seconds=round(result["cpu_seconds"], 2), out=str(out))
    return result


def centres(out: Path, truth_path: Path) -> dict[str, np.ndarray]:
    """Camera centres by bare frame name, Sim3-aligned onto the ground truth (metres)."""
    from mapper.poses import read_pose_file, umeyama

    poses, truth = read_pose_file(out / "keyframes.txt"), read_pose_file(truth_path)
    bare = {name.split("/", 1)[-1]: pose for name, pose in poses.items()}
    names = sorted(n for n in bare if n in truth)
    source = np.array([bare[n][:3, 3] for n in names])
    sim = umeyama(source, np.array([truth[n][:3, 3] for n in names]))
    return dict(zip(names, sim.apply(source)))


def figures(result: dict, truth_path: Path) -> None:
    if result["exit"] != 0:
        return
    manifest = json.loads((Path(result["out"]) / "manifest.json").read_text())
    truth = centres(Path(result["out"]), truth_path)
    from mapper.poses import read_pose_file

    gt = read_pose_file(truth_path)
    errors = [np.linalg.norm(c - gt[n][:3, 3]) for n, c in truth.items()]
    result.update(registered=manifest["counts"]["registered_frames"], frames=manifest["counts"]["frames"],
                  ate_m=round(float(np.sqrt(np.mean(np.square(errors)))), 4),
                  stage_seconds=manifest.get("seconds", {}),
                  step_seconds={f"{s['walk']}/{s['step']}" if s.get("walk") else s["step"]: s["seconds"]
                                for s in manifest.get("steps", [])})


def compare(result: dict, serial: dict, truth_path: Path) -> None:
    if result["exit"] != 0 or serial["exit"] != 0:
        return
    mine, theirs = centres(Path(result["out"]), truth_path), centres(Path(serial["out"]), truth_path)
    common = sorted(set(mine) & set(theirs))
    result["against_serial"] = {
        "wall_ratio": round(result["seconds"] / serial["seconds"], 3),
        "cpu_ratio": round(result["cpu_seconds"] / serial["cpu_seconds"], 3),
        "extra_wall_seconds": round(result["seconds"] - serial["seconds"], 2),
        "same_frames": sorted(mine) == sorted(theirs),
        "max_centre_difference_m": round(float(max(np.linalg.norm(mine[n] - theirs[n]) for n in common)), 4)}


def format_run(result: dict) -> str:
    if result["exit"] != 0:
        return f"{result['run']:<16} FAILED (exit {result['exit']}): {result.get('error')}"
    line = (f"{result['run']:<16} {result['seconds']:7.1f} s wall  {result['cpu_seconds']:7.1f} s CPU  "
            f"registered {result['registered']}/{result['frames']}  ATE {result['ate_m']:.3f} m")
    against = result.get("against_serial")
    if against:
        line += (f"\n{'':<16} against serial: wall x{against['wall_ratio']:.2f} ({against['extra_wall_seconds']:+.1f} s),"
                 f" CPU x{against['cpu_ratio']:.2f}, same frames {against['same_frames']}, "
                 f"largest centre difference {against['max_centre_difference_m'] * 100:.1f} cm")
    return line


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data", help="the shared data folder")
    parser.add_argument("--work", type=Path, required=True, help="this script's folder (walk links, runs)")
    parser.add_argument("--part", choices=("walks", "sample", "all"), default="all")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=None, help="write every figure here")
    args = parser.parse_args(argv)
    work = args.work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    if any(work.iterdir()) and not (work / MARKER).exists():
        raise SystemExit(f"--work {work} holds files this script did not write; give an empty or new folder")
    (work / MARKER).write_text("bench_cluster.py work folder: its runs/ are replaced by the next run\n")
    print(f"cores: {len(os.sched_getaffinity(0))}; load average before: {os.getloadavg()[0]:.2f}", flush=True)
    results = []
    for part in (("walks", "sample") if args.part == "all" else (args.part,)):
        done: dict[str, dict] = {}
        for name, arguments, truth, against in runs(part, args.data.resolve(), work, args.seed):
            result = run_one(name, arguments, work)
            figures(result, truth)
            if against:
                compare(result, done[against], truth)
            done[name] = result
            results.append(result)
            print(format_run(result), flush=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
