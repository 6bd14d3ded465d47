"""The landmark step on the real hololens-000 walk, on a map aligned to its metric ground truth (slow: SfM).

The poster on the wall in frames 3-20 must be one landmark, planar, with its normal within 20 degrees of the true
wall normal (data README: the plane fitted to the HoloLens depth of frame 3, in the frame of poses.txt).

The map is built here from frames 0-59 (the poster is in 3-20). To reuse a finished full build instead, set
``LMAP_HOLOLENS_BUILD=/path/to/build`` (an `lmap build ... --align-to poses.txt` folder of hololens-000).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from landmarks.types import KIND_PLANAR
from export.buildfiles import build_output
from mapper.detect import read_detections
from mapper.landmark_step import build_landmarks
from mapper.traversal import open_traversal

pytestmark = pytest.mark.slow

WALL_NORMAL = np.array([-0.894, 0.003, -0.448])
WALL_POINT = np.array([0.06, -0.42, 3.46])
POSTER_FRAMES = range(3, 21)  # frame numbers as in the names, 00003.jpg .. 00020.jpg


@pytest.fixture(scope="module")
def aligned_build(hololens_dir, tmp_path_factory) -> Path:
    reuse = os.environ.get("LMAP_HOLOLENS_BUILD")
    if reuse:
        build_dir = Path(reuse)
        if not (build_dir / "manifest.json").is_file():
            pytest.fail(f"LMAP_HOLOLENS_BUILD={reuse} is not a finished lmap build (no manifest.json)")
        return build_dir
    from mapper.build import BuildOptions, build
    from mapper.traversal import FrameRange, TraversalOptions

    build_dir = tmp_path_factory.mktemp("hololens_landmarks") / "build"
    options = BuildOptions(traversal=TraversalOptions(frames=FrameRange(0, 60)),
                           calibration=str(hololens_dir / "K.txt"), align_to=str(hololens_dir / "poses.txt"),
                           progress=False)
    build(hololens_dir / "images", build_dir, options)
    return build_dir


@pytest.fixture(scope="module")
def landmarks_of_build(aligned_build, hololens_dir):
    from mapper import sfm

    manifest = json.loads((aligned_build / "manifest.json").read_text())
    assert manifest["units"] == "metres", "the test needs a map aligned with --align-to"
    detections = read_detections(build_output(aligned_build, manifest, "detections").parent)
    point_map = sfm.point_map(sfm.read_model(aligned_build / "sparse"), build_output(aligned_build, manifest, "database"),
                              [r["frame"] for r in detections])
    landmark_map, summary = build_landmarks(point_map, open_traversal(hololens_dir / "images"), detections,
                                            units="metres", progress=False)
    return landmark_map, summary


def test_the_poster_is_one_planar_landmark_with_the_walls_normal(landmarks_of_build):
    landmark_map, summary = landmarks_of_build
    frame_of = {kf.keyframe_id: int(Path(kf.name).stem) for kf in landmark_map.keyframes}
    by_id = {lm.landmark_id: lm for lm in landmark_map.landmarks}
    # Landmarks seen in frames 3-20 whose centre lies on the poster's wall, near the poster.
    on_poster = {v.landmark_id for v in landmark_map.views
                 if frame_of[v.keyframe_id] in POSTER_FRAMES
                 and abs((by_id[v.landmark_id].center - WALL_POINT) @ WALL_NORMAL) < 0.15
                 and np.linalg.norm(by_id[v.landmark_id].center - WALL_POINT) < 1.0}
    assert len(on_poster) == 1, f"the poster is split into landmarks {sorted(on_poster)}"
    poster = by_id[on_poster.pop()]
    assert poster.kind == KIND_PLANAR
    angle = np.degrees(np.arccos(np.clip(poster.normal @ WALL_NORMAL, -1, 1)))
    assert angle < 20, f"normal {poster.normal} is {angle:.1f} degrees from the wall's"
    frames_seen = {frame_of[v.keyframe_id] for v in landmark_map.views if v.landmark_id == poster.landmark_id}
    assert len(frames_seen & set(POSTER_FRAMES)) >= 15  # seen again and again, not once
    assert 0.4 < poster.size < 1.5  # metres: a poster, not the wall
    # The objects' points are the compact part; the floor's (the ground landmark, for localization) come on top.
    assert summary.landmark_points - summary.ground_points < 0.5 * summary.sfm_points
