"""What changed between two surveys, on a rendered two-walk room (issue 15, "Must show"): the acceptance tests.

The scene (tests/change_scenes.py): five vivid boards on a wall, walks A and B along the same route, both with their
true poses as priors (``--align-to``), so the map is metric and in the truth's frame. ``change="none"``: nothing may
be flagged. ``change="three"``: between A and B one board is moved 1.0 m along the wall, one taken away, one put up
where A saw bare wall: exactly those three flagged (the moved one as a gone + new pair with 1.0 m between them),
nothing else. The builds are real (pycolmap, the paper's detector, the landmark step); each takes ~40-60 s here,
so those tests are slow; the fast ones check the scene itself.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.change_scenes import (GONE, MOVE_METRES, MOVED, NEW, ChangeScene, frames_seeing, landmarks_of_boards,
                                 project_board, render_frames, scene_truth, write_change_scene)

ROOT = Path(__file__).resolve().parents[1]
CENTRE_TOLERANCE = 0.15  # metres: a board's landmark centre from the board's true centre
DISPLACEMENT_TOLERANCE = 0.1  # metres: the issue's bar for the moved board


def lmap(*args: str) -> subprocess.CompletedProcess:
    result = subprocess.run([sys.executable, "-m", "mapper.cli", *args], capture_output=True, text=True,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    if result.returncode != 0:
        raise AssertionError(f"lmap {' '.join(args)} failed ({result.returncode}):\n{result.stderr[-3000:]}")
    return result


def build(scene: ChangeScene, out: Path) -> Path:
    lmap("build", str(scene.walks["A"]), str(scene.walks["B"]), "--calibration", str(scene.calibration),
         "--align-to", str(scene.priors), "-o", str(out), "--quiet")
    return out


def changes_json(out: Path) -> dict:
    return json.loads(lmap("changes", str(out), "--json").stdout)


def assert_one_joined_site(out: Path) -> None:
    manifest = json.loads((out / "manifest.json").read_text())
    walks = {w["label"]: w for w in manifest["walks"]}
    assert sorted(walks) == ["A", "B"]
    assert all(w["component"] == 0 and w["joined"] for w in walks.values()), manifest["walks"]
    assert all(w["registered"] == w["frames"] for w in walks.values()), manifest["walks"]
    assert manifest["units"] == "metres"


# ------------------------------------------------------------------------------------------ the scene itself


@pytest.fixture(scope="module")
def three(tmp_path_factory) -> ChangeScene:
    return write_change_scene(tmp_path_factory.mktemp("three"), change="three")


def test_the_scene_is_repeatable_and_its_truth_is_the_issues(three):
    for label in ("A", "B"):
        names = sorted(p.name for p in three.walks[label].iterdir())
        assert names == [f"{i:05d}.png" for i in range(40)]
        for index, image in zip((0, 17, 39), render_frames("three", label, [0, 17, 39])):  # drawn again: same pixels
            assert np.array_equal(cv2.imread(str(three.walks[label] / names[index])), image), (label, index)
    priors = [line.split() for line in three.priors.read_text().splitlines()]
    assert len(priors) == 80 and all(len(p) == 17 for p in priors)
    assert np.allclose(np.array(priors[41][1:], float).reshape(4, 4), three.poses["B"]["00001.png"])
    truth = three.by_name()
    assert sorted(t.status for t in three.truth) == ["gone", "moved", "new", "stable", "stable", "stable"]
    assert truth[MOVED].status == "moved" and truth[MOVED].displacement == pytest.approx(MOVE_METRES, abs=1e-9)
    shift = truth[MOVED].centre_b - truth[MOVED].centre_a
    assert shift[2] == pytest.approx(MOVE_METRES) and np.allclose(shift[:2], 0)  # along the wall
    assert truth[GONE].centre_b is None and truth[NEW.name].centre_a is None
    none = {t.name: t.status for t in scene_truth("none")}
    assert set(none.values()) == {"stable"} and NEW.name not in none


def test_each_walk_looked_where_the_other_had_a_board(three):
    """Comparable views exist for every change: B looked at the gone board's place and the moved board's old
    place, A at the new board's place and the moved board's new place; A saw bare wall there (no A board within
    1 m), and the rendered frames show each walk's own boards at their true places."""
    truth = three.by_name()
    looked = {
        "B at the gone board": (truth[GONE].centre_a, "B"),
        "B at the moved board's old place": (truth[MOVED].centre_a, "B"),
        "A at the new board": (truth[NEW.name].centre_b, "A"),
        "A at the moved board's new place": (truth[MOVED].centre_b, "A"),
    }
    for what, (place, walk) in looked.items():
        assert len(frames_seeing(place, three.K, three.poses[walk])) >= 10, what
    for place in (truth[NEW.name].centre_b, truth[MOVED].centre_b):
        assert min(np.linalg.norm(b.centre() - place) for b in three.boards["A"]) >= 1.0
    # the pixels: a board's centre shows its own colour (saturated), a bare place the wall's grey
    for walk, other in (("A", "B"), ("B", "A")):
        for board in three.boards[walk]:
            name = frames_seeing(board.centre(), three.K, three.poses[walk], margin=0.2)[0]
            corners = project_board(board, three.K, three.poses[walk][name])
            centre = corners.mean(axis=0)
            image = cv2.imread(str(three.walks[walk] / name))
            mask = np.zeros(image.shape[:2], np.uint8)
            cv2.fillConvexPoly(mask, np.round(corners).astype(np.int32), 1)
            hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
            saturated = (hsv[..., 1] > 80)[mask > 0].mean()
            assert saturated > 0.5, (walk, board.name, name, centre)
            if all(np.linalg.norm(b.centre() - board.centre()) > 1e-9 for b in three.boards[other]):
                seen = frames_seeing(board.centre(), three.K, three.poses[other], margin=0.2)
                bare = cv2.cvtColor(cv2.imread(str(three.walks[other] / seen[0])), cv2.COLOR_BGR2HSV)
                corners = project_board(board, three.K, three.poses[other][seen[0]])
                mask = np.zeros(bare.shape[:2], np.uint8)
                cv2.fillConvexPoly(mask, np.round(corners).astype(np.int32), 1)
                assert (bare[..., 1] > 80)[mask > 0].mean() < 0.05, (other, board.name, seen[0])


