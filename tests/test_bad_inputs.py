"""Bad inputs, each the way a user hits it: one ``error:`` line and exit 1 (never a traceback, never a hang).

Every class of traceback and hang found by running each command on a battery of bad inputs (binary and empty
files, folders and FIFOs in place of files, NaN, odd calibration values, records and manifests missing a field,
outputs under a file or under /proc) has a case here. FIFO cases run ``lmap`` in a subprocess with a timeout, so
a regression that opens the FIFO fails the test instead of hanging the suite.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import pycolmap
from click.testing import CliRunner

from mapper import sfm
from mapper.camera import CameraModel
from mapper.cli import describe_os_error, main
from mapper.inputs import ImageFileError, ImageTooLargeError, read_image_header
from mapper.localize import query_images
from mapper.poses import format_pose_lines, read_pose_file
from mapper.traversal import open_traversal
from tests.scenes import write_room_walk

K_TEXT = "500 0 270\n0 500 180\n0 0 1\n"


def run(*args, env=None):
    return CliRunner().invoke(main, [str(a) for a in args], env=env)


def assert_one_error(result, *expected: str) -> str:
    """Exit 1 with exactly one ``error:`` line (containing each of ``expected``) and no traceback."""
    stderr = result.stderr if hasattr(result, "stderr") else ""
    assert result.exit_code == 1, (result.exit_code, result.output, result.exception)
    assert "Traceback" not in result.output, result.output
    lines = [line for line in stderr.splitlines() if line.startswith("error: ")]
    assert len(lines) == 1, stderr
    for text in expected:
        assert text in lines[0], lines[0]
    return lines[0]


CHILD = """
import json, sys
from click.testing import CliRunner
from mapper.cli import main
for args in json.loads(sys.argv[1]):
    result = CliRunner().invoke(main, args)
    print(json.dumps({"args": args, "code": result.exit_code, "stderr": result.stderr}), flush=True)
"""


def lmap_in_child(cases: list[tuple], tmp_path: Path, timeout: float = 120) -> list[dict]:
    """Run ``lmap ARGS`` for each case in one child process (one start-up for all). A FIFO opened by mistake
    blocks forever: the timeout turns that into a failure that names the case."""
    cases = [[str(a) for a in args] for args in cases]
    env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path / "cache"))
    try:
        process = subprocess.run([sys.executable, "-c", CHILD, json.dumps(cases)], capture_output=True, text=True,
                                 timeout=timeout, env=env, stdin=subprocess.DEVNULL, cwd=tmp_path)
    except subprocess.TimeoutExpired as expired:
        done = (expired.stdout or b"").decode() if isinstance(expired.stdout, bytes) else (expired.stdout or "")
        hung = cases[len(done.splitlines())]
        pytest.fail(f"lmap {' '.join(hung)} hung for more than {timeout} s (a FIFO opened?)")
    assert process.returncode == 0, process.stderr
    return [json.loads(line) for line in process.stdout.splitlines()]


def assert_one_error_line(record: dict, *expected: str) -> str:
    assert record["code"] == 1 and "Traceback" not in record["stderr"], record
    lines = [line for line in record["stderr"].splitlines() if line.startswith("error: ")]
    assert len(lines) == 1, record
    for text in expected:
        assert text in lines[0], lines[0]
    return lines[0]


def truncated_copy(source: Path, target: Path, share: float = 0.4) -> Path:
    data = source.read_bytes()
    target.write_bytes(data[:int(len(data) * share)])
    return target


def bomb_png(path: Path, width: int = 30000, height: int = 30000) -> Path:
    """A PNG whose header declares width x height grey pixels; its data is a few zero rows (never decoded here)."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    rows = zlib.compress(b"\x00" * (width + 1) * 4, 9)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0))
                     + chunk(b"IDAT", rows) + chunk(b"IEND", b""))
    return path


# ------------------------------------------------------------------------------------------ image headers

