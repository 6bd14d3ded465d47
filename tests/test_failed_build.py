"""A failed build explains itself (issue 12, item 7): OUT.partial/report.html with the stages that ran, their
figures and the reason; a no-model message that names the pair behind each figure and says what to record
differently; and, on a forward-moving corridor that plain pycolmap maps, a build that registers at least as many
frames (pycolmap's relaxed initialisation as a fallback, with a warning)."""

from __future__ import annotations

import json
import re
import shutil

import cv2
import numpy as np
import pycolmap
import pytest
from click.testing import CliRunner

from export.buildfiles import build_output
from mapper.cli import main
from tests.scenes import render, room_tiles

FRAMES = 16
STEP = 0.05  # metres straight ahead per frame: a corridor walked without any sideways motion


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def render_corridor(root, blank_share: float = 0.0):
    """16 frames (320x240) walking straight down a 2 m wide corridor of textured tiles, of which ``blank_share``
    are painted plain grey. Returns ``root`` with images/, K.txt and poses.txt (the true world_from_cam)."""
    size, focal = (320, 240), 260.0
    K = np.array([[focal, 0, (size[0] - 1) / 2], [0, focal, (size[1] - 1) / 2], [0, 0, 1]])
    tiles = room_tiles(0, width=2.0, height=2.5, length=14.0)
    rng = np.random.default_rng(1)
    for tile in tiles:
        if rng.random() < blank_share:
            tile.texture = np.clip(rng.normal(150, 2, tile.texture.shape), 0, 255).astype(np.uint8)
    (root / "images").mkdir(parents=True)
    poses = []
    for i in range(FRAMES):
        world_from_cam = np.eye(4)
        world_from_cam[2, 3] = i * STEP
        cv2.imwrite(str(root / "images" / f"{i:05d}.png"), render(tiles, K, np.linalg.inv(world_from_cam), size))
        poses.append(f"{i:05d}.png " + " ".join(f"{v:.6f}" for v in world_from_cam.ravel()))
    np.savetxt(root / "K.txt", K)
    (root / "poses.txt").write_text("\n".join(poses) + "\n")
    return root


@pytest.fixture(scope="module")
def corridor(tmp_path_factory):
    """Textured: COLMAP classifies most pairs as planar-or-rotation and the general ones have under 3 degrees of
    parallax, so lmap's own rule finds no initial pair."""
    return render_corridor(tmp_path_factory.mktemp("corridor"))


