"""Rendered test sequences with known motion: textured posters on a plain wall, seen through a homography.

Independent of the code under test (numpy + OpenCV only). A sequence holds, per frame, the grey image, the
homography ``frame_from_world`` (3x3, OpenCV pixel convention on both sides) and each poster's axis-aligned
box in the frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

BACKGROUND = 128


@dataclass
class Sequence:
    frames: list[np.ndarray]  # uint8 (H, W)
    frame_from_world: list[np.ndarray]  # (3, 3) float64 per frame
    poster_corners: list[np.ndarray]  # per poster, (4, 2) world corners
    size: tuple[int, int]  # (width, height)

    def poster_boxes(self, index: int) -> list[tuple[float, float, float, float]]:
        """Axis-aligned (x0, y0, x1, y1) box of each poster in frame ``index``."""
        boxes = []
        for corners in self.poster_corners:
            xy = project(self.frame_from_world[index], corners)
            boxes.append((xy[:, 0].min(), xy[:, 1].min(), xy[:, 0].max(), xy[:, 1].max()))
        return boxes


def project(homography: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Apply a 3x3 homography to (N, 2) points."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    h = np.hstack([xy, np.ones((len(xy), 1))]) @ homography.T
    return h[:, :2] / h[:, 2:3]


def poster_texture(width: int, height: int, rng: np.random.Generator) -> np.ndarray:
    """Blocks of random grey at several sizes (4 to 32 px): corners on every pyramid level."""
    texture = np.zeros((height, width), np.float64)
    for block, weight in ((32, 0.35), (16, 0.25), (8, 0.25), (4, 0.15)):
        cells = rng.uniform(0, 255, (height // block + 1, width // block + 1))
        texture += weight * np.kron(cells, np.ones((block, block)))[:height, :width]
    # Stretch to full contrast so that most block corners pass FAST's threshold of 30.
    texture = (texture - texture.min()) / (np.ptp(texture) + 1e-9) * 255
    return texture.astype(np.uint8)


def render_posters(n_frames: int = 30, size: tuple[int, int] = (540, 360), seed: int = 7,
                   noise: float = 1.0) -> Sequence:
    """Two posters on a plain wall; the camera pans, rotates 3 degrees and zooms in 8 % over the sequence."""
    rng = np.random.default_rng(seed)
    width, height = size
    wall = np.full((900, 1200), BACKGROUND, np.uint8)
    posters = [((300, 280), (150, 120)), ((620, 240), (130, 170))]  # (x, y) top-left, (w, h) on the wall
    corners = []
    for (x, y), (w, h) in posters:
        wall[y:y + h, x:x + w] = poster_texture(w, h, rng)
        corners.append(np.array([(x, y), (x + w, y), (x + w, y + h), (x, y + h)], np.float64) - 0.5)
    wall_centre = np.array([560.0, 340.0])
    frames, homographies = [], []
    for t in range(n_frames):
        progress = t / max(1, n_frames - 1)
        angle = np.deg2rad(3.0 * progress)
        scale = 1.0 + 0.08 * progress
        shift = np.array([10.0 + 30.0 * progress, 20.0 - 30.0 * progress])  # pixels over the sequence
        cos, sin = scale * np.cos(angle), scale * np.sin(angle)
        # Rotate and scale about the wall centre, put it at the frame centre plus the pan; a slight tilt.
        similarity = np.array([[cos, -sin, 0], [sin, cos, 0], [0, 0, 1]])
        to_origin = np.array([[1, 0, -wall_centre[0]], [0, 1, -wall_centre[1]], [0, 0, 1]])
        tilt = np.array([[1, 0, 0], [0, 1, 0], [2e-5 * progress, 0, 1]])
        to_frame = np.array([[1, 0, width / 2 + shift[0]], [0, 1, height / 2 + shift[1]], [0, 0, 1]])
        frame_from_world = to_frame @ tilt @ similarity @ to_origin
        image = cv2.warpPerspective(wall, frame_from_world, (width, height), flags=cv2.INTER_LINEAR,
                                    borderMode=cv2.BORDER_CONSTANT, borderValue=BACKGROUND)
        if noise > 0:
            image = np.clip(image + rng.normal(0, noise, image.shape), 0, 255).astype(np.uint8)
        frames.append(image)
        homographies.append(frame_from_world)
    return Sequence(frames, homographies, corners, size)
