"""Ownership of output folders (issue 12, items 1-2): lmap deletes or replaces only what it can prove it wrote,
one writer per OUT, and a publish that leaves OUT or its predecessor at every instant (``mapper.outdir``).

Most cases run the outdir functions on folders made by lmap's own claim/publish; the CLI runs use one small
real build of the sample (12 frames, ~10 s) and ``lmap detect`` (< 1 s)."""

from __future__ import annotations

import json
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
from click.testing import CliRunner

from mapper import outdir
from mapper.cli import main

ROOT = Path(__file__).resolve().parents[1]
CAMERA = "PINHOLE 540 360 495.57,495.48,270.0,169.69"


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def tree(folder: Path) -> dict[str, bytes | None]:
    """Every entry below ``folder`` with its bytes (None for folders): for byte-for-byte comparisons."""
    return {p.relative_to(folder).as_posix(): (None if p.is_dir() else p.read_bytes())
            for p in sorted(folder.rglob("*"))}


def user_folder(path: Path, files: dict[str, str]) -> dict[str, bytes | None]:
    for name, text in files.items():
        (path / name).parent.mkdir(parents=True, exist_ok=True)
        (path / name).write_text(text)
    return tree(path)


def make_output(out: Path, kind: str = outdir.KIND_BUILD, text: str = "v1") -> str:
    """A real lmap output made through claim + publish; returns its build id."""
    with outdir.claim(out, kind) as claim:
        (claim.staging / "result.txt").write_text(text)
        (claim.staging / "sparse").mkdir()
        if kind == outdir.KIND_BUILD:
            (claim.staging / "manifest.json").write_text(json.dumps({"tool": outdir.TOOL,
                                                                     "build_id": claim.build_id}))
        claim.publish()
        return claim.build_id


def marker_id(folder: Path) -> str | None:
    marker = outdir.read_marker(folder)
    return marker["build_id"] if marker else None


def one_error_line(result) -> str:
    assert result.exit_code == 1, result.output
    lines = [line for line in result.output.splitlines() if line.startswith("error: ")]
    assert len(lines) == 1 and "Traceback" not in result.output, result.output
    return lines[0]


def refused_build(sample_dir: Path, out: Path) -> str:
    """A build that must stop before any work (6 frames, so that a wrong acceptance stays cheap)."""
    return one_error_line(run("build", sample_dir / "images", "--camera", CAMERA, "--frames", "0:6", "-o", out,
                              "--quiet"))


@dataclass
class ConcurrentRun:
    """What a second build into the same OUT did while the fixture's build ran."""

    holder_pid: int
    staged_id: str | None  # the running build's staging marker, before the second build
    staged_id_after: str | None  # ... and after it
    line: str  # the second build's error line
    seconds: float  # how long the second build took to refuse


