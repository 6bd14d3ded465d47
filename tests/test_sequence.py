"""Sequence mode (``lmap localize --sequence``, ``Localizer.track``): a rendered room mapped by one walk and
localized along another walk with known motion; a foreign frame in the stream; the results' fields."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from mapper.cli import main
from mapper.errors import InputError
from mapper.evaluate import check_result_record, rotation_error_deg
from mapper.localize import LocalizationResult, Localizer
from mapper.sequence import FrameSift, SequenceOptions, SequenceResult, SequenceTracker
from tests.scenes import render, room_tiles, walk_poses

SIZE = (480, 360)
FOCAL = 380.0
K = np.array([[FOCAL, 0, (SIZE[0] - 1) / 2], [0, FOCAL, (SIZE[1] - 1) / 2], [0, 0, 1]])


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def stream_poses(num_frames: int, step: float = 0.05, start: float = 0.3) -> list[np.ndarray]:
    """world_from_cam of a second walk down the room: slower than the map's, another sway, yaw and pitch."""
    poses = []
    for i in range(num_frames):
        phase = i / 9.0
        pose = np.eye(4)
        pose[:3, :3] = Rotation.from_euler("yx", [np.radians(9) * np.sin(phase + 0.5),
                                                  np.radians(4) * np.sin(phase / 1.5)]).as_matrix()
        pose[:3, 3] = [0.15 * np.sin(phase * 0.7 + 1.0), 0.05 * np.sin(phase), start + i * step]
        poses.append(pose)
    return poses


def write_frames(folder, prefix: str, poses: list[np.ndarray], tiles) -> dict[str, np.ndarray]:
    folder.mkdir(parents=True, exist_ok=True)
    truth = {}
    for i, world_from_cam in enumerate(poses):
        name = f"{prefix}{i:05d}.png"
        cv2.imwrite(str(folder / name), render(tiles, K, np.linalg.inv(world_from_cam), SIZE))
        truth[name] = world_from_cam
    return truth


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    """A metric map of a rendered room from a 24-frame walk (0.12 m steps), and a 40-frame stream (0.05 m
    steps) along another path through it, with their true poses."""
    root = tmp_path_factory.mktemp("sequence")
    tiles = room_tiles(0)
    truth = write_frames(root / "map", "map", walk_poses(24), tiles)
    truth |= write_frames(root / "stream", "seq", stream_poses(40), tiles)
    (root / "poses.txt").write_text("".join(f"{name} " + " ".join(f"{v:.9f}" for v in pose.reshape(-1)) + "\n"
                                            for name, pose in truth.items()))
    np.savetxt(root / "K.txt", K)
    result = run("build", root / "map", "--calibration", root / "K.txt", "--align-to", root / "poses.txt",
                 "-o", root / "out", "--quiet")
    assert result.exit_code == 0, result.output
    return root, truth


def stream(root):
    names = sorted(p.name for p in (root / "stream").iterdir())
    return [(name, cv2.imread(str(root / "stream" / name), cv2.IMREAD_COLOR)) for name in names]


def pose_errors(result, truth) -> tuple[float, float]:
    return (float(np.linalg.norm(result.world_from_cam[:3, 3] - truth[result.image][:3, 3])),
            rotation_error_deg(result.world_from_cam, truth[result.image]))


@pytest.mark.slow
def test_a_stream_is_tracked_accurately_and_rechecked(room):
    root, truth = room
    localizer = Localizer.from_map(root / "out" / "map.lmap")
    localizer.start_sequence(SequenceOptions(recheck=15))
    single_image_calls = []
    single_image = localizer.localize
    localizer.localize = lambda *args, **kwargs: single_image_calls.append(1) or single_image(*args, **kwargs)
    results = [localizer.track(image, name) for name, image in stream(root)]
    assert all(r.localized for r in results), [(r.image, r.reason) for r in results if not r.localized]
    for r in results:
        translation, rotation = pose_errors(r, truth)
        assert translation < 0.05 and rotation < 1.0, (r.image, r.method, translation, rotation)
    methods = [r.method for r in results]
    # Global on the first frame and on every 15th; tracked in between, each time from the frame before.
    assert [i for i, m in enumerate(methods) if m == "global"] == [0, 15, 30]
    assert all(r.tracking_lost.startswith("recheck") for r in results[15::15])
    assert all(r.tracked_points >= 20 and r.inliers >= 20 for r in results if r.method == "tracked")
    assert all(r.time_ms > 0 for r in results)
    # A tracked frame never runs the single-image path (its full-image SIFT and search): only the 3 global ones do.
    assert len(single_image_calls) == 3


