"""Benchmark: the cost of long walks (issue 13, "Must show"): the whole `lmap build` command against plain
pycolmap, each cold in its own subprocess, in the same run, on recorded walks and synthetic walks of growing length.

    .venv/bin/python benchmarks/bench_long.py --data ../shared/data   # hololens-000 74/148/296, kitti00, synthetic 300
    .venv/bin/python benchmarks/bench_long.py --datasets hololens-000 --synthetic ''            # one recording only
    .venv/bin/python benchmarks/bench_long.py --datasets '' --synthetic 300,1000,3000 --no-plain-above 300 \\
        --walks /tmp/synthetic-walks                                                     # the 3,000-frame case

The 3,000-frame case: plain pycolmap on 3,000 frames takes hours on 2 cores, so ``--no-plain-above 300`` runs it
at 300 frames only (the growth figures are lmap's own); ``--walks DIR`` keeps the rendered walks (3,000 frames:
a few minutes of rendering) for the next run. lmap itself needs roughly 1 s per frame on a quiet 2-core machine
today; expect about an hour for the 3,000 frames.

Datasets: ``NAME`` (a folder of ``--data`` with images/, K.txt, poses.txt) or ``NAME:N`` (its first N frames,
copied into the work folder so that both methods read the same folder); ``--synthetic N,...`` renders
``benchmarks/synth_walk.py`` walks (two laps of a loop, seeded by ``--seed``).

For each dataset and method, one cold run in a subprocess (a fresh OUT, ``--fresh`` when `lmap build` has it, an
empty ``XDG_CACHE_HOME``, so no cache anywhere):

  lmap    ``lmap build IMAGES --calibration K.txt --align-to poses.txt -o OUT --quiet --seed SEED``, then
          ``lmap evaluate-map OUT --gt poses.txt --json`` for registered frames and ATE (RMSE after Sim3);
          ``--repo DIR`` runs another checkout's lmap (e.g. a ``git archive`` of main) with this venv
  plain   pycolmap as the issue defines the baseline: ``extract_features`` + ``match_sequential`` +
          ``incremental_mapping``, pycolmap's defaults, one PINHOLE camera with the known K, intrinsics fixed
          (``bench_mapper.plain``); models, frames in the largest, ATE of the largest after Sim3
          (``bench_mapper.model_figures``, i.e. ``mapper.poses.trajectory_error``)

Figures: wall seconds of the whole command (Python start-up included, as a user waits for it), seconds per frame,
CPU seconds (user + system of the child's whole tree, from ``wait4``: what a loaded machine changes least),
peak RSS (``wait4``'s ``ru_maxrss``: the largest single process of the child's tree; and the peak of the summed
RSS of the whole tree, sampled every 0.2 s, which counts parallel worker processes), models (lmap: its fragments
mapped before they were joined, and how many of them were left out; its output is one model), frames in the
(largest) model, ATE in metres and as a share of the path's length. Then the ratio lmap / plain of the wall
times, and per group of sizes (the synthetic walks; the prefixes of one recording) the growth table: per size
the frames SfM mapped (keyframes) and its segments, s/frame and CPU s/frame and peak RSS with their ratio to the
smallest size, ATE %; lmap's steps' wall and CPU seconds per frame (the manifest's ``steps`` entries) and the
mapping's parts (``sfm.seconds``, retrieval, registration) with their ratios; each step's peak RSS in MB (its
entries' ``peak_rss_mb``, the high-water mark of the process it ran in during the step, plus
``peak_children_rss_mb``, its child processes' sampled sum) with its ratio; and the issue's targets for the
largest size (s/frame within 1.3x of the smallest's, peak RSS <= 4 GB, one model with ATE < 0.5 % of the path).
``--json FILE`` keeps every figure.

Timings are only comparable within one run (the machine's load changes between runs). Prints; asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HERE = Path(__file__).resolve().parent
for path in (ROOT, HERE):
    if str(path) not in sys.path:
        sys.path.insert(0, str(path))

PAGE = os.sysconf("SC_PAGE_SIZE")


@dataclass
class Dataset:
    label: str  # printed name: hololens-000, hololens-000:74, synthetic-300
    images: Path
    calibration: Path
    poses: Path
    frames: int
    group: str  # datasets of one group are compared by size (growth)
    path_length: float = 0.0  # metres of the ground-truth path through its frames


@dataclass
class Run:
    method: str
    seconds: float = float("nan")
    cpu: float = float("nan")  # CPU seconds (user + system) of the whole process tree
    peak_rss: int = 0  # bytes, largest single process (wait4)
    tree_rss: int = 0  # bytes, peak of the summed RSS of the process tree (sampled)
    models: int = 0
    registered: int = 0  # frames in the (largest) model
    ate: float = float("nan")
    stages: dict = field(default_factory=dict)  # lmap: seconds per step (the manifest's "steps" entries)
    stage_cpu: dict = field(default_factory=dict)  # lmap: CPU seconds per step (the entries' cpu_seconds)
    # lmap: MB per step, the largest of its entries' peak_rss_mb (the RSS high-water mark of the process it ran in,
    # during the step) + peak_children_rss_mb (its child processes' summed RSS, sampled: the segment workers)
    stage_rss: dict = field(default_factory=dict)
    sfm_seconds: dict = field(default_factory=dict)  # lmap: the manifest's sfm.seconds (mapping's parts)
    keyframes: int = 0  # lmap: frames SfM mapped
    segments: int = 1  # lmap: segments mapped on their own, then joined
    unbridged: int = 0  # lmap: fragments left out of the model
    error: str = ""


# ---------------------------------------------------------------- measuring a child process


def process_tree_rss(root_pid: int) -> int:
    """The summed RSS (bytes) of ``root_pid`` and all its descendants, from /proc."""
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat", "rb") as handle:
                stat = handle.read()
        except OSError:
            continue
        fields = stat[stat.rfind(b")") + 2:].split()
        children.setdefault(int(fields[1]), []).append(int(entry))
    total, stack = 0, [root_pid]
    while stack:
        pid = stack.pop()
        try:
            with open(f"/proc/{pid}/statm", "rb") as handle:
                total += int(handle.read().split()[1]) * PAGE
        except (OSError, IndexError, ValueError):
            pass
        stack += children.get(pid, [])
    return total


def run_measured(command: list[str], log: Path, env: dict | None = None, cwd: Path | None = None
                 ) -> tuple[float, int, int, int, float]:
    """Run ``command`` (output into ``log``): (wall seconds, peak RSS of its largest process, peak summed RSS of
    its process tree, exit code, CPU seconds (user + system) of its whole tree: the figure a loaded machine
    changes least)."""
    with open(log, "ab") as out:
        start = time.perf_counter()
        process = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT, env=env, cwd=cwd)
        peak = [0]
        done = threading.Event()

        def sample():
            while not done.wait(0.2):
                peak[0] = max(peak[0], process_tree_rss(process.pid))

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        _, status, usage = os.wait4(process.pid, 0)
        seconds = time.perf_counter() - start
        done.set()
        sampler.join()
        process.returncode = os.waitstatus_to_exitcode(status)
    return (seconds, usage.ru_maxrss * 1024, max(peak[0], usage.ru_maxrss * 1024), process.returncode,
            usage.ru_utime + usage.ru_stime)


def child_env(repo: Path, cache: Path) -> dict:
    """The environment of a measured child: ``repo``'s packages first, an empty cache folder, one thread pool
    setting left as the user's."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(repo) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env["XDG_CACHE_HOME"] = str(cache)
    return env


