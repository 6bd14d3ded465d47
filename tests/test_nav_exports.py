"""The exports navigation stacks load: PCD (read back by open3d), the occupancy grid (PGM + map_server YAML,
read back by OpenCV, our PGM reader and PyYAML), the landmark graph (networkx GraphML and node-link JSON), and the
GLB's per-landmark glTF extras (the raw JSON chunk and trimesh)."""

from __future__ import annotations

import json
import struct

import cv2
import networkx as nx
import numpy as np
import open3d as o3d
import pytest
import trimesh
import yaml
from click.testing import CliRunner

from export.occupancy import FREE, OCCUPIED, UNKNOWN, free_components, read_pgm
from export.topomap import write_map
from landmarks.types import KIND_COMPACT, KIND_GROUND, Landmark, LandmarkPoint
from mapper.cli import main
from tests.mapdata import make_landmark_map, random_rotation


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def room_map(*, units: str = "metres", with_ground: bool = True, seed: int = 3):
    """A room in a tilted map frame (the floor is not z = 0): a floor of ground points, a walk of keyframes 1.5 m
    above it looking ahead and down, one obstacle 0.1..0.8 m tall (landmark 10) and one lamp 2.5 m up (landmark
    11, above the robot). Returns the map and map_from_room (room: floor z = 0, z up)."""
    landmark_map = make_landmark_map(seed=seed, n_landmarks=3, n_keyframes=8, units=units)
    rng = np.random.default_rng(seed)
    map_from_room = np.eye(4)
    map_from_room[:3, :3] = random_rotation(rng)
    map_from_room[:3, 3] = [3.0, -2.0, 7.0]

    def to_map(room_xyz):
        return np.asarray(room_xyz, dtype=np.float64) @ map_from_room[:3, :3].T + map_from_room[:3, 3]

    tilt = np.radians(30)
    forward, right = np.array([0.0, np.cos(tilt), -np.sin(tilt)]), np.array([1.0, 0.0, 0.0])
    cam_rotation = np.column_stack([right, np.cross(forward, right), forward])  # OpenCV: x right, y down, z ahead
    for i, keyframe in enumerate(landmark_map.keyframes):
        pose = np.eye(4)
        pose[:3, :3] = map_from_room[:3, :3] @ cam_rotation
        pose[:3, 3] = to_map([-1.4 + 0.4 * i, -1.5, 1.5])
        keyframe.world_from_cam = pose
    places = {10: ([0.51, 1.01], 0.1, 0.8), 11: ([-0.99, 1.01], 2.4, 2.6), 12: ([1.01, 1.51], 2.4, 2.6)}
    for landmark in landmark_map.landmarks:
        (x, y), low, high = places[landmark.landmark_id]
        own = [p for p in landmark_map.points if p.landmark_id == landmark.landmark_id]
        room = np.column_stack([x + rng.uniform(-0.2, 0.2, len(own)), y + rng.uniform(-0.2, 0.2, len(own)),
                                rng.uniform(low, high, len(own))])
        room[0] = [x, y, (low + high) / 2]  # one point right above the place the test looks at
        for point, xyz in zip(own, to_map(room)):
            point.xyz = xyz
        landmark.center = to_map([x, y, (low + high) / 2])
    landmark_map.landmarks[0].kind = KIND_COMPACT
    landmark_map.landmarks[0].normal = None
    if with_ground:
        grid = np.stack(np.meshgrid(np.arange(-2.0, 2.01, 0.1), np.arange(-2.0, 2.51, 0.1)), -1).reshape(-1, 2)
        floor = to_map(np.column_stack([grid, rng.normal(0, 0.005, len(grid))]))
        ids = list(range(5000, 5000 + len(floor)))
        for point_id, xyz in zip(ids, floor):
            landmark_map.points.append(LandmarkPoint(point_id=point_id, landmark_id=99, xyz=xyz,
                                                     rgb=rng.integers(0, 256, 3).astype(np.uint8),
                                                     descriptor=rng.integers(0, 256, 128).astype(np.uint8),
                                                     num_observations=3))
        axes = map_from_room[:3, :3][:, [1, 0, 2]] * [1, 1, -1]  # a right-handed box; its third axis is the normal
        landmark_map.landmarks.append(Landmark(
            landmark_id=99, kind=KIND_GROUND, center=to_map([0.0, 0.25, 0.0]), axes=axes,
            extent=np.array([4.5, 4.0, 0.01]), normal=map_from_room[:3, 2].copy(), colour_name="grey",
            hsv_histogram=np.full(256, 1 / 256, np.float32), size=4.5, num_views=0, keyframe_ids=[], point_ids=ids))
    return landmark_map, map_from_room


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    landmark_map, map_from_room = room_map()
    path = tmp_path_factory.mktemp("room") / "map.lmap"
    write_map(landmark_map, path)
    return landmark_map, map_from_room, path


