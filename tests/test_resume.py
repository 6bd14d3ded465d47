"""Steps and resume (issue 13, item 4): one runner fingerprints every step by its options, its inputs' content and
the steps it reads from, reuses what matches from a failed run's OUT.partial or from the published OUT, and runs
the rest; ``--fresh`` reuses nothing; a re-run never touches the published OUT before it publishes.

The runner cases use small step functions on real files (and a real COLMAP database); the build cases run real
builds of the first frames of samples/hololens-000 with fewer SIFT features (a few seconds each)."""

from __future__ import annotations

import hashlib
import json
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pycolmap
import pytest
from click.testing import CliRunner

from export.buildfiles import build_output
from mapper import build as build_module
from mapper import outdir
from mapper.build import BuildOptions, build, walk_label
from mapper.cli import main
from mapper.errors import InputError
from mapper.sfm import SfmOptions
from mapper.steps import Content, Step, StepRunner, read_record

FRAMES = 8  # of the sample: enough for a model with a landmark and a ground
WALK_STEPS = ("features", "matching", "mapping", "detect_landmarks")


def tree(folder: Path) -> dict[str, tuple]:
    """Every entry below ``folder``: (sha256, size, mtime_ns, inode) of each file, None for folders."""
    entries = {}
    for path in sorted(folder.rglob("*")):
        status = path.stat()
        entries[path.relative_to(folder).as_posix()] = None if path.is_dir() else (
            hashlib.sha256(path.read_bytes()).hexdigest(), status.st_size, status.st_mtime_ns, status.st_ino)
    return entries


# ------------------------------------------------------------------------------------------------- the runner


def copy_step(calls: list):
    """A step that writes its input file's bytes, upper-cased when its option says so, into out.txt."""

    def run(options, inputs, out: Path) -> dict:
        calls.append(options)
        text = inputs["source"].read_text()
        (out / "out.txt").write_text(text.upper() if options["upper"] else text)
        return {"figures": {"bytes": len(text)}}

    return run


def summing_step(calls: list):
    def run(_options, inputs, out: Path) -> dict:
        calls.append(1)
        (out / "sum.txt").write_text(str(len(inputs["upstream"].read_text())))
        return {}

    return run


def run_pair(staging: Path, source: Path, upper: bool, calls: list, sources=(), fresh: bool = False) -> StepRunner:
    runner = StepRunner(staging, sources=sources, fresh=fresh, versions={"lmap": "test"})
    runner.begin()
    walk = staging / "walks" / "w"
    runner.run(Step(name="copy", walk="w", out_dir=walk, run=copy_step(calls), options={"upper": upper},
                    inputs={"source": source}, outputs=("out.txt",)))
    runner.run(Step(name="sum", out_dir=staging, run=summing_step(calls), inputs={"upstream": walk / "out.txt"},
                    after=("copy",), outputs=("sum.txt",)))
    runner.finish()
    return runner


def statuses(runner: StepRunner) -> dict[str, str]:
    return {e["step"]: e["status"] for e in runner.entries}


def test_a_step_is_reused_while_its_options_inputs_and_upstream_match(tmp_path):
    staging, source = tmp_path / "staging", tmp_path / "input.txt"
    staging.mkdir()
    source.write_text("abc")
    calls: list = []
    assert statuses(run_pair(staging, source, False, calls)) == {"copy": "ran", "sum": "ran"}
    again = run_pair(staging, source, False, calls)
    assert statuses(again) == {"copy": "reused", "sum": "reused"} and len(calls) == 2
    assert again.entries[0]["reused_from"] == "OUT.partial" and len(again.entries[0]["fingerprint"]) == 64
    assert statuses(run_pair(staging, source, True, calls)) == {"copy": "ran", "sum": "ran"}  # an option
    assert (staging / "walks" / "w" / "out.txt").read_text() == "ABC"
    source.write_text("abd")  # same size, other bytes: the content decides, not the name or the size
    assert statuses(run_pair(staging, source, True, calls)) == {"copy": "ran", "sum": "ran"}
    assert statuses(run_pair(staging, source, True, calls, fresh=True)) == {"copy": "ran", "sum": "ran"}
    record = read_record(staging / "walks" / "w" / "steps" / "copy.json")
    assert record["record"] == {"figures": {"bytes": 3}} and record["outputs"] == ["out.txt"]


