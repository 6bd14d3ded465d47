"""What a walk is as input (mapper.walks): labels, site names, the site file, pose priors in either form; the
evaluation of a site build against one walk's ground truth; bench_walks.py's preparation and parsing."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from mapper.errors import InputError
from mapper.evaluate import evaluate_localization, evaluate_map
from mapper.poses import format_pose_lines
from mapper.walks import (WalkInput, priors_of_walk, read_site_file, site_frame_names, site_name, site_priors,
                          split_site_name, unique_labels, validate_label, walk_inputs, walk_labels, walk_priors)

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import bench_walks  # noqa: E402


def folder(path: Path, frames: int = 0) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    for i in range(frames):
        (path / f"{i:05d}.jpg").write_bytes(b"\xff\xd8\xff\xd9")
    return path


def trajectory(names, seed=0, offset=(0.0, 0.0, 0.0)) -> dict[str, np.ndarray]:
    """Poses along a curve in a plane-spanning path (a similarity fits them)."""
    rng = np.random.default_rng(seed)
    poses = {}
    for i, name in enumerate(names):
        pose = np.eye(4)
        pose[:3, 3] = np.array([0.3 * i, np.sin(i / 2.0), 0.05 * rng.normal()]) + offset
        poses[name] = pose
    return poses


# -- labels

def test_unique_labels_repeats_get_numbers_in_path_order(tmp_path):
    a = folder(tmp_path / "day1" / "office" / "images")
    b = folder(tmp_path / "day2" / "office" / "images")
    c = folder(tmp_path / "office-2")
    assert unique_labels([a, b]) == ["office", "office-2"]
    assert unique_labels([b, a]) == ["office-2", "office"]  # each folder keeps its label whatever the order
    # a path named like a repeat's number keeps its own name; the repeat takes the next free one
    assert unique_labels([a, b, c]) == ["office", "office-3", "office-2"]
    # an extend: the build's walks keep theirs
    assert unique_labels([a], taken=["office"]) == ["office-2"]
    assert unique_labels([a, b], taken=["office", "office-2"]) == ["office-3", "office-4"]


def test_unique_labels_never_hold_a_slash_or_space(tmp_path):
    odd = folder(tmp_path / "my walk #1")
    long_name = folder(tmp_path / ("x" * 80))
    labels = unique_labels([odd, odd, long_name, long_name])
    assert labels[:2] == ["my_walk_1", "my_walk_1-2"]
    assert len(set(labels)) == 4
    assert all(" " not in label and "/" not in label and len(label) <= 64 for label in labels)
    assert labels[3] == "x" * 62 + "-2"


@pytest.mark.parametrize("bad", ["a/b", "two words", "", ".hidden", "-x", "x" * 65, "é"])
def test_validate_label_refuses(bad):
    with pytest.raises(InputError, match=r"site.yaml: walk 2: label .* is not a walk label.*no '/', no spaces"):
        validate_label(bad, "site.yaml: walk 2")


def test_validate_label_refuses_a_number_and_keeps_a_good_label():
    with pytest.raises(InputError, match="label must be text, got a number.*quote it"):
        validate_label(2024, "walk 1")
    assert validate_label("B-2.day_1") == "B-2.day_1"


def test_walk_labels_own_labels_first(tmp_path):
    a = folder(tmp_path / "office")
    b = folder(tmp_path / "lab")
    walks = [WalkInput(path=a), WalkInput(path=b, label="office")]
    assert walk_labels(walks) == ["office-2", "office"]
    with pytest.raises(InputError, match="walks 1 and 2 both have the label 'lab'"):
        walk_labels([WalkInput(path=a, label="lab"), WalkInput(path=b, label="lab")])
    with pytest.raises(InputError, match="label 'office' is already a walk of the build being extended"):
        walk_labels([WalkInput(path=b, label="office")], taken=["office"])


# -- site names

def test_site_names():
    assert site_name("A", "00150.jpg") == "A/00150.jpg"
    assert split_site_name("A/00150.jpg") == ("A", "00150.jpg")
    assert split_site_name("00150.jpg") == (None, "00150.jpg")
    assert split_site_name("A/rgb/1.png") == ("A", "rgb/1.png")
    assert split_site_name("rgb/1.png", labels={"A", "B"}) == (None, "rgb/1.png")  # a single walk's list name
    assert site_frame_names({"A": ["1.jpg", "2.jpg"]}) == ["1.jpg", "2.jpg"]
    assert site_frame_names({"A": ["1.jpg"], "B": ["1.jpg", "2.jpg"]}) == ["A/1.jpg", "B/1.jpg", "B/2.jpg"]


# -- the site file

def site(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "site.yaml"
    path.write_text(text, encoding="utf-8")
    return path


def test_read_site_file(tmp_path):
    folder(tmp_path / "office" / "images", 3)
    folder(tmp_path / "street")
    (tmp_path / "K_office.txt").write_text("495 0 270\n0 495 170\n0 0 1\n")
    (tmp_path / "K_default.txt").write_text("700 0 600\n0 700 180\n0 0 1\n")
    (tmp_path / "office_poses.txt").write_text("")
    path = site(tmp_path, """