@pytest.fixture(scope="module")
def concurrent_build(tmp_path_factory, sample_dir) -> tuple[Path, ConcurrentRun]:
    """One real build of 12 frames (~10 s) in a child process; while it runs, a second build into the same OUT
    (the one build of this file, so that the concurrency case costs nothing extra)."""
    out = tmp_path_factory.mktemp("ownership") / "out"
    staging = out.with_name("out.partial")
    first = subprocess.Popen([sys.executable, "-m", "mapper.cli", "build", str(sample_dir / "images"), "--camera",
                              CAMERA, "--frames", "0:12", "-o", str(out), "--quiet"], cwd=ROOT,
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 120
        while time.time() < deadline and not any(staging.glob("walks/*/database.db")) and first.poll() is None:
            time.sleep(0.02)
        staged = marker_id(staging)
        started = time.perf_counter()
        line = refused_build(sample_dir, out)
        run = ConcurrentRun(holder_pid=first.pid, staged_id=staged, staged_id_after=marker_id(staging), line=line,
                            seconds=time.perf_counter() - started)
    finally:
        _, stderr = first.communicate(timeout=300)
    assert first.returncode == 0, stderr
    return out, run


@pytest.fixture(scope="module")
def small_build(concurrent_build) -> Path:
    return concurrent_build[0]


# ------------------------------------------------------------------------------------------- ownership


def test_a_build_is_marked_and_its_manifest_carries_the_marker(small_build):
    marker = outdir.read_marker(small_build)
    manifest = json.loads((small_build / "manifest.json").read_text())
    assert marker["tool"] == manifest["tool"] == "landmark-mapper" and marker["kind"] == "build"
    assert marker["complete"] is True and manifest["build_id"] == marker["build_id"]
    assert "map.lmap" in marker["files"] and "sparse/" in marker["files"] and "logs/pycolmap.log" in marker["files"]
    assert outdir.why_not_replaceable(small_build, outdir.KIND_BUILD) is None
    leftovers = {p.name for p in small_build.parent.iterdir()} - {"out"}
    assert leftovers == set(), "no out.partial, out.old, out.lock or journal after a finished build"


def test_folder_with_a_foreign_manifest_survives_byte_for_byte(tmp_path, sample_dir):
    web = tmp_path / "site"
    web.mkdir()
    before = user_folder(web, {"manifest.json": '{"name": "my-web-app", "start_url": "/"}',
                               "index.html": "<h1>mine</h1>", "assets/app.js": "console.log(1)"})
    line = refused_build(sample_dir, web)
    assert str(web) in line and "manifest.json is not lmap's" in line and "choose another -o" in line
    assert tree(web) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["site"]  # no staging folder, no lock left behind


def test_lmap_looking_manifest_without_the_build_files_is_refused(tmp_path):
    folder = tmp_path / "out"
    folder.mkdir()
    before = user_folder(folder, {"manifest.json": json.dumps({"tool": "landmark-mapper"}), "notes.txt": "x"})
    assert "no sparse/" in outdir.why_not_replaceable(folder, outdir.KIND_BUILD)
    (folder / "sparse").mkdir()
    assert "notes.txt, which lmap did not write" in outdir.why_not_replaceable(folder, outdir.KIND_BUILD)
    assert tree(folder) == before | {"sparse": None}


def test_user_partial_folder_survives(tmp_path, sample_dir):
    out, partial = tmp_path / "out", tmp_path / "out.partial"
    partial.mkdir()
    before = user_folder(partial, {"draft.md": "my work", "data/a.bin": "\x00\x01"})
    line = refused_build(sample_dir, out)
    assert str(partial) in line and "not an lmap staging folder" in line and "move it away" in line
    assert tree(partial) == before and not out.exists()


def test_an_empty_folder_is_used_and_a_new_one_made(tmp_path):
    (tmp_path / "empty").mkdir()
    for name in ("empty", "new/deeper"):
        new_id = make_output(tmp_path / name)
        assert marker_id(tmp_path / name) == new_id and (tmp_path / name / "result.txt").read_text() == "v1"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty", "new"]


def test_an_output_named_like_a_staging_folder_is_not_taken_for_one(tmp_path):
    make_output(tmp_path / "out.partial")  # someone's `lmap build -o out.partial`
    before = tree(tmp_path / "out.partial")
    with pytest.raises(outdir.OwnershipError, match="out.partial is lmap output made for .*out.partial, not a "
                                                    "staging folder of .*out; move it away"):
        make_output(tmp_path / "out")
    assert tree(tmp_path / "out.partial") == before


def test_user_old_folder_survives_every_publish(tmp_path, monkeypatch):
    out, old = tmp_path / "out", tmp_path / "out.old"
    old.mkdir()
    before = user_folder(old, {"keep.txt": "the user's, not lmap's"})
    first = make_output(out)
    second = make_output(out, text="v2")  # RENAME_EXCHANGE (this file system has it): OUT.old is never looked at
    assert marker_id(out) == second != first and (out / "result.txt").read_text() == "v2"
    assert tree(old) == before

    monkeypatch.setattr(outdir, "exchange", lambda a, b: False)  # a file system without RENAME_EXCHANGE
    with pytest.raises(outdir.OwnershipError, match="out.old exists .* move it away"):
        make_output(out, text="v3")
    assert tree(old) == before and marker_id(out) == second  # OUT untouched
    assert (tmp_path / "out.partial" / "result.txt").read_text() == "v3"  # the new output kept, complete


def test_detect_into_a_user_folder_is_refused(tmp_path, sample_dir):
    folder = tmp_path / "mine"
    folder.mkdir()
    before = user_folder(folder, {"detections.jsonl": '{"mine": 1}\n', "tracks.npz": "not numpy", "notes.txt": "x"})
    line = one_error_line(run("detect", sample_dir / "images", "--frames", "0:6", "-o", folder, "--quiet"))
    assert str(folder) in line and "notes.txt, which lmap did not write" in line
    assert tree(folder) == before and sorted(p.name for p in tmp_path.iterdir()) == ["mine"]


def test_detect_replaces_only_its_own_output(tmp_path, sample_dir, small_build):
    out = tmp_path / "d"
    assert run("detect", sample_dir / "images", "--frames", "0:6", "-o", out, "--quiet").exit_code == 0
    first = marker_id(out)
    result = run("detect", sample_dir / "images", "--frames", "0:8", "-o", out, "--quiet")
    assert result.exit_code == 0 and f"wrote: {out / 'detections.jsonl'}" in result.output, result.output
    assert marker_id(out) != first and len((out / "detections.jsonl").read_text().splitlines()) == 8
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d"]
    before = tree(small_build)  # detect never replaces a build
    line = one_error_line(run("detect", sample_dir / "images", "--frames", "0:6", "-o", small_build, "--quiet"))
    assert "is lmap build output, not detect output" in line and tree(small_build) == before


def test_a_file_added_to_a_build_stops_its_replacement(tmp_path, small_build, sample_dir):
    out = tmp_path / "out"
    shutil.copytree(small_build, out)
    (out / "results.jsonl").write_text('{"image": "q.jpg"}\n')
    before = tree(out)
    line = refused_build(sample_dir, out)
    assert "holds results.jsonl, which lmap did not write" in line
    assert tree(out) == before
    (out / "results.jsonl").unlink()
    (out / ".report.html.k2j4_x.tmp").write_text("<ht")  # a killed `lmap report`'s temporary file is lmap's
    assert outdir.why_not_replaceable(out, outdir.KIND_BUILD) is None


def test_builds_of_earlier_versions_without_the_marker(tmp_path, small_build):
    """Accepted: manifest tool landmark-mapper + sparse/ + only build file names; marked just before the swap."""
    out = tmp_path / "out"
    shutil.copytree(small_build, out)
    (out / outdir.MARKER_FILE).unlink()
    for name in ("walks", "steps"):  # the step layout came after the marker: no earlier version wrote these
        shutil.rmtree(out / name)
    manifest = json.loads((out / "manifest.json").read_text())
    del manifest["build_id"]
    (out / "manifest.json").write_text(json.dumps(manifest))
    assert outdir.why_not_replaceable(out, outdir.KIND_BUILD) is None
    new_id = make_output(out)
    assert marker_id(out) == new_id and not (tmp_path / "out.partial").exists()

    detect = tmp_path / "det"
    detect.mkdir()
    user_folder(detect, {"detections.jsonl": "", "tracks.npz": "", "detections_contact_sheet.png": "",
                         "overlays/f.jpg": ""})
    assert outdir.why_not_replaceable(detect, outdir.KIND_DETECT) is None
    (detect / "todo.txt").write_text("mine")
    assert "todo.txt" in outdir.why_not_replaceable(detect, outdir.KIND_DETECT)


def test_foreign_lock_file_and_symlinked_out_are_refused(tmp_path):
    out = tmp_path / "out"
    (tmp_path / "out.lock").write_text("my lock notes")
    with pytest.raises(outdir.OwnershipError, match="out.lock exists and is not lmap's lock file"):
        make_output(out)
    assert (tmp_path / "out.lock").read_text() == "my lock notes" and not out.exists()
    target = tmp_path / "real"
    target.mkdir()
    (tmp_path / "link").symlink_to(target)
    with pytest.raises(outdir.InputError, match="is a symbolic link: give the folder it points to"):
        make_output(tmp_path / "link")


def test_dot_names_a_folder_with_a_parent(tmp_path, monkeypatch):
    (tmp_path / "here").mkdir()
    monkeypatch.chdir(tmp_path / "here")
    paths = outdir.OutPaths.of(".")
    assert paths.out == tmp_path / "here" and paths.staging == tmp_path / "here.partial"
    with pytest.raises(outdir.InputError, match="root of the file system"):
        outdir.OutPaths.of("/")


# --------------------------------------------------------------------------------------------- one writer

HOLD = """
import sys, time
from mapper import outdir
claim = outdir.claim(sys.argv[1], outdir.KIND_BUILD).__enter__()
(claim.staging / "work.txt").write_text("in progress")
print("ready", flush=True)
time.sleep(120)
"""


def test_second_build_refuses_at_once_naming_the_holder(concurrent_build):
    """A real build runs; a second one into the same OUT refuses at once, naming it, and leaves its staging alone;
    the first one finishes and publishes what it staged."""
    out, run = concurrent_build
    assert f"{out} is being written by lmap build (pid {run.holder_pid} on {socket.gethostname()}, started " in run.line
    assert run.seconds < 5
    assert run.staged_id is not None and run.staged_id_after == run.staged_id == marker_id(out)
    assert (out / "map.lmap").is_file()


def test_lock_is_released_when_its_holder_dies(tmp_path):
    out = tmp_path / "out"
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(out)], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "ready"
        with pytest.raises(outdir.BusyError, match=f"pid {holder.pid} on "):
            make_output(out)
        assert (tmp_path / "out.partial" / "work.txt").read_text() == "in progress"
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    assert (tmp_path / "out.lock").exists()  # left by the dead holder, lmap's: taken over
    new_id = make_output(out)  # and its marked staging folder, whose lock is now free, replaced
    assert marker_id(out) == new_id and sorted(p.name for p in tmp_path.iterdir()) == ["out"]