def test_an_output_changed_after_its_step_makes_it_run_again(tmp_path):
    staging, source = tmp_path / "staging", tmp_path / "input.txt"
    staging.mkdir()
    source.write_text("abc")
    calls: list = []
    run_pair(staging, source, False, calls)
    (staging / "walks" / "w" / "out.txt").write_text("xyz")  # same size, new mtime
    assert statuses(run_pair(staging, source, False, calls)) == {"copy": "ran", "sum": "reused"}
    assert (staging / "walks" / "w" / "out.txt").read_text() == "abc"


def test_a_step_cut_short_leaves_no_record_and_its_leftovers_go(tmp_path):
    staging, source = tmp_path / "staging", tmp_path / "input.txt"
    staging.mkdir()
    source.write_text("abc")
    calls: list = []
    run_pair(staging, source, False, calls)

    def broken(_options, _inputs, out: Path) -> dict:
        (out / "out.txt").write_text("half")
        (out / "scratch.tmp").write_text("junk")
        raise RuntimeError("killed")

    runner = StepRunner(staging, versions={"lmap": "test"})
    runner.begin()
    with pytest.raises(RuntimeError):
        runner.run(Step(name="copy", walk="w", out_dir=staging / "walks" / "w", run=broken, options={"upper": True},
                        inputs={"source": source}, outputs=("out.txt",)))
    assert not (staging / "walks" / "w" / "steps" / "copy.json").exists()  # the earlier record went first
    (staging / "report.html").write_text("a failed run's page")
    StepRunner(staging).begin()  # the next run keeps only what a record vouches for
    assert not (staging / "walks" / "w" / "scratch.tmp").exists() and not (staging / "report.html").exists()
    assert (staging / "steps" / "sum.json").exists() and (staging / "sum.txt").exists()
    assert not (staging / "walks" / "w" / "out.txt").exists()


def test_reuse_from_a_published_folder_copies_and_leaves_it_as_it_was(tmp_path):
    published, staging, source = tmp_path / "out", tmp_path / "staging", tmp_path / "input.txt"
    published.mkdir()
    staging.mkdir()
    source.write_text("abc")
    calls: list = []
    run_pair(published, source, False, calls)
    before = tree(published)
    runner = run_pair(staging, source, False, calls, sources=[published])
    assert statuses(runner) == {"copy": "reused", "sum": "reused"} and len(calls) == 2
    assert runner.entries[0]["reused_from"] == "OUT"
    assert tree(published) == before
    copied, original = tree(staging), tree(published)
    for name in ("walks/w/out.txt", "sum.txt"):
        assert copied[name][:3] == original[name][:3] and copied[name][3] != original[name][3]  # a copy, not a link
    (staging / "walks" / "w" / "out.txt").write_text("changed in the new build")
    assert tree(published) == before


def test_records_of_steps_a_build_no_longer_has_go_with_their_outputs(tmp_path):
    staging, source = tmp_path / "staging", tmp_path / "input.txt"
    staging.mkdir()
    source.write_text("abc")
    run_pair(staging, source, False, [])
    runner = StepRunner(staging, versions={"lmap": "test"})
    runner.begin()
    runner.run(Step(name="copy", walk="v", out_dir=staging / "walks" / "v", run=copy_step([]),
                    options={"upper": False}, inputs={"source": source}, outputs=("out.txt",)))
    runner.finish()
    assert sorted(p.relative_to(staging).as_posix() for p in staging.rglob("*") if p.is_file()) == [
        "walks/v/out.txt", "walks/v/steps/copy.json"]