calibration: K_default.txt
walks:
  - path: office/images
    label: office-a
    calibration: K_office.txt
    align_to: office_poses.txt
  - path: street
    camera: "PINHOLE 1241 376 718.9,718.9,607.2,185.2"
  - street/../street/../office
  - path: office
    topic: /cam/image_raw
""")
    walks = read_site_file(path)
    assert [w.path for w in walks] == [tmp_path / "office/images", tmp_path / "street",
                                       tmp_path / "street/../street/../office", tmp_path / "office"]
    assert walks[0] == WalkInput(path=tmp_path / "office/images", label="office-a",
                                 calibration=tmp_path / "K_office.txt", align_to=tmp_path / "office_poses.txt")
    assert (walks[1].calibration, walks[1].camera) == (None, "PINHOLE 1241 376 718.9,718.9,607.2,185.2")
    assert walks[2].calibration == tmp_path / "K_default.txt" and walks[2].label is None
    assert walks[3].topic == "/cam/image_raw"
    assert walk_labels(walks) == ["office-a", "street", "office", "office-2"]


@pytest.mark.parametrize("text, message", [
    ("walks: [\n  - path: a\n", r"site.yaml:2: not YAML \(expected the node content"),
    ("- path: a\n", r"expected a YAML mapping with a 'walks:' list, got a list"),
    ("", r"got nothing \(an empty document\)"),
    ("walks: []\n", r"'walks' must be a list of at least one walk, got an empty list"),
    ("cameras: x\nwalks: [a]\n", r"unknown key cameras \(the top level takes walks, calibration, camera, align_to\)"),
    ("walks:\n  - path: a\n    calib: K.txt\n    lable: x\n", r"walk 1: unknown keys calib, lable \(a walk takes path"),
    ("walks:\n  - label: x\n", r"walk 1: no 'path'"),
    ("walks:\n  - path: a\n  - path: nowhere\n", r"walk 2 \(.*nowhere\): the traversal does not exist \(relative paths "
                                                 r"are resolved against the site file's folder"),
    ("walks:\n  - path: a\n    label: x\n  - path: b\n    label: x\n", r"walks 1 and 2 both have the label 'x'"),
    ("walks:\n  - path: a\n    label: my walk\n", r"walk 1 \(.*\): label 'my walk' is not a walk label"),
    ("walks:\n  - path: a\n    calibration: K.txt\n    camera: PINHOLE\n", r"give 'calibration' or 'camera', not both"),
    ("walks:\n  - path: a\n    calibration: missing.txt\n", r"calibration .*missing.txt does not exist"),
    ("walks:\n  - path: a\n    topic:\n", r"'topic' must be text, got no value; give a value or leave the key out"),
    ("walks:\n  - path: 12\n", r"'path' must be a path, got a number"),
    ("walks:\n  - path: a\n    label:\n", r"walk 1: 'label' must be text, got no value"),
    ("walks:\n  - path: a\n  - path: ./a\n", r"walks 1 and 2 are the same traversal"),
    ("walks:\n  - [a]\n", r"walk 1: a walk is a mapping .* or a path, got a list"),
    ("calibration: K.txt\ncamera: PINHOLE\nwalks: [a]\n", r"the top level gives both 'calibration' and 'camera'"),
])
def test_read_site_file_refuses(tmp_path, text, message):
    folder(tmp_path / "a")
    folder(tmp_path / "b")
    (tmp_path / "K.txt").write_text("1 0 0\n0 1 0\n0 0 1\n")
    with pytest.raises(InputError, match=message):
        read_site_file(site(tmp_path, text))


def test_read_site_file_refuses_a_large_or_binary_file_and_python_tags(tmp_path):
    folder(tmp_path / "a")
    big = site(tmp_path, "walks:\n" + "  - path: a\n" * 100_000)
    with pytest.raises(InputError, match=r"is 1\.\d MB, too large for a site file"):
        read_site_file(big)
    (tmp_path / "bin.yaml").write_bytes(b"walks:\n  - path: \xff\n")
    with pytest.raises(InputError, match="not UTF-8 text"):
        read_site_file(tmp_path / "bin.yaml")
    evil = site(tmp_path, "walks:\n  - path: !!python/object/apply:os.system ['touch pwned']\n")
    with pytest.raises(InputError, match="not YAML"):
        read_site_file(evil)
    assert not (tmp_path / "pwned").exists()


def test_site_file_paths_are_absolute_from_its_folder(tmp_path, monkeypatch):
    folder(tmp_path / "walks" / "a")
    site(tmp_path, "walks:\n  - path: walks/a\n")
    monkeypatch.chdir(tmp_path / "walks")
    walks = read_site_file(Path("..") / "site.yaml")  # a relative site file: its walks still absolute
    assert walks[0].path.is_absolute() and walks[0].path.resolve() == (tmp_path / "walks" / "a").resolve()


def test_walk_inputs(tmp_path):
    a, b = folder(tmp_path / "a"), folder(tmp_path / "b")
    (tmp_path / "K.txt").write_text("1 0 0\n0 1 0\n0 0 1\n")
    (tmp_path / "own.txt").write_text("1 0 0\n0 1 0\n0 0 1\n")
    walks = walk_inputs([a, b], calibration=tmp_path / "K.txt", align_to=tmp_path / "p.txt")
    assert [(w.path, w.calibration, w.align_to) for w in walks] == [(a, tmp_path / "K.txt", tmp_path / "p.txt"),
                                                                     (b, tmp_path / "K.txt", tmp_path / "p.txt")]
    path = site(tmp_path, "walks:\n  - path: a\n    calibration: own.txt\n  - path: b\n")
    walks = walk_inputs([], calibration=tmp_path / "K.txt", site_file=path)  # the option: the default
    assert [w.calibration for w in walks] == [tmp_path / "own.txt", tmp_path / "K.txt"]
    walks = walk_inputs([], camera="PINHOLE 4 4 1,1,2,2", site_file=path)
    assert [(w.calibration, w.camera) for w in walks] == [(tmp_path / "own.txt", None), (None, "PINHOLE 4 4 1,1,2,2")]
    with pytest.raises(InputError, match="give the walks as arguments or in a --site file, not both"):
        walk_inputs([a], site_file=path)
    with pytest.raises(InputError, match="no walk given"):
        walk_inputs([])
    with pytest.raises(InputError, match="the walks given: walks 1 and 2 are the same traversal"):
        walk_inputs([a, tmp_path / "x" / ".." / "a"])
    with_default = site(tmp_path, "calibration: own.txt\nwalks: [a, b]\n")
    with pytest.raises(InputError, match="--calibration and the site file .*'s own default camera are both given"):
        walk_inputs([], calibration=tmp_path / "K.txt", site_file=with_default)


# -- priors in either form

HOLO_A = [f"{i:05d}.jpg" for i in range(3, 151)]
HOLO_B = [f"{i:05d}.jpg" for i in range(150, 301)]


def test_site_priors_bare_names_apply_to_every_walk_with_that_frame():
    priors = trajectory(sorted(set(HOLO_A) | set(HOLO_B)))  # poses.txt: 00150.jpg once
    matched = site_priors(priors, {"A": HOLO_A, "B": HOLO_B}, "poses.txt")
    assert len(matched) == len(HOLO_A) + len(HOLO_B)
    assert np.array_equal(matched["A/00150.jpg"], priors["00150.jpg"])
    assert np.array_equal(matched["B/00150.jpg"], priors["00150.jpg"])
    assert list(matched)[:2] == ["A/00003.jpg", "A/00004.jpg"]


def test_site_priors_labelled_names_go_to_their_walk_only(capfd, monkeypatch):
    import mapper.console

    monkeypatch.setattr(mapper.console, "_console", None)  # warnings go to a copy of fd 2: make it capfd's
    a_priors = trajectory(HOLO_A, offset=(0, 0, 0))
    b_priors = trajectory(HOLO_B, offset=(100, 0, 0))
    priors = {**{site_name("A", n): p for n, p in a_priors.items()},
              **{site_name("B", n): p for n, p in b_priors.items()}}
    matched = site_priors(priors, {"A": HOLO_A, "B": HOLO_B})
    assert np.array_equal(matched["A/00150.jpg"], a_priors["00150.jpg"])
    assert np.array_equal(matched["B/00150.jpg"], b_priors["00150.jpg"])
    # labelled names of walk A only: walk B gets none (never A's by its file name), and a warning says so
    only_a = {k: v for k, v in priors.items() if k.startswith("A/")}
    matched = site_priors(only_a, {"A": HOLO_A, "B": HOLO_B})
    assert set(matched) == {site_name("A", n) for n in HOLO_A}
    site_priors({**only_a, "C/00003.jpg": np.eye(4)}, {"A": HOLO_A, "B": HOLO_B})
    mapper.console.console().flush()
    err = capfd.readouterr().err
    assert "walk B has no pose prior" in err
    assert "its poses of C name no walk of this build (walks: A, B); they are not used" in err
    # the names of a walk not in the build: never another walk's frames by their file name
    with pytest.raises(InputError, match="none of its 148 poses"):
        site_priors({f"C/{n}": p for n, p in a_priors.items()}, {"A": HOLO_A, "B": HOLO_B})
    # a labelled name wins over a bare one for its walk; the bare one serves the other walk
    mixed = {"A/00150.jpg": a_priors["00150.jpg"], **b_priors}
    matched = site_priors(mixed, {"A": HOLO_A, "B": HOLO_B})
    assert np.array_equal(matched["A/00150.jpg"], a_priors["00150.jpg"])
    assert np.array_equal(matched["B/00150.jpg"], b_priors["00150.jpg"])


def test_priors_of_one_walk_from_a_site_file():
    a_priors = trajectory(HOLO_A)
    b_priors = trajectory(HOLO_B, offset=(100, 0, 0))
    priors = {**{f"A/{n}": p for n, p in a_priors.items()}, **{f"B/{n}": p for n, p in b_priors.items()}}
    of_a = priors_of_walk(priors, "A", HOLO_A)
    assert list(of_a) == HOLO_A and np.array_equal(of_a["00150.jpg"], a_priors["00150.jpg"])
    of_b = priors_of_walk({**priors, "00300.jpg": np.eye(4)}, "B", HOLO_B)
    assert np.array_equal(of_b["00150.jpg"], b_priors["00150.jpg"]) and np.array_equal(of_b["00300.jpg"],
                                                                                      b_priors["00300.jpg"])
    # only B's poses: A gets none of them, though its 00150.jpg shares the file name of B/00150.jpg
    assert priors_of_walk({f"B/{n}": p for n, p in b_priors.items()}, "A", HOLO_A) == {}
    assert list(priors_of_walk(trajectory(HOLO_B), "B", HOLO_B)) == HOLO_B  # bare names


def test_site_priors_single_walk_is_match_priors():
    priors = trajectory(HOLO_A)
    assert list(site_priors(priors, {"A": HOLO_A})) == HOLO_A  # bare names, as today
    with pytest.raises(InputError, match=r"--align-to p.txt: only 0 of the 148 frames have a pose there"):
        site_priors(trajectory(["x.jpg", "y.jpg", "z.jpg"]), {"A": HOLO_A}, "p.txt")


def test_site_priors_refuses_names_of_no_walk():
    with pytest.raises(InputError, match=r"--align-to p.txt: none of its 3 poses \(e.g. C/00003.jpg, .*\) names a "
                                         r"frame of walks A, B .*Name a walk's frame LABEL/IMAGE \(e.g. A/00003.jpg\)"):
        site_priors(trajectory(["C/00003.jpg", "C/00004.jpg", "C/00005.jpg"]), {"A": HOLO_A, "B": HOLO_B}, "p.txt")
    with pytest.raises(InputError, match=r"only 2 of the 299 frames of the 2 walks have a pose there"):
        site_priors(trajectory(["A/00003.jpg", "B/00200.jpg"]), {"A": HOLO_A, "B": HOLO_B}, "p.txt")
    line = {f"A/{n}": np.eye(4) for n in HOLO_A[:5]}
    for i, pose in enumerate(line.values()):
        pose[:3, 3] = [i, 0, 0]
    with pytest.raises(InputError, match="lie on a line or a point"):
        site_priors(line, {"A": HOLO_A, "B": HOLO_B}, "p.txt")


def test_walk_priors_reads_each_walks_file(tmp_path):
    (tmp_path / "a.txt").write_text(format_pose_lines(trajectory(HOLO_A)))
    (tmp_path / "b.txt").write_text(format_pose_lines(trajectory(HOLO_B, offset=(5, 0, 0))))
    walks = [WalkInput(path=tmp_path, align_to=tmp_path / "a.txt"), WalkInput(path=tmp_path, align_to=tmp_path / "b.txt"),
             WalkInput(path=tmp_path)]
    names = {"A": HOLO_A, "B": HOLO_B, "C": ["1.jpg"]}
    matched = walk_priors(walks, ["A", "B", "C"], names)
    assert len(matched) == len(HOLO_A) + len(HOLO_B)
    assert (matched["A/00150.jpg"][0, 3], matched["B/00150.jpg"][0, 3]) == pytest.approx((0.3 * 147, 5.0))
    assert walk_priors([WalkInput(path=tmp_path)], ["A"], {"A": HOLO_A}) is None
    only = walk_priors(walks[:1], ["A"], {"A": HOLO_A})
    assert list(only) == HOLO_A


# -- evaluation of a site build against a walk's own ground truth

def fake_build(out: Path, keyframes: dict[str, np.ndarray], frame_names: list[str], walks=None) -> Path:
    out.mkdir(parents=True)
    manifest = {"tool": "landmark-mapper", "units": "unscaled", "input": {"frame_names": frame_names}}
    if walks is not None:
        manifest["walks"] = walks
    (out / "manifest.json").write_text(json.dumps(manifest))
    (out / "keyframes.txt").write_text(format_pose_lines(keyframes, list(keyframes)))
    return out


def similar(poses: dict[str, np.ndarray], scale=2.0, shift=(1.0, -2.0, 0.5)) -> dict[str, np.ndarray]:
    rotation = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], dtype=float)
    moved = {}
    for name, pose in poses.items():
        new = np.eye(4)
        new[:3, :3] = rotation @ pose[:3, :3]
        new[:3, 3] = scale * rotation @ pose[:3, 3] + shift
        moved[name] = new
    return moved


def test_evaluate_map_of_two_walks_against_bare_ground_truth(tmp_path):
    truth = trajectory(sorted(set(HOLO_A) | set(HOLO_B)))
    (tmp_path / "poses.txt").write_text(format_pose_lines(truth))
    site_truth = {**{f"A/{n}": truth[n] for n in HOLO_A}, **{f"B/{n}": truth[n] for n in HOLO_B}}
    estimated = similar(site_truth)
    out = fake_build(tmp_path / "out", estimated, list(site_truth))
    result = evaluate_map(out, tmp_path / "poses.txt")
    assert (result.registered, result.frames_with_ground_truth) == (299, 299)  # 00150.jpg counted in both walks
    assert result.ate_rmse_m < 1e-6 and result.sim3_scale == pytest.approx(0.5)
    # B's 00150.jpg placed 1 m off: the error shows (the label was stripped, not the frame dropped)
    estimated["B/00150.jpg"] = estimated["B/00150.jpg"].copy()
    estimated["B/00150.jpg"][:3, 3] += [2.0, 0, 0]
    bad = evaluate_map(fake_build(tmp_path / "bad", estimated, list(site_truth)), tmp_path / "poses.txt")
    assert bad.ate_max_m > 0.5
    # a ground truth in site form is matched exactly
    (tmp_path / "site_poses.txt").write_text(format_pose_lines(site_truth, list(site_truth)))
    assert evaluate_map(out, tmp_path / "site_poses.txt").ate_rmse_m < 1e-6


def results_file(path: Path, poses: dict[str, np.ndarray], failed=()) -> Path:
    lines = [json.dumps({"image": name, "localized": name not in failed, "time_ms": 10.0,
                         **({} if name in failed else {"world_from_cam": pose.reshape(-1).tolist()})})
             for name, pose in poses.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_evaluate_localization_against_a_site_map(tmp_path):
    truth = trajectory(sorted(set(HOLO_A) | set(HOLO_B)))
    (tmp_path / "poses.txt").write_text(format_pose_lines(truth))
    queries = {n: truth[n] for n in ("00100.jpg", "00200.jpg", "00250.jpg")}
    map_frame = similar(truth)  # the map's frame: a similarity of the ground truth's
    keyframes = {**{f"A/{n}": map_frame[n] for n in HOLO_A}, **{f"B/{n}": map_frame[n] for n in HOLO_B}}
    map_queries = {n: map_frame[n] for n in queries}
    results = results_file(tmp_path / "results.jsonl", map_queries)  # query names bare, as localize writes them
    evaluation = evaluate_localization(results, tmp_path / "poses.txt", keyframes)
    assert evaluation.aligned_with_map_keyframes and evaluation.localized == 3
    assert evaluation.median_translation_m < 1e-6 and evaluation.recall["0.05m/5deg"] == 1.0
    # the same map with bare names (one walk) gives the same figures, exactly as before
    bare = evaluate_localization(results, tmp_path / "poses.txt", {n: map_frame[n] for n in truth})
    assert bare.median_translation_m == pytest.approx(evaluation.median_translation_m, abs=1e-9)
    # the query's own ground truth never aligns the map: only B's keyframes, queries excluded, one left
    few = {f"B/{n}": map_frame[n] for n in ("00200.jpg", "00250.jpg", "00260.jpg")}
    with pytest.raises(InputError, match="fewer than 3 map keyframes have ground truth"):
        evaluate_localization(results, tmp_path / "poses.txt", few)
    # a ground truth whose names hold a '/' is matched by full name only
    (tmp_path / "sub.txt").write_text(format_pose_lines({f"x/{n}": p for n, p in truth.items()} | queries))
    with pytest.raises(InputError, match="fewer than 3 map keyframes"):
        evaluate_localization(results, tmp_path / "sub.txt", keyframes)


# -- bench_walks.py: preparation and parsing (the builds themselves are the lead's to run)

def fake_data(root: Path) -> Path:
    images = folder(root / "hololens-000" / "images")
    for number in (3, 4, 149, 150, 151, 300):
        (images / f"{number:05d}.jpg").write_bytes(b"\xff\xd8\xff\xd9")
    (images / "notes.txt").write_text("not a frame")
    (root / "hololens-000" / "K.txt").write_text("495.57 0 269.5\n0 495.48 169.19\n0 0 1\n")
    folder(root / "kitti00" / "images", 2)
    (root / "kitti00" / "K.txt").write_text("718.856 0 607.1928\n0 718.856 185.2157\n0 0 1\n")
    return root


def test_bench_walks_prepares_the_split_and_the_site_file(tmp_path):
    data = fake_data(tmp_path / "data")
    work = tmp_path / "work"
    prepared = bench_walks.prepare(data, work)
    a, b = prepared["walks"]["A"], prepared["walks"]["B"]
    assert sorted(p.name for p in a.iterdir()) == ["00003.jpg", "00004.jpg", "00149.jpg", "00150.jpg"]
    assert sorted(p.name for p in b.iterdir()) == ["00150.jpg", "00151.jpg", "00300.jpg"]
    assert (a / "00150.jpg").resolve() == (b / "00150.jpg").resolve() == data / "hololens-000/images/00150.jpg"
    assert bench_walks.prepare(data, work)["walks"] == prepared["walks"]  # a second run keeps the links
    walks = read_site_file(prepared["site"])  # the site file is one mapper.walks reads
    assert [(w.label, w.path, w.calibration) for w in walks] == [
        ("hololens-000", data / "hololens-000/images", data / "hololens-000/K.txt"),
        ("kitti00", data / "kitti00/images", data / "kitti00/K.txt")]
    commands = bench_walks.commands(prepared, work, 0)
    assert commands["ab"][:3] == ["build", a, b] and commands["ba"][:3] == ["build", b, a]
    assert commands["extend"][:5] == ["extend", work / "runs/a/out", b, "-o", work / "runs/extend/out"]
    assert "--seed" not in commands["extend"] and "--seed" in commands["b"]  # extend keeps OUT's options
    assert commands["site"][:3] == ["build", "--site", prepared["site"]]
    from mapper.cli import main

    (work / "runs" / "a" / "out").mkdir(parents=True)  # the extend's OUT: click checks that it exists
    for name, arguments in commands.items():  # every run's options are the CLI's (parsed, not run)
        arguments = [str(a) for a in arguments]
        params = main.commands[arguments[0]].make_context(arguments[0], arguments[1:]).params
        assert params["quiet"] and params["out_dir"] == str(work / "runs" / name / "out"), name
        assert params.get("calibration") == (None if name == "site" else str(data / "hololens-000" / "K.txt"))
    (a / "stray.jpg").write_bytes(b"x")
    with pytest.raises(SystemExit, match="stray.jpg: not one of walk A's links"):
        bench_walks.prepare(data, work)
    other = folder(tmp_path / "other", 1)
    with pytest.raises(SystemExit, match="holds files this script did not write"):
        bench_walks.prepare(data, other)


def test_bench_walks_prepares_the_real_split(hololens_dir, tmp_path):
    prepared = bench_walks.prepare(hololens_dir.parent, tmp_path / "work")
    names = {label: sorted(p.name for p in path.iterdir()) for label, path in prepared["walks"].items()}
    assert (len(names["A"]), len(names["B"])) == (148, 149)
    assert (names["A"][0], names["A"][-1], names["B"][0], names["B"][-1]) == \
        ("00003.jpg", "00150.jpg", "00150.jpg", "00300.jpg")
    assert len(set(names["A"]) | set(names["B"])) == 296


def test_bench_walks_reads_a_finished_run(tmp_path):
    from export.topomap import write_map
    from tests.mapdata import make_landmark_map

    truth = trajectory(sorted(set(HOLO_A) | set(HOLO_B)))
    (tmp_path / "poses.txt").write_text(format_pose_lines(truth))
    landmark_map = make_landmark_map(n_keyframes=8, n_landmarks=5)
    for keyframe in landmark_map.keyframes:  # keyframes 1..4 walk A's, 5..8 walk B's
        keyframe.name = f"{'A' if keyframe.keyframe_id <= 4 else 'B'}/{keyframe.name}"
    out = tmp_path / "out"
    estimated = similar({f"A/{n}": truth[n] for n in HOLO_A} | {f"B/{n}": truth[n] for n in HOLO_B})
    walks = [{"label": "A", "frames": 148, "registered": 148, "component": 0, "joined": True, "reason": ""},
             {"label": "B", "frames": 151, "registered": 151, "component": 0, "joined": True, "reason": ""}]
    fake_build(out, estimated, list(estimated), walks)
    write_map(landmark_map, out / "map.lmap")
    figures = bench_walks.run_figures(out, {"A": tmp_path / "poses.txt", "B": tmp_path / "poses.txt"})
    assert figures["components"] == {"0": {"walks": ["A", "B"], "frames": 299}}
    assert figures["ate"][tmp_path.name]["frames"] == 299  # keyed by the ground truth's folder
    assert figures["ate"][tmp_path.name]["ate_m"] < 1e-6
    keyframe_walk = {k.keyframe_id: k.name[0] for k in landmark_map.keyframes}
    expected = sum(1 for lm in landmark_map.landmarks if len({keyframe_walk[k] for k in lm.keyframe_ids}) == 2)
    assert 0 < expected < len(landmark_map.landmarks)  # the made-up map has both kinds: the count can fail
    assert figures["landmarks"]["shared"] == expected
    shown = figures["landmarks"]["shown"][0]
    assert set(shown["views"]) == {"A", "B"} and all(v["first"][0][:2] in ("A/", "B/") for v in shown["views"].values())
    text = bench_walks.format_run({"run": "ab", "command": "lmap build A B", "seconds": 1.0, "cpu_seconds": 2.0,
                                   "exit": 0, "figures": figures})
    assert "components 1: 0: 299 frames (A, B)" in text and f"with views from two walks or more {expected}" in text
    order = bench_walks.order_difference(out, out)
    assert order == {"same_frames": True, "frames": 299, "max_centre_difference": 0.0, "identical_keyframes_txt": True}
    # two components: ATE per component too; a manifest of before issue 14 (walks as a mapping) is one walk
    walks[1]["component"], walks[1]["joined"] = 1, False
    fake_build(tmp_path / "two", estimated, list(estimated), walks)
    two = bench_walks.run_figures(tmp_path / "two", {"A": tmp_path / "poses.txt", "B": tmp_path / "poses.txt"})
    assert set(two["ate"][tmp_path.name]["per_component"]) == {"0", "1"}
    shifted = {n: p.copy() for n, p in estimated.items()}
    shifted["B/00300.jpg"][:3, 3] += [0, 0, 0.25]
    fake_build(tmp_path / "shifted", shifted, list(shifted), walks)
    assert bench_walks.order_difference(out, tmp_path / "shifted")["max_centre_difference"] == pytest.approx(0.25)
    assert bench_walks.manifest_walks({"walks": {"A": {"frames": 3, "registered": 3}}}) == [
        {"label": "A", "frames": 3, "registered": 3, "component": None, "joined": None, "reason": None}]



def test_the_site_file_example_of_the_docs_reads(hololens_dir, kitti_dir, tmp_path):
    """docs/site-file.md's example, saved in a checkout beside ../shared/data, names the real walks and their
    calibrations, and both calibrations load for their walk's frames."""
    from mapper.camera import load_calibration

    text = (ROOT / "docs" / "site-file.md").read_text(encoding="utf-8")
    example = text.split("```yaml\n", 1)[1].split("```", 1)[0]
    (tmp_path / "shared").mkdir()
    (tmp_path / "shared" / "data").symlink_to(hololens_dir.parent)
    checkout = folder(tmp_path / "main")
    walks = read_site_file(site(checkout, example))
    data = checkout / ".." / "shared" / "data"
    assert [(w.label, w.path, w.calibration, w.align_to) for w in walks] == [
        ("office", data / "hololens-000/images", data / "hololens-000/K.txt", data / "hololens-000/poses.txt"),
        ("street", data / "kitti00/images", data / "kitti00/K.txt", None)]
    assert load_calibration(walks[0].calibration, 540, 360).describe() != load_calibration(
        walks[1].calibration, 1241, 376).describe()
