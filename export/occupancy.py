"""A 2-D occupancy grid of the map on its floor, in the format ROS map_server and Nav2's map_server load:
``NAME.pgm`` (8-bit binary PGM) and ``NAME.yaml`` (``image``, ``mode: trinary``, ``resolution``, ``origin``,
``negate: 0``, ``occupied_thresh: 0.65``, ``free_thresh: 0.196``).

The grid lies on the ground landmark's plane: its normal is "up" (the map frame has no fixed gravity axis).
The grid frame has its origin at the ground landmark's centre, ``z`` along the ground normal and ``x``, ``y`` in
the floor plane; ``map_from_grid`` in the YAML (an extra key, 4x4 row-major) is that frame's pose in the map frame,
so a point (x, y) of the navigation map is ``map_from_grid @ [x, y, 0, 1]`` in the lmap map. ``origin`` is, as
map_server defines it, the grid frame position of the image's lower-left corner (yaw 0). Cells:

* free (254): on the floor segment from a keyframe's camera centre, dropped onto the floor, to each ground point
  that camera has in view (in its image, within ``max_range``), on the walk between consecutive keyframes, and
  under every ground point;
* occupied (0): a map point (not a ground point) between ``min_height`` and ``max_height`` above the floor (the
  robot's height band) stands in the cell; occupied wins over free;
* unknown (205): everything else.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from export.errors import MapFileError
from export.files import write_files_atomic
from landmarks.types import LandmarkMap

SIGNATURE = b"# landmark-map occupancy grid"  # the PGM's header comment and the YAML's first line
FREE, OCCUPIED, UNKNOWN = 254, 0, 205  # map_server's values with negate 0 (p = (255 - value) / 255)
OCCUPIED_THRESH, FREE_THRESH = 0.65, 0.196
MAX_CELLS = 25_000_000  # a grid larger than this (5000 x 5000) is refused: choose a coarser resolution
MARGIN_CELLS = 2  # unknown border around everything the grid holds


@dataclass(kw_only=True)
class OccupancyOptions:
    # Cell side, map units; None: 0.05 (m) on a metric map, required on an unscaled one.
    resolution: float | None = None
    # Lowest height above the floor of an obstacle point, map units; None: 0.05 (m) on a metric map.
    min_height: float | None = None
    # Highest height above the floor of an obstacle point (the robot's height), map units; None: 1.5 (m).
    max_height: float | None = None
    # Longest free ray from a keyframe to a floor point it sees, map units; None: 5.0 (m) on a metric map.
    max_range: float | None = None


METRIC_DEFAULTS = {"resolution": 0.05, "min_height": 0.05, "max_height": 1.5, "max_range": 5.0}


@dataclass(kw_only=True)
class OccupancyGrid:
    image: np.ndarray  # (rows, cols) uint8: FREE, OCCUPIED or UNKNOWN; row 0 is the top (largest grid y)
    resolution: float  # cell side, map units
    origin: tuple[float, float]  # grid-frame x, y of the image's lower-left corner
    map_from_grid: np.ndarray  # (4, 4) the grid frame in the map frame
    units: str
    options: dict = field(default_factory=dict)  # the resolved options (map units)

    def shares(self) -> dict[str, float]:
        """The fractions of free, occupied and unknown cells."""
        total = self.image.size or 1
        return {"free": float(np.count_nonzero(self.image == FREE)) / total,
                "occupied": float(np.count_nonzero(self.image == OCCUPIED)) / total,
                "unknown": float(np.count_nonzero(self.image == UNKNOWN)) / total}


def resolve_options(options: OccupancyOptions, units: str) -> dict[str, float]:
    values = {}
    for name, default in METRIC_DEFAULTS.items():
        value = getattr(options, name)
        if value is None:
            if units != "metres":
                raise MapFileError("the map is unscaled (built without --align-to), so the occupancy grid has no "
                                   "metric defaults: give --resolution, --min-height, --max-height and --max-range in "
                                   "map units, or build the map with --align-to")
            value = default
        if not (math.isfinite(value) and value >= 0) or (name in ("resolution", "max_range") and value <= 0):
            raise MapFileError(f"occupancy {name.replace('_', '-')} {value!r}: expected a positive number")
        values[name] = float(value)
    if values["max_height"] <= values["min_height"]:
        raise MapFileError(f"occupancy max-height {values['max_height']:g} is not above min-height "
                           f"{values['min_height']:g}")
    return values


def grid_frame(normal: np.ndarray, axes: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """map_from_grid: z along the floor normal, x the ground box axis closest to the floor plane, y = z cross x."""
    up = np.asarray(normal, dtype=np.float64)
    up = up / np.linalg.norm(up)
    axes = np.asarray(axes, dtype=np.float64).reshape(3, 3)
    x = axes[:, int(np.argmin(np.abs(axes.T @ up)))]
    x = x - (x @ up) * up
    x = x / np.linalg.norm(x)
    transform = np.eye(4)
    transform[:3, 0], transform[:3, 1], transform[:3, 2] = x, np.cross(up, x), up
    transform[:3, 3] = centre
    return transform


def occupancy_grid(landmark_map: LandmarkMap, options: OccupancyOptions | None = None) -> OccupancyGrid:
    """The map's occupancy grid on its ground landmark's plane (MapFileError when the map has no ground)."""
    ground = landmark_map.ground
    if ground is None:
        raise MapFileError("the map has no ground landmark (no floor was found when it was built), so there is no "
                           "plane for an occupancy grid")
    values = resolve_options(options or OccupancyOptions(), landmark_map.units)
    resolution = values["resolution"]
    map_from_grid = grid_frame(ground.normal, ground.axes, ground.center)
    rotation, centre = map_from_grid[:3, :3], map_from_grid[:3, 3]

    def to_grid(xyz: np.ndarray) -> np.ndarray:
        return (np.asarray(xyz, dtype=np.float64).reshape(-1, 3) - centre) @ rotation

    is_floor = np.array([p.landmark_id == ground.landmark_id for p in landmark_map.points], dtype=bool)
    points_map = np.array([p.xyz for p in landmark_map.points], dtype=np.float64).reshape(-1, 3)
    points = to_grid(points_map)
    floor_map, floor = points_map[is_floor], points[is_floor]
    others = points[~is_floor]
    obstacles = others[(others[:, 2] >= values["min_height"]) & (others[:, 2] <= values["max_height"])]
    keyframes = sorted(landmark_map.keyframes, key=lambda k: k.index)
    feet = to_grid(np.array([k.world_from_cam[:3, 3] for k in keyframes]).reshape(-1, 3))

    extent = np.vstack([floor[:, :2], feet[:, :2], obstacles[:, :2]])
    if len(extent) == 0:
        raise MapFileError("the map has neither ground points nor keyframes: the occupancy grid would be empty")
    low = np.floor(extent.min(axis=0) / resolution) - MARGIN_CELLS
    high = np.floor(extent.max(axis=0) / resolution) + MARGIN_CELLS + 1
    span = high - low  # floats: a far keyframe or a tiny --resolution must not overflow before it is refused
    if not np.all(np.isfinite(span)) or float(span[0]) * float(span[1]) > MAX_CELLS:
        raise MapFileError(f"the occupancy grid would be {span[0]:.3g} x {span[1]:.3g} cells at resolution "
                           f"{resolution:g}; choose a coarser --resolution (at most {MAX_CELLS} cells)")
    cols, rows = (int(n) for n in span)
    origin = (float(low[0] * resolution), float(low[1] * resolution))

    def cells(grid_xy: np.ndarray) -> np.ndarray:
        """(n, 2) int32 (column, image row) of grid-frame points."""
        column_row = np.floor((np.asarray(grid_xy)[:, :2] - origin) / resolution)  # as map_server reads origin
        column_row = np.clip(column_row, 0, [cols - 1, rows - 1])  # rounding at the last cell's far edge
        return np.column_stack([column_row[:, 0], rows - 1 - column_row[:, 1]]).astype(np.int32)

    free = np.zeros((rows, cols), dtype=np.uint8)
    floor_cells, foot_cells = cells(floor), cells(feet)
    cameras = {c.camera_id: c for c in landmark_map.cameras}
    floor_index = floor_cells[:, 1].astype(np.int64) * cols + floor_cells[:, 0]  # 1-D: np.unique is fast on it
    for keyframe, foot in zip(keyframes, foot_cells):
        seen = np.unique(floor_index[_in_view(keyframe, cameras[keyframe.camera_id], floor_map, values["max_range"])])
        targets = np.column_stack([seen % cols, seen // cols])
        if len(targets):  # one segment per seen floor cell, drawn in one call
            segments = np.stack([np.broadcast_to(foot, targets.shape), targets], axis=1).astype(np.int32)
            cv2.polylines(free, list(segments), False, 1)
    for a, b in zip(foot_cells[:-1], foot_cells[1:]):
        cv2.line(free, (int(a[0]), int(a[1])), (int(b[0]), int(b[1])), 1)
    free[floor_cells[:, 1], floor_cells[:, 0]] = 1
    image = np.full((rows, cols), UNKNOWN, dtype=np.uint8)
    image[free > 0] = FREE
    obstacle_cells = cells(obstacles)
    image[obstacle_cells[:, 1], obstacle_cells[:, 0]] = OCCUPIED
    return OccupancyGrid(image=image, resolution=resolution, origin=origin, map_from_grid=map_from_grid,
                         units=landmark_map.units, options=values)


def _in_view(keyframe, camera, xyz: np.ndarray, max_range: float) -> np.ndarray:
    """Which of the map points ``xyz`` lie in the keyframe's image, in front of it and within ``max_range``."""
    world_from_cam = keyframe.world_from_cam
    cam = (xyz - world_from_cam[:3, 3]) @ world_from_cam[:3, :3]
    depth = cam[:, 2]
    in_front = depth > 1e-9
    pixels = cam[:, :2] / np.where(in_front, depth, 1.0)[:, None]
    K = camera.opencv_K()
    u = K[0, 0] * pixels[:, 0] + K[0, 2]
    v = K[1, 1] * pixels[:, 1] + K[1, 2]
    inside = (u >= -0.5) & (u < camera.width - 0.5) & (v >= -0.5) & (v < camera.height - 0.5)
    return in_front & inside & (np.einsum("ij,ij->i", cam, cam) <= max_range * max_range)


