"""Writes the golden map ``tests/data/golden_v1.lmap``: a tiny map of literal, hand-checkable values.

The committed file is what the tests read (``tests/test_mapfile.py::test_golden_map``): it proves that the
current reader still reads a map written by the schema 1.0 writer. Regenerate it only for a deliberate
format change, and then bump the schema version (docs/map-format.md, "Versioning"):

    .venv/bin/python tests/make_golden.py            # writes tests/data/golden_v1.lmap
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

if __package__ in (None, ""):  # run as a script: make the project importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from export.topomap import write_map  # noqa: E402
from landmarks.types import (  # noqa: E402
    EDGE_COVISIBILITY,
    EDGE_ROUTE,
    KIND_COMPACT,
    KIND_PLANAR,
    Edge,
    Keyframe,
    Landmark,
    LandmarkMap,
    LandmarkPoint,
    LandmarkView,
    MapCamera,
    Patch,
)

GOLDEN = Path(__file__).resolve().parent / "data" / "golden_v1.lmap"

RED_BIN = 15  # pure red, HSV (0, 255, 255): hue bin 0, saturation bin 3, value bin 3 -> 0*16 + 3*4 + 3
BLUE_BIN = 175  # pure blue, HSV (120, 255, 255) in OpenCV's 0..180 hue: hue bin 10 -> 10*16 + 15


def one_hot(index: int) -> np.ndarray:
    histogram = np.zeros(256, dtype=np.float32)
    histogram[index] = 1.0
    return histogram


def solid_png(width: int, height: int, bgr: tuple[int, int, int]) -> bytes:
    ok, png = cv2.imencode(".png", np.full((height, width, 3), bgr, dtype=np.uint8))
    assert ok
    return png.tobytes()


def descriptor_of(point_id: int) -> np.ndarray:
    return ((np.arange(128) + point_id) % 256).astype(np.uint8)


def pose_at(x: float) -> np.ndarray:
    pose = np.eye(4)
    pose[0, 3] = x
    return pose


def view(landmark: Landmark, keyframe: Keyframe, box, num_points: int) -> LandmarkView:
    in_cam = keyframe.world_from_cam[:3, :3].T @ (landmark.center - keyframe.world_from_cam[:3, 3])
    distance = float(np.sqrt(np.sum(in_cam**2)))
    return LandmarkView(landmark_id=landmark.landmark_id, keyframe_id=keyframe.keyframe_id, box=box,
                        num_points=num_points, bearing_cam=in_cam / distance, distance=distance)


def build_golden_map() -> LandmarkMap:
    camera = MapCamera(camera_id=1, model="PINHOLE", width=640, height=480,
                       params=np.array([500.0, 500.0, 320.5, 240.5]))
    keyframes = [Keyframe(keyframe_id=1, name="00000.png", index=0, camera_id=1, world_from_cam=pose_at(0.0),
                          timestamp=0.0),
                 Keyframe(keyframe_id=2, name="00001.png", index=1, camera_id=1, world_from_cam=pose_at(0.5),
                          timestamp=0.5),
                 Keyframe(keyframe_id=3, name="00002.png", index=2, camera_id=1, world_from_cam=pose_at(1.0),
                          timestamp=None)]
    poster = Landmark(landmark_id=1, kind=KIND_PLANAR, center=np.array([0.5, 0.0, 3.0]), axes=np.eye(3),
                      extent=np.array([1.0, 0.6, 0.0]), normal=np.array([0.0, 0.0, -1.0]), colour_name="red",
                      hsv_histogram=one_hot(RED_BIN), size=1.0, num_views=3, keyframe_ids=[1, 2, 3],
                      point_ids=[11, 12, 13])
    crate = Landmark(landmark_id=2, kind=KIND_COMPACT, center=np.array([1.5, 0.5, 2.0]),
                     axes=np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]),
                     extent=np.array([0.4, 0.4, 0.8]), normal=None, colour_name="blue",
                     hsv_histogram=one_hot(BLUE_BIN), size=0.8, num_views=2, keyframe_ids=[2, 3], point_ids=[21, 22])
    points = [LandmarkPoint(point_id=pid, landmark_id=lid, xyz=np.array(xyz), rgb=np.array(rgb, dtype=np.uint8),
                            descriptor=descriptor_of(pid), num_observations=nobs)
              for pid, lid, xyz, rgb, nobs in [
                  (11, 1, [0.0, -0.3, 3.0], [200, 10, 10], 3),
                  (12, 1, [1.0, -0.3, 3.0], [210, 20, 20], 3),
                  (13, 1, [0.5, 0.3, 3.0], [220, 30, 30], 2),
                  (21, 2, [1.3, 0.3, 1.6], [10, 10, 200], 2),
                  (22, 2, [1.7, 0.7, 2.4], [20, 20, 210], 2)]]
    views = [view(poster, keyframes[0], (220.0, 150.0, 420.0, 250.0), 3),
             view(poster, keyframes[1], (140.0, 150.0, 340.0, 250.0), 3),
             view(poster, keyframes[2], (60.0, 150.0, 260.0, 250.0), 2),
             view(crate, keyframes[1], (540.0, 280.0, 600.0, 400.0), 2),
             view(crate, keyframes[2], (400.0, 280.0, 460.0, 400.0), 2)]
    patches = [Patch(patch_id=101, landmark_id=1, keyframe_id=1, box=(220.0, 150.0, 228.0, 156.0),
                     png=solid_png(8, 6, (0, 0, 255)), hsv_histogram=one_hot(RED_BIN), num_merged=3),
               Patch(patch_id=201, landmark_id=2, keyframe_id=3, box=(400.0, 280.0, 406.0, 286.0),
                     png=solid_png(6, 6, (255, 0, 0)), hsv_histogram=one_hot(BLUE_BIN), num_merged=2)]
    offset = crate.center - poster.center  # (1.0, 0.5, -1.0), length 1.5
    edges = [Edge(kind=EDGE_COVISIBILITY, landmark_a=1, landmark_b=2, weight=2.0, offset=offset, distance=1.5),
             Edge(kind=EDGE_ROUTE, landmark_a=1, landmark_b=2, weight=1.0, offset=offset, distance=1.5)]
    return LandmarkMap(units="metres", cameras=[camera], keyframes=keyframes, landmarks=[poster, crate],
                       points=points, views=views, patches=patches, edges=edges,
                       meta={"tool_version": "0.1.0", "source": "tests/make_golden.py"})


if __name__ == "__main__":
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else GOLDEN
    summary = write_map(build_golden_map(), out)
    print(summary.format_text())
