"""Benchmark of live localization (issue 18): sequences and single images, on one core, and the landmark checks' worth.

    .venv/bin/python benchmarks/bench_localize.py --data ../shared/data [--work /tmp/lmap-bench-localize] [--reuse]
        [--protocols return mod5 kitti] [--recheck N] [--global-retry-every N] [--core 0] [--json results.json]

Builds (`lmap build ... --align-to` the ground truth, both cores, minutes each; with --reuse a finished build in
--work is used again) come first; then the process pins itself to one core (--core, os.sched_setaffinity) with one
OpenMP / BLAS / OpenCV thread, and every localization runs in it through the Python API, each map read once.

Protocols:
  return  hololens-000: map from frames 3-150, queries 160-206 (the way back along the corridor, facing the other way)
  mod5    hololens-000: map from the frames whose number is not a multiple of 5, queries = those that are
  kitti   kitti00: the same split as mod5 (validation: no default was chosen on it)

Per protocol, one table of the methods: `sequence` (Localizer.track on the queries in recording order, global
localization every --recheck frames; return and kitti), `single` (Localizer.localize on each query alone, the
landmark map's defaults). On the command line (WORK/PROTOCOL/ holds build/ and queries/):
    taskset -c 0 lmap localize WORK/return/build/map.lmap WORK/return/queries --sequence [--recheck N] -o seq.jsonl
    taskset -c 0 lmap localize WORK/return/build/map.lmap WORK/return/queries -o single.jsonl
    lmap evaluate seq.jsonl --gt ../shared/data/hololens-000/poses.txt Columns: localized, within (0.25 m, 5 deg) (count and share of all queries), gross errors
(localized but off by > 0.5 m or > 10 deg, mapper.evaluate.GROSS_ERROR), median errors, median and p90 ms per
frame (time_ms: from the decoded image to the result), and for a sequence how many frames were `global` and
`tracked` (the results' `method`).

Then the ablation (issue 18, deliverable 5), on the same queries, each check added in turn (cumulative):
  point map            Localizer.from_full_model: every SfM point, accepted on PnP inliers alone, no guided matching
  + guided matching    the same with guided matching (guided_radius_px 8)
  landmark points      the landmark map's points and its recognition (votes, min_votes, max_candidate_landmarks),
                       with none of the four checks below (min_landmarks 0, height_check off, box_vote_weight 1);
                       the test that seen landmarks lie in front of the camera has no option and stays on
  + >= 2 landmarks     min_landmarks 2, a lone landmark never enough (single_landmark_min_inliers 10**9)
  + lone-landmark rule one landmark with >= single_landmark_min_inliers inliers, seen from <= lone_landmark_max_range
                       x the farthest keyframe that saw it, is enough (the defaults: 20, 1.25; 1.5 once the height
                       check is on, lone_landmark_max_range_height_checked)
  + height check       the camera's height above the map's ground among the keyframes' (height_check)
  + patch test         matches in a detector box whose patch passes the paper's patch test count box_vote_weight (2)
                       = the landmark map's defaults (the `single` row above)

--json PATH writes every figure (and the gross errors and failures by query). Prints figures; asserts nothing.
"""

from __future__ import annotations

import os

# One thread for every native library, set before numpy, OpenCV and pycolmap are imported (their pools are made
# then; only when run, not when a test imports the helpers). The builds run as child processes with the caller's
# own environment and both cores.
BUILD_ENVIRONMENT = dict(os.environ)
if __name__ == "__main__":
    for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[_variable] = "1"

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from export.files import write_text_atomic  # noqa: E402
LMAP = [sys.executable, "-m", "mapper.cli"]
WITHIN = "0.25m/5deg"  # the recall threshold (a key of mapper.evaluate's recall)
LOOSE = "0.5m/10deg"  # the loosest (kitti00's maps are aligned to its ground truth within ~0.5 m)


def frame_number(name: str) -> int:
    return int(Path(name).stem)


@dataclasses.dataclass(frozen=True)
class Protocol:
    dataset: str  # folder under --data: images/, K.txt, poses.txt
    map_frame: object  # frame number -> in the map
    query_frame: object  # frame number -> a query
    sequence: bool  # its queries are consecutive frames: run the sequence mode on them