def pgm_bytes(grid: OccupancyGrid) -> bytes:
    rows, cols = grid.image.shape
    header = (f"P5\n{SIGNATURE.decode()} ({grid.units}), resolution {grid.resolution:g}\n{cols} {rows}\n255\n")
    return header.encode("ascii") + np.ascontiguousarray(grid.image).tobytes()


def yaml_text(grid: OccupancyGrid, image_name: str) -> str:
    """map_server's keys first, then lmap's (map_server ignores keys it does not know)."""
    matrix = ", ".join("[" + ", ".join(f"{v:.9g}" for v in row) + "]" for row in grid.map_from_grid)
    shares = grid.shares()
    lines = [
        f"{SIGNATURE.decode()} ({grid.units}); lmap export --format occupancy",
        f"image: {image_name}",
        "mode: trinary",
        f"resolution: {grid.resolution:.9g}",
        f"origin: [{grid.origin[0]:.9g}, {grid.origin[1]:.9g}, 0.0]",
        "negate: 0",
        f"occupied_thresh: {OCCUPIED_THRESH}",
        f"free_thresh: {FREE_THRESH}",
        "# lmap: the grid frame (origin and resolution refer to it) in the map frame, 4x4 row-major; its z is the",
        "# ground landmark's normal (up). A grid point (x, y) is map_from_grid @ [x, y, 0, 1] in the map.",
        f"map_from_grid: [{matrix}]",
        f"units: {grid.units}",
        f"min_height: {grid.options['min_height']:.9g}",
        f"max_height: {grid.options['max_height']:.9g}",
        f"max_range: {grid.options['max_range']:.9g}",
        f"free_share: {shares['free']:.6f}",
        f"occupied_share: {shares['occupied']:.6f}",
        f"unknown_share: {shares['unknown']:.6f}",
        "",
    ]
    return "\n".join(lines)