# ------------------------------------------------------------------------------------------ the builds


@pytest.mark.slow
def test_no_change_nothing_flagged(tmp_path):
    scene = write_change_scene(tmp_path / "scene", change="none")
    out = build(scene, tmp_path / "out")
    assert_one_joined_site(out)
    found = landmarks_of_boards(out / "map.lmap", scene)
    assert all(f.board is not None for f in found), [(f.landmark_id, f.center.round(2).tolist()) for f in found]
    by_board = {b.name: [f for f in found if f.board == b.name] for b in scene.boards["A"]}
    for name, marks in by_board.items():  # one landmark per board, seen by both walks, where the board is
        assert len(marks) == 1, (name, marks)
        assert marks[0].distance < CENTRE_TOLERANCE and marks[0].views.get("A") and marks[0].views.get("B"), marks
    report = changes_json(out)
    assert report["judged"] == ["B"] and report["against"] == ["A"] and report["comparable"]
    # every landmark stable: B looked at every board A saw (same route), so not even "unknown"
    assert report["landmarks"] == [], report["landmarks"]
    assert report["summary"]["stable"] == len(scene.boards["A"]), report["summary"]


@pytest.mark.slow
def test_three_changes_exactly_those_flagged(tmp_path):
    scene = write_change_scene(tmp_path / "scene", change="three")
    out = build(scene, tmp_path / "out")
    assert_one_joined_site(out)
    found = {f.landmark_id: f for f in landmarks_of_boards(out / "map.lmap", scene)}
    assert all(f.board is not None and f.distance < CENTRE_TOLERANCE for f in found.values()), found
    place = {(f.board, f.walk): f for f in found.values()}
    old, new_place = place[(MOVED, "A")], place[(MOVED, "B")]  # the moved board: a landmark at each place
    gone, new = place[(GONE, "A")], place[(NEW.name, "B")]
    report = changes_json(out)
    flagged = {entry["id"]: entry for entry in report["landmarks"]}
    assert set(flagged) == {old.landmark_id, new_place.landmark_id, gone.landmark_id, new.landmark_id}, (
        {i: (found[i].board, found[i].walk, e["status"]) for i, e in flagged.items()})
    assert flagged[gone.landmark_id]["status"] == "gone"
    assert flagged[new.landmark_id]["status"] == "new"
    for entry, partner, here in ((flagged[old.landmark_id], new_place, "old"),
                                 (flagged[new_place.landmark_id], old, "new")):
        assert entry["status"] == "moved" and entry["partner"] == partner.landmark_id and entry["place"] == here, entry
        assert abs(entry["distance"] - MOVE_METRES) < DISPLACEMENT_TOLERANCE, entry
        assert entry["distance"] == pytest.approx(np.linalg.norm(entry["displacement"]), abs=1e-5)
    # the gone landmark's place was expected by B (it looked) and not found there
    assert flagged[gone.landmark_id]["expected"] >= 3 and flagged[gone.landmark_id]["found"] == 0
    assert report["summary"] == {"stable": len(found) - 4, "gone": 1, "new": 1, "moved": 2, "unknown": 0}