def test_a_build_that_cannot_start_explains_itself(corridor, tmp_path):
    out = tmp_path / "out"
    result = run("build", corridor / "images", "--calibration", corridor / "K.txt", "-o", out, "--quiet",
                 "--no-init-fallback")
    assert result.exit_code == 1 and "Traceback" not in result.output
    errors = [line for line in result.output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, result.output
    message = errors[0]
    # Each figure with the pair behind it, never the old placeholder angle.
    best = re.search(r"Best pair (\d{5}\.png)-(\d{5}\.png): (\d+) inliers, triangulation angle (\d+\.\d) deg "
                     r"\(needs 3 deg\)", message)
    assert best, message
    assert float(best.group(4)) < 3.0 and int(best.group(3)) >= 100
    assert re.search(r"Most inliers \d{5}\.png-\d{5}\.png: \d+, but planar or pure rotation", message), message
    assert "-1.0" not in message and "sideways motion" in message and "--no-init-fallback" in message
    assert not out.exists()  # nothing published

    partial = tmp_path / "out.partial"
    assert str(partial / "report.html") in message  # the error line says where the explanation is
    manifest = json.loads((partial / "manifest.json").read_text())
    assert manifest["status"] == "failed" and manifest["failure"]["stage"] == "mapping"
    assert [s["stage"] for s in manifest["stages"]] == ["read_input", "detect_landmarks", "keyframes", "features",
                                                       "matching", "mapping"]
    features, matching = manifest["stages"][3]["figures"], manifest["stages"][4]["figures"]
    assert features["frames"] == FRAMES and features["median_per_frame"] > 300
    assert matching["verified_pairs"] > 0 and manifest["stages"][5]["failed"]
    diagnosis = manifest["sfm"]["initialisation"]
    assert diagnosis["best_pair"]["pair"] == [best.group(1), best.group(2)]
    assert diagnosis["best_pair"]["inliers"] == int(best.group(3))

    page = (partial / "report.html").read_text()
    for text in ("Build failed", 'stopped in stage "mapping"', "stopped here", "not run",
                 f"median per frame {features['median_per_frame']}", f"verified pairs {matching['verified_pairs']}",
                 f"{best.group(1)} - {best.group(2)}", "Why no reconstruction could start", "To record it again"):
        assert text in page, text
    if shutil.which("chromium") or shutil.which("chromium-browser"):  # the page renders: its one figure, no errors
        from tests.test_report import open_in_chromium

        (tmp_path / "chromium").mkdir()
        data, _ = open_in_chromium(partial / "report.html", tmp_path / "chromium")
        assert int(data["images"]) == 1 and json.loads(data["broken"]) == [] and json.loads(data["errors"]) == []
    (partial / "report.html").unlink()
    again = run("report", partial)
    assert again.exit_code == 0, again.output
    assert "stopped here" in (partial / "report.html").read_text()


def test_an_input_error_after_staging_leaves_a_report(tmp_path, sample_dir):
    images = tmp_path / "two"
    images.mkdir()
    for name in ("00003.jpg", "00004.jpg"):
        shutil.copy(sample_dir / "images" / name, images / name)
    result = run("build", images, "--calibration", sample_dir / "K.txt", "-o", tmp_path / "out", "--quiet")
    assert result.exit_code == 1 and "at least 3 frames" in result.output
    manifest = json.loads((tmp_path / "out.partial" / "manifest.json").read_text())
    assert manifest["failure"]["stage"] == "read_input" and manifest["failure"]["error"] == "InputError"
    page = (tmp_path / "out.partial" / "report.html").read_text()
    assert 'stopped in stage "read input"' in page and "at least 3 frames" in page


def plain_pycolmap(database, images, work) -> pycolmap.Reconstruction | None:
    """The largest model of plain pycolmap's incremental mapper (its defaults, with its own relaxation of the
    initialisation limits) on the same features and verified matches."""
    work.mkdir()
    shutil.copy(database, work / "database.db")
    options = pycolmap.IncrementalPipelineOptions()
    options.random_seed = 0
    models = pycolmap.incremental_mapping(work / "database.db", images, work, options)
    return max(models.values(), key=lambda m: m.num_reg_images(), default=None)


@pytest.mark.parametrize("blank_share", [pytest.param(0.0, marks=pytest.mark.slow), 0.8],
                         ids=["textured", "blank"])
def test_the_fallback_registers_what_plain_pycolmap_registers(tmp_path, blank_share):
    """On a corridor walked straight ahead (blank: 80 % of its tiles plain grey, ~170 features a frame), lmap's
    rule finds no initial pair; plain pycolmap's incremental mapping does map it, and so must lmap."""
    corridor = render_corridor(tmp_path / "corridor", blank_share)
    out = tmp_path / "out"
    result = run("build", corridor / "images", "--calibration", corridor / "K.txt", "-o", out, "--quiet")
    assert result.exit_code == 0, result.output
    manifest = json.loads((out / "manifest.json").read_text())
    fallback = manifest["sfm"]["fallback"]
    assert fallback["frames"] >= 4 and fallback["lowest_limits"]["min_inliers"] == 25
    assert fallback["lowest_limits"]["min_angle_deg"] == 4.0
    largest = fallback["models"][0]
    assert len(largest["initial_pair"]) == 2 and largest["median_point_angle_deg"] > 0
    assert "WEAK GEOMETRY" in fallback["message"] and "-".join(largest["initial_pair"]) in fallback["message"]
    # Why lmap's rule refused: the best pair with its figures, or that no pair had general geometry.
    assert re.search(r"\((best pair \d{5}\.png-\d{5}\.png: \d+ inliers|no pair of general geometry)",
                     fallback["message"]), fallback["message"]
    assert "Weak start" in (out / "report.html").read_text()

    plain = plain_pycolmap(build_output(out, manifest, "database"), corridor / "images", tmp_path / "plain")
    assert plain is not None and plain.num_reg_images() > 0, "the corridor is meant to be mappable by plain pycolmap"
    assert manifest["counts"]["registered_frames"] >= plain.num_reg_images()
    # Weak, as said, but a walk: camera centres after Sim3 on the 0.75 m walk (measured: textured 0.002 m, blank
    # 0.044 m; plain pycolmap on the blank one 0.03-0.16 m, depending on its seed and options).
    evaluation = run("evaluate-map", out, "--gt", corridor / "poses.txt", "--json")
    assert evaluation.exit_code == 0, evaluation.output
    assert json.loads(evaluation.output)["ate_rmse_m"] < (0.01 if blank_share == 0 else 0.1)


@pytest.mark.parametrize("error", [RuntimeError("injected bug"), KeyboardInterrupt()], ids=["bug", "ctrl-c"])
def test_an_unexpected_error_or_an_interrupt_still_leaves_a_report(tmp_path, sample_dir, monkeypatch, error):
    from mapper import sfm
    from mapper.build import BuildOptions, build

    images = tmp_path / "frames"
    images.mkdir()
    for n in range(3, 7):
        shutil.copy(sample_dir / "images" / f"{n:05d}.jpg", images)

    def broken(*args, **kwargs):
        # While the build runs, its staging folder already says how far it got (what a killed build leaves).
        running = json.loads((tmp_path / "out.partial" / "manifest.json").read_text())
        assert running["status"] == "running" and running["stages"][-1] == {**running["stages"][-1], "stage": "mapping",
                                                                             "running": True}
        assert [s["stage"] for s in running["stages"]] == ["read_input", "detect_landmarks", "keyframes", "features",
                                                          "matching", "mapping"]
        assert run("report", tmp_path / "out.partial").exit_code == 0
        assert 'it was in stage "mapping"' in (tmp_path / "out.partial" / "report.html").read_text()
        raise error

    monkeypatch.setattr(sfm, "reconstruct_walk", broken)
    with pytest.raises(type(error)) as raised:
        build(images, tmp_path / "out", BuildOptions(calibration=str(sample_dir / "K.txt"), progress=False))
    assert raised.value is error and str(error) == str(raised.value)  # re-raised as it was (crash log, Ctrl-C)
    manifest = json.loads((tmp_path / "out.partial" / "manifest.json").read_text())
    assert manifest["failure"]["stage"] == "mapping" and manifest["failure"]["error"] == type(error).__name__
    assert [s["stage"] for s in manifest["stages"]][:5] == ["read_input", "detect_landmarks", "keyframes", "features",
                                                           "matching"]
    page = (tmp_path / "out.partial" / "report.html").read_text()
    assert type(error).__name__ in page and ("injected bug" in page or "interrupted" in page)
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_the_first_second_of_kitti00_maps_where_plain_pycolmap_does_not(kitti_dir, tmp_path):
    """Forward driving, 0.86 m between frames: lmap's own rule starts the map (no fallback needed); plain
    pycolmap's forward-motion test refuses every pair (benchmarks/bench_init.py: 10 frames against 0)."""
    out = tmp_path / "out"
    result = run("build", kitti_dir / "images", "--frames", "0:10", "--calibration", kitti_dir / "K.txt", "-o", out,
                 "--quiet")
    assert result.exit_code == 0, result.output
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["sfm"]["fallback"] is None
    plain = plain_pycolmap(build_output(out, manifest, "database"), kitti_dir / "images", tmp_path / "plain")
    assert manifest["counts"]["registered_frames"] == 10 >= (plain.num_reg_images() if plain else 0)