PROTOCOLS = {
    "return": Protocol("hololens-000", lambda n: 3 <= n <= 150, lambda n: 160 <= n <= 206, True),
    "mod5": Protocol("hololens-000", lambda n: n % 5 != 0, lambda n: n % 5 == 0, False),
    "kitti": Protocol("kitti00", lambda n: n % 5 != 0, lambda n: n % 5 == 0, True),
}

NEVER = 10**9  # an inlier count no lone landmark reaches: the lone-landmark rule off

# (row, map, LocalizeOptions fields changed from the defaults): cumulative, the last row is the defaults.
ABLATION = [
    ("point map", "full", dict(guided_radius_px=0.0)),
    ("+ guided matching", "full", {}),
    ("landmark points", "landmarks", dict(min_landmarks=0, height_check=False, box_vote_weight=1.0)),
    ("+ >= 2 landmarks", "landmarks", dict(single_landmark_min_inliers=NEVER, height_check=False, box_vote_weight=1.0)),
    ("+ lone-landmark rule", "landmarks", dict(height_check=False, box_vote_weight=1.0)),
    ("+ height check", "landmarks", dict(box_vote_weight=1.0)),
    ("+ patch test", "landmarks", {}),
]


def split_frames(names: list[str], protocol: Protocol) -> tuple[list[str], list[str]]:
    """(map frames, query frames) of a dataset's image names, in name order."""
    names = sorted(names)
    return ([n for n in names if protocol.map_frame(frame_number(n))],
            [n for n in names if protocol.query_frame(frame_number(n))])


def link_frames(images: Path, folder: Path, names: list[str]) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for name in names:
        link = folder / name
        if not link.exists():
            link.symlink_to((images / name).resolve())


def p90(values) -> float:
    """The 90th percentile (numpy's linear interpolation); nan for no values."""
    values = [float(v) for v in values]
    return float(np.percentile(values, 90)) if values else float("nan")


def format_table(headers: list[str], rows: list[list]) -> str:
    """A plain text table: the first column left-aligned, the others right-aligned, floats as given (strings)."""
    cells = [[str(c) for c in headers]] + [[str(c) for c in row] for row in rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(headers))]

    def line(row: list[str]) -> str:
        return "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths))).rstrip()

    return "\n".join([line(cells[0]), line(["-" * w for w in widths])] + [line(row) for row in cells[1:]])


def folder_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) if path.is_dir() else path.stat().st_size


def build(root: Path, images: Path, out: Path, reuse: bool) -> float:
    """``lmap build`` on both cores (the caller's environment and CPU set); its seconds (0 when reused)."""
    if reuse and (out / "manifest.json").is_file():
        return 0.0
    cpus = set(range(os.cpu_count() or 1))
    start = time.perf_counter()
    result = subprocess.run(LMAP + ["build", str(images), "--calibration", str(root / "K.txt"), "--align-to",
                                    str(root / "poses.txt"), "-o", str(out), "--quiet"],
                            cwd=ROOT, capture_output=True, text=True, env=BUILD_ENVIRONMENT,
                            preexec_fn=lambda: os.sched_setaffinity(0, cpus))
    if result.returncode != 0:
        raise SystemExit(f"lmap build {images} -o {out} failed:\n{result.stderr[-3000:]}")
    return time.perf_counter() - start


def localize_each(step, queries: list) -> tuple[list, list[float]]:
    """``step(image, name)`` on every query in order: the results and each one's CPU ms (process time: what a frame
    costs on one core whatever else the machine runs; its time_ms is the wall clock)."""
    import cv2

    results, cpu_ms = [], []
    for name, path in queries:
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise SystemExit(f"cannot read the query {path}")
        start = time.process_time()
        results.append(step(image, name))
        cpu_ms.append(1000.0 * (time.process_time() - start))
    return results, cpu_ms