@pytest.mark.parametrize("extension", [".png", ".jpg", ".bmp", ".tif", ".pgm", ".ppm"])
def test_header_size_and_truncation(tmp_path, extension):
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (37, 53, 3), dtype=np.uint8)
    path = tmp_path / f"frame{extension}"
    cv2.imwrite(str(path), image[:, :, 0] if extension == ".pgm" else image)
    header = read_image_header(path)
    assert (header.width, header.height) == (53, 37)
    with pytest.raises(ImageFileError, match="cut short|missing"):
        read_image_header(truncated_copy(path, tmp_path / f"cut{extension}", 0.6))


def test_a_jpeg_cut_to_40_percent_is_detected_though_opencv_decodes_it(tmp_path, sample_dir):
    cut = truncated_copy(sample_dir / "images" / "00003.jpg", tmp_path / "cut.jpg")
    assert cv2.imread(str(cut)) is not None  # OpenCV decodes it, with grey rows: why the header check exists
    with pytest.raises(ImageFileError, match="end-of-image"):
        read_image_header(cut)


def test_a_png_bomb_is_refused_from_its_header(tmp_path):
    bomb = bomb_png(tmp_path / "bomb.png")
    assert bomb.stat().st_size < 200_000
    with pytest.raises(ImageTooLargeError, match="30000x30000 = 900.0 megapixels, over the limit of 50 megapixels"):
        read_image_header(bomb)
    assert read_image_header(bomb, max_pixels=None).width == 30000  # the limit is an option


def test_not_images(tmp_path):
    (tmp_path / "empty.jpg").write_bytes(b"")
    (tmp_path / "text.jpg").write_text("hello")
    (tmp_path / "dir.jpg").mkdir()
    os.mkfifo(tmp_path / "fifo.jpg")
    for name, message in [("empty.jpg", "empty"), ("text.jpg", "does not start like one"),
                          ("dir.jpg", "a folder, not a regular file"), ("fifo.jpg", "a FIFO")]:
        with pytest.raises(ImageFileError, match=message):
            read_image_header(tmp_path / name)


# ------------------------------------------------------------------------------------------ folders and lists

def test_a_folder_skips_a_fifo_a_cut_jpeg_and_a_bomb_with_warnings(tmp_path, sample_dir, capfd, monkeypatch):
    monkeypatch.setattr("mapper.console._console", None)  # warnings go to a copy of fd 2: make it capfd's
    folder = tmp_path / "frames"
    folder.mkdir()
    for name in ("00003.jpg", "00004.jpg", "00005.jpg"):
        shutil.copy(sample_dir / "images" / name, folder / name)
    os.mkfifo(folder / "00006.jpg")
    truncated_copy(sample_dir / "images" / "00007.jpg", folder / "00007.jpg")
    bomb_png(folder / "00008.png")
    traversal = open_traversal(folder)
    assert traversal.names() == ["00003.jpg", "00004.jpg", "00005.jpg"]
    warnings = capfd.readouterr().err
    assert "00006.jpg: it is a FIFO" in warnings and "00007.jpg: a JPEG cut short: its end-of-image marker (EOI) is missing" in warnings
    assert "00008.png is 30000x30000" in warnings
    assert [name for name, _ in query_images([str(folder)], tmp_path / "q")] == traversal.names()


def test_max_pixels_option_for_build_and_detect(tmp_path, sample_dir):
    for command in ("build", "detect"):
        result = run(command, sample_dir / "images", "-o", tmp_path / command, "--max-pixels", "100000")
        assert_one_error(result, "holds no usable images: 80 skipped", "540x360 = 0.2 megapixels, over the limit "
                                                                      "of 0.1 megapixels")


def test_a_list_naming_a_cut_jpeg_is_refused_with_its_line(tmp_path, sample_dir):
    shutil.copy(sample_dir / "images" / "00003.jpg", tmp_path / "a.jpg")
    truncated_copy(sample_dir / "images" / "00004.jpg", tmp_path / "b.jpg")
    (tmp_path / "list.txt").write_text("0.0 a.jpg\n0.1 b.jpg\n")
    result = run("detect", tmp_path / "list.txt", "-o", tmp_path / "out")
    assert_one_error(result, "list.txt:2:", "b.jpg", "cut short")