def cell_of(document: dict, rows: int, map_xyz) -> tuple[int, int]:
    """(image row, column) of a map point, by the YAML alone: map_from_grid, origin, resolution."""
    grid_from_map = np.linalg.inv(np.asarray(document["map_from_grid"], dtype=np.float64))
    x, y, _ = grid_from_map[:3, :3] @ np.asarray(map_xyz) + grid_from_map[:3, 3]
    column = int(np.floor((x - document["origin"][0]) / document["resolution"]))
    return rows - 1 - int(np.floor((y - document["origin"][1]) / document["resolution"])), column


def test_occupancy_grid_is_a_map_server_map_on_the_floor(room, tmp_path):
    landmark_map, map_from_room, path = room
    result = run("export", path, "--format", "occupancy", "-o", tmp_path / "room.yaml")
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["room.pgm", "room.yaml"]
    document = yaml.safe_load((tmp_path / "room.yaml").read_text())
    assert document["image"] == "room.pgm" and document["mode"] == "trinary" and document["negate"] == 0
    assert document["resolution"] == 0.05 and document["occupied_thresh"] == 0.65 and document["free_thresh"] == 0.196
    assert len(document["origin"]) == 3 and document["origin"][2] == 0.0
    image = read_pgm(tmp_path / "room.pgm")
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "room.pgm"), cv2.IMREAD_UNCHANGED), image)
    assert set(np.unique(image).tolist()) == {FREE, OCCUPIED, UNKNOWN}
    map_from_grid = np.asarray(document["map_from_grid"])
    np.testing.assert_allclose(map_from_grid[:3, 2], map_from_room[:3, 2], atol=1e-6)  # up = the ground's normal
    np.testing.assert_allclose(map_from_grid[:3, :3].T @ map_from_grid[:3, :3], np.eye(3), atol=1e-7)

    def at(room_xyz):
        return image[cell_of(document, image.shape[0], map_from_room[:3, :3] @ room_xyz + map_from_room[:3, 3])]

    assert at([0.51, 1.01, 0.0]) == OCCUPIED  # the obstacle in the robot's height band
    assert at([-0.99, 1.01, 0.0]) == FREE  # under the lamp, 2.5 m up: above the robot
    assert at([1.01, 1.51, 0.0]) == FREE
    for x in (-1.39, 0.01, 1.39):
        assert at([x, -1.51, 0.0]) == FREE  # under the walk
        assert at([x, 0.51, 0.0]) == FREE  # seen floor ahead of it
    assert image[0, 0] == UNKNOWN and image[-1, -1] == UNKNOWN  # nothing was seen beyond the floor
    regions, largest = free_components(image)
    assert largest > 0.95, (regions, largest)  # one free floor around the obstacle
    shares = [document[f"{k}_share"] for k in ("free", "occupied", "unknown")]
    assert sum(shares) == pytest.approx(1, abs=1e-5) and all(0 < s < 1 for s in shares)


def test_occupancy_options_move_the_height_band(room, tmp_path):
    _, map_from_room, path = room
    result = run("export", path, "--format", "occupancy", "-o", tmp_path / "tall.yaml", "--max-height", "3",
                 "--resolution", "0.1")
    assert result.exit_code == 0, result.output
    document = yaml.safe_load((tmp_path / "tall.yaml").read_text())
    image = read_pgm(tmp_path / "tall.pgm")
    assert document["resolution"] == 0.1 and document["max_height"] == 3
    lamp = map_from_room[:3, :3] @ [-0.99, 1.01, 0.0] + map_from_room[:3, 3]
    assert image[cell_of(document, image.shape[0], lamp)] == OCCUPIED  # a 3 m robot hits the lamp