def summarise(results: list, cpu_ms: list[float], results_path: Path, ground_truth: Path) -> dict:
    """mapper.evaluate's figures of one run, plus within (0.25 m, 5 deg) as a count, p90 ms, median and p90 CPU ms,
    the frames by method and the gross errors and failures by query."""
    from mapper.evaluate import GROSS_ERROR, evaluate_localization, rotation_error_deg
    from mapper.poses import read_pose_file

    records = [r.to_record() for r in results]
    results_path.write_text("".join(json.dumps(r) + "\n" for r in records))
    figures = evaluate_localization(results_path, ground_truth).to_dict()
    truth = read_pose_file(ground_truth)
    gross, failures = [], []
    for record in records:
        if not record["localized"]:
            failures.append({"image": record["image"], "method": record.get("method"), "reason": record["reason"]})
            continue
        pose = np.array(record["world_from_cam"]).reshape(4, 4)
        t_err = float(np.linalg.norm(pose[:3, 3] - truth[record["image"]][:3, 3]))
        r_err = rotation_error_deg(pose, truth[record["image"]])
        if t_err > GROSS_ERROR[0] or r_err > GROSS_ERROR[1]:
            gross.append({"image": record["image"], "method": record.get("method"), "error_m": round(t_err, 3),
                          "error_deg": round(r_err, 2)})
    methods: dict[str, int] = {}
    dropped: dict[str, int] = {}  # why tracking was dropped (a sequence's tracking_lost, up to its first figure)
    for record in records:
        if "method" in record:
            methods[str(record["method"])] = methods.get(str(record["method"]), 0) + 1
        if record.get("tracking_lost"):
            why = str(record["tracking_lost"]).split("(")[0].strip()
            dropped[why] = dropped.get(why, 0) + 1
    times = [r["time_ms"] for r in records if r.get("time_ms") is not None]
    figures.update(within=round(figures["recall"][WITHIN] * figures["queries"]), p90_ms=p90(times),
                   median_cpu_ms=float(np.median(cpu_ms)), p90_cpu_ms=p90(cpu_ms), methods=methods, tracking_dropped=dropped, gross=gross, failure_list=failures)
    return figures


def method_rows(runs: dict[str, dict]) -> list[list]:
    rows = []
    for method, s in runs.items():
        rows.append([method, s["queries"], s["localized"], f"{s['within']} ({100 * s['recall'][WITHIN]:.1f} %)",
                     f"{100 * s['recall'][LOOSE]:.1f} %", s["gross_errors"], f"{s['median_translation_m']:.3f}", f"{s['median_rotation_deg']:.2f}",
                     f"{s['median_ms']:.0f}", f"{s['p90_ms']:.0f}", f"{s['median_cpu_ms']:.0f}",
                     f"{s['p90_cpu_ms']:.0f}", s["methods"].get("global", "-"),
                     s["methods"].get("tracked", "-")])
    return rows


# ms: wall clock per frame (the results' time_ms); cpu: its process time (the same on an idle machine)
METHOD_HEADERS = ["method", "queries", "localized", f"within {WITHIN}", LOOSE, "gross", "med m", "med deg", "med ms",
                  "p90 ms", "med cpu", "p90 cpu", "global", "tracked"]
ABLATION_HEADERS = ["configuration", "localized", f"within {WITHIN}", "gross", "med ms", "p90 ms", "med cpu",
                    "p90 cpu"]


def ablation_rows(ablation: list[dict]) -> list[list]:
    return [[a["configuration"], a["localized"], f"{a['within']} ({100 * a['recall'][WITHIN]:.1f} %)",
             a["gross_errors"], f"{a['median_ms']:.0f}", f"{a['p90_ms']:.0f}", f"{a['median_cpu_ms']:.0f}",
             f"{a['p90_cpu_ms']:.0f}"] for a in ablation]


def read_queries(folder: Path) -> list:
    from mapper.localize import query_images

    return query_images([str(folder)], folder.parent / "decoded")


def run_sequence(localizer, queries: list, recheck: int | None,
                 global_retry_every: int = 1) -> tuple[list, list[float], int]:
    """The queries as one stream in recording order (`lmap localize --sequence`: Localizer.track): the results, CPU
    ms and the recheck interval used. ``global_retry_every``: SequenceOptions' (the single-image path on every N-th
    frame only while lost)."""
    from mapper.sequence import SequenceOptions

    options = SequenceOptions(global_retry_every=global_retry_every) if recheck is None else \
        SequenceOptions(recheck=recheck, global_retry_every=global_retry_every)
    localizer.start_sequence(options)
    return (*localize_each(localizer.track, queries), options.recheck)