def test_fifos_named_directly_are_refused_without_opening_them(tmp_path, sample_dir, spaced_build):
    """As traversal (video, list or image name) for build and detect, as calibration, pose file, results and query."""
    images = sample_dir / "images"
    results = tmp_path / "results.jsonl"
    results.write_text('{"image": "00003.jpg", "localized": false}\n')
    for name in ("walk.mp4", "walk.txt", "walk.jpg", "fifo.yaml", "query.png"):
        os.mkfifo(tmp_path / name)
    fifo = tmp_path / "fifo.yaml"
    cases = [(command, tmp_path / name, "-o", tmp_path / f"out-{command}-{name}")
             for command in ("build", "detect") for name in ("walk.mp4", "walk.txt", "walk.jpg")]
    cases += [
        ("build", images, "--calibration", fifo, "-o", tmp_path / "o1", "--max-frames", "4"),
        ("detect", images, "--calibration", fifo, "-o", tmp_path / "o2", "--max-frames", "4"),
        ("build", images, "--calibration", sample_dir / "K.txt", "--align-to", fifo, "-o", tmp_path / "o3",
         "--max-frames", "4"),
        ("evaluate", fifo, "--gt", sample_dir / "poses.txt"),
        ("evaluate", results, "--gt", fifo),
        ("localize", spaced_build / "map.lmap", tmp_path / "query.png", "-o", tmp_path / "r.jsonl", "--quiet"),
    ]
    for record in lmap_in_child(cases, tmp_path):
        line = assert_one_error_line(record, "is a FIFO (named pipe), not a regular file")
        assert str(tmp_path) in line


# ------------------------------------------------------------------------------------------ malformed inputs

BINARY = bytes(range(256)) * 8


@pytest.mark.parametrize("command", ["build", "detect"])
def test_binary_or_nul_list_file(tmp_path, command):
    (tmp_path / "walk.txt").write_bytes(BINARY[128:] + BINARY)
    assert_one_error(run(command, tmp_path / "walk.txt", "-o", tmp_path / "o"), "walk.txt:1: not UTF-8 text")
    (tmp_path / "nul.txt").write_bytes(b"0.0 a.jpg\n\x00\x00\n")
    assert_one_error(run(command, tmp_path / "nul.txt", "-o", tmp_path / "o2"), "nul.txt:2: holds a NUL byte")


CV_YAML = ("%YAML:1.0\n---\nimage_width: {w}\nimage_height: 360\ncamera_matrix: !!opencv-matrix\n   rows: {rows}\n"
           "   cols: 3\n   dt: d\n   data: [ {fx}, 0., 270., 0., 500., 180., 0., 0., 1. ]\n")
CV_XML = ('<?xml version="1.0"?>\n<opencv_storage>\n<image_width>540</image_width>\n<image_height>360</image_height>\n'
          '<camera_matrix type_id="opencv-matrix"><rows>3</rows><cols>3</cols><dt>d</dt>\n'
          '<data>{fx} 0. 270. 0. 500. 180. 0. 0. 1.</data></camera_matrix>\n</opencv_storage>\n')
ROS = "image_width: {w}\nimage_height: 360\ncamera_matrix:\n  rows: 3\n  cols: 3\n  data: [{fx}, 0, 270, 0, 500, 180, 0, 0, 1]\n"