def lmap_command(*args) -> list[str]:
    return [sys.executable, "-m", "mapper.cli", *[str(a) for a in args]]


def last_line(log: Path) -> str:
    lines = [line for line in log.read_text(errors="replace").splitlines() if line.strip()]
    errors = [line for line in lines if line.startswith("error:")]
    return (errors or lines or ["(no output)"])[-1][:300]


# ---------------------------------------------------------------- the two methods


def run_lmap(dataset: Dataset, work: Path, repo: Path, seed: int, fresh_flag: bool) -> Run:
    out = work / "lmap-out"
    cache = work / "cache"
    cache.mkdir(parents=True, exist_ok=True)
    log = work / "lmap.log"
    env = child_env(repo, cache)
    command = lmap_command("build", dataset.images, "--calibration", dataset.calibration, "--align-to",
                           dataset.poses, "-o", out, "--quiet", "--seed", seed, *(["--fresh"] if fresh_flag else []))
    run = Run(method="lmap")
    run.seconds, run.peak_rss, run.tree_rss, code, run.cpu = run_measured(command, log, env, repo)
    if code != 0:
        run.error = f"exit {code}: {last_line(log)}"
        return run
    evaluation = subprocess.run(lmap_command("evaluate-map", out, "--gt", dataset.poses, "--json"), env=env,
                                cwd=repo, capture_output=True, text=True)
    if evaluation.returncode != 0:
        run.error = f"evaluate-map: {(evaluation.stdout + evaluation.stderr).strip()[-300:]}"
        return run
    figures = json.loads(evaluation.stdout)
    run.registered, run.ate = figures["registered"], figures["ate_rmse_m"]
    manifest = json.loads((out / "manifest.json").read_text())
    run.models = int(manifest.get("counts", {}).get("fragments", 1) or 1)
    for entry in manifest.get("steps", []):  # one per step and walk, in order
        run.stages[entry["step"]] = run.stages.get(entry["step"], 0.0) + float(entry["seconds"])
        if isinstance(entry.get("cpu_seconds"), (int, float)):
            run.stage_cpu[entry["step"]] = run.stage_cpu.get(entry["step"], 0.0) + float(entry["cpu_seconds"])
        if isinstance(entry.get("peak_rss_mb"), (int, float)):
            peak = float(entry["peak_rss_mb"]) + float(entry.get("peak_children_rss_mb") or 0.0)
            run.stage_rss[entry["step"]] = max(run.stage_rss.get(entry["step"], 0.0), peak)
    sfm = manifest.get("sfm") or {}
    run.sfm_seconds = {k: v for k, v in (sfm.get("seconds") or {}).items() if isinstance(v, (int, float))}
    counts = sfm.get("counts") or {}
    if isinstance(counts.get("retrieval_seconds"), (int, float)):
        run.sfm_seconds["retrieval"] = counts["retrieval_seconds"]
    for part, seconds in ((counts.get("registration") or {}).get("seconds") or {}).items():
        run.sfm_seconds[f"registration_{part}"] = seconds
    run.keyframes = int((sfm.get("keyframes") or {}).get("keyframes") or sfm.get("num_frames") or dataset.frames)
    run.segments = int(counts.get("segments") or 1)
    run.unbridged = sum(1 for b in sfm.get("bridges") or [] if b.get("joined_to") is None)
    return run


