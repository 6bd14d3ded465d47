"""The frames between keyframes tracked from the keyframes' keypoints (mapper.frame_tracks, SfmOptions.frame_matching
"tracks"): tracked positions against a rendered plane's known motion, a corrupted frame left to SIFT, and a real
build of the sample's first frames in that mode."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from mapper.build import BuildOptions, build, read_frame_tracks
from mapper.errors import InputError
from mapper.frame_tracks import FrameTrackOptions, lk_step, track_between_keyframes, track_run
from mapper.sfm import SfmOptions
from tests.synthetic import project, render_posters

SAMPLE = Path(__file__).resolve().parents[1] / "samples" / "hololens-000"
RUN = (0, 3, 6, 9)  # frames of the rendered sequence: a keyframe, two frames between, a keyframe


@pytest.fixture(scope="module")
def posters():
    sequence = render_posters(n_frames=10)
    sift = cv2.SIFT_create(3000)
    keypoints = {i: np.array([k.pt for k in sift.detect(sequence.frames[i])], np.float64) for i in (RUN[0], RUN[-1])}
    return sequence, keypoints


def truth_of(sequence, frame: int, keyframe: int, xy: np.ndarray) -> np.ndarray:
    """Where ``xy`` of ``keyframe`` is in ``frame``: the plane's homographies (OpenCV pixels on both sides)."""
    return project(sequence.frame_from_world[frame] @ np.linalg.inv(sequence.frame_from_world[keyframe]), xy)


def test_tracked_positions_follow_the_plane_within_half_a_pixel(posters):
    sequence, keypoints = posters
    names = [str(i) for i in RUN]
    tracks = track_run([sequence.frames[i] for i in RUN], names, keypoints[RUN[0]], keypoints[RUN[-1]],
                       FrameTrackOptions())
    assert sorted(tracks.frames) == ["3", "6"] and not tracks.untracked
    again = track_run([sequence.frames[i] for i in RUN], names, keypoints[RUN[0]], keypoints[RUN[-1]],
                      FrameTrackOptions())  # the same frames, the same tracks (the RANSAC is seeded)
    assert all(np.array_equal(tracks.frames[n].xy, again.frames[n].xy) for n in tracks.frames)
    for i in RUN[1:-1]:
        frame = tracks.frames[str(i)]
        from_before, from_after = frame.before >= 0, frame.after >= 0
        assert from_before.sum() >= 0.8 * len(keypoints[RUN[0]]) and from_after.sum() >= 0.8 * len(keypoints[RUN[-1]])
        assert (from_before & from_after).sum() >= 100  # points seen in both keyframes: tracks K0 - frames - K1
        for keyframe, ids, seen in ((RUN[0], frame.before, from_before), (RUN[-1], frame.after, from_after)):
            error = np.linalg.norm(frame.xy[seen] - truth_of(sequence, i, keyframe, keypoints[keyframe][ids[seen]]),
                                   axis=1)
            assert np.median(error) < 0.15 and np.percentile(error, 99) < 0.5, (i, keyframe)
    # The matches: each frame with both keyframes and with the next frame, one match per keypoint on each side.
    pairs = {(a, b): m for a, b, m in tracks.matches}
    assert set(pairs) == {("0", "3"), ("3", "9"), ("0", "6"), ("6", "9"), ("3", "6")}
    for m in pairs.values():
        assert len(m) >= 300 and len(np.unique(m[:, 0])) == len(m) == len(np.unique(m[:, 1]))
    three, six = tracks.frames["3"], tracks.frames["6"]
    m = pairs[("3", "6")]
    same_source = ((three.before[m[:, 0]] >= 0) & (three.before[m[:, 0]] == six.before[m[:, 1]])) | \
                  ((three.after[m[:, 0]] >= 0) & (three.after[m[:, 0]] == six.after[m[:, 1]]))
    assert same_source.all()
    keyframe_pairs = pairs[("0", "3")]
    assert np.array_equal(three.before[keyframe_pairs[:, 1]], keyframe_pairs[:, 0])


def test_a_corrupted_frame_is_left_to_sift_and_the_run_still_tracks(posters):
    """A frame of noise between keyframes: no point survives into it (forward-backward check, F-RANSAC); it is
    reported untracked with no match, and the frame before it keeps its tracks from both keyframes' sides it can."""
    sequence, keypoints = posters
    frames = {i: sequence.frames[i] for i in RUN}
    frames[6] = np.random.default_rng(0).integers(0, 256, frames[6].shape, dtype=np.uint8)
    moved, survived = lk_step(frames[3], frames[6], keypoints[RUN[0]], FrameTrackOptions())
    assert survived.sum() < 20
    tracks = track_between_keyframes([str(i) for i in range(10)], [str(RUN[0]), str(RUN[-1])],
                                     lambda name: frames.get(int(name), sequence.frames[int(name)]),
                                     lambda name: keypoints[int(name)])
    assert "6" in tracks.untracked and tracks.untracked["6"] < 200
    assert "6" not in tracks.frames and all("6" not in (a, b) for a, b, _ in tracks.matches)
    assert {"1", "2", "3", "4", "5"} <= set(tracks.frames)  # forward from keyframe 0 up to the noise
    assert {"7", "8"} <= set(tracks.frames)  # backward from keyframe 9 down to it
    # past the noise only the other keyframe's points: the forward chain died there
    assert (tracks.frames["7"].before < 0).all() and (tracks.frames["5"].after < 0).all()


def sample_walk(tmp_path: Path, frames: int) -> Path:
    walk = tmp_path / "walk"
    walk.mkdir()
    for path in sorted((SAMPLE / "images").iterdir())[:frames]:
        (walk / path.name).symlink_to(path)
    return walk


