"""Benchmark: many walks, one site map (issue 14, "Must show"): hololens-000 split into two walks, built together in
both orders, built as one walk then extended with the other, and a site of two walks from different cameras.

    .venv/bin/python benchmarks/bench_walks.py --data ../shared/data --work /tmp/bench-walks
    .venv/bin/python benchmarks/bench_walks.py --data ../shared/data --work /tmp/bench-walks --runs ab,ba --json w.json

Walks: ``A`` = hololens-000 frames 00003..00150 (148 frames), ``B`` = frames 00150..00300 (149 frames; the recording
has gaps at 237 and 272), symlinks of the real files in ``WORK/walks/A`` and ``WORK/walks/B`` (00150.jpg is in both:
the same physical pose, and poses.txt names it once). ``WORK/site.yaml``: the whole hololens-000 walk and kitti00,
each with its own K.txt (two cameras: 540x360 and 1241x376).

Runs (``--runs``, in this order; each a cold subprocess with an empty ``XDG_CACHE_HOME`` and ``--fresh`` builds):

  ab      ``lmap build A B -o OUT --calibration hololens-000/K.txt``
  ba      ``lmap build B A ...`` (the result must not depend on the order)
  a       ``lmap build A ...``
  extend  ``lmap extend OUT_a B -o OUT_extend --calibration hololens-000/K.txt`` (needs ``a``; OUT_a's seed)
  b       ``lmap build B ...`` alone: the extend's time against it
  site    ``lmap build --site WORK/site.yaml -o OUT`` (hololens-000 + kitti00: two components expected)

Figures per run: wall and CPU seconds (CPU: user + system of the child's tree, ``wait4``), the manifest's walks
(label, frames, registered, component, joined, reason), the components and the frames of each, ATE (RMSE of the
camera centres after one Sim3, ``mapper.poses.umeyama``) of every walk of one recording against its poses.txt (the
walk labels stripped: A/00150.jpg and B/00150.jpg are both poses.txt's 00150.jpg), also per component when the
recording's walks are in several, and the landmarks with views from two walks or more (``export.topomap.MapReader``:
each view's keyframe name carries its walk's ``LABEL/``), two of them shown. Then the extend's wall time against
``b``'s, and ``ab`` against ``ba`` (the same frames, keyframes.txt byte for byte, the largest camera-centre
difference). ``--json FILE`` keeps every figure. Timings are only comparable within one run. Prints; asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

SPLIT = {"A": (3, 150), "B": (150, 300)}  # walk label -> first and last frame number (inclusive) of hololens-000
RUNS = ("ab", "ba", "a", "extend", "b", "site")
MARKER = ".bench-walks"  # marks a work folder as this script's: only then are its old runs replaced


# ---------------------------------------------------------------- preparation

def split_walks(hololens: Path, walks_dir: Path) -> dict[str, Path]:
    """``walks_dir/A`` and ``walks_dir/B``: symlinks of hololens-000's frames (numbered file names) in each range.
    A folder already holding exactly those links is kept; anything else in it is refused."""
    images = hololens / "images"
    frames = sorted(p for p in images.iterdir() if p.suffix.lower() in (".jpg", ".png") and p.stem.isdigit())
    if not frames:
        raise SystemExit(f"{images}: no numbered frames (00003.jpg ...); is --data the shared data folder?")
    folders = {}
    for label, (first, last) in SPLIT.items():
        folder = walks_dir / label
        folder.mkdir(parents=True, exist_ok=True)
        wanted = {p.name: p.resolve() for p in frames if first <= int(p.stem) <= last}
        for entry in folder.iterdir():
            if entry.name not in wanted or not entry.is_symlink():
                raise SystemExit(f"{entry}: not one of walk {label}'s links; give another --work folder")
        for name, target in wanted.items():
            link = folder / name
            if link.is_symlink() and Path(os.readlink(link)) == target:
                continue
            if link.is_symlink():
                link.unlink()
            link.symlink_to(target)
        folders[label] = folder
    return folders


def write_site_file(path: Path, data: Path) -> Path:
    """The two-camera site: the whole hololens-000 walk and kitti00, each with its own calibration."""
    text = ("# bench_walks.py: two walks, two cameras (docs/site-file.md)\n"
            "walks:\n"
            f"  - path: {json.dumps(str((data / 'hololens-000' / 'images').resolve()))}\n"
            "    label: hololens-000\n"
            f"    calibration: {json.dumps(str((data / 'hololens-000' / 'K.txt').resolve()))}\n"
            f"  - path: {json.dumps(str((data / 'kitti00' / 'images').resolve()))}\n"
            "    label: kitti00\n"
            f"    calibration: {json.dumps(str((data / 'kitti00' / 'K.txt').resolve()))}\n")
    path.write_text(text, encoding="utf-8")
    return path


def prepare(data: Path, work: Path) -> dict:
    """The walks, the site file and the ground truth of every walk label; ``work`` marked as this script's."""
    work.mkdir(parents=True, exist_ok=True)
    if any(work.iterdir()) and not (work / MARKER).exists():
        raise SystemExit(f"--work {work} holds files this script did not write; give an empty or new folder")
    (work / MARKER).write_text("bench_walks.py work folder: its runs/ are replaced by the next run\n")
    hololens = data / "hololens-000"
    folders = split_walks(hololens, work / "walks")
    site = write_site_file(work / "site.yaml", data)
    truth = {"A": hololens / "poses.txt", "B": hololens / "poses.txt", "hololens-000": hololens / "poses.txt",
             "kitti00": data / "kitti00" / "poses.txt"}
    return {"walks": folders, "site": site, "calibration": hololens / "K.txt", "truth": truth}