def test_occupancy_refusals_are_one_line(tmp_path):
    flat, _ = room_map(with_ground=False)
    write_map(flat, tmp_path / "flat.lmap")
    result = run("export", tmp_path / "flat.lmap", "--format", "occupancy", "-o", tmp_path / "grid.yaml")
    assert result.exit_code == 1 and result.output.count("\n") == 1 and "no ground landmark" in result.output
    unscaled, _ = room_map(units="unscaled")
    write_map(unscaled, tmp_path / "unscaled.lmap")
    result = run("export", tmp_path / "unscaled.lmap", "--format", "occupancy", "-o", tmp_path / "grid.yaml")
    assert result.exit_code == 1 and result.output.count("\n") == 1 and "unscaled" in result.output
    result = run("export", tmp_path / "unscaled.lmap", "--format", "occupancy", "-o", tmp_path / "grid.yaml",
                 "--resolution", "0.05", "--min-height", "0.05", "--max-height", "1.5", "--max-range", "5")
    assert result.exit_code == 0, result.output
    assert yaml.safe_load((tmp_path / "grid.yaml").read_text())["units"] == "unscaled"
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())


def test_occupancy_replaces_only_its_own_pair(room, tmp_path):
    _, _, path = room
    assert run("export", path, "--format", "occupancy", "-o", tmp_path / "grid.yaml").exit_code == 0
    assert run("export", path, "--format", "occupancy", "-o", tmp_path / "grid.yaml").exit_code == 0  # its own
    (tmp_path / "mine.pgm").write_bytes(b"P5\n1 1\n255\n\x00")  # a user's image under the name the grid needs
    result = run("export", path, "--format", "occupancy", "-o", tmp_path / "mine.yaml")
    assert result.exit_code == 1 and "mine.pgm exists and is not an occupancy grid export" in result.output
    assert not (tmp_path / "mine.yaml").exists() and (tmp_path / "mine.pgm").read_bytes() == b"P5\n1 1\n255\n\x00"


def test_pcd_holds_the_map_points_in_their_colours(room, tmp_path):
    landmark_map, _, path = room
    result = run("export", path, "--format", "pcd", "-o", tmp_path / "map.pcd")
    assert result.exit_code == 0, result.output
    cloud = o3d.io.read_point_cloud(str(tmp_path / "map.pcd"))
    assert len(cloud.points) == len(landmark_map.points)
    xyz = np.array([p.xyz for p in landmark_map.points])
    np.testing.assert_allclose(np.asarray(cloud.points), xyz, atol=1e-5 * np.abs(xyz).max())  # float32 on disk
    np.testing.assert_array_equal(np.round(np.asarray(cloud.colors) * 255).astype(np.uint8),
                                  np.array([p.rgb for p in landmark_map.points]))
    head = (tmp_path / "map.pcd").read_bytes()[:400]
    assert b"DATA binary\n" in head and b"FIELDS x y z rgb\n" in head and b"# landmark-map points (metres)" in head
    assert run("export", path, "--format", "pcd", "-o", tmp_path / "map.pcd").exit_code == 0
    (tmp_path / "other.pcd").write_bytes(head.replace(b"# landmark-map points (metres)\n", b""))  # someone's PCD
    result = run("export", path, "--format", "pcd", "-o", tmp_path / "other.pcd")
    assert result.exit_code == 1 and "not a PCD export written by lmap" in result.output


def test_graph_graphml_and_json_hold_the_map(room, tmp_path):
    landmark_map, _, path = room
    assert run("export", path, "--format", "graph", "-o", tmp_path / "map.graphml").exit_code == 0
    assert run("export", path, "--format", "graph", "-o", tmp_path / "map.json").exit_code == 0
    observed = {(v.landmark_id, v.keyframe_id) for v in landmark_map.views}
    n_edges = len(landmark_map.edges) + len(observed) + len(landmark_map.keyframes) - 1
    from_graphml = nx.read_graphml(tmp_path / "map.graphml", force_multigraph=True)
    document = json.loads((tmp_path / "map.json").read_text())
    assert document["format"] == "landmark-map graph"
    from_json = nx.node_link_graph(document, edges="edges")
    for graph in (from_graphml, from_json):
        assert graph.number_of_nodes() == len(landmark_map.landmarks) + len(landmark_map.keyframes)
        assert graph.number_of_edges() == n_edges
        assert graph.graph["format"] == "landmark-map graph" and graph.graph["units"] == "metres"
        for landmark in landmark_map.landmarks:
            node = graph.nodes[f"landmark_{landmark.landmark_id}"]
            assert node["kind"] == landmark.kind and node["landmark_id"] == landmark.landmark_id
            assert node["num_views"] == landmark.num_views and node["size"] == pytest.approx(landmark.size)
            np.testing.assert_allclose([node["x"], node["y"], node["z"]], landmark.center)
        for keyframe in landmark_map.keyframes:
            node = graph.nodes[f"keyframe_{keyframe.keyframe_id}"]
            assert node["node_type"] == "keyframe" and node["name"] == keyframe.name
            assert node["keyframe_id"] == keyframe.keyframe_id and node["index"] == keyframe.index
        kinds = [data["kind"] for _, _, data in graph.edges(data=True)]
        assert kinds.count("observation") == len(observed) and kinds.count("walk") == len(landmark_map.keyframes) - 1
        for edge in landmark_map.edges:
            data = graph.get_edge_data(f"landmark_{edge.landmark_a}", f"landmark_{edge.landmark_b}")
            assert data[edge.kind]["weight"] == pytest.approx(edge.weight)
    result = run("export", path, "--format", "graph", "-o", tmp_path / "map.txt")
    assert result.exit_code == 2 and "--graph-format" in result.output
    result = run("export", path, "--format", "graph", "-o", tmp_path / "map.json", "--graph-format", "graphml")
    assert result.exit_code == 1 and "not a graphml graph export written by lmap" in result.output
    assert run("export", path, "--format", "graph", "-o", tmp_path / "map.json").exit_code == 0  # its own kind