def test_an_sqlite_output_stays_intact_when_colmap_opens_it_and_not_when_it_changes(tmp_path):
    """COLMAP commits on every open (the header's change counter and the mtime move): that is not a change."""
    staging = tmp_path / "staging"
    staging.mkdir()

    def make_database(_options, _inputs, out: Path) -> dict:
        pycolmap.Database.open(out / "database.db").close()
        return {}

    def step() -> Step:
        return Step(name="db", out_dir=staging, run=make_database, outputs=("database.db",))

    runner = StepRunner(staging)
    runner.run(step())
    before = (staging / "database.db").read_bytes()
    pycolmap.Database.open(staging / "database.db").close()
    assert (staging / "database.db").read_bytes() != before  # COLMAP did write
    runner = StepRunner(staging)
    runner.begin()
    runner.run(step())
    assert runner.entries[-1]["status"] == "reused"
    connection = sqlite3.connect(staging / "database.db")
    with connection:
        connection.execute("CREATE TABLE notes (text TEXT)")  # a real change, still in the write-ahead log
    try:
        runner = StepRunner(staging)
        runner.run(step())
        assert runner.entries[-1]["status"] == "ran"  # the log's pending change counts
        assert not (staging / "database.db-wal").exists() or (staging / "database.db-wal").stat().st_size == 0
    finally:
        connection.close()
    pycolmap.Database.open(staging / "database.db").close()
    with sqlite3.connect(staging / "database.db") as connection:
        connection.execute("CREATE TABLE notes (text TEXT)")
    connection.close()  # checkpointed into the file itself
    runner = StepRunner(staging)
    runner.begin()
    runner.run(step())
    assert runner.entries[-1]["status"] == "ran"


def test_an_in_memory_input_enters_through_its_digest(tmp_path):
    seen = []
    runner = StepRunner(tmp_path)
    for digest in ("a", "a", "b"):
        runner.run(Step(name="m", out_dir=tmp_path, run=lambda _o, i, _out: seen.append(i["value"]) or {},
                        inputs={"value": Content(object(), digest)}))
    assert len(seen) == 2 and [e["status"] for e in runner.entries] == ["ran", "reused", "ran"]


def test_the_walk_label_is_the_input_s_name(tmp_path):
    (tmp_path / "site 3" / "images").mkdir(parents=True)
    (tmp_path / "run.bag").write_text("")
    assert walk_label(tmp_path / "site 3" / "images") == "site_3"  # a generic folder name takes its parent's
    assert walk_label(tmp_path / "run.bag") == "run"
    assert walk_label(tmp_path / "site 3") == "site_3" and walk_label("/tmp/ü") == "walk"


# ------------------------------------------------------------------------------------------- outdir: keep it


def test_a_failed_build_s_staging_folder_is_kept_for_a_resume_and_removed_for_a_fresh_one(tmp_path):
    out = tmp_path / "out"
    with outdir.claim(out, outdir.KIND_BUILD) as claim:
        (claim.staging / "walks").mkdir()
        (claim.staging / "walks" / "kept.txt").write_text("a step's output")
        first = claim.build_id
    with outdir.claim(out, outdir.KIND_BUILD, resume=True) as claim:
        assert claim.resumed_from == first and claim.build_id != first
        assert (claim.staging / "walks" / "kept.txt").read_text() == "a step's output"
        assert outdir.read_marker(claim.staging)["resumed_from"] == first
        assert claim.previous_build() is None  # nothing published yet
    with outdir.claim(out, outdir.KIND_BUILD, resume=False) as claim:
        assert claim.resumed_from is None and not (claim.staging / "walks").exists()
    # A detect run's staging folder is never a build's cache; a folder without lmap's marker is still refused.
    shutil.rmtree(out.with_name("out.partial"))
    with outdir.claim(out, outdir.KIND_DETECT) as claim:
        (claim.staging / "detections.jsonl").write_text("")
    with outdir.claim(out, outdir.KIND_BUILD, resume=True) as claim:
        assert claim.resumed_from is None and not (claim.staging / "detections.jsonl").exists()
    shutil.rmtree(out.with_name("out.partial"))
    out.with_name("out.partial").mkdir()
    (out.with_name("out.partial") / "mine.txt").write_text("a user's")
    with pytest.raises(outdir.OwnershipError):
        with outdir.claim(out, outdir.KIND_BUILD, resume=True):
            pass
    assert (out.with_name("out.partial") / "mine.txt").read_text() == "a user's"


