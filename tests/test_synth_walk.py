"""The synthetic long walk of the benchmarks (benchmarks/synth_walk.py): deterministic, two laps of one closed
loop, textured 540x360 frames in the project's pose format."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from synth_walk import (Renderer, WalkOptions, frame_looks, plain_texture, plan_site, repeat_texture,  # noqa: E402
                        walk_poses, walk_samples, wall_styles, wall_texture, write_synthetic_walk)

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


def test_frames_are_textured_540x360(walk, tmp_path):
    """Every frame is 540x360; ordinary walls (posters, notices) give SIFT plenty to find: measured on the walk
    with no plain or repeated walls (in an 8-cell loop a frame in 4 stands in front of one)."""
    for name in walk.names:
        assert cv2.imread(str(walk.images / name)).shape == (360, 540, 3)
    walk = write_synthetic_walk(tmp_path / "ordinary", 12, seed=3, options=WalkOptions(plain_share=0, repeat_share=0))
    assert walk.styles == ["wall"] * len(walk.styles)
    sift = cv2.SIFT_create()
    counts = []
    for name in walk.names[::3]:
        image = cv2.imread(str(walk.images / name), cv2.IMREAD_GRAYSCALE)
        assert image.shape == (360, 540)
        counts.append(len(sift.detect(image, None)))
    assert np.median(counts) > 400 and min(counts) > 50, counts


def test_every_pixel_is_drawn_along_the_walk():
    """The site is closed and tiles crossing the camera plane are clipped, not dropped: no holes anywhere."""
    options = WalkOptions()
    site = plan_site(300, options, seed=0)
    renderer = Renderer(site, options, seed=0)
    for world_from_cam in walk_poses(site, 300, options, seed=0)[::50]:
        renderer.render(world_from_cam)
        assert renderer.coverage > 0.999


def test_two_laps_of_one_closed_loop_on_two_paths_at_a_varying_pace():
    options = WalkOptions()
    for frames in (300, 1000):
        site = plan_site(frames, options, seed=0)
        poses = walk_poses(site, frames, options, seed=0)
        centres = np.array([p[:3, 3] for p in poses])
        lap1, lap2 = centres[:frames // 2], centres[frames // 2:]
        steps = np.linalg.norm(np.diff(lap1, axis=0), axis=1)
        assert np.median(steps) == pytest.approx(options.step, rel=0.15)
        assert np.percentile(steps, 90) / np.percentile(steps, 10) > 1.4  # the pace varies
        # lap 1 ends where it began (a loop, not a line) ...
        assert np.linalg.norm(lap1[-1] - lap1[0]) < 3 * options.step
        assert np.ptp(lap1[:, [0, 2]], axis=0).min() > 2.0
        # ... every frame of lap 2 is near a frame of lap 1, mostly looking the same way ...
        distances = np.linalg.norm(lap2[:, None] - lap1[None], axis=2)
        nearest = distances.argmin(axis=1)
        assert distances.min(axis=1).max() < 0.9
        forward1 = np.array([poses[i][:3, 2] for i in nearest])
        forward2 = np.array([p[:3, 2] for p in poses[frames // 2:]])
        angles = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", forward1, forward2), -1, 1)))
        assert np.median(angles) < 25 and np.percentile(angles, 90) < 50
        # ... but not on lap 1's path: its centre line is lap_offset to the side, and the camera lower
        assert np.median(distances.min(axis=1)) > 0.12
        assert np.mean(lap2[:, 1]) - np.mean(lap1[:, 1]) == pytest.approx(options.lap_eye_drop, abs=0.01)
        # quick looks to the side: the yaw about the walking direction reaches well past the gaze's own swing
        headings = np.degrees(np.arctan2(forward2[:, 0], forward2[:, 2]))
        turn = np.degrees(np.abs(np.diff(np.unwrap(np.radians(headings)))))
        assert turn.max() > 3.0
        # the whole walk stays inside the corridor (walls are corridor / 2 from the centre line)
        assert site.cell_size / 2 - options.sway - options.lap_offset / 2 > 0.4


def test_lap_2_under_dimmer_warmer_light(walk):
    laps = np.array(walk.laps)
    images = np.array([cv2.imread(str(walk.images / name)).astype(float) for name in walk.names])
    brightness = images.mean(axis=(1, 2, 3))
    assert brightness[laps == 1].mean() < 0.9 * brightness[laps == 0].mean()
    red_over_blue = images[..., 2].mean(axis=(1, 2)) / images[..., 0].mean(axis=(1, 2))
    assert red_over_blue[laps == 1].mean() > 1.1 * red_over_blue[laps == 0].mean()


def test_motion_blur_along_the_image_motion():
    """The blur is the image motion over the shutter time: a few pixels on most frames, more in turns and
    glances; a blurred frame has less fine detail than the same frame rendered sharp, across the motion."""
    options = WalkOptions()
    site = plan_site(300, options, seed=0)
    poses = walk_poses(site, 300, options, seed=0)
    renderer = Renderer(site, options, seed=0)
    looks = frame_looks(site, poses, walk_samples(site, 300, options, seed=0), renderer.K, options, seed=0)
    lengths = np.array([np.hypot(*look.blur) for look in looks])
    assert 1.5 < np.median(lengths) < 10 and lengths.max() > 10
    index = int(lengths.argmax())
    look = looks[index]
    sharp = renderer.frame(poses[index], index, replace(look, blur=(0.0, 0.0))).astype(np.float32)
    blurred = renderer.frame(poses[index], index, look).astype(np.float32)
    across = np.array([-look.blur[1], look.blur[0]]) / lengths[index]
    along = np.array(look.blur) / lengths[index]

    def detail(image, direction):  # mean absolute derivative along a direction (smoothed against the noise)
        grey = cv2.GaussianBlur(image.mean(axis=2), (0, 0), 1.0)
        return np.abs(cv2.Sobel(grey, cv2.CV_32F, 1, 0) * direction[0] + cv2.Sobel(grey, cv2.CV_32F, 0, 1)
                      * direction[1]).mean()

    assert detail(blurred, along) < 0.6 * detail(sharp, along)
    assert detail(blurred, along) < detail(blurred, across)


def test_plain_and_repeated_walls():
    options = WalkOptions()
    site = plan_site(3000, options, seed=0)
    styles = np.array(site.styles)
    assert 0.08 < np.mean(styles == "plain") < 0.25 and 0.05 < np.mean(styles == "repeat") < 0.18
    # every wall of a repeated cell shows that cell's one panel (at least its two sides); every other face has
    # its own texture
    repeated = [t for t in site.tiles if t.kind == "repeat"]
    faces_per_panel = {texture: {t.face for t in repeated if t.texture == texture} for texture in
                       {t.texture for t in repeated}}
    assert len(faces_per_panel) == np.sum(styles == "repeat")
    assert min(len(faces) for faces in faces_per_panel.values()) >= 2
    others = [t for t in site.tiles if t.kind != "repeat"]
    assert all(t.texture == t.face for t in others)
    sift = cv2.SIFT_create()
    shape = (640, 540)
    rng = np.random.default_rng(0)
    plain = [len(sift.detect(plain_texture(rng, shape), None)) for _ in range(3)]
    walls = [len(sift.detect(wall_texture(rng, shape), None)) for _ in range(3)]
    assert max(plain) < 0.2 * min(walls), (plain, walls)
    panel = repeat_texture(rng, shape).astype(np.float32)
    assert np.abs(panel[:, :135] - panel[:, 135:270]).mean() < 1.0  # the panel is tiled


def longest_run(styles, kind: str) -> int:
    """The longest run of ``kind`` cells around the loop (the last cell is the first one's neighbour)."""
    flags = [style == kind for style in styles]
    if all(flags):
        return len(flags)
    start = flags.index(False)  # walk from an other cell so that a run across the loop's seam is counted once
    longest = run = 0
    for flag in flags[start:] + flags[:start]:
        run = run + 1 if flag else 0
        longest = max(longest, run)
    return longest


def test_repeated_and_plain_cells_honour_their_shares_at_every_length():
    """The layout alone (no rendering). With a random draw per cell, seed 0 gave the 1,000-frame loop 10 of 28
    cells of repeated wallpaper (36 %, repeat_share asks 10 %) in runs of 6 and 4 cells."""
    options = WalkOptions()
    for frames in (300, 1000, 3000):
        for seed in (0, 1):
            styles = plan_site(frames, options, seed=seed).styles
            n = len(styles)
            assert styles.count("repeat") == round(options.repeat_share * n), (frames, seed, styles)
            assert styles.count("plain") == round(options.plain_share * n), (frames, seed, styles)
            assert longest_run(styles, "repeat") == 1, (frames, seed, styles)
            assert longest_run(styles, "plain") <= 4, (frames, seed, styles)
            if styles.count("repeat") >= 3:  # spread: no stretch of the loop holds much more than its share
                positions = [i for i, style in enumerate(styles) if style == "repeat"]
                gaps = np.diff(positions + [positions[0] + n])
                assert gaps.max() <= 2.5 * n / len(positions), (frames, seed, styles)


def test_wall_styles_seeded_and_neighbours_only_when_the_share_forces_them():
    options = WalkOptions()
    assert wall_styles(28, options, np.random.default_rng(7)) == wall_styles(28, options, np.random.default_rng(7))
    for share, longest in ((0.5, 1), (0.6, 2), (1.0, 28)):
        styles = wall_styles(28, replace(options, repeat_share=share), np.random.default_rng(7))
        assert styles.count("repeat") == round(share * 28) and longest_run(styles, "repeat") == longest, styles
