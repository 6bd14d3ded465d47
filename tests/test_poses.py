"""Pose files and Sim3 alignment against known transforms."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mapper.errors import InputError
from mapper.poses import (format_pose_lines, match_priors, read_pose_file, robust_umeyama, trajectory_error,
                          umeyama)


def random_poses(n, seed=0):
    rng = np.random.default_rng(seed)
    poses = {}
    for i in range(n):
        pose = np.eye(4)
        pose[:3, :3] = Rotation.from_rotvec(rng.normal(0, 0.3, 3)).as_matrix()
        pose[:3, 3] = [i * 0.1, np.sin(i / 3.0), rng.normal(0, 0.2)]
        poses[f"{i:05d}.jpg"] = pose
    return poses


def test_round_trip(tmp_path):
    poses = random_poses(10)
    path = tmp_path / "poses.txt"
    path.write_text("# comment\n" + format_pose_lines(poses))
    loaded = read_pose_file(path)
    assert list(loaded) == sorted(poses)
    for name in poses:
        np.testing.assert_allclose(loaded[name], poses[name], atol=1e-8)


@pytest.mark.parametrize("line, message", [
    ("a 1 2 3", "NAME and 16 numbers"),
    ("a " + " ".join(["x"] * 16), r"entry 1 of 16 \('x'\) is not a number"),
    ("a 1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 nan", r"entry 16 of 16 \('nan'\) is not a finite number"),
    ("a 1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 2", "last row"),
    ("a 2 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1", "not a rotation"),
])
def test_bad_pose_lines(tmp_path, line, message):
    path = tmp_path / "p.txt"
    path.write_text(line + "\n")
    with pytest.raises(InputError, match=message):
        read_pose_file(path)


def test_umeyama_recovers_known_similarity():
    rng = np.random.default_rng(1)
    source = rng.normal(size=(50, 3))
    rotation = Rotation.from_rotvec([0.3, -1.0, 0.5]).as_matrix()
    target = 2.5 * source @ rotation.T + [1.0, -2.0, 3.0]
    sim = umeyama(source, target)
    assert sim.scale == pytest.approx(2.5)
    np.testing.assert_allclose(sim.rotation, rotation, atol=1e-9)
    np.testing.assert_allclose(sim.apply(source), target, atol=1e-9)


def test_robust_umeyama_ignores_outliers():
    rng = np.random.default_rng(2)
    source = rng.normal(size=(40, 3))
    target = 0.5 * source + [0.0, 1.0, 0.0]
    target[:4] += 5.0  # four bad priors
    sim, inliers = robust_umeyama(source, target)
    assert not inliers[:4].any() and inliers[4:].all()
    assert sim.scale == pytest.approx(0.5, rel=1e-6)


def test_robust_umeyama_is_not_pulled_to_a_point_by_a_far_off_tail():
    """A map whose last frames sit 1e5 units away (a fragment's tail mapped at another scale): the fit of every
    centre shrinks the map to nearly a point, where no residual stands out; the least-median start does not."""
    angles = np.linspace(0, 4 * np.pi, 200)
    target = np.column_stack([5 * np.cos(angles), 5 * np.sin(angles), 0.1 * angles])  # two laps, metres
    source = (target - [1.0, 2.0, 0.0]) / 3.0  # the map: another frame, a third of the scale
    source[-10:] *= 1e5  # its tail, far off
    plain = umeyama(source, target)
    assert plain.scale < 1e-3  # the trap: every centre's fit
    sim, inliers = robust_umeyama(source, target)
    assert sim.scale == pytest.approx(3.0, rel=1e-6)
    assert not inliers[-10:].any() and inliers[:-10].all()


def test_trajectory_error_is_zero_for_a_similar_copy():
    poses = random_poses(20)
    rotation = Rotation.from_rotvec([0.0, 0.7, 0.0]).as_matrix()
    moved = {}
    for name, pose in poses.items():
        copy = np.eye(4)
        copy[:3, :3] = rotation @ pose[:3, :3]
        copy[:3, 3] = 3.0 * rotation @ pose[:3, 3] + 1.0
        moved[name] = copy
    error = trajectory_error(moved, poses)
    assert error.rmse < 1e-9 and error.num_frames == 20
    moved["00005.jpg"][:3, 3] += 3.0  # 1 m in the reference frame after the 1/3 scale
    assert trajectory_error(moved, poses).max > 0.5
    with pytest.raises(InputError, match="only 0 frames"):
        trajectory_error({"x": np.eye(4)}, poses)


def test_names_with_spaces_round_trip(tmp_path):
    """The name is everything before the last 16 fields: 'frame 1.png', 'IMG 2 (copy).jpg', Unicode."""
    poses = random_poses(3)
    named = {"frame 1.png": poses["00000.jpg"], "IMG 2 (copy) 7.jpg": poses["00001.jpg"],
             "café 写真 3.png": poses["00002.jpg"]}
    path = tmp_path / "poses.txt"
    path.write_text(format_pose_lines(named, list(named)), encoding="utf-8")
    loaded = read_pose_file(path)
    assert list(loaded) == list(named)
    for name in named:
        np.testing.assert_allclose(loaded[name], named[name], atol=1e-8)


@pytest.mark.parametrize("name", [" leading.png", "trailing.png ", "#comment.png", "two\nlines.png", ""])
def test_names_that_cannot_round_trip_are_refused_by_the_writer(name):
    with pytest.raises(InputError, match="cannot be written in a NAME"):
        format_pose_lines({name: np.eye(4)}, [name])


def test_priors_are_matched_by_name_then_file_name():
    poses = random_poses(5)
    assert len(match_priors(poses, list(poses), "p.txt")) == 5
    by_file_name = {f"rgb/{name}": pose for name, pose in poses.items()}
    assert set(match_priors(by_file_name, list(poses), "p.txt")) == set(poses)
    with pytest.raises(InputError, match=r"only 0 of the 5 frames have a pose there \(it names 5 frames, e.g. "
                                         r"x00000.jpg.*first frames without one: 00000.jpg, 00001.jpg, 00002.jpg"):
        match_priors({f"x{n}": p for n, p in poses.items()}, list(poses), "p.txt")
    line = {f"{i}.jpg": np.eye(4) for i in range(4)}
    for i, pose in enumerate(line.values()):
        pose[0, 3] = i
    with pytest.raises(InputError, match="lie on a line or a point"):
        match_priors(line, list(line), "p.txt")