@pytest.mark.parametrize("name, text, message", [
    ("ros_abc.yaml", ROS.format(w="abc", fx=500), "image_width must be a whole number of pixels, got 'abc'"),
    ("ros_nan_width.yaml", ROS.format(w=".nan", fx=500), "image_width must be a positive whole number of pixels, got nan"),
    ("ros_inf_width.yaml", ROS.format(w=".inf", fx=500), "got inf"),
    ("ros_list_width.yaml", ROS.format(w="[1, 2]", fx=500), "got [1, 2]"),
    ("ros_huge_width.yaml", ROS.format(w="1e400", fx=500), "image_width"),
    ("ros_nan_fx.yaml", ROS.format(w=540, fx=".nan"), "camera_matrix holds a value that is not a finite number"),
    ("cv_abc.yaml", CV_YAML.format(w="abc", rows=3, fx="500."), "image_width must be a whole number of pixels, got 'abc'"),
    ("cv_nan_width.yaml", CV_YAML.format(w=".nan", rows=3, fx="500."), "image_width must be a positive whole"),
    ("cv_nan.yaml", CV_YAML.format(w=540, rows=3, fx=".nan"), "camera_matrix holds a value that is not a finite"),
    ("cv_rows.yaml", CV_YAML.format(w=540, rows=2, fx="500."), "'camera_matrix' is not a well-formed opencv-matrix"),
    ("cv_nan.xml", CV_XML.format(fx="nan"), "'camera_matrix' is not a well-formed opencv-matrix"),
    ("cv_truncated.xml", CV_XML.format(fx="500.")[:150], "OpenCV cannot parse it as FileStorage YAML/XML"),
    ("binary.yaml", BINARY[128:].decode("latin-1"), "not UTF-8 text"),
    ("k_nan.txt", "nan 0 270\n0 500 180\n0 0 1\n", "k_nan.txt: camera parameters must be finite numbers"),
])
def test_bad_calibration_files(tmp_path, sample_dir, name, text, message):
    path = tmp_path / name
    path.write_bytes(text.encode("latin-1") if name.startswith("binary") else text.encode())
    result = run("detect", sample_dir / "images", "--calibration", path, "-o", tmp_path / "out", "--max-frames", "3")
    line = assert_one_error(result, message)
    assert name in line


@pytest.mark.parametrize("record, message", [
    ({"image": "00003.jpg", "localized": True}, "a localized result needs field 'world_from_cam'"),
    ({"image": "00003.jpg", "localized": True, "world_from_cam": [1, 2, 3]}, "16 finite numbers"),
    ({"image": "00003.jpg", "localized": True, "world_from_cam": "abc"}, "16 finite numbers"),
    ([1, 2, 3], "a result is a JSON object"),
    (3, "a result is a JSON object"),
    ({"image": 5, "localized": False}, "field 'image' must be the query's name"),
    ({"image": "00003.jpg", "localized": "no"}, "field 'localized' must be true or false"),
    ({"image": "00003.jpg", "localized": False, "time_ms": "fast"}, "field 'time_ms' must be a number"),
])
def test_results_records_missing_or_wrong_fields(tmp_path, sample_dir, record, message):
    path = tmp_path / "results.jsonl"
    path.write_text(json.dumps({"image": "00004.jpg", "localized": False}) + "\n" + json.dumps(record) + "\n")
    assert_one_error(run("evaluate", path, "--gt", sample_dir / "poses.txt"), "results.jsonl:2:", message)


def test_results_with_nan_and_binary_results(tmp_path, sample_dir):
    path = tmp_path / "nan.jsonl"
    path.write_text('{"image": "00003.jpg", "localized": true, "world_from_cam": [NaN' + ", 0" * 15 + "]}\n")
    assert_one_error(run("evaluate", path, "--gt", sample_dir / "poses.txt"), "nan.jsonl:1:", "16 finite numbers")
    (tmp_path / "binary.jsonl").write_bytes(BINARY[128:])
    assert_one_error(run("evaluate", tmp_path / "binary.jsonl", "--gt", sample_dir / "poses.txt"), "not UTF-8 text")


@pytest.mark.parametrize("lines, message", [
    (["00003.jpg" + " 0" * 15 + " nan"], "matrix entry 16 of 16 ('nan') is not a finite number"),
    (["00003.jpg" + " 1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 x"], "matrix entry 16 of 16 ('x') is not a number"),
])
def test_bad_pose_files(tmp_path, lines, message):
    path = tmp_path / "poses.txt"
    path.write_text("\n".join(lines) + "\n")
    results = tmp_path / "results.jsonl"
    results.write_text('{"image": "00003.jpg", "localized": false}\n')
    assert_one_error(run("evaluate", results, "--gt", path), "poses.txt:1:", message)


