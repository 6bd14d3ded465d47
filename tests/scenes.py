"""Rendered test scenes with known geometry: a textured room walked through by a camera.

The room is a box (floor, ceiling, two side walls, an end wall) tiled with 1 m textured squares. Each
tile is drawn by the exact homography of its plane into the camera, so images are what a pinhole camera
at the known pose sees (no lighting, no occlusion: a convex room has none from the inside). Tiles behind
or grazing the camera are skipped.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

TEXTURE_PIXELS = 192  # texture resolution per tile (1 m)


@dataclass
class Tile:
    origin: np.ndarray  # world position of the tile's texture pixel (0, 0)
    u_axis: np.ndarray  # world vector along the texture's x, one tile long
    v_axis: np.ndarray  # world vector along the texture's y
    texture: np.ndarray  # BGR uint8


def texture(rng: np.random.Generator, size: int = TEXTURE_PIXELS) -> np.ndarray:
    """Blobs, rectangles and noise at several scales: plenty of SIFT/FAST corners, nothing repeating."""
    base = cv2.resize(rng.integers(40, 215, (6, 6, 3), dtype=np.uint8), (size, size), interpolation=cv2.INTER_CUBIC)
    image = base.copy()
    for _ in range(14):
        colour = tuple(int(c) for c in rng.integers(0, 255, 3))
        centre = tuple(int(c) for c in rng.integers(0, size, 2))
        if rng.random() < 0.5:
            cv2.circle(image, centre, int(rng.integers(4, size // 6)), colour, -1)
        else:
            corner = tuple(int(c) for c in rng.integers(0, size, 2))
            cv2.rectangle(image, centre, corner, colour, int(rng.choice([-1, 2, 3])))
    noise = rng.normal(0, 12, image.shape)
    return np.clip(image.astype(float) + noise, 0, 255).astype(np.uint8)


def room_tiles(seed: int = 0, width: float = 4.0, height: float = 3.0, length: float = 12.0) -> list[Tile]:
    """Tiles of a box x in [-w/2, w/2], y in [-h/2, h/2] (y down), z in [-1, length]."""
    rng = np.random.default_rng(seed)
    tiles: list[Tile] = []
    x0, x1, y0, y1, z0, z1 = -width / 2, width / 2, -height / 2, height / 2, -1.0, length
    ex, ey, ez = np.eye(3)

    def grid(origin, u_dir, v_dir, nu, nv):
        for i in range(int(nu)):
            for j in range(int(nv)):
                tiles.append(Tile(origin + i * u_dir + j * v_dir, u_dir.copy(), v_dir.copy(), texture(rng)))

    grid(np.array([x0, y1, z0]), ex, ez, width, z1 - z0)  # floor
    grid(np.array([x0, y0, z0]), ex, ez, width, z1 - z0)  # ceiling
    grid(np.array([x0, y0, z0]), ez, ey, z1 - z0, height)  # left wall
    grid(np.array([x1, y0, z0]), ez, ey, z1 - z0, height)  # right wall
    grid(np.array([x0, y0, z1]), ex, ey, width, height)  # end wall
    return tiles


def render(tiles: list[Tile], K: np.ndarray, cam_from_world: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """The view of ``tiles`` from a pinhole camera (OpenCV pixel convention) at ``cam_from_world`` (4x4)."""
    width, height = size
    image = np.full((height, width, 3), 90, np.uint8)
    R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    n = TEXTURE_PIXELS
    for tile in tiles:
        corners = [tile.origin, tile.origin + tile.u_axis, tile.origin + tile.v_axis,
                   tile.origin + tile.u_axis + tile.v_axis]
        depths = [(R @ c + t)[2] for c in corners]
        if min(depths) < 0.2:
            continue
        H = K @ np.column_stack([R @ tile.u_axis / n, R @ tile.v_axis / n, R @ tile.origin + t])
        projected = [(K @ (R @ c + t)) for c in corners]
        xs = [p[0] / p[2] for p in projected]
        ys = [p[1] / p[2] for p in projected]
        left, right = max(int(np.floor(min(xs))), 0), min(int(np.ceil(max(xs))) + 1, width)
        top, bottom = max(int(np.floor(min(ys))), 0), min(int(np.ceil(max(ys))) + 1, height)
        if right <= left or bottom <= top:
            continue
        # Warp only into the tile's bounding box: same pixels, a fraction of the work.
        H_box = np.array([[1.0, 0, -left], [0, 1.0, -top], [0, 0, 1]]) @ H
        box = (right - left, bottom - top)
        warped = cv2.warpPerspective(tile.texture, H_box, box, flags=cv2.INTER_LINEAR)
        mask = cv2.warpPerspective(np.full((n, n), 255, np.uint8), H_box, box, flags=cv2.INTER_NEAREST) > 0
        image[top:bottom, left:right][mask] = warped[mask]
    return image


def walk_poses(num_frames: int, step: float = 0.12, sway: float = 0.25, yaw_deg: float = 12.0,
               seed: int = 0) -> list[np.ndarray]:
    """world_from_cam poses of a forward walk down the room with lateral sway, yaw and some pitch."""
    rng = np.random.default_rng(seed)
    poses = []
    for i in range(num_frames):
        phase = i / 7.0
        pose = np.eye(4)
        yaw = np.radians(yaw_deg) * np.sin(phase) + rng.normal(0, 0.005)
        pitch = np.radians(6.0) * np.sin(phase / 2.0 + 1.0)
        pose[:3, :3] = Rotation.from_euler("yx", [yaw, pitch]).as_matrix()
        pose[:3, 3] = [sway * np.sin(phase * 0.8), 0.1 * np.sin(phase * 1.3), i * step]
        poses.append(pose)
    return poses


def write_room_walk(folder: Path, num_frames: int = 24, size: tuple[int, int] = (480, 360),
                    focal: float = 380.0, seed: int = 0) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Render a walk into ``folder`` (PNG, names in recording order). Returns OpenCV K and the true poses."""
    folder.mkdir(parents=True, exist_ok=True)
    K = np.array([[focal, 0, (size[0] - 1) / 2], [0, focal, (size[1] - 1) / 2], [0, 0, 1]])
    tiles = room_tiles(seed)
    poses = {}
    for i, world_from_cam in enumerate(walk_poses(num_frames, seed=seed)):
        name = f"{i:05d}.png"
        cv2.imwrite(str(folder / name), render(tiles, K, np.linalg.inv(world_from_cam), size))
        poses[name] = world_from_cam
    return K, poses