def run_protocol(name: str, protocol: Protocol, args, work: Path, out: Path) -> dict:
    from export.topomap import read_map
    from mapper.localize import Localizer, LocalizeOptions

    root = args.data / protocol.dataset
    manifest = json.loads((out / "manifest.json").read_text())
    queries = read_queries(work / "queries")
    ground_truth = root / "poses.txt"
    map_bytes = folder_bytes(out / "map.lmap")
    database = out / manifest.get("outputs", {}).get("database", "database.db")
    full_bytes = folder_bytes(out / "sparse") + folder_bytes(database)
    report = {"dataset": protocol.dataset, "map_frames": len(manifest["input"]["frame_names"]),
              "registered": manifest["counts"]["registered_frames"],
              "alignment_residual_m": manifest["alignment"]["residual_rmse"], "queries": len(queries),
              "map_bytes": map_bytes, "full_bytes": full_bytes, "methods": {}, "ablation": []}
    print(f"\n[{name}] {protocol.dataset}: map from {report['map_frames']} frames ({report['registered']} registered, "
          f"alignment residual {report['alignment_residual_m']:.3f} m), {len(queries)} queries; map.lmap "
          f"{map_bytes / 1e6:.2f} MB, sparse + database {full_bytes / 1e6:.2f} MB", flush=True)
    landmark_map = read_map(out / "map.lmap")
    for configuration, against, changes in (ABLATION[-1:] if args.no_ablation else ABLATION):
        options = LocalizeOptions(**changes)
        start = time.perf_counter()
        localizer = (Localizer.from_full_model(out, options) if against == "full"
                     else Localizer.from_landmark_map(landmark_map, options))
        results, cpu_ms = localize_each(localizer.localize, queries)
        slug = configuration.strip("+ ").replace(" ", "-").replace(">=", "ge")
        summary = summarise(results, cpu_ms, work / f"results-ablation-{slug}.jsonl", ground_truth)
        summary.update(configuration=configuration, map=against, options=changes,
                       seconds=round(time.perf_counter() - start, 1))
        report["ablation"].append(summary)
        print(f"  {configuration}: {summary['localized']}/{summary['queries']} localized, within {summary['within']}, "
              f"gross {summary['gross_errors']} ({summary['seconds']:.0f} s)", flush=True)
    report["methods"]["single"] = report["ablation"][-1]  # the landmark map's defaults
    if protocol.sequence and not args.no_sequence:
        localizer = Localizer.from_landmark_map(landmark_map, LocalizeOptions())
        start = time.perf_counter()
        results, cpu_ms, recheck = run_sequence(localizer, queries, args.recheck, args.global_retry_every)
        summary = summarise(results, cpu_ms, work / "results-sequence.jsonl", ground_truth)
        summary.update(recheck=recheck, global_retry_every=args.global_retry_every,
                       seconds=round(time.perf_counter() - start, 1))
        report["methods"] = {"sequence": summary, **report["methods"]}
        print(f"  sequence (recheck {recheck}): {summary['localized']}/{summary['queries']} localized, within "
              f"{summary['within']}, gross {summary['gross_errors']}, frames by method {summary['methods']}, "
              f"tracking dropped {summary['tracking_dropped']} ({summary['seconds']:.0f} s)", flush=True)
    runs = report["methods"]
    print(f"\n[{name}] methods (one core)\n" + format_table(METHOD_HEADERS, method_rows(runs)))
    print(f"\n[{name}] ablation, each check added in turn\n" + format_table(ABLATION_HEADERS,
                                                                          ablation_rows(report["ablation"])))
    labelled = list(runs.items()) + [(a["configuration"], a) for a in report["ablation"][:-1]]
    for method, s in labelled:
        for gross in s["gross"]:
            print(f"  gross error ({method}): {gross['image']} off by {gross['error_m']} m, {gross['error_deg']} deg")
    return report


# Issue 18's "Must show": (protocol, method, least share within (0.25 m, 5 deg), most median ms per frame).
TARGETS = [("return", "sequence", 0.70, 30.0), ("mod5", "single", 0.98, 60.0)]