def test_os_errors_name_the_path_and_the_cause(tmp_path, sample_dir):
    (tmp_path / "afile").write_text("x")
    line = assert_one_error(run("detect", sample_dir / "images", "-o", tmp_path / "afile" / "sub",
                                "--max-frames", "3"))
    assert str(tmp_path / "afile") in line
    import errno

    full = OSError(errno.ENOSPC, "No space left on device")
    assert describe_os_error(full, "out/x") == ("No space left on device while working on out/x; the disk is full: "
                                                "free some space or write somewhere else")
    denied = PermissionError(errno.EACCES, "Permission denied", "/srv/maps")
    assert describe_os_error(denied).startswith("/srv/maps: Permission denied; check the permissions")
    temporary = FileNotFoundError(errno.ENOENT, "No such file or directory", "/proc/.r.jsonl.x1y2.tmp")
    assert describe_os_error(temporary, "/proc/r.jsonl").startswith("/proc/r.jsonl (its temporary file")


def test_a_write_cut_short_by_the_file_size_limit_names_the_output(tmp_path, sample_dir):
    """A disk that fills up mid-build, simulated with RLIMIT_FSIZE (writes past it fail with EFBIG)."""
    script = """
import resource, signal, sys
from click.testing import CliRunner
from mapper.cli import main
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
resource.setrlimit(resource.RLIMIT_FSIZE, (20000, 20000))
result = CliRunner().invoke(main, sys.argv[1:])
print(result.exit_code)
print(result.stderr)
"""
    out = tmp_path / "out"
    process = subprocess.run([sys.executable, "-c", script, "detect", str(sample_dir / "images"), "-o", str(out),
                              "--max-frames", "12", "--quiet"], capture_output=True, text=True, timeout=120)
    code, stderr = process.stdout.split("\n", 1)
    assert code == "1" and "Traceback" not in stderr, process.stdout + process.stderr
    lines = [line for line in stderr.splitlines() if line.startswith("error: ")]
    assert lines == [f"error: File too large while working on {out}; the file grew past the size limit "
                     "(ulimit -f) or the file system's largest file"], stderr


# ------------------------------------------------------------------------------------------ the last resort

def test_an_unexpected_exception_is_one_line_naming_its_crash_log(tmp_path, sample_dir, monkeypatch):
    import mapper.evaluate

    def broken(*args, **kwargs):
        raise ZeroDivisionError("a bug planted by the test")

    monkeypatch.setattr(mapper.evaluate, "evaluate_localization", broken)
    results = tmp_path / "results.jsonl"
    results.write_text('{"image": "00003.jpg", "localized": false}\n')
    env = {"XDG_CACHE_HOME": str(tmp_path / "cache")}
    line = assert_one_error(run("evaluate", results, "--gt", sample_dir / "poses.txt", env=env),
                            "unexpected ZeroDivisionError: a bug planted by the test", str(tmp_path / "cache" / "lmap"))
    logs = list((tmp_path / "cache" / "lmap").glob("crash-*.log"))
    assert len(logs) == 1 and logs[0].name in line
    assert "Traceback" in logs[0].read_text() and "ZeroDivisionError" in logs[0].read_text()
    debug = run("--debug", "evaluate", results, "--gt", sample_dir / "poses.txt", env=env)
    assert debug.exit_code == 1 and "Traceback (most recent call last)" in debug.stderr
    # The crash log's folder cannot be made (its parent is a file) and neither can the temporary one: still one line.
    (tmp_path / "file").write_text("x")
    monkeypatch.setattr("tempfile.tempdir", str(tmp_path / "file"))
    line = assert_one_error(run("evaluate", results, "--gt", sample_dir / "poses.txt",
                                env={"XDG_CACHE_HOME": str(tmp_path / "file")}), "unexpected ZeroDivisionError")
    assert "no crash log could be written" in line


# ------------------------------------------------------------------------------------------ a walk named by people

def frame_name(number: int) -> str:
    return f"frame {number} café-写真.png"


@pytest.fixture(scope="module")
def spaced_walk(tmp_path_factory):
    """A rendered walk whose frames are named as people name them: ``frame 1 café-写真.png`` ...
    ``frame 12 café-写真.png`` (spaces, no zero padding, non-ASCII), and its true poses under those names."""
    root = tmp_path_factory.mktemp("spaced")
    K, truth = write_room_walk(root / "rendered", num_frames=12, size=(320, 240), focal=250.0)
    frames = root / "frames"
    frames.mkdir()
    poses = {}
    for i, (name, pose) in enumerate(truth.items()):
        shutil.move(root / "rendered" / name, frames / frame_name(i + 1))
        poses[frame_name(i + 1)] = pose
    np.savetxt(root / "K.txt", K)
    (root / "poses.txt").write_text(format_pose_lines(poses, list(poses)))
    return root, poses


