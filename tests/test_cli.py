"""End to end through the ``lmap`` command line on the shipped sample, and every bad-input path."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from export.buildfiles import build_output
from mapper import sfm
from mapper.cli import main
from mapper.errors import ReconstructionError
from mapper.poses import read_pose_file


def run(*args: str):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


@pytest.fixture(scope="module")
def sample_build(tmp_path_factory, sample_dir):
    out = tmp_path_factory.mktemp("build") / "out"
    result = run("build", sample_dir / "images", "--calibration", sample_dir / "K.txt", "--frames", "0:25",
                 "--align-to", sample_dir / "poses.txt", "-o", out, "--quiet")
    assert result.exit_code == 0, result.output
    return out


@pytest.mark.parametrize("command", [[], ["build"], ["detect"], ["evaluate-map"], ["info"], ["validate"], ["export"],
                                     ["localize"], ["evaluate"], ["report"]])
def test_every_help_shows_an_example(command):
    result = run(*command, "--help")
    assert result.exit_code == 0 and "Examples:" in result.output and "lmap " in result.output


def test_build_outputs(sample_build, sample_dir):
    for name in ("sparse/cameras.bin", "sparse/images.bin", "sparse/points3D.bin", "keyframes.txt", "points.ply",
                 "manifest.json", "logs/pycolmap.log"):
        assert (sample_build / name).exists(), name
    assert not sample_build.with_name("out.partial").exists()
    manifest = json.loads((sample_build / "manifest.json").read_text())
    walk = "walks/hololens-000"  # the walk's own files, named for the input (samples/hololens-000/images)
    for key, name in (("database", "database.db"), ("detections", "detections.jsonl"), ("tracks", "tracks.npz"),
                      ("features", "features.db"), ("walk_model", "model/images.bin")):
        assert manifest["outputs"][key].startswith(walk) and (sample_build / walk / name).is_file(), key
    assert manifest["counts"]["frames"] == 25 and manifest["counts"]["registered_frames"] == 25
    assert manifest["units"] == "metres" and manifest["alignment"]["residual_rmse"] < 0.05
    assert set(manifest["seconds"]) >= {"features", "matching", "mapping", "detect_landmarks", "total"}
    assert manifest["versions"]["pycolmap"] and len(manifest["input"]["sha256"]) == 64
    assert manifest["options"]["sfm"]["seed"] == 0
    keyframes = read_pose_file(sample_build / "keyframes.txt")
    assert sorted(keyframes) == manifest["input"]["frame_names"]
    detections = [json.loads(line) for line in
                  build_output(sample_build, manifest, "detections").read_text().splitlines()]
    assert [d["frame"] for d in detections] == manifest["input"]["frame_names"]
    model = sfm.read_model(sample_build / "sparse")
    assert model.num_reg_images() == 25


def test_evaluate_map(sample_build, sample_dir):
    result = run("evaluate-map", sample_build, "--gt", sample_dir / "poses.txt", "--json")
    assert result.exit_code == 0, result.output
    figures = json.loads(result.output)
    assert figures["registered"] == 25 and figures["longest_unregistered_run"] == 0
    assert figures["ate_rmse_m"] < 0.05
    assert abs(figures["sim3_scale"] - 1.0) < 0.05  # aligned to metric priors already
    text = run("evaluate-map", sample_build, "--gt", sample_dir / "poses.txt").output
    assert "ATE (RMSE after Sim3)" in text


def test_rebuild_replaces_an_earlier_build(sample_dir, tmp_path, monkeypatch):
    """A second build into the same OUT works; a failed one leaves the earlier build untouched."""
    out = tmp_path / "out"
    args = ["build", sample_dir / "images", "--camera", "PINHOLE 540 360 495.57,495.48,270.0,169.69",
            "--frames", "0:12", "-o", out, "--quiet"]
    assert run(*args).exit_code == 0
    before = (out / "manifest.json").read_text()

    def failing(*_args, **_kwargs):
        raise ReconstructionError("no model: injected failure")

    monkeypatch.setattr(sfm, "reconstruct_walk", failing)
    result = CliRunner().invoke(main, [str(a) for a in args] + ["--fresh"])  # else mapping is reused, not run
    assert result.exit_code == 1 and "error: no model: injected failure" in result.output
    assert (out / "manifest.json").read_text() == before
    assert (tmp_path / "out.partial" / "logs").is_dir()


def test_killed_build_never_leaves_a_complete_looking_out(sample_dir, tmp_path):
    out = tmp_path / "out"
    process = subprocess.Popen([sys.executable, "-m", "mapper.cli", "build", str(sample_dir / "images"),
                                "--calibration", str(sample_dir / "K.txt"), "--frames", "0:20", "-o", str(out),
                                "--quiet"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                               cwd=Path(__file__).resolve().parents[1])
    deadline = time.time() + 60
    while time.time() < deadline and not any((tmp_path / "out.partial").glob("walks/*/database.db")):
        time.sleep(0.05)
    process.send_signal(signal.SIGKILL)
    process.wait()
    assert not (out / "manifest.json").exists()
    assert (tmp_path / "out.partial").is_dir()


def test_bad_inputs_exit_1_with_a_message(tmp_path, sample_dir):
    (tmp_path / "empty").mkdir()
    cases = [
        (["build", tmp_path / "empty", "-o", tmp_path / "o1"], "holds no images"),
        (["build", sample_dir / "images", "--frames", "9", "-o", tmp_path / "o2"], "START:END"),
        (["build", sample_dir / "images", "--camera", "PINHOLE 540 360 1,2", "-o", tmp_path / "o3"],
         "takes 4 parameters"),
        (["build", sample_dir / "images", "--camera", "PINHOLE 640 480 1,1,1,1", "-o", tmp_path / "o4"],
         "frames are 540x360"),
        (["evaluate-map", tmp_path / "empty", "--gt", sample_dir / "poses.txt"], "not a finished lmap build"),
        (["detect", tmp_path / "empty", "-o", tmp_path / "o5"], "holds no images"),
    ]
    for args, message in cases:
        result = CliRunner().invoke(main, [str(a) for a in args])
        assert result.exit_code == 1, (args, result.output)
        assert result.output.startswith("error: ") and message in result.output, result.output
        assert "Traceback" not in result.output


def test_out_that_is_not_a_build_is_refused(tmp_path, sample_dir):
    out = tmp_path / "precious"
    out.mkdir()
    (out / "thesis.tex").write_text("do not delete")
    result = CliRunner().invoke(main, ["build", str(sample_dir / "images"), "-o", str(out)])
    assert result.exit_code == 1 and "is not an lmap build" in result.output
    assert (out / "thesis.tex").read_text() == "do not delete"


def test_usage_errors_exit_2(tmp_path):
    assert CliRunner().invoke(main, ["build", str(tmp_path / "missing"), "-o", str(tmp_path / "o")]).exit_code == 2
    assert CliRunner().invoke(main, ["build"]).exit_code == 2
    assert CliRunner().invoke(main, ["nope"]).exit_code == 2


def test_detect_command(tmp_path, sample_dir):
    result = run("detect", sample_dir / "images", "--frames", "0:12", "-o", tmp_path / "d", "--overlays", "--quiet",
                 "--calibration", sample_dir / "K.txt")
    assert result.exit_code == 0, result.output
    assert "frames/s" in result.output
    lines = (tmp_path / "d" / "detections.jsonl").read_text().splitlines()
    assert len(lines) == 12 and json.loads(lines[0])["detected"] is True
    assert len(os.listdir(tmp_path / "d" / "overlays")) == 12


def test_same_seed_same_map(sample_build, sample_dir, tmp_path):
    out = tmp_path / "again"
    result = run("build", sample_dir / "images", "--calibration", sample_dir / "K.txt", "--frames", "0:25",
                 "--align-to", sample_dir / "poses.txt", "-o", out, "--quiet")
    assert result.exit_code == 0, result.output
    # The same frames and the same poses up to COLMAP's multi-threaded verification, which draws each thread's
    # RANSAC samples from that thread's generator (which pairs a thread gets varies): millimetres, not bits.
    again, first = read_pose_file(out / "keyframes.txt"), read_pose_file(sample_build / "keyframes.txt")
    assert list(again) == list(first)
    assert max(np.abs(again[name] - first[name]).max() for name in first) < 0.01  # metres (aligned to the priors)


def test_uncalibrated_build_estimates_the_focal_length(sample_dir, tmp_path):
    result = CliRunner().invoke(main, ["build", str(sample_dir / "images"), "--frames", "0:25", "-o",
                                       str(tmp_path / "o"), "--quiet"])
    assert result.exit_code == 0, result.output
    manifest = json.loads((tmp_path / "o" / "manifest.json").read_text())
    assert manifest["camera"]["calibrated"] is False and manifest["units"] == "unscaled SfM units"
    model = sfm.read_model(tmp_path / "o" / "sparse")
    focal = next(iter(model.cameras.values())).params[0]
    assert manifest["counts"]["registered_frames"] >= 20
    assert abs(focal - 495.5) / 495.5 < 0.15  # refined from the 648 px guess towards the true 495.5 px
