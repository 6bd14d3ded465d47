"""Benchmark: what each of lmap's cost knobs buys (issue 13, the ratio against plain pycolmap): one build per
setting, each against the defaults, with its CPU seconds per step, wall, registered frames, ATE and landmarks.

    .venv/bin/python benchmarks/sweep_cost.py --datasets hololens-000                       # every knob, one at a time
    .venv/bin/python benchmarks/sweep_cost.py --datasets hololens-000 --configs default,gap5,pairs12
    .venv/bin/python benchmarks/sweep_cost.py --datasets hololens-000 --reuse   # features and detector built once
    .venv/bin/python benchmarks/sweep_cost.py --datasets hololens-000,kitti00 --configs default,combo --plain
    .venv/bin/python benchmarks/sweep_cost.py --list                                        # the settings it knows

It runs the lmap of the checkout it sits in (children with that folder first on PYTHONPATH): to measure one
commit while others edit the work tree, run it from a ``git archive`` of that commit (``--data`` then points at
the shared data, e.g. ``--data /work/shared/data``).

A setting is a name and the options it changes (dotted paths of ``mapper.build.BuildOptions``, e.g.
``keyframes.max_gap=5``, ``sfm.pairs_per_frame=12``, ``sfm.retrieval.num_neighbors=3``,
``registration.neighbours=1``); ``--set NAME:PATH=VALUE,PATH=VALUE`` adds one (``--set combo:...`` replaces the
built-in combination). Each build runs cold in its own child process (``python benchmarks/sweep_cost.py _build``:
the options set as ``lmap build IMAGES --calibration K.txt --align-to poses.txt --seed 0 --quiet --fresh`` sets
them, then the changes, then ``mapper.build.build``), an empty ``XDG_CACHE_HOME``; then
``lmap evaluate-map OUT --gt poses.txt --json`` gives registered frames and ATE (RMSE after Sim3), the manifest
the steps' CPU seconds (its ``steps`` entries' ``cpu_seconds``), keyframes, points and landmarks.

``--reuse``: each dataset's first setting is built cold; every other one starts from a copy of its OUT and
rebuilds without ``--fresh``, so the steps whose inputs and options did not change (reading, detector, keyframes,
features: the settings that do not touch SIFT) are reused, and their CPU seconds are the first build's (marked
``*`` in the table). Wall seconds are then not a cold build's; compare CPU seconds.

``--plain``: plain pycolmap too (``bench_long.py``'s baseline: ``extract_features`` + ``match_sequential`` +
``incremental_mapping``, defaults, the known PINHOLE K), in the same run, and the ratios lmap / plain of wall and
of CPU seconds. Wall seconds on a shared machine move with its load (printed); CPU seconds move far less.

Prints a table per dataset (and appends it to ``--table FILE`` after every build, so partial results survive);
``--json FILE`` keeps every figure. Asserts nothing.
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
from dataclasses import asdict, dataclass, field, fields, is_dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HERE = Path(__file__).resolve().parent
for path in (ROOT, HERE):
    if str(path) not in sys.path:
        sys.path.insert(0, str(path))

# Each knob against the defaults (3e9b6a6: max_gap 3, min_survival 0.2, max_parallax_px 60, pairs_per_frame 16,
# sequential_overlap 10, long_links 2, retrieval num_neighbors 6, 4096 features, registration neighbours 2,
# frame_first_octave -1, segment_workers 2).
SETTINGS: dict[str, dict[str, object]] = {
    "default": {},
    "gap4": {"keyframes.max_gap": 4},
    "gap5": {"keyframes.max_gap": 5},
    "gap6": {"keyframes.max_gap": 6},
    "survival0.1": {"keyframes.min_survival": 0.1},
    "parallax90": {"keyframes.max_parallax_px": 90.0},
    "pairs12": {"sfm.pairs_per_frame": 12},
    "pairs8": {"sfm.pairs_per_frame": 8, "sfm.sequential_overlap": 6},  # 8 cannot hold the window of 10 + 2 links
    "overlap6": {"sfm.sequential_overlap": 6},
    "links0": {"sfm.long_links": 0},
    "retrieval3": {"sfm.retrieval.num_neighbors": 3},
    "features3072": {"sfm.max_num_features": 3072},
    "features2048": {"sfm.max_num_features": 2048},
    "regneighbours1": {"registration.neighbours": 1},
    "frameoctave0": {"sfm.frame_first_octave": 0},
    "frameoctave0_2048": {"sfm.frame_first_octave": 0, "sfm.frame_max_num_features": 2048},
    "segworkers1": {"sfm.segment_workers": 1},
    "combo": {},  # filled in by --set combo:... once the single knobs are measured
}


@dataclass
class Result:
    dataset: str
    setting: str
    changes: dict
    seconds: float = float("nan")  # wall of the whole child (cold unless reused)
    cpu: float = float("nan")  # CPU seconds of the child's tree (wait4)
    step_cpu: dict = field(default_factory=dict)  # step -> CPU seconds (reused steps: the cold build's)
    step_seconds: dict = field(default_factory=dict)
    reused: list = field(default_factory=list)  # steps reused from the first build
    frames: int = 0
    registered: int = 0
    keyframes: int = 0
    points: int = 0
    landmarks: int = 0
    ate: float = float("nan")
    fragments: int = 0
    load: float = 0.0  # load average when it started
    error: str = ""

    @property
    def total_step_cpu(self) -> float:
        return sum(self.step_cpu.values())


# ---------------------------------------------------------------- the child: one build with options changed


def apply_change(options, dotted: str, value) -> None:
    """Set ``options.a.b.c = value``, refusing a path that is not a field (a typo must not measure the defaults)."""
    *parents, last = dotted.split(".")
    target = options
    for name in parents:
        target = getattr(target, name)
    if not is_dataclass(target) or last not in {f.name for f in fields(target)}:
        raise SystemExit(f"{dotted}: not an option of {type(target).__name__}")
    current = getattr(target, last)
    setattr(target, last, type(current)(value) if current is not None and not isinstance(value, bool) else value)


def build_main(images: str, calibration: str, poses: str, out: str, seed: str, changes: str, fresh: str) -> None:
    from mapper import outdir
    from mapper.build import BuildOptions, build
    from mapper.sfm import SfmOptions

    options = BuildOptions(sfm=SfmOptions(seed=int(seed)), calibration=calibration, align_to=poses, progress=False,
                           fresh=fresh == "fresh")
    options.sfm.retrieval.seed = int(seed)
    for dotted, value in json.loads(changes).items():
        apply_change(options, dotted, value)
    with outdir.claim(Path(out), outdir.KIND_BUILD, resume=not options.fresh) as claim:
        build(images, Path(out), options, claimed=claim)


# ---------------------------------------------------------------- the parent


def run_build(dataset: str, data: Path, setting: str, changes: dict, work: Path, seed: int,
              base_out: Path | None, base: Result | None) -> Result:
    from bench_long import child_env, last_line, lmap_command, run_measured

    root = data / dataset
    folder = work / dataset / setting
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    out = folder / "out"
    if base_out is not None:
        shutil.copytree(base_out, out, symlinks=True)
    result = Result(dataset=dataset, setting=setting, changes=changes, load=os.getloadavg()[0])
    env = child_env(ROOT, folder / "cache")
    log = folder / "build.log"
    command = [sys.executable, str(Path(__file__).resolve()), "_build", str(root / "images"), str(root / "K.txt"),
               str(root / "poses.txt"), str(out), str(seed), json.dumps(changes),
               "reuse" if base_out is not None else "fresh"]
    result.seconds, _, _, code, result.cpu = run_measured(command, log, env, ROOT)
    if code != 0:
        result.error = f"exit {code}: {last_line(log)}"
        return result
    evaluation = subprocess.run(lmap_command("evaluate-map", out, "--gt", root / "poses.txt", "--json"), env=env,
                                cwd=ROOT, capture_output=True, text=True)
    if evaluation.returncode != 0:
        result.error = f"evaluate-map: {(evaluation.stdout + evaluation.stderr).strip()[-300:]}"
        return result
    figures = json.loads(evaluation.stdout)
    result.registered, result.ate = figures["registered"], figures["ate_rmse_m"]
    manifest = json.loads((out / "manifest.json").read_text())
    for entry in manifest.get("steps", []):
        name = entry["step"]
        if entry.get("status") == "reused" and base is not None:
            result.reused.append(name)
            result.step_cpu[name] = base.step_cpu.get(name, 0.0)
            result.step_seconds[name] = base.step_seconds.get(name, 0.0)
            continue
        result.step_cpu[name] = result.step_cpu.get(name, 0.0) + float(entry.get("cpu_seconds") or 0.0)
        result.step_seconds[name] = result.step_seconds.get(name, 0.0) + float(entry.get("seconds") or 0.0)
    counts = manifest.get("counts", {})
    result.frames, result.points = counts.get("frames", 0), counts.get("points", 0)
    result.fragments = counts.get("fragments", 0)
    result.keyframes = int(((manifest.get("sfm") or {}).get("keyframes") or {}).get("keyframes") or result.frames)
    result.landmarks = int((manifest.get("landmarks") or {}).get("landmarks") or 0)
    return result


def run_plain_baseline(dataset: str, data: Path, work: Path) -> Result:
    from bench_long import recorded_dataset, run_plain

    spec = recorded_dataset(dataset, data, work)
    result = Result(dataset=dataset, setting="plain pycolmap", changes={}, load=os.getloadavg()[0])
    run = run_plain(spec, work / dataset / "plain", ROOT)
    shutil.rmtree(work / dataset / "plain" / "plain-work", ignore_errors=True)
    result.seconds, result.cpu, result.registered, result.ate = run.seconds, run.cpu, run.registered, run.ate
    result.fragments, result.frames, result.error = run.models, spec.frames, run.error
    return result


STEP_ORDER = ("read", "detect_landmarks", "keyframes", "features", "matching", "mapping", "registration",
              "alignment", "landmarks", "write_outputs")


def table(results: list[Result]) -> list[str]:
    steps = list(dict.fromkeys([s for s in STEP_ORDER if any(s in r.step_cpu for r in results)]
                               + [s for r in results for s in r.step_cpu]))
    short = {"detect_landmarks": "detect", "registration": "regist", "write_outputs": "write",
             "landmarks": "lmarks", "alignment": "align"}
    header = (["setting", "changes", "wall s", "CPU s", "steps CPU"] + [f"{short.get(s, s)} CPU" for s in steps]
              + ["KF", "registered", "ATE m", "points", "landmarks", "load"])
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    base = next((r for r in results if r.setting == "default" and not r.error), None)
    for r in results:
        changes = ", ".join(f"{k.split('.')[-1]}={v}" for k, v in r.changes.items()) or "-"
        if r.error:
            lines.append(f"| {r.setting} | {changes} | {r.seconds:.0f} | FAILED: {r.error} |")
            continue
        cells = []
        for s in steps:
            value = r.step_cpu.get(s)
            cells.append("-" if value is None else f"{value:.1f}{'*' if s in r.reused else ''}")
        total = f"{r.total_step_cpu:.1f}" if r.step_cpu else "-"
        if base is not None and r is not base and r.step_cpu:
            total += f" ({r.total_step_cpu - base.total_step_cpu:+.1f})"
        lines.append("| " + " | ".join([r.setting, changes, f"{r.seconds:.0f}", f"{r.cpu:.0f}", total, *cells,
                                        str(r.keyframes or "-"), f"{r.registered}/{r.frames}", f"{r.ate:.3f}",
                                        str(r.points or "-"), str(r.landmarks if r.step_cpu else "-"),
                                        f"{r.load:.1f}"]) + " |")
    plain = next((r for r in results if r.setting == "plain pycolmap" and not r.error), None)
    if plain is not None:
        for r in results:
            if r is not plain and not r.error and not r.reused:
                lines.append(f"\n{r.dataset} {r.setting}: lmap / plain wall {r.seconds / plain.seconds:.2f} "
                             f"({r.seconds:.0f} / {plain.seconds:.0f} s), CPU {r.cpu / plain.cpu:.2f} "
                             f"({r.cpu:.0f} / {plain.cpu:.0f} s); plain: {plain.fragments} models, largest "
                             f"{plain.registered} frames, ATE {plain.ate:.3f} m")
    return lines


def parse_set(text: str) -> tuple[str, dict]:
    name, _, body = text.partition(":")
    changes = {}
    for item in filter(None, body.split(",")):
        key, _, value = item.partition("=")
        changes[key.strip()] = parse_value(value.strip())
    return name, changes


def parse_value(text: str):
    """A --set value: true/false, a JSON number or string, or else the bare text (``frame_matching=tracks``)."""
    if text in ("true", "false"):
        return text == "true"
    try:
        return json.loads(text)
    except ValueError:
        return text


def main() -> None:
    if len(sys.argv) == 9 and sys.argv[1] == "_build":
        build_main(*sys.argv[2:])
        return
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    parser.add_argument("--datasets", default="hololens-000", help="comma-separated folders of --data")
    parser.add_argument("--configs", default=",".join(s for s in SETTINGS if s != "combo"),
                        help="comma-separated setting names (--list), in order; 'default' first for the deltas")
    parser.add_argument("--set", action="append", default=[], metavar="NAME:PATH=VALUE,...",
                        help="define (or replace) a setting, e.g. combo:keyframes.max_gap=5,sfm.pairs_per_frame=12")
    parser.add_argument("--reuse", action="store_true",
                        help="build the first setting cold, the others from a copy of its OUT (unchanged steps reused)")
    parser.add_argument("--plain", action="store_true", help="also run plain pycolmap (the issue's baseline)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--work", type=Path, help="work folder (kept); default: a temporary one, removed")
    parser.add_argument("--table", type=Path, help="write the tables here after every build (markdown)")
    parser.add_argument("--json", type=Path, help="every figure, after every build")
    parser.add_argument("--resume", action="store_true",
                        help="take the builds --json holds (with their OUT in --work) instead of running them again")
    parser.add_argument("--list", action="store_true", help="print the settings and exit")
    args = parser.parse_args()
    for text in args.set:
        name, changes = parse_set(text)
        SETTINGS[name] = changes
    if args.list:
        for name, changes in SETTINGS.items():
            print(f"{name:<20} {changes or '(defaults)'}")
        return
    names = [n for n in args.configs.split(",") if n]
    unknown = [n for n in names if n not in SETTINGS]
    if unknown:
        raise SystemExit(f"unknown settings {unknown}; --list shows them, --set defines one")
    work = (args.work or Path(tempfile.mkdtemp(prefix="sweep-cost-"))).resolve()
    work.mkdir(parents=True, exist_ok=True)
    data = args.data.resolve()
    print(f"work folder {work}; {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}", flush=True)
    results: dict[str, list[Result]] = {}
    earlier: dict[tuple[str, str], Result] = {}  # --resume: the builds --json holds already (not run again)
    if args.resume and args.json and args.json.exists():
        for dataset, rows in json.loads(args.json.read_text()).items():
            earlier.update({(dataset, r["setting"]): Result(**r) for r in rows if not r["error"]
                            and (work / dataset / r["setting"] / "out").is_dir()})

    def write_out() -> None:
        text = []
        for dataset, rows in results.items():
            text += [f"\n## {dataset} ({time.strftime('%H:%M UTC', time.gmtime())})", "", *table(rows)]
        text.append("\nCPU: the steps' cpu_seconds from the manifest (* reused: the first build's); "
                    "CPU s: the whole child (wait4).")
        if args.table:
            args.table.write_text("\n".join(text) + "\n")
        if args.json:
            args.json.write_text(json.dumps({d: [asdict(r) for r in rows] for d, rows in results.items()},
                                            indent=1, default=str) + "\n")
        return text

    try:
        for dataset in (d for d in args.datasets.split(",") if d):
            rows = results.setdefault(dataset, [])
            base_out, base = None, None
            for name in names:
                result = earlier.get((dataset, name))
                if result is None:
                    result = run_build(dataset, data, name, SETTINGS[name], work, args.seed, base_out, base)
                rows.append(result)
                if result.error and name == names[0]:
                    print(f"{dataset}: the first setting failed, the others skipped", flush=True)
                    break
                print(f"{dataset} {name}: wall {result.seconds:.0f} s, CPU {result.cpu:.0f} s, "
                      f"{result.registered}/{result.frames} registered, ATE {result.ate:.3f} m, "
                      f"{result.landmarks} landmarks, {result.points} points {result.error}", flush=True)
                if args.reuse and base_out is None and not result.error:
                    base_out, base = work / dataset / name / "out", result
                elif not args.reuse and args.work is None:
                    shutil.rmtree(work / dataset / name, ignore_errors=True)
                write_out()
            if args.plain:
                rows.append(run_plain_baseline(dataset, data, work))
                print(f"{dataset} plain: wall {rows[-1].seconds:.0f} s, CPU {rows[-1].cpu:.0f} s "
                      f"{rows[-1].error}", flush=True)
                write_out()
    finally:
        print("\n".join(write_out()), flush=True)
        print(f"load average at the end {os.getloadavg()[0]:.1f}")
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