@pytest.fixture(scope="module")
def spaced_build(spaced_walk):
    """``lmap build`` of the spaced walk, aligned to its true poses."""
    root, _ = spaced_walk
    out = root / "out"
    result = run("build", root / "frames", "--calibration", root / "K.txt", "--align-to", root / "poses.txt",
                 "-o", out, "--quiet")
    assert result.exit_code == 0, result.output
    return out


def test_names_with_spaces_and_unpadded_numbers_build(spaced_walk, spaced_build):
    root, poses = spaced_walk
    out = spaced_build
    natural = [frame_name(i) for i in range(1, 13)]
    assert open_traversal(root / "frames").names() == natural  # not frame 1, frame 10, frame 11, frame 2, ...
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["input"]["frame_names"] == natural
    keyframes = read_pose_file(out / "keyframes.txt")
    assert list(keyframes) == natural  # every frame registered, named with its space, in recording order
    evaluation = run("evaluate-map", out, "--gt", root / "poses.txt", "--json")
    assert evaluation.exit_code == 0, evaluation.output
    assert json.loads(evaluation.stdout)["ate_rmse_m"] < 0.02
    assert run("report", out).exit_code == 0


@pytest.mark.slow  # the build above covers it end to end; this pins the database names down
def test_the_pairs_file_alias_restores_names_with_spaces(spaced_walk, tmp_path):
    root, _ = spaced_walk
    traversal = open_traversal(root / "frames")
    camera = CameraModel(model="PINHOLE", width=320, height=240, params=(250.0, 250.0, 160.0, 120.0),
                         calibrated=True, source="test")
    options = sfm.SfmOptions(seed=1)
    database = tmp_path / "db.db"
    sfm.extract_features(database, traversal, camera, options, tmp_path / "log.txt", progress=False)
    _, counts = sfm.match_walk(database, traversal.names(), options, tmp_path / "work", tmp_path / "log.txt",
                               progress=False)
    assert counts["verified_pairs"] >= len(traversal.names()) - 1
    db = pycolmap.Database.open(database)
    try:
        assert sorted(image.name for image in db.read_all_images()) == sorted(traversal.names())
    finally:
        db.close()


def test_misnamed_align_to_is_refused_before_any_feature_is_extracted(spaced_walk, tmp_path):
    root, poses = spaced_walk
    misnamed = tmp_path / "odometry.txt"
    renamed = {name.replace(" ", "_"): pose for name, pose in poses.items()}
    misnamed.write_text(format_pose_lines(renamed, list(renamed)))
    out = tmp_path / "out"
    line = assert_one_error(run("build", root / "frames", "--calibration", root / "K.txt", "--align-to", misnamed,
                                "-o", out, "--quiet"),
                            "only 0 of the 12 frames have a pose there", "frame_1_café-写真.png",
                            f"first frames without one: {frame_name(1)}, {frame_name(2)}, {frame_name(3)}")
    assert "12 frames" in line
    staging = out.with_name("out.partial")
    assert not any(staging.glob("walks/*/*.db")) and not (staging / "logs" / "pycolmap.log").exists()
    assert not out.exists()