def commands(prepared: dict, work: Path, seed: int) -> dict[str, list]:
    """Each run's lmap arguments (after ``lmap``)."""
    out = {name: work / "runs" / name / "out" for name in RUNS}
    a, b = prepared["walks"]["A"], prepared["walks"]["B"]
    common = ["--calibration", prepared["calibration"], "--seed", seed, "--quiet"]
    return {
        "ab": ["build", a, b, "-o", out["ab"], *common, "--fresh"],
        "ba": ["build", b, a, "-o", out["ba"], *common, "--fresh"],
        "a": ["build", a, "-o", out["a"], *common, "--fresh"],
        # extend takes OUT's seed and options; --fresh: nothing of an earlier NEW_OUT (OUT's walks still reused)
        "extend": ["extend", out["a"], b, "-o", out["extend"], "--calibration", prepared["calibration"], "--quiet",
                   "--fresh"],
        "b": ["build", b, "-o", out["b"], *common, "--fresh"],
        "site": ["build", "--site", prepared["site"], "-o", out["site"], "--seed", seed, "--quiet", "--fresh"],
    }


# ---------------------------------------------------------------- reading a finished run

def manifest_walks(manifest: dict) -> list[dict]:
    """The manifest's ``walks``: a list with per walk label, frames, registered, component, joined, reason (a
    one-walk build of before issue 14 kept a mapping label -> entry: read as a list of one)."""
    walks = manifest.get("walks")
    if isinstance(walks, dict):
        walks = [{"label": label, **entry} for label, entry in walks.items() if isinstance(entry, dict)]
    if not isinstance(walks, list):
        return []
    keys = ("label", "frames", "registered", "component", "joined", "reason")
    return [{key: walk.get(key) for key in keys} for walk in walks if isinstance(walk, dict)]


def components(walks: list[dict]) -> dict[str, dict]:
    """component id -> its walks and registered frames."""
    found: dict[str, dict] = {}
    for walk in walks:
        entry = found.setdefault(str(walk["component"]), {"walks": [], "frames": 0})
        entry["walks"].append(walk["label"])
        entry["frames"] += int(walk["registered"] or 0)
    return found


def walk_of(name: str, labels: set[str]) -> tuple[str | None, str]:
    """(label, bare name) of a keyframe name; (None, name) in a one-walk build (bare names)."""
    from mapper.walks import split_site_name

    return split_site_name(name, labels) if len(labels) > 1 else (next(iter(labels), None), name)


def trajectory_errors(keyframes: dict[str, np.ndarray], walks: list[dict], truth_files: dict[str, Path]) -> dict:
    """Per ground-truth file (one recording), the ATE of all its walks' frames after one Sim3, and per component."""
    from mapper.poses import read_pose_file, umeyama

    labels = {w["label"] for w in walks}
    component_of = {w["label"]: str(w["component"]) for w in walks}
    by_truth: dict[Path, list[tuple[str, str, str]]] = defaultdict(list)  # truth -> (name, bare, label)
    for name in keyframes:
        label, bare = walk_of(name, labels)
        if label in truth_files:
            by_truth[truth_files[label]].append((name, bare, label))
    result = {}
    for truth_path, frames in by_truth.items():
        truth = read_pose_file(truth_path)
        frames = [f for f in frames if f[1] in truth]
        entry = {"frames": len(frames), "ate_m": _ate(keyframes, truth, frames, umeyama), "per_component": {}}
        for component in sorted({component_of.get(f[2], "?") for f in frames}):
            own = [f for f in frames if component_of.get(f[2], "?") == component]
            entry["per_component"][component] = {"frames": len(own), "ate_m": _ate(keyframes, truth, own, umeyama)}
        result[truth_path.parent.name] = entry
    return result


