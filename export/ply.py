"""The map's landmark points as a binary little-endian PLY, coloured by their own RGB or by landmark.

Vertex properties: ``x y z`` (double, map frame), ``red green blue`` (uchar), ``landmark_id`` (int).
Readable by open3d, trimesh, MeshLab and CloudCompare.
"""

from __future__ import annotations

import colorsys
import os

import numpy as np

from export.files import write_bytes_atomic
from landmarks.types import LandmarkMap

SIGNATURE = b"comment landmark-map points"  # the header line that says lmap wrote it (files.check_overwritable)

COLOUR_BY = ("rgb", "landmark")

_VERTEX = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("red", "u1"), ("green", "u1"), ("blue", "u1"),
                    ("landmark_id", "<i4")])


def landmark_colour(landmark_id: int) -> tuple[int, int, int]:
    """A distinct, stable colour per landmark id (golden-ratio hue steps)."""
    hue = (landmark_id * 0.618033988749895) % 1.0
    r, g, b = colorsys.hsv_to_rgb(hue, 0.8, 0.95)
    return int(round(r * 255)), int(round(g * 255)), int(round(b * 255))


def ply_bytes(landmark_map: LandmarkMap, *, colour_by: str = "rgb") -> bytes:
    if colour_by not in COLOUR_BY:
        raise ValueError(f"colour_by {colour_by!r}: expected one of {COLOUR_BY}")
    vertices = np.zeros(len(landmark_map.points), dtype=_VERTEX)
    for i, point in enumerate(landmark_map.points):
        rgb = np.asarray(point.rgb) if colour_by == "rgb" else landmark_colour(point.landmark_id)
        vertices[i] = (*np.asarray(point.xyz, dtype=np.float64), *rgb, point.landmark_id)
    header = "\n".join([
        "ply", "format binary_little_endian 1.0",
        f"comment {SIGNATURE.decode()} ({landmark_map.units}), colour by {colour_by}",
        f"element vertex {len(vertices)}",
        "property double x", "property double y", "property double z",
        "property uchar red", "property uchar green", "property uchar blue",
        "property int landmark_id", "end_header", ""])
    return header.encode("ascii") + vertices.tobytes()


def export_ply(landmark_map: LandmarkMap, path: str | os.PathLike, *, colour_by: str = "rgb") -> None:
    write_bytes_atomic(path, ply_bytes(landmark_map, colour_by=colour_by))