def run_plain(dataset: Dataset, work: Path, repo: Path) -> Run:
    """bench_long.py's own ``_plain`` mode in a subprocess, so that its time and memory are the child's alone."""
    work.mkdir(parents=True, exist_ok=True)
    log = work / "plain.log"
    result = work / "plain.json"
    command = [sys.executable, str(Path(__file__).resolve()), "_plain", str(dataset.images), str(dataset.calibration),
               str(dataset.poses), str(work), str(result)]
    run = Run(method="plain")
    run.seconds, run.peak_rss, run.tree_rss, code, run.cpu = run_measured(command, log, child_env(repo, work / "cache"),
                                                                          repo)
    if code != 0 or not result.exists():
        run.error = f"exit {code}: {last_line(log)}"
        return run
    figures = json.loads(result.read_text())
    run.models, run.registered, run.ate = figures["models"], figures["largest"], figures["ate"]
    return run


def plain_main(images: str, calibration: str, poses: str, work: str, result: str) -> None:
    """The baseline, as a user first calls pycolmap (bench_mapper.plain with the known camera, intrinsics fixed)."""
    from bench_mapper import model_figures, plain

    from mapper.camera import load_calibration
    from mapper.poses import read_pose_file
    from mapper.traversal import open_traversal

    traversal = open_traversal(Path(images))
    camera = load_calibration(Path(calibration), traversal.width, traversal.height)
    if camera.model != "PINHOLE":
        raise SystemExit(f"{calibration}: expected a PINHOLE camera (a 3x3 K), got {camera.model}")
    folder = Path(work) / "plain-work"
    folder.mkdir(parents=True, exist_ok=True)
    models, _ = plain(Path(images), folder, camera, folder / "pycolmap.log")
    figures = model_figures(models, read_pose_file(poses))
    Path(result).write_text(json.dumps(figures))


# ---------------------------------------------------------------- datasets