def test_malformed_manifest_and_keyframes(spaced_walk, spaced_build, tmp_path):
    root, _ = spaced_walk
    out = tmp_path / "out"
    shutil.copytree(spaced_build, out)
    manifest = json.loads((out / "manifest.json").read_text())
    cases = {
        "no input": {k: v for k, v in manifest.items() if k != "input"},
        "names not a list": {**manifest, "input": {**manifest["input"], "frame_names": 5}},
    }
    for broken in cases.values():
        (out / "manifest.json").write_text(json.dumps(broken))
        assert_one_error(run("evaluate-map", out, "--gt", root / "poses.txt"), "input.frame_names")
    sfm_report = manifest["sfm"]
    report_cases = {
        "input.frame_names must be a list of names": {**manifest, "input": {**manifest["input"], "frame_names": 5}},
        "seconds must be an object": {**manifest, "seconds": "x"},
        "alignment must be an object": {**manifest, "alignment": "x"},
        "alignment.residual_rmse (metres) is missing": {**manifest, "alignment": {"scale": 1.0}},
        "sfm.fragments[0].first must be text": {**manifest, "sfm": {**sfm_report, "fragments": [{"first": [1]}]}},
        "detection.frames must be a whole number": {**manifest, "detection": {"frames": 2.5}},
    }
    for message, broken in report_cases.items():
        (out / "manifest.json").write_text(json.dumps(broken))
        assert_one_error(run("report", out), "manifest.json: field " + message)
    (out / "manifest.json").write_text(json.dumps(manifest))
    (out / "keyframes.txt").write_bytes(BINARY[128:])
    assert_one_error(run("evaluate-map", out, "--gt", root / "poses.txt"), "keyframes.txt", "not UTF-8 text")
    assert_one_error(run("report", out), "keyframes.txt")


def test_queries_cut_short_or_too_large_fail_alone_without_decoding(spaced_walk, spaced_build, tmp_path):
    root, _ = spaced_walk
    out = spaced_build
    good = root / "frames" / frame_name(5)
    cut = truncated_copy(good, tmp_path / "cut.png", 0.5)
    bomb = bomb_png(tmp_path / "bomb.png")
    results = tmp_path / "results.jsonl"
    result = run("localize", out / "map.lmap", cut, bomb, good, "-o", results, "--quiet")
    assert result.exit_code == 0, result.output
    records = {r["image"]: r for r in map(json.loads, results.read_text().splitlines())}
    assert "cut short" in records["cut.png"]["reason"] and not records["cut.png"]["localized"]
    assert "over the limit of 50 megapixels" in records["bomb.png"]["reason"]
    assert records[frame_name(5)]["localized"]
    small_limit = run("localize", out / "map.lmap", good, "-o", results, "--quiet", "--max-pixels", "1000")
    assert small_limit.exit_code == 0
    assert "over the limit of 0.001 megapixels" in json.loads(results.read_text())["reason"]


def test_a_huge_file_named_as_a_text_input_is_refused_before_reading(tmp_path, monkeypatch):
    import mapper.inputs

    monkeypatch.setattr(mapper.inputs, "MAX_TEXT_BYTES", 1000)
    (tmp_path / "walk.mp4.txt").write_bytes(b"0" * 2000)
    with pytest.raises(Exception, match=r"walk.mp4.txt is 0 MB, too large for a text input"):
        mapper.inputs.read_text_input(tmp_path / "walk.mp4.txt", "pose file")


def test_a_missing_dependency_is_one_line_that_says_to_reinstall(monkeypatch, tmp_path):
    import export.convert

    def missing(*args, **kwargs):
        raise ModuleNotFoundError("No module named 'trimesh'", name="trimesh")

    monkeypatch.setattr(export.convert, "export_map_file", missing)
    (tmp_path / "map.lmap").write_bytes(b"")
    result = CliRunner().invoke(main, ["export", str(tmp_path / "map.lmap"), "--format", "json",
                                       "-o", str(tmp_path / "x.json")])
    assert result.exit_code == 1 and result.output.count("\n") == 1
    assert result.output.startswith("error: No module named 'trimesh': a dependency of lmap is missing")


def test_an_option_typo_keeps_the_last_failed_run_and_its_report(tmp_path):
    from mapper import outdir

    out = tmp_path / "out"
    with outdir.claim(out, outdir.KIND_BUILD) as claim:  # a failed run: staged, never published
        (claim.staging / "report.html").write_text("why it stopped")
    result = CliRunner().invoke(main, ["build", str(tmp_path), "--frames", "oops", "-o", str(out)])
    assert result.exit_code == 1 and "--frames 'oops'" in result.output
    assert (tmp_path / "out.partial" / "report.html").read_text() == "why it stopped"
