"""The map as one JSON document, for people and for tools that do not speak SQLite.

Top-level keys: ``meta``, ``cameras``, ``walks``, ``keyframes`` (each with its ``walk_id``), ``landmarks``,
``edges``. Each landmark carries its ``views`` (``keyframe`` = the frame's name, ``box``, bearing, distance), its ``points`` (without SIFT
descriptors: localization reads those from the map file) and its ``patches`` (PNG as base64 only with
``include_patches``; ``meta.json.patch_png`` says which). Conventions are the map file's
(``docs/map-format.md``): poses world_from_cam 4x4, OpenCV pixels, COLMAP camera parameters.
"""

from __future__ import annotations

import base64
import json
import os
from collections import defaultdict

import numpy as np

from export import schema
from export.files import write_text_atomic
from export.topomap import png_size
from landmarks.types import LandmarkMap

SIGNATURE = f'"format": "{schema.FORMAT_NAME}"'.encode()  # meta comes first (files.check_overwritable)


def _floats(array) -> list:
    return np.asarray(array, dtype=np.float64).tolist()


def map_to_json(landmark_map: LandmarkMap, *, include_patches: bool = False) -> dict:
    name_of = {k.keyframe_id: k.name for k in landmark_map.keyframes}
    views_of, points_of, patches_of = defaultdict(list), defaultdict(list), defaultdict(list)
    for view in landmark_map.views:
        views_of[view.landmark_id].append({
            "keyframe": name_of[view.keyframe_id], "keyframe_id": view.keyframe_id, "box": list(map(float, view.box)),
            "num_points": view.num_points, "bearing_cam": _floats(view.bearing_cam), "distance": float(view.distance)})
    for point in landmark_map.points:
        points_of[point.landmark_id].append({
            "id": point.point_id, "xyz": _floats(point.xyz), "rgb": np.asarray(point.rgb).astype(int).tolist(),
            "num_observations": point.num_observations})
    for patch in landmark_map.patches:
        width, height = png_size(patch.png) or (None, None)
        entry = {"id": patch.patch_id, "keyframe": name_of[patch.keyframe_id], "box": list(map(float, patch.box)),
                 "width": width, "height": height, "num_merged": patch.num_merged,
                 "hsv_histogram": np.asarray(patch.hsv_histogram, dtype=np.float64).reshape(-1).tolist()}
        if include_patches:
            entry["png_base64"] = base64.b64encode(patch.png).decode("ascii")
        patches_of[patch.landmark_id].append(entry)

    meta = {"format": schema.FORMAT_NAME, "schema_version": schema.SCHEMA_VERSION, "units": landmark_map.units,
            **schema.CONVENTIONS, **landmark_map.meta,
            "json": {"patch_png": "base64" if include_patches else "omitted", "point_descriptors": "omitted"}}
    return {
        "meta": meta,
        "cameras": [{"id": c.camera_id, "model": c.model, "width": c.width, "height": c.height,
                     "params": _floats(c.params)} for c in landmark_map.cameras],
        "walks": [{"id": w.walk_id, "label": w.label, "source": w.source, "frames": w.frames,
                   "component": w.component} for w in landmark_map.walks],
        "keyframes": [{"id": k.keyframe_id, "name": k.name, "index": k.index, "camera_id": k.camera_id,
                       "walk_id": k.walk_id, "timestamp": k.timestamp, "world_from_cam": _floats(k.world_from_cam)}
                      for k in landmark_map.keyframes],
        "landmarks": [{
            "id": lm.landmark_id, "kind": lm.kind, "center": _floats(lm.center),
            "axes": _floats(lm.axes),  # 3x3, columns are the box axes
            "extent": _floats(lm.extent), "normal": None if lm.normal is None else _floats(lm.normal),
            "colour_name": lm.colour_name, "size": float(lm.size), "num_views": lm.num_views,
            "hsv_histogram": np.asarray(lm.hsv_histogram, dtype=np.float64).reshape(-1).tolist(),
            "keyframes": [name_of[k] for k in lm.keyframe_ids],
            "views": views_of[lm.landmark_id], "points": points_of[lm.landmark_id],
            "patches": patches_of[lm.landmark_id]} for lm in landmark_map.landmarks],
        "edges": [{"kind": e.kind, "a": e.landmark_a, "b": e.landmark_b, "weight": float(e.weight),
                   "offset": _floats(e.offset), "distance": float(e.distance)} for e in landmark_map.edges],
    }


def export_json(landmark_map: LandmarkMap, path: str | os.PathLike, *, include_patches: bool = False) -> None:
    document = map_to_json(landmark_map, include_patches=include_patches)
    write_text_atomic(path, json.dumps(document, indent=1, allow_nan=False) + "\n")
