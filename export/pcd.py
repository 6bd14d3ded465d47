"""Points as a binary PCD (PCL's point cloud format: what ROS, PCL and Autoware tools load), with colour.

Fields ``x y z`` (float32, map frame, map units) and ``rgb`` (PCL's packed colour: one uint32 0x00RRGGBB).
open3d encodes the file (``write_point_cloud``, binary) into a temporary file beside the target; lmap then
adds one header comment, the signature (``# landmark-map points (UNITS)``, which PCD readers skip), and renames
the result into place (``files.write_bytes_atomic``), so a crash never leaves half a file under the final name.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from export.errors import MapFileError
from export.files import write_bytes_atomic
from landmarks.types import LandmarkMap

SIGNATURE = b"# landmark-map points"  # a header comment line: files.check_overwritable
EMPTY_FIRST_LINE = "# .PCD v0.7 - Point Cloud Data file format"  # what open3d writes first


def pcd_bytes(xyz: np.ndarray, rgb: np.ndarray, units: str) -> bytes:
    """The binary PCD of ``xyz`` (N, 3) and ``rgb`` (N, 3) uint8, encoded by open3d in a temporary file of the
    system's temporary folder (open3d writes only to a path; never beside the user's output, where a kill would
    leave it), read back for the caller to write atomically."""
    import open3d as o3d  # large: imported only by the PCD export

    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    rgb = np.asarray(rgb, dtype=np.uint8).reshape(-1, 3)
    if len(xyz) == 0:  # open3d refuses to write an empty cloud; an empty map (valid) is a PCD of 0 points
        return (f"{EMPTY_FIRST_LINE}\n{SIGNATURE.decode()} ({units})\nVERSION 0.7\nFIELDS x y z rgb\nSIZE 4 4 4 4\n"
                "TYPE F F F U\nCOUNT 1 1 1 1\nWIDTH 0\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 0\nDATA binary\n").encode()
    cloud = o3d.geometry.PointCloud()
    cloud.points = o3d.utility.Vector3dVector(xyz)
    cloud.colors = o3d.utility.Vector3dVector(rgb.astype(np.float64) / 255.0)  # open3d packs round(c * 255)
    handle, temporary = tempfile.mkstemp(prefix="lmap-pcd-", suffix=".pcd")  # open3d reads the suffix
    os.close(handle)
    try:
        if not o3d.io.write_point_cloud(temporary, cloud, write_ascii=False, compressed=False, print_progress=False):
            raise MapFileError(f"open3d could not write a PCD file at {temporary}")
        data = Path(temporary).read_bytes()
    finally:
        os.unlink(temporary)
    first, rest = data.split(b"\n", 1)  # "# .PCD v0.7 - Point Cloud Data file format", then VERSION ...
    return first + b"\n" + SIGNATURE + f" ({units})".encode() + b"\n" + rest


def write_pcd(path: str | os.PathLike, xyz: np.ndarray, rgb: np.ndarray, units: str) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(path, pcd_bytes(xyz, rgb, units))


def export_pcd(landmark_map: LandmarkMap, path: str | os.PathLike) -> None:
    """The map file's points (every landmark's, the ground's too) in their own colours."""
    xyz = np.array([p.xyz for p in landmark_map.points], dtype=np.float64).reshape(-1, 3)
    rgb = np.array([p.rgb for p in landmark_map.points], dtype=np.uint8).reshape(-1, 3)
    write_pcd(path, xyz, rgb, landmark_map.units)
