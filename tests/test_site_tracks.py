"""The site registration of tracked frames (SfmOptions.frame_matching "tracks"): a joined walk's frames between
keyframes that the site model lacks are registered through their walk's tracked matches (frame_tracks.npz), not by
matching their copied descriptors again (mapper.site_steps.site_registration_step, site_tracked_matches)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from mapper.build import BuildOptions, WalkSpec, build
from mapper.poses import read_pose_file, trajectory_error
from mapper.sfm import SfmOptions, SiteOptions
from mapper.site_steps import site_tracked_matches
from tests.scenes import write_room_walk

ROOM_FRAMES = 30
A_FRAMES, B_FRAMES = range(0, 18), range(13, 30)  # five frames in common


def test_only_runs_with_a_keyframe_in_the_site_model_use_their_tracks():
    """Keyframes k0, k1, k2 with tracked runs f1 f2 (k0-k1) and f3 (k1-k2): with k1 out of the site model and k2
    in, f3 is registered through its tracks (its pairs with k1 and k2 written under site names); with k0 and k1
    both out, the run f1 f2 is left to the SIFT matching of its copied descriptors."""
    pair = np.array([[0, 0], [1, 1]])
    matches = [("k0", "f1", pair), ("f1", "k1", pair), ("f1", "f2", pair), ("k0", "f2", pair), ("f2", "k1", pair),
               ("k1", "f3", pair), ("f3", "k2", pair)]
    matched, pairs = site_tracked_matches("B", ["f1", "f2", "f3"], matches, {"B/k2", "A/k1"})
    assert matched == ["B/f3"]
    assert [(a, b) for a, b, _ in pairs] == [("B/k1", "B/f3"), ("B/f3", "B/k2")]
    matched, pairs = site_tracked_matches("B", ["f1", "f2", "f3"], matches, {"B/k0", "B/f3", "B/k1", "B/k2"})
    assert matched == ["B/f1", "B/f2"] and len(pairs) == 5  # f3 is in the model already
    assert site_tracked_matches("B", ["f1", "f2", "f3"], matches, {"B/k0"})[0] == ["B/f1", "B/f2"]


@pytest.mark.slow  # one two-walk build: ~80 s on a loaded machine
def test_a_walk_placed_keyframe_by_keyframe_registers_its_tracked_frames_by_their_tracks(tmp_path):
    """Two overlapping rendered walks, tracked frames, a Sim3 bar no bridge reaches: B's own model stays out, its
    keyframes are placed one by one, and the site registration registers every frame between them through B's
    tracked matches (no pair of theirs SIFT-matched), near the truth."""
    K, truth = write_room_walk(tmp_path / "room", num_frames=ROOM_FRAMES, size=(400, 300), focal=320.0)
    names = sorted(truth)
    for label, frames in (("A", A_FRAMES), ("B", B_FRAMES)):
        (tmp_path / label).mkdir()
        for i in frames:
            shutil.copy(tmp_path / "room" / names[i], tmp_path / label / names[i])
    np.savetxt(tmp_path / "K.txt", K)
    # init_min_angle_deg 2: B's keyframes (17 frames of a slow walk) have no pair at 3 degrees.
    options = BuildOptions(calibration=str(tmp_path / "K.txt"), progress=False,
                           sfm=SfmOptions(max_num_features=1024, frame_matching="tracks", init_min_angle_deg=2.0),
                           site=SiteOptions(min_inliers=100_000, pnp_min_inliers_unvouched=25))
    options.keyframes.min_walk_frames = 0  # keyframes on a short walk: frames between them to track
    walks = [WalkSpec(label=label, path=str(tmp_path / label), calibration=str(tmp_path / "K.txt")) for label in "AB"]
    out = tmp_path / "out"
    manifest = build(None, out, options, walks=walks).manifest
    walk = {w["label"]: w for w in manifest["walks"]}
    assert walk["B"]["joined"] and "placed one by one" in walk["B"]["reason"]
    assert walk["A"]["registered"] == len(A_FRAMES) and walk["B"]["registered"] == len(B_FRAMES)
    record = json.loads((out / "site" / "steps" / "site_registration.json").read_text())["record"]
    b = record["registration"]["B"]
    keyframes = [n for n in manifest["sfm"]["keyframes"]["names"] if n.startswith("B/")]
    assert b["frames"] == len(B_FRAMES) - len(keyframes) == b["registered"] == b["tracked_frames"]
    assert b["tracked_pairs"] >= 2 * b["tracked_frames"] and all(r["pairs_matched"] == 0 for r in b["rounds"])
    poses = read_pose_file(out / "keyframes.txt")
    error = trajectory_error(poses, {n: truth[n.split("/", 1)[1]] for n in poses})
    assert len(poses) == len(A_FRAMES) + len(B_FRAMES) and error.rmse < 0.01, error


@pytest.mark.parametrize("field,before", [("frame_matching", "sift"), ("init_calibrated_only", False)])
def test_an_extend_of_a_build_from_before_a_field_keeps_the_value_it_ran_with(tmp_path, field, before):
    """An earlier build whose manifest lacks a field added since ran with its old value (frame_matching: SIFT on
    every frame; init_calibrated_only: any verified pair started a fragment): lmap extend takes that value for it
    (its walks' steps reused, the new walks built alike), whatever today's default; a manifest that says it, what
    it says."""
    from mapper.extend import load_earlier
    from tests.test_extend_options import fake_build

    other = {"frame_matching": "tracks", "init_calibrated_only": True}[field]
    for stored, expected in ((None, before), (other, other), (before, before)):
        folder = tmp_path / str(stored)
        spec = WalkSpec(label="A", path=str(tmp_path / "A")).to_dict()
        fake_build(folder, [{"label": "A", "component": 0, "input": spec}])
        (folder / "walks" / "A").mkdir(parents=True)
        (folder / "walks" / "A" / "database.db").write_bytes(b"")
        manifest = json.loads((folder / "manifest.json").read_text())
        if stored is None:
            del manifest["options"]["sfm"][field]
        else:
            manifest["options"]["sfm"][field] = stored
        (folder / "manifest.json").write_text(json.dumps(manifest))
        _, options, _ = load_earlier(folder)
        assert getattr(options.sfm, field) == expected, stored
