"""The build report (``export.report``, ``lmap report``): on a small real build of the sample, opened in headless
Chromium (Debian's ``chromium``), and on builds that lack optional parts or are not builds at all."""

from __future__ import annotations

import html
import json
import re
import shutil
import subprocess
from dataclasses import replace
from pathlib import Path

import cv2
import pytest
from click.testing import CliRunner

from export.buildfiles import build_output
from export.report import REPORT_FILE, NotABuildError, write_report
from export.topomap import read_map, write_map
from mapper.cli import main

CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--no-first-run", "--hide-scrollbars",
                  "--force-device-scale-factor=1"]

# Injected at the top of <head> of a copy of the report: records every script or resource error and every
# console.error, and on load writes into <body data-...> what the test asserts (the report itself has no script).
CHECKER = """<script>
window.__errors = [];
window.addEventListener('error', e => window.__errors.push(e.message || ('failed to load ' +
  ((e.target && (e.target.src || e.target.href)) || 'a resource').slice(0, 80))), true);
const consoleError = console.error;
console.error = (...args) => { window.__errors.push(args.join(' ')); consoleError(...args); };
window.addEventListener('load', () => {
  const images = [...document.images];
  const data = document.body.dataset;
  data.images = images.length;
  data.broken = JSON.stringify(images.filter(i => !(i.complete && i.naturalWidth > 0)).map(i => i.alt));
  data.errors = JSON.stringify(window.__errors);
  data.external = JSON.stringify(performance.getEntriesByType('resource').map(r => r.name)
    .filter(n => !n.startsWith('data:')));
  data.height = document.documentElement.scrollHeight;
  data.checked = 'yes';
});
</script>"""


def run(*args: object):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


@pytest.fixture(scope="module")
def small_build(tmp_path_factory, sample_dir) -> Path:
    out = tmp_path_factory.mktemp("report") / "out"
    result = run("build", sample_dir / "images", "--calibration", sample_dir / "K.txt", "--frames", "0:25",
                 "--align-to", sample_dir / "poses.txt", "-o", out, "--quiet")
    assert result.exit_code == 0, result.output
    result = run("report", out)
    assert result.exit_code == 0, result.output
    assert f"wrote {out / REPORT_FILE}" in result.output
    return out


def chromium() -> str:
    path = shutil.which("chromium") or shutil.which("chromium-browser")
    if path is None:
        pytest.skip("headless Chromium not installed (Debian package `chromium`: apt-get install chromium)")
    return path


def open_in_chromium(report: Path, work: Path) -> tuple[dict[str, str], Path]:
    """Loads a checked copy of the report: (the <body> data attributes after load, a full-page screenshot)."""
    browser = chromium()
    page = work / "checked.html"
    page.write_text(report.read_text(encoding="utf-8").replace("<head>", "<head>" + CHECKER, 1), encoding="utf-8")
    flags = [browser, *CHROMIUM_FLAGS, f"--user-data-dir={work / 'profile'}"]
    dom = subprocess.run([*flags, "--window-size=1280,1000", "--dump-dom", page.as_uri()], capture_output=True,
                         text=True, timeout=60, check=True).stdout
    body = re.search(r"<body([^>]*)>", dom)
    assert body, f"no <body> in Chromium's DOM: {dom[:300]}"
    data = {k: html.unescape(v) for k, v in re.findall(r'data-([a-z]+)="([^"]*)"', body.group(1))}
    assert data.get("checked") == "yes", f"the load handler did not run: {data}"
    screenshot = work / "report.png"
    subprocess.run([*flags, f"--window-size=1280,{data['height']}", f"--screenshot={screenshot}", page.as_uri()],
                   capture_output=True, timeout=60, check=True)
    return data, screenshot


def test_report_renders_in_chromium(small_build, tmp_path):
    data, screenshot = open_in_chromium(small_build / REPORT_FILE, tmp_path)
    landmark_map = read_map(small_build / "map.lmap")
    # top-down, seconds, detections, registration, map size (+ the occupancy grid when the build found the floor:
    # 25 frames facing a sideboard may show too little of it); then one <img> per patch
    figures = 5 + ("occupancy" in json.loads((small_build / "manifest.json").read_text())["outputs"])
    assert int(data["images"]) == figures + len(landmark_map.patches)
    assert json.loads(data["broken"]) == [], "figures that did not render"
    assert json.loads(data["errors"]) == [], "errors while loading the page"
    assert json.loads(data["external"]) == [], "the page loaded something besides itself"
    image = cv2.imread(str(screenshot))
    assert image is not None and image.shape[:2] == (int(data["height"]), 1280)
    assert int(data["height"]) > 3000  # every section laid out, not an empty page
    rows_with_ink = (image.min(axis=(1, 2)) < 200).mean()
    assert rows_with_ink > 0.5, "most of the screenshot is blank"


