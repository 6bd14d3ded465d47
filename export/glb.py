"""The map as a 3-D scene (glTF binary), for a look in any viewer (Blender, three.js, gltf.report).

Nodes: ``landmark_<id>`` one oriented box per landmark (``center``, ``axes``, ``extent``) coloured by kind
(planar orange, compact blue, other grey; flat boxes get a small thickness so they are visible), its glTF
``extras`` ``{landmark_id, kind, size, num_views, num_keyframes, colour}``,
``camera_path`` the keyframe centres in recording order, ``camera_frusta`` a small wire frustum per
keyframe (from its camera's intrinsics), and ``points`` the landmark points in their own colours.
Map frame and units as in the map file; glTF's +Y-up is not imposed (the map has no gravity direction).
"""

from __future__ import annotations

import json
import os
import struct

import numpy as np
import trimesh

from export.files import write_bytes_atomic
from export.style import kind_rgb
from landmarks.types import LandmarkMap

GENERATOR = "landmark-mapper"
SIGNATURE = f'"{GENERATOR}"'.encode()  # asset.generator, in the JSON chunk's first bytes: files.check_overwritable
CAMERA_PATH_COLOUR = (220, 30, 30, 255)
FRUSTUM_COLOUR = (60, 60, 60, 255)
MIN_THICKNESS_FRACTION = 0.02  # a flat landmark's box is drawn this fraction of its size thick
FRUSTUM_DEPTH_FRACTION = 0.03  # frustum depth as a fraction of the scene's diagonal


def _scene_diagonal(landmark_map: LandmarkMap) -> float:
    centres = [k.world_from_cam[:3, 3] for k in landmark_map.keyframes]
    centres += [np.asarray(lm.center) for lm in landmark_map.objects]
    if len(centres) < 2:
        return 1.0
    centres = np.asarray(centres, dtype=np.float64)
    return float(np.linalg.norm(centres.max(axis=0) - centres.min(axis=0))) or 1.0


def landmark_box(landmark, colour) -> trimesh.Trimesh:
    axes = np.asarray(landmark.axes, dtype=np.float64).reshape(3, 3).copy()
    if np.linalg.det(axes) < 0:  # a reflection would turn the box inside out
        axes[:, 2] = -axes[:, 2]
    extent = np.asarray(landmark.extent, dtype=np.float64)
    thickness = max(MIN_THICKNESS_FRACTION * float(max(extent.max(), landmark.size)), 1e-4)
    transform = np.eye(4)
    transform[:3, :3] = axes
    transform[:3, 3] = landmark.center
    box = trimesh.creation.box(extents=np.maximum(extent, thickness), transform=transform)
    box.visual.face_colors = colour
    return box


def _frustum_segments(landmark_map: LandmarkMap, depth: float) -> np.ndarray:
    """(n, 2, 3) line segments: apex to the four image corners and the image rectangle, per keyframe."""
    cameras = {c.camera_id: c for c in landmark_map.cameras}
    segments = []
    for keyframe in landmark_map.keyframes:
        camera = cameras[keyframe.camera_id]
        K_inv = np.linalg.inv(camera.opencv_K())
        pixels = np.array([[-0.5, -0.5, 1], [camera.width - 0.5, -0.5, 1],
                           [camera.width - 0.5, camera.height - 0.5, 1], [-0.5, camera.height - 0.5, 1]])
        corners_cam = (K_inv @ pixels.T).T * depth  # on the plane z = depth
        rotation, centre = keyframe.world_from_cam[:3, :3], keyframe.world_from_cam[:3, 3]
        corners = corners_cam @ rotation.T + centre
        for i in range(4):
            segments.append((centre, corners[i]))
            segments.append((corners[i], corners[(i + 1) % 4]))
    return np.asarray(segments, dtype=np.float64).reshape(-1, 2, 3)


def map_scene(landmark_map: LandmarkMap) -> trimesh.Scene:
    scene = trimesh.Scene()
    for landmark in landmark_map.objects:  # the ground's box would be the whole floor: its points show it
        name = f"landmark_{landmark.landmark_id}"
        colour = (*kind_rgb(landmark.kind), 255)
        scene.add_geometry(landmark_box(landmark, colour), node_name=name, geom_name=name)
    keyframes = sorted(landmark_map.keyframes, key=lambda k: k.index)
    if len(keyframes) >= 2:
        path = trimesh.load_path(np.array([k.world_from_cam[:3, 3] for k in keyframes], dtype=np.float64))
        path.colors = np.tile(CAMERA_PATH_COLOUR, (len(path.entities), 1))
        scene.add_geometry(path, node_name="camera_path", geom_name="camera_path")
    if keyframes:
        frusta = trimesh.load_path(_frustum_segments(landmark_map, FRUSTUM_DEPTH_FRACTION
                                                     * _scene_diagonal(landmark_map)))
        frusta.colors = np.tile(FRUSTUM_COLOUR, (len(frusta.entities), 1))
        scene.add_geometry(frusta, node_name="camera_frusta", geom_name="camera_frusta")
    if landmark_map.points:
        xyz = np.array([p.xyz for p in landmark_map.points], dtype=np.float64)
        rgb = np.array([p.rgb for p in landmark_map.points], dtype=np.uint8)
        colours = np.hstack([rgb, np.full((len(rgb), 1), 255, dtype=np.uint8)])
        scene.add_geometry(trimesh.PointCloud(xyz, colors=colours), node_name="points", geom_name="points")
    return scene


def glb_bytes(landmark_map: LandmarkMap) -> bytes:
    scene = map_scene(landmark_map)
    if scene.is_empty:  # an empty map (valid: docs/map-format.md) is an empty scene, which trimesh cannot export
        return empty_glb()
    extras = {f"landmark_{lm.landmark_id}": landmark_extras(lm) for lm in landmark_map.objects}

    def postprocess(tree: dict) -> None:
        say_who_wrote_it(tree)
        for node in tree.get("nodes", []):
            if node.get("name") in extras:
                node["extras"] = extras[node["name"]]

    return scene.export(file_type="glb", tree_postprocessor=postprocess)


def landmark_extras(landmark) -> dict:
    """What a viewer or script reads from a landmark's glTF node (``extras``): id, kind, size, views."""
    return {"landmark_id": int(landmark.landmark_id), "kind": landmark.kind, "size": float(landmark.size),
            "num_views": int(landmark.num_views), "num_keyframes": len(landmark.keyframe_ids),
            "colour": landmark.colour_name}


def say_who_wrote_it(tree: dict) -> None:
    tree["asset"]["generator"] = GENERATOR  # trimesh names itself; lmap names itself, so it can prove the file is its own


def empty_glb() -> bytes:
    """A valid glTF 2.0 binary with one scene and no nodes (what an empty map looks like)."""
    document = json.dumps({"asset": {"version": "2.0", "generator": GENERATOR}, "scene": 0,
                           "scenes": [{"name": "empty map", "nodes": []}]}, separators=(",", ":")).encode()
    document += b" " * (-len(document) % 4)  # chunks are 4-byte aligned, JSON padded with spaces
    chunk = struct.pack("<II", len(document), 0x4E4F534A) + document  # "JSON"
    return struct.pack("<III", 0x46546C67, 2, 12 + len(chunk)) + chunk  # "glTF", version 2, total length


def export_glb(landmark_map: LandmarkMap, path: str | os.PathLike) -> None:
    write_bytes_atomic(path, glb_bytes(landmark_map))
