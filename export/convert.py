"""``lmap export``: a map file to JSON, GLB, PLY, PCD, an occupancy grid or a graph (each file written atomically)."""

from __future__ import annotations

import os
from pathlib import Path

from export import glb, graph, json_export, occupancy, pcd, ply
from export.files import check_overwritable
from export.glb import export_glb
from export.json_export import export_json
from export.occupancy import OccupancyOptions, export_occupancy
from export.pcd import export_pcd
from export.ply import export_ply
from export.topomap import read_map

EXPORT_FORMATS = ("json", "glb", "ply", "pcd", "occupancy", "graph")
SIGNATURES = {"json": json_export.SIGNATURE, "glb": glb.SIGNATURE, "ply": ply.SIGNATURE, "pcd": pcd.SIGNATURE,
              "occupancy": occupancy.SIGNATURE}  # graph: graph.SIGNATURES, by file format
WHAT = {"occupancy": "an occupancy grid export"}


def output_files(out_path: Path, export_format: str) -> list[Path]:
    """Every file an export writes (an occupancy grid: NAME.pgm beside NAME.yaml)."""
    if export_format == "occupancy":
        return list(occupancy.output_paths(out_path))
    return [out_path]


def export_map_file(map_path: str | os.PathLike, out_path: str | os.PathLike, export_format: str, *,
                    include_patches: bool = False, colour_by: str = "rgb",
                    occupancy_options: OccupancyOptions | None = None, graph_format: str | None = None) -> list[Path]:
    """Read the map at ``map_path`` and write it as ``export_format`` to ``out_path``; returns the files written.

    ``include_patches``: JSON only, the patch PNGs as base64 (otherwise omitted). ``colour_by``: PLY only,
    ``rgb`` (the points' own colours) or ``landmark`` (one colour per landmark). ``occupancy_options``: the
    occupancy grid's resolution and height band. ``graph_format``: ``graphml`` or ``json`` (default: from the
    suffix of ``out_path``).
    """
    if export_format not in EXPORT_FORMATS:
        raise ValueError(f"export format {export_format!r}: expected one of {EXPORT_FORMATS}")
    out_path = Path(out_path)
    if export_format == "graph":
        graph_format = graph.graph_format_of(out_path, graph_format)
        signature, what = graph.SIGNATURES[graph_format], f"a {graph_format} graph export"
    else:
        signature, what = SIGNATURES[export_format], WHAT.get(export_format, f"a {export_format.upper()} export")
    files = output_files(out_path, export_format)
    for file in files:
        check_overwritable(file, signature, what)
    landmark_map = read_map(map_path)
    if export_format == "json":
        export_json(landmark_map, out_path, include_patches=include_patches)
    elif export_format == "glb":
        export_glb(landmark_map, out_path)
    elif export_format == "ply":
        export_ply(landmark_map, out_path, colour_by=colour_by)
    elif export_format == "pcd":
        export_pcd(landmark_map, out_path)
    elif export_format == "occupancy":
        export_occupancy(landmark_map, out_path, occupancy_options)
    else:
        graph.export_graph(landmark_map, out_path, graph_format)
    return files