# ------------------------------------------------------------------------------------------------ real builds


def sample_options(**sfm) -> BuildOptions:
    root = Path(__file__).resolve().parents[1] / "samples" / "hololens-000"
    options = BuildOptions(calibration=str(root / "K.txt"), align_to=str(root / "poses.txt"), progress=False,
                           sfm=SfmOptions(max_num_features=1024, **sfm))
    options.traversal.max_frames = FRAMES
    return options


def step_status(out: Path) -> dict[str, str]:
    manifest = json.loads((out / "manifest.json").read_text())
    return {s["step"]: s["status"] for s in manifest["steps"] if s["fingerprint"]}


def map_rows(out: Path) -> list[str]:
    """The map file's content, without the time it was written."""
    with sqlite3.connect(out / "map.lmap") as connection:
        return [line for line in connection.iterdump() if "built_unix" not in line]


def fail_landmarks(monkeypatch):
    def broken(*_args, **_kwargs):
        raise InputError("injected failure in the landmark step")

    monkeypatch.setattr(build_module, "build_landmarks", broken)


@pytest.fixture(scope="module")
def walk(tmp_path_factory, sample_dir) -> Path:
    """The sample's first frames, copied so that a test may change one."""
    folder = tmp_path_factory.mktemp("walk") / "walk"
    folder.mkdir()
    for path in sorted((sample_dir / "images").iterdir())[:FRAMES]:
        shutil.copy(path, folder / path.name)
    return folder


@pytest.fixture(scope="module")
def resumed(walk, tmp_path_factory) -> Path:
    """A build that failed in the landmark step, then the same build again: published."""
    out = tmp_path_factory.mktemp("resume") / "out"
    with pytest.MonkeyPatch.context() as monkeypatch:
        fail_landmarks(monkeypatch)
        with pytest.raises(InputError, match="injected failure"):
            build(walk, out, sample_options())
    staging = out.with_name("out.partial")
    failed = json.loads((staging / "manifest.json").read_text())
    assert failed["failure"]["stage"] == "landmarks_and_map"
    assert {s["stage"]: s.get("status") for s in failed["stages"] if s["stage"] in WALK_STEPS} == dict.fromkeys(
        WALK_STEPS, "ran")
    assert (staging / "walks" / "walk" / "steps" / "mapping.json").is_file()
    build(walk, out, sample_options())
    return out


def test_a_build_failed_in_the_landmark_step_resumes_from_it(resumed):
    status = step_status(resumed)
    # Every step before the landmark step is reused (alignment too: it had finished), the rest runs.
    order = list(status)
    before, after = order[:order.index("landmarks_and_map")], order[order.index("landmarks_and_map"):]
    assert set(WALK_STEPS) | {"alignment"} <= set(before) and after == ["landmarks_and_map", "write_outputs"]
    assert status == {**dict.fromkeys(before, "reused"), **dict.fromkeys(after, "ran")}
    manifest = json.loads((resumed / "manifest.json").read_text())
    features = next(s for s in manifest["steps"] if s["step"] == "features")
    assert features["reused_from"] == "OUT.partial" and features["seconds"] < features["seconds_when_run"]
    assert manifest["counts"]["registered_frames"] == FRAMES and manifest["landmarks"]["landmarks"] >= 1
    assert build_output(resumed, manifest, "database") == resumed / "walks" / "walk" / "database.db"
    assert not resumed.with_name("out.partial").exists()
    assert CliRunner().invoke(main, ["validate", str(resumed / "map.lmap")]).exit_code == 0