# ------------------------------------------------------------------------------------------------ publish

CUT = """
import os, sys
from pathlib import Path
from mapper import outdir
out, mode, cut = Path(sys.argv[1]), sys.argv[2], sys.argv[3]
if mode == "fallback":
    outdir.exchange = lambda a, b: False
real_rename, real_remove, real_exchange, calls = outdir.rename, outdir.remove_owned, outdir.exchange, []
def rename(a, b):
    calls.append(a)
    if cut == f"before-rename-{len(calls)}":
        os._exit(9)
    real_rename(a, b)
def remove_owned(folder, build_id):
    if cut == "before-cleanup":
        os._exit(9)
    return real_remove(folder, build_id)
outdir.rename, outdir.remove_owned = rename, remove_owned
if len(sys.argv) > 4:  # a real build through the CLI
    from mapper.cli import main
    main(sys.argv[4:], standalone_mode=False)
else:
    with outdir.claim(out, outdir.KIND_BUILD) as claim:
        (claim.staging / "result.txt").write_text("new")
        (claim.staging / "sparse").mkdir()
        (claim.staging / "manifest.json").write_text('{"tool": "landmark-mapper", "build_id": "%s"}' % claim.build_id)
        claim.publish()
"""

# (mode, where the process dies, what OUT holds after the next command's recovery)
CUTS = [("fallback", "before-rename-1", "old"), ("fallback", "before-rename-2", "new"),
        ("fallback", "before-cleanup", "new"), ("exchange", "before-cleanup", "new")]


