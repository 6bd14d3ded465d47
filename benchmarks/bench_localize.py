"""Benchmark: localization against the landmark map and against the full SfM point map, side by side.

    .venv/bin/python benchmarks/bench_localize.py --data ../shared/data [--work /tmp/bench-localize] [--reuse]

Protocols on hololens-000 (the issue's):
  mod5    map from the frames whose number is not a multiple of 5 (built with --align-to the ground truth),
          queries = the frames whose number is
  return  map from frames 3-150, queries 160-206 (the way back along the corridor, facing the other way)

For each protocol and method (landmarks | full, the plain baseline | full+guided, the baseline with guided
matching): recall at (0.05 m, 5 deg), (0.10, 5), (0.25, 5), (0.5, 10), median errors, gross errors,
failures, median ms per query (one core), and the two maps' sizes
(map.lmap against sparse/ + database.db). Prints figures; asserts nothing. Builds take minutes each; with
--reuse an existing build in --work is used again.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LMAP = [sys.executable, "-m", "mapper.cli"]


# (row name, --against, extra flags): the product, the plain point-map baseline, and that baseline with
# the guided matching the landmark map uses (to show what guided matching alone does to a point map).
METHODS = [("landmarks", "landmarks", []), ("full", "full", []), ("full+guided", "full", ["--guided"])]


def frame_number(name: str) -> int:
    return int(Path(name).stem)


PROTOCOLS = {
    "mod5": (lambda n: n % 5 != 0, lambda n: n % 5 == 0),
    "return": (lambda n: 3 <= n <= 150, lambda n: 160 <= n <= 206),
}


def link_frames(images: Path, folder: Path, keep) -> int:
    folder.mkdir(parents=True, exist_ok=True)
    count = 0
    for image in sorted(images.iterdir()):
        if keep(frame_number(image.name)):
            link = folder / image.name
            if not link.exists():
                link.symlink_to(image.resolve())
            count += 1
    return count


def folder_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) if path.is_dir() else path.stat().st_size


def lmap(*args) -> str:
    result = subprocess.run(LMAP + [str(a) for a in args], cwd=ROOT, capture_output=True, text=True)
    if result.returncode != 0:
        raise SystemExit(f"lmap {' '.join(map(str, args))} failed:\n{result.stderr[-3000:]}")
    return result.stdout


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    parser.add_argument("--work", type=Path, default=Path("/tmp/lmap-bench-localize"))
    parser.add_argument("--reuse", action="store_true", help="reuse finished builds in --work")
    parser.add_argument("--protocols", nargs="*", default=list(PROTOCOLS))
    args = parser.parse_args()
    root = args.data / "hololens-000"
    if not (root / "images").is_dir():
        print(f"skipped: {root} not found (the shared data)")
        return
    for protocol in args.protocols:
        map_keep, query_keep = PROTOCOLS[protocol]
        work = args.work / protocol
        n_map = link_frames(root / "images", work / "map_images", map_keep)
        n_queries = link_frames(root / "images", work / "queries", query_keep)
        out = work / "build"
        if not (args.reuse and (out / "manifest.json").is_file()):
            lmap("build", work / "map_images", "--calibration", root / "K.txt", "--align-to", root / "poses.txt",
                 "-o", out, "--quiet")
        manifest = json.loads((out / "manifest.json").read_text())
        print(f"\n[{protocol}] map from {n_map} frames ({manifest['counts']['registered_frames']} registered, "
              f"alignment residual {manifest['alignment']['residual_rmse']:.3f} m), {n_queries} queries")
        map_bytes = folder_bytes(out / "map.lmap")
        database = out / manifest.get("outputs", {}).get("database", "database.db")  # walks/LABEL/ (older: OUT/)
        full_bytes = folder_bytes(out / "sparse") + folder_bytes(database)
        print(f"  map sizes: landmark map {map_bytes / 1e6:.2f} MB, full point map (sparse + database) "
              f"{full_bytes / 1e6:.2f} MB, ratio {100 * map_bytes / full_bytes:.1f} %")
        rows = {}
        for method, against, extra in METHODS:
            results = work / f"results-{method}.jsonl"
            lmap("localize", out / "map.lmap", work / "queries", "-o", results, "--against", against, *extra,
                 "--quiet")
            rows[method] = json.loads(lmap("evaluate", results, "--gt", root / "poses.txt", "--json"))
        print(f"  {'method':<12} {'localized':>9} {'fail':>5} {'gross':>5} {'med m':>7} {'med deg':>7} "
              + " ".join(f"{k:>12}" for k in rows["full"]["recall"]) + f" {'ms':>6}")
        for method, r in rows.items():
            print(f"  {method:<12} {r['localized']:>9} {r['failures']:>5} {r['gross_errors']:>5} "
                  f"{r['median_translation_m']:>7.3f} {r['median_rotation_deg']:>7.2f} "
                  + " ".join(f"{100 * v:>11.1f}%" for v in r["recall"].values()) + f" {r['median_ms']:>6.0f}")
        key = "0.25m/5deg"
        print(f"  recall at {key}: landmarks {100 * rows['landmarks']['recall'][key]:.1f} % vs full "
              f"{100 * rows['full']['recall'][key]:.1f} % "
              f"({100 * (rows['landmarks']['recall'][key] - rows['full']['recall'][key]):+.1f} points) at "
              f"{100 * map_bytes / full_bytes:.1f} % of the size")


if __name__ == "__main__":
    main()
