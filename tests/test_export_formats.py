"""JSON, GLB and PLY exports of a map, and ``lmap info / validate / export`` end to end."""

from __future__ import annotations

import base64
import json
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest
import trimesh
from click.testing import CliRunner

from export import schema
from export.glb import export_glb
from export.style import KIND_COLOURS
from export.json_export import export_json, map_to_json
from export.ply import export_ply, landmark_colour
from export.topomap import write_map
from landmarks.types import KIND_COMPACT, KIND_GROUND, KIND_PLANAR
from mapper.cli import main
from tests.mapdata import make_landmark_map


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


@pytest.fixture(scope="module")
def landmark_map():
    return make_landmark_map(seed=7, n_landmarks=6, n_keyframes=10)


@pytest.fixture()
def map_path(tmp_path, landmark_map) -> Path:
    path = tmp_path / "map.lmap"
    write_map(landmark_map, path)
    return path


def test_json_has_the_required_keys_and_the_map_values(landmark_map, tmp_path):
    export_json(landmark_map, tmp_path / "map.json")
    document = json.loads((tmp_path / "map.json").read_text())
    assert list(document) == ["meta", "cameras", "walks", "keyframes", "landmarks", "edges"]
    assert document["meta"]["format"] == "landmark-map" and document["meta"]["units"] == "metres"
    assert document["meta"]["pose_convention"] == "world_from_cam" and document["meta"]["json"]["patch_png"] == "omitted"
    name_of = {k.keyframe_id: k.name for k in landmark_map.keyframes}
    assert [k["name"] for k in document["keyframes"]] == list(name_of.values())
    np.testing.assert_array_equal(document["keyframes"][3]["world_from_cam"], landmark_map.keyframes[3].world_from_cam)
    assert len(document["landmarks"]) == len(landmark_map.landmarks)
    for entry, landmark in zip(document["landmarks"], landmark_map.landmarks):
        assert {"id", "kind", "center", "views"} <= set(entry)
        assert entry["id"] == landmark.landmark_id and entry["kind"] == landmark.kind
        np.testing.assert_array_equal(entry["center"], landmark.center)
        views = [v for v in landmark_map.views if v.landmark_id == landmark.landmark_id]
        assert [v["keyframe"] for v in entry["views"]] == [name_of[v.keyframe_id] for v in views]
        assert [tuple(v["box"]) for v in entry["views"]] == [v.box for v in views]
        assert len(entry["points"]) == len(landmark.point_ids)
        assert all("png_base64" not in p for p in entry["patches"])
        assert (entry["normal"] is None) == (landmark.normal is None)
    assert [(e["kind"], e["a"], e["b"]) for e in document["edges"]] == [
        (e.kind, e.landmark_a, e.landmark_b) for e in landmark_map.edges]


def test_json_with_patches_carries_the_png_bytes(landmark_map):
    document = map_to_json(landmark_map, include_patches=True)
    assert document["meta"]["json"]["patch_png"] == "base64"
    patches = [p for entry in document["landmarks"] for p in entry["patches"]]
    by_id = {p.patch_id: p for p in landmark_map.patches}
    assert len(patches) == len(by_id)
    for patch in patches:
        png = base64.b64decode(patch["png_base64"])
        assert png == by_id[patch["id"]].png
        image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
        assert image.shape[:2] == (patch["height"], patch["width"])


def test_glb_draws_no_box_for_the_ground(tmp_path):
    with_ground = make_landmark_map(seed=7, n_landmarks=6, n_keyframes=10)
    ground = with_ground.landmarks[-1]
    ground.kind = KIND_GROUND  # the floor: shown by its points, not by a floor-wide box
    export_glb(with_ground, tmp_path / "map.glb")
    names = set(trimesh.load(tmp_path / "map.glb").geometry)
    assert f"landmark_{ground.landmark_id}" not in names
    assert {f"landmark_{lm.landmark_id}" for lm in with_ground.objects} <= names and len(with_ground.objects) == 5


def test_glb_loads_back_with_boxes_path_frusta_and_points(landmark_map, tmp_path):
    export_glb(landmark_map, tmp_path / "map.glb")
    scene = trimesh.load(tmp_path / "map.glb")
    names = set(scene.geometry)
    assert {f"landmark_{lm.landmark_id}" for lm in landmark_map.objects} <= names
    assert {"camera_path", "camera_frusta", "points"} <= names
    for landmark in landmark_map.objects:
        box = scene.geometry[f"landmark_{landmark.landmark_id}"]
        world = trimesh.transform_points(box.vertices, scene.graph.get(f"landmark_{landmark.landmark_id}")[0])
        np.testing.assert_allclose(world.mean(axis=0), landmark.center, atol=1e-5)
        # Oriented by the landmark's axes: in its own frame the box spans its extent.
        local = (world - landmark.center) @ landmark.axes
        spans = local.max(axis=0) - local.min(axis=0)
        drawn = np.asarray(landmark.extent, dtype=float)
        np.testing.assert_allclose(spans[drawn > 0], drawn[drawn > 0], rtol=1e-4)
        if landmark.kind == KIND_PLANAR:
            assert 0 < spans[2] < 0.05 * landmark.size  # flat, but visible
        colour = box.visual.vertex_colors[0].tolist()
        assert colour == [*KIND_COLOURS[landmark.kind], 255], (landmark.kind, colour)
    assert KIND_COLOURS[KIND_PLANAR] != KIND_COLOURS[KIND_COMPACT]
    path = scene.geometry["camera_path"]
    centres = np.array([k.world_from_cam[:3, 3] for k in landmark_map.keyframes])
    np.testing.assert_allclose(np.unique(path.vertices, axis=0), np.unique(centres, axis=0), atol=1e-5)
    points = scene.geometry["points"]
    assert len(points.vertices) == len(landmark_map.points)
    np.testing.assert_array_equal(points.colors[:, :3], np.array([p.rgb for p in landmark_map.points]))


