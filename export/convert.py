"""``lmap export``: a map file to JSON, GLB or PLY (each written atomically)."""

from __future__ import annotations

import os
from pathlib import Path

from export import glb, json_export, ply
from export.files import check_overwritable
from export.glb import export_glb
from export.json_export import export_json
from export.ply import export_ply
from export.topomap import read_map

EXPORT_FORMATS = ("json", "glb", "ply")
SIGNATURES = {"json": json_export.SIGNATURE, "glb": glb.SIGNATURE, "ply": ply.SIGNATURE}


def export_map_file(map_path: str | os.PathLike, out_path: str | os.PathLike, export_format: str, *,
                    include_patches: bool = False, colour_by: str = "rgb") -> Path:
    """Read the map at ``map_path`` and write it as ``export_format`` to ``out_path``; returns ``out_path``.

    ``include_patches``: JSON only, the patch PNGs as base64 (otherwise omitted). ``colour_by``: PLY only,
    ``rgb`` (the points' own colours) or ``landmark`` (one colour per landmark).
    """
    if export_format not in EXPORT_FORMATS:
        raise ValueError(f"export format {export_format!r}: expected one of {EXPORT_FORMATS}")
    out_path = Path(out_path)
    check_overwritable(out_path, SIGNATURES[export_format], f"a {export_format.upper()} export")
    landmark_map = read_map(map_path)
    if export_format == "json":
        export_json(landmark_map, out_path, include_patches=include_patches)
    elif export_format == "glb":
        export_glb(landmark_map, out_path)
    else:
        export_ply(landmark_map, out_path, colour_by=colour_by)
    return out_path