def output_paths(yaml_path: str | os.PathLike) -> tuple[Path, Path]:
    """(NAME.pgm, NAME.yaml) for ``-o NAME.yaml`` (any other suffix: NAME.SUFFIX.pgm beside it)."""
    yaml_path = Path(yaml_path)
    stem = yaml_path.with_suffix("") if yaml_path.suffix.lower() in (".yaml", ".yml") else yaml_path
    return stem.with_name(stem.name + ".pgm"), yaml_path


def write_occupancy(grid: OccupancyGrid, yaml_path: str | os.PathLike) -> tuple[Path, Path]:
    """The PGM and the YAML that names it, both written before either is renamed into place; (pgm, yaml)."""
    pgm_path, yaml_path = output_paths(yaml_path)
    write_files_atomic([(pgm_path, pgm_bytes(grid)), (yaml_path, yaml_text(grid, pgm_path.name).encode("utf-8"))])
    return pgm_path, yaml_path


def export_occupancy(landmark_map: LandmarkMap, yaml_path: str | os.PathLike,
                     options: OccupancyOptions | None = None) -> tuple[Path, Path]:
    return write_occupancy(occupancy_grid(landmark_map, options), yaml_path)


def preview_png(image: np.ndarray, scale: int = 1) -> bytes:
    """The grid as a PNG for the report: free white, occupied black, unknown mid grey."""
    shown = np.where(image == FREE, 255, np.where(image == OCCUPIED, 0, 160)).astype(np.uint8)
    if scale > 1:
        shown = cv2.resize(shown, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    ok, png = cv2.imencode(".png", shown)
    if not ok:
        raise MapFileError("could not encode the occupancy grid as PNG")
    return png.tobytes()


def read_pgm(path: str | os.PathLike) -> np.ndarray:
    """An 8-bit binary PGM (P5) as a (rows, cols) uint8 array; MapFileError when it is not one."""
    path = Path(path)
    data = path.read_bytes()
    fields: list[bytes] = []
    position = 0
    while len(fields) < 4:  # magic, width, height, maxval; '#' starts a comment up to the end of its line
        while position < len(data) and data[position:position + 1].isspace():
            position += 1
        if data[position:position + 1] == b"#":
            end = data.find(b"\n", position)
            position = len(data) if end < 0 else end + 1
            continue
        start = position
        while position < len(data) and not data[position:position + 1].isspace():
            position += 1
        if start == position:
            raise MapFileError(f"{path}: the PGM header ends early; the file is truncated or not a PGM")
        fields.append(data[start:position])
    position += 1  # the single whitespace byte before the pixels
    if fields[0] != b"P5" or not all(f.isdigit() for f in fields[1:]) or int(fields[3]) != 255:
        raise MapFileError(f"{path}: not an 8-bit binary PGM (expected P5 and maxval 255)")
    cols, rows = int(fields[1]), int(fields[2])
    if len(data) - position != cols * rows:
        raise MapFileError(f"{path}: {len(data) - position} pixel bytes, expected {cols} x {rows}; the file is "
                           "truncated or damaged")
    return np.frombuffer(data, dtype=np.uint8, offset=position).reshape(rows, cols)


def free_components(image: np.ndarray) -> tuple[int, float]:
    """(number of 8-connected free regions, share of the free cells in the largest one)."""
    count, labels = cv2.connectedComponents((image == FREE).astype(np.uint8), connectivity=8)
    if count <= 1:
        return 0, 0.0
    sizes = np.bincount(labels.ravel())[1:]
    return int(count - 1), float(sizes.max() / sizes.sum())