@pytest.mark.parametrize("colour_by", ["rgb", "landmark"])
def test_ply_loads_with_open3d_and_trimesh(landmark_map, tmp_path, colour_by):
    path = tmp_path / "points.ply"
    export_ply(landmark_map, path, colour_by=colour_by)
    cloud = o3d.io.read_point_cloud(str(path))
    xyz = np.array([p.xyz for p in landmark_map.points])
    np.testing.assert_array_equal(np.asarray(cloud.points), xyz)  # doubles: exact
    if colour_by == "rgb":
        expected = np.array([p.rgb for p in landmark_map.points])
    else:
        expected = np.array([landmark_colour(p.landmark_id) for p in landmark_map.points])
        assert len({landmark_colour(lm.landmark_id) for lm in landmark_map.landmarks}) == len(landmark_map.landmarks)
    np.testing.assert_array_equal(np.round(np.asarray(cloud.colors) * 255).astype(int), expected)
    mesh = trimesh.load(path)
    assert len(mesh.vertices) == len(landmark_map.points)
    raw = mesh.metadata["_ply_raw"]["vertex"]["data"]
    assert raw["landmark_id"].reshape(-1).tolist() == [p.landmark_id for p in landmark_map.points]


# ---------------------------------------------------------------------------------------------- the CLI


@pytest.mark.parametrize("command", ["info", "validate", "export"])
def test_every_map_command_has_help_with_examples(command):
    result = run(command, "--help")
    assert result.exit_code == 0 and "Examples:" in result.output and f"lmap {command} " in result.output


def test_info_text_and_json(map_path, landmark_map):
    result = run("info", map_path, "--json")
    assert result.exit_code == 0, result.output
    figures = json.loads(result.output)
    for key in ("schema_version", "units", "n_landmarks", "n_keyframes", "n_views", "n_points", "n_edges", "bytes"):
        assert key in figures, key
    assert figures["schema_version"] == schema.SCHEMA_VERSION and figures["units"] == "metres"
    assert (figures["n_landmarks"], figures["n_keyframes"], figures["n_views"], figures["n_points"],
            figures["n_patches"], figures["n_edges"]) == (len(landmark_map.landmarks), len(landmark_map.keyframes),
                                                         len(landmark_map.views), len(landmark_map.points),
                                                         len(landmark_map.patches), len(landmark_map.edges))
    assert figures["bytes"] == map_path.stat().st_size
    assert sum(figures["edges_by_kind"].values()) == figures["n_edges"]
    text = run("info", map_path)
    assert text.exit_code == 0 and f"landmark-map {schema.SCHEMA_VERSION}" in text.output
    assert f"landmarks  {len(landmark_map.landmarks)} " in text.output


def test_validate_an_intact_map(map_path):
    result = run("validate", map_path)
    assert result.exit_code == 0 and result.output.startswith(f"ok {map_path}: landmark-map {schema.SCHEMA_VERSION}, 6 landmarks")


@pytest.mark.parametrize("export_format, extra", [("json", ["--with-patches"]), ("json", []), ("glb", []),
                                                  ("ply", ["--colour-by", "landmark"])])
def test_export_end_to_end(map_path, landmark_map, tmp_path, export_format, extra):
    out = tmp_path / "exports" / f"map.{export_format}"
    result = run("export", map_path, "--format", export_format, "-o", out, *extra)
    assert result.exit_code == 0, result.output
    assert result.output.startswith(f"wrote {out}")
    assert sorted(p.name for p in out.parent.iterdir()) == [out.name]  # atomic: no temporary left
    if export_format == "json":
        document = json.loads(out.read_text())
        patches = [p for entry in document["landmarks"] for p in entry["patches"]]
        assert all(("png_base64" in p) == bool(extra) for p in patches)
    elif export_format == "glb":
        assert len(trimesh.load(out).geometry) == len(landmark_map.objects) + 3
    else:
        assert len(o3d.io.read_point_cloud(str(out)).points) == len(landmark_map.points)


def test_export_needs_a_known_format(map_path, tmp_path):
    result = run("export", map_path, "--format", "obj", "-o", tmp_path / "x.obj")
    assert result.exit_code == 2 and not (tmp_path / "x.obj").exists()


@pytest.mark.parametrize("export_format", ["json", "glb", "ply"])
def test_export_overwrites_only_its_own_output(map_path, tmp_path, export_format):
    out = tmp_path / f"map.{export_format}"
    assert run("export", map_path, "--format", export_format, "-o", out).exit_code == 0
    again = run("export", map_path, "--format", export_format, "-o", out)  # an earlier export of lmap's: replaced
    assert again.exit_code == 0, again.output
    user_file = tmp_path / f"mine.{export_format}"
    user_file.write_bytes(b"the user's own file\n" * 10)
    refused = run("export", map_path, "--format", export_format, "-o", user_file)
    assert refused.exit_code == 1 and refused.output.count("\n") == 1
    assert refused.output.startswith(f"error: {user_file} exists and is not") and "written by lmap" in refused.output
    assert user_file.read_bytes() == b"the user's own file\n" * 10
    other = "glb" if export_format != "glb" else "json"  # lmap's, but another format: not replaced by this one
    assert run("export", map_path, "--format", other, "-o", out).exit_code == 1
    assert run("export", map_path, "--format", export_format, "-o", map_path).exit_code == 1  # never the map itself
    assert run("validate", map_path).exit_code == 0