@pytest.mark.parametrize("mode,cut,after", CUTS)
def test_kill_at_each_step_of_publish(tmp_path, mode, cut, after):
    out = tmp_path / "out"
    old_id = make_output(out, text="old")
    killed = subprocess.run([sys.executable, "-c", CUT, str(out), mode, cut], cwd=ROOT, capture_output=True,
                            text=True, timeout=60)
    assert killed.returncode == 9, killed.stderr
    # At the cut: OUT, or (between the renames) its predecessor beside a journal that names it.
    if out.is_dir():
        assert marker_id(out) is not None
    else:
        journal = outdir.read_journal(tmp_path / "out.publishing")
        assert marker_id(tmp_path / "out.old") == journal["old_id"] == old_id
        assert outdir.read_marker(tmp_path / "out.partial")["build_id"] == journal["new_id"]

    outdir.recover_if_needed(out)
    assert (out / "result.txt").read_text() == after
    assert marker_id(out) == old_id if after == "old" else marker_id(out) != old_id
    assert not (tmp_path / "out.old").exists() and not (tmp_path / "out.publishing").exists()
    make_output(out, text="next")  # the next build replaces OUT and whatever lmap left staged
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_a_cut_publish_without_its_new_output_is_rolled_back(tmp_path):
    out = tmp_path / "out"
    old_id = make_output(out, text="old")
    killed = subprocess.run([sys.executable, "-c", CUT, str(out), "fallback", "before-rename-2"], cwd=ROOT,
                            capture_output=True, text=True, timeout=60)
    assert killed.returncode == 9 and not out.exists(), killed.stderr
    shutil.rmtree(tmp_path / "out.partial")  # the new output lost (say, removed by hand)
    assert "rolled back" in outdir.recover_if_needed(out)
    assert marker_id(out) == old_id and (out / "result.txt").read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_a_journal_naming_other_builds_stops_recovery(tmp_path):
    out = tmp_path / "out"
    make_output(out)
    (tmp_path / "out.publishing").write_text(json.dumps({"tool": outdir.TOOL, "old_id": "aa", "new_id": "bb"}))
    before = tree(out)
    with pytest.raises(outdir.InputError, match="cannot finish .* delete the journal"):
        outdir.recover_if_needed(out)
    assert tree(out) == before


