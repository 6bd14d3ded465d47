"""The synthetic long walk of the benchmarks (benchmarks/synth_walk.py): deterministic, two laps of one closed
loop, textured 540x360 frames in the project's pose format."""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from synth_walk import Renderer, WalkOptions, plan_site, walk_poses, write_synthetic_walk  # noqa: E402

from mapper.poses import read_pose_file  # noqa: E402


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    return write_synthetic_walk(tmp_path_factory.mktemp("walk") / "a", 12, seed=3)


def test_same_seed_same_bytes_other_seed_other_frames(walk, tmp_path):
    again = write_synthetic_walk(tmp_path / "b", 12, seed=3)
    for name in walk.names:
        assert (walk.images / name).read_bytes() == (again.images / name).read_bytes(), name
    assert (walk.root / "poses.txt").read_bytes() == (again.root / "poses.txt").read_bytes()
    options = WalkOptions()
    site = plan_site(12, options, seed=4)
    other = Renderer(site, options, seed=4).frame(walk_poses(site, 12, options, seed=4)[0], 0)
    first = cv2.imread(str(walk.images / walk.names[0]))
    assert np.abs(other.astype(float) - first).mean() > 10


def test_files_in_the_project_formats(walk):
    assert walk.names == sorted(p.name for p in walk.images.iterdir())
    poses = read_pose_file(walk.root / "poses.txt")
    assert list(poses) == walk.names
    for name, world_from_cam in poses.items():
        assert np.allclose(world_from_cam, walk.poses[name], atol=1e-5)
        assert np.allclose(world_from_cam[:3, :3] @ world_from_cam[:3, :3].T, np.eye(3), atol=1e-5)
    K = np.loadtxt(walk.root / "K.txt")
    assert K.shape == (3, 3) and K[0, 0] == pytest.approx(495) and K[:2, 2] == pytest.approx([269.5, 179.5])


def test_frames_are_textured_540x360(walk):
    sift = cv2.SIFT_create()
    counts = []
    for name in walk.names[::3]:
        image = cv2.imread(str(walk.images / name), cv2.IMREAD_GRAYSCALE)
        assert image.shape == (360, 540)
        counts.append(len(sift.detect(image, None)))
    assert min(counts) > 400, counts


def test_every_pixel_is_drawn_along_the_walk():
    """The site is closed and tiles crossing the camera plane are clipped, not dropped: no holes anywhere."""
    options = WalkOptions()
    site = plan_site(300, options, seed=0)
    renderer = Renderer(site, options, seed=0)
    for world_from_cam in walk_poses(site, 300, options, seed=0)[::50]:
        renderer.render(world_from_cam)
        assert renderer.coverage > 0.999


def test_two_laps_of_one_closed_loop_at_a_constant_step():
    options = WalkOptions()
    for frames in (300, 1000):
        site = plan_site(frames, options, seed=0)
        poses = walk_poses(site, frames, options, seed=0)
        centres = np.array([p[:3, 3] for p in poses])
        lap1, lap2 = centres[:frames // 2], centres[frames // 2:]
        steps = np.linalg.norm(np.diff(lap1, axis=0), axis=1)
        assert np.median(steps) == pytest.approx(options.step, rel=0.15)
        # lap 1 ends where it began (a loop, not a line) ...
        assert np.linalg.norm(lap1[-1] - lap1[0]) < 3 * options.step
        assert np.ptp(lap1[:, [0, 2]], axis=0).min() > 2.0
        # ... and every frame of lap 2 is close to a frame of lap 1, looking the same way within 40 degrees
        distances = np.linalg.norm(lap2[:, None] - lap1[None], axis=2)
        nearest = distances.argmin(axis=1)
        assert distances.min(axis=1).max() < 0.6
        forward1 = np.array([poses[i][:3, 2] for i in nearest])
        forward2 = np.array([p[:3, 2] for p in poses[frames // 2:]])
        angles = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", forward1, forward2), -1, 1)))
        assert np.median(angles) < 20 and angles.max() < 45
        # the whole walk stays inside the corridor (walls are corridor / 2 from the centre line)
        assert site.cell_size / 2 - options.sway > 0.5