def _ate(keyframes, truth, frames, umeyama) -> float:
    if len(frames) < 3:
        return float("nan")
    source = np.array([keyframes[name][:3, 3] for name, _, _ in frames])
    target = np.array([truth[bare][:3, 3] for _, bare, _ in frames])
    sim = umeyama(source, target)
    return float(np.sqrt(np.mean(np.sum((sim.apply(source) - target) ** 2, axis=1))))


def shared_landmarks(map_path: Path, labels: set[str], show: int = 2) -> dict:
    """Landmarks whose views come from two walks or more: the count (and without the ground), two shown."""
    from export.topomap import MapReader

    with MapReader(map_path) as reader:
        names = {k.keyframe_id: k.name for k in reader.keyframes()}
        landmarks = {lm.landmark_id: lm for lm in reader.landmarks()}
        views_by_walk: dict[int, dict[str, list[str]]] = defaultdict(lambda: defaultdict(list))
        for view in reader.views():
            label, _ = walk_of(names[view.keyframe_id], labels)
            views_by_walk[view.landmark_id][str(label)].append(names[view.keyframe_id])
    shared = sorted((lid for lid, walks in views_by_walk.items() if len(walks) >= 2),
                    key=lambda lid: -min(len(v) for v in views_by_walk[lid].values()))
    non_ground = [lid for lid in shared if landmarks[lid].kind != "ground"]
    shown = [{"landmark_id": lid, "kind": landmarks[lid].kind, "colour": landmarks[lid].colour_name,
              "size": round(float(landmarks[lid].size), 3),
              "centre": [round(float(c), 3) for c in landmarks[lid].center],
              "views": {label: {"count": len(v), "first": sorted(v)[:3]}
                        for label, v in sorted(views_by_walk[lid].items())}}
             for lid in non_ground[:show]]
    return {"landmarks": len(landmarks), "shared": len(shared), "shared_not_ground": len(non_ground),
            "shown": shown}


def run_figures(out: Path, truth_files: dict[str, Path]) -> dict:
    """Everything a finished run's OUT tells: walks, components, ATE per recording, shared landmarks."""
    from mapper.poses import read_pose_file

    manifest = json.loads((out / "manifest.json").read_text(encoding="utf-8"))
    walks = manifest_walks(manifest)
    keyframes = read_pose_file(out / "keyframes.txt")
    if not walks:  # a manifest without walks: one walk, every keyframe its own
        walks = [{"label": "walk", "frames": None, "registered": len(keyframes), "component": 0, "joined": False,
                  "reason": "manifest has no walks"}]
    labels = {w["label"] for w in walks}
    figures = {"walks": walks, "components": components(walks),
               "ate": trajectory_errors(keyframes, walks, truth_files), "registered": len(keyframes)}
    map_path = out / "map.lmap"
    figures["landmarks"] = shared_landmarks(map_path, labels) if map_path.is_file() else None
    return figures


# ---------------------------------------------------------------- running

def run_one(name: str, arguments: list, work: Path) -> dict:
    folder = work / "runs" / name
    if folder.exists():
        shutil.rmtree(folder)  # this script's own earlier run (the work folder carries its marker)
    cache = folder / "cache"
    cache.mkdir(parents=True)
    log = folder / "lmap.log"
    env = dict(os.environ, XDG_CACHE_HOME=str(cache))
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    command = [sys.executable, "-m", "mapper.cli", *[str(a) for a in arguments]]
    with open(log, "wb") as handle:
        start = time.perf_counter()
        process = subprocess.Popen(command, stdout=handle, stderr=subprocess.STDOUT, env=env, cwd=ROOT)
        _, status, usage = os.wait4(process.pid, 0)
        seconds = time.perf_counter() - start
    code = os.waitstatus_to_exitcode(status)
    result = {"run": name, "command": "lmap " + " ".join(str(a) for a in arguments), "seconds": seconds,
              "cpu_seconds": usage.ru_utime + usage.ru_stime, "exit": code}
    if code != 0:
        lines = [line for line in log.read_text(errors="replace").splitlines() if line.strip()]
        errors = [line for line in lines if line.startswith("error:")]
        result["error"] = (errors or lines or ["(no output)"])[-1][:300]
    return result