def path_length(poses_file: Path, names: list[str]) -> float:
    import numpy as np

    from mapper.poses import read_pose_file

    poses = read_pose_file(poses_file)
    centres = np.array([poses[n][:3, 3] for n in names if n in poses])
    return float(np.linalg.norm(np.diff(centres, axis=0), axis=1).sum()) if len(centres) > 1 else 0.0


def image_names(folder: Path) -> list[str]:
    from mapper.traversal import open_traversal

    return open_traversal(folder).names()


def recorded_dataset(spec: str, data: Path, work: Path) -> Dataset | None:
    name, _, count = spec.partition(":")
    root = data / name
    if not (root / "images").is_dir():
        print(f"{spec}: skipped, {root / 'images'} not found (the shared data)", flush=True)
        return None
    names = image_names(root / "images")
    images = root / "images"
    if count:
        names = names[:int(count)]
        images = work / "inputs" / spec.replace(":", "-") / "images"
        images.mkdir(parents=True, exist_ok=True)
        for n in names:  # a copy, not links: lmap's folder reader skips anything but regular files
            shutil.copy2(root / "images" / n, images / n)
    return Dataset(label=spec, images=images, calibration=root / "K.txt", poses=root / "poses.txt",
                   frames=len(names), group=name, path_length=path_length(root / "poses.txt", names))


def synthetic_dataset(frames: int, seed: int, walks: Path) -> Dataset:
    from synth_walk import write_synthetic_walk

    root = walks / f"synthetic-{frames}-seed{seed}"
    if (root / "poses.txt").exists() and len(list((root / "images").iterdir())) == frames:
        print(f"synthetic-{frames}: reusing {root}", flush=True)
    else:
        if root.exists():
            shutil.rmtree(root)  # an unfinished walk of ours (poses.txt is written last)
        walk = write_synthetic_walk(root, frames, seed)
        print(f"synthetic-{frames}: rendered {frames} frames in {walk.seconds:.0f} s "
              f"({frames / walk.seconds:.1f} frames/s; a {walk.loop_length:.1f} m loop walked twice)", flush=True)
    names = image_names(root / "images")
    return Dataset(label=f"synthetic-{frames}", images=root / "images", calibration=root / "K.txt",
                   poses=root / "poses.txt", frames=frames, group="synthetic",
                   path_length=path_length(root / "poses.txt", names))


# ---------------------------------------------------------------- the table


def format_row(dataset: Dataset, run: Run) -> str:
    if run.error:
        return f"{dataset.label:<18} {dataset.frames:>5} {run.method:<6} {run.seconds:8.0f} s  FAILED {run.error}"
    share = 100 * run.ate / dataset.path_length if dataset.path_length else float("nan")
    return (f"{dataset.label:<18} {dataset.frames:>5} {run.method:<6} {run.seconds:8.0f} {run.seconds / dataset.frames:7.2f}"
            f" {run.cpu / dataset.frames:7.2f} {run.peak_rss / 2**20:8.0f} {run.tree_rss / 2**20:8.0f} {run.models:>6} {run.registered:>6}"
            f" {run.ate:8.3f} {share:7.2f}")


HEADER = (f"{'dataset':<18} {'frames':>5} {'method':<6} {'wall s':>8} {'s/frame':>7} {'CPU s/f':>7} {'RSS MB':>8} {'tree MB':>8}"
          f" {'models':>6} {'in map':>6} {'ATE m':>8} {'ATE %':>7}")


def summary(results: list[tuple[Dataset, dict[str, Run]]]) -> list[str]:
    lines = ["", HEADER]
    for dataset, runs in results:
        lines += [format_row(dataset, run) for run in runs.values()]
    lines.append("")
    for dataset, runs in results:
        lmap, plain = runs.get("lmap"), runs.get("plain")
        if lmap and plain and not lmap.error and not plain.error:
            lines.append(f"{dataset.label}: lmap / plain wall time {lmap.seconds / plain.seconds:.2f} "
                         f"({lmap.seconds:.0f} s / {plain.seconds:.0f} s), peak RSS x{lmap.peak_rss / plain.peak_rss:.2f}, "
                         f"frames in one model {lmap.registered}/{plain.registered}")
    groups: dict[str, list] = {}
    for dataset, runs in results:
        groups.setdefault(dataset.group, []).append((dataset, runs))
    for group, members in groups.items():
        members.sort(key=lambda m: m[0].frames)
        for method in ("lmap", "plain"):
            sized = [(d, r[method]) for d, r in members if method in r and not r[method].error]
            if len(sized) >= 2 or (method == "lmap" and sized):
                lines += growth_table(group, method, sized)
    return lines