def test_report_is_self_contained_and_shows_the_build(small_build):
    page = (small_build / REPORT_FILE).read_text(encoding="utf-8")
    manifest = json.loads((small_build / "manifest.json").read_text())
    landmark_map = read_map(small_build / "map.lmap")
    assert "<title>lmap build report: hololens-000/images</title>" in page
    assert "<script" not in page and "<link" not in page and "url(" not in page
    sources = re.findall(r'<img[^>]* src="([^"]*)"', page)
    assert sources and all(s.startswith("data:image/png;base64,") for s in sources)
    assert not re.search(r'(src|href)="(?!data:)', page)
    for anchor in ("map", "gallery", "time", "detector", "sfm", "mapfile", "versions"):
        assert f'<section id="{anchor}">' in page
    assert "25/25</b>registered frames" in page and "Every frame registered" in page
    assert page.count('<div class="landmark">') == len(landmark_map.objects)
    for stage, seconds in manifest["seconds"].items():
        if stage != "total":
            assert f"<td>{stage.replace('_', ' ')}</td><td class=num>{seconds:.2f}</td>" in page
    detection = manifest["detection"]
    assert f"<td>repeatability</td><td class=num>{100 * detection['repeatability']:.1f} %</td>" in page
    assert f"<td class=num>{detection['repeated_boxes']} of {detection['compared_boxes']}</td>" in page
    assert f"{manifest['sfm']['mean_reprojection_error_px']:.3f} px" in page
    assert f"{manifest['alignment']['residual_rmse']:.3f} m" in page
    assert f"{manifest['map_file']['bytes']} (" in page


def copy_build(build: Path, target: Path) -> Path:
    shutil.copytree(build, target, ignore=shutil.ignore_patterns("database.db", "tracks.npz", REPORT_FILE))
    return target


def edit_manifest(folder: Path, change) -> dict:
    manifest = json.loads((folder / "manifest.json").read_text())
    change(manifest)
    (folder / "manifest.json").write_text(json.dumps(manifest))
    return manifest


def test_report_says_what_a_build_lacks(small_build, tmp_path):
    """An old build: no map file, no points, no detections, not aligned; the page says so, every figure it has
    still renders."""
    folder = copy_build(small_build, tmp_path / "old")
    for name in ("map.lmap", "points.ply", "occupancy.pgm", "occupancy.yaml"):
        (folder / name).unlink(missing_ok=name.startswith("occupancy"))  # a build without a floor has no grid
    build_output(folder, json.loads((folder / "manifest.json").read_text()), "detections").unlink()  # walks/LABEL/

    def strip(manifest: dict) -> None:
        manifest["alignment"] = None
        for key in ("landmarks", "map_file", "detection"):
            manifest.pop(key)

    edit_manifest(folder, strip)
    page = write_report(folder).read_text(encoding="utf-8")
    assert "no map.lmap: this build has no landmark map" in page
    assert "No landmark map (map.lmap) in this build." in page and "No map file (map.lmap) in this build." in page
    assert "no detections.jsonl" in page and "The manifest records no detector figures." in page
    assert "Not aligned: built without --align-to" in page
    assert "No occupancy.pgm in this build (no map file)" in page
    assert page.count("<img") == 3  # top-down (trajectory only), seconds, registration
    if shutil.which("chromium"):
        data, _ = open_in_chromium(folder / REPORT_FILE, tmp_path)
        assert json.loads(data["broken"]) == [] and json.loads(data["errors"]) == []


def test_report_shows_unregistered_runs_and_why(small_build, tmp_path):
    folder = copy_build(small_build, tmp_path / "gaps")
    names = json.loads((folder / "manifest.json").read_text())["input"]["frame_names"]
    dropped = names[10:14] + names[20:21]
    lines = (folder / "keyframes.txt").read_text().splitlines(keepends=True)
    (folder / "keyframes.txt").write_text("".join(line for line in lines if line.split()[0] not in dropped))
    reasons = ["too few features (blur or a textureless view)"] * 2 + ["no verified pair with any frame"] * 3

    def unregister(manifest: dict) -> None:
        manifest["sfm"]["unregistered"] = [{"name": n, "features": 40 + k, "verified_pairs": 0, "best_inliers": 0,
                                            "reason": r} for k, (n, r) in enumerate(zip(dropped, reasons))]

    edit_manifest(folder, unregister)
    page = write_report(folder).read_text(encoding="utf-8")
    assert "20/25</b>registered frames" in page and "2 unregistered gap(s) dashed" in page
    assert (f"<td>{names[10]} .. {names[11]}</td><td class=num>2</td><td>too few features (blur or a textureless "
            "view)</td><td class=num>40-41</td>") in page
    assert f"<td>{names[12]} .. {names[13]}</td><td class=num>2</td><td>no verified pair with any frame</td>" in page
    assert f"<td>{names[20]}</td><td class=num>1</td><td>no verified pair with any frame</td>" in page
    assert "Every frame registered" not in page