def order_difference(first: Path, second: Path) -> dict:
    """Two builds of the same walks given in another order: the same frames? their keyframes.txt byte for byte,
    and the largest camera-centre difference (map units; 0 when the order changes nothing)."""
    from mapper.poses import read_pose_file

    a, b = read_pose_file(first / "keyframes.txt"), read_pose_file(second / "keyframes.txt")
    common = sorted(set(a) & set(b))
    largest = max((float(np.linalg.norm(a[n][:3, 3] - b[n][:3, 3])) for n in common), default=float("nan"))
    return {"same_frames": set(a) == set(b), "frames": len(common), "max_centre_difference": largest,
            "identical_keyframes_txt": (first / "keyframes.txt").read_bytes() == (second / "keyframes.txt").read_bytes()}


def format_run(result: dict) -> str:
    lines = [f"== {result['run']}: {result['command']}",
             f"   wall {result['seconds']:.1f} s, CPU {result['cpu_seconds']:.1f} s, exit {result['exit']}"]
    if result.get("error"):
        return "\n".join(lines + [f"   failed: {result['error']}"])
    figures = result.get("figures") or {}
    for walk in figures.get("walks", []):
        lines.append(f"   walk {walk['label']}: {walk['registered']}/{walk['frames']} frames, component "
                     f"{walk['component']}, joined {walk['joined']}" + (f" ({walk['reason']})" if walk['reason'] else ""))
    comps = figures.get("components", {})
    lines.append(f"   components {len(comps)}: " + "; ".join(f"{cid}: {c['frames']} frames ({', '.join(c['walks'])})"
                                                           for cid, c in comps.items()))
    for recording, ate in figures.get("ate", {}).items():
        parts = "" if len(ate["per_component"]) < 2 else "; per component " + ", ".join(
            f"{cid} {c['ate_m']:.4f} m over {c['frames']}" for cid, c in ate["per_component"].items())
        lines.append(f"   ATE {recording}: {ate['ate_m']:.4f} m over {ate['frames']} frames (one Sim3){parts}")
    marks = figures.get("landmarks")
    if marks:
        lines.append(f"   landmarks {marks['landmarks']}, with views from two walks or more {marks['shared']} "
                     f"({marks['shared_not_ground']} besides the ground)")
        for shown in marks["shown"]:
            views = "; ".join(f"{label}: {v['count']} views ({', '.join(v['first'])})"
                              for label, v in shown["views"].items())
            lines.append(f"     landmark {shown['landmark_id']} {shown['kind']} {shown['colour']} {shown['size']} m "
                         f"at {shown['centre']}: {views}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data",
                        help="the shared data folder (hololens-000/, kitti00/)")
    parser.add_argument("--work", type=Path, required=True, help="a folder for the walks, the site file and the runs")
    parser.add_argument("--runs", default=",".join(RUNS), help=f"comma-separated runs of {', '.join(RUNS)}")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=None, help="write every figure into this file")
    args = parser.parse_args(argv)
    runs = [r for r in args.runs.split(",") if r]
    unknown = [r for r in runs if r not in RUNS]
    if unknown:
        parser.error(f"unknown runs {', '.join(unknown)} (known: {', '.join(RUNS)})")
    if "extend" in runs and "a" not in runs and not (args.work / "runs" / "a" / "out" / "manifest.json").is_file():
        parser.error("the extend run needs run a (lmap build A) first")
    data, work = args.data.resolve(), args.work.resolve()
    prepared = prepare(data, work)
    arguments = commands(prepared, work, args.seed)
    results = {}
    for name in RUNS:
        if name not in runs:
            continue
        result = run_one(name, arguments[name], work)
        out = work / "runs" / name / "out"
        if result["exit"] == 0:
            result["figures"] = run_figures(out, prepared["truth"])
        results[name] = result
        print(format_run(result), flush=True)
    if all(results.get(name, {}).get("exit") == 0 for name in ("ab", "ba")):
        order = order_difference(work / "runs" / "ab" / "out", work / "runs" / "ba" / "out")
        results["order"] = order
        print(f"A B against B A: same frames {order['same_frames']} ({order['frames']} in both), largest camera-centre "
              f"difference {order['max_centre_difference']:.3g} map units, keyframes.txt identical "
              f"{order['identical_keyframes_txt']}")
    if "extend" in results and "b" in results:
        ratio = results["extend"]["seconds"] / results["b"]["seconds"]
        print(f"extend A + B: {results['extend']['seconds']:.1f} s against build B alone "
              f"{results['b']['seconds']:.1f} s ({ratio:.2f}x)")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2, default=str), encoding="utf-8")


if __name__ == "__main__":
    main()
