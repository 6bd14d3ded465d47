"""Builds of several walks (`lmap build A B`, `lmap extend`): one site map from rendered walks with known poses.

Walk A and walk B are two overlapping stretches of one rendered walk down a textured room (so their frames are
known to overlap); walk C is a walk through another room (nothing in common with A or B).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mapper.evaluate import rotation_error_deg
from mapper.poses import read_pose_file, robust_umeyama
from tests.scenes import write_room_walk

ROOM_FRAMES = 30
A_FRAMES, B_FRAMES = range(0, 18), range(13, 30)  # five frames in common


@pytest.fixture(scope="module")
def walks(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("site-walks")
    K, truth = write_room_walk(root / "room", num_frames=ROOM_FRAMES, size=(400, 300), focal=320.0)
    names = sorted(truth)
    for label, frames in (("A", A_FRAMES), ("B", B_FRAMES)):
        (root / label).mkdir()
        for i in frames:
            shutil.copy(root / "room" / names[i], root / label / names[i])
    _, other = write_room_walk(root / "C", num_frames=14, size=(400, 300), focal=320.0, seed=5)
    np.savetxt(root / "K.txt", K)
    return {"root": root, "truth": truth, "K": root / "K.txt"}


def lmap(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    result = subprocess.run([sys.executable, "-m", "mapper.cli", *args, "--quiet"], capture_output=True, text=True,
                            env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])})
    if check and result.returncode != 0:
        raise AssertionError(f"lmap {' '.join(args)} failed ({result.returncode}):\n{result.stderr[-3000:]}")
    return result


def site_ate(out: Path, truth: dict[str, np.ndarray]) -> tuple[float, int]:
    """ATE (RMSE of camera centres after one Sim3) of OUT/keyframes.txt against the truth, labels stripped."""
    poses = read_pose_file(out / "keyframes.txt")
    names = sorted(poses)
    src = np.array([poses[n][:3, 3] for n in names])
    tgt = np.array([truth[n.split("/", 1)[-1]][:3, 3] for n in names])
    sim, _ = robust_umeyama(src, tgt)
    return float(np.sqrt(np.mean(np.sum((sim.apply(src) - tgt) ** 2, axis=1)))), len(names)


def test_two_overlapping_walks_make_one_site_map_in_any_order(walks, tmp_path):
    root = walks["root"]
    lmap("build", str(root / "A"), str(root / "B"), "--calibration", str(walks["K"]), "-o", str(tmp_path / "ab"))
    lmap("build", str(root / "B"), str(root / "A"), "--calibration", str(walks["K"]), "-o", str(tmp_path / "ba"))
    manifest = json.loads((tmp_path / "ab" / "manifest.json").read_text())
    by_label = {w["label"]: w for w in manifest["walks"]}
    assert sorted(by_label) == ["A", "B"]
    assert all(w["component"] == 0 and w["joined"] for w in by_label.values()), manifest["walks"]
    assert by_label["A"]["registered"] == len(A_FRAMES) and by_label["B"]["registered"] == len(B_FRAMES)
    ate, count = site_ate(tmp_path / "ab", walks["truth"])
    assert count == len(A_FRAMES) + len(B_FRAMES) and ate < 0.03, ate
    names = [line.split()[0] for line in (tmp_path / "ab" / "keyframes.txt").read_text().splitlines()
             if not line.startswith("#")]
    assert all(n.split("/")[0] in ("A", "B") for n in names)  # every frame LABEL/IMAGE
    # the other order: the same walks, the same labels, the same map
    other = read_pose_file(tmp_path / "ba" / "keyframes.txt")
    mine = read_pose_file(tmp_path / "ab" / "keyframes.txt")
    assert sorted(other) == sorted(mine)
    # The same map in the same frame: camera centres within 0.2 % of the path, rotations within 1 degree. Ten builds
    # of each order on one machine were bitwise equal; one fresh-clone CI run differed by 0.012 in one pose entry
    # (0.06 % of this path), a numeric difference, not another map.
    path = sum(float(np.linalg.norm(np.diff([mine[n][:3, 3] for n in sorted(mine) if n.startswith(label)],
                                             axis=0), axis=1).sum()) for label in ("A/", "B/"))
    assert max(np.linalg.norm(other[n][:3, 3] - mine[n][:3, 3]) for n in mine) < 0.002 * path
    assert max(rotation_error_deg(other[n], mine[n]) for n in mine) < 1.0
    # the map file knows both walks
    from export.topomap import read_map

    site_map = read_map(tmp_path / "ab" / "map.lmap")
    assert {k.name.split("/")[0] for k in site_map.keyframes} == {"A", "B"}
    assert [w.label for w in site_map.walks] == ["A", "B"]
    # localization against the site map: every walk's landmarks, each result names its walk
    queries = tmp_path / "queries"
    queries.mkdir()
    for name in (sorted(walks["truth"])[2], sorted(walks["truth"])[-3]):
        shutil.copy(root / "room" / name, queries / name)
    lmap("localize", str(tmp_path / "ab" / "map.lmap"), str(queries), "--calibration", str(walks["K"]),
         "-o", str(tmp_path / "results.jsonl"))
    results = [json.loads(line) for line in (tmp_path / "results.jsonl").read_text().splitlines()]
    assert all(r["localized"] for r in results), results
    assert [r["walk"] for r in results] == ["A", "B"]


def test_extend_adds_a_walk_without_touching_the_earlier_build(walks, tmp_path):
    root = walks["root"]
    lmap("build", str(root / "A"), "--calibration", str(walks["K"]), "-o", str(tmp_path / "a"))
    before = {p: p.stat().st_mtime_ns for p in (tmp_path / "a").rglob("*")}
    refused = lmap("extend", str(tmp_path / "a"), str(root / "B"), "--calibration", str(walks["K"]),
                   "-o", str(tmp_path / "a"), check=False)
    assert refused.returncode == 2 and "earlier build" in refused.stderr
    lmap("extend", str(tmp_path / "a"), str(root / "B"), "--calibration", str(walks["K"]), "-o", str(tmp_path / "ab"))
    assert {p: p.stat().st_mtime_ns for p in (tmp_path / "a").rglob("*")} == before  # OUT untouched
    manifest = json.loads((tmp_path / "ab" / "manifest.json").read_text())
    assert [w["label"] for w in manifest["walks"]] == ["A", "B"]
    assert all(w["joined"] for w in manifest["walks"])
    reused = {(s["walk"], s["step"]) for s in manifest["steps"] if s["status"] == "reused"}
    assert {("A", "features"), ("A", "matching"), ("A", "mapping"), ("A", "registration")} <= reused
    ate, count = site_ate(tmp_path / "ab", walks["truth"])
    assert count == len(A_FRAMES) + len(B_FRAMES) and ate < 0.03, ate
    # the earlier map's landmarks keep their ids (the same kind; their centres move as B's views add points)
    from export.topomap import read_map

    before, after = read_map(tmp_path / "a" / "map.lmap"), read_map(tmp_path / "ab" / "map.lmap")
    kind_after = {lm.landmark_id: lm.kind for lm in after.landmarks}
    assert before.landmarks and all(kind_after.get(lm.landmark_id) == lm.kind for lm in before.landmarks)
    assert [w.walk_id for w in after.walks] == [1, 2]  # A keeps its walk id, B comes after it


@pytest.mark.slow
def test_walks_through_different_rooms_stay_apart(walks, tmp_path):
    root = walks["root"]
    lmap("build", str(root / "A"), str(root / "C"), "--calibration", str(walks["K"]), "-o", str(tmp_path / "ac"))
    manifest = json.loads((tmp_path / "ac" / "manifest.json").read_text())
    by_label = {w["label"]: w for w in manifest["walks"]}
    assert by_label["A"]["component"] != by_label["C"]["component"]
    assert not by_label["A"]["joined"] and not by_label["C"]["joined"]
    assert by_label["C"]["reason"] and by_label["A"]["reason"]
    names = read_pose_file(tmp_path / "ac" / "keyframes.txt")
    assert {n.split("/")[0] for n in names} == {"A"}  # no frame of C placed in A's map (A: more frames)


@pytest.mark.slow
def test_priors_on_one_walk_make_the_joined_site_metric(walks, tmp_path):
    """A site file gives walk A pose priors (the truth, scaled and moved) and B none: the site map is metric
    through the join, B's frames in the priors' frame too."""
    root, truth = walks["root"], walks["truth"]
    scale, offset = 2.0, np.array([10.0, -3.0, 1.0])
    lines = []
    for name in sorted(truth):
        if int(name[:5]) in A_FRAMES:
            pose = truth[name].copy()
            pose[:3, 3] = pose[:3, 3] * scale + offset
            lines.append(name + " " + " ".join(f"{v:.9f}" for v in pose.ravel()))
    (root / "A_priors.txt").write_text("\n".join(lines) + "\n")
    (root / "site.yaml").write_text(f"calibration: {walks['K']}\nwalks:\n  - path: {root / 'A'}\n"
                                    f"    align_to: {root / 'A_priors.txt'}\n  - path: {root / 'B'}\n")
    lmap("build", "--site", str(root / "site.yaml"), "-o", str(tmp_path / "metric"))
    manifest = json.loads((tmp_path / "metric" / "manifest.json").read_text())
    assert manifest["units"] == "metres" and manifest["alignment"]["frames_used"] == len(A_FRAMES)
    poses = read_pose_file(tmp_path / "metric" / "keyframes.txt")
    errors = [np.linalg.norm(poses[f"B/{name}"][:3, 3] - (truth[name][:3, 3] * scale + offset))
              for name in sorted(truth) if int(name[:5]) in B_FRAMES and f"B/{name}" in poses]
    assert len(errors) == len(B_FRAMES) and max(errors) < 0.1 * scale, errors


@pytest.mark.slow
def test_an_extend_whose_earlier_build_was_replaced_meanwhile_publishes_nothing(walks, tmp_path):
    """extend reads OUT without OUT's lock: if another build replaced OUT meanwhile (its build id changed), the new
    map would mix two builds; nothing is published and the line says why."""
    from mapper.build import WalkSpec, build
    from mapper.errors import InputError
    from mapper.extend import load_earlier

    root = walks["root"]
    lmap("build", str(root / "A"), "--calibration", str(walks["K"]), "-o", str(tmp_path / "a"))
    earlier, options, old_walks = load_earlier(tmp_path / "a")
    earlier.build_id = "an-earlier-build-that-is-gone"  # as if OUT had been rebuilt while the extend ran
    new = WalkSpec(label="B", path=str(root / "B"), calibration=str(walks["K"]))
    options.progress = False
    with pytest.raises(InputError, match="changed while this extend read it"):
        build(None, tmp_path / "ab", options, walks=old_walks + [new], earlier=earlier)
    assert not (tmp_path / "ab").exists() and (tmp_path / "ab.partial").is_dir()


@pytest.mark.slow
def test_a_site_of_two_walks_extends_with_a_third(walks, tmp_path):
    """The earlier build holds two walks (its model and database in site names, each walk's frames in its own
    folder): A, and C through another room as its own component. B joins A through the earlier map (whose frames
    are read from A's own folder); C stays apart; OUT untouched."""
    root = walks["root"]
    lmap("build", str(root / "A"), str(root / "C"), "--calibration", str(walks["K"]), "-o", str(tmp_path / "ac"))
    before = {p: p.stat().st_mtime_ns for p in (tmp_path / "ac").rglob("*")}
    lmap("extend", str(tmp_path / "ac"), str(root / "B"), "--calibration", str(walks["K"]), "-o", str(tmp_path / "acb"))
    assert {p: p.stat().st_mtime_ns for p in (tmp_path / "ac").rglob("*")} == before
    by_label = {w["label"]: w for w in json.loads((tmp_path / "acb" / "manifest.json").read_text())["walks"]}
    assert by_label["A"]["component"] == by_label["B"]["component"] == 0 and by_label["C"]["component"] == 1
    assert by_label["A"]["registered"] == len(A_FRAMES) and by_label["B"]["registered"] == len(B_FRAMES)
    ate, count = site_ate(tmp_path / "acb", walks["truth"])
    assert count == len(A_FRAMES) + len(B_FRAMES) and ate < 0.03, ate