@pytest.mark.slow
def test_a_foreign_frame_is_not_localized_and_tracking_comes_back(room):
    """A frame of another room at the true pose: the previous frame's matches tracked into it must not carry the
    pose (every inlier is verified in the frame itself); the stream recovers after it."""
    root, truth = room
    frames = stream(root)[:14]
    other_room = room_tiles(seed=7)
    foreign = render(other_room, K, np.linalg.inv(truth[frames[6][0]]), SIZE)
    frames[6] = (frames[6][0], foreign)
    frames[9] = (frames[9][0], np.zeros_like(frames[9][1]))  # a black frame
    tracker = SequenceTracker(Localizer.from_map(root / "out" / "map.lmap"), SequenceOptions(recheck=0))
    results = [tracker.track(image, name) for name, image in frames]
    for bad in (results[6], results[9]):
        assert not bad.localized and bad.world_from_cam is None and bad.reason
        assert bad.method == "global" and bad.tracking_lost  # tracking was tried, dropped, then the global path
    assert "tracking" in results[6].tracking_lost
    for index in (7, 10):  # the frame after: global again (nothing to track from), then tracking resumes
        assert results[index].localized and results[index].method == "global" and results[index].tracking_lost is None
        assert results[index + 1].localized and results[index + 1].method == "tracked"
    assert sum(r.localized for r in results) == len(results) - 2


@pytest.mark.slow
def test_cli_sequence_results_evaluate(room, tmp_path):
    root, truth = room
    results_path = tmp_path / "seq.jsonl"
    result = run("localize", root / "out" / "map.lmap", root / "stream", "--sequence", "--recheck", "20",
                 "-o", results_path, "--quiet")
    assert result.exit_code == 0, result.output
    records = [json.loads(line) for line in results_path.read_text().splitlines()]
    assert [r["image"] for r in records] == sorted(n for n in truth if n.startswith("seq"))
    assert {r["method"] for r in records} == {"global", "tracked"}
    assert [r["method"] for r in records].count("global") == 2  # frames 0 and 20
    assert all(set(r) >= {"method", "tracking_lost", "tracked_points", "time_ms"} for r in records)
    evaluation = run("evaluate", results_path, "--gt", root / "poses.txt", "--json")
    assert evaluation.exit_code == 0, evaluation.output
    figures = json.loads(evaluation.output)
    assert figures["gross_errors"] == 0 and figures["recall"]["0.05m/5deg"] == 1.0


# ---------------------------------------------------------------------------------------------- fast

def test_recheck_needs_sequence(tmp_path):
    map_file = tmp_path / "map.lmap"
    map_file.write_bytes(b"x")
    result = run("localize", map_file, map_file, "--recheck", "5", "-o", tmp_path / "r.jsonl")
    assert result.exit_code == 2 and "--recheck applies to --sequence only" in result.output


def test_cli_default_recheck_is_the_options():
    help_text = run("localize", "--help").output
    assert f"[default: {SequenceOptions().recheck}]" in " ".join(help_text.split())


def test_bad_sequence_options_are_refused():
    for options in (SequenceOptions(recheck=-1), SequenceOptions(lk_window=8), SequenceOptions(ratio=0.0),
                    SequenceOptions(search_radius_px=0.0)):
        with pytest.raises(InputError, match="sequence options"):
            options.validate()


def test_sequence_records_are_results_and_old_ones_still_are():
    pose = np.eye(4)
    record = SequenceResult(image="a.png", localized=True, world_from_cam=pose, method="tracked", inliers=30,
                            tracked_points=41).to_record()
    assert record["method"] == "tracked" and record["tracking_lost"] is None and record["tracked_points"] == 41
    check_result_record(record, "new")
    old = LocalizationResult(image="a.png", localized=True, world_from_cam=pose).to_record()
    assert "method" not in old
    check_result_record(old, "old")


def test_frame_sift_describes_its_own_keypoints_as_detection_does():
    """Descriptors at given keypoints (the tracked ones) equal those of the same keypoints when detected, in the
    map's RootSIFT uint8 form (norm 512)."""
    image = cv2.cvtColor(render(room_tiles(0), K, np.linalg.inv(walk_poses(1)[0]), SIZE), cv2.COLOR_BGR2GRAY)
    sift = FrameSift(contrast_threshold=0.012)
    xy, size, angle = sift.detect(image, None)
    assert len(xy) > 100
    descriptors = sift.describe(image, xy, size, angle)
    assert descriptors.dtype == np.uint8 and descriptors.shape == (len(xy), 128)
    norms = np.linalg.norm(descriptors.astype(float), axis=1)
    assert np.all(np.abs(norms - 512) < 20)
    # Shifted by a pixel and a degree (a tracked point): still nearer to its own descriptor than to any other.
    moved = sift.describe(image, xy + 0.7, size * 1.05, (angle + 1.0) % 360)
    distances = np.linalg.norm(moved[:, None].astype(float) - descriptors[None].astype(float), axis=2)
    assert np.mean(np.argmin(distances, axis=1) == np.arange(len(xy))) > 0.9