def glb_json(path) -> dict:
    data = path.read_bytes()
    length, kind = struct.unpack("<II", data[12:20])
    assert kind == 0x4E4F534A
    return json.loads(data[20:20 + length])


def test_glb_landmark_nodes_carry_extras(room, tmp_path):
    landmark_map, _, path = room
    assert run("export", path, "--format", "glb", "-o", tmp_path / "map.glb").exit_code == 0
    nodes = {n["name"]: n for n in glb_json(tmp_path / "map.glb")["nodes"]}
    for landmark in landmark_map.objects:
        extras = nodes[f"landmark_{landmark.landmark_id}"]["extras"]
        assert extras["landmark_id"] == landmark.landmark_id and extras["kind"] == landmark.kind
        assert extras["size"] == pytest.approx(landmark.size) and extras["num_views"] == landmark.num_views
    assert f"landmark_{landmark_map.ground.landmark_id}" not in nodes
    assert "extras" not in nodes["points"]
    scene = trimesh.load(tmp_path / "map.glb")  # still an ordinary glTF for trimesh
    assert {f"landmark_{lm.landmark_id}" for lm in landmark_map.objects} <= set(scene.geometry)


@pytest.mark.slow
def test_build_writes_points_pcd_and_the_occupancy_grid(tmp_path, sample_dir):
    out = tmp_path / "out"
    result = CliRunner().invoke(main, ["build", str(sample_dir / "images"), "--calibration", str(sample_dir / "K.txt"),
                                       "--frames", "0:25", "--align-to", str(sample_dir / "poses.txt"), "-o", str(out),
                                       "--quiet"], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    ply = o3d.io.read_point_cloud(str(out / "points.ply"))
    pcd = o3d.io.read_point_cloud(str(out / "points.pcd"))
    assert len(pcd.points) == len(ply.points) > 100

    def rows(cloud):
        table = np.hstack([np.asarray(cloud.points), np.round(np.asarray(cloud.colors) * 255)])
        return table[np.lexsort(table.T[::-1])]

    np.testing.assert_allclose(rows(pcd), rows(ply), atol=1e-5)  # the same points, the same colours
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["outputs"]["points_pcd"] == "points.pcd"
    assert manifest["outputs"]["occupancy"] == "occupancy.yaml"
    image = read_pgm(out / "occupancy.pgm")
    assert yaml.safe_load((out / "occupancy.yaml").read_text())["image"] == "occupancy.pgm"
    assert np.count_nonzero(image == FREE) > 0
    assert 'id="occupancy"' in (out / "report.html").read_text()


def test_an_empty_map_exports_an_empty_cloud_and_graph_but_no_grid(tmp_path):
    from landmarks.types import LandmarkMap

    path = tmp_path / "empty.lmap"
    write_map(LandmarkMap(units="unscaled", cameras=[], keyframes=[], landmarks=[], points=[], views=[], patches=[],
                          edges=[], meta={}), path)
    assert run("export", path, "--format", "pcd", "-o", tmp_path / "empty.pcd").exit_code == 0
    head = (tmp_path / "empty.pcd").read_bytes()
    assert head.endswith(b"POINTS 0\nDATA binary\n") and b"# landmark-map points (unscaled)\n" in head
    assert run("export", path, "--format", "graph", "-o", tmp_path / "empty.graphml").exit_code == 0
    assert nx.read_graphml(tmp_path / "empty.graphml").number_of_nodes() == 0
    result = run("export", path, "--format", "occupancy", "-o", tmp_path / "empty.yaml")
    assert result.exit_code == 1 and "no ground landmark" in result.output and result.output.count("\n") == 1