def tracked_options(frame_matching: str = "tracks") -> BuildOptions:
    options = BuildOptions(calibration=str(SAMPLE / "K.txt"), align_to=str(SAMPLE / "poses.txt"), progress=False,
                           sfm=SfmOptions(max_num_features=1024, frame_matching=frame_matching))
    options.keyframes.min_walk_frames = 0  # keyframes on a short walk: frames between them to track
    return options


@pytest.mark.slow  # two builds: ~20 s each on a loaded machine
def test_a_build_with_tracked_frames_registers_every_frame(tmp_path):
    """The sample's first 16 frames, keyframes every few frames, the others tracked: every frame registered close
    to the recorded poses, the tracked frames with no SIFT of their own (their descriptors are their keyframes'),
    no SIFT matching of theirs; switching back to "sift" reruns the features and what follows."""
    from mapper import sfm
    from mapper.poses import read_pose_file, trajectory_error

    walk = sample_walk(tmp_path, 16)
    out = tmp_path / "out"
    build(walk, out, tracked_options())
    manifest = json.loads((out / "manifest.json").read_text())
    keyframes = manifest["sfm"]["keyframes"]["names"]
    registration = manifest["sfm"]["registration"]
    assert 4 <= len(keyframes) < 16 and manifest["counts"]["registered_frames"] == 16
    assert registration["tracked_frames"] == 16 - len(keyframes) == registration["registered"]
    assert registration["pairs_matched"] == 0 and registration["tracked_pairs"] >= 2 * (16 - len(keyframes))
    assert registration["triangulation"]["points_after"] > registration["triangulation"]["points_before"]
    poses, truth = read_pose_file(out / "keyframes.txt"), read_pose_file(SAMPLE / "poses.txt")
    assert trajectory_error(poses, truth).rmse < 0.05  # metres
    features_db = out / manifest["outputs"]["features"]
    tracked, matches = read_frame_tracks(features_db.parent / "frame_tracks.npz")
    assert sorted(tracked) == sorted(set(manifest["input"]["frame_names"]) - set(keyframes))
    frame = tracked[0]
    names = manifest["input"]["frame_names"]
    keyframe_before = max((k for k in keyframes if names.index(k) < names.index(frame)), key=names.index)
    (pairs,) = [m for a, b, m in matches if (a, b) == (keyframe_before, frame)]
    descriptors = dict(zip((frame, keyframe_before), sfm.read_descriptors(features_db, [frame, keyframe_before])))
    assert np.array_equal(descriptors[frame][pairs[:, 1]], descriptors[keyframe_before][pairs[:, 0]])

    build(walk, out, tracked_options("sift"))
    status = {s["step"]: s["status"] for s in json.loads((out / "manifest.json").read_text())["steps"]}
    assert status["keyframes"] == "reused" and status["features"] == status["registration"] == "ran"
    assert not (features_db.parent / "frame_tracks.npz").exists()


def test_an_unknown_frame_matching_is_an_input_error():
    with pytest.raises(InputError, match="frame_matching 'flow': give one of sift, tracks"):
        SfmOptions(frame_matching="flow").tracked_frames()


def test_frame_matching_and_the_tracking_options_decide_the_features():
    """Both enter the features step's fingerprint (and so every later step's): a cache of the other mode is never
    reused."""
    from mapper.build import SFM_FEATURE_FIELDS, SFM_MATCHING_FIELDS, sfm_fields

    default = sfm_fields(SfmOptions(), SFM_FEATURE_FIELDS)
    assert sfm_fields(SfmOptions(frame_matching="sift"), SFM_FEATURE_FIELDS) != \
        sfm_fields(SfmOptions(frame_matching="tracks"), SFM_FEATURE_FIELDS)
    tracked = sfm_fields(SfmOptions(frame_matching="tracks"), SFM_FEATURE_FIELDS)
    assert sfm_fields(SfmOptions(frame_matching="tracks", frame_tracks=FrameTrackOptions(window=15)),
                      SFM_FEATURE_FIELDS) != tracked
    # in "sift" mode the tracking options change nothing, so they do not re-run SIFT
    assert sfm_fields(SfmOptions(frame_matching="sift", frame_tracks=FrameTrackOptions(window=15)),
                      SFM_FEATURE_FIELDS) == sfm_fields(SfmOptions(frame_matching="sift"), SFM_FEATURE_FIELDS)
    assert default == sfm_fields(SfmOptions(frame_matching=SfmOptions().frame_matching), SFM_FEATURE_FIELDS)
    # the keyframes' matching does not depend on them
    assert sfm_fields(SfmOptions(frame_matching="sift"), SFM_MATCHING_FIELDS) == \
        sfm_fields(SfmOptions(frame_matching="tracks"), SFM_MATCHING_FIELDS)


def test_builds_from_before_the_new_fields_keep_their_fingerprints():
    """A build cached before frame_matching and init_calibrated_only existed ran SIFT on every frame and let any
    verified pair start a fragment: options with those values give the keys such a build has (neither field in
    any step's key), so its steps are reused; other values are in the key."""
    from mapper.build import sfm_fields

    before = sfm_fields(SfmOptions(frame_matching="sift", init_calibrated_only=False))
    assert not {"frame_matching", "frame_tracks", "init_calibrated_only"} & set(before)
    assert sfm_fields(SfmOptions(frame_matching="sift", init_calibrated_only=True))["init_calibrated_only"] is True
    assert sfm_fields(SfmOptions(frame_matching="tracks", init_calibrated_only=False))["frame_matching"] == "tracks"