def growth_table(group: str, method: str, sized: list[tuple[Dataset, Run]]) -> list[str]:
    """Issue 13's cost growth for one group of sizes: s/frame and peak RSS per size against the smallest, ATE as a
    share of the path; for lmap the steps' (and mapping's parts') seconds per frame; the targets' verdicts."""
    base_d, base = sized[0]
    base_spf = base.seconds / base_d.frames
    base_cpf = base.cpu / base_d.frames
    lines = ["", f"growth, {group}, {method} (x: against {base_d.frames} frames; RSS: largest process / whole tree)",
             f"{'frames':>6} {'SfM fr':>6} {'segs':>4} {'wall s':>8} {'s/frame':>8} {'x':>6} {'CPU s/f':>8} {'x':>6}"
             f" {'RSS MB':>7} {'x':>6}"
             f" {'tree MB':>7} {'x':>6} {'models':>6} {'lost':>4} {'in map':>6} {'ATE m':>7} {'ATE %':>6}"]
    for d, r in sized:
        spf = r.seconds / d.frames
        share = 100 * r.ate / d.path_length if d.path_length else float("nan")
        cpf = r.cpu / d.frames
        lines.append(f"{d.frames:>6} {r.keyframes or d.frames:>6} {r.segments:>4} {r.seconds:>8.0f} {spf:>8.3f}"
                     f" {spf / base_spf:>6.2f} {cpf:>8.3f} {cpf / base_cpf:>6.2f} {r.peak_rss / 2**20:>7.0f} {r.peak_rss / max(base.peak_rss, 1):>6.2f}"
                     f" {r.tree_rss / 2**20:>7.0f} {r.tree_rss / max(base.tree_rss, 1):>6.2f} {r.models:>6}"
                     f" {r.unbridged:>4} {r.registered:>6} {r.ate:>7.3f} {share:>6.2f}")
    if method == "lmap":
        for title, attribute in (("step", "stages"), ("step CPU", "stage_cpu"), ("sfm part", "sfm_seconds")):
            names = list(dict.fromkeys(k for _, r in sized for k in getattr(r, attribute)))
            if not names:
                continue
            lines.append(f"{title + ' s/frame':<26}" + "".join(f" {d.frames:>14}" for d, _ in sized))
            for name in names:
                cells = []
                base_value = getattr(base, attribute).get(name)
                for d, r in sized:
                    value = getattr(r, attribute).get(name)
                    if value is None:
                        cells.append(f" {'-':>14}")
                        continue
                    ratio = (value / d.frames) / (base_value / base_d.frames) if base_value else float("nan")
                    cells.append(f" {value / d.frames:>7.3f} x{ratio:<5.2f}"[:15].rjust(15))
                lines.append(f"{name:<26}" + "".join(cells))
        names = list(dict.fromkeys(k for _, r in sized for k in r.stage_rss))
        if names:  # MB, not per frame: what a step holds at once is the bound the issue asks for
            lines.append(f"{'step peak RSS MB':<26}" + "".join(f" {d.frames:>14}" for d, _ in sized))
            for name in names:
                cells = []
                base_value = base.stage_rss.get(name)
                for _d, r in sized:
                    value = r.stage_rss.get(name)
                    if value is None:
                        cells.append(f" {'-':>14}")
                        continue
                    ratio = value / base_value if base_value else float("nan")
                    cells.append(f" {value:>7.0f} x{ratio:<5.2f}"[:15].rjust(15))
                lines.append(f"{name:<26}" + "".join(cells))
    if len(sized) >= 2:
        top_d, top = sized[-1]
        ratio = (top.seconds / top_d.frames) / base_spf
        cpu_ratio = (top.cpu / top_d.frames) / base_cpf
        share = 100 * top.ate / top_d.path_length if top_d.path_length else float("nan")
        one_model = top.unbridged == 0 and top.registered >= 0.95 * top_d.frames
        lines.append(f"targets at {top_d.frames} frames: s/frame x{ratio:.2f} of {base_d.frames} frames' "
                     f"(<= 1.3: {'met' if ratio <= 1.3 else 'NOT met'}; CPU s/frame x{cpu_ratio:.2f}); peak RSS {top.tree_rss / 2**30:.2f} GB "
                     f"(<= 4: {'met' if top.tree_rss <= 4 * 2**30 else 'NOT met'}); one model of "
                     f"{top.registered}/{top_d.frames} frames ({'yes' if one_model else 'NO'}), ATE {share:.2f} % of the "
                     f"{top_d.path_length:.0f} m path (< 0.5: {'met' if share < 0.5 else 'NOT met'})")
    return lines