def target_lines(protocols: dict) -> list[str]:
    """Each of the issue's targets against the figures: recall, zero gross errors, median ms (wall and CPU)."""
    lines = []
    for protocol, method, recall, ms in TARGETS:
        s = protocols.get(protocol, {}).get("methods", {}).get(method)
        if s is None:
            lines.append(f"{protocol} {method}: not measured")
            continue
        got = s["recall"][WITHIN]
        lines.append(f"{protocol} {method}: within {100 * got:.1f} % (>= {100 * recall:.0f} %: "
                     f"{'yes' if got >= recall else 'no'}), gross {s['gross_errors']} (0: "
                     f"{'yes' if s['gross_errors'] == 0 else 'no'}), median {s['median_ms']:.0f} ms wall / "
                     f"{s['median_cpu_ms']:.0f} ms CPU (<= {ms:.0f}: {'yes' if s['median_ms'] <= ms else 'no'} / "
                     f"{'yes' if s['median_cpu_ms'] <= ms else 'no'}), p90 {s['p90_ms']:.0f} / {s['p90_cpu_ms']:.0f} ms")
    return lines


def code_version() -> str | None:
    """The checkout's commit, "+dirty" when its tracked files have uncommitted edits (None: not a git checkout)."""
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                                check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None
    return commit + ("+dirty" if dirty else "")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    parser.add_argument("--work", type=Path, default=Path("/tmp/lmap-bench-localize"))
    parser.add_argument("--reuse", action="store_true", help="reuse finished builds in --work")
    parser.add_argument("--protocols", nargs="*", default=list(PROTOCOLS), choices=list(PROTOCOLS))
    parser.add_argument("--recheck", type=int, default=None,
                        help="sequence mode: global localization every N frames (default: the localizer's)")
    parser.add_argument("--global-retry-every", type=int, default=1,
                        help="sequence mode: while lost, global localization on every N-th frame only (default 1: "
                             "every frame)")
    parser.add_argument("--no-sequence", action="store_true", help="single images only")
    parser.add_argument("--no-ablation", action="store_true", help="only the defaults of the ablation (single)")
    parser.add_argument("--core", type=int, default=0, help="the one core the localization runs on")
    parser.add_argument("--json", type=Path, default=None, help="write every figure to this JSON file")
    args = parser.parse_args()
    if args.global_retry_every < 1:
        parser.error("--global-retry-every must be 1 (every frame) or more")
    started = time.perf_counter()
    load_before = os.getloadavg()
    prepared = {}
    for name in args.protocols:
        protocol = PROTOCOLS[name]
        root = args.data / protocol.dataset
        if not (root / "images").is_dir():
            print(f"[{name}] skipped: {root} not found (the shared data)")
            continue
        map_names, query_names = split_frames([p.name for p in (root / "images").iterdir()], protocol)
        work = args.work / name
        link_frames(root / "images", work / "map_images", map_names)
        link_frames(root / "images", work / "queries", query_names)
        seconds = build(root, work / "map_images", work / "build", args.reuse)
        print(f"[{name}] build: {'reused' if not seconds else f'{seconds:.0f} s'} ({work / 'build'})", flush=True)
        prepared[name] = (protocol, work)

    import cv2

    os.sched_setaffinity(0, {args.core})
    cv2.setNumThreads(1)
    print(f"\ncode {code_version() or 'not a git checkout'}; localization on core {sorted(os.sched_getaffinity(0))}, cv2 threads {cv2.getNumThreads()}, "
          f"OMP_NUM_THREADS={os.environ['OMP_NUM_THREADS']}; load average before "
          + " ".join(f"{v:.2f}" for v in load_before), flush=True)
    report = {"command": [sys.executable] + sys.argv, "code": code_version(), "core": args.core, "recheck": args.recheck,
              "load_average_before": load_before, "protocols": {}}
    for name, (protocol, work) in prepared.items():
        report["protocols"][name] = run_protocol(name, protocol, args, work, work / "build")
    print("\nissue 18 targets\n" + "\n".join(f"  {line}" for line in target_lines(report["protocols"])))
    report["load_average_after"] = os.getloadavg()
    report["seconds"] = round(time.perf_counter() - started, 1)
    print(f"\ntotal {report['seconds']:.0f} s; load average after "
          + " ".join(f"{v:.2f}" for v in report["load_average_after"]))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(args.json, json.dumps(report, indent=1, default=float))
        print(f"figures: {args.json}")


if __name__ == "__main__":
    main()