def test_evaluate_map_recovers_a_build_cut_between_renames(tmp_path, small_build, sample_dir):
    """A real build whose publish dies between the two renames (no RENAME_EXCHANGE): no OUT for a moment, then
    `lmap evaluate-map OUT` finishes the publish with a warning and evaluates the new build."""
    out = tmp_path / "out"
    shutil.copytree(small_build, out)
    before = marker_id(out)
    killed = subprocess.run([sys.executable, "-c", CUT, str(out), "fallback", "before-rename-2", "build",
                             str(sample_dir / "images"), "--camera", CAMERA, "--frames", "0:10", "-o", str(out),
                             "--quiet"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert killed.returncode == 9, killed.stderr
    assert not out.exists() and marker_id(tmp_path / "out.old") == before
    evaluated = subprocess.run([sys.executable, "-m", "mapper.cli", "evaluate-map", str(out), "--gt",
                                str(sample_dir / "poses.txt"), "--json"], cwd=ROOT, capture_output=True, text=True,
                               timeout=60)
    assert evaluated.returncode == 0, evaluated.stderr
    assert "warning: finished an interrupted publish" in evaluated.stderr
    assert json.loads(evaluated.stdout)["registered"] == 10  # the new build (10 frames), not the old (12)
    assert marker_id(out) != before and sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_an_unfinished_run_folder_is_never_taken_for_an_output(tmp_path):
    """A staging folder lists no files, so it proves nothing about what else it holds (a failed build renamed to
    OUT, then a user's file added): refused, the user's file survives."""
    out = tmp_path / "out"
    with outdir.claim(out, outdir.KIND_BUILD) as claim:
        (claim.staging / "manifest.json").write_text(json.dumps({"tool": outdir.TOOL, "build_id": claim.build_id,
                                                                 "status": "failed"}))
        staged = claim.staging
    staged.rename(out)
    (out / "notes.txt").write_text("mine")
    with pytest.raises(outdir.OwnershipError, match="unfinished lmap run"):
        make_output(out, text="next")
    assert (out / "notes.txt").read_text() == "mine"


def test_a_failure_to_remove_the_previous_output_does_not_undo_the_publish(tmp_path, monkeypatch):
    out = tmp_path / "out"
    make_output(out, text="old")

    def refuse(folder, build_id):
        raise PermissionError(13, "Permission denied", str(folder))

    monkeypatch.setattr(outdir, "remove_owned", refuse)
    new_id = make_output(out, text="new")  # no error: the new output is OUT
    assert (out / "result.txt").read_text() == "new" and marker_id(out) == new_id
    assert not (tmp_path / "out.publishing").exists()