def main() -> None:
    if len(sys.argv) == 7 and sys.argv[1] == "_plain":
        plain_main(*sys.argv[2:])
        return
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    parser.add_argument("--datasets", default="hololens-000:74,hololens-000:148,hololens-000,kitti00",
                        help="comma-separated NAME or NAME:FIRST_N folders of --data ('' for none)")
    parser.add_argument("--synthetic", default="300", help="comma-separated synthetic walk sizes ('' for none)")
    parser.add_argument("--no-plain-above", type=int, default=1000, metavar="N",
                        help="skip plain pycolmap on datasets of more than N frames (hours at 3,000)")
    parser.add_argument("--methods", default="lmap,plain", help="which of lmap,plain to run")
    parser.add_argument("--seed", type=int, default=0, help="lmap's --seed and the synthetic walks' seed")
    parser.add_argument("--repo", type=Path, default=ROOT, help="the checkout whose lmap runs (this venv's Python)")
    parser.add_argument("--walks", type=Path, help="keep (and reuse) the rendered synthetic walks here")
    parser.add_argument("--keep", action="store_true", help="keep the work folder (outputs and logs)")
    parser.add_argument("--json", type=Path, help="also write every figure (per dataset and method) to this file")
    args = parser.parse_args()
    methods = [m for m in args.methods.split(",") if m]
    repo = args.repo.resolve()
    work = Path(tempfile.mkdtemp(prefix="bench-long-"))
    help_text = subprocess.run(lmap_command("build", "--help"), cwd=repo, capture_output=True, text=True,
                               env=child_env(repo, work / "cache")).stdout
    fresh_flag = "--fresh" in help_text
    print(f"lmap from {repo}; build --fresh {'passed' if fresh_flag else 'not available (no cache to skip)'}; "
          f"work folder {work}; {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}", flush=True)
    results: list[tuple[Dataset, dict[str, Run]]] = []
    try:
        # absolute paths: the children run in --repo's folder
        datasets = [recorded_dataset(spec, args.data.resolve(), work) for spec in args.datasets.split(",") if spec]
        for size in (int(s) for s in args.synthetic.split(",") if s):
            datasets.append(synthetic_dataset(size, args.seed, args.walks.resolve() if args.walks else work / "walks"))
        for dataset in (d for d in datasets if d is not None):
            runs: dict[str, Run] = {}
            folder = work / "runs" / dataset.label.replace(":", "-")
            if "lmap" in methods:
                runs["lmap"] = run_lmap(dataset, folder / "lmap", repo, args.seed, fresh_flag)
                print(format_row(dataset, runs["lmap"]), flush=True)
            if "plain" in methods:
                if dataset.frames > args.no_plain_above:
                    print(f"{dataset.label}: plain skipped (more than --no-plain-above {args.no_plain_above} frames)",
                          flush=True)
                else:
                    runs["plain"] = run_plain(dataset, folder / "plain", repo)
                    print(format_row(dataset, runs["plain"]), flush=True)
            results.append((dataset, runs))
            shutil.rmtree(folder / "plain" / "plain-work", ignore_errors=True)  # its database: the big part
    finally:
        print("\n".join(summary(results)), flush=True)
        if args.json:
            args.json.write_text(json.dumps([{"dataset": asdict(d), "runs": {m: asdict(r) for m, r in runs.items()}}
                                             for d, runs in results], indent=1, default=str) + "\n")
        print(f"load average at the end {os.getloadavg()[0]:.1f} (timings on a shared machine vary with it)")
        if args.keep:
            print(f"kept {work}")
        else:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
