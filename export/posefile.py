"""The ``NAME + 16 numbers`` pose format, reader and writer in one place: ``keyframes.txt``, ``--align-to``
priors and the ground truth in ``../shared/data`` all use it.

One line per frame, ``NAME m00 m01 m02 m03 m10 ... m33``: the row-major 4x4 **world_from_cam**
(camera-to-world) matrix. The name is everything before the last 16 fields, so it may hold spaces
(``frame 1.png``); blank lines and lines starting with ``#`` are comments.
"""

from __future__ import annotations

import numpy as np

from export.errors import MapFileError


class PoseFileError(MapFileError):
    """A pose file that breaks the format; the message names the file and the line."""


def split_pose_line(text: str) -> tuple[str, list[str]]:
    """``(NAME, 16 fields)`` of a stripped ``NAME + 16 numbers`` line: the name is everything before the last
    16 whitespace-separated fields (it may hold spaces). Fewer than 17 fields: ``(text, [])``."""
    parts = text.rsplit(None, 16)
    if len(parts) != 17:
        return text, []
    return parts[0], parts[1:]


def parse_pose_text(text: str, where: str, *, require_poses: bool = True) -> dict[str, np.ndarray]:
    """``{name: 4x4 world_from_cam}`` in file order; :class:`PoseFileError` naming ``where`` and the line for any
    malformed line (not 16 finite numbers, last row not 0 0 0 1, no rotation, a name twice), and for a file
    without a pose unless ``require_poses`` is False."""
    poses: dict[str, np.ndarray] = {}
    for line_no, line in enumerate(text.split("\n"), 1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        name, fields = split_pose_line(stripped)
        if not fields:
            raise PoseFileError(f"{where}:{line_no}: expected NAME and 16 numbers (row-major 4x4 world_from_cam), "
                                f"got {len(stripped.split())} fields")
        values = []
        for k, field in enumerate(fields, 1):
            try:
                values.append(float(field))
            except ValueError:
                raise PoseFileError(f"{where}:{line_no}: matrix entry {k} of 16 ({field!r}) is not a number") from None
            if not np.isfinite(values[-1]):
                raise PoseFileError(f"{where}:{line_no}: matrix entry {k} of 16 ({field!r}) is not a finite number")
        matrix = np.array(values).reshape(4, 4)
        if not np.allclose(matrix[3], [0, 0, 0, 1], atol=1e-6):
            raise PoseFileError(f"{where}:{line_no}: the last row of a pose must be 0 0 0 1")
        rotation = matrix[:3, :3]
        if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-3) or np.linalg.det(rotation) < 0:
            raise PoseFileError(f"{where}:{line_no}: the upper-left 3x3 block is not a rotation")
        if name in poses:
            raise PoseFileError(f"{where}:{line_no}: frame {name} appears twice")
        poses[name] = matrix
    if require_poses and not poses:
        raise PoseFileError(f"pose file {where} holds no poses")
    return poses


def pose_name_ok(name: str) -> bool:
    """Whether ``name`` survives a ``NAME + 16 numbers`` line unchanged."""
    return bool(name) and name == name.strip() and not name.startswith("#") and not any(
        c in name for c in "\n\r\x0b\x0c\x1c\x1d\x1e\x85\u2028\u2029")


def format_pose_lines(poses: dict[str, np.ndarray], names: list[str] | None = None) -> str:
    """``NAME + 16 numbers`` lines that :func:`parse_pose_text` reads back (names may hold inner spaces)."""
    names = names if names is not None else sorted(poses)
    for name in names:
        if not pose_name_ok(name):
            raise PoseFileError(f"frame name {name!r} cannot be written in a NAME + 16 numbers line: it is empty, "
                                "starts or ends with a space, starts with '#' or holds a line break")
    return "".join(name + " " + " ".join(f"{v:.9g}" for v in poses[name].reshape(-1)) + "\n" for name in names)