def test_report_with_zero_landmarks(small_build, tmp_path):
    folder = copy_build(small_build, tmp_path / "empty")
    landmark_map = read_map(folder / "map.lmap")
    (folder / "map.lmap").unlink()
    write_map(replace(landmark_map, landmarks=[], points=[], views=[], patches=[], edges=[], evidence=[], changes=[]),
              folder / "map.lmap")
    page = write_report(folder).read_text(encoding="utf-8")
    assert "The landmark map holds no landmarks" in page and "No landmarks: no detector box" in page
    assert '<div class="landmark">' not in page and "0 (0 planar)</b>landmarks" in page


def test_report_on_a_bare_manifest(tmp_path):
    """A manifest and nothing else: every section says what is missing, nothing crashes."""
    (tmp_path / "manifest.json").write_text('{"tool": "landmark-mapper", "sfm": null}')
    page = write_report(tmp_path).read_text(encoding="utf-8")
    for said in ("no keyframes.txt", "No registered frames", "No landmark map (map.lmap) in this build.",
                 "The manifest records no stage times.", "The manifest records no detector figures.",
                 "Not aligned", "No map file (map.lmap) in this build.", "0/0</b>registered frames"):
        assert said in page, said
    assert "<img" not in page


def test_write_report_takes_the_manifest_before_it_is_written(small_build, tmp_path):
    """The build calls write_report on its staging folder before manifest.json exists."""
    folder = copy_build(small_build, tmp_path / "out.partial")
    manifest = json.loads((folder / "manifest.json").read_text())
    (folder / "manifest.json").unlink()
    written = write_report(folder, manifest)
    assert written == folder / REPORT_FILE and "25/25</b>registered frames" in written.read_text(encoding="utf-8")
    with pytest.raises(NotABuildError, match="not an lmap build manifest"):
        write_report(folder, {"counts": {}})


def test_lmap_report_on_bad_input(small_build, tmp_path):
    (tmp_path / "photos").mkdir()
    result = run("report", tmp_path / "photos")
    assert result.exit_code == 1
    assert result.output.strip() == (f"error: {tmp_path / 'photos'} is not a finished lmap build: it has no manifest.json "
                                     "(give the folder `lmap build -o OUT` wrote)")
    assert not (tmp_path / "photos" / REPORT_FILE).exists()

    broken = copy_build(small_build, tmp_path / "broken")
    (broken / "manifest.json").write_text('{"tool": "landmark-mapper", ')
    result = run("report", broken)
    assert result.exit_code == 1 and "manifest.json: not a readable manifest" in result.output

    damaged = copy_build(small_build, tmp_path / "damaged")
    with (damaged / "keyframes.txt").open("a") as f:
        f.write("00999.jpg 1 2 3\n")
    result = run("report", damaged)
    assert result.exit_code == 1 and "keyframes.txt:27:" in result.output and "NAME and 16 numbers" in result.output

    (damaged / "keyframes.txt").write_text((small_build / "keyframes.txt").read_text())
    (damaged / "points.ply").write_bytes((small_build / "points.ply").read_bytes()[:-100])
    result = run("report", damaged)
    assert result.exit_code == 1 and "points.ply: damaged PLY" in result.output

    (damaged / "points.ply").write_bytes((small_build / "points.ply").read_bytes())
    (damaged / "map.lmap").write_bytes(b"not a map")
    result = run("report", damaged)
    assert result.exit_code == 1 and result.output.startswith("error: ") and "map.lmap" in result.output

    result = run("report", tmp_path / "nowhere")  # OUT may be missing after a cut publish: checked by lmap, not click
    assert result.exit_code == 1 and result.output.startswith("error: ") and "nowhere" in result.output


def test_report_help_has_examples():
    result = run("report", "--help")
    assert result.exit_code == 0 and "Examples:" in result.output and "lmap report" in result.output


def test_screenshot_check_catches_a_broken_figure(small_build, tmp_path):
    """The browser check can fail: a figure whose PNG is damaged is reported as not rendered."""
    page = (small_build / REPORT_FILE).read_text(encoding="utf-8")
    damaged = re.sub(r'src="data:image/png;base64,[^"]{40}', 'src="data:image/png;base64,AAAA', page, count=1)
    folder = tmp_path / "damaged"
    folder.mkdir()
    (folder / REPORT_FILE).write_text(damaged, encoding="utf-8")
    data, _ = open_in_chromium(folder / REPORT_FILE, tmp_path)
    assert len(json.loads(data["broken"])) == 1
    assert any("failed to load data:image/png" in e for e in json.loads(data["errors"]))