def test_a_published_out_is_untouched_by_a_re_run_that_fails(resumed, walk, monkeypatch):
    before = tree(resumed)
    options = sample_options()
    options.landmarks.min_view_points += 1  # the landmark step must run again, and fails
    fail_landmarks(monkeypatch)
    with pytest.raises(InputError, match="injected failure"):
        build(walk, resumed, options)
    assert tree(resumed) == before
    staging = resumed.with_name("out.partial")
    failed = json.loads((staging / "manifest.json").read_text())
    stages = [s["stage"] for s in failed["stages"]]
    assert stages[-1] == "landmarks_and_map" and failed["stages"][-1]["failed"]
    assert {s.get("status") for s in failed["stages"][1:-1]} == {"reused"}  # every step before it, copied from OUT
    assert ">reused<" in (staging / "report.html").read_text()  # the failed build's page says so too
    monkeypatch.undo()
    shutil.rmtree(staging)


@pytest.mark.slow
def test_fresh_re_runs_everything_and_gives_the_resumed_result(resumed, walk, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(resumed, out)  # an earlier finished build of this OUT, every step reusable
    options = sample_options()
    options.fresh = True
    build(walk, out, options)
    assert set(step_status(out).values()) == {"ran"}
    # The resumed build equals a fresh one: same seed, bitwise the same SfM; the map file apart from its time.
    assert (out / "keyframes.txt").read_text() == (resumed / "keyframes.txt").read_text()
    assert map_rows(out) == map_rows(resumed)


@pytest.mark.slow
def test_one_changed_frame_re_runs_what_depends_on_the_frames(resumed, walk, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(resumed, out)  # an earlier finished build of this OUT (copied: the marker names its folder)
    changed = tmp_path / "walk"
    shutil.copytree(walk, changed)
    frame = sorted(changed.iterdir())[4]
    data = bytearray(frame.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one byte of the JPEG's entropy-coded data
    frame.write_bytes(bytes(data))
    build(changed, out, sample_options())
    status = step_status(out)
    assert {s: status[s] for s in WALK_STEPS} == dict.fromkeys(WALK_STEPS, "ran")


@pytest.mark.slow
def test_one_changed_sift_option_re_runs_sfm_but_not_the_detector(resumed, walk, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(resumed, out)
    build(walk, out, sample_options(sift_peak_threshold=0.003))
    status = step_status(out)
    assert {s: status[s] for s in ("features", "matching", "mapping")} == dict.fromkeys(("features", "matching",
                                                                                         "mapping"), "ran")
    assert status["detect_landmarks"] == "reused"


@pytest.mark.slow
def test_a_build_killed_in_the_landmark_step_resumes_from_it(walk, sample_dir, tmp_path):
    """SIGKILL, not an exception: no failed report, no record of the step it was in, whatever it had half written."""
    out = tmp_path / "out"
    args = [sys.executable, "-m", "mapper.cli", "build", str(walk), "--calibration", str(sample_dir / "K.txt"),
            "--align-to", str(sample_dir / "poses.txt"), "--max-frames", str(FRAMES), "-o", str(out), "--quiet"]
    process = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                               cwd=Path(__file__).resolve().parents[1])
    manifest = out.with_name("out.partial") / "manifest.json"
    deadline = time.time() + 600
    while time.time() < deadline and process.poll() is None:
        try:
            stages = json.loads(manifest.read_text())["stages"]
        except (OSError, ValueError, KeyError):
            stages = []
        if stages and stages[-1]["stage"] == "landmarks_and_map" and stages[-1].get("running"):
            process.send_signal(signal.SIGKILL)
            break
        time.sleep(0.02)
    assert process.wait() == -signal.SIGKILL, "the build ended before its landmark step could be cut"
    assert not out.exists()
    result = CliRunner().invoke(main, args[3:])
    assert result.exit_code == 0, result.output
    status = step_status(out)
    order = list(status)
    assert {status[s] for s in order[:order.index("landmarks_and_map")]} == {"reused"}
    assert {status[s] for s in order[order.index("landmarks_and_map"):]} == {"ran"}
